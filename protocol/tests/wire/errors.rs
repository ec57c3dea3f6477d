//! Error paths: truncation, corruption, concatenation, garbage, oversize, version
//! and payload errors. The decoder must reject, count, resynchronise, never panic.

use hopbench_protocol::*;
use proptest::prelude::*;

use crate::strategies::{device_message, largest_device_messages, largest_sample};
use crate::{decode_all, wire_of, wrap_raw};

fn telemetry_one() -> DeviceMessage {
    let mut batch = TelemetryBatch::default();
    batch.samples.push(largest_sample()).unwrap();
    DeviceMessage::Telemetry(batch)
}

/// A few frames of different shapes: short, one sample, a full batch, strings.
fn sample_frames() -> Vec<Vec<u8>> {
    let mut frames = vec![
        wire_of(0, &HostMessage::Heartbeat),
        wire_of(
            7,
            &HostMessage::Hello {
                protocol_version: 1,
            },
        ),
        wire_of(
            3,
            &DeviceMessage::Nack {
                seq: 300,
                reason: NackReason::OutOfLimits,
            },
        ),
        wire_of(1 << 30, &telemetry_one()),
    ];
    // Full batch and HelloAck with full strings.
    frames.extend(
        largest_device_messages()
            .iter()
            .take(4)
            .map(|m| wire_of(99, m)),
    );
    frames
}

/// Counts outcomes like an end of the link does.
fn count(outcomes: &[Result<Decoded<DeviceMessage>, FrameError>]) -> LinkCounters {
    let mut c = LinkCounters::default();
    for o in outcomes {
        match o {
            Ok(_) => c.frames_received += 1,
            Err(e) => c.count_error(*e),
        }
    }
    c
}

#[test]
fn every_truncation_is_rejected() {
    for wire in sample_frames() {
        let body = &wire[..wire.len() - 1];
        for cut in 1..body.len() {
            let mut truncated = body[..cut].to_vec();
            truncated.push(0);
            let got = decode_all::<DeviceMessage>(&truncated);
            assert_eq!(got.len(), 1, "cut at {cut}");
            assert!(got[0].is_err(), "cut at {cut} of {wire:02x?} decoded");
            let got = decode_all::<HostMessage>(&truncated);
            assert_eq!(got.len(), 1, "cut at {cut}");
            assert!(got[0].is_err(), "cut at {cut} decoded");
        }
    }
}

#[test]
fn every_single_bit_flip_is_rejected() {
    let good = wire_of(5, &HostMessage::GetStatus);
    for wire in sample_frames() {
        for bit in 0..wire.len() * 8 {
            let mut bad = wire.clone();
            bad[bit / 8] ^= 1 << (bit % 8);
            // A delimiter after it closes a frame whose own delimiter was hit; a
            // good frame after that proves the decoder is back in step.
            bad.push(0);
            bad.extend_from_slice(&good);
            for_both_directions(&bad, |outcomes, accepted| {
                assert!(!outcomes.is_empty(), "bit {bit}: nothing reported");
                assert!(
                    outcomes[..outcomes.len() - 1].iter().all(|o| o.is_err()),
                    "bit {bit} of {wire:02x?}: corrupt frame accepted: {outcomes:?}"
                );
                assert!(accepted, "bit {bit}: the following good frame was lost");
            });
        }
    }
}

/// Runs `check` with the outcomes of both decoders and whether the last outcome is
/// the trailing GetStatus frame (only a HostMessage decoder can accept it).
fn for_both_directions(bytes: &[u8], check: impl Fn(Vec<Result<(), FrameError>>, bool)) {
    let host = decode_all::<HostMessage>(bytes);
    let last_ok = matches!(
        host.last(),
        Some(Ok(Decoded {
            seq: 5,
            message: HostMessage::GetStatus
        }))
    );
    check(host.into_iter().map(|r| r.map(|_| ())).collect(), last_ok);
    let device = decode_all::<DeviceMessage>(bytes);
    let last_rejected = matches!(device.last(), Some(Err(FrameError::Undecodable)));
    check(
        device.into_iter().map(|r| r.map(|_| ())).collect(),
        last_rejected,
    );
}

#[test]
fn concatenated_frames_in_one_chunk_all_decode() {
    let messages: Vec<DeviceMessage> = largest_device_messages();
    let wire: Vec<u8> = messages
        .iter()
        .enumerate()
        .flat_map(|(i, m)| wire_of(i as u32, m))
        .collect();
    let got = decode_all::<DeviceMessage>(&wire);
    let want: Vec<_> = messages
        .into_iter()
        .enumerate()
        .map(|(i, message)| {
            Ok(Decoded {
                seq: i as u32,
                message,
            })
        })
        .collect();
    assert_eq!(got, want);
}

#[test]
fn frames_split_at_every_byte_boundary_decode() {
    let wire: Vec<u8> = sample_frames()[2..].concat();
    let whole = decode_all::<DeviceMessage>(&wire);
    assert_eq!(whole.len(), sample_frames().len() - 2);
    assert!(whole.iter().all(Result::is_ok));
    for split in 0..=wire.len() {
        let mut decoder = Decoder::new();
        let mut got = Vec::new();
        decoder.feed_all::<DeviceMessage>(&wire[..split], |r| got.push(r));
        assert!(decoder.buffered() < MAX_FRAME_LEN);
        decoder.feed_all::<DeviceMessage>(&wire[split..], |r| got.push(r));
        assert_eq!(got, whole, "split at {split}");
    }
    // One byte at a time.
    let mut decoder = Decoder::new();
    let mut got = Vec::new();
    for b in &wire {
        decoder.feed_all::<DeviceMessage>(core::slice::from_ref(b), |r| got.push(r));
    }
    assert_eq!(got, whole);
}

#[test]
fn feed_returns_the_unread_rest() {
    let a = wire_of(1, &HostMessage::Stop);
    let b = wire_of(2, &HostMessage::Heartbeat);
    let both = [a.clone(), b.clone()].concat();
    let mut decoder = Decoder::new();
    match decoder.feed::<HostMessage>(&both) {
        FeedResult::Frame { frame, rest } => {
            assert_eq!(frame.seq, 1);
            assert_eq!(rest, &b[..]);
        }
        other => panic!("{other:?}"),
    }
    assert_eq!(decoder.feed::<HostMessage>(&a[..3]), FeedResult::Consumed);
    assert_eq!(decoder.buffered(), 3);
    decoder.reset();
    assert_eq!(decoder.buffered(), 0);
}

#[test]
fn garbage_between_frames_is_counted_and_skipped() {
    let frames = sample_frames();
    let garbage: [&[u8]; 4] = [
        // Valid COBS of this version's byte, then 2..=10: CRC wrong.
        &[0x0b, PROTOCOL_VERSION, 2, 3, 4, 5, 6, 7, 8, 9, 10, 0],
        // Not COBS: 'h' announces 103 bytes.
        b"hello world\x00",
        // No delimiter: it swallows the frame after it (one BadCobs, frame lost).
        &[0xff; 40],
        // Valid COBS of 09 09 09: version byte 9.
        &[0x04, 9, 9, 9, 0],
    ];
    let mut stream = Vec::new();
    for (i, f) in frames.iter().enumerate() {
        stream.extend_from_slice(garbage[i % garbage.len()]);
        stream.extend_from_slice(f);
        stream.extend_from_slice(b"\x00\x00");
    }
    let got = decode_all::<DeviceMessage>(&stream);
    // Frames 0 and 1 are host messages (Undecodable to a device decoder), frames 2
    // and 6 are swallowed by the unterminated garbage.
    let want = LinkCounters {
        frames_received: frames.len() as u32 - 4,
        bad_crc: 2,
        bad_cobs: 4,
        undecodable: 2,
        wrong_version: 2,
        ..LinkCounters::default()
    };
    assert_eq!(frames.len(), 8);
    assert_eq!(count(&got), want, "{got:?}");
    let received: Vec<u32> = got
        .iter()
        .filter_map(|r| r.as_ref().ok())
        .map(|d| d.seq)
        .collect();
    assert_eq!(received, [1 << 30, 99, 99, 99]);
}

#[test]
fn oversize_run_is_reported_once_then_a_good_frame_decodes() {
    let good = wire_of(9, &HostMessage::Ping { nonce: 1 });
    let mut stream = vec![0x42; 5 * MAX_FRAME_LEN];
    stream.push(0);
    stream.extend_from_slice(&good);
    let mut decoder = Decoder::new();
    let mut got = Vec::new();
    for chunk in stream.chunks(37) {
        decoder.feed_all::<HostMessage>(chunk, |r| got.push(r));
        assert!(decoder.buffered() < MAX_FRAME_LEN);
    }
    assert_eq!(
        got,
        vec![
            Err(FrameError::Oversize),
            Ok(Decoded {
                seq: 9,
                message: HostMessage::Ping { nonce: 1 }
            })
        ]
    );
}

#[test]
fn oversize_boundary_is_exactly_max_frame_len() {
    // MAX_FRAME_LEN - 1 bytes and the delimiter: a full-size frame, not oversize,
    // so it gets as far as COBS (its last code byte, 0x42, promises 65 bytes and
    // only 54 follow).
    let mut fits = vec![0x42; MAX_FRAME_LEN - 1];
    fits.push(0);
    assert_eq!(
        decode_all::<HostMessage>(&fits),
        vec![Err(FrameError::BadCobs)]
    );
    let mut over = vec![0x42; MAX_FRAME_LEN];
    over.push(0);
    assert_eq!(
        decode_all::<HostMessage>(&over),
        vec![Err(FrameError::Oversize)]
    );
}

#[test]
fn wrong_version_is_reported_with_the_version_seen() {
    // Another version with a CRC valid under this fingerprint, and under another one.
    let other = PROTOCOL_VERSION + 1;
    for fingerprint in [SCHEMA_FINGERPRINT, 0x1234_5678] {
        let wire = wrap_raw(&[other, 0x05, 0x07], fingerprint);
        assert_eq!(
            decode_all::<HostMessage>(&wire),
            vec![Err(FrameError::WrongVersion { got: other })]
        );
    }
    // The right version and a CRC from another fingerprint: a schema mismatch.
    let wire = wrap_raw(&[PROTOCOL_VERSION, 0x05, 0x07], 0x1234_5678);
    assert_eq!(
        decode_all::<HostMessage>(&wire),
        vec![Err(FrameError::BadCrc)]
    );
}

#[test]
fn valid_crc_with_undecodable_payload_is_undecodable() {
    let v = PROTOCOL_VERSION;
    let cases: [&[u8]; 7] = [
        // Variant index 10 does not exist.
        &[v, 0x05, 10],
        // Heartbeat followed by a stray byte.
        &[v, 0x05, 7, 0x00],
        // Ping without its nonce.
        &[v, 0x05, 1],
        // A sequence number varint longer than 5 bytes.
        &[v, 0xff, 0xff, 0xff, 0xff, 0xff, 0x01, 7],
        // Brake with variant index 2.
        &[v, 0x05, 4, 2],
        // Hello with a u16 varint overflowing 16 bits.
        &[v, 0x05, 0, 0xff, 0xff, 0x04],
        // Nothing after the version byte but the CRC.
        &[v, 0x80],
    ];
    for body in cases {
        let wire = wrap_raw(body, SCHEMA_FINGERPRINT);
        assert_eq!(
            decode_all::<HostMessage>(&wire),
            vec![Err(FrameError::Undecodable)],
            "{body:02x?}"
        );
    }
    // Device side: a batch longer than TELEMETRY_BATCH_MAX, bad UTF-8, bool 2.
    let mut batch = vec![v, 0x05, 4, TELEMETRY_BATCH_MAX as u8 + 1];
    for _ in 0..=TELEMETRY_BATCH_MAX {
        batch.extend_from_slice(&postcard::to_allocvec(&Sample::default()).unwrap());
    }
    let mut hello_ack = vec![v, 0x05, 0, 0x05, 1, 0x01, 1, 0xff, 0];
    hello_ack.extend_from_slice(&[0; 16 + 1 + 16]);
    let mut status = vec![v, 0x05, 6, 0x05, 0, 0, 2, 0];
    status.extend_from_slice(&[0; 9]);
    for body in [batch, hello_ack, status] {
        let wire = wrap_raw(&body, SCHEMA_FINGERPRINT);
        assert_eq!(
            decode_all::<DeviceMessage>(&wire),
            vec![Err(FrameError::Undecodable)],
            "{body:02x?}"
        );
    }
}

#[test]
fn invalid_cobs_is_bad_cobs() {
    // A code byte pointing past the end of the frame.
    assert_eq!(
        decode_all::<HostMessage>(&[0x09, 0x01, 0x02, 0x00]),
        vec![Err(FrameError::BadCobs)]
    );
}

#[test]
fn repeated_delimiters_are_not_frames() {
    assert!(decode_all::<HostMessage>(&[0; 64]).is_empty());
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(256))]

    /// Arbitrary bytes in arbitrary chunks never panic, never grow the buffer past
    /// one frame, and a delimiter then a good frame always brings the decoder back.
    #[test]
    fn arbitrary_bytes_never_panic_and_resync(
        noise in proptest::collection::vec(any::<u8>(), 0..2048),
        chunk in 1usize..300,
        message in device_message(),
    ) {
        let good = wire_of(77, &message);
        let mut stream = noise.clone();
        stream.push(0);
        stream.extend_from_slice(&good);
        let mut device = Decoder::new();
        let mut host = Decoder::new();
        let mut got = Vec::new();
        for piece in stream.chunks(chunk) {
            device.feed_all::<DeviceMessage>(piece, |r| got.push(r));
            host.feed_all::<HostMessage>(piece, |_| {});
            prop_assert!(device.buffered() < MAX_FRAME_LEN);
            prop_assert!(host.buffered() < MAX_FRAME_LEN);
        }
        prop_assert_eq!(got.last(), Some(&Ok(Decoded { seq: 77, message })));
        prop_assert_eq!(device.buffered(), 0);
    }
}
