//! The largest value of every message fits in one frame.

use hopbench_protocol::*;

use crate::strategies::{largest_device_messages, largest_host_messages, largest_sample};
use crate::wire_of;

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
    let mut seen = [false; 10];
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

#[test]
fn a_batch_cannot_exceed_its_capacity() {
    // DeviceMessage::Telemetry's layout (variant 4, a sample sequence) with a plain
    // Vec, so that a frame can claim any number of samples.
    #[derive(serde::Serialize)]
    enum Claim {
        _HelloAck,
        _Pong,
        _Ack,
        _Nack,
        Telemetry(Vec<Sample>),
    }
    let claim = |n: usize| {
        frame::encode_frame_vec(7, &Claim::Telemetry(vec![largest_sample(); n])).unwrap()
    };
    let decode = |wire: &[u8]| match Decoder::new().feed::<DeviceMessage>(wire) {
        FeedResult::Frame { frame, rest: [] } => Ok(frame.message),
        FeedResult::Error { error, rest: [] } => Err(error),
        other => panic!("not one whole frame: {other:?}"),
    };
    match decode(&claim(TELEMETRY_BATCH_MAX)) {
        Ok(DeviceMessage::Telemetry(b)) => assert_eq!(b.samples.len(), TELEMETRY_BATCH_MAX),
        other => panic!("a full batch decodes: {other:?}"),
    }
    // One sample more still fits a frame, and is refused as a message.
    let over = claim(TELEMETRY_BATCH_MAX + 1);
    assert!(over.len() <= MAX_FRAME_LEN);
    assert_eq!(decode(&over), Err(FrameError::Undecodable));
}

/// The largest postcard payload (seq included) of each variant, as PROTOCOL.md
/// lists them.
#[test]
fn largest_payloads_per_variant_are_as_documented() {
    let mut host = [0usize; 10];
    for m in largest_host_messages() {
        let i = host_variant(&m);
        host[i] = host[i].max(payload(u32::MAX, &m).len());
    }
    assert_eq!(host, [9, 11, 43, 23, 12, 6, 6, 6, 6, 6]);
    let mut device = [0usize; 7];
    for m in largest_device_messages() {
        let i = device_variant(&m);
        device[i] = device[i].max(payload(u32::MAX, &m).len());
    }
    assert_eq!(device, [106, 16, 11, 12, 263, 27, 71]);
}

#[test]
fn smallest_sample_is_19_bytes() {
    assert_eq!(postcard::to_allocvec(&Sample::default()).unwrap().len(), 19);
}
