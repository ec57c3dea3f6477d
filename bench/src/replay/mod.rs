//! Replay and scoring: recorded braking responses through the ballistic model.
//!
//! Each experiment of a recording gives a measured braking response (omega_f reached,
//! braking time, torque, current, losses: [`analysis`]); the closed form
//! ([`closed_form`], the paper's method) or the leverage phase integrated over the
//! measured response ([`leverage`]) turns it into a landing, scored against the
//! experiment's target ([`score`]) and summarised ([`report`]). Files are read
//! streaming ([`reader`]) and in parallel, each worker taking the next file (largest
//! first) when it is done with one, so memory stays bounded whatever the campaign's
//! size and the workers finish together.
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use hopbench_model::params::Params;
use hopbench_recording::measurement::{OmegaFSource, RecordingSplit};
use hopbench_recording::writer::Measured;

pub mod closed_form;
pub mod compare;
pub mod leverage;
pub mod plots;
pub mod report;
pub mod score;
pub mod sidecar;
pub mod spooled;

pub use closed_form::Landing;
pub use hopbench_recording::measurement::{BrakeMeasurement, BrakeSample, Settle, Tracking};
pub use hopbench_recording::reader::{ReadStats, Truncation};
pub use leverage::LeverageOutcome;
pub use report::{Report, SummaryRow};
pub use score::Verdict;
pub use spooled::SpooledReport;

/// Which model turns a braking response into a landing.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum ModelChoice {
    /// The paper's closed form (hop7, hop9, hop11, hop13).
    ClosedForm,
    /// The leverage phase (hop2) over the measured response, then the flight.
    Leverage,
    /// Both; the verdict follows the closed form, the leverage landing is reported
    /// beside it with the distance between the two.
    Both,
}

impl ModelChoice {
    /// Every choice, in the order the command line lists them.
    pub const ALL: [ModelChoice; 3] = [
        ModelChoice::ClosedForm,
        ModelChoice::Leverage,
        ModelChoice::Both,
    ];

    /// The choice named `name` ([`ModelChoice::as_str`]), if any.
    pub fn from_name(name: &str) -> Option<ModelChoice> {
        Self::ALL.into_iter().find(|m| m.as_str() == name)
    }

    /// The name used on the command line and in sidecars.
    pub fn as_str(self) -> &'static str {
        match self {
            ModelChoice::ClosedForm => "closed-form",
            ModelChoice::Leverage => "leverage",
            ModelChoice::Both => "both",
        }
    }
}

/// How to replay.
#[derive(Debug, Clone)]
pub struct ReplayOptions {
    /// Robot parameters (the paper's by default).
    pub params: Params,
    /// Model used for the verdict.
    pub model: ModelChoice,
    /// Tolerance on the relative distance error (0.10 = 10 %).
    pub tolerance: f64,
    /// Keep a thinned trace of every braking response, for plots.
    pub keep_traces: bool,
    /// Worker threads (`None`: one per core).
    pub threads: Option<usize>,
}

impl Default for ReplayOptions {
    fn default() -> Self {
        Self {
            params: Params::default_paper(),
            model: ModelChoice::ClosedForm,
            tolerance: 0.10,
            keep_traces: false,
            threads: None,
        }
    }
}

/// Why a replay could not run.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    /// A path given does not exist.
    #[error("no such file or folder: {path}")]
    Missing {
        /// The path.
        path: PathBuf,
    },
    /// A folder given holds no `.mcap` file.
    #[error("folder {path} holds no .mcap recordings")]
    EmptyFolder {
        /// The folder.
        path: PathBuf,
    },
    /// No path was given.
    #[error("no recordings given")]
    NoPaths,
    /// A file could not be read.
    #[error("cannot read {path}: {source}")]
    Io {
        /// The file or folder.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// A recording could not be read.
    #[error(transparent)]
    Read(#[from] hopbench_recording::reader::ReadError),
    /// The tolerance is not a fraction in (0, 1).
    #[error("tolerance {0} is not a fraction between 0 and 1 (e.g. 0.10 for 10 %)")]
    BadTolerance(f64),
    /// The worker pool could not start.
    #[error("cannot start the replay workers: {0}")]
    Pool(#[source] rayon::ThreadPoolBuildError),
    /// The temporary file that holds the files' results for the report could not
    /// be written or read back.
    #[error("cannot keep the replays in a temporary file: {source}")]
    Spool {
        /// What failed.
        source: std::io::Error,
    },
    /// Writing an output (plot, sidecar) failed.
    #[error("cannot write {path}: {source}")]
    Write {
        /// The file.
        path: PathBuf,
        /// What failed.
        source: OutputError,
    },
}

/// What failed while writing an output file of the replay.
#[derive(Debug, thiserror::Error)]
pub enum OutputError {
    /// The file or its folder could not be written.
    #[error("{0}")]
    Io(#[from] std::io::Error),
    /// The sidecar could not be serialized.
    #[error("{0}")]
    Json(#[from] serde_json::Error),
    /// A figure could not be drawn (the plotting backend's error).
    #[error("{0}")]
    Draw(#[source] Box<dyn std::error::Error + Send + Sync>),
}

/// A thinned braking response for plots, time relative to brake start.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Trace {
    /// The samples, at most [`TRACE_POINTS`] of them.
    pub samples: Vec<BrakeSample>,
}

/// Most samples kept per trace.
pub const TRACE_POINTS: usize = 1500;

/// The replay of one experiment.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ExperimentResult {
    /// Experiment id.
    pub id: String,
    /// The recording it came from.
    pub file: PathBuf,
    /// Surface slope, deg, if the experiment is a hop.
    pub slope_deg: Option<f64>,
    /// Target distance, m, if the experiment is a hop.
    pub target_m: Option<f64>,
    /// Commanded omega_f, rad/s.
    pub omega_target_rad_s: f64,
    /// Commanded braking time, s (`None`: maximum effort).
    pub brake_time_target_s: Option<f64>,
    /// How the spin-up ended: settled, or braked on the settle timeout.
    pub settle: Settle,
    /// The measured response, when it could be measured.
    pub measurement: Option<BrakeMeasurement>,
    /// The closed form's landing.
    pub closed_form: Option<Landing>,
    /// The leverage model's result (computed for every measured hop).
    pub leverage: Option<LeverageOutcome>,
    /// Landing distance of the model used for the verdict, m.
    pub distance_m: Option<f64>,
    /// Relative error of that distance.
    pub rel_error: Option<f64>,
    /// The verdict.
    pub verdict: Verdict,
    /// Why the experiment is invalid, or notes (faults, missing end record).
    pub reason: Option<String>,
    /// The braking response, with `keep_traces`.
    #[serde(skip)]
    pub trace: Option<Trace>,
}

impl ExperimentResult {
    /// The speed at brake start against the commanded speed, as the per-target table
    /// counts it: the target distance, the relative deviation and whether the speed
    /// was the first brake sample's; `None` without a target, a measurement or a
    /// positive commanded speed.
    pub fn brake_start_deviation(&self) -> Option<(f64, f64, bool)> {
        let (Some(t), Some(m)) = (self.target_m, self.measurement.as_ref()) else {
            return None;
        };
        if self.omega_target_rad_s.is_nan() || self.omega_target_rad_s <= 0.0 {
            return None;
        }
        let dev = m.omega_f_rad_s / self.omega_target_rad_s - 1.0;
        let first = m.omega_f_source == OmegaFSource::FirstBrakeSample;
        Some((t, dev, first))
    }

    /// Whether the brake fired on the settle timeout; `None` without a brake (the
    /// journal's `settle_timeout`).
    pub fn settle_timeout(&self) -> Option<bool> {
        (self.settle != Settle::NoBrake).then(|| self.settle.is_timeout())
    }

    /// Leverage landing minus closed-form landing, m, when both were computed.
    pub fn models_apart_m(&self) -> Option<f64> {
        Some(self.leverage?.landing.distance_m - self.closed_form?.distance_m)
    }
}

/// The replay of one file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FileResult {
    /// What reading found (messages, truncation, undecodable payloads).
    pub stats: ReadStats,
    /// Telemetry samples outside any experiment.
    pub orphan_samples: u64,
    /// Its experiments, in file order (moved into [`Report::experiments`] by the report).
    pub experiments: Vec<ExperimentResult>,
    /// How many experiments the file held (0: not a hopbench recording, or its start
    /// records were lost).
    pub experiments_read: usize,
}

/// Expands `paths` (files or folders, folders searched recursively for `*.mcap`) into
/// a sorted list of recordings.
///
/// Errors: a path that does not exist, a folder without recordings, no paths at all.
pub fn collect_paths(paths: &[PathBuf]) -> Result<Vec<PathBuf>, ReplayError> {
    if paths.is_empty() {
        return Err(ReplayError::NoPaths);
    }
    let mut out = Vec::new();
    for path in paths {
        let meta = std::fs::metadata(path).map_err(|e| match e.kind() {
            std::io::ErrorKind::NotFound => ReplayError::Missing { path: path.clone() },
            _ => ReplayError::Io {
                path: path.clone(),
                source: e,
            },
        })?;
        if meta.is_dir() {
            let before = out.len();
            walk(path, &mut out)?;
            if out.len() == before {
                return Err(ReplayError::EmptyFolder { path: path.clone() });
            }
        } else {
            out.push(path.clone());
        }
    }
    out.sort();
    out.dedup();
    Ok(out)
}

fn walk(dir: &Path, out: &mut Vec<PathBuf>) -> Result<(), ReplayError> {
    let io = |source| ReplayError::Io {
        path: dir.to_path_buf(),
        source,
    };
    for entry in std::fs::read_dir(dir).map_err(io)? {
        let path = entry.map_err(io)?.path();
        if path.is_dir() {
            walk(&path, out)?;
        } else if path.extension().is_some_and(|e| e == "mcap") {
            out.push(path);
        }
    }
    Ok(())
}

/// Replays one recording.
///
/// Errors: the file cannot be read or is not an MCAP file. A truncated file is not an
/// error: see [`ReadStats::truncation`].
pub fn score_file(path: &Path, options: &ReplayOptions) -> Result<FileResult, ReplayError> {
    let mut split = RecordingSplit::default();
    let mut done = Vec::new();
    let stats = hopbench_recording::reader::read_recording_as::<
        hopbench_recording::telemetry_json::ReplaySample,
    >(path, |item| {
        split.item(item);
        done.extend(split.take_done().map(|d| evaluate(d, path, options)));
    })?;
    let (rest, orphan_samples) = split.finish();
    done.extend(rest.into_iter().map(|d| evaluate(d, path, options)));
    Ok(FileResult {
        stats,
        orphan_samples,
        experiments_read: done.len(),
        experiments: done,
    })
}

/// Scores a recording from what its recorder measured as it wrote it
/// ([`Recorder::measure`](hopbench_recording::writer::Recorder::measure)), without
/// reading the file: the same [`FileResult`] as [`score_file`] of the finished file
/// (the same items split the same way, the same read statistics), kept like
/// [`score_file_kept`] with the file's size and modification time now.
pub fn score_measured(measured: Measured, options: &ReplayOptions) -> Scored {
    let Measured {
        stats,
        experiments,
        orphan_samples,
    } = measured;
    let path = stats.path.clone();
    let stamp = stamp_of(&path);
    let experiments: Vec<ExperimentResult> = experiments
        .into_iter()
        .map(|d| evaluate(d, &path, options))
        .collect();
    Scored {
        result: FileResult {
            stats,
            orphan_samples,
            experiments_read: experiments.len(),
            experiments,
        },
        stamp,
    }
}

/// A recording that could not be read at all: not scored, listed in the report.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct Unreadable {
    /// The file.
    pub path: PathBuf,
    /// Why it could not be read.
    pub error: String,
}

/// A file's replay with the size and modification time the file had when it was
/// read: [`score_paths_known`] uses it instead of reading the file again only while
/// the file still has both.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Scored {
    result: FileResult,
    stamp: Option<(u64, std::time::SystemTime)>,
}

fn stamp_of(path: &Path) -> Option<(u64, std::time::SystemTime)> {
    let m = std::fs::metadata(path).ok()?;
    Some((m.len(), m.modified().ok()?))
}

/// [`score_file`], keeping the result for a later [`score_paths_known`] of a folder
/// that holds the file.
///
/// Errors: as [`score_file`].
pub fn score_file_kept(path: &Path, options: &ReplayOptions) -> Result<Scored, ReplayError> {
    let stamp = stamp_of(path);
    let result = score_file(path, options)?;
    Ok(Scored { result, stamp })
}

impl Scored {
    /// The replay of the file.
    pub fn result(&self) -> &FileResult {
        &self.result
    }
}

/// Replays kept for a later [`score_paths_known`] outside memory: each
/// [`Scored`] is appended to an anonymous temporary file (postcard, length-prefixed,
/// exact to the bit), so that a campaign's memory does not grow with the experiments
/// it flies; [`KeptReplays::into_known`] reads them back for the closing report.
///
/// Keeping is an optimisation only: a replay that cannot be kept (the temporary
/// file cannot be written, a path that is not UTF-8) is not, and the closing report
/// reads that file again, so the report is the same either way. Traces
/// ([`ReplayOptions::keep_traces`]) are not kept.
#[derive(Debug, Default)]
pub struct KeptReplays {
    file: Option<std::io::BufWriter<std::fs::File>>,
    kept: usize,
    broken: bool,
}

impl KeptReplays {
    /// No replay kept yet; the temporary file is created with the first.
    pub fn new() -> Self {
        Self::default()
    }

    /// Replays kept so far.
    pub fn len(&self) -> usize {
        self.kept
    }

    /// Whether no replay was kept.
    pub fn is_empty(&self) -> bool {
        self.kept == 0
    }

    /// Keeps the replay `scored` of the file at `path`. Returns false when it could
    /// not be kept (then no replay kept before or after is used either, see
    /// [`KeptReplays::into_known`]).
    pub fn keep(&mut self, path: &Path, scored: &Scored) -> bool {
        if self.broken {
            return false;
        }
        let ok = self.append(path, scored).is_ok();
        if ok {
            self.kept += 1;
        } else {
            self.broken = true;
        }
        ok
    }

    fn append(&mut self, path: &Path, scored: &Scored) -> std::io::Result<()> {
        use std::io::Write;
        let bytes = postcard::to_allocvec(&(path, scored)).map_err(std::io::Error::other)?;
        if self.file.is_none() {
            self.file = Some(std::io::BufWriter::new(tempfile::tempfile()?));
        }
        let file = self.file.as_mut().expect("just created");
        let len = u32::try_from(bytes.len()).map_err(std::io::Error::other)?;
        file.write_all(&len.to_le_bytes())?;
        file.write_all(&bytes)
    }

    /// Every replay kept, by path, for [`score_paths_known`]: an index of the
    /// temporary file (each path and where its replay is), each replay read back only
    /// when the closing report asks for it. Empty when any could not be kept or the
    /// temporary file cannot be read back: every file is then read again.
    pub fn into_known(self) -> KnownReplays {
        if self.broken {
            return KnownReplays::default();
        }
        let Some(file) = self.file else {
            return KnownReplays::default();
        };
        Self::index(file, self.kept).unwrap_or_default()
    }

    fn index(
        file: std::io::BufWriter<std::fs::File>,
        kept: usize,
    ) -> std::io::Result<KnownReplays> {
        use std::io::{Read, Seek};
        let mut file = file.into_inner().map_err(|e| e.into_error())?;
        file.rewind()?;
        let mut reader = std::io::BufReader::new(&file);
        let mut index = std::collections::HashMap::with_capacity(kept);
        let mut buf = Vec::new();
        let mut offset = 0u64;
        for _ in 0..kept {
            let mut len = [0u8; 4];
            reader.read_exact(&mut len)?;
            let len = u32::from_le_bytes(len);
            buf.resize(len as usize, 0);
            reader.read_exact(&mut buf)?;
            // The path comes first: the replay itself is not decoded here.
            let (path, _): (PathBuf, _) =
                postcard::take_from_bytes(&buf).map_err(std::io::Error::other)?;
            index.insert(path, (offset + 4, len));
            offset += 4 + u64::from(len);
        }
        drop(reader);
        Ok(KnownReplays {
            index,
            file: Some(file),
            memory: Default::default(),
        })
    }
}

/// Replays known for [`score_paths_known`], by path: those a [`KeptReplays`] kept in
/// its temporary file (read back one at a time, when asked for), or a map of them in
/// memory.
#[derive(Debug, Default)]
pub struct KnownReplays {
    /// Where each kept replay is in `file`: offset and length.
    index: std::collections::HashMap<PathBuf, (u64, u32)>,
    file: Option<std::fs::File>,
    memory: std::collections::HashMap<PathBuf, Scored>,
}

impl KnownReplays {
    /// Replays known.
    pub fn len(&self) -> usize {
        self.index.len() + self.memory.len()
    }

    /// Whether none is known.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The replay known for `path`, if any (`None` as well when it cannot be read
    /// back: the file is then read again).
    pub fn get(&self, path: &Path) -> Option<Scored> {
        if let Some(s) = self.memory.get(path) {
            return Some(s.clone());
        }
        use std::os::unix::fs::FileExt;
        let &(offset, len) = self.index.get(path)?;
        let mut buf = vec![0u8; len as usize];
        self.file.as_ref()?.read_exact_at(&mut buf, offset).ok()?;
        let (_, scored): (PathBuf, Scored) = postcard::from_bytes(&buf).ok()?;
        Some(scored)
    }
}

impl From<std::collections::HashMap<PathBuf, Scored>> for KnownReplays {
    fn from(memory: std::collections::HashMap<PathBuf, Scored>) -> Self {
        KnownReplays {
            memory,
            ..KnownReplays::default()
        }
    }
}

/// [`score_paths_spooled`] that takes each file's replay from `known` (by path) when
/// the file is unchanged since (same size and modification time), and reads every
/// other file: a campaign scores each recording as it is flown and its closing report
/// is then the same as a fresh replay of the folder without reading every file
/// twice. Each known replay is read back by the worker that needs it and goes to the
/// report's spool, so they are never all in memory.
///
/// Errors: as [`score_paths_spooled`].
pub fn score_paths_known(
    paths: &[PathBuf],
    options: &ReplayOptions,
    known: impl Into<KnownReplays>,
) -> Result<SpooledReport, ReplayError> {
    let known = known.into();
    score_paths_spooled_with(paths, options, |path| {
        let k = known.get(path)?;
        (k.stamp.is_some() && k.stamp == stamp_of(path)).then_some(k.result)
    })
}

/// Replays every recording under `paths` (files or folders) in parallel and builds
/// the report in memory, every experiment held (with its trace when
/// [`ReplayOptions::keep_traces`]): for plots, sidecars and comparisons.
/// [`score_paths_spooled`] gives the same report without holding the experiments.
///
/// Every readable file is scored; a file that cannot be read at all (not MCAP, an
/// I/O error) is listed in [`Report::unreadable`] with its error and the others are
/// scored regardless.
///
/// Errors: see [`collect_paths`]; a tolerance out of range; the worker pool.
pub fn score_paths(paths: &[PathBuf], options: &ReplayOptions) -> Result<Report, ReplayError> {
    let (files, pool) = prepare(paths, options)?;
    let results = score_in_pool(&pool, &files, |f| score_file(f, options));
    let mut read = Vec::with_capacity(results.len());
    let mut unreadable = Vec::new();
    for (path, result) in files.iter().zip(results) {
        match result {
            Ok(r) => read.push(r),
            Err(e) => unreadable.push(Unreadable {
                path: path.clone(),
                error: e.to_string(),
            }),
        }
    }
    let mut report = Report::new(read, options);
    report.unreadable = unreadable;
    Ok(report)
}

/// [`score_paths`] with each file's result put in a temporary file as soon as it
/// is scored instead of memory: the report (text, JSON, CSV) is the same to the
/// byte, and memory stays that of one file's experiments per worker whatever the
/// number of files and experiments. This is the entry point for campaigns and
/// `hopbench replay`. Traces are not kept.
///
/// Errors: as [`score_paths`]; the temporary file cannot be written or read back.
pub fn score_paths_spooled(
    paths: &[PathBuf],
    options: &ReplayOptions,
) -> Result<SpooledReport, ReplayError> {
    score_paths_spooled_with(paths, options, |_| None)
}

/// The files under `paths` and the worker pool, once the options are checked.
fn prepare(
    paths: &[PathBuf],
    options: &ReplayOptions,
) -> Result<(Vec<PathBuf>, rayon::ThreadPool), ReplayError> {
    if !(0.0..1.0).contains(&options.tolerance) || options.tolerance == 0.0 {
        return Err(ReplayError::BadTolerance(options.tolerance));
    }
    let files = collect_paths(paths)?;
    let mut builder = rayon::ThreadPoolBuilder::new();
    if let Some(n) = options.threads {
        builder = builder.num_threads(n);
    }
    let pool = builder.build().map_err(ReplayError::Pool)?;
    Ok((files, pool))
}

fn score_paths_spooled_with(
    paths: &[PathBuf],
    options: &ReplayOptions,
    known: impl Fn(&Path) -> Option<FileResult> + Sync,
) -> Result<SpooledReport, ReplayError> {
    let (files, pool) = prepare(paths, options)?;
    let spool_error = |source| ReplayError::Spool { source };
    let options = ReplayOptions {
        keep_traces: false,
        ..options.clone()
    };
    let writer = std::sync::Mutex::new(spooled::SpoolWriter::new().map_err(spool_error)?);
    let results = score_in_pool(&pool, &files, |f| {
        let result = match known(f) {
            Some(r) => r,
            None => score_file(f, &options)?,
        };
        // Encoded on the worker's thread; only the append holds the lock.
        let bytes = spooled::encode(&result).map_err(spool_error)?;
        let slot = writer
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .append(&bytes);
        Ok(slot.map_err(spool_error))
    });
    let mut slots = Vec::with_capacity(results.len());
    let mut unreadable = Vec::new();
    for (path, result) in files.iter().zip(results) {
        match result {
            Ok(slot) => slots.push(slot?),
            Err(ReplayError::Spool { source }) => return Err(ReplayError::Spool { source }),
            Err(e) => unreadable.push(Unreadable {
                path: path.clone(),
                error: e.to_string(),
            }),
        }
    }
    drop(files);
    let writer = writer.into_inner().unwrap_or_else(|p| p.into_inner());
    let file = writer.finish().map_err(spool_error)?;
    SpooledReport::build(&options, Some(file), slots, unreadable)
}

/// Runs `score` on every file on the pool's threads and returns the results in the
/// order of `files`. The work is handed out one file at a time, largest first, from
/// one shared counter: a thread that finishes takes the next file, so the threads
/// end within about one file of each other (the smallest ones come last) whatever
/// the files' sizes, and no thread waits on a batch of files another one holds.
fn score_in_pool<T: Send>(
    pool: &rayon::ThreadPool,
    files: &[PathBuf],
    score: impl Fn(&Path) -> T + Sync,
) -> Vec<T> {
    use std::sync::atomic::{AtomicUsize, Ordering};
    let mut order: Vec<(u64, usize)> = files
        .iter()
        .enumerate()
        .map(|(i, f)| (std::fs::metadata(f).map_or(0, |m| m.len()), i))
        .collect();
    order.sort_by_key(|&(bytes, i)| (std::cmp::Reverse(bytes), i));
    let next = AtomicUsize::new(0);
    let done = pool.broadcast(|_| {
        let mut mine = Vec::new();
        loop {
            let k = next.fetch_add(1, Ordering::Relaxed);
            let Some(&(_, i)) = order.get(k) else {
                break;
            };
            mine.push((i, score(&files[i])));
        }
        mine
    });
    let mut results: Vec<Option<T>> = (0..files.len()).map(|_| None).collect();
    for (i, r) in done.into_iter().flatten() {
        results[i] = Some(r);
    }
    results
        .into_iter()
        .map(|r| r.expect("every file is taken once"))
        .collect()
}

/// Measures, models and scores one experiment.
fn evaluate(
    data: hopbench_recording::measurement::ExperimentData,
    path: &Path,
    options: &ReplayOptions,
) -> ExperimentResult {
    let params = &options.params;
    let start = &data.start;
    let mut notes = Vec::new();
    if !data.faults.is_empty() {
        notes.push(format!("faults: {}", data.faults.join(", ")));
    }
    if data.end.is_none() {
        notes.push("no end record (recording cut?)".to_string());
    }
    if let Some(n) = data.end.as_ref().map(|e| e.host_link.duplicates) {
        if n > 0 {
            notes.push(format!("{n} frames received twice, the copies dropped"));
        }
    }
    notes.extend(
        data.excluded_chunks
            .iter()
            .map(|c| format!("{c} (events may be missing)")),
    );
    let trace = options.keep_traces.then(|| thin_trace(&data));
    let mut result = ExperimentResult {
        id: start.id.clone(),
        file: path.to_path_buf(),
        slope_deg: start.slope_deg,
        target_m: start.target_m,
        omega_target_rad_s: start.omega_target_rad_s,
        brake_time_target_s: start.brake_time_s,
        settle: data.settle,
        measurement: None,
        closed_form: None,
        leverage: None,
        distance_m: None,
        rel_error: None,
        verdict: Verdict::Invalid,
        reason: None,
        trace,
    };
    let m = match data.measurement {
        Ok(m) => {
            hopbench_recording::measurement::with_torque(m, params.robot.flywheel_inertia_kg_m2)
        }
        Err(why) => {
            notes.insert(0, why);
            result.reason = Some(notes.join("; "));
            return result;
        }
    };
    result.measurement = Some(m);
    let (Some(slope), Some(target)) = (start.slope_deg, start.target_m) else {
        notes.insert(
            0,
            "not a hop: no slope or target in the start record".into(),
        );
        result.reason = Some(notes.join("; "));
        return result;
    };
    let cf = match closed_form::closed_form(params, m.omega_f_rad_s, m.brake_time_s, slope) {
        Ok(cf) => cf,
        Err(e) => {
            notes.insert(0, format!("closed form refused the response: {e}"));
            result.reason = Some(notes.join("; "));
            return result;
        }
    };
    result.closed_form = Some(cf);
    // The leverage phase is integrated for every experiment (cheap next to reading
    // the file), so that every report says whether the closed form's assumption held;
    // `model` only chooses which landing is scored.
    result.leverage = leverage::leverage(params, &data.window, slope, m.brake_time_s);
    if let Some(lev) = result.leverage {
        if lev.lifted_off_early {
            notes.push(format!(
                "lift-off {:.3} s (± {:.3} s) after brake start, before the brake ended \
                 ({:.3} s): the closed form's pivot assumption breaks ({:.0} % of the momentum \
                 transferred)",
                lev.lift_off_s,
                lev.lift_off_sigma_s,
                m.brake_time_s,
                lev.transfer_fraction * 100.0
            ));
        }
    }
    let distance = match options.model {
        ModelChoice::ClosedForm | ModelChoice::Both => Some(cf.distance_m),
        ModelChoice::Leverage => result.leverage.map(|l| l.landing.distance_m),
    };
    match distance {
        Some(d) => {
            let (e, v) = score::score(d, target, options.tolerance);
            result.distance_m = Some(d);
            result.rel_error = e.is_finite().then_some(e);
            result.verdict = v;
        }
        None => notes.insert(0, "too few brake samples for the leverage model".into()),
    }
    result.reason = (!notes.is_empty()).then(|| notes.join("; "));
    result
}

fn thin_trace(data: &hopbench_recording::measurement::ExperimentData) -> Trace {
    let all = data.pre_brake.len() + data.window.len();
    let stride = all.div_ceil(TRACE_POINTS).max(1);
    let samples = data
        .pre_brake
        .iter()
        .chain(data.window.iter())
        .step_by(stride)
        .copied()
        .collect();
    Trace { samples }
}

#[cfg(test)]
mod damaged_tests;
#[cfg(test)]
mod leverage_tests;
#[cfg(test)]
mod spooled_tests;
#[cfg(test)]
mod tests;
