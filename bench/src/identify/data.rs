//! The measured series an identification fits: time, voltage, current and speed per
//! sample, with the phase each sample was taken in, gathered from recordings.
use std::collections::BTreeMap;
use std::path::Path;

use hopbench_recording::schema::{Phase, TelemetryRecord};

use super::IdentifyError;

/// Fewest consecutive sample steps, over all series, worth fitting.
pub const MIN_STEPS: usize = 20;
/// Floor of the motion threshold, rad/s: a flywheel that never turns faster than this
/// is taken as at rest whatever the noise.
pub const MIN_MOTION_RAD_S: f64 = 1.0;
/// The motion threshold is at least this many times the speed's noise level.
pub const MOTION_NOISE_FACTOR: f64 = 10.0;
/// A current at or above this fraction of the supply limit is taken as limited (the
/// margin covers the current sensor's noise).
pub const LIMIT_FRACTION: f64 = 0.97;
/// A voltage whose spread (max - min) is below this, V, is taken as constant.
pub const CONSTANT_VOLTAGE_V: f64 = 1e-3;

/// One recording's samples, in time order.
#[derive(Debug, Clone, PartialEq)]
pub struct Series {
    /// Where the samples came from (file name), for messages.
    pub source: String,
    /// Device time, µs since boot, per sample.
    pub time_us: Vec<u64>,
    /// Applied voltage u, V, held from this sample to the next.
    pub voltage_v: Vec<f64>,
    /// Measured current i, A.
    pub current_a: Vec<f64>,
    /// Measured flywheel speed omega, rad/s.
    pub speed_rad_s: Vec<f64>,
    /// Phase of each sample.
    pub phase: Vec<Phase>,
    /// Nominal step between samples, s: the control period times the decimation.
    pub step_s: f64,
    /// How the recorded speed was estimated from the encoder.
    pub speed_estimate: SpeedEstimate,
    /// The supply's current limit, A, when known: at the limit the supply sags and
    /// the recorded voltage is no longer the applied one.
    pub current_limit_a: Option<f64>,
    /// Damage in the recording the fit spans: a cut end (the rest is not fitted) or
    /// chunks the reader excluded (the fit runs across their gap), one line each.
    pub damage: Vec<String>,
}

/// How a recorded speed relates to the true one: the firmware's encoder estimator
/// ([`hopbench_firmware::estimator`]) reports the mean speed over the last `window`
/// steps, m\[k\], extrapolated over its lag of half a window when `extrapolated`:
/// `m[k] + (m[k] - m[k - window]) / 2`. The fit passes its simulated speed through the
/// same filter; a unit test holds it to the firmware's estimator.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SpeedEstimate {
    /// Steps in the counting window (1 with `extrapolated = false`: instantaneous).
    pub window: usize,
    /// Whether the mean is extrapolated over half the window.
    pub extrapolated: bool,
}

impl SpeedEstimate {
    /// An instantaneous speed measurement.
    pub const INSTANT: SpeedEstimate = SpeedEstimate {
        window: 1,
        extrapolated: false,
    };

    /// The firmware's estimator at a telemetry decimation of `decimation` (the window
    /// then spans fewer recorded steps; approximately, as the steps in between are
    /// not recorded).
    pub fn firmware(decimation: u32) -> SpeedEstimate {
        SpeedEstimate {
            window: (hopbench_firmware::estimator::WINDOW / decimation.max(1) as usize).max(1),
            extrapolated: true,
        }
    }
}

impl Series {
    /// A series from telemetry records (sorted by time here). `step_s` is the nominal
    /// sample step; `None` takes the median time difference. The speed estimate is the
    /// firmware's; set [`Series::speed_estimate`] for other sources.
    pub fn from_records(
        source: &str,
        mut records: Vec<TelemetryRecord>,
        step_s: Option<f64>,
    ) -> Result<Series, IdentifyError> {
        let bad = |reason: String| IdentifyError::Recording {
            path: source.to_string(),
            reason,
        };
        if records.len() < 2 {
            return Err(bad(format!(
                "{} telemetry samples on /telemetry; at least 2 are needed",
                records.len()
            )));
        }
        records.sort_by_key(|r| r.time_us);
        if let Some(w) = records.windows(2).find(|w| w[1].time_us == w[0].time_us) {
            return Err(bad(format!(
                "two telemetry samples at the same time {} µs (indices {} and {})",
                w[0].time_us, w[0].index, w[1].index
            )));
        }
        if let Some(r) = records.iter().find(|r| {
            !(r.speed_rad_s.is_finite() && r.current_a.is_finite() && r.voltage_v.is_finite())
        }) {
            return Err(bad(format!(
                "sample {} at {} µs has a non-finite speed, current or voltage",
                r.index, r.time_us
            )));
        }
        let step_s = match step_s {
            Some(s) if s.is_finite() && s > 0.0 => s,
            _ => {
                let mut d: Vec<u64> = records
                    .windows(2)
                    .map(|w| w[1].time_us - w[0].time_us)
                    .collect();
                d.sort_unstable();
                d[d.len() / 2] as f64 * 1e-6
            }
        };
        Ok(Series {
            source: source.to_string(),
            time_us: records.iter().map(|r| r.time_us).collect(),
            voltage_v: records.iter().map(|r| r.voltage_v as f64).collect(),
            current_a: records.iter().map(|r| r.current_a as f64).collect(),
            speed_rad_s: records.iter().map(|r| r.speed_rad_s as f64).collect(),
            phase: records.iter().map(|r| r.phase).collect(),
            step_s,
            speed_estimate: SpeedEstimate::firmware(1),
            current_limit_a: None,
            damage: Vec::new(),
        })
    }

    /// Reads the `/telemetry` channel of an MCAP recording; the nominal step is the
    /// experiment's control period times its decimation when the `/experiment` start
    /// message is present; the speed is the firmware's estimate.
    pub fn read(path: &Path) -> Result<Series, IdentifyError> {
        let source = path.display().to_string();
        let (records, start, damage) =
            read_mcap(path).map_err(|reason| IdentifyError::Recording {
                path: source.clone(),
                reason,
            })?;
        let step = start.map(|(ts, dec)| ts * f64::from(dec));
        let mut s = Series::from_records(&source, records, step)?;
        if let Some((_, dec)) = start {
            s.speed_estimate = SpeedEstimate::firmware(dec);
        }
        s.damage = damage;
        Ok(s)
    }

    /// Number of samples.
    pub fn len(&self) -> usize {
        self.time_us.len()
    }

    /// Whether the series has no samples.
    pub fn is_empty(&self) -> bool {
        self.time_us.is_empty()
    }

    /// Time of sample `k` from the first sample, s.
    pub fn t(&self, k: usize) -> f64 {
        (self.time_us[k] - self.time_us[0]) as f64 * 1e-6
    }

    /// Step from sample `k` to `k + 1`, s.
    pub fn dt(&self, k: usize) -> f64 {
        (self.time_us[k + 1] - self.time_us[k]) as f64 * 1e-6
    }

    /// Whether the step from `k` to `k + 1` is a nominal one (no lost samples).
    pub fn is_nominal_step(&self, k: usize) -> bool {
        (self.dt(k) - self.step_s).abs() <= 0.01 * self.step_s + 1.5e-6
    }

    /// Whether the bridge outputs were off from sample `k` on (phases idle and fault):
    /// the winding is then open and the electrical equation does not hold.
    pub fn outputs_off(&self, k: usize) -> bool {
        matches!(self.phase[k], Phase::Idle | Phase::Fault)
    }

    /// Whether sample `k`'s current is at the supply limit (within
    /// [`LIMIT_FRACTION`] of it).
    pub fn current_limited(&self, k: usize) -> bool {
        self.current_limit_a
            .is_some_and(|l| self.current_a[k].abs() >= LIMIT_FRACTION * l)
    }

    /// Whether the step from `k` to `k + 1` touches the supply limit: its voltage is
    /// unknown, so the current is taken as measured (the mechanical equation still
    /// holds) and the electrical equation is not used.
    pub fn current_driven_step(&self, k: usize) -> bool {
        self.current_limited(k) || self.current_limited(k + 1)
    }

    /// Samples per phase.
    pub fn phase_counts(&self) -> BTreeMap<String, usize> {
        let mut m = BTreeMap::new();
        for p in &self.phase {
            *m.entry(p.name().to_string()).or_insert(0) += 1;
        }
        m
    }
}

/// Control period (s) and telemetry decimation of an experiment.
type ControlTiming = (f64, u32);

/// A recording's telemetry, its timing and the damage read across (see [`read_mcap`]).
type McapSeries = (Vec<TelemetryRecord>, Option<ControlTiming>, Vec<String>);

/// Reads telemetry, and the control period and decimation of the `/experiment` start
/// message, from a recording through the replay's streaming reader. A file cut short
/// yields its complete part (the missing tail is not fitted) and a chunk that failed
/// its checks is left out (the fit runs across the gap), each named in the returned
/// damage lines; a telemetry message that does not decode refuses the file, naming
/// the message.
fn read_mcap(path: &Path) -> Result<McapSeries, String> {
    use hopbench_recording::reader::{read_recording, RecordItem};
    use hopbench_recording::schema::ExperimentRecord;
    let mut records = Vec::new();
    let mut start = None;
    let stats = read_recording(path, |item| match item {
        RecordItem::Telemetry(r) => records.push(r),
        RecordItem::Experiment(ExperimentRecord::Start(s)) if start.is_none() => {
            start = Some((s.sample_time_s, s.decimation.max(1)));
        }
        _ => {}
    })
    .map_err(|e| match e {
        hopbench_recording::reader::ReadError::NotMcap { .. } => {
            "not an MCAP file (it does not start with the MCAP magic)".to_string()
        }
        other => other.to_string(),
    })?;
    if let Some(first) = stats
        .first_undecodable
        .filter(|m| m.starts_with("/telemetry"))
    {
        return Err(format!("a telemetry message does not decode: {first}"));
    }
    let mut damage: Vec<String> = stats
        .excluded_chunks
        .iter()
        .map(|c| {
            format!(
                "fitted across a gap: {}",
                hopbench_recording::measurement::describe_excluded(c)
            )
        })
        .collect();
    if let Some(t) = &stats.truncation {
        damage.push(format!(
            "truncated ({}): fitted up to byte {}, the last {} bytes not read",
            t.error, t.last_good_offset, t.skipped_bytes
        ));
    }
    Ok((records, start, damage))
}

/// The series of one or more recordings, fitted together with one set of parameters.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Dataset {
    /// The series, each simulated from its own first sample.
    pub series: Vec<Series>,
}

impl Dataset {
    /// Reads every recording in `paths`.
    pub fn read<P: AsRef<Path>>(paths: &[P]) -> Result<Dataset, IdentifyError> {
        if paths.is_empty() {
            return Err(IdentifyError::NoData);
        }
        let series = paths
            .iter()
            .map(|p| Series::read(p.as_ref()))
            .collect::<Result<_, _>>()?;
        Ok(Dataset { series })
    }

    /// The dataset with the supply current limit `limit_a` (A) set on every series.
    pub fn with_current_limit(mut self, limit_a: f64) -> Dataset {
        for s in &mut self.series {
            s.current_limit_a = Some(limit_a);
        }
        self
    }

    /// Total number of samples.
    pub fn samples(&self) -> usize {
        self.series.iter().map(Series::len).sum()
    }

    /// Nominal steps (k, k+1 without lost samples), over all series.
    pub fn nominal_steps(&self) -> usize {
        self.series
            .iter()
            .map(|s| (0..s.len() - 1).filter(|&k| s.is_nominal_step(k)).count())
            .sum()
    }

    /// Robust noise level of the speed, rad/s: from the median absolute second
    /// difference, which a smooth motion barely moves (σ ≈ 1.4826 MAD / √6).
    pub fn speed_noise_rad_s(&self) -> f64 {
        let mut d2: Vec<f64> = self
            .series
            .iter()
            .flat_map(|s| {
                s.speed_rad_s
                    .windows(3)
                    .map(|w| (w[2] - 2.0 * w[1] + w[0]).abs())
                    .collect::<Vec<_>>()
            })
            .collect();
        if d2.is_empty() {
            return 0.0;
        }
        d2.sort_by(f64::total_cmp);
        1.4826 * d2[d2.len() / 2] / 6f64.sqrt()
    }

    /// Refuses data that cannot identify anything: too few samples, no motion, or a
    /// constant voltage.
    pub fn check_excitation(&self) -> Result<(), IdentifyError> {
        if self.series.is_empty() {
            return Err(IdentifyError::NoData);
        }
        let steps = self.nominal_steps();
        if steps < MIN_STEPS {
            return Err(IdentifyError::TooFewSamples {
                got: steps,
                need: MIN_STEPS,
            });
        }
        let all = || self.series.iter();
        let peak = all()
            .flat_map(|s| s.speed_rad_s.iter())
            .fold(0.0f64, |m, w| m.max(w.abs()));
        let threshold = MIN_MOTION_RAD_S.max(MOTION_NOISE_FACTOR * self.speed_noise_rad_s());
        if peak < threshold {
            return Err(IdentifyError::NoMotion {
                peak_rad_s: peak,
                threshold_rad_s: threshold,
            });
        }
        let (lo, hi) = all()
            .flat_map(|s| s.voltage_v.iter())
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &u| {
                (lo.min(u), hi.max(u))
            });
        if hi - lo < CONSTANT_VOLTAGE_V {
            return Err(IdentifyError::ConstantVoltage {
                volts: 0.5 * (lo + hi),
            });
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rec(k: u32, w: f32, i: f32, u: f32) -> TelemetryRecord {
        TelemetryRecord {
            index: k,
            time_us: 500 * k as u64,
            speed_rad_s: w,
            current_a: i,
            voltage_v: u,
            reference_rad_s: 0.0,
            phase: Phase::Hold,
        }
    }

    #[test]
    fn records_are_sorted_and_step_is_the_median() {
        let mut r: Vec<_> = (0..10).map(|k| rec(k, k as f32, 0.0, 1.0)).collect();
        r.swap(2, 7);
        r.remove(4); // a lost sample
        let s = Series::from_records("x", r, None).unwrap();
        assert_eq!(s.step_s, 5e-4);
        assert!(s.time_us.windows(2).all(|w| w[0] < w[1]));
        assert_eq!(s.len(), 9);
        assert!(!s.is_nominal_step(3), "the gap is not a nominal step");
        assert!(s.is_nominal_step(0));
        assert_eq!(s.phase_counts()["hold"], 9);
    }

    #[test]
    fn duplicate_times_and_nan_are_refused() {
        let mut r: Vec<_> = (0..5).map(|k| rec(k, 0.0, 0.0, 0.0)).collect();
        r[3].time_us = r[2].time_us;
        let e = Series::from_records("f.mcap", r, None)
            .unwrap_err()
            .to_string();
        assert!(e.contains("f.mcap") && e.contains("same time"), "{e}");
        let mut r: Vec<_> = (0..5).map(|k| rec(k, 0.0, 0.0, 0.0)).collect();
        r[1].current_a = f32::NAN;
        let e = Series::from_records("f.mcap", r, None)
            .unwrap_err()
            .to_string();
        assert!(e.contains("non-finite"), "{e}");
        let e = Series::from_records("f.mcap", vec![], None)
            .unwrap_err()
            .to_string();
        assert!(e.contains("0 telemetry samples"), "{e}");
    }

    #[test]
    fn no_motion_and_constant_voltage_are_refused() {
        let still: Vec<_> = (0..100)
            .map(|k| rec(k, 0.0, 0.01, (k % 7) as f32))
            .collect();
        let d = Dataset {
            series: vec![Series::from_records("a", still, None).unwrap()],
        };
        assert!(matches!(
            d.check_excitation(),
            Err(IdentifyError::NoMotion { .. })
        ));
        let constant: Vec<_> = (0..100)
            .map(|k| rec(k, 300.0 + (k % 3) as f32, 0.1, 12.0))
            .collect();
        let d = Dataset {
            series: vec![Series::from_records("b", constant, None).unwrap()],
        };
        let e = d.check_excitation().unwrap_err();
        assert!(
            matches!(e, IdentifyError::ConstantVoltage { volts } if volts == 12.0),
            "{e}"
        );
        let short: Vec<_> = (0..5).map(|k| rec(k, 100.0, 0.1, k as f32)).collect();
        let d = Dataset {
            series: vec![Series::from_records("c", short, None).unwrap()],
        };
        assert!(matches!(
            d.check_excitation(),
            Err(IdentifyError::TooFewSamples { got: 4, .. })
        ));
    }

    #[test]
    fn a_file_that_is_not_mcap_is_refused_by_name() {
        let dir = std::env::temp_dir().join(format!("hopbench-identify-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("notes.mcap");
        std::fs::write(&path, "speed,current\n1,2\n").unwrap();
        let e = Dataset::read(&[&path]).unwrap_err().to_string();
        assert!(
            e.contains("notes.mcap") && e.contains("not an MCAP file"),
            "{e}"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn missing_file_is_named() {
        let e = Dataset::read(&["/nonexistent/x.mcap"])
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("/nonexistent/x.mcap") && e.contains("cannot read"),
            "{e}"
        );
        assert!(matches!(
            Dataset::read::<&str>(&[]),
            Err(IdentifyError::NoData)
        ));
    }
}
