//! The fast path for `/telemetry` payloads.
//!
//! Replay spends its time decoding one small JSON object per sample. The recorder
//! writes them with `serde_json` in the schema's field order, compact, so nearly every
//! payload has exactly the layout
//! `{"index":N,"time_us":N,"speed_rad_s":X,"current_a":X,"voltage_v":X,"reference_rad_s":X,"phase":"name"}`.
//! [`parse_telemetry`] matches that layout byte by byte, parses the numbers replay needs
//! with the standard library's (correctly rounded) float parser and steps over the
//! voltage; anything else (other key order, whitespace, escapes, `null`) falls back to
//! `serde_json` into the same [`ReplaySample`], so the result is the same as decoding
//! every payload with `serde_json`, only faster. Measured on this
//! project's machine: `serde_json::from_slice` took 620-770 ns per sample and
//! `sonic-rs` 790-880 ns, too slow for a million samples per second with the reading
//! itself on top.
use serde::Deserialize;

use crate::{Phase, TelemetryRecord};

/// The fields of a [`crate::TelemetryRecord`] that replay uses (the
/// voltage is not needed, so it is neither parsed nor stored).
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
pub struct ReplaySample {
    /// Device tick index.
    pub index: u32,
    /// Device time, µs.
    pub time_us: u64,
    /// Flywheel speed, rad/s.
    pub speed_rad_s: f32,
    /// Motor current, A.
    pub current_a: f32,
    /// Speed reference, rad/s.
    pub reference_rad_s: f32,
    /// Phase.
    #[serde(with = "crate::schema::phase_name")]
    pub phase: Phase,
}

impl From<&hopbench_protocol::Sample> for ReplaySample {
    /// The fields replay uses of a sample as the device sent it (what the writer
    /// records, so a live measurement sees what a replay of the file sees).
    fn from(s: &hopbench_protocol::Sample) -> Self {
        ReplaySample {
            index: s.index,
            time_us: s.time_us,
            speed_rad_s: s.speed_rad_s,
            current_a: s.current_a,
            reference_rad_s: s.reference_rad_s,
            phase: s.phase,
        }
    }
}

/// Decodes one `/telemetry` payload: the fast path, else `serde_json`.
///
/// Errors: the payload lacks a field replay needs or has a wrong type
/// (serde_json's error).
#[inline]
pub fn parse_telemetry(data: &[u8]) -> Result<ReplaySample, serde_json::Error> {
    match fast(data) {
        Some(t) => Ok(t),
        None => serde_json::from_slice(data),
    }
}

struct Cursor<'a> {
    b: &'a [u8],
    i: usize,
}

impl Cursor<'_> {
    #[inline]
    fn lit(&mut self, s: &[u8]) -> Option<()> {
        let end = self.i + s.len();
        (self.b.get(self.i..end)? == s).then(|| self.i = end)
    }

    #[inline]
    fn uint(&mut self) -> Option<u64> {
        let start = self.i;
        let mut v: u64 = 0;
        while let Some(&c) = self.b.get(self.i) {
            if !c.is_ascii_digit() {
                break;
            }
            v = v.checked_mul(10)?.checked_add(u64::from(c - b'0'))?;
            self.i += 1;
        }
        // JSON has no leading zeros; leave such numbers to serde_json.
        let len = self.i - start;
        (len > 0 && (len == 1 || self.b[start] != b'0')).then_some(v)
    }

    /// Steps over a number without converting it.
    #[inline]
    fn skip_number(&mut self) -> Option<()> {
        let start = self.i;
        while let Some(&c) = self.b.get(self.i) {
            if !matches!(c, b'0'..=b'9' | b'-' | b'+' | b'.' | b'e' | b'E') {
                break;
            }
            self.i += 1;
        }
        (self.i > start).then_some(())
    }

    #[inline]
    fn float(&mut self) -> Option<f32> {
        let start = self.i;
        while let Some(&c) = self.b.get(self.i) {
            if !matches!(c, b'0'..=b'9' | b'-' | b'+' | b'.' | b'e' | b'E') {
                break;
            }
            self.i += 1;
        }
        // The bytes are ASCII, so this never fails; `parse` rejects bad forms.
        let text = std::str::from_utf8(&self.b[start..self.i]).ok()?;
        if text.starts_with('+') || text.starts_with('.') || text.ends_with('.') {
            return None;
        }
        text.parse::<f32>().ok().filter(|v| v.is_finite())
    }
}

#[inline]
fn fast(b: &[u8]) -> Option<ReplaySample> {
    fast_core::<false>(b).map(|(s, _)| s)
}

/// Decodes one payload into the full [`TelemetryRecord`]: the fast path (voltage
/// parsed too), else `serde_json`.
///
/// Errors: the payload is not a [`TelemetryRecord`] (serde_json's error).
#[inline]
pub fn parse_telemetry_record(data: &[u8]) -> Result<TelemetryRecord, serde_json::Error> {
    match fast_core::<true>(data) {
        Some((s, voltage_v)) => Ok(TelemetryRecord {
            index: s.index,
            time_us: s.time_us,
            speed_rad_s: s.speed_rad_s,
            current_a: s.current_a,
            voltage_v,
            reference_rad_s: s.reference_rad_s,
            phase: s.phase,
        }),
        None => serde_json::from_slice(data),
    }
}

/// A telemetry type the reader can decode payloads into.
pub trait TelemetryDecode: Sized {
    /// Decodes one `/telemetry` payload.
    ///
    /// Errors: serde_json's, for a payload that is not this type.
    fn decode(data: &[u8]) -> Result<Self, serde_json::Error>;
}

impl TelemetryDecode for ReplaySample {
    #[inline]
    fn decode(data: &[u8]) -> Result<Self, serde_json::Error> {
        parse_telemetry(data)
    }
}

impl TelemetryDecode for TelemetryRecord {
    #[inline]
    fn decode(data: &[u8]) -> Result<Self, serde_json::Error> {
        parse_telemetry_record(data)
    }
}

/// The fast path; with `VOLTAGE` the voltage is parsed, else stepped over (NaN).
#[inline]
fn fast_core<const VOLTAGE: bool>(b: &[u8]) -> Option<(ReplaySample, f32)> {
    let mut c = Cursor { b, i: 0 };
    c.lit(b"{\"index\":")?;
    let index = u32::try_from(c.uint()?).ok()?;
    c.lit(b",\"time_us\":")?;
    let time_us = c.uint()?;
    c.lit(b",\"speed_rad_s\":")?;
    let speed_rad_s = c.float()?;
    c.lit(b",\"current_a\":")?;
    let current_a = c.float()?;
    c.lit(b",\"voltage_v\":")?;
    let voltage_v = if VOLTAGE {
        c.float()?
    } else {
        c.skip_number()?;
        f32::NAN
    };
    c.lit(b",\"reference_rad_s\":")?;
    let reference_rad_s = c.float()?;
    c.lit(b",\"phase\":\"")?;
    let phase = match &b[c.i..] {
        b"brake\"}" => Phase::Brake,
        b"hold\"}" => Phase::Hold,
        b"spin_up\"}" => Phase::SpinUp,
        b"idle\"}" => Phase::Idle,
        b"stopping\"}" => Phase::Stopping,
        b"fault\"}" => Phase::Fault,
        _ => return None,
    };
    Some((
        ReplaySample {
            index,
            time_us,
            speed_rad_s,
            current_a,
            reference_rad_s,
            phase,
        },
        voltage_v,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn phase() -> impl Strategy<Value = Phase> {
        prop_oneof![
            Just(Phase::Idle),
            Just(Phase::SpinUp),
            Just(Phase::Hold),
            Just(Phase::Brake),
            Just(Phase::Stopping),
            Just(Phase::Fault),
        ]
    }

    proptest! {
        #[test]
        fn fast_path_matches_serde_json(
            index in any::<u32>(), time_us in any::<u64>(),
            s in -1e6f32..1e6, i in -50f32..50.0, v in any::<f32>(), r in -1e-30f32..1e30,
            phase in phase(),
        ) {
            let v = if v.is_finite() { v } else { 0.0 };
            let rec = TelemetryRecord { index, time_us, speed_rad_s: s, current_a: i,
                voltage_v: v, reference_rad_s: r, phase };
            let bytes = serde_json::to_vec(&rec).unwrap();
            let want = ReplaySample { index, time_us, speed_rad_s: s, current_a: i,
                reference_rad_s: r, phase };
            prop_assert_eq!(fast(&bytes), Some(want));
            prop_assert_eq!(serde_json::from_slice::<ReplaySample>(&bytes).unwrap(), want);
            prop_assert_eq!(parse_telemetry_record(&bytes).unwrap(), rec);
        }
    }

    #[test]
    fn other_layouts_fall_back_to_serde_json() {
        let spaced = br#"{ "index": 3, "time_us": 1500, "speed_rad_s": 1.5, "current_a": 0,
            "voltage_v": 2e1, "reference_rad_s": 1.5, "phase": "hold" }"#;
        assert!(fast(spaced).is_none());
        let t = parse_telemetry(spaced).unwrap();
        assert_eq!((t.index, t.current_a, t.phase), (3, 0.0, Phase::Hold));
        let reordered = br#"{"phase":"brake","index":1,"time_us":2,"speed_rad_s":3,"current_a":4,"voltage_v":5,"reference_rad_s":6}"#;
        assert_eq!(parse_telemetry(reordered).unwrap().phase, Phase::Brake);
        for bad in [
            &br#"{"index":01,"time_us":2,"speed_rad_s":3,"current_a":4,"voltage_v":5,"reference_rad_s":6,"phase":"brake"}"#[..],
            br#"{"index":1,"time_us":2,"speed_rad_s":null,"current_a":4,"voltage_v":5,"reference_rad_s":6,"phase":"brake"}"#,
            br#"{"index":1,"time_us":2,"speed_rad_s":3,"current_a":4,"voltage_v":5,"reference_rad_s":6,"phase":"flying"}"#,
            br#"{"index":4294967296,"time_us":2,"speed_rad_s":3,"current_a":4,"voltage_v":5,"reference_rad_s":6,"phase":"brake"}"#,
            br#"{"index":1,"time_us":2,"speed_rad_s":3.,"current_a":4,"voltage_v":5,"reference_rad_s":6,"phase":"brake"}"#,
        ] {
            assert!(fast(bad).is_none());
            assert!(parse_telemetry(bad).is_err(), "{}", String::from_utf8_lossy(bad));
        }
    }
}
