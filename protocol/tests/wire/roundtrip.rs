//! Every message survives encode then decode, alone and in a stream.

use hopbench_protocol::*;
use proptest::prelude::*;

use crate::strategies::{device_message, host_message};
use crate::{decode_all, wire_of};

proptest! {
    #![proptest_config(ProptestConfig::with_cases(512))]

    #[test]
    fn host_messages_round_trip(seq in any::<u32>(), message in host_message()) {
        let wire = wire_of(seq, &message);
        prop_assert!(wire.len() <= MAX_FRAME_LEN);
        prop_assert_eq!(wire.iter().position(|&b| b == 0), Some(wire.len() - 1));
        let got = decode_all::<HostMessage>(&wire);
        prop_assert_eq!(got, vec![Ok(Decoded { seq, message })]);
    }

    #[test]
    fn device_messages_round_trip(seq in any::<u32>(), message in device_message()) {
        let wire = wire_of(seq, &message);
        prop_assert!(wire.len() <= MAX_FRAME_LEN);
        prop_assert_eq!(wire.iter().position(|&b| b == 0), Some(wire.len() - 1));
        let got = decode_all::<DeviceMessage>(&wire);
        prop_assert_eq!(got, vec![Ok(Decoded { seq, message })]);
    }

    /// A stream of frames, cut into arbitrary chunks, decodes to the same frames.
    #[test]
    fn streams_round_trip_in_any_chunking(
        messages in proptest::collection::vec((any::<u32>(), device_message()), 1..6),
        cuts in proptest::collection::vec(any::<prop::sample::Index>(), 0..8),
    ) {
        let wire: Vec<u8> = messages.iter().flat_map(|(s, m)| wire_of(*s, m)).collect();
        let mut cuts: Vec<usize> = cuts.iter().map(|i| i.index(wire.len() + 1)).collect();
        cuts.push(0);
        cuts.push(wire.len());
        cuts.sort_unstable();
        let mut decoder = Decoder::new();
        let mut got = Vec::new();
        for pair in cuts.windows(2) {
            decoder.feed_all::<DeviceMessage>(&wire[pair[0]..pair[1]], |r| got.push(r));
        }
        let want: Vec<_> = messages
            .into_iter()
            .map(|(seq, message)| Ok(Decoded { seq, message }))
            .collect();
        prop_assert_eq!(got, want);
        prop_assert_eq!(decoder.buffered(), 0);
    }
}

#[test]
fn decode_raw_reads_what_encode_frame_wrote() {
    let message = HostMessage::Ping { nonce: 0xdead_beef };
    let mut wire = wire_of(42, &message);
    wire.pop();
    let n = cobs::decode_in_place(&mut wire).unwrap();
    assert_eq!(wire[0], PROTOCOL_VERSION);
    assert_eq!(decode_raw::<HostMessage>(&wire[..n]), Ok((42, message)));
}

/// `NackReason::ALL` is every reason in wire order: entry i is postcard's index i, and
/// index ALL.len() is no reason.
#[test]
fn every_nack_reason_is_listed_in_wire_order() {
    for (i, r) in NackReason::ALL.into_iter().enumerate() {
        assert_eq!(r as usize, i, "{r:?}");
        assert_eq!(postcard::from_bytes::<NackReason>(&[i as u8]), Ok(r));
    }
    assert!(postcard::from_bytes::<NackReason>(&[NackReason::ALL.len() as u8]).is_err());
}
