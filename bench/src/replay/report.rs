//! Reports: per-experiment rows, the summary per (slope, target), per-slope tables in
//! the paper's layout, the overall pass rate; as text, JSON and CSV.
use std::collections::BTreeMap;
use std::fmt::Write as _;

use comfy_table::{presets::UTF8_FULL_CONDENSED, Table};
use serde::Serialize;
use serde_json::{json, Value};

use hopbench_recording::measurement::BRAKE_START_WINDOW_S;

use super::{
    BrakeMeasurement, ExperimentResult, FileResult, ModelChoice, ReplayOptions, Settle, Tracking,
    Verdict,
};

/// One (slope, target) group of the summary.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SummaryRow {
    /// Surface slope, deg.
    pub slope_deg: f64,
    /// Target distance, m.
    pub target_m: f64,
    /// Scored (valid) experiments.
    pub n: usize,
    /// Mean landing distance, m (`None` when nothing was scored).
    pub mean_m: Option<f64>,
    /// Sample standard deviation of the distance, m.
    pub std_m: Option<f64>,
    /// Relative error of the mean, |mean - target| / target.
    pub rel_error: Option<f64>,
    /// Share of scored experiments that passed (pass or marginal).
    pub pass_rate: Option<f64>,
    /// Experiments not scored.
    pub invalid: usize,
    /// Experiments whose brake fired on the settle timeout (recorded or inferred,
    /// scored or not).
    pub settle_timeouts: usize,
    /// Mean over the scored ramp brakes of their RMS tracking error, rad/s.
    pub tracking_rms_rad_s: Option<f64>,
    /// Largest peak tracking error of the scored ramp brakes, rad/s.
    pub tracking_peak_rad_s: Option<f64>,
    /// Mean over the scored experiments with a planned braking time of measured over
    /// planned, minus one.
    pub brake_time_vs_plan: Option<f64>,
}

/// How close the speed at brake start must be to its target to count in
/// [`SpeedRow::within`]: 1 %.
pub const SPEED_TOLERANCE: f64 = 0.01;

/// The speed at brake start (the measured omega_f, [`BrakeMeasurement`]: the mean
/// speed over the hold's last [`BRAKE_START_WINDOW_S`], or the first brake sample's
/// estimate where the recording has no hold just before the brake) against the speed
/// commanded, over the measured experiments of one target distance.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SpeedRow {
    /// Target distance, m.
    pub target_m: f64,
    /// Measured experiments.
    pub n: usize,
    /// Share of them within [`SPEED_TOLERANCE`] of the commanded speed.
    pub within: f64,
    /// The deviation of largest magnitude, signed: reached over commanded, minus one.
    pub worst_deviation: f64,
    /// Mean deviation, reached over commanded, minus one.
    pub mean_deviation: f64,
    /// The span of hold averaged for the speed at brake start, s.
    pub hold_window_s: f64,
    /// Experiments measured from their first brake sample instead (no hold samples
    /// just before the brake).
    pub first_brake_sample: usize,
}

/// The replay of a set of recordings.
#[derive(Debug, Clone, PartialEq)]
pub struct Report {
    /// Model used for the verdicts.
    pub model: ModelChoice,
    /// Tolerance on the relative error.
    pub tolerance: f64,
    /// Per-file reading results (experiments moved to `experiments`).
    pub files: Vec<FileResult>,
    /// Every experiment, file by file in path order.
    pub experiments: Vec<ExperimentResult>,
    /// Per (slope, target), slopes descending, targets ascending.
    pub summary: Vec<SummaryRow>,
    /// Recordings that could not be read at all, with why (none scored).
    pub unreadable: Vec<super::Unreadable>,
}

/// Group key: slope and target in thousandths, so that equal printed values group.
pub(super) fn key(slope: f64, target: f64) -> (i64, i64) {
    (
        (slope * 1000.0).round() as i64,
        (target * 1000.0).round() as i64,
    )
}

impl Report {
    /// Builds the report from per-file results.
    pub fn new(mut files: Vec<FileResult>, options: &ReplayOptions) -> Report {
        // Sized once, and each file's own list freed as it is moved: a long
        // campaign's report holds its experiments once, without a doubling's slack.
        let mut experiments = Vec::with_capacity(files.iter().map(|f| f.experiments.len()).sum());
        for f in &mut files {
            experiments.append(&mut std::mem::take(&mut f.experiments));
        }
        let summary = summarize(&experiments);
        Report {
            model: options.model,
            tolerance: options.tolerance,
            files,
            experiments,
            summary,
            unreadable: Vec::new(),
        }
    }

    /// Experiments with a verdict other than invalid.
    pub fn scored(&self) -> usize {
        self.experiments
            .iter()
            .filter(|e| e.verdict != Verdict::Invalid)
            .count()
    }

    /// Share of scored experiments that passed, `None` when none was scored.
    pub fn overall_pass_rate(&self) -> Option<f64> {
        let scored = self.scored();
        let passed = self
            .experiments
            .iter()
            .filter(|e| e.verdict.is_pass())
            .count();
        (scored > 0).then(|| passed as f64 / scored as f64)
    }

    /// How many experiments got `verdict`.
    pub fn count(&self, verdict: Verdict) -> usize {
        self.experiments
            .iter()
            .filter(|e| e.verdict == verdict)
            .count()
    }

    /// Experiments whose brake fired on the settle timeout (recorded or inferred).
    pub fn settle_timeouts(&self) -> usize {
        self.experiments
            .iter()
            .filter(|e| e.settle.is_timeout())
            .count()
    }

    /// The speed at brake start against the commanded speed per target distance
    /// (targets ascending; experiments without a target or a measurement left out):
    /// whether single experiments, not only their mean, reach their speed.
    pub fn speed_at_brake_start(&self) -> Vec<SpeedRow> {
        let mut groups: BTreeMap<i64, (f64, Vec<f64>, usize)> = BTreeMap::new();
        for e in &self.experiments {
            let Some((t, dev, first)) = e.brake_start_deviation() else {
                continue;
            };
            let g = groups
                .entry(key(0.0, t).1)
                .or_insert_with(|| (t, Vec::new(), 0));
            g.1.push(dev);
            g.2 += usize::from(first);
        }
        groups
            .into_values()
            .map(|(target_m, devs, first_brake_sample)| {
                let n = devs.len();
                let within = devs.iter().filter(|d| d.abs() <= SPEED_TOLERANCE).count();
                let worst =
                    devs.iter()
                        .copied()
                        .fold(0.0f64, |w, d| if d.abs() > w.abs() { d } else { w });
                SpeedRow {
                    target_m,
                    n,
                    within: within as f64 / n as f64,
                    worst_deviation: worst,
                    mean_deviation: devs.iter().sum::<f64>() / n as f64,
                    hold_window_s: BRAKE_START_WINDOW_S,
                    first_brake_sample,
                }
            })
            .collect()
    }

    /// Telemetry samples decoded over all files.
    pub fn telemetry_samples(&self) -> u64 {
        self.files.iter().map(|f| f.stats.telemetry_samples).sum()
    }

    /// One line per file that could not be read, was cut, had excluded chunks,
    /// undecodable messages or stray samples, or held no experiment.
    pub fn file_notes(&self) -> Vec<String> {
        let mut notes: Vec<String> = self.unreadable.iter().map(unreadable_note).collect();
        for f in &self.files {
            file_notes_of(f, &mut notes);
        }
        notes
    }

    /// The counts of the overall line.
    fn counts(&self) -> Counts {
        Counts {
            experiments: self.experiments.len(),
            pass: self.count(Verdict::Pass),
            marginal: self.count(Verdict::Marginal),
            fail: self.count(Verdict::Fail),
            invalid: self.count(Verdict::Invalid),
            settle_timeouts: self.settle_timeouts(),
        }
    }

    /// The human report: experiment rows, per-slope tables, pass rates, file notes.
    pub fn render_table(&self) -> String {
        let mut out = String::new();
        let both = self.model != ModelChoice::ClosedForm;
        let mut t = Table::new();
        t.load_preset(UTF8_FULL_CONDENSED);
        t.set_header(table_header(both));
        for e in &self.experiments {
            t.add_row(experiment_cells(e, both));
        }
        let _ = writeln!(out, "{t}");
        let inferred = self
            .experiments
            .iter()
            .any(|e| e.settle == Settle::TimeoutInferred);
        let _ = write_closing(
            &mut out,
            &Closing {
                model: self.model,
                tolerance: self.tolerance,
                summary: &self.summary,
                counts: &self.counts(),
                speeds: &self.speed_at_brake_start(),
                inferred,
                notes: &self.file_notes(),
            },
        );
        out
    }

    /// The JSON report. `experiments` and `summary` carry exactly the documented keys;
    /// `details` adds per experiment the file, torque, current, losses, both models'
    /// landings and notes; `files` the reading results.
    pub fn to_json(&self) -> Value {
        serde_json::to_value(self.json()).expect("a report serializes")
    }

    /// [`Report::to_json`] streamed: serializing it writes the same bytes as
    /// serializing that value (keys in the same order), one experiment's value at a
    /// time, so that printing the report of a long campaign does not hold its whole
    /// JSON in memory.
    pub fn json(&self) -> ReportJson<'_> {
        ReportJson(self)
    }

    /// The experiment rows as CSV, same columns as the JSON `experiments`.
    pub fn to_csv(&self) -> String {
        let mut out = String::from(CSV_HEADER);
        for e in &self.experiments {
            let _ = write_csv_row(&mut out, e);
        }
        out
    }

    /// The summary rows as CSV, same columns as the JSON `summary`.
    pub fn summary_csv(&self) -> String {
        summary_csv(&self.summary)
    }
}

/// The columns of the experiment table (`both`: with the leverage model's).
pub(super) fn table_header(both: bool) -> Vec<&'static str> {
    let mut header = vec![
        "experiment",
        "slope [deg]",
        "target [m]",
        "omega_f [rad/s]",
        "dt [s]",
        "dt plan [s]",
        "tracking rms/peak [rad/s]",
        "settle",
        "torque [N m]",
        "peak I [A]",
        "distance [m]",
        "error",
        "verdict",
    ];
    if both {
        header.extend(["leverage [m]", "lift-off [s]"]);
    }
    header.push("note");
    header
}

/// One experiment's cells in the experiment table, [`table_header`]'s columns.
pub(super) fn experiment_cells(e: &ExperimentResult, both: bool) -> Vec<String> {
    let m = e.measurement.as_ref();
    let mut row = vec![
        e.id.clone(),
        opt(e.slope_deg, 1),
        opt(e.target_m, 1),
        opt(m.map(|m| m.omega_f_rad_s), 2),
        opt(m.map(|m| m.brake_time_s), 3),
        opt(m.and_then(|m| m.planned_brake_time_s), 3),
        m.and_then(|m| m.tracking)
            .map(|t| format!("{:.2} / {:.2}", t.rms_error_rad_s, t.peak_error_rad_s))
            .unwrap_or_else(|| "-".into()),
        settle_label(e.settle).to_string(),
        opt(m.map(|m| m.avg_torque_nm), 4),
        opt(m.map(|m| m.peak_current_a), 2),
        opt(e.distance_m, 2),
        pct(e.rel_error),
        e.verdict.as_str().to_string(),
    ];
    if both {
        row.push(opt(e.leverage.map(|l| l.landing.distance_m), 2));
        row.push(opt(e.leverage.map(|l| l.lift_off_s), 3));
    }
    row.push(e.reason.clone().unwrap_or_default());
    row
}

/// The experiment counts of a report's overall line and JSON `overall`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub(super) struct Counts {
    pub experiments: usize,
    pub pass: usize,
    pub marginal: usize,
    pub fail: usize,
    pub invalid: usize,
    pub settle_timeouts: usize,
}

impl Counts {
    /// Experiments with a verdict other than invalid.
    pub fn scored(&self) -> usize {
        self.experiments - self.invalid
    }

    /// Share of scored experiments that passed (pass or marginal).
    pub fn pass_rate(&self) -> Option<f64> {
        let scored = self.scored();
        (scored > 0).then(|| (self.pass + self.marginal) as f64 / scored as f64)
    }

    /// The JSON `overall`.
    pub fn to_json(self) -> Value {
        json!({
            "experiments": self.experiments,
            "scored": self.scored(),
            "pass": self.pass,
            "marginal": self.marginal,
            "fail": self.fail,
            "invalid": self.invalid,
            "pass_rate": self.pass_rate(),
            "settle_timeouts": self.settle_timeouts,
        })
    }
}

/// What the text report prints after its experiment table.
pub(super) struct Closing<'a> {
    pub model: ModelChoice,
    pub tolerance: f64,
    pub summary: &'a [SummaryRow],
    pub counts: &'a Counts,
    pub speeds: &'a [SpeedRow],
    /// Whether any brake fired on an inferred settle timeout.
    pub inferred: bool,
    pub notes: &'a [String],
}

/// The text report after its experiment table: per-slope tables, the overall line,
/// the speed at brake start, the notes.
pub(super) fn write_closing(out: &mut impl std::fmt::Write, c: &Closing<'_>) -> std::fmt::Result {
    let mut by_slope: BTreeMap<i64, Vec<&SummaryRow>> = BTreeMap::new();
    for r in c.summary {
        by_slope.entry(key(r.slope_deg, 0.0).0).or_default().push(r);
    }
    for rows in by_slope.values().rev() {
        let mut t = Table::new();
        t.load_preset(UTF8_FULL_CONDENSED);
        t.set_header([
            "Target Distance",
            "Mean Distance",
            "Std Deviation",
            "Relative Error",
            "n",
            "pass rate",
            "invalid",
            "settle timeouts",
            "tracking rms [rad/s]",
            "dt vs plan",
        ]);
        for r in rows {
            t.add_row([
                format!("{} m", trim(r.target_m)),
                r.mean_m.map(|v| format!("{v:.1} m")).unwrap_or("-".into()),
                r.std_m.map(|v| format!("±{v:.1} m")).unwrap_or("-".into()),
                pct(r.rel_error),
                r.n.to_string(),
                pct(r.pass_rate),
                r.invalid.to_string(),
                r.settle_timeouts.to_string(),
                opt(r.tracking_rms_rad_s, 2),
                signed_pct(r.brake_time_vs_plan),
            ]);
        }
        writeln!(
            out,
            "\nSurface slope beta = {} deg",
            trim(rows[0].slope_deg)
        )?;
        writeln!(out, "{t}")?;
    }
    let n = c.counts;
    writeln!(
        out,
        "\nmodel {}, tolerance {:.1} %: {} experiments, {} scored: {} pass, {} marginal, \
         {} fail, {} invalid; overall pass rate {}; {} settle timeouts",
        c.model.as_str(),
        c.tolerance * 100.0,
        n.experiments,
        n.scored(),
        n.pass,
        n.marginal,
        n.fail,
        n.invalid,
        pct(n.pass_rate()),
        n.settle_timeouts
    )?;
    if !c.speeds.is_empty() {
        writeln!(
            out,
            "speed at brake start (mean over the last {:.0} ms of hold) within {:.0} % of its target:",
            BRAKE_START_WINDOW_S * 1e3,
            SPEED_TOLERANCE * 100.0
        )?;
        for r in c.speeds {
            let fallback = if r.first_brake_sample > 0 {
                format!(
                    " ({} from the first brake sample: no hold before the brake)",
                    r.first_brake_sample
                )
            } else {
                String::new()
            };
            writeln!(
                out,
                "  {} m: {} of {} ({:.1} %), worst {:+.2} %, mean {:+.3} %{fallback}",
                trim(r.target_m),
                (r.within * r.n as f64).round(),
                r.n,
                r.within * 100.0,
                r.worst_deviation * 100.0,
                r.mean_deviation * 100.0
            )?;
        }
    }
    if c.inferred {
        writeln!(
            out,
            "note: \"timeout*\": no settle_timeout event in the recording (an older \
             host) and no settled event before the brake: it fired on the timeout"
        )?;
    }
    for n in c.notes {
        writeln!(out, "note: {n}")?;
    }
    Ok(())
}

/// The note on a recording that could not be read.
pub(super) fn unreadable_note(u: &super::Unreadable) -> String {
    format!("{}: not read: {}", u.path.display(), u.error)
}

/// The notes on one file read: cut, excluded chunks, undecodable messages, stray
/// samples, no experiment.
pub(super) fn file_notes_of(f: &FileResult, notes: &mut Vec<String>) {
    let p = f.stats.path.display();
    for c in &f.stats.excluded_chunks {
        notes.push(format!(
            "{p}: {}",
            hopbench_recording::measurement::describe_excluded(c)
        ));
    }
    if f.experiments_read == 0 {
        notes.push(format!(
            "{p}: no experiment in this file ({} messages, {} on hopbench's channels): \
             not a hopbench recording, or its start records were lost",
            f.stats.messages,
            f.stats.messages - f.stats.other_messages
        ));
    }
    if let Some(t) = &f.stats.truncation {
        notes.push(format!(
            "{p}: truncated or corrupt ({}): read up to byte {}, skipped the last {} bytes \
             (an incomplete chunk or record); {} messages read",
            t.error, t.last_good_offset, t.skipped_bytes, f.stats.messages
        ));
    }
    if f.stats.undecodable > 0 {
        notes.push(format!(
            "{p}: {} undecodable messages skipped (first: {})",
            f.stats.undecodable,
            f.stats.first_undecodable.as_deref().unwrap_or("?")
        ));
    }
    if f.orphan_samples > 0 {
        notes.push(format!(
            "{p}: {} telemetry samples outside any experiment ignored",
            f.orphan_samples
        ));
    }
}

/// The header line of the experiment CSV.
pub(super) const CSV_HEADER: &str =
    "id,slope_deg,target_m,omega_f_rad_s,brake_time_s,distance_m,rel_error,verdict,\
     planned_brake_time_s,brake_time_vs_plan,tracking_rms_rad_s,tracking_peak_rad_s,\
     settle,settle_timeout\n";

/// One experiment's line of the experiment CSV.
pub(super) fn write_csv_row(
    out: &mut impl std::fmt::Write,
    e: &ExperimentResult,
) -> std::fmt::Result {
    let m = e.measurement.as_ref();
    let t = m.and_then(|m| m.tracking);
    writeln!(
        out,
        "{},{},{},{},{},{},{},{},{},{},{},{},{},{}",
        csv_field(&e.id),
        num(e.slope_deg),
        num(e.target_m),
        num(m.map(|m| m.omega_f_rad_s)),
        num(m.map(|m| m.brake_time_s)),
        num(e.distance_m),
        num(e.rel_error),
        e.verdict.as_str(),
        num(m.and_then(|m| m.planned_brake_time_s)),
        num(m.and_then(|m| m.brake_time_vs_plan)),
        num(t.map(|t| t.rms_error_rad_s)),
        num(t.map(|t| t.peak_error_rad_s)),
        e.settle.as_str(),
        e.settle.is_timeout()
    )
}

/// The summary rows as CSV, same columns as the JSON `summary`.
pub(super) fn summary_csv(summary: &[SummaryRow]) -> String {
    let mut out = String::from(
        "slope_deg,target_m,n,mean_m,std_m,rel_error,pass_rate,invalid,settle_timeouts,\
         tracking_rms_rad_s,tracking_peak_rad_s,brake_time_vs_plan\n",
    );
    for r in summary {
        let _ = writeln!(
            out,
            "{},{},{},{},{},{},{},{},{},{},{},{}",
            r.slope_deg,
            r.target_m,
            r.n,
            num(r.mean_m),
            num(r.std_m),
            num(r.rel_error),
            num(r.pass_rate),
            r.invalid,
            r.settle_timeouts,
            num(r.tracking_rms_rad_s),
            num(r.tracking_peak_rad_s),
            num(r.brake_time_vs_plan)
        );
    }
    out
}

pub(super) fn experiment_row(e: &ExperimentResult) -> Value {
    let m = e.measurement.as_ref();
    json!({
        "id": e.id,
        "slope_deg": e.slope_deg,
        "target_m": e.target_m,
        "omega_f_rad_s": m.map(|m| m.omega_f_rad_s),
        "omega_f_source": m.map(|m| m.omega_f_source.as_str()),
        "brake_time_s": m.map(|m| m.brake_time_s),
        "planned_brake_time_s": m.and_then(|m| m.planned_brake_time_s),
        "brake_time_vs_plan": m.and_then(|m| m.brake_time_vs_plan),
        "tracking_rms_rad_s": m.and_then(|m| m.tracking).map(|t| t.rms_error_rad_s),
        "tracking_peak_rad_s": m.and_then(|m| m.tracking).map(|t| t.peak_error_rad_s),
        "settle": e.settle,
        "settle_timeout": e.settle.is_timeout(),
        "distance_m": e.distance_m,
        "rel_error": e.rel_error,
        "verdict": e.verdict,
    })
}

/// Groups the hop experiments by (slope, target) and summarises each group.
pub fn summarize(experiments: &[ExperimentResult]) -> Vec<SummaryRow> {
    let mut groups: BTreeMap<(i64, i64), (f64, f64, Vec<&ExperimentResult>)> = BTreeMap::new();
    for e in experiments {
        if let (Some(s), Some(t)) = (e.slope_deg, e.target_m) {
            groups
                .entry(key(s, t))
                .or_insert_with(|| (s, t, Vec::new()))
                .2
                .push(e);
        }
    }
    let mut rows: Vec<SummaryRow> = groups
        .into_values()
        .map(|(slope, target, es)| {
            let d: Vec<f64> = es
                .iter()
                .filter(|e| e.verdict != Verdict::Invalid)
                .filter_map(|e| e.distance_m)
                .collect();
            let n = d.len();
            let mean = (n > 0).then(|| d.iter().sum::<f64>() / n as f64);
            let std = mean.map(|m| {
                if n > 1 {
                    (d.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1) as f64).sqrt()
                } else {
                    0.0
                }
            });
            let passed = es.iter().filter(|e| e.verdict.is_pass()).count();
            let scored: Vec<&BrakeMeasurement> = es
                .iter()
                .filter(|e| e.verdict != Verdict::Invalid)
                .filter_map(|e| e.measurement.as_ref())
                .collect();
            let tracking: Vec<Tracking> = scored.iter().filter_map(|m| m.tracking).collect();
            let vs_plan: Vec<f64> = scored.iter().filter_map(|m| m.brake_time_vs_plan).collect();
            SummaryRow {
                slope_deg: slope,
                target_m: target,
                n,
                mean_m: mean,
                std_m: std,
                rel_error: mean.map(|m| super::score::relative_error(m, target)),
                pass_rate: (n > 0).then(|| passed as f64 / n as f64),
                invalid: es.len() - n,
                settle_timeouts: es.iter().filter(|e| e.settle.is_timeout()).count(),
                tracking_rms_rad_s: mean_of(tracking.iter().map(|t| t.rms_error_rad_s)),
                tracking_peak_rad_s: tracking.iter().map(|t| t.peak_error_rad_s).reduce(f64::max),
                brake_time_vs_plan: mean_of(vs_plan.iter().copied()),
            }
        })
        .collect();
    rows.sort_by(|a, b| {
        b.slope_deg
            .total_cmp(&a.slope_deg)
            .then(a.target_m.total_cmp(&b.target_m))
    });
    rows
}

/// The mean of `values`, `None` when there are none.
pub(super) fn mean_of(values: impl Iterator<Item = f64>) -> Option<f64> {
    let (sum, n) = values.fold((0.0, 0usize), |(s, n), v| (s + v, n + 1));
    (n > 0).then(|| sum / n as f64)
}

/// How a report names a [`Settle`] (`timeout*`: inferred, see [`Settle::TimeoutInferred`]).
pub fn settle_label(s: Settle) -> &'static str {
    match s {
        Settle::Settled => "settled",
        Settle::Timeout => "timeout",
        Settle::TimeoutInferred => "timeout*",
        Settle::NoBrake => "-",
    }
}

pub(super) fn signed_pct(v: Option<f64>) -> String {
    v.map(|v| format!("{:+.1} %", v * 100.0))
        .unwrap_or_else(|| "-".into())
}

pub(super) fn opt(v: Option<f64>, digits: usize) -> String {
    v.map(|v| format!("{v:.digits$}"))
        .unwrap_or_else(|| "-".into())
}

pub(super) fn pct(v: Option<f64>) -> String {
    v.map(|v| format!("{:.1} %", v * 100.0))
        .unwrap_or_else(|| "-".into())
}

pub(super) fn trim(v: f64) -> String {
    let s = format!("{v:.3}");
    s.trim_end_matches('0').trim_end_matches('.').to_string()
}

fn num(v: Option<f64>) -> String {
    v.filter(|v| v.is_finite())
        .map(|v| v.to_string())
        .unwrap_or_default()
}

fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}

/// A JSON array streamed: each element is turned into its [`Value`] by the function
/// and written, one at a time (the value orders an object's keys as
/// [`serde_json::Value`] does, so the bytes are those of the whole array's value).
pub struct Each<'a, T, F>(pub &'a [T], pub F);

impl<T, F: Fn(&T) -> Value> Serialize for Each<'_, T, F> {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        use serde::ser::SerializeSeq;
        let mut seq = s.serialize_seq(Some(self.0.len()))?;
        for x in self.0 {
            seq.serialize_element(&(self.1)(x))?;
        }
        seq.end()
    }
}

/// The value of anything serializable, as `json!` makes it.
pub(super) fn value_of<T: Serialize + ?Sized, E: serde::ser::Error>(v: &T) -> Result<Value, E> {
    serde_json::to_value(v).map_err(E::custom)
}

/// [`Report::json`]: the report's JSON, streamed.
pub struct ReportJson<'a>(&'a Report);

impl Serialize for ReportJson<'_> {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        use serde::ser::SerializeMap;
        let r = self.0;
        // Keys in the order of a `serde_json::Value` object (sorted).
        let mut m = s.serialize_map(Some(9))?;
        m.serialize_entry("details", &Each(&r.experiments, detail_json))?;
        m.serialize_entry("experiments", &Each(&r.experiments, experiment_row))?;
        m.serialize_entry("files", &Each(&r.files, file_json))?;
        m.serialize_entry("hopbench_version", env!("CARGO_PKG_VERSION"))?;
        m.serialize_entry("model", r.model.as_str())?;
        m.serialize_entry("overall", &r.counts().to_json())?;
        m.serialize_entry(
            "speed_at_brake_start",
            &value_of::<_, S::Error>(&r.speed_at_brake_start())?,
        )?;
        m.serialize_entry("summary", &value_of::<_, S::Error>(&r.summary)?)?;
        m.serialize_entry("tolerance", &value_of::<_, S::Error>(&r.tolerance)?)?;
        m.serialize_entry("unreadable", &value_of::<_, S::Error>(&r.unreadable)?)?;
        m.end()
    }
}

pub(super) fn detail_json(e: &ExperimentResult) -> Value {
    json!({
        "id": e.id,
        "file": e.file,
        "measurement": e.measurement,
        "closed_form": e.closed_form,
        "leverage": e.leverage,
        "models_apart_m": e.models_apart_m(),
        "note": e.reason,
    })
}

pub(super) fn file_json(f: &FileResult) -> Value {
    let mut v = serde_json::to_value(&f.stats).unwrap_or(Value::Null);
    v["orphan_samples"] = json!(f.orphan_samples);
    v
}

/// Displays a value as pretty JSON (the bytes of `serde_json::to_string_pretty`),
/// written to the formatter as it is serialized, 64 KiB at a time, instead of built
/// as one string first.
pub struct PrettyJson<T>(pub T);

impl<T: Serialize> std::fmt::Display for PrettyJson<T> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let mut w = FmtWriter {
            f,
            buf: String::with_capacity(FMT_BUFFER),
        };
        serde_json::to_writer_pretty(&mut w, &self.0).map_err(|_| std::fmt::Error)?;
        w.flush_buf()
    }
}

const FMT_BUFFER: usize = 64 * 1024;

/// `io::Write` into a formatter. serde_json hands each write whole UTF-8 (a token,
/// or a string's text between escapes), so each write is text on its own.
struct FmtWriter<'a, 'b> {
    f: &'a mut std::fmt::Formatter<'b>,
    buf: String,
}

impl FmtWriter<'_, '_> {
    fn flush_buf(&mut self) -> std::fmt::Result {
        let r = self.f.write_str(&self.buf);
        self.buf.clear();
        r
    }
}

impl std::io::Write for FmtWriter<'_, '_> {
    fn write(&mut self, bytes: &[u8]) -> std::io::Result<usize> {
        let text = std::str::from_utf8(bytes).map_err(std::io::Error::other)?;
        self.buf.push_str(text);
        if self.buf.len() >= FMT_BUFFER {
            self.flush_buf().map_err(std::io::Error::other)?;
        }
        Ok(bytes.len())
    }

    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}
