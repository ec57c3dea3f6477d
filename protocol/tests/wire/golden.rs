//! Golden byte vectors: the exact wire bytes of a few frames. PROTOCOL.md quotes
//! them; a change here is a wire change (bump PROTOCOL_VERSION, update the doc).

use heapless::Vec;
use hopbench_protocol::*;

use crate::{decode_all, wire_of};

fn hex(s: &str) -> std::vec::Vec<u8> {
    let s: std::string::String = s.split_whitespace().collect();
    (0..s.len())
        .step_by(2)
        .map(|i| u8::from_str_radix(&s[i..i + 2], 16).unwrap())
        .collect()
}

fn check<M>(seq: u32, message: M, golden: &str)
where
    M: serde::Serialize + serde::de::DeserializeOwned + PartialEq + core::fmt::Debug,
{
    let want = hex(golden);
    let got = wire_of(seq, &message);
    assert_eq!(
        got,
        want,
        "{message:?}: got {}",
        got.iter()
            .map(|b| format!("{b:02x}"))
            .collect::<std::vec::Vec<_>>()
            .join(" ")
    );
    assert_eq!(decode_all::<M>(&want), vec![Ok(Decoded { seq, message })]);
}

#[test]
fn hello() {
    check(
        0,
        HostMessage::Hello {
            protocol_version: 3,
        },
        "02 03 01 06 03 ae c7 44 16 00",
    );
}

#[test]
fn heartbeat() {
    check(
        1234,
        HostMessage::Heartbeat,
        "09 03 d2 09 07 a0 59 e6 4e 00",
    );
}

#[test]
fn telemetry_with_one_sample() {
    let sample = Sample {
        index: 200,
        time_us: 100_000,
        speed_rad_s: 150.0,
        current_a: -0.5,
        voltage_v: 6.0,
        reference_rad_s: 151.25,
        phase: Phase::Hold,
    };
    let samples = Vec::from_slice(&[sample]).unwrap();
    check(
        7,
        DeviceMessage::Telemetry(TelemetryBatch { samples }),
        "0a 03 07 04 01 c8 01 a0 8d 06 01 03 16 43 01 01 02 bf 01 03 c0 40 09 40 17 43 02 93 ed b9 95 00",
    );
}

#[test]
fn nack() {
    check(
        300,
        DeviceMessage::Nack {
            seq: 1234,
            reason: NackReason::NotConfigured,
        },
        "0c 03 ac 02 03 d2 09 04 95 71 11 95 00",
    );
}

#[test]
fn brake_ramp() {
    check(
        u32::MAX,
        HostMessage::Brake(Brake::Ramp {
            duration_us: 250_000,
        }),
        "08 03 ff ff ff ff 0f 04 08 90 a1 0f 3d 03 88 12 00",
    );
}
