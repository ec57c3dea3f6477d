//! The schema fingerprint: a constant that changes whenever a wire type changes.
//!
//! It is the CRC-32/ISO-HDLC of a canonical text: the protocol version, the
//! capacities that bound the wire types ([`TELEMETRY_BATCH_MAX`], [`VERSION_STR_MAX`],
//! [`MAX_FRAME_LEN`]; postcard-schema does not record heapless capacities) and the
//! `Debug` rendering of the postcard-schema descriptions of [`HostMessage`] and
//! [`DeviceMessage`] (names, field order and types of every message, recursively).
//! The constant is written out so that both ends agree at compile time; the test
//! below recomputes it from the types and fails when they changed without it.

use core::fmt::Write;

use postcard_schema::Schema;

use crate::frame::{CRC, MAX_FRAME_LEN, PROTOCOL_VERSION};
use crate::message::{DeviceMessage, HostMessage, TELEMETRY_BATCH_MAX, VERSION_STR_MAX};

/// Fingerprint of the current message definitions; seeds every frame's CRC and is
/// reported in [`crate::HelloAck::schema_fingerprint`].
pub const SCHEMA_FINGERPRINT: u32 = 0x1a4b_fb54;

/// Recomputes the fingerprint from the message types (no allocation).
pub fn compute() -> u32 {
    struct CrcWriter<'a>(crc::Digest<'a, u32, crate::frame::CrcTable>);
    impl Write for CrcWriter<'_> {
        fn write_str(&mut self, s: &str) -> core::fmt::Result {
            self.0.update(s.as_bytes());
            Ok(())
        }
    }
    let mut w = CrcWriter(CRC.digest());
    // Writing into a CRC cannot fail.
    let _ = write!(
        w,
        "hopbench v{PROTOCOL_VERSION}\nTELEMETRY_BATCH_MAX={TELEMETRY_BATCH_MAX}\n\
         VERSION_STR_MAX={VERSION_STR_MAX}\nMAX_FRAME_LEN={MAX_FRAME_LEN}\n{:?}\n{:?}",
        HostMessage::SCHEMA,
        DeviceMessage::SCHEMA
    );
    w.0.finalize()
}

#[cfg(test)]
mod tests {
    #[test]
    fn fingerprint_is_up_to_date() {
        let computed = super::compute();
        assert_eq!(
            super::SCHEMA_FINGERPRINT,
            computed,
            "wire types changed: set SCHEMA_FINGERPRINT = {computed:#010x} and \
             update PROTOCOL.md (bump PROTOCOL_VERSION if the change is incompatible)"
        );
    }
}
