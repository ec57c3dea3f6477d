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
//!
//! The writing side is [`write_telemetry`]: the same bytes as `serde_json::to_writer`
//! of a [`TelemetryRecord`] (the same `zmij` shortest float and `itoa` integer
//! formatting, `null` for a non-finite float), without serde's per-field dispatch, on
//! the recorder's hot path (one call per control sample).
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

/// Appends the `/telemetry` payload of `r` to `out`: byte for byte what
/// `serde_json::to_writer(out, r)` writes (checked by this module's tests), faster.
#[inline]
pub fn write_telemetry(out: &mut Vec<u8>, r: &TelemetryRecord) {
    let mut ints = itoa::Buffer::new();
    let mut floats = zmij::Buffer::new();
    let mut float = |out: &mut Vec<u8>, v: f32| {
        if v.is_finite() {
            out.extend_from_slice(floats.format_finite(v).as_bytes());
        } else {
            // serde_json's rendering of NaN and infinities.
            out.extend_from_slice(b"null");
        }
    };
    out.extend_from_slice(b"{\"index\":");
    out.extend_from_slice(ints.format(r.index).as_bytes());
    out.extend_from_slice(b",\"time_us\":");
    out.extend_from_slice(ints.format(r.time_us).as_bytes());
    out.extend_from_slice(b",\"speed_rad_s\":");
    float(out, r.speed_rad_s);
    out.extend_from_slice(b",\"current_a\":");
    float(out, r.current_a);
    out.extend_from_slice(b",\"voltage_v\":");
    float(out, r.voltage_v);
    out.extend_from_slice(b",\"reference_rad_s\":");
    float(out, r.reference_rad_s);
    out.extend_from_slice(b",\"phase\":\"");
    // Phase names are snake-case ASCII: nothing to escape.
    out.extend_from_slice(r.phase.name().as_bytes());
    out.extend_from_slice(b"\"}");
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

    /// A JSON number as the nearest f32 (correctly rounded, as `str::parse`), or
    /// `None` for what JSON does not allow (a leading `+` or `.`, a trailing `.`, a
    /// leading zero before a digit) and for a non-finite result.
    ///
    /// The digits are read into an integer mantissa and a decimal exponent; when the
    /// mantissa is below 2^53 and the exponent within ±22 (everything the recorder
    /// writes: at most 9 significant digits), one exact multiplication or division
    /// by a power of ten gives the nearest f64 (Clinger's fast path), which rounds to
    /// the nearest f32 unless it lies exactly halfway between two f32 values; that
    /// case, and every other number, goes through `str::parse::<f32>`.
    #[inline]
    fn float(&mut self) -> Option<f32> {
        let b = self.b;
        let start = self.i;
        let mut i = start;
        let neg = b.get(i) == Some(&b'-');
        i += usize::from(neg);
        let mut m: u64 = 0;
        let mut sig = 0u32; // significant digits in m
        let mut exp: i32 = 0;
        let int_start = i;
        while let Some(&c) = b.get(i).filter(|c| c.is_ascii_digit()) {
            m = m.wrapping_mul(10).wrapping_add(u64::from(c - b'0'));
            sig += u32::from(m != 0);
            i += 1;
        }
        let int_len = i - int_start;
        if int_len == 0 || (int_len > 1 && b[int_start] == b'0') {
            return None;
        }
        if b.get(i) == Some(&b'.') {
            i += 1;
            let frac_start = i;
            while let Some(&c) = b.get(i).filter(|c| c.is_ascii_digit()) {
                m = m.wrapping_mul(10).wrapping_add(u64::from(c - b'0'));
                sig += u32::from(m != 0);
                exp -= 1;
                i += 1;
            }
            if i == frac_start {
                return None;
            }
        }
        if matches!(b.get(i), Some(b'e' | b'E')) {
            i += 1;
            let eneg = b.get(i) == Some(&b'-');
            i += usize::from(matches!(b.get(i), Some(b'-' | b'+')));
            let exp_start = i;
            let mut e: i32 = 0;
            while let Some(&c) = b.get(i).filter(|c| c.is_ascii_digit()) {
                e = e.saturating_mul(10).saturating_add(i32::from(c - b'0'));
                i += 1;
            }
            if i == exp_start {
                return None;
            }
            exp = exp.saturating_add(if eneg { -e } else { e });
        }
        self.i = i;
        if sig <= 15 {
            if m == 0 {
                return Some(if neg { -0.0 } else { 0.0 });
            }
            if let Some(v) = clinger(m, exp) {
                return Some(if neg { -v } else { v });
            }
        }
        // The bytes are ASCII digits, signs, points and exponents: valid UTF-8.
        let text = std::str::from_utf8(&b[start..i]).ok()?;
        text.parse::<f32>().ok().filter(|v| v.is_finite())
    }
}

/// Powers of ten exactly representable in f64.
const POW10: [f64; 23] = [
    1e0, 1e1, 1e2, 1e3, 1e4, 1e5, 1e6, 1e7, 1e8, 1e9, 1e10, 1e11, 1e12, 1e13, 1e14, 1e15, 1e16,
    1e17, 1e18, 1e19, 1e20, 1e21, 1e22,
];

/// The f32 nearest `m * 10^exp` (`m` > 0, below 10^15), when the fast path decides
/// it; `None` when `str::parse` must (exponent out of range, a tie, out of range).
#[inline]
fn clinger(m: u64, exp: i32) -> Option<f32> {
    let p = *POW10.get(exp.unsigned_abs() as usize)?;
    // m < 2^53 and p exact: one correctly rounded operation gives the f64 nearest
    // the decimal.
    let v = if exp >= 0 { m as f64 * p } else { m as f64 / p };
    let f = v as f32;
    let fd = f64::from(f);
    if fd != v {
        // Rounding v to f32 is the decimal's rounding unless v is the midpoint of
        // the two f32 values around it (then the decimal may lie on either side).
        let other = if v > fd {
            f32::from_bits(f.to_bits() + 1)
        } else {
            f32::from_bits(f.to_bits() - 1)
        };
        if (fd + f64::from(other)) * 0.5 == v {
            return None;
        }
    }
    f.is_finite().then_some(f)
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

    fn any_f32() -> impl Strategy<Value = f32> {
        prop_oneof![
            any::<f32>(),
            Just(f32::NAN),
            Just(f32::INFINITY),
            Just(f32::NEG_INFINITY),
            Just(-0.0f32),
            Just(f32::MIN_POSITIVE),
            -1e3f32..1e3,
        ]
    }

    proptest! {
        #[test]
        fn the_writer_writes_what_serde_json_writes(
            index in any::<u32>(), time_us in any::<u64>(),
            s in any_f32(), i in any_f32(), v in any_f32(), r in any_f32(),
            phase in phase(),
        ) {
            let rec = TelemetryRecord { index, time_us, speed_rad_s: s, current_a: i,
                voltage_v: v, reference_rad_s: r, phase };
            let mut ours = b"kept".to_vec();
            write_telemetry(&mut ours, &rec);
            let mut theirs = b"kept".to_vec();
            serde_json::to_writer(&mut theirs, &rec).unwrap();
            prop_assert_eq!(String::from_utf8(ours).unwrap(), String::from_utf8(theirs).unwrap());
        }
    }

    #[test]
    fn the_writer_names_every_phase_and_writes_null_for_a_non_finite_float() {
        for phase in Phase::ALL {
            let rec = TelemetryRecord {
                index: 1,
                time_us: 2,
                speed_rad_s: f32::NAN,
                current_a: 0.5,
                voltage_v: -3.0,
                reference_rad_s: 1e-7,
                phase,
            };
            let mut out = Vec::new();
            write_telemetry(&mut out, &rec);
            let want = format!(
                "{{\"index\":1,\"time_us\":2,\"speed_rad_s\":null,\"current_a\":0.5,\
                 \"voltage_v\":-3.0,\"reference_rad_s\":1e-7,\"phase\":\"{}\"}}",
                phase.name()
            );
            assert_eq!(String::from_utf8(out).unwrap(), want);
        }
    }

    fn parse_float(text: &str) -> Option<f32> {
        let mut c = Cursor {
            b: text.as_bytes(),
            i: 0,
        };
        let v = c.float();
        assert_eq!(c.i, text.len(), "{text}: stopped at {}", c.i);
        v
    }

    proptest! {
        #[test]
        fn the_float_parser_rounds_as_the_standard_library(
            bits in any::<u32>(), digits in 1usize..12, wide in any::<f64>(),
        ) {
            let x = f32::from_bits(bits);
            prop_assume!(x.is_finite());
            let mut texts = vec![
                zmij::Buffer::new().format_finite(x).to_string(),
                format!("{:.*e}", digits - 1, x),
                format!("{x:?}"),
            ];
            // The decimal closest to the midpoint between x and its neighbour: where
            // rounding to f64 first could round twice.
            let up = f32::from_bits(bits.wrapping_add(1));
            if up.is_finite() && x.is_sign_positive() {
                texts.push(format!("{}", (f64::from(x) + f64::from(up)) / 2.0));
            }
            if wide.is_finite() {
                texts.push(format!("{wide:e}"));
                texts.push(format!("{:.*}", digits, wide / 1e300));
            }
            for t in texts {
                let want = t.parse::<f32>().ok().filter(|v| v.is_finite());
                let got = parse_float(&t);
                prop_assert_eq!(got.map(f32::to_bits), want.map(f32::to_bits), "{}", t);
            }
        }
    }

    #[test]
    fn the_float_parser_takes_json_numbers_only() {
        for (text, want) in [
            ("0", Some(0.0)),
            ("-0", Some(-0.0)),
            ("0.5", Some(0.5)),
            ("-12.25e1", Some(-122.5)),
            ("1E+2", Some(100.0)),
            ("0.000001", Some(1e-6)),
            ("123456789012345678901234567890", Some(1.2345679e29)),
            ("1e39", None),
            ("+1", None),
            (".5", None),
            ("1.", None),
            ("01", None),
            ("1e", None),
            ("-", None),
        ] {
            let mut c = Cursor {
                b: text.as_bytes(),
                i: 0,
            };
            let got = c.float();
            assert_eq!(
                got.map(f32::to_bits),
                want.map(f32::to_bits),
                "{text}: {got:?}"
            );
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
