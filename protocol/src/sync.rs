//! Sync points: where a device that runs its clock flat out (the mock) waits for the
//! host, so that every command takes effect at a tick fixed by the device's own
//! history and a run with the same seed is the same bit for bit however fast or
//! slow the host is. The device and the host session both follow these rules; a
//! board running in real time ignores them (it never waits).
//!
//! The device stops its clock, after sending them, at
//! - every event ([`DeviceMessage::Event`]);
//! - every reply to a request other than a Heartbeat or a Ping;
//! - the telemetry batch holding a checkpoint sample ([`is_checkpoint_tick`]).
//!
//! A sync point ends at the host's next frame other than a Heartbeat; a Ping ends
//! it only if its nonce is at least the sequence number of the device's frame that
//! made it (the event, the reply, the checkpoint's telemetry; the latest, if several
//! went out together) ([`ping_ends_sync_point`]), so a late Ping cannot end a later
//! one, and frames queued after that one (a Heartbeat's Ack) need not be read. The
//! host answers each sync point with its next command or, if it has none, a Ping.
use crate::{DeviceMessage, HostMessage, TelemetryBatch};

/// Least device ticks between two checkpoint samples (0.1 s at 2 kHz).
pub const CHECKPOINT_MIN_TICKS: u64 = 200;

/// Device ticks between two checkpoint samples at `decimation`: the smallest
/// multiple of the decimation of at least [`CHECKPOINT_MIN_TICKS`], so that every
/// checkpoint tick is also a telemetry sample.
pub fn checkpoint_ticks(decimation: u16) -> u64 {
    let d = decimation.max(1) as u64;
    d * CHECKPOINT_MIN_TICKS.div_ceil(d)
}

/// Whether the sample taken at `tick` is a checkpoint at `decimation`.
pub fn is_checkpoint_tick(tick: u64, decimation: u16) -> bool {
    tick % checkpoint_ticks(decimation) == 0
}

/// Whether a telemetry batch holds a checkpoint sample.
pub fn batch_holds_checkpoint(batch: &TelemetryBatch, decimation: u16) -> bool {
    batch
        .samples
        .iter()
        .any(|s| is_checkpoint_tick(u64::from(s.index), decimation))
}

/// Whether the device waits after answering `request`.
pub fn request_is_sync_point(request: &HostMessage) -> bool {
    !matches!(request, HostMessage::Heartbeat | HostMessage::Ping { .. })
}

/// Whether the device waits after sending `msg` unasked (an event, or the
/// telemetry batch holding a checkpoint sample). Replies are sync points by
/// [`request_is_sync_point`] of the request they answer.
pub fn unsolicited_is_sync_point(msg: &DeviceMessage, decimation: u16) -> bool {
    match msg {
        DeviceMessage::Event(_) => true,
        DeviceMessage::Telemetry(batch) => batch_holds_checkpoint(batch, decimation),
        _ => false,
    }
}

/// Whether a Ping with `nonce` ends the sync point made by the device's frame
/// `sync_seq` (`None`: no sync point is open, so any Ping counts).
pub fn ping_ends_sync_point(nonce: u32, sync_seq: Option<u32>) -> bool {
    sync_seq.is_none_or(|s| nonce.wrapping_sub(s) < 1 << 31)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn checkpoints_are_multiples_of_the_decimation_of_at_least_200_ticks() {
        assert_eq!(checkpoint_ticks(0), 200);
        assert_eq!(checkpoint_ticks(1), 200);
        assert_eq!(checkpoint_ticks(8), 200);
        assert_eq!(checkpoint_ticks(7), 203);
        assert_eq!(checkpoint_ticks(300), 300);
        assert!(is_checkpoint_tick(0, 7) && is_checkpoint_tick(406, 7));
        assert!(!is_checkpoint_tick(200, 7));
    }

    #[test]
    fn a_ping_ends_a_sync_point_only_when_it_has_seen_the_frame_before_it() {
        assert!(ping_ends_sync_point(5, None));
        assert!(ping_ends_sync_point(5, Some(5)));
        assert!(ping_ends_sync_point(6, Some(5)));
        assert!(!ping_ends_sync_point(4, Some(5)));
        // Wrapping sequence numbers.
        assert!(ping_ends_sync_point(2, Some(u32::MAX)));
        assert!(!ping_ends_sync_point(u32::MAX, Some(2)));
    }

    #[test]
    fn heartbeats_and_pings_make_no_sync_point() {
        assert!(!request_is_sync_point(&HostMessage::Heartbeat));
        assert!(!request_is_sync_point(&HostMessage::Ping { nonce: 1 }));
        assert!(request_is_sync_point(&HostMessage::GetStatus));
        assert!(request_is_sync_point(&HostMessage::Stop));
    }
}
