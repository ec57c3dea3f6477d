//! The host-link watchdog through the firmware: it expires on the tick its timeout
//! of silence ends, in every driven phase, starting a controlled stop once; in Idle,
//! Stopping and Fault it changes nothing. Every valid frame feeds it, a refused
//! command too; bytes that do not make a valid frame (a bad CRC, bad COBS, an
//! oversize run, a frame not yet complete) do not.
mod common;

use common::*;
use hopbench_firmware::DeviceParams;
use hopbench_protocol::{
    frame::encode_frame_vec, Config, DeviceMessage, EventKind, HostMessage, NackReason, Phase,
    SpinUp, PROTOCOL_VERSION,
};

/// 50 ms of silence in ticks of 0.5 ms.
const TIMEOUT_TICKS: usize = 100;

fn config(rig: &Rig, timeout_ms: u32) -> Config {
    Config {
        watchdog_timeout_ms: timeout_ms,
        ..rig.fw.params().default_config
    }
}

fn expiries(rig: &Rig) -> usize {
    rig.events()
        .iter()
        .filter(|k| **k == EventKind::WatchdogExpired)
        .count()
}

/// A rig in `m` with the wheel turning at 98 rad/s (so no brake or stop ever ends)
/// and a 50 ms watchdog fed just now.
fn driven(m: Moving) -> Rig {
    let mut rig = Rig::new();
    rig.counts_per_window = 128;
    rig.ticks(40);
    let c = config(&rig, 50);
    rig.enter(m, c);
    rig.accept(HostMessage::Heartbeat);
    rig
}

/// Runs `n` silent ticks asserting the phase holds and nothing new expired.
fn silent_in(rig: &mut Rig, phase: Phase, n: usize, what: &str) {
    let seen = expiries(rig);
    for k in 1..=n {
        rig.tick();
        assert_eq!(rig.fw.phase(), phase, "{what}: silent tick {k}");
        assert_eq!(expiries(rig), seen, "{what}: silent tick {k}");
    }
}

/// The next tick is the one the timeout ends on: a controlled stop from `m`.
fn assert_expires_now(rig: &mut Rig, m: Moving, what: &str) {
    rig.tick();
    assert_eq!(rig.fw.phase(), Phase::Stopping, "{m:?}: {what}");
    assert_eq!(expiries(rig), 1, "{m:?}: {what}");
    let tail: Vec<EventKind> = rig.events().into_iter().rev().take(2).collect();
    assert_eq!(
        tail,
        [
            EventKind::PhaseChange {
                from: m.phase(),
                to: Phase::Stopping
            },
            EventKind::WatchdogExpired,
        ],
        "{m:?}: {what}"
    );
    assert!(rig.bridge.enabled, "a controlled stop keeps driving");
    assert_eq!(rig.fw.latched_faults(), 0);
}

#[test]
fn expires_on_the_tick_its_timeout_ends_in_every_driven_phase_and_once() {
    for m in MOVING {
        let mut rig = driven(m);
        silent_in(&mut rig, m.phase(), TIMEOUT_TICKS - 1, "before the timeout");
        assert_expires_now(&mut rig, m, "at the timeout");
        // Once per silence: the stop goes on and nothing is reported again.
        silent_in(&mut rig, Phase::Stopping, 10 * TIMEOUT_TICKS, "after");
        assert_eq!(expiries(&rig), 1);
    }
}

#[test]
fn in_idle_stopping_and_fault_an_expiry_changes_nothing() {
    // Idle: outputs stay off, nothing to stop.
    let mut rig = Rig::new();
    let c = config(&rig, 50);
    rig.accept(HostMessage::Configure(c));
    for _ in 0..10 * TIMEOUT_TICKS {
        rig.tick();
        assert_eq!(rig.fw.phase(), Phase::Idle);
        assert!(!rig.bridge.enabled);
    }
    assert_eq!(expiries(&rig), 0);
    // The next command gets a whole timeout: the watchdog re-arms on it.
    rig.counts_per_window = 16;
    rig.accept(HostMessage::SpinUp(SpinUp {
        target_rad_s: 100.0,
        ramp_rad_s2: 10.0,
        settle_tolerance_rad_s: 2.0,
        hold_ms: 0,
    }));
    silent_in(
        &mut rig,
        Phase::SpinUp,
        TIMEOUT_TICKS - 1,
        "after a long Idle",
    );
    assert_expires_now(&mut rig, Moving::SpinUp, "after a long Idle");

    // Stopping: the stop in progress goes on.
    let mut rig = driven(Moving::Hold);
    rig.accept(HostMessage::Stop);
    assert_eq!(rig.fw.phase(), Phase::Stopping);
    for _ in 0..10 * TIMEOUT_TICKS {
        rig.tick();
        assert_eq!(rig.fw.phase(), Phase::Stopping);
        assert!(rig.bridge.enabled);
    }
    assert_eq!(expiries(&rig), 0);

    // Fault: outputs stay off, the fault stays latched.
    let mut rig = driven(Moving::BrakeMaxEffort);
    rig.accept(HostMessage::EmergencyStop);
    for _ in 0..10 * TIMEOUT_TICKS {
        rig.tick();
        assert_eq!(rig.fw.phase(), Phase::Fault);
        assert!(!rig.bridge.enabled);
    }
    assert_eq!(expiries(&rig), 0);
    assert_ne!(rig.fw.latched_faults(), 0);
}

#[test]
fn every_valid_frame_feeds_it_a_refused_command_too() {
    let feeds = [
        (HostMessage::Heartbeat, None),
        (HostMessage::Ping { nonce: 3 }, None),
        (HostMessage::GetStatus, None),
        (
            HostMessage::Hello {
                protocol_version: PROTOCOL_VERSION.into(),
            },
            None,
        ),
        (
            HostMessage::Hello {
                protocol_version: 999,
            },
            Some(NackReason::VersionMismatch),
        ),
        (
            HostMessage::Configure(DeviceParams::mkr1000_default().default_config),
            Some(NackReason::InvalidInState),
        ),
        (HostMessage::ClearFault, Some(NackReason::InvalidInState)),
    ];
    for m in MOVING {
        for (message, refused) in &feeds {
            let mut rig = driven(m);
            rig.ticks(60);
            let what = format!("{m:?}, {message:?}");
            let reply = rig.send(message.clone());
            if let Some(reason) = refused {
                assert!(
                    matches!(reply, DeviceMessage::Nack { reason: r, .. } if r == *reason),
                    "{what}: {reply:?}"
                );
            }
            silent_in(&mut rig, m.phase(), TIMEOUT_TICKS - 1, &what);
            assert_expires_now(&mut rig, m, &what);
        }
    }
}

/// Every way a Heartbeat frame can fail to be one: each single bit flipped (a
/// delimiter closes each), cut short, garbage that is not COBS, an oversize run.
fn broken_frames() -> Vec<Vec<u8>> {
    let good = encode_frame_vec(7, &HostMessage::Heartbeat).unwrap();
    let mut out = Vec::new();
    for bit in 0..good.len() * 8 {
        let mut bad = good.clone();
        bad[bit / 8] ^= 1 << (bit % 8);
        bad.push(0);
        out.push(bad);
    }
    for cut in 1..good.len() - 1 {
        let mut bad = good[..cut].to_vec();
        bad.push(0);
        out.push(bad);
    }
    out.push(b"\x05hello\x00".to_vec());
    let mut oversize = vec![0x42; 400];
    oversize.push(0);
    out.push(oversize);
    out
}

#[test]
fn frames_failing_their_crc_or_cobs_do_not_feed_it_and_valid_ones_after_them_do() {
    for m in MOVING {
        for then_valid in [false, true] {
            let mut rig = driven(m);
            rig.ticks(60);
            let before = *rig.fw.counters();
            let broken = broken_frames();
            for bytes in &broken {
                rig.fw.receive(bytes, &mut rig.wire);
            }
            // Every one reached the decoder's checks and was rejected there.
            let after = *rig.fw.counters();
            assert_eq!(after.frames_received, before.frames_received, "{m:?}");
            assert!(
                after.rejected() - before.rejected() >= broken.len() as u32,
                "{m:?}: {after:?}"
            );
            assert!(after.bad_crc > before.bad_crc, "{m:?}: {after:?}");
            assert!(after.bad_cobs > before.bad_cobs, "{m:?}: {after:?}");
            assert_eq!(after.oversize, before.oversize + 1, "{m:?}");
            let what = format!("{m:?}, valid frame after the broken ones: {then_valid}");
            if then_valid {
                rig.accept(HostMessage::Heartbeat);
                silent_in(&mut rig, m.phase(), TIMEOUT_TICKS - 1, &what);
            } else {
                silent_in(&mut rig, m.phase(), TIMEOUT_TICKS - 61, &what);
            }
            assert_expires_now(&mut rig, m, &what);
        }
    }
}

#[test]
fn a_frame_still_arriving_does_not_feed_it() {
    let m = Moving::Hold;
    let mut rig = driven(m);
    let frame = encode_frame_vec(rig.host_seq, &HostMessage::Heartbeat).unwrap();
    rig.host_seq += 1;
    rig.ticks(60);
    rig.fw.receive(&frame[..frame.len() - 1], &mut rig.wire);
    silent_in(
        &mut rig,
        m.phase(),
        TIMEOUT_TICKS - 61,
        "all but the delimiter",
    );
    assert_expires_now(&mut rig, m, "all but the delimiter");
    // The delimiter completes it: answered, and the stop already under way goes on.
    rig.fw.receive(&frame[frame.len() - 1..], &mut rig.wire);
    rig.wire.drain();
    assert!(matches!(
        rig.wire.received.last(),
        Some((_, DeviceMessage::Ack { .. }))
    ));
    assert_eq!(rig.fw.phase(), Phase::Stopping);
}

#[test]
fn the_timeout_is_the_configured_one_rounded_up_to_whole_ticks() {
    // 20 ms at 0.5 ms: 40 ticks.
    let m = Moving::Hold;
    let mut rig = Rig::new();
    rig.counts_per_window = 16;
    rig.ticks(40);
    let c = config(&rig, 20);
    rig.enter(m, c);
    rig.accept(HostMessage::Heartbeat);
    silent_in(&mut rig, m.phase(), 39, "20 ms");
    assert_expires_now(&mut rig, m, "20 ms");
    // 1 ms at 0.3 ms: 3.3 ticks, so 4.
    let mut p = DeviceParams::mkr1000_default();
    p.sample_time_us = 300;
    p.default_config.sample_time_us = 300;
    let mut rig = Rig::with_params(p);
    rig.counts_per_window = 16;
    rig.ticks(40);
    let c = config(&rig, 1);
    rig.enter(m, c);
    rig.accept(HostMessage::Heartbeat);
    silent_in(&mut rig, m.phase(), 3, "1 ms at 0.3 ms");
    assert_expires_now(&mut rig, m, "1 ms at 0.3 ms");
}
