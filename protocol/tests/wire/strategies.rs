//! proptest strategies for every wire type, and the largest value of each message.

use heapless::{String, Vec};
use hopbench_protocol::*;
use proptest::prelude::*;

/// Any f32 except NaN (NaN != NaN would make equality checks meaningless; every
/// f32 bit pattern encodes to the same 4 bytes, so NaN adds nothing to size tests).
pub fn float() -> impl Strategy<Value = f32> {
    prop_oneof![
        proptest::num::f32::NORMAL
            | proptest::num::f32::SUBNORMAL
            | proptest::num::f32::ZERO
            | proptest::num::f32::INFINITE,
        Just(f32::MAX),
        Just(f32::MIN_POSITIVE),
    ]
}

/// A string of at most `N` bytes mixing one- to four-byte characters; half of
/// them are topped up with ASCII to exactly `N` bytes.
pub fn heapless_string<const N: usize>() -> impl Strategy<Value = String<N>> {
    (
        proptest::collection::vec(any::<char>(), 0..=N),
        any::<bool>(),
    )
        .prop_map(|(chars, fill)| {
            let mut s = String::new();
            for c in chars {
                if s.push(c).is_err() {
                    break;
                }
            }
            while fill && s.push('x').is_ok() {}
            s
        })
}

pub fn phase() -> impl Strategy<Value = Phase> {
    proptest::sample::select(Phase::ALL.to_vec())
}

pub fn fault_code() -> impl Strategy<Value = FaultCode> {
    proptest::sample::select(FaultCode::ALL.to_vec())
}

pub fn nack_reason() -> impl Strategy<Value = NackReason> {
    proptest::sample::select(NackReason::ALL.to_vec())
}

pub fn config() -> impl Strategy<Value = Config> {
    (
        (float(), float(), float(), float(), any::<u32>()),
        (float(), float(), float(), any::<u16>(), any::<u32>()),
    )
        .prop_map(
            |(
                (k1, k2, g, ki, sample_time_us),
                (
                    max_speed_rad_s,
                    max_voltage_v,
                    max_current_a,
                    telemetry_decimation,
                    watchdog_timeout_ms,
                ),
            )| Config {
                k1,
                k2,
                g,
                ki,
                sample_time_us,
                max_speed_rad_s,
                max_voltage_v,
                max_current_a,
                telemetry_decimation,
                watchdog_timeout_ms,
            },
        )
}

pub fn spin_up() -> impl Strategy<Value = SpinUp> {
    (float(), float(), float(), any::<u32>()).prop_map(
        |(target_rad_s, ramp_rad_s2, settle_tolerance_rad_s, hold_ms)| SpinUp {
            target_rad_s,
            ramp_rad_s2,
            settle_tolerance_rad_s,
            hold_ms,
        },
    )
}

pub fn brake() -> impl Strategy<Value = Brake> {
    prop_oneof![
        any::<u32>().prop_map(|duration_us| Brake::Ramp { duration_us }),
        Just(Brake::MaxEffort),
    ]
}

pub fn host_message() -> impl Strategy<Value = HostMessage> {
    prop_oneof![
        any::<u16>().prop_map(|protocol_version| HostMessage::Hello { protocol_version }),
        any::<u32>().prop_map(|nonce| HostMessage::Ping { nonce }),
        config().prop_map(HostMessage::Configure),
        spin_up().prop_map(HostMessage::SpinUp),
        brake().prop_map(HostMessage::Brake),
        Just(HostMessage::Stop),
        Just(HostMessage::EmergencyStop),
        Just(HostMessage::Heartbeat),
        Just(HostMessage::GetStatus),
        Just(HostMessage::ClearFault),
        (float(), any::<u32>()).prop_map(|(voltage_v, duration_ms)| {
            HostMessage::OpenLoop(OpenLoop {
                voltage_v,
                duration_ms,
            })
        }),
    ]
}

pub fn limits() -> impl Strategy<Value = Limits> {
    (float(), float(), float(), float()).prop_map(
        |(supply_voltage_v, supply_current_a, max_speed_rad_s, max_current_a)| Limits {
            supply_voltage_v,
            supply_current_a,
            max_speed_rad_s,
            max_current_a,
        },
    )
}

pub fn hello_ack() -> impl Strategy<Value = HelloAck> {
    (
        (any::<u32>(), any::<u16>(), any::<u32>()),
        heapless_string::<VERSION_STR_MAX>(),
        heapless_string::<VERSION_STR_MAX>(),
        (any::<[u8; 16]>(), any::<u32>(), limits()),
    )
        .prop_map(
            |(
                (seq, protocol_version, schema_fingerprint),
                firmware_version,
                build_id,
                (device_id, sample_time_us, limits),
            )| HelloAck {
                seq,
                protocol_version,
                schema_fingerprint,
                firmware_version,
                build_id,
                device_id,
                sample_time_us,
                limits,
            },
        )
}

pub fn sample() -> impl Strategy<Value = Sample> {
    (
        any::<u32>(),
        any::<u64>(),
        (float(), float(), float(), float()),
        phase(),
    )
        .prop_map(
            |(index, time_us, (speed_rad_s, current_a, voltage_v, reference_rad_s), phase)| {
                Sample {
                    index,
                    time_us,
                    speed_rad_s,
                    current_a,
                    voltage_v,
                    reference_rad_s,
                    phase,
                }
            },
        )
}

/// Batches of 0 to TELEMETRY_BATCH_MAX samples; full batches are one case in three.
pub fn telemetry_batch() -> impl Strategy<Value = TelemetryBatch> {
    prop_oneof![
        proptest::collection::vec(sample(), 0..=TELEMETRY_BATCH_MAX),
        proptest::collection::vec(sample(), TELEMETRY_BATCH_MAX),
    ]
    .prop_map(|samples| TelemetryBatch {
        samples: Vec::from_slice(&samples).expect("at most TELEMETRY_BATCH_MAX"),
    })
}

pub fn event_kind() -> impl Strategy<Value = EventKind> {
    prop_oneof![
        (phase(), phase()).prop_map(|(from, to)| EventKind::PhaseChange { from, to }),
        (fault_code(), float()).prop_map(|(code, value)| EventKind::Fault { code, value }),
        float().prop_map(|speed_rad_s| EventKind::Settled { speed_rad_s }),
        Just(EventKind::WatchdogExpired),
        Just(EventKind::FaultCleared),
    ]
}

pub fn event() -> impl Strategy<Value = Event> {
    (any::<u64>(), any::<u32>(), event_kind()).prop_map(|(time_us, index, kind)| Event {
        time_us,
        index,
        kind,
    })
}

pub fn link_counters() -> impl Strategy<Value = LinkCounters> {
    proptest::array::uniform11(any::<u32>()).prop_map(|c| LinkCounters {
        frames_received: c[0],
        bad_crc: c[1],
        bad_cobs: c[2],
        undecodable: c[3],
        oversize: c[4],
        wrong_version: c[5],
        sequence_gaps: c[6],
        frames_sent: c[7],
        telemetry_dropped: c[8],
        tick_overruns: c[9],
        longest_tick_us: c[10],
    })
}

pub fn status() -> impl Strategy<Value = Status> {
    (
        any::<u32>(),
        phase(),
        any::<u16>(),
        any::<bool>(),
        any::<u64>(),
        link_counters(),
    )
        .prop_map(
            |(seq, phase, latched_faults, configured, time_us, link)| Status {
                seq,
                phase,
                latched_faults,
                configured,
                time_us,
                link,
            },
        )
}

pub fn device_message() -> impl Strategy<Value = DeviceMessage> {
    prop_oneof![
        hello_ack().prop_map(DeviceMessage::HelloAck),
        (any::<u32>(), any::<u32>()).prop_map(|(seq, nonce)| DeviceMessage::Pong { seq, nonce }),
        any::<u32>().prop_map(|seq| DeviceMessage::Ack { seq }),
        (any::<u32>(), nack_reason()).prop_map(|(seq, reason)| DeviceMessage::Nack { seq, reason }),
        telemetry_batch().prop_map(DeviceMessage::Telemetry),
        event().prop_map(DeviceMessage::Event),
        status().prop_map(DeviceMessage::Status),
    ]
}

/// A string of exactly `N` bytes.
pub fn full_string<const N: usize>() -> String<N> {
    let mut s = String::new();
    while s.push('\u{10ffff}').is_ok() {}
    while s.push('~').is_ok() {}
    assert_eq!(s.len(), N);
    s
}

/// A sample whose every varint takes its longest form.
pub fn largest_sample() -> Sample {
    Sample {
        index: u32::MAX,
        time_us: u64::MAX,
        speed_rad_s: f32::MAX,
        current_a: f32::MIN,
        voltage_v: f32::NEG_INFINITY,
        reference_rad_s: f32::MAX,
        phase: Phase::Fault,
    }
}

/// The largest value of every host message variant (longest varints, last enum
/// variants).
pub fn largest_host_messages() -> std::vec::Vec<HostMessage> {
    vec![
        HostMessage::Hello {
            protocol_version: u16::MAX,
        },
        HostMessage::Ping { nonce: u32::MAX },
        HostMessage::Configure(Config {
            k1: f32::MAX,
            k2: f32::MAX,
            g: f32::MAX,
            ki: f32::MAX,
            sample_time_us: u32::MAX,
            max_speed_rad_s: f32::MAX,
            max_voltage_v: f32::MAX,
            max_current_a: f32::MAX,
            telemetry_decimation: u16::MAX,
            watchdog_timeout_ms: u32::MAX,
        }),
        HostMessage::SpinUp(SpinUp {
            target_rad_s: f32::MAX,
            ramp_rad_s2: f32::MAX,
            settle_tolerance_rad_s: f32::MAX,
            hold_ms: u32::MAX,
        }),
        HostMessage::Brake(Brake::Ramp {
            duration_us: u32::MAX,
        }),
        HostMessage::Brake(Brake::MaxEffort),
        HostMessage::Stop,
        HostMessage::EmergencyStop,
        HostMessage::Heartbeat,
        HostMessage::GetStatus,
        HostMessage::ClearFault,
        HostMessage::OpenLoop(OpenLoop {
            voltage_v: f32::MAX,
            duration_ms: u32::MAX,
        }),
    ]
}

/// The largest value of every device message variant (longest varints, full batch,
/// full strings).
pub fn largest_device_messages() -> std::vec::Vec<DeviceMessage> {
    let mut samples = Vec::new();
    while samples.push(largest_sample()).is_ok() {}
    let limits = Limits {
        supply_voltage_v: f32::MAX,
        supply_current_a: f32::MAX,
        max_speed_rad_s: f32::MAX,
        max_current_a: f32::MAX,
    };
    let link = LinkCounters {
        frames_received: u32::MAX,
        bad_crc: u32::MAX,
        bad_cobs: u32::MAX,
        undecodable: u32::MAX,
        oversize: u32::MAX,
        wrong_version: u32::MAX,
        sequence_gaps: u32::MAX,
        frames_sent: u32::MAX,
        telemetry_dropped: u32::MAX,
        tick_overruns: u32::MAX,
        longest_tick_us: u32::MAX,
    };
    let mut out = vec![
        DeviceMessage::HelloAck(HelloAck {
            seq: u32::MAX,
            protocol_version: u16::MAX,
            schema_fingerprint: u32::MAX,
            firmware_version: full_string(),
            build_id: full_string(),
            device_id: [0xff; 16],
            sample_time_us: u32::MAX,
            limits,
        }),
        DeviceMessage::Pong {
            seq: u32::MAX,
            nonce: u32::MAX,
        },
        DeviceMessage::Ack { seq: u32::MAX },
        DeviceMessage::Telemetry(TelemetryBatch { samples }),
        DeviceMessage::Status(Status {
            seq: u32::MAX,
            phase: Phase::Fault,
            latched_faults: u16::MAX,
            configured: true,
            time_us: u64::MAX,
            link,
        }),
    ];
    for reason in [NackReason::Undecodable, NackReason::VersionMismatch] {
        out.push(DeviceMessage::Nack {
            seq: u32::MAX,
            reason,
        });
    }
    let kinds = [
        EventKind::PhaseChange {
            from: Phase::Fault,
            to: Phase::Fault,
        },
        EventKind::Fault {
            code: FaultCode::EmergencyStop,
            value: f32::MAX,
        },
        EventKind::Settled {
            speed_rad_s: f32::MAX,
        },
        EventKind::WatchdogExpired,
        EventKind::FaultCleared,
    ];
    for kind in kinds {
        out.push(DeviceMessage::Event(Event {
            time_us: u64::MAX,
            index: u32::MAX,
            kind,
        }));
    }
    out
}
