//! The link: replies carry the request's seq, counters, telemetry, a full transmitter,
//! and arbitrary bytes and sensor values that never panic.
mod common;

use common::*;
use hopbench_firmware::{DeviceParams, Firmware};
use hopbench_protocol::{
    frame::encode_frame_vec, DeviceMessage, HostMessage, NackReason, Phase, PROTOCOL_VERSION,
    TELEMETRY_BATCH_MAX,
};
use proptest::prelude::*;

#[test]
fn every_request_is_answered_with_its_seq() {
    let mut b = Bench::new();
    match b.send(HostMessage::Hello {
        protocol_version: PROTOCOL_VERSION as u16,
    }) {
        DeviceMessage::HelloAck(h) => {
            assert_eq!(h.seq, b.host_seq - 1);
            assert_eq!(h.sample_time_us, 500);
        }
        m => panic!("{m:?}"),
    }
    let r = b.send(HostMessage::Hello {
        protocol_version: 999,
    });
    assert!(matches!(
        r,
        DeviceMessage::Nack {
            reason: NackReason::VersionMismatch,
            ..
        }
    ));
    assert_eq!(
        b.send(HostMessage::Ping { nonce: 7 }),
        DeviceMessage::Pong {
            seq: b.host_seq - 1,
            nonce: 7
        }
    );
    match b.send(HostMessage::GetStatus) {
        DeviceMessage::Status(s) => {
            assert_eq!(s.phase, Phase::Idle);
            assert!(!s.configured);
            assert_eq!(s.link.frames_received, 4);
        }
        m => panic!("{m:?}"),
    }
    // Device frames carry consecutive sequence numbers.
    let seqs: Vec<u32> = b.wire.received.iter().map(|(s, _)| *s).collect();
    assert!(seqs.windows(2).all(|w| w[1] == w[0] + 1), "{seqs:?}");
}

#[test]
fn bad_frames_are_counted_by_cause() {
    let mut b = Bench::new();
    let mut good = encode_frame_vec(1, &HostMessage::Heartbeat).unwrap();
    let mut corrupt = good.clone();
    corrupt[2] ^= 0x55;
    b.fw.receive(&corrupt, &mut b.wire);
    b.fw.receive(&[0x01, 0x02, 0x00], &mut b.wire); // garbage
    b.fw.receive(&[0x7f; 400], &mut b.wire); // oversize run ...
    b.fw.receive(&[0x00], &mut b.wire); // ... ended by a delimiter
                                        // A CRC-valid frame whose payload is no host message.
    let undecodable = encode_frame_vec(2, &(0xffu8, 0xffu8)).unwrap();
    b.fw.receive(&undecodable, &mut b.wire);
    // Good frames, one of them after a gap in the host's seq; split mid-frame.
    let tail = good.split_off(3);
    b.fw.receive(&good, &mut b.wire);
    b.fw.receive(&tail, &mut b.wire);
    let later = encode_frame_vec(5, &HostMessage::Heartbeat).unwrap();
    b.fw.receive(&later, &mut b.wire);
    b.wire.drain();
    let c = *b.fw.counters();
    assert_eq!(c.bad_crc, 1, "{c:?}");
    assert_eq!(c.bad_cobs, 1, "garbage");
    assert_eq!(c.oversize, 1);
    assert_eq!(c.undecodable, 1);
    assert_eq!(c.frames_received, 2);
    assert_eq!(c.sequence_gaps, 3);
    assert!(b.wire.received.iter().any(|(_, m)| *m
        == DeviceMessage::Nack {
            seq: 0,
            reason: NackReason::Undecodable
        }));
}

#[test]
fn telemetry_is_decimated_batched_and_contiguous() {
    for decimation in [1u16, 3, 50] {
        let mut b = Bench::new();
        let c = hopbench_protocol::Config {
            telemetry_decimation: decimation,
            ..b.default_config()
        };
        b.configure(c);
        b.send(spin(100.0, 1000.0));
        b.ticks(1000);
        let s = b.samples();
        assert!(
            s.windows(2)
                .all(|w| w[1].index == w[0].index + decimation as u32),
            "d={decimation}"
        );
        assert!(s.iter().all(|x| x.index % decimation as u32 == 0));
        assert!(s.iter().all(|x| x.time_us == x.index as u64 * 500));
        assert!(
            s.len() as u32 >= 1000 / decimation as u32 - 1,
            "{}",
            s.len()
        );
        let batches: Vec<usize> = b
            .wire
            .received
            .iter()
            .filter_map(|(_, m)| match m {
                DeviceMessage::Telemetry(t) => Some(t.samples.len()),
                _ => None,
            })
            .collect();
        assert!(batches
            .iter()
            .all(|&n| (1..=TELEMETRY_BATCH_MAX).contains(&n)));
        assert_eq!(b.fw.counters().telemetry_dropped, 0);
    }
}

#[test]
fn events_and_samples_stay_ordered() {
    let mut b = Bench::new();
    let c = b.default_config();
    b.configure(c);
    b.send(spin(100.0, 1e9));
    b.ticks(50);
    // Every sample after an event carries the event's phase or a later one.
    let mut phase = Phase::Idle;
    for (_, m) in &b.wire.received {
        match m {
            DeviceMessage::Event(e) => {
                if let hopbench_protocol::EventKind::PhaseChange { to, .. } = e.kind {
                    phase = to;
                }
            }
            DeviceMessage::Telemetry(t) => {
                for s in &t.samples {
                    assert_eq!(s.phase, phase, "sample {} out of order", s.index);
                }
            }
            _ => {}
        }
    }
}

#[test]
fn full_transmitter_drops_and_counts_telemetry_never_stalls() {
    let mut b = Bench::new();
    let c = b.default_config();
    b.configure(c);
    b.send(spin(100.0, 1e9));
    b.wire.capacity = 0;
    b.ticks(200);
    let dropped = b.fw.counters().telemetry_dropped;
    assert!(dropped >= 190, "{dropped}");
    assert_eq!(b.fw.phase(), Phase::Hold, "control ran on");
    b.wire.capacity = 1 << 20;
    b.ticks(400);
    // The Settled event waited and came out; telemetry resumed.
    assert!(b
        .events()
        .iter()
        .any(|e| matches!(e, hopbench_protocol::EventKind::Settled { .. })));
    assert!(b.samples().iter().any(|s| s.index >= 590));
    assert_eq!(b.fw.counters().telemetry_dropped, dropped);
}

struct Fixed(i32, f32);
impl hopbench_firmware::Encoder for Fixed {
    fn count(&mut self) -> i32 {
        self.0
    }
}
impl hopbench_firmware::CurrentSensor for Fixed {
    fn current_a(&mut self) -> f32 {
        self.1
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]
    #[test]
    fn arbitrary_bytes_and_sensor_values_never_panic(
        chunks in prop::collection::vec(prop::collection::vec(any::<u8>(), 0..200), 0..12),
        sensors in prop::collection::vec((any::<i32>(), any::<f32>()), 0..40),
        capacity in 0usize..2000,
    ) {
        let mut fw = Firmware::new(DeviceParams::mkr1000_default());
        let mut wire = Wire::new(capacity);
        let mut plant = Plant::new(fw.params());
        // A session that reaches a moving phase, so the bytes hit every state.
        let cfg = fw.params().default_config;
        fw.receive(&encode_frame_vec(1, &HostMessage::Configure(cfg)).unwrap(), &mut wire);
        fw.receive(&encode_frame_vec(2, &spin(100.0, 1e9)).unwrap(), &mut wire);
        for (k, chunk) in chunks.iter().enumerate() {
            fw.receive(chunk, &mut wire);
            for &(count, current) in sensors.iter().skip(k) {
                let mut s = Fixed(count, current);
                let mut s2 = Fixed(count, current);
                fw.tick(&mut plant, &mut s, &mut s2, &mut wire);
                prop_assert!(plant.volts.is_finite());
                prop_assert!(plant.volts.abs() <= cfg.max_voltage_v as f64);
                if fw.phase() == Phase::Fault || fw.phase() == Phase::Idle {
                    prop_assert!(!plant.enabled);
                }
            }
            wire.bytes.clear();
        }
    }
}
