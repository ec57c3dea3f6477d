//! The report of a replay whose per-file results wait in a temporary file instead of
//! memory ([`SpooledReport`]): what a campaign's closing report and `hopbench replay`
//! print, with the same text, JSON and CSV bytes as [`Report`](super::Report) of the
//! same files, in memory bounded by one file's results whatever the experiment count.
//!
//! The scoring workers append each file's [`FileResult`] to the spool as it is ready
//! (postcard, exact to the bit) and note where it is; the report then reads the files
//! back in path order, one at a time: twice when it is built (the aggregates: counts,
//! per (slope, target) group the distances' sum and, once its mean is known, their
//! spread, the speed at brake start per target), and once per part printed (the
//! experiment rows, the files, the notes). The groups are summed in the order the
//! in-memory report sums them (path order, then file order), so every float is the
//! same to the bit. The experiment table's column widths are those of the widest
//! cells, measured in a pass of their own before the rows are printed.
use std::collections::BTreeMap;
use std::fs::File;
use std::io::Write as _;
use std::os::unix::fs::FileExt;

use comfy_table::{presets::UTF8_FULL_CONDENSED, ColumnConstraint, Table, Width};
use serde::Serialize;
use serde_json::Value;

use super::report::{
    detail_json, experiment_cells, experiment_row, file_json, file_notes_of, key, summary_csv,
    table_header, unreadable_note, value_of, write_closing, write_csv_row, Closing, Counts,
    SpeedRow, SummaryRow, SPEED_TOLERANCE,
};
use super::{
    ExperimentResult, FileResult, ModelChoice, ReplayError, ReplayOptions, Settle, Unreadable,
    Verdict,
};
use hopbench_recording::measurement::BRAKE_START_WINDOW_S;

/// Rows of the experiment table laid out per `comfy_table` table: the table is
/// printed a batch at a time with every column as wide as its widest cell overall.
const TABLE_BATCH: usize = 256;

/// Where the workers append each file's result: the temporary file and its length.
pub(super) struct SpoolWriter {
    file: std::io::BufWriter<File>,
    len: u64,
}

impl SpoolWriter {
    /// An empty spool in a new anonymous temporary file.
    pub(super) fn new() -> std::io::Result<Self> {
        Ok(Self {
            file: std::io::BufWriter::with_capacity(256 * 1024, tempfile::tempfile()?),
            len: 0,
        })
    }

    /// Appends `bytes` (one encoded [`FileResult`]); returns where they are.
    pub(super) fn append(&mut self, bytes: &[u8]) -> std::io::Result<Slot> {
        let len = u32::try_from(bytes.len()).map_err(std::io::Error::other)?;
        self.file.write_all(bytes)?;
        let slot = Slot {
            offset: self.len,
            len,
        };
        self.len += u64::from(len);
        Ok(slot)
    }

    /// The spool, written out, for reading back.
    pub(super) fn finish(self) -> std::io::Result<File> {
        self.file.into_inner().map_err(|e| e.into_error())
    }
}

/// The encoding of one file's result in the spool.
pub(super) fn encode(result: &FileResult) -> std::io::Result<Vec<u8>> {
    postcard::to_allocvec(result).map_err(std::io::Error::other)
}

/// Where one file's result is in the spool.
#[derive(Debug, Clone, Copy)]
pub(super) struct Slot {
    offset: u64,
    len: u32,
}

/// The files' results in the spool, in path order.
#[derive(Debug)]
struct Spool {
    file: Option<File>,
    slots: Vec<Slot>,
}

impl Spool {
    /// The result of the `i`th file.
    fn read(&self, i: usize) -> std::io::Result<FileResult> {
        let slot = self.slots[i];
        let file = self
            .file
            .as_ref()
            .ok_or_else(|| std::io::Error::other("no spool"))?;
        let mut buf = vec![0u8; slot.len as usize];
        file.read_exact_at(&mut buf, slot.offset)?;
        postcard::from_bytes(&buf).map_err(std::io::Error::other)
    }

    /// Every file's result in path order, one at a time.
    fn for_each(&self, mut visit: impl FnMut(FileResult)) -> std::io::Result<()> {
        for i in 0..self.slots.len() {
            visit(self.read(i)?);
        }
        Ok(())
    }
}

/// One (slope, target) group summed as the experiments come.
#[derive(Debug)]
struct Group {
    slope: f64,
    target: f64,
    experiments: usize,
    /// Scored distances: count, sum and (second pass) squared deviations from the mean.
    n: usize,
    sum: f64,
    squares: f64,
    passed: usize,
    settle_timeouts: usize,
    rms: (f64, usize),
    peak: Option<f64>,
    vs_plan: (f64, usize),
}

impl Group {
    fn new(slope: f64, target: f64) -> Self {
        Group {
            slope,
            target,
            experiments: 0,
            n: 0,
            // `Iterator::sum` of f64 starts at -0.0: the same bits for the same values.
            sum: -0.0,
            squares: -0.0,
            passed: 0,
            settle_timeouts: 0,
            rms: (0.0, 0),
            peak: None,
            vs_plan: (0.0, 0),
        }
    }

    fn mean(&self) -> Option<f64> {
        (self.n > 0).then(|| self.sum / self.n as f64)
    }

    fn row(&self) -> SummaryRow {
        let n = self.n;
        let mean = self.mean();
        let std = mean.map(|_| {
            if n > 1 {
                (self.squares / (n - 1) as f64).sqrt()
            } else {
                0.0
            }
        });
        let mean_of = |(sum, n): (f64, usize)| (n > 0).then(|| sum / n as f64);
        SummaryRow {
            slope_deg: self.slope,
            target_m: self.target,
            n,
            mean_m: mean,
            std_m: std,
            rel_error: mean.map(|m| super::score::relative_error(m, self.target)),
            pass_rate: (n > 0).then(|| self.passed as f64 / n as f64),
            invalid: self.experiments - n,
            settle_timeouts: self.settle_timeouts,
            tracking_rms_rad_s: mean_of(self.rms),
            tracking_peak_rad_s: self.peak,
            brake_time_vs_plan: mean_of(self.vs_plan),
        }
    }
}

/// The speed at brake start of one target, summed as the experiments come.
#[derive(Debug)]
struct SpeedGroup {
    target: f64,
    n: usize,
    within: usize,
    worst: f64,
    sum: f64,
    first_brake_sample: usize,
}

impl SpeedGroup {
    fn row(&self) -> SpeedRow {
        SpeedRow {
            target_m: self.target,
            n: self.n,
            within: self.within as f64 / self.n as f64,
            worst_deviation: self.worst,
            mean_deviation: self.sum / self.n as f64,
            hold_window_s: BRAKE_START_WINDOW_S,
            first_brake_sample: self.first_brake_sample,
        }
    }
}

/// Everything the report prints besides its rows, summed over the experiments.
#[derive(Debug, Default)]
struct Totals {
    counts: Counts,
    inferred: bool,
    telemetry_samples: u64,
    groups: BTreeMap<(i64, i64), Group>,
    speeds: BTreeMap<i64, SpeedGroup>,
}

impl Totals {
    /// First pass: one file's experiments.
    fn add_file(&mut self, f: &FileResult) {
        self.telemetry_samples += f.stats.telemetry_samples;
        for e in &f.experiments {
            self.add(e);
        }
    }

    fn add(&mut self, e: &ExperimentResult) {
        let c = &mut self.counts;
        c.experiments += 1;
        match e.verdict {
            Verdict::Pass => c.pass += 1,
            Verdict::Marginal => c.marginal += 1,
            Verdict::Fail => c.fail += 1,
            Verdict::Invalid => c.invalid += 1,
        }
        c.settle_timeouts += usize::from(e.settle.is_timeout());
        self.inferred |= e.settle == Settle::TimeoutInferred;
        if let (Some(s), Some(t)) = (e.slope_deg, e.target_m) {
            let g = self
                .groups
                .entry(key(s, t))
                .or_insert_with(|| Group::new(s, t));
            g.experiments += 1;
            let scored = e.verdict != Verdict::Invalid;
            if let (true, Some(d)) = (scored, e.distance_m) {
                g.n += 1;
                g.sum += d;
            }
            g.passed += usize::from(e.verdict.is_pass());
            g.settle_timeouts += usize::from(e.settle.is_timeout());
            if let (true, Some(m)) = (scored, e.measurement.as_ref()) {
                if let Some(t) = m.tracking {
                    g.rms.0 += t.rms_error_rad_s;
                    g.rms.1 += 1;
                    g.peak = Some(match g.peak {
                        Some(p) => f64::max(p, t.peak_error_rad_s),
                        None => t.peak_error_rad_s,
                    });
                }
                if let Some(v) = m.brake_time_vs_plan {
                    g.vs_plan.0 += v;
                    g.vs_plan.1 += 1;
                }
            }
        }
        let Some((t, dev, first)) = e.brake_start_deviation() else {
            return;
        };
        let g = self
            .speeds
            .entry(key(0.0, t).1)
            .or_insert_with(|| SpeedGroup {
                target: t,
                n: 0,
                within: 0,
                worst: 0.0,
                sum: -0.0,
                first_brake_sample: 0,
            });
        g.n += 1;
        g.within += usize::from(dev.abs() <= SPEED_TOLERANCE);
        if dev.abs() > g.worst.abs() {
            g.worst = dev;
        }
        g.sum += dev;
        g.first_brake_sample += usize::from(first);
    }

    /// Second pass: one file's scored distances against their group's mean.
    fn add_spread(&mut self, f: &FileResult) {
        for e in &f.experiments {
            let (Some(s), Some(t), Some(d)) = (e.slope_deg, e.target_m, e.distance_m) else {
                continue;
            };
            if e.verdict == Verdict::Invalid {
                continue;
            }
            if let Some(g) = self.groups.get_mut(&key(s, t)) {
                if let Some(m) = g.mean() {
                    g.squares += (d - m).powi(2);
                }
            }
        }
    }

    /// The summary rows, slopes descending, targets ascending.
    fn summary(&self) -> Vec<SummaryRow> {
        let mut rows: Vec<SummaryRow> = self.groups.values().map(Group::row).collect();
        rows.sort_by(|a, b| {
            b.slope_deg
                .total_cmp(&a.slope_deg)
                .then(a.target_m.total_cmp(&b.target_m))
        });
        rows
    }
}

/// The replay of a set of recordings, its files' results in a temporary file: the
/// report a campaign closes with and `hopbench replay` prints, in the bytes of
/// [`Report`](super::Report)'s text ([`SpooledReport::table`]), JSON
/// ([`SpooledReport::json`]) and CSV, while holding one file's experiments at a time.
/// A file that cannot be read back from the spool while printing (the temporary file
/// failed after it was read whole twice) ends the output with a formatting or
/// serialization error.
#[derive(Debug)]
pub struct SpooledReport {
    /// Model used for the verdicts.
    pub model: ModelChoice,
    /// Tolerance on the relative error.
    pub tolerance: f64,
    spool: Spool,
    totals: Totals,
    /// Per (slope, target), slopes descending, targets ascending.
    pub summary: Vec<SummaryRow>,
    speeds: Vec<SpeedRow>,
    /// Recordings that could not be read at all, with why (none scored).
    pub unreadable: Vec<Unreadable>,
}

impl SpooledReport {
    /// The report of the files in `spool` at `slots` (path order), summed in two
    /// passes over them.
    pub(super) fn build(
        options: &ReplayOptions,
        file: Option<File>,
        slots: Vec<Slot>,
        unreadable: Vec<Unreadable>,
    ) -> Result<Self, ReplayError> {
        let spool = Spool { file, slots };
        let mut totals = Totals::default();
        let failed = |source| ReplayError::Spool { source };
        spool.for_each(|f| totals.add_file(&f)).map_err(failed)?;
        spool.for_each(|f| totals.add_spread(&f)).map_err(failed)?;
        let summary = totals.summary();
        let speeds = totals.speeds.values().map(SpeedGroup::row).collect();
        Ok(SpooledReport {
            model: options.model,
            tolerance: options.tolerance,
            spool,
            totals,
            summary,
            speeds,
            unreadable,
        })
    }

    /// Experiments in the report.
    pub fn experiments(&self) -> usize {
        self.totals.counts.experiments
    }

    /// Files read (the unreadable ones not counted).
    pub fn files(&self) -> usize {
        self.spool.slots.len()
    }

    /// Experiments with a verdict other than invalid.
    pub fn scored(&self) -> usize {
        self.totals.counts.scored()
    }

    /// Share of scored experiments that passed, `None` when none was scored.
    pub fn overall_pass_rate(&self) -> Option<f64> {
        self.totals.counts.pass_rate()
    }

    /// How many experiments got `verdict`.
    pub fn count(&self, verdict: Verdict) -> usize {
        let c = &self.totals.counts;
        match verdict {
            Verdict::Pass => c.pass,
            Verdict::Marginal => c.marginal,
            Verdict::Fail => c.fail,
            Verdict::Invalid => c.invalid,
        }
    }

    /// Experiments whose brake fired on the settle timeout (recorded or inferred).
    pub fn settle_timeouts(&self) -> usize {
        self.totals.counts.settle_timeouts
    }

    /// The speed at brake start against the commanded speed per target distance, as
    /// [`Report::speed_at_brake_start`](super::Report::speed_at_brake_start).
    pub fn speed_at_brake_start(&self) -> &[SpeedRow] {
        &self.speeds
    }

    /// Telemetry samples decoded over all files.
    pub fn telemetry_samples(&self) -> u64 {
        self.totals.telemetry_samples
    }

    /// Every file's result in path order (its experiments in file order), read back
    /// one at a time.
    ///
    /// Errors: the spool cannot be read back.
    pub fn for_each_file(&self, visit: impl FnMut(FileResult)) -> Result<(), ReplayError> {
        self.spool
            .for_each(visit)
            .map_err(|source| ReplayError::Spool { source })
    }

    /// Every experiment in path order, then file order, read back one file at a time.
    ///
    /// Errors: the spool cannot be read back.
    pub fn for_each_experiment(
        &self,
        mut visit: impl FnMut(ExperimentResult),
    ) -> Result<(), ReplayError> {
        self.for_each_file(|f| f.experiments.into_iter().for_each(&mut visit))
    }

    /// As [`Report::file_notes`](super::Report::file_notes).
    ///
    /// Errors: the spool cannot be read back.
    pub fn file_notes(&self) -> Result<Vec<String>, ReplayError> {
        let mut notes: Vec<String> = self.unreadable.iter().map(unreadable_note).collect();
        self.for_each_file(|f| file_notes_of(&f, &mut notes))?;
        Ok(notes)
    }

    /// The human report, written as it is displayed: the bytes of
    /// [`Report::render_table`](super::Report::render_table).
    pub fn table(&self) -> TableText<'_> {
        TableText(self)
    }

    /// [`SpooledReport::table`] as one string.
    pub fn render_table(&self) -> String {
        self.table().to_string()
    }

    /// The JSON report, streamed: serializing it writes the bytes of
    /// [`Report::json`](super::Report::json), one experiment at a time.
    pub fn json(&self) -> SpooledJson<'_> {
        SpooledJson(self)
    }

    /// The JSON report as one value (the same as [`Report::to_json`](super::Report::to_json)).
    ///
    /// Errors: the spool cannot be read back.
    pub fn to_json(&self) -> Result<Value, ReplayError> {
        serde_json::to_value(self.json()).map_err(|e| ReplayError::Spool {
            source: std::io::Error::other(e),
        })
    }

    /// The experiment rows as CSV, written as they are displayed: the bytes of
    /// [`Report::to_csv`](super::Report::to_csv).
    pub fn csv(&self) -> CsvText<'_> {
        CsvText(self)
    }

    /// The summary rows as CSV, as [`Report::summary_csv`](super::Report::summary_csv).
    pub fn summary_csv(&self) -> String {
        summary_csv(&self.summary)
    }

    fn both(&self) -> bool {
        self.model != ModelChoice::ClosedForm
    }

    /// The widest cell of each column of the experiment table, header included, as
    /// `comfy_table` measures them.
    fn column_widths(&self) -> std::io::Result<Vec<u16>> {
        let both = self.both();
        let mut widths = header_table(both).column_max_content_widths();
        let mut batch = header_table(both);
        let mut rows = 0;
        let mut merge = |t: &Table| {
            for (w, c) in widths.iter_mut().zip(t.column_max_content_widths()) {
                *w = (*w).max(c);
            }
        };
        self.spool.for_each(|f| {
            for e in &f.experiments {
                batch.add_row(experiment_cells(e, both));
                rows += 1;
                if rows == TABLE_BATCH {
                    merge(&batch);
                    batch = header_table(both);
                    rows = 0;
                }
            }
        })?;
        merge(&batch);
        Ok(widths)
    }

    /// The experiment table, a batch of rows at a time, every column as wide as
    /// [`SpooledReport::column_widths`].
    fn write_rows(&self, out: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let both = self.both();
        let total = self.experiments();
        if total == 0 {
            return writeln!(out, "{}", header_table(both));
        }
        let widths = self.column_widths().map_err(|_| std::fmt::Error)?;
        let sized = || {
            let mut t = header_table(both);
            t.set_constraints(
                widths
                    .iter()
                    .map(|w| ColumnConstraint::Absolute(Width::Fixed(w.saturating_add(2)))),
            );
            t
        };
        // The lines above the first row: a table without rows is those and its
        // bottom border.
        let above = sized().lines().count() - 1;
        let mut batch = sized();
        let (mut rows, mut done) = (0, 0);
        let mut failed = Ok(());
        self.spool
            .for_each(|f| {
                for e in &f.experiments {
                    if failed.is_err() {
                        return;
                    }
                    batch.add_row(experiment_cells(e, both));
                    rows += 1;
                    if rows == TABLE_BATCH || done + rows == total {
                        let first = done == 0;
                        done += rows;
                        let last = done == total;
                        let lines: Vec<String> = batch.lines().collect();
                        let from = if first { 0 } else { above };
                        let to = if last { lines.len() } else { lines.len() - 1 };
                        for line in &lines[from..to] {
                            if let Err(e) = writeln!(out, "{line}") {
                                failed = Err(e);
                                return;
                            }
                        }
                        batch = sized();
                        rows = 0;
                    }
                }
            })
            .map_err(|_| std::fmt::Error)?;
        failed
    }
}

/// The experiment table's empty table: its preset and header.
fn header_table(both: bool) -> Table {
    let mut t = Table::new();
    t.load_preset(UTF8_FULL_CONDENSED);
    t.set_header(table_header(both));
    t
}

/// [`SpooledReport::table`].
pub struct TableText<'a>(&'a SpooledReport);

impl std::fmt::Display for TableText<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let r = self.0;
        r.write_rows(f)?;
        let notes = r.file_notes().map_err(|_| std::fmt::Error)?;
        write_closing(
            f,
            &Closing {
                model: r.model,
                tolerance: r.tolerance,
                summary: &r.summary,
                counts: &r.totals.counts,
                speeds: &r.speeds,
                inferred: r.totals.inferred,
                notes: &notes,
            },
        )
    }
}

/// [`SpooledReport::csv`].
pub struct CsvText<'a>(&'a SpooledReport);

impl std::fmt::Display for CsvText<'_> {
    fn fmt(&self, out: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        out.write_str(super::report::CSV_HEADER)?;
        let mut failed = Ok(());
        self.0
            .spool
            .for_each(|f| {
                for e in &f.experiments {
                    if failed.is_ok() {
                        failed = write_csv_row(out, e);
                    }
                }
            })
            .map_err(|_| std::fmt::Error)?;
        failed
    }
}

/// A JSON array of one value per experiment (or per file), read back from the spool.
struct SpooledEach<'a> {
    report: &'a SpooledReport,
    per_file: bool,
    value: fn(&ExperimentResult) -> Value,
}

impl Serialize for SpooledEach<'_> {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        use serde::ser::{Error, SerializeSeq};
        let r = self.report;
        let len = if self.per_file {
            r.files()
        } else {
            r.experiments()
        };
        let mut seq = s.serialize_seq(Some(len))?;
        for i in 0..r.spool.slots.len() {
            let f = r.spool.read(i).map_err(S::Error::custom)?;
            if self.per_file {
                seq.serialize_element(&file_json(&f))?;
            } else {
                for e in &f.experiments {
                    seq.serialize_element(&(self.value)(e))?;
                }
            }
        }
        seq.end()
    }
}

/// [`SpooledReport::json`]: the report's JSON, streamed.
pub struct SpooledJson<'a>(&'a SpooledReport);

impl Serialize for SpooledJson<'_> {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        use serde::ser::SerializeMap;
        let r = self.0;
        let each = |per_file, value| SpooledEach {
            report: r,
            per_file,
            value,
        };
        // Keys in the order of a `serde_json::Value` object (sorted), as `Report`'s.
        let mut m = s.serialize_map(Some(9))?;
        m.serialize_entry("details", &each(false, detail_json))?;
        m.serialize_entry("experiments", &each(false, experiment_row))?;
        m.serialize_entry("files", &each(true, detail_json))?;
        m.serialize_entry("hopbench_version", env!("CARGO_PKG_VERSION"))?;
        m.serialize_entry("model", r.model.as_str())?;
        m.serialize_entry("overall", &r.totals.counts.to_json())?;
        m.serialize_entry("speed_at_brake_start", &value_of::<_, S::Error>(&r.speeds)?)?;
        m.serialize_entry("summary", &value_of::<_, S::Error>(&r.summary)?)?;
        m.serialize_entry("tolerance", &value_of::<_, S::Error>(&r.tolerance)?)?;
        m.serialize_entry("unreadable", &value_of::<_, S::Error>(&r.unreadable)?)?;
        m.end()
    }
}
