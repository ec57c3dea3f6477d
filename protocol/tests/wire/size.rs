//! The largest value of every message fits in one frame.

use hopbench_protocol::*;

use crate::strategies::{largest_device_messages, largest_host_messages, largest_sample};
use crate::{decode_all, wire_of, wrap_raw};

/// Wire index of each host variant; exhaustive, so a new variant fails to compile
/// here until the largest-value list covers it.
fn host_variant(m: &HostMessage) -> usize {
    match m {
        HostMessage::Hello { .. } => 0,
        HostMessage::Ping { .. } => 1,
        HostMessage::Configure(_) => 2,
        HostMessage::SpinUp(_) => 3,
        HostMessage::Brake(_) => 4,
        HostMessage::Stop => 5,
        HostMessage::EmergencyStop => 6,
        HostMessage::Heartbeat => 7,
        HostMessage::GetStatus => 8,
        HostMessage::ClearFault => 9,
        HostMessage::OpenLoop(_) => 10,
    }
}

/// Wire index of each device variant, as [`host_variant`].
fn device_variant(m: &DeviceMessage) -> usize {
    match m {
        DeviceMessage::HelloAck(_) => 0,
        DeviceMessage::Pong { .. } => 1,
        DeviceMessage::Ack { .. } => 2,
        DeviceMessage::Nack { .. } => 3,
        DeviceMessage::Telemetry(_) => 4,
        DeviceMessage::Event(_) => 5,
        DeviceMessage::Status(_) => 6,
    }
}

/// Raw postcard bytes of `(seq, message)`, to check the documented variant index.
fn payload<M: serde::Serialize>(seq: u32, m: &M) -> Vec<u8> {
    postcard::to_allocvec(&(seq, m)).unwrap()
}

#[test]
fn every_largest_host_message_fits() {
    let messages = largest_host_messages();
    let mut seen = [false; 11];
    for m in &messages {
        let i = host_variant(m);
        seen[i] = true;
        // seq 0 is one byte, so the tag follows it directly.
        assert_eq!(payload(0, m)[1] as usize, i, "{m:?} variant index");
        let wire = wire_of(u32::MAX, m);
        assert!(wire.len() <= MAX_FRAME_LEN, "{m:?}: {} B", wire.len());
    }
    assert!(
        seen.iter().all(|&s| s),
        "a host variant has no largest value"
    );
}

#[test]
fn every_largest_device_message_fits() {
    let messages = largest_device_messages();
    let mut seen = [false; 7];
    for m in &messages {
        let i = device_variant(m);
        seen[i] = true;
        assert_eq!(payload(0, m)[1] as usize, i, "{m:?} variant index");
        let wire = wire_of(u32::MAX, m);
        assert!(wire.len() <= MAX_FRAME_LEN, "{m:?}: {} B", wire.len());
    }
    assert!(
        seen.iter().all(|&s| s),
        "a device variant has no largest value"
    );
}

/// Postcard sizes of the worst cases, as PROTOCOL.md states them.
#[test]
fn worst_case_sizes_are_as_documented() {
    assert_eq!(postcard::to_allocvec(&largest_sample()).unwrap().len(), 32);
    let largest = |want: usize| {
        largest_device_messages()
            .into_iter()
            .filter(|m| device_variant(m) == want)
            .map(|m| payload(u32::MAX, &m).len())
            .max()
            .unwrap()
    };
    // seq 5 + tag 1 + length 1 + 8 samples x 32.
    assert_eq!(largest(4), 5 + 1 + 1 + TELEMETRY_BATCH_MAX * 32);
    // seq 5 + tag 1 + seq 5 + u16 3 + u32 5 + 2 x (1 + 24) + 16 + u32 5 + 4 x 4.
    assert_eq!(
        largest(0),
        5 + 1 + 5 + 3 + 5 + 2 * (1 + VERSION_STR_MAX) + 16 + 5 + 16
    );
    let full = wire_of(
        u32::MAX,
        &largest_device_messages()
            .into_iter()
            .find(|m| device_variant(m) == 4)
            .unwrap(),
    );
    // version + payload + CRC, COBS adds at least one byte and at most one per
    // started 254, then the delimiter.
    let raw = 1 + 5 + 1 + 1 + TELEMETRY_BATCH_MAX * 32 + 4;
    assert!(full.len() > raw + 1);
    assert!(
        full.len() <= raw + raw.div_ceil(254) + 1,
        "{} B",
        full.len()
    );
}

// A full batch of the largest samples, framed, fits with room to spare: sample 32 B
// at most, batch header and sequence number 7 B, version and CRC 5 B, COBS
// overhead one byte per 254, delimiter 1.
const _: () = {
    let raw = 1 + 5 + 1 + 1 + TELEMETRY_BATCH_MAX * 32 + 4;
    assert!(raw <= frame::MAX_RAW_LEN);
    assert!(cobs::max_encoding_length(raw) < MAX_FRAME_LEN);
};

/// On the wire a batch holds up to TELEMETRY_BATCH_MAX samples: a frame of that
/// many decodes (the largest samples, so it is also the longest telemetry frame), a
/// frame of one more, otherwise valid, is refused as undecodable.
#[test]
fn a_batch_of_its_capacity_decodes_and_one_more_is_undecodable() {
    let body = |n: usize| {
        let mut body = vec![PROTOCOL_VERSION, 0x05, 4, n as u8];
        for _ in 0..n {
            body.extend(postcard::to_allocvec(&largest_sample()).unwrap());
        }
        body
    };
    let full = wrap_raw(&body(TELEMETRY_BATCH_MAX), SCHEMA_FINGERPRINT);
    assert!(full.len() <= MAX_FRAME_LEN, "{} B", full.len());
    let samples = heapless::Vec::from_slice(&[largest_sample(); TELEMETRY_BATCH_MAX]).unwrap();
    assert_eq!(
        decode_all::<DeviceMessage>(&full),
        vec![Ok(Decoded {
            seq: 5,
            message: DeviceMessage::Telemetry(TelemetryBatch { samples })
        })]
    );
    let over = wrap_raw(&body(TELEMETRY_BATCH_MAX + 1), SCHEMA_FINGERPRINT);
    assert!(over.len() <= MAX_FRAME_LEN, "{} B", over.len());
    assert_eq!(
        decode_all::<DeviceMessage>(&over),
        vec![Err(FrameError::Undecodable)]
    );
}

/// The largest postcard payload (seq included) of each variant, as PROTOCOL.md
/// lists them.
#[test]
fn largest_payloads_per_variant_are_as_documented() {
    let mut host = [0usize; 11];
    for m in largest_host_messages() {
        let i = host_variant(&m);
        host[i] = host[i].max(payload(u32::MAX, &m).len());
    }
    assert_eq!(host, [9, 11, 47, 23, 12, 6, 6, 6, 6, 6, 15]);
    let mut device = [0usize; 7];
    for m in largest_device_messages() {
        let i = device_variant(&m);
        device[i] = device[i].max(payload(u32::MAX, &m).len());
    }
    assert_eq!(device, [106, 16, 11, 12, 263, 27, 81]);
}

#[test]
fn smallest_sample_is_19_bytes() {
    assert_eq!(postcard::to_allocvec(&Sample::default()).unwrap().len(), 19);
}
