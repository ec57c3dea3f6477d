//! The framed codec of the host link: whole wire frames over any byte stream.
//!
//! [`FrameCodec`] adapts the protocol's streaming [`Decoder`] to tokio-util's
//! [`Decoder`](tokio_util::codec::Decoder) and [`Encoder`](tokio_util::codec::Encoder)
//! traits. Decoding yields one `Result<Decoded<DeviceMessage>, FrameError>` per frame
//! so that a malformed frame is reported (and counted in [`FrameCodec::counters`])
//! instead of ending the stream; the next frame decodes normally.
use bytes::{Buf, BytesMut};
use hopbench_protocol::{
    encode_frame, Decoded, Decoder, DeviceMessage, EncodeError, FeedResult, FrameError,
    HostMessage, LinkCounters, SeqTracker, MAX_FRAME_LEN,
};

/// Why a frame could not be written.
#[derive(Debug, thiserror::Error)]
pub enum CodecError {
    /// The message does not fit in a frame.
    #[error("cannot frame message: {0}")]
    Encode(#[from] EncodeError),
    /// The underlying stream failed.
    #[error("link I/O error: {0}")]
    Io(#[from] std::io::Error),
}

/// Frames host messages out and device messages in, counting what it sees.
#[derive(Debug, Default)]
pub struct FrameCodec {
    decoder: Decoder,
    counters: LinkCounters,
    seq: SeqTracker,
}

impl FrameCodec {
    /// A codec with zeroed counters.
    pub fn new() -> Self {
        Self::default()
    }

    /// Host-side link counters: frames received, every rejection by cause, sequence
    /// gaps of the device's frames and frames sent.
    pub fn counters(&self) -> &LinkCounters {
        &self.counters
    }

    /// Forgets any partial frame and the device's sequence position (reconnect).
    pub fn reset(&mut self) {
        self.decoder.reset();
        self.seq.reset();
    }
}

impl tokio_util::codec::Decoder for FrameCodec {
    type Item = Result<Decoded<DeviceMessage>, FrameError>;
    type Error = std::io::Error;

    fn decode(&mut self, src: &mut BytesMut) -> Result<Option<Self::Item>, Self::Error> {
        if src.is_empty() {
            return Ok(None);
        }
        let (item, consumed) = match self.decoder.feed::<DeviceMessage>(&src[..]) {
            FeedResult::Consumed => (None, src.len()),
            FeedResult::Frame { frame, rest } => (Some(Ok(frame)), src.len() - rest.len()),
            FeedResult::Error { error, rest } => (Some(Err(error)), src.len() - rest.len()),
        };
        src.advance(consumed);
        match &item {
            Some(Ok(frame)) => {
                self.counters.frames_received = self.counters.frames_received.wrapping_add(1);
                let gap = self.seq.observe(frame.seq);
                self.counters.sequence_gaps = self.counters.sequence_gaps.wrapping_add(gap);
            }
            Some(Err(e)) => self.counters.count_error(*e),
            None => {}
        }
        Ok(item)
    }
}

impl tokio_util::codec::Encoder<(u32, &HostMessage)> for FrameCodec {
    type Error = CodecError;

    fn encode(
        &mut self,
        (seq, message): (u32, &HostMessage),
        dst: &mut BytesMut,
    ) -> Result<(), Self::Error> {
        let mut buf = [0u8; MAX_FRAME_LEN];
        let n = encode_frame(seq, message, &mut buf)?;
        dst.extend_from_slice(&buf[..n]);
        self.counters.frames_sent = self.counters.frames_sent.wrapping_add(1);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use hopbench_protocol::frame::encode_frame_vec;
    use tokio_util::codec::{Decoder as _, Encoder as _};

    #[test]
    fn decodes_frames_in_any_chunking_and_counts_errors() {
        let mut codec = FrameCodec::new();
        let mut wire = Vec::new();
        wire.extend(encode_frame_vec(7, &DeviceMessage::Ack { seq: 1 }).unwrap());
        let mut bad = encode_frame_vec(8, &DeviceMessage::Ack { seq: 2 }).unwrap();
        bad[2] ^= 0x40;
        wire.extend(bad);
        wire.extend(encode_frame_vec(10, &DeviceMessage::Ack { seq: 3 }).unwrap());
        let mut out = Vec::new();
        let mut buf = BytesMut::new();
        for chunk in wire.chunks(3) {
            buf.extend_from_slice(chunk);
            while let Some(item) = codec.decode(&mut buf).unwrap() {
                out.push(item);
            }
        }
        assert_eq!(out.len(), 3);
        assert_eq!(
            out[0].as_ref().unwrap().message,
            DeviceMessage::Ack { seq: 1 }
        );
        assert!(out[1].is_err(), "corrupted frame is reported, not dropped");
        assert_eq!(out[2].as_ref().unwrap().seq, 10);
        let c = codec.counters();
        assert_eq!(c.frames_received, 2);
        assert_eq!(c.rejected(), 1);
        assert_eq!(c.sequence_gaps, 2, "seq 8 was bad and 9 never came");
    }

    #[test]
    fn encodes_whole_frames_and_counts_them() {
        let mut codec = FrameCodec::new();
        let mut dst = BytesMut::new();
        codec
            .encode((5, &HostMessage::Heartbeat), &mut dst)
            .unwrap();
        assert_eq!(dst.last(), Some(&0));
        let (seq, msg): (u32, HostMessage) = {
            let mut d = Decoder::new();
            match d.feed::<HostMessage>(&dst) {
                FeedResult::Frame { frame, .. } => (frame.seq, frame.message),
                other => panic!("not a frame: {other:?}"),
            }
        };
        assert_eq!((seq, msg), (5, HostMessage::Heartbeat));
        assert_eq!(codec.counters().frames_sent, 1);
    }
}
