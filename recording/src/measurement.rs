//! Per-experiment measurement of a recorded braking response.
//!
//! Fed the messages of a recording in file order, [`ExperimentAccumulator`] follows one
//! experiment from its `/experiment` start to its end and measures:
//! - the brake start: the first telemetry sample in the `brake` phase;
//! - the speed at brake start, omega_f, the speed actually reached: the mean of the
//!   speed samples of the hold's last [`BRAKE_START_WINDOW_S`] (25 ms) before the
//!   brake ([`OmegaFSource::HoldMean`]). One sample is the estimator's count
//!   difference over its 8 ms window, quantized to 0.77 rad/s, extrapolated over its
//!   lag as the loop feeds it back: on the mock it is up to 0.8 rad/s off the
//!   plant's true speed at brake start (1 % of the 5 m hop's 81 rad/s). The mean over
//!   25 ms averages 16 staggered count differences of about that span, each quantized
//!   to 0.25 rad/s (one count over 25 ms), and is within 0.15 rad/s of the true speed
//!   (`bench::closed_loop`'s tests; 10 ms leave up to 0.38 rad/s, 20 ms 0.22). A
//!   longer window would average more of the held speed's own wander (the speed
//!   loop's time constant is 25 ms) into a figure meant for one instant; 25 ms is an
//!   eighth of the bench's 0.2 s hold, which a settled hold holds several times over.
//!   A brake without hold samples just before it (a recording that starts at the
//!   brake, a brake from another phase) falls back to the first brake sample's
//!   estimate ([`OmegaFSource::FirstBrakeSample`]);
//! - the braking time: from brake start until the speed falls below the stop threshold
//!   `max(STOP_FRACTION * omega_f, STOP_FLOOR_RAD_S)`, the crossing interpolated
//!   linearly between the two samples around it, then extrapolated to zero speed along
//!   the same slope: `dt = t_cross / (1 - threshold / omega_f)`. The extrapolation
//!   removes the bias of stopping the clock at the threshold (exact for a linear ramp,
//!   the ideal response), while the threshold keeps encoder noise near standstill
//!   from deciding when the brake ended;
//! - the average braking torque `I_f omega_f / dt` (hop11) and the peak |current|;
//! - the samples lost in the brake window (brake start to the crossing, including a
//!   gap just before the first brake sample), from the device tick indices: any loss
//!   makes the experiment invalid rather than scored on a guess;
//! - the chunks the reader excluded (a CRC or decompression failure,
//!   [`ExcludedChunk`]) while the experiment ran: one inside the brake window (from
//!   the last sample before the brake to the stop crossing) makes the experiment
//!   invalid, naming the chunk, whether or not its samples show as a tick gap; one
//!   elsewhere in the experiment is kept as a note (its events may be missing);
//! - the brake's tracking ([`Tracking`], ramp brakes only): the RMS and peak of
//!   reference minus speed over the samples from brake start to the stop crossing
//!   (the first sample below the threshold, included), and the measured braking time
//!   against the planned one ([`ExperimentStart::planned_brake_time`]);
//! - how the spin-up ended ([`Settle`]): settled (the device's `settled` event: the
//!   speed within the tolerance for the hold time) or braked on the host's settle
//!   timeout (its `settle_timeout` event; in recordings from before that event, a
//!   brake without a `settled` event before it, which could only be the timeout).
use std::collections::VecDeque;

use serde::{Deserialize, Serialize};

use super::reader::{ExcludedChunk, RecordItem};
use super::telemetry_json::ReplaySample;
use crate::{EventKindRecord, ExperimentEnd, ExperimentRecord, ExperimentStart, Outcome, Phase};

/// The stop threshold, as a fraction of omega_f.
pub const STOP_FRACTION: f64 = 0.01;
/// The stop threshold's floor, rad/s: below it the speed measurement is noise.
pub const STOP_FLOOR_RAD_S: f64 = 0.5;
/// Samples kept from brake start on (16 s at 2 kHz): bounds memory per experiment.
pub const WINDOW_CAP: usize = 32 * 1024;
/// Samples kept before the brake start, for plots and the speed at brake start.
pub const PRE_BRAKE_CAP: usize = 400;
/// Span of the hold before the brake whose mean speed is the speed at brake start,
/// s (see the module docs).
pub const BRAKE_START_WINDOW_S: f64 = 0.025;

/// Where a measurement's speed at brake start came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum OmegaFSource {
    /// The mean of the hold's speed samples over the last [`BRAKE_START_WINDOW_S`].
    #[default]
    HoldMean,
    /// The first brake sample's estimate: no hold samples just before the brake.
    FirstBrakeSample,
}

impl OmegaFSource {
    /// The name reports use (`hold_mean`, `first_brake_sample`).
    pub fn as_str(self) -> &'static str {
        match self {
            OmegaFSource::HoldMean => "hold_mean",
            OmegaFSource::FirstBrakeSample => "first_brake_sample",
        }
    }
}

/// The speed at brake start from the samples before the brake (oldest first, with
/// their device times, µs) and the first brake sample: the mean speed of the hold
/// samples within [`BRAKE_START_WINDOW_S`] before `t0_us`, taken back from the brake
/// while the phase is `hold`; the first brake sample's speed when there is none.
pub fn speed_at_brake_start<'a>(
    before: impl DoubleEndedIterator<Item = &'a (u64, ReplaySample)>,
    first_brake: &ReplaySample,
) -> (f64, OmegaFSource) {
    let t0 = first_brake.time_us;
    let span_us = (BRAKE_START_WINDOW_S * 1e6).round() as u64;
    let (mut sum, mut n) = (0.0f64, 0u32);
    for (t, s) in before.rev() {
        let age = t0.wrapping_sub(*t);
        if s.phase != Phase::Hold || age == 0 || age > span_us {
            break;
        }
        sum += f64::from(s.speed_rad_s);
        n += 1;
    }
    if n == 0 {
        (
            f64::from(first_brake.speed_rad_s),
            OmegaFSource::FirstBrakeSample,
        )
    } else {
        (sum / f64::from(n), OmegaFSource::HoldMean)
    }
}

/// One telemetry sample of the braking window, time relative to brake start.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct BrakeSample {
    /// Time since brake start, s (negative before it).
    pub t_s: f64,
    /// Measured flywheel speed, rad/s.
    pub speed_rad_s: f32,
    /// Speed reference, rad/s.
    pub reference_rad_s: f32,
    /// Motor current, A.
    pub current_a: f32,
}

/// What was measured of one braking response.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BrakeMeasurement {
    /// Speed at brake start, rad/s (see the module docs and `omega_f_source`).
    pub omega_f_rad_s: f64,
    /// How `omega_f_rad_s` was measured.
    #[serde(default)]
    pub omega_f_source: OmegaFSource,
    /// Measured braking time, s (see the module documentation).
    pub brake_time_s: f64,
    /// Stop threshold used, rad/s.
    pub threshold_rad_s: f64,
    /// Average braking torque I_f omega_f / dt, N m.
    pub avg_torque_nm: f64,
    /// Largest |current| in the brake window, A.
    pub peak_current_a: f64,
    /// Samples lost in the brake window.
    pub samples_lost: u64,
    /// Samples received in the brake window.
    pub window_samples: u64,
    /// How the speed followed the brake's reference ramp; `None` for a
    /// maximum-effort brake, whose reference does not ramp.
    pub tracking: Option<Tracking>,
    /// The braking time planned, s ([`ExperimentStart::planned_brake_time`]); `None`
    /// when not available (a maximum-effort brake without a planned figure).
    pub planned_brake_time_s: Option<f64>,
    /// Measured over planned braking time, minus one (0.5: the brake took 50 %
    /// longer than planned); `None` without a planned time.
    pub brake_time_vs_plan: Option<f64>,
}

/// Tracking of the brake's reference: reference minus measured speed over the samples
/// from brake start to the stop crossing, included.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Tracking {
    /// Root mean square of the error, rad/s.
    pub rms_error_rad_s: f64,
    /// Largest |error|, rad/s.
    pub peak_error_rad_s: f64,
    /// Samples the figures are taken over.
    pub samples: u64,
}

/// How the spin-up ended before the brake.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Settle {
    /// The device reported the speed settled (within the tolerance for the hold
    /// time) before the brake.
    Settled,
    /// The brake fired on the host's settle timeout (its `settle_timeout` event).
    Timeout,
    /// No `settled` and no `settle_timeout` event before the brake: a recording from
    /// before the `settle_timeout` event, whose host braked on nothing but a
    /// `settled` event or the timeout, so the timeout.
    TimeoutInferred,
    /// No brake in the recording: the question does not arise.
    NoBrake,
}

impl Settle {
    /// Whether the brake fired on the settle timeout (recorded or inferred).
    pub fn is_timeout(self) -> bool {
        matches!(self, Settle::Timeout | Settle::TimeoutInferred)
    }

    /// The name reports use (`settled`, `timeout`, `timeout_inferred`, `no_brake`).
    pub fn as_str(self) -> &'static str {
        match self {
            Settle::Settled => "settled",
            Settle::Timeout => "timeout",
            Settle::TimeoutInferred => "timeout_inferred",
            Settle::NoBrake => "no_brake",
        }
    }
}

/// Everything kept of one experiment once it ended.
#[derive(Debug, Clone, PartialEq)]
pub struct ExperimentData {
    /// What was asked.
    pub start: ExperimentStart,
    /// How it ended; `None` when the recording has no end record for it.
    pub end: Option<ExperimentEnd>,
    /// The measurement, or why there is none (the experiment is then invalid).
    pub measurement: Result<BrakeMeasurement, String>,
    /// Samples from brake start on (at most [`WINDOW_CAP`]).
    pub window: Vec<BrakeSample>,
    /// Samples just before brake start (at most [`PRE_BRAKE_CAP`]).
    pub pre_brake: Vec<BrakeSample>,
    /// Telemetry samples lost anywhere in the experiment.
    pub samples_lost_total: u64,
    /// How the spin-up ended before the brake.
    pub settle: Settle,
    /// Device faults reported on `/events` during the experiment.
    pub faults: Vec<String>,
    /// Chunks excluded by the reader during the experiment, outside the brake window
    /// (one inside it makes `measurement` an error), described.
    pub excluded_chunks: Vec<String>,
}

/// One line on an excluded chunk: where, why and what it held.
pub fn describe_excluded(c: &ExcludedChunk) -> String {
    let held = match (c.telemetry_samples, c.messages) {
        (Some(t), _) => format!("{t} telemetry samples not used"),
        (None, Some(m)) => format!("{m} messages not used"),
        (None, None) => "its messages could not be counted".to_string(),
    };
    format!("chunk at byte {} excluded ({}): {held}", c.offset, c.error)
}

#[derive(Debug)]
struct BrakeState {
    t0_us: u64,
    omega_f: f64,
    omega_f_source: OmegaFSource,
    threshold: f64,
    lost: u64,
    samples: u64,
    peak_current: f32,
    prev: (f64, f64),
    crossing_s: Option<f64>,
    error_sq_sum: f64,
    error_peak: f64,
}

impl BrakeState {
    /// Takes one sample of the tracking window.
    #[inline]
    fn track(&mut self, s: &ReplaySample) {
        let e = f64::from(s.reference_rad_s) - f64::from(s.speed_rad_s);
        self.error_sq_sum += e * e;
        self.error_peak = self.error_peak.max(e.abs());
    }
}

/// Follows one experiment sample by sample.
#[derive(Debug)]
pub struct ExperimentAccumulator {
    start: ExperimentStart,
    last_index: Option<u32>,
    lost_total: u64,
    brake: Option<BrakeState>,
    pre: VecDeque<(u64, ReplaySample)>,
    window: Vec<BrakeSample>,
    faults: Vec<String>,
    excluded_in_brake: Vec<String>,
    excluded_outside: Vec<String>,
    excluded_since_sample: usize,
    settled_event: bool,
    timeout_event: bool,
}

impl ExperimentAccumulator {
    /// Starts following the experiment announced by `start`.
    pub fn new(start: ExperimentStart) -> Self {
        Self {
            start,
            last_index: None,
            lost_total: 0,
            brake: None,
            pre: VecDeque::with_capacity(PRE_BRAKE_CAP),
            window: Vec::new(),
            faults: Vec::new(),
            excluded_in_brake: Vec::new(),
            excluded_outside: Vec::new(),
            excluded_since_sample: 0,
            settled_event: false,
            timeout_event: false,
        }
    }

    /// Takes a chunk the reader excluded at this point of the message stream.
    pub fn chunk_excluded(&mut self, chunk: &ExcludedChunk) {
        let line = describe_excluded(chunk);
        // Before the brake, the chunk may hold the brake's first samples; a gap there
        // counts as lost in the brake window (see `telemetry`), so it is named when the
        // brake starts with a loss. After the crossing the measurement is done.
        match &self.brake {
            Some(b) if b.crossing_s.is_none() => self.excluded_in_brake.push(line),
            None => {
                self.excluded_outside.push(line);
                self.excluded_since_sample += 1;
            }
            Some(_) => self.excluded_outside.push(line),
        }
    }

    /// The experiment's id.
    pub fn id(&self) -> &str {
        &self.start.id
    }

    /// Takes one telemetry sample.
    #[inline]
    pub fn telemetry(&mut self, s: &ReplaySample) {
        let step = self.start.decimation.max(1);
        let lost = match self.last_index {
            Some(last) => {
                let diff = s.index.wrapping_sub(last);
                if diff == 0 || diff > u32::MAX / 2 {
                    // A repeated or out-of-order sample: not a loss, not used.
                    return;
                }
                u64::from(diff.div_ceil(step) - 1)
            }
            None => 0,
        };
        self.last_index = Some(s.index);
        self.lost_total += lost;
        let excluded_before = std::mem::take(&mut self.excluded_since_sample);
        let speed = f64::from(s.speed_rad_s);
        match &mut self.brake {
            None if s.phase == Phase::Brake => {
                if lost > 0 {
                    // The samples just before the brake are part of its window: a chunk
                    // excluded since the last sample lost them.
                    let n = excluded_before.min(self.excluded_outside.len());
                    let mut moved = self
                        .excluded_outside
                        .split_off(self.excluded_outside.len() - n);
                    self.excluded_in_brake.append(&mut moved);
                }
                // Lost samples just before the brake leave a gap in its time span,
                // which the window's age bound accounts for.
                let (omega_f, omega_f_source) = speed_at_brake_start(self.pre.iter(), s);
                let threshold = (STOP_FRACTION * omega_f).max(STOP_FLOOR_RAD_S);
                let mut b = BrakeState {
                    t0_us: s.time_us,
                    omega_f,
                    omega_f_source,
                    threshold,
                    lost,
                    samples: 1,
                    peak_current: s.current_a.abs(),
                    prev: (0.0, speed),
                    crossing_s: (speed < threshold).then_some(0.0),
                    error_sq_sum: 0.0,
                    error_peak: 0.0,
                };
                b.track(s);
                self.brake = Some(b);
                self.window.push(sample_at(s, 0.0));
            }
            None => {
                if self.pre.len() == PRE_BRAKE_CAP {
                    self.pre.pop_front();
                }
                self.pre.push_back((s.time_us, *s));
            }
            Some(b) => {
                let t = s.time_us.wrapping_sub(b.t0_us) as f64 * 1e-6;
                if b.crossing_s.is_none() {
                    b.lost += lost;
                    b.samples += 1;
                    b.peak_current = b.peak_current.max(s.current_a.abs());
                    b.track(s);
                    if speed < b.threshold {
                        let (tp, vp) = b.prev;
                        let frac = if vp > speed {
                            ((vp - b.threshold) / (vp - speed)).clamp(0.0, 1.0)
                        } else {
                            1.0
                        };
                        b.crossing_s = Some(tp + frac * (t - tp));
                    }
                    b.prev = (t, speed);
                }
                if self.window.len() < WINDOW_CAP {
                    self.window.push(sample_at(s, t));
                }
            }
        }
    }

    /// Takes an `/events` fault.
    pub fn fault(&mut self, code: &str, value: f32) {
        self.faults.push(format!("{code} ({value})"));
    }

    /// Takes an `/events` message: faults, and before the brake the `settled` and
    /// `settle_timeout` events that say how the spin-up ended.
    pub fn event(&mut self, kind: &EventKindRecord) {
        match kind {
            EventKindRecord::Fault { code, value } => self.fault(code, *value),
            EventKindRecord::Settled { .. } if self.brake.is_none() => self.settled_event = true,
            EventKindRecord::SettleTimeout { .. } if self.brake.is_none() => {
                self.timeout_event = true
            }
            _ => {}
        }
    }

    /// How the spin-up ended, from the events seen so far.
    pub fn settle(&self) -> Settle {
        if self.timeout_event {
            Settle::Timeout
        } else if self.settled_event {
            Settle::Settled
        } else if self.brake.is_some() {
            Settle::TimeoutInferred
        } else {
            Settle::NoBrake
        }
    }

    /// Ends the experiment with its end record, or `None` when the recording had none.
    pub fn finish(self, end: Option<ExperimentEnd>) -> ExperimentData {
        let measurement = self.measure(end.as_ref());
        let settle = self.settle();
        let pre_brake = match &self.brake {
            Some(b) => self
                .pre
                .iter()
                .map(|(t, s)| sample_at(s, -(b.t0_us.wrapping_sub(*t) as f64) * 1e-6))
                .collect(),
            None => Vec::new(),
        };
        ExperimentData {
            start: self.start,
            end,
            measurement,
            window: self.window,
            pre_brake,
            samples_lost_total: self.lost_total,
            settle,
            faults: self.faults,
            excluded_chunks: self.excluded_outside,
        }
    }

    fn measure(&self, end: Option<&ExperimentEnd>) -> Result<BrakeMeasurement, String> {
        if let Some(end) = end {
            if end.outcome == Outcome::Aborted {
                return Err(format!(
                    "aborted: {}",
                    end.reason.as_deref().unwrap_or("no reason recorded")
                ));
            }
        }
        let Some(b) = &self.brake else {
            return Err("no brake phase in the telemetry".into());
        };
        if b.omega_f.is_nan() || b.omega_f <= 0.0 {
            return Err(format!("speed at brake start is {} rad/s", b.omega_f));
        }
        if !self.excluded_in_brake.is_empty() {
            return Err(format!(
                "samples lost in the brake window ({} by the tick count): {}",
                b.lost,
                self.excluded_in_brake.join("; ")
            ));
        }
        if b.lost > 0 {
            return Err(format!("{} samples lost in the brake window", b.lost));
        }
        let Some(t_cross) = b.crossing_s else {
            let cut = if end.is_none() {
                " (recording ends inside the brake)"
            } else {
                ""
            };
            return Err(format!(
                "speed never fell below the stop threshold {:.3} rad/s{cut}",
                b.threshold
            ));
        };
        let brake_time_s = t_cross / (1.0 - b.threshold / b.omega_f);
        // The window's samples: those up to the crossing, which is among them.
        let tracking = self.start.brake_time_s.map(|_| Tracking {
            rms_error_rad_s: (b.error_sq_sum / b.samples as f64).sqrt(),
            peak_error_rad_s: b.error_peak,
            samples: b.samples,
        });
        let planned = self.start.planned_brake_time().filter(|p| *p > 0.0);
        Ok(BrakeMeasurement {
            omega_f_rad_s: b.omega_f,
            omega_f_source: b.omega_f_source,
            brake_time_s,
            threshold_rad_s: b.threshold,
            avg_torque_nm: f64::NAN,
            peak_current_a: f64::from(b.peak_current),
            samples_lost: b.lost,
            window_samples: b.samples,
            tracking,
            planned_brake_time_s: planned,
            brake_time_vs_plan: planned.map(|p| brake_time_s / p - 1.0),
        })
    }
}

fn sample_at(s: &ReplaySample, t_s: f64) -> BrakeSample {
    BrakeSample {
        t_s,
        speed_rad_s: s.speed_rad_s,
        reference_rad_s: s.reference_rad_s,
        current_a: s.current_a,
    }
}

/// Fills in what needs the robot's parameters: the average torque I_f omega_f / dt.
pub fn with_torque(mut m: BrakeMeasurement, flywheel_inertia_kg_m2: f64) -> BrakeMeasurement {
    m.avg_torque_nm = if m.brake_time_s > 0.0 {
        flywheel_inertia_kg_m2 * m.omega_f_rad_s / m.brake_time_s
    } else {
        f64::INFINITY
    };
    m
}

/// Splits a recording's message stream into experiments.
#[derive(Debug, Default)]
pub struct ExperimentSplitter {
    current: Option<ExperimentAccumulator>,
    /// Telemetry samples outside any experiment.
    pub orphan_samples: u64,
}

impl ExperimentSplitter {
    /// Takes one telemetry sample.
    #[inline]
    pub fn telemetry(&mut self, s: &ReplaySample) {
        match &mut self.current {
            Some(acc) => acc.telemetry(s),
            None => self.orphan_samples += 1,
        }
    }

    /// Takes a chunk the reader excluded; outside any experiment it only shows in the
    /// file's read statistics.
    pub fn chunk_excluded(&mut self, chunk: &ExcludedChunk) {
        if let Some(acc) = &mut self.current {
            acc.chunk_excluded(chunk);
        }
    }

    /// Takes an `/events` message.
    pub fn event(&mut self, kind: &EventKindRecord) {
        if let Some(acc) = &mut self.current {
            acc.event(kind);
        }
    }

    /// Takes an experiment start; returns the previous experiment if it had no end.
    pub fn start(&mut self, start: ExperimentStart) -> Option<ExperimentData> {
        let previous = self.current.take().map(|acc| acc.finish(None));
        self.current = Some(ExperimentAccumulator::new(start));
        previous
    }

    /// Takes an experiment end; returns the finished experiment, or `None` for an end
    /// without a matching start.
    pub fn end(&mut self, end: ExperimentEnd) -> Option<ExperimentData> {
        match self.current.take() {
            Some(acc) if acc.id() == end.id => Some(acc.finish(Some(end))),
            Some(acc) => {
                // An end of another experiment: keep following the current one.
                self.current = Some(acc);
                None
            }
            None => None,
        }
    }

    /// Ends the recording; returns the experiment still open, if any.
    pub fn finish(&mut self) -> Option<ExperimentData> {
        self.current.take().map(|acc| acc.finish(None))
    }
}

/// The experiments of one recording, split and measured from its items in file
/// order: what a replay of the file does with every item it reads, and what the
/// recorder's measurement ([`crate::writer::Recorder::measure`]) does with every
/// message it writes, so that both end with the same [`ExperimentData`].
#[derive(Debug, Default)]
pub struct RecordingSplit {
    splitter: ExperimentSplitter,
    done: Vec<ExperimentData>,
}

impl RecordingSplit {
    /// Takes the next item of the recording.
    #[inline]
    pub fn item(&mut self, item: RecordItem<ReplaySample>) {
        match item {
            RecordItem::Telemetry(t) => self.splitter.telemetry(&t),
            RecordItem::Event(e) => self.splitter.event(&e.kind),
            RecordItem::Experiment(ExperimentRecord::Start(s)) => {
                self.done.extend(self.splitter.start(s));
            }
            RecordItem::Experiment(ExperimentRecord::End(e)) => {
                self.done.extend(self.splitter.end(e));
            }
            RecordItem::ChunkExcluded(c) => self.splitter.chunk_excluded(&c),
            RecordItem::Link(_) => {}
        }
    }

    /// The experiments finished since the last call, in file order.
    pub fn take_done(&mut self) -> std::vec::Drain<'_, ExperimentData> {
        self.done.drain(..)
    }

    /// Ends the recording: the experiments finished and not yet taken, the one still
    /// open last (it has no end record), and the telemetry samples outside any
    /// experiment.
    pub fn finish(mut self) -> (Vec<ExperimentData>, u64) {
        self.done.extend(self.splitter.finish());
        (self.done, self.splitter.orphan_samples)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::reader::{read_recording_as, RecordItem};
    use crate::synthetic::{write_recording, SyntheticExperiment};
    use crate::ExperimentRecord;

    fn start(brake_time_s: Option<f64>, planned: Option<f64>) -> ExperimentStart {
        ExperimentStart {
            id: "x".into(),
            epoch_ns: 0,
            omega_target_rad_s: 100.0,
            brake_time_s,
            planned_brake_time_s: planned,
            ramp_rad_s2: 1000.0,
            settle_tolerance_rad_s: 2.0,
            hold_s: 0.2,
            decimation: 1,
            sample_time_s: 0.001,
            slope_deg: Some(0.0),
            target_m: Some(5.0),
        }
    }

    fn sample(k: u32, phase: Phase, speed: f32, reference: f32) -> ReplaySample {
        ReplaySample {
            index: k,
            time_us: u64::from(k) * 1000,
            speed_rad_s: speed,
            current_a: -1.0,
            reference_rad_s: reference,
            phase,
        }
    }

    /// Hold at 100 rad/s, then a 0.1 s reference ramp the speed follows `lag` ticks
    /// late (the reference leads by `lag` ms of the 1000 rad/s^2 ramp), then rest.
    fn lagging_brake(acc: &mut ExperimentAccumulator, lag: u32) {
        for k in 0..10 {
            acc.telemetry(&sample(k, Phase::Hold, 100.0, 100.0));
        }
        let ramp = |k: i64| (100.0 - 1000.0 * k as f64 * 1e-3).clamp(0.0, 100.0) as f32;
        for k in 10..140u32 {
            let t = i64::from(k) - 10;
            let (reference, speed) = (ramp(t), ramp(t - i64::from(lag)));
            acc.telemetry(&sample(k, Phase::Brake, speed, reference));
        }
    }

    #[test]
    fn tracking_is_the_rms_and_peak_error_up_to_the_stop_crossing() {
        let mut acc = ExperimentAccumulator::new(start(Some(0.1), None));
        lagging_brake(&mut acc, 5);
        let m = acc.finish(None).measurement.unwrap();
        let t = m.tracking.unwrap();
        // Reference minus speed: 0 for the first tick, then -5 rad/s per tick of lag
        // while both ramp; the reference reaches 0 at tick 100 and the speed crosses
        // the 1 rad/s threshold at tick 105 (below it: 0). Each sample, by hand:
        let errors: Vec<f64> = (0..=105)
            .map(|t: i64| {
                let r = (100.0 - t as f64).clamp(0.0, 100.0);
                let s = (100.0 - (t - 5) as f64).clamp(0.0, 100.0);
                r - s
            })
            .collect();
        let rms = (errors.iter().map(|e| e * e).sum::<f64>() / errors.len() as f64).sqrt();
        assert_eq!(t.samples, errors.len() as u64);
        assert!((t.rms_error_rad_s - rms).abs() < 1e-9, "{t:?} vs {rms}");
        assert!((t.peak_error_rad_s - 5.0).abs() < 1e-9, "{t:?}");
        // Planned: the commanded ramp (no planned figure recorded); measured longer.
        assert_eq!(m.planned_brake_time_s, Some(0.1));
        let vs = m.brake_time_vs_plan.unwrap();
        assert!((vs - (m.brake_time_s / 0.1 - 1.0)).abs() < 1e-12);
        assert!(vs > 0.04 && vs < 0.06, "{vs} for a 5 ms lag on 0.1 s");
    }

    #[test]
    fn a_brake_that_follows_its_reference_tracks_with_zero_error() {
        let mut acc = ExperimentAccumulator::new(start(Some(0.1), Some(0.12)));
        lagging_brake(&mut acc, 0);
        let m = acc.finish(None).measurement.unwrap();
        let t = m.tracking.unwrap();
        assert_eq!((t.rms_error_rad_s, t.peak_error_rad_s), (0.0, 0.0));
        // A recorded plan figure wins over the commanded ramp.
        assert_eq!(m.planned_brake_time_s, Some(0.12));
    }

    #[test]
    fn a_maximum_effort_brake_has_no_tracking_nor_planned_time() {
        let mut acc = ExperimentAccumulator::new(start(None, None));
        lagging_brake(&mut acc, 3);
        let m = acc.finish(None).measurement.unwrap();
        assert_eq!(m.tracking, None);
        assert_eq!((m.planned_brake_time_s, m.brake_time_vs_plan), (None, None));
    }

    #[test]
    fn the_speed_at_brake_start_is_the_hold_s_mean_over_its_last_window() {
        let mut acc = ExperimentAccumulator::new(start(Some(0.1), None));
        // Spin-up, then a hold whose estimate alternates between two quantization
        // steps around 100 rad/s after an early 90 rad/s stretch; the mean is of the
        // last 25 ms only (25 samples at 1 ms: 13 at 100.75, 12 at 99.75).
        for k in 0..10 {
            acc.telemetry(&sample(k, Phase::SpinUp, 50.0, 100.0));
        }
        let held = |k: u32| match k {
            _ if k < 35 => 90.0,
            _ if k % 2 == 0 => 99.75,
            _ => 100.75,
        };
        for k in 10..60 {
            acc.telemetry(&sample(k, Phase::Hold, held(k), 100.0));
        }
        let want = (35..60).map(|k| f64::from(held(k))).sum::<f64>() / 25.0;
        assert!((want - (13.0 * 100.75 + 12.0 * 99.75) / 25.0).abs() < 1e-9);
        // The first brake sample's estimate is off by two steps.
        acc.telemetry(&sample(60, Phase::Brake, 98.0, 100.0));
        for k in 61..200u32 {
            acc.telemetry(&sample(k, Phase::Brake, 0.0, 0.0));
        }
        let m = acc.finish(None).measurement.unwrap();
        assert_eq!(m.omega_f_source, OmegaFSource::HoldMean);
        assert!((m.omega_f_rad_s - want).abs() < 1e-9, "{}", m.omega_f_rad_s);
        assert_eq!(m.threshold_rad_s, STOP_FRACTION * m.omega_f_rad_s);
    }

    #[test]
    fn a_short_hold_or_none_gives_what_there_is() {
        let first = sample(60, Phase::Brake, 98.0, 100.0);
        // Only the hold samples count: the window stops at the spin-up.
        let before: Vec<(u64, ReplaySample)> = (50..60u32)
            .map(|k| {
                let phase = if k < 55 { Phase::SpinUp } else { Phase::Hold };
                let s = sample(k, phase, if k < 55 { 0.0 } else { 101.0 }, 100.0);
                (s.time_us, s)
            })
            .collect();
        let (w, src) = speed_at_brake_start(before.iter(), &first);
        assert_eq!((w, src), (101.0, OmegaFSource::HoldMean));
        // No hold before the brake: the first brake sample's estimate.
        let (w, src) = speed_at_brake_start(before[..5].iter(), &first);
        assert_eq!((w, src), (98.0, OmegaFSource::FirstBrakeSample));
        let (w, src) = speed_at_brake_start([].iter(), &first);
        assert_eq!((w, src), (98.0, OmegaFSource::FirstBrakeSample));
        // Hold samples older than the window do not count.
        let old: Vec<(u64, ReplaySample)> = [(30u32, 90.0f32), (45, 100.0)]
            .iter()
            .map(|&(k, v)| {
                let s = sample(k, Phase::Hold, v, 100.0);
                (s.time_us, s)
            })
            .collect();
        let (w, _) = speed_at_brake_start(old.iter(), &first);
        assert_eq!(w, 100.0);
        assert_eq!(OmegaFSource::HoldMean.as_str(), "hold_mean");
        assert_eq!(
            OmegaFSource::FirstBrakeSample.as_str(),
            "first_brake_sample"
        );
    }

    #[test]
    fn settle_follows_the_events_before_the_brake() {
        let settled = EventKindRecord::Settled { speed_rad_s: 99.0 };
        let timeout = EventKindRecord::SettleTimeout {
            speed_rad_s: 93.5,
            waited_s: 1.3,
        };
        let cases: [(&[&EventKindRecord], Settle); 4] = [
            (&[&settled], Settle::Settled),
            (&[&timeout], Settle::Timeout),
            (&[], Settle::TimeoutInferred),
            // A timeout event outranks a settled one (the host decided on the timeout).
            (&[&settled, &timeout], Settle::Timeout),
        ];
        for (events, want) in cases {
            let mut acc = ExperimentAccumulator::new(start(Some(0.1), None));
            for e in events {
                acc.event(e);
            }
            lagging_brake(&mut acc, 0);
            // Events after the brake started do not change how the spin-up ended.
            acc.event(&timeout);
            assert_eq!(acc.finish(None).settle, want, "{events:?}");
        }
        let acc = ExperimentAccumulator::new(start(Some(0.1), None));
        assert_eq!(acc.finish(None).settle, Settle::NoBrake);
        assert!(Settle::TimeoutInferred.is_timeout() && !Settle::Settled.is_timeout());
    }

    fn read(path: &std::path::Path) -> Vec<ExperimentData> {
        let mut split = ExperimentSplitter::default();
        let mut done = Vec::new();
        read_recording_as::<ReplaySample>(path, |item| match item {
            RecordItem::Telemetry(t) => split.telemetry(&t),
            RecordItem::Event(e) => split.event(&e.kind),
            RecordItem::Experiment(ExperimentRecord::Start(s)) => done.extend(split.start(s)),
            RecordItem::Experiment(ExperimentRecord::End(e)) => done.extend(split.end(e)),
            _ => {}
        })
        .unwrap();
        done.extend(split.finish());
        done
    }

    #[test]
    fn settle_timeouts_are_read_from_recordings_new_and_old() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("a.mcap");
        let exps: Vec<SyntheticExperiment> = [
            Settle::Settled,
            Settle::Timeout,
            Settle::TimeoutInferred,
            Settle::Timeout,
        ]
        .iter()
        .enumerate()
        .map(|(i, &settle)| SyntheticExperiment {
            settle,
            ..SyntheticExperiment::new(&format!("e{i}"), 0.0, 5.0, 60.0, 0.05)
        })
        .collect();
        write_recording(&path, &exps, 64 * 1024).unwrap();
        let got: Vec<Settle> = read(&path).iter().map(|d| d.settle).collect();
        assert_eq!(
            got,
            [
                Settle::Settled,
                Settle::Timeout,
                Settle::TimeoutInferred,
                Settle::Timeout
            ]
        );
    }

    #[test]
    fn the_old_sample_recording_reads_with_its_settle_and_planned_time() {
        // Written before the settle_timeout event and the planned_brake_time_s field.
        let path = std::path::Path::new(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../recordings/brake-s+15-d100.mcap"
        ));
        let data = read(path);
        assert_eq!(data.len(), 1);
        let d = &data[0];
        assert_eq!(d.start.planned_brake_time_s, None);
        let commanded = d.start.brake_time_s.expect("a ramp brake");
        let m = d.measurement.as_ref().unwrap();
        assert_eq!(m.planned_brake_time_s, Some(commanded));
        assert!(m.tracking.is_some());
        // The sample settled or timed out; whichever, it was decided from its events.
        assert!(matches!(
            d.settle,
            Settle::Settled | Settle::TimeoutInferred
        ));
    }
}
