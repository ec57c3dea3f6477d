//! Flies a resolved campaign: every experiment through a device session, one
//! recording each, journaled as it finishes, invalid ones retried at the end, and the
//! replay report of the whole output folder at the end.
//!
//! Against the mock, experiments run concurrently, one worker per core, each worker
//! a thread with its own single-threaded runtime, and each experiment on a fresh
//! simulated device seeded from the campaign seed, the experiment id and the attempt
//! ([`super::plan::device_seed`]): results do not depend on which worker flew what,
//! nor on an interruption. With a real board there is one device: one worker, one
//! session for the whole campaign.
//!
//! The device is a [`Target`]: the mock, a serial port, or a device the caller holds
//! open (the daemon's), with the caller's [`super::flight::LinkWatch`] on every link.
//! Progress goes to the caller's function ([`super::progress`]) after every
//! journaled attempt.
//!
//! A shutdown request (Ctrl-C, SIGTERM) is one signal for everything: each worker
//! stops its motor (a controlled stop inside the experiment), no new experiment
//! starts, and the experiments cut short are not journaled, so `--resume` flies them
//! again; nothing journaled is redone.
use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::sync::{mpsc, Mutex};
use std::time::Instant;

use serde::Serialize;
use tokio_util::sync::CancellationToken;

use super::file::{Campaign, CampaignFileError};
use super::flight::{spec_for_plan, FlightError, Flyer, Target};
use super::journal::{
    sha256_hex, AttemptVerdict, Journal, JournalEntry, JournalError, RunKind, JOURNAL_FILE,
};
use super::plan::{campaign_params, device_seed, PlannedExperiment, PlanningError, ResolvedPlan};
use super::progress::{Progress, Step};
use super::run_folder::{self, RunFolderError, RunInputs, StoredInput};
use super::schedule::{next_round, recording_name, Task};
use super::tally::{retried_and_still_invalid, PlanIndex, Tally};
use crate::experiment::{ExperimentOutcome, ExperimentSpec};
use crate::replay::{self, ModelChoice, ReplayOptions, SpooledReport, Verdict};
use hopbench_model::params::{Params, ParamsError};
use hopbench_recording::writer::{sync_folder, Recorder, RenameSync};
use hopbench_recording::Outcome;
use hopbench_sim::FaultConfig;

/// Name of the copy of the campaign file stored with the recordings.
pub const CAMPAIGN_COPY: &str = "campaign.toml";
/// Name of the robot file stored with the recordings.
pub const ROBOT_COPY: &str = "robot.toml";
/// Name of the resolved plan stored with the recordings.
pub const PLAN_FILE: &str = "plan.json";

/// Why a campaign could not run.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    /// The campaign file was refused.
    #[error(transparent)]
    File(#[from] CampaignFileError),
    /// The robot file was refused.
    #[error(transparent)]
    Params(#[from] ParamsError),
    /// The plan was refused.
    #[error(transparent)]
    Planning(#[from] PlanningError),
    /// The journal could not be used.
    #[error(transparent)]
    Journal(#[from] JournalError),
    /// The output folder could not be used (see [`run_folder`]).
    #[error(transparent)]
    Folder(#[from] RunFolderError),
    /// The campaign file could not be read.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// What the system said.
        source: std::io::Error,
    },
    /// `--resume` with a campaign whose plan differs from the journaled one.
    #[error(
        "cannot resume {out}: its journal belongs to campaign {journaled:?} with another plan \
         (the campaign file, robot file or planner changed); use another --out"
    )]
    PlanChanged {
        /// The output folder.
        out: PathBuf,
        /// The campaign named in the journal.
        journaled: String,
    },
    /// More than one worker asked for with one real device.
    #[error("a real device runs one experiment at a time: --workers {0} needs --device mock")]
    Workers(usize),
    /// The device could not be reached or a recording could not be written; the
    /// campaign stopped there (resume with `--resume`).
    #[error(
        "experiment {id}: {source}; every journaled experiment is kept: continue with --resume"
    )]
    Experiment {
        /// The experiment (`-` when a worker failed before its first one).
        id: String,
        /// What failed.
        #[source]
        source: AttemptError,
    },
    /// The final replay failed.
    #[error("replay of the campaign folder: {0}")]
    Replay(#[from] replay::ReplayError),
}

/// Why one attempt could not be flown, scored or journaled (see
/// [`RunError::Experiment`]).
#[derive(Debug, thiserror::Error)]
pub enum AttemptError {
    /// The device, the design or the recording failed.
    #[error(transparent)]
    Flight(#[from] FlightError),
    /// The recording could not be scored.
    #[error("scoring {path}: {source}")]
    Score {
        /// The recording.
        path: PathBuf,
        /// What the replay said.
        #[source]
        source: replay::ReplayError,
    },
    /// A worker could not start its runtime.
    #[error("cannot start a runtime: {0}")]
    Runtime(#[source] std::io::Error),
}

impl AttemptError {
    /// Whether the device itself failed ([`FlightError::is_device_lost`]).
    pub fn is_device_lost(&self) -> bool {
        matches!(self, AttemptError::Flight(e) if e.is_device_lost())
    }
}

/// A campaign loaded, validated and planned; nothing has moved yet.
#[derive(Debug, Clone)]
pub struct Prepared {
    /// The campaign file's text, stored with the recordings.
    pub text: String,
    /// The validated campaign.
    pub campaign: Campaign,
    /// The robot parameters flown with.
    pub params: Params,
    /// The resolved plan.
    pub plan: ResolvedPlan,
}

impl Prepared {
    /// Loads `file`, its robot file (or `global_robot`, or the defaults) and plans it.
    pub fn load(file: &Path, global_robot: Option<&Path>) -> Result<Self, RunError> {
        let campaign = Campaign::load(file)?;
        let text = std::fs::read_to_string(file).map_err(|source| RunError::Io {
            path: file.to_path_buf(),
            source,
        })?;
        let params = campaign_params(&campaign, global_robot)?;
        let plan = ResolvedPlan::resolve(&campaign, &params)?;
        Ok(Prepared {
            text,
            campaign,
            params,
            plan,
        })
    }

    /// The replay options the campaign is scored with (also for `hopbench replay`
    /// with the same robot file and tolerance).
    pub fn replay_options(&self, threads: Option<usize>) -> ReplayOptions {
        ReplayOptions {
            params: self.params.clone(),
            model: ModelChoice::ClosedForm,
            tolerance: self.campaign.tolerance,
            keep_traces: false,
            threads,
        }
    }
}

/// How to run.
#[derive(Debug, Clone)]
pub struct RunOptions {
    /// The device, and who watches its links.
    pub target: Target,
    /// Output folder.
    pub out: PathBuf,
    /// Continue the journal in `out` instead of starting a new campaign.
    pub resume: bool,
    /// Concurrent experiments (mock only); `None`: one per core with the mock.
    pub workers: Option<usize>,
    /// Link faults injected into the simulated devices (none by default; tests).
    pub mock_faults: FaultConfig,
}

/// One attempt flown in this run.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Flown {
    /// Index of its experiment in the plan.
    pub experiment: usize,
    /// Its journal entry.
    pub entry: JournalEntry,
    /// Device time it took, s.
    pub device_time_s: f64,
    /// Telemetry samples recorded.
    pub samples: u64,
}

/// What a run did. The attempts are not held: they are in the journal of the output
/// folder ([`RunSummary::journal_path`]), read back streaming for what lists them.
#[derive(Debug)]
pub struct RunSummary {
    /// Output folder.
    pub out: PathBuf,
    /// Attempts found in the journal when the run started.
    pub resumed_attempts: usize,
    /// Attempts flown by this run.
    pub flown: usize,
    /// Telemetry samples recorded by the attempts flown by this run.
    pub samples: u64,
    /// The latest attempt of each experiment and the counts at the end (earlier runs
    /// included).
    pub tally: Tally,
    /// Set when a shutdown request cut the run short.
    pub interrupted: bool,
    /// Device time of the attempts flown by this run, s.
    pub device_time_s: f64,
    /// Wall time of this run's flying, s.
    pub wall_s: f64,
    /// Concurrent workers used.
    pub workers: usize,
    /// The replay of the output folder (absent when interrupted), its experiments in
    /// a temporary file: a long campaign's closing report is not held in memory.
    pub report: Option<SpooledReport>,
}

impl RunSummary {
    /// The journal holding every attempt (earlier runs included).
    pub fn journal_path(&self) -> PathBuf {
        self.out.join(JOURNAL_FILE)
    }

    /// Every journaled attempt in the order written, read from the journal one at a
    /// time.
    ///
    /// Errors: the journal cannot be read.
    pub fn for_each_attempt(&self, visit: impl FnMut(JournalEntry)) -> Result<(), JournalError> {
        Journal::read_with(&self.journal_path(), visit).map(|_| ())
    }

    /// Experiments whose latest attempt is still invalid (that attempt, with its
    /// reason), in the order the experiments were first journaled.
    ///
    /// Errors: the journal cannot be read.
    pub fn still_invalid(&self) -> Result<Vec<JournalEntry>, JournalError> {
        Ok(retried_and_still_invalid(&self.journal_path())?.1)
    }

    /// Attempts that were retried (an invalid attempt followed by another), in
    /// journal order.
    ///
    /// Errors: the journal cannot be read.
    pub fn retried(&self) -> Result<Vec<JournalEntry>, JournalError> {
        Ok(retried_and_still_invalid(&self.journal_path())?.0)
    }
}

impl RunSummary {
    /// The result of `hopbench campaign run --json`: the campaign's name, plan,
    /// attempts, counts, times and report, streamed ([`RunJson`]).
    pub fn json<'a>(&'a self, prepared: &'a Prepared) -> RunJson<'a> {
        RunJson {
            prepared,
            summary: self,
        }
    }
}

/// [`RunSummary::json`]: an object with the keys `attempts`, `campaign`,
/// `device_time_s`, `flown`, `interrupted`, `out`, `plan`, `report`,
/// `resumed_attempts`, `retried`, `still_invalid`, `wall_s` and `workers`, in that
/// (a `serde_json::Value`'s) order, with each value as its `Value` writes it. The
/// plan's experiments, the attempts and the report are written one element at a
/// time, so that printing a long campaign's result does not build its whole JSON.
pub struct RunJson<'a> {
    prepared: &'a Prepared,
    summary: &'a RunSummary,
}

fn value_of<T: Serialize + ?Sized, E: serde::ser::Error>(v: &T) -> Result<serde_json::Value, E> {
    serde_json::to_value(v).map_err(E::custom)
}

fn to_value<T: Serialize>(v: &T) -> serde_json::Value {
    serde_json::to_value(v).unwrap_or(serde_json::Value::Null)
}

impl Serialize for RunJson<'_> {
    fn serialize<S: serde::Serializer>(&self, ser: S) -> Result<S::Ok, S::Error> {
        use serde::ser::{Error, SerializeMap};
        let (p, s) = (self.prepared, self.summary);
        let (retried, still_invalid) =
            retried_and_still_invalid(&s.journal_path()).map_err(S::Error::custom)?;
        let mut m = ser.serialize_map(Some(13))?;
        m.serialize_entry("attempts", &Attempts(s))?;
        m.serialize_entry("campaign", &p.campaign.name)?;
        m.serialize_entry("device_time_s", &value_of::<_, S::Error>(&s.device_time_s)?)?;
        m.serialize_entry("flown", &s.flown)?;
        m.serialize_entry("interrupted", &s.interrupted)?;
        m.serialize_entry("out", &value_of::<_, S::Error>(&s.out)?)?;
        m.serialize_entry("plan", &PlanJson(&p.plan))?;
        m.serialize_entry("report", &s.report.as_ref().map(|r| r.json()))?;
        m.serialize_entry("resumed_attempts", &s.resumed_attempts)?;
        m.serialize_entry("retried", &value_of::<_, S::Error>(&retried)?)?;
        m.serialize_entry("still_invalid", &value_of::<_, S::Error>(&still_invalid)?)?;
        m.serialize_entry("wall_s", &value_of::<_, S::Error>(&s.wall_s)?)?;
        m.serialize_entry("workers", &s.workers)?;
        m.end()
    }
}

/// Every journaled attempt as its `serde_json::Value` writes it, read from the
/// journal and written one at a time.
struct Attempts<'a>(&'a RunSummary);

impl Serialize for Attempts<'_> {
    fn serialize<S: serde::Serializer>(&self, ser: S) -> Result<S::Ok, S::Error> {
        use serde::ser::{Error, SerializeSeq};
        let mut seq = ser.serialize_seq(None)?;
        let mut failed = None;
        self.0
            .for_each_attempt(|e| {
                if failed.is_none() {
                    if let Err(err) = seq.serialize_element(&to_value(&e)) {
                        failed = Some(err);
                    }
                }
            })
            .map_err(S::Error::custom)?;
        if let Some(err) = failed {
            return Err(err);
        }
        seq.end()
    }
}

/// A plan as its `serde_json::Value` writes it, the experiments one at a time.
struct PlanJson<'a>(&'a ResolvedPlan);

impl Serialize for PlanJson<'_> {
    fn serialize<S: serde::Serializer>(&self, ser: S) -> Result<S::Ok, S::Error> {
        use crate::replay::report::Each;
        use serde::ser::SerializeMap;
        let mut m = ser.serialize_map(Some(3))?;
        m.serialize_entry("campaign", &value_of::<_, S::Error>(&self.0.campaign)?)?;
        m.serialize_entry("experiments", &Each(&self.0.experiments, to_value))?;
        m.serialize_entry("skipped", &value_of::<_, S::Error>(&self.0.skipped)?)?;
        m.end()
    }
}

/// The experiment spec of one planned experiment under the campaign's profile.
pub fn experiment_spec(campaign: &Campaign, e: &PlannedExperiment) -> ExperimentSpec {
    spec_for_plan(
        &e.id,
        &e.plan,
        &campaign.spin_up,
        campaign.decimation as u16,
    )
}

/// Opens the output folder `out` through [`run_folder`]: a new campaign (storing the
/// campaign file, robot file and plan beside the journal) or, with `resume`, the
/// journaled one after checking that it belongs to the same plan and that every
/// journaled recording is intact; what an interrupted run left unfinished is deleted.
fn open_journal(
    prepared: &Prepared,
    out: &Path,
    resume: bool,
) -> Result<(Journal, Tally), RunError> {
    let plan_json = prepared.plan.to_json();
    let robot = prepared.params.to_toml_string();
    let others = [
        StoredInput {
            name: CAMPAIGN_COPY,
            contents: prepared.text.as_bytes(),
        },
        StoredInput {
            name: ROBOT_COPY,
            contents: robot.as_bytes(),
        },
    ];
    let inputs = RunInputs {
        kind: RunKind::Campaign,
        campaign: Some(&prepared.campaign.name),
        key: StoredInput {
            name: PLAN_FILE,
            contents: plan_json.as_bytes(),
        },
        others: &others,
    };
    let opened = if resume {
        let index = PlanIndex::new(&prepared.plan);
        let mut tally = Tally::new(prepared.plan.experiments.len());
        run_folder::reopen_with(out, &inputs, |e| {
            tally.record(index.get(&e.id), e.attempt, e.verdict)
        })
        .map(|(journal, _)| (journal, tally))
    } else {
        run_folder::create(out, &inputs)
            .map(|journal| (journal, Tally::new(prepared.plan.experiments.len())))
    };
    match opened {
        Ok(opened) => Ok(opened),
        Err(RunFolderError::InputChanged { campaign, .. }) => Err(RunError::PlanChanged {
            out: out.to_path_buf(),
            journaled: campaign.unwrap_or_default(),
        }),
        Err(e) => Err(e.into()),
    }
}

/// What a worker reports for one attempt.
enum WorkerReport {
    /// Journaled, with the replay of its recording (reused by the closing report).
    Flown(Box<(Flown, replay::Scored)>),
    /// Cut short by the shutdown request: not journaled, flown again on resume.
    Interrupted,
    /// The device or the recorder failed: the campaign stops.
    Failed { id: String, source: AttemptError },
}

struct Ctx<'a> {
    prepared: &'a Prepared,
    out: &'a Path,
    target: Target,
    replay: ReplayOptions,
    shutdown: &'a CancellationToken,
    faults: FaultConfig,
}

/// The journal verdict of a replay verdict.
pub fn attempt_verdict(v: Verdict) -> AttemptVerdict {
    match v {
        Verdict::Pass => AttemptVerdict::Pass,
        Verdict::Marginal => AttemptVerdict::Marginal,
        Verdict::Fail => AttemptVerdict::Fail,
        Verdict::Invalid => AttemptVerdict::Invalid,
    }
}

/// Flies one attempt and scores its recording.
/// An attempt flown whose recording is not finished yet: [`settle`] finishes it.
struct Landed {
    task: Task,
    /// The recording's file name in the run folder.
    name: String,
    outcome: ExperimentOutcome,
    recorder: Recorder,
}

/// Flies one attempt; its recording is left for [`settle`] (its sync waits on the
/// disk while the device can fly the next attempt).
async fn fly(ctx: &Ctx<'_>, task: Task, flyer: &mut Flyer) -> Result<Landed, WorkerReport> {
    let prepared = ctx.prepared;
    let e = &prepared.plan.experiments[task.experiment];
    let name = recording_name(&e.id, task.attempt);
    let path = ctx.out.join(&name);
    let spec = experiment_spec(&prepared.campaign, e);
    let seed = device_seed(prepared.campaign.seed, &e.id, task.attempt);
    match flyer.fly_unfinished(&spec, seed, &path, ctx.shutdown).await {
        Ok((outcome, recorder)) => Ok(Landed {
            task,
            name,
            outcome,
            recorder,
        }),
        Err(err) => Err(WorkerReport::Failed {
            id: e.id.clone(),
            source: err.into(),
        }),
    }
}

/// Finishes a flown attempt's recording (sync, rename), scores it from what its
/// recorder measured and makes its journal entry with the checksum computed while
/// writing: what the worker reports.
fn settle(ctx: &Ctx<'_>, landed: Landed) -> WorkerReport {
    let Landed {
        task,
        name,
        outcome,
        recorder,
    } = landed;
    let prepared = ctx.prepared;
    let e = &prepared.plan.experiments[task.experiment];
    let failed = |source: AttemptError| WorkerReport::Failed {
        id: e.id.clone(),
        source,
    };
    // The folder is synced once for the renames of the attempts journaled together
    // (`run`), before their journal entries are written.
    let finished = match recorder.finish_measured(RenameSync::Caller) {
        Ok(f) => f,
        Err(err) => return failed(FlightError::from(err).into()),
    };
    if ctx.shutdown.is_cancelled() && outcome.outcome == Outcome::Aborted {
        return WorkerReport::Interrupted;
    }
    // Scored from what the recorder measured as it wrote the file (the same result
    // as reading it back), or, should it hold no measurement, by reading it.
    let kept = match finished.measured {
        Some(measured) => replay::score_measured(measured, &ctx.replay),
        None => match replay::score_file_kept(&finished.path, &ctx.replay) {
            Ok(f) => f,
            Err(source) => {
                return failed(AttemptError::Score {
                    path: finished.path.clone(),
                    source,
                })
            }
        },
    };
    let scored = kept.result();
    let scored_experiment = scored.experiments.iter().find(|r| r.id == e.id);
    let settle_timeout = scored_experiment.and_then(|r| r.settle_timeout());
    let (mut verdict, mut reason) = match scored_experiment {
        Some(r) => (attempt_verdict(r.verdict), r.reason.clone()),
        None => (
            AttemptVerdict::Invalid,
            Some("the recording holds no experiment record".into()),
        ),
    };
    if outcome.outcome == Outcome::Aborted {
        // An aborted experiment is never scored, whatever its samples say.
        verdict = AttemptVerdict::Invalid;
        reason = outcome.reason.clone().or(reason);
    }
    // Computed as the file was written, not read back.
    let sha256 = sha256_hex(&finished.sha256);
    let flown = Flown {
        experiment: task.experiment,
        entry: JournalEntry {
            id: e.id.clone(),
            attempt: task.attempt,
            file: name,
            sha256,
            outcome: outcome.outcome,
            verdict,
            reason: if verdict == AttemptVerdict::Invalid {
                reason
            } else {
                None
            },
            settle_timeout,
        },
        device_time_s: outcome.duration_s,
        samples: outcome.samples,
    };
    WorkerReport::Flown(Box::new((flown, kept)))
}

fn worker(
    ctx: &Ctx<'_>,
    queue: &Mutex<VecDeque<Task>>,
    stop: &CancellationToken,
    tx: mpsc::Sender<WorkerReport>,
) {
    let rt = match tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
    {
        Ok(rt) => rt,
        Err(err) => {
            let _ = tx.send(WorkerReport::Failed {
                id: "-".into(),
                source: AttemptError::Runtime(err),
            });
            return;
        }
    };
    let mut flyer = match Flyer::new(
        ctx.target.clone(),
        ctx.prepared.params.clone(),
        &ctx.prepared.campaign.controller,
    ) {
        Ok(f) => f.with_mock_faults(ctx.faults),
        Err(err) => {
            let _ = tx.send(WorkerReport::Failed {
                id: "-".into(),
                source: err.into(),
            });
            return;
        }
    };
    // The attempt flown last is settled (its recording synced, scored, hashed) on a
    // thread of its own while the device flies the next one; at most one waits.
    std::thread::scope(|scope| {
        let (landed_tx, landed_rx) = mpsc::sync_channel::<Landed>(1);
        let reports = tx.clone();
        scope.spawn(move || {
            for landed in landed_rx {
                let r = settle(ctx, landed);
                if matches!(r, WorkerReport::Failed { .. }) {
                    stop.cancel();
                }
                if reports.send(r).is_err() {
                    break;
                }
            }
        });
        rt.block_on(async {
            loop {
                if stop.is_cancelled() || ctx.shutdown.is_cancelled() {
                    break;
                }
                let Some(task) = queue.lock().expect("queue lock").pop_front() else {
                    break;
                };
                match fly(ctx, task, &mut flyer).await {
                    Ok(landed) => {
                        if landed_tx.send(landed).is_err() {
                            break;
                        }
                    }
                    Err(failed) => {
                        let _ = tx.send(failed);
                        break;
                    }
                }
            }
        });
        drop(landed_tx);
    });
}

/// The pass rate over the latest attempt of each experiment and the count still
/// invalid, as the progress bar shows them.
pub fn progress_message(tally: &Tally) -> String {
    let invalid = tally.count(AttemptVerdict::Invalid);
    let pass = tally.count(AttemptVerdict::Pass) + tally.count(AttemptVerdict::Marginal);
    let scored = tally.experiments() - invalid;
    if scored == 0 {
        format!("pass rate -, {invalid} invalid")
    } else {
        format!(
            "pass rate {:.1} %, {invalid} invalid",
            100.0 * pass as f64 / scored as f64
        )
    }
}

/// Runs the campaign into `options.out` until done or interrupted, then replays the
/// folder. `shutdown` is the one shutdown signal (Ctrl-C, SIGTERM); `on_progress` is
/// called on this thread at the start and after every journaled attempt.
pub fn run(
    prepared: &Prepared,
    options: &RunOptions,
    shutdown: &CancellationToken,
    mut on_progress: impl FnMut(Progress<'_>),
) -> Result<RunSummary, RunError> {
    let target = options.target.clone();
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let workers = match (target.is_mock(), options.workers) {
        (true, Some(n)) => n.max(1),
        (true, None) => cores,
        (false, Some(n)) if n > 1 => return Err(RunError::Workers(n)),
        (false, _) => 1,
    };
    let out = options.out.as_path();
    let (mut journal, mut tally) = open_journal(prepared, out, options.resume)?;
    let resumed_attempts = tally.attempts() as usize;
    let max_attempts = prepared.campaign.max_attempts;
    let ctx = Ctx {
        prepared,
        out,
        target,
        // Scoring inside a worker uses that worker's thread only.
        replay: prepared.replay_options(Some(1)),
        shutdown,
        faults: options.mock_faults,
    };

    // Every planned experiment once, and every retry journaled or scheduled.
    // The attempts beyond each experiment's first are the retries journaled.
    let mut total = prepared.plan.experiments.len() as u64 + tally.attempts() - tally.experiments();
    on_progress(Progress {
        done: tally.attempts(),
        total,
        step: None,
    });

    let started = Instant::now();
    let (mut flown, mut samples) = (0, 0);
    // The replay of each recording flown here, for the closing report, kept in a
    // temporary file so that memory does not grow with the experiments flown.
    let mut kept = replay::KeptReplays::new();
    let mut device_time_s = 0.0;
    let mut failure = None;
    let stop = CancellationToken::new();
    loop {
        let tasks = next_round(&prepared.plan, &tally, max_attempts);
        if tasks.is_empty() || shutdown.is_cancelled() {
            break;
        }
        total += tasks.iter().filter(|t| t.attempt > 1).count() as u64;
        let n = tasks.len().min(workers).max(1);
        let queue = Mutex::new(VecDeque::from(tasks));
        let (tx, rx) = mpsc::channel();
        std::thread::scope(|scope| -> Result<(), RunError> {
            for _ in 0..n {
                let tx = tx.clone();
                let (ctx, queue, stop) = (&ctx, &queue, &stop);
                scope.spawn(move || worker(ctx, queue, stop, tx));
            }
            drop(tx);
            // The reports ready together are journaled together: one sync of the
            // folder makes their recordings' renames durable (each file's contents
            // were synced by its worker), then one write and sync of the journal.
            while let Ok(first) = rx.recv() {
                let mut landed = Vec::new();
                for r in std::iter::once(first).chain(rx.try_iter()) {
                    match r {
                        WorkerReport::Flown(report) => {
                            let (f, scored) = *report;
                            kept.keep(&out.join(&f.entry.file), &scored);
                            landed.push(f);
                        }
                        WorkerReport::Interrupted => {}
                        WorkerReport::Failed { id, source } => {
                            stop.cancel();
                            failure.get_or_insert(RunError::Experiment { id, source });
                        }
                    }
                }
                if landed.is_empty() {
                    continue;
                }
                // As a recorder finishing on its own does, a folder that cannot be
                // synced is not an error.
                let _ = sync_folder(out);
                let entries: Vec<JournalEntry> = landed.iter().map(|f| f.entry.clone()).collect();
                journal.append_all(&entries)?;
                for f in &landed {
                    device_time_s += f.device_time_s;
                    tally.record(Some(f.experiment), f.entry.attempt, f.entry.verdict);
                    flown += 1;
                    samples += f.samples;
                    on_progress(Progress {
                        done: tally.attempts(),
                        total,
                        step: Some(Step::Attempt {
                            entry: &f.entry,
                            tally: &tally,
                        }),
                    });
                }
            }
            Ok(())
        })?;
        if failure.is_some() {
            break;
        }
    }
    let wall_s = started.elapsed().as_secs_f64();
    if let Some(f) = failure {
        return Err(f);
    }
    let interrupted =
        shutdown.is_cancelled() && !next_round(&prepared.plan, &tally, max_attempts).is_empty();
    let report = if interrupted {
        None
    } else {
        // The same report as `hopbench replay` of the folder: each recording flown
        // here was scored as it was journaled and is not read again while unchanged.
        Some(replay::score_paths_known(
            &[out.to_path_buf()],
            &prepared.replay_options(None),
            kept.into_known(),
        )?)
    };
    Ok(RunSummary {
        out: out.to_path_buf(),
        resumed_attempts,
        flown,
        samples,
        tally,
        interrupted,
        device_time_s,
        wall_s,
        workers,
        report,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    const TINY: &str = "name = \"tiny\"\nslopes_deg = [10]\ndistances_m = [30]\n\
        [spin_up]\nramp_rad_s2 = 4000\nhold_s = 0.02\nsettle_tolerance_rad_s = 3\n";

    fn prepared(dir: &Path, text: &str) -> Prepared {
        let file = dir.join("c.toml");
        std::fs::write(&file, text).unwrap();
        Prepared::load(&file, None).unwrap()
    }

    /// Every attempt of the run's journal.
    fn journaled(s: &RunSummary) -> Vec<JournalEntry> {
        let mut all = Vec::new();
        s.for_each_attempt(|e| all.push(e)).unwrap();
        all
    }

    fn options(out: &Path, resume: bool) -> RunOptions {
        RunOptions {
            target: Target::mock(),
            out: out.to_path_buf(),
            resume,
            workers: Some(1),
            mock_faults: FaultConfig::default(),
        }
    }

    #[test]
    fn runs_journals_and_guards_its_folder() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("out");
        let p = prepared(dir.path(), TINY);
        let none = CancellationToken::new();
        let s = run(&p, &options(&out, false), &none, |_| {}).unwrap();
        assert!(!s.interrupted);
        assert_eq!(s.flown, 1);
        assert!(s.device_time_s > 0.0 && s.samples > 0);
        let report = experiments_of(s.report.as_ref().unwrap());
        assert_eq!(report.len(), 1);
        assert_eq!(report[0].id, p.plan.experiments[0].id);
        for f in [CAMPAIGN_COPY, ROBOT_COPY, PLAN_FILE] {
            assert!(out.join(f).is_file(), "{f}");
        }
        assert_eq!(
            std::fs::read_to_string(out.join(CAMPAIGN_COPY)).unwrap(),
            TINY
        );

        // A new campaign into the same folder is refused.
        assert!(matches!(
            run(&p, &options(&out, false), &none, |_| {}),
            Err(RunError::Folder(RunFolderError::Journal(
                JournalError::Exists(_)
            )))
        ));
        // Resuming a finished campaign flies nothing and reports the same.
        let again = run(&p, &options(&out, true), &none, |_| {}).unwrap();
        assert_eq!(again.flown, 0);
        assert_eq!(again.resumed_attempts, 1);
        assert_eq!(
            experiments_of(&again.report.unwrap()),
            experiments_of(s.report.as_ref().unwrap())
        );
        // So does resuming a journal written before its header had a kind.
        let journal = out.join(super::super::journal::JOURNAL_FILE);
        let text = std::fs::read_to_string(&journal).unwrap();
        let (first, rest) = text.split_once('\n').unwrap();
        let mut header: serde_json::Value = serde_json::from_str(first).unwrap();
        assert_eq!(header["run"], "campaign");
        header.as_object_mut().unwrap().remove("run");
        header["kind"] = "campaign".into();
        std::fs::write(&journal, format!("{header}\n{rest}")).unwrap();
        let old = run(&p, &options(&out, true), &none, |_| {}).unwrap();
        assert_eq!(old.flown, 0);
        assert_eq!(old.resumed_attempts, 1);
        // Resuming with another plan is refused.
        let changed = prepared(dir.path(), &format!("tolerance = 0.2\n{TINY}"));
        assert!(matches!(
            run(&changed, &options(&out, true), &none, |_| {}),
            Err(RunError::PlanChanged { .. })
        ));
        // So is resuming over a journaled recording that changed.
        let rec = out.join(&journaled(&s)[0].file);
        let mut bytes = std::fs::read(&rec).unwrap();
        let last = bytes.len() - 1;
        bytes[last] ^= 0xff;
        std::fs::write(&rec, bytes).unwrap();
        assert!(matches!(
            run(&p, &options(&out, true), &none, |_| {}),
            Err(RunError::Folder(RunFolderError::RecordingChanged(_)))
        ));
    }

    /// Every experiment of a spooled report, read back.
    fn experiments_of(r: &SpooledReport) -> Vec<replay::ExperimentResult> {
        let mut all = Vec::new();
        r.for_each_experiment(|e| all.push(e)).unwrap();
        all
    }

    /// Each attempt is scored from what its recorder measured while writing it: the
    /// same kept replay, field by field and to the bit, as reading the finished file
    /// back, and the checksum computed while writing is the file's. Over the paper
    /// campaign's kinds of recording: passes and fails, a brake on the settle
    /// timeout, an experiment aborted by a device reset, and links that corrupt and
    /// duplicate frames.
    #[test]
    fn an_attempt_scored_from_its_recorder_is_its_file_read_back() {
        use crate::campaign::journal::sha256_file;
        let paper = Path::new(env!("CARGO_MANIFEST_DIR")).join("campaigns/paper.toml");
        let p = Prepared::load(&paper, None).unwrap();
        let options = p.replay_options(Some(1));
        let dir = tempfile::tempdir().unwrap();
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .unwrap();
        let none = CancellationToken::new();
        let faults = [
            ("plain", FaultConfig::default()),
            (
                "reset",
                FaultConfig {
                    reset_at_ms: Some(700),
                    ..FaultConfig::default()
                },
            ),
            (
                "corrupt",
                FaultConfig {
                    corrupt_rate: 0.002,
                    duplicate_rate: 0.01,
                    ..FaultConfig::default()
                },
            ),
        ];
        let mut kinds = std::collections::BTreeSet::new();
        let mut flown = 0;
        for (name, fault) in faults {
            let mut flyer = Flyer::new(Target::mock(), p.params.clone(), &p.campaign.controller)
                .unwrap()
                .with_mock_faults(fault);
            let n = if name == "plain" { 8 } else { 1 };
            for (k, e) in p.plan.experiments.iter().take(n + 1).enumerate() {
                let mut spec = experiment_spec(&p.campaign, e);
                if name == "plain" && k == n {
                    // Never settles: braked on the settle timeout.
                    spec.settle_tolerance_rad_s = 0.01;
                    spec.settle_timeout_s = 0.05;
                }
                let path = dir.path().join(format!("{name}-{k}.mcap"));
                let seed = device_seed(p.campaign.seed, &e.id, 1);
                let (outcome, recorder) = rt
                    .block_on(flyer.fly_unfinished(&spec, seed, &path, &none))
                    .unwrap();
                let finished = recorder.finish_measured(RenameSync::Now).unwrap();
                assert_eq!(finished.path, path);
                assert_eq!(
                    sha256_hex(&finished.sha256),
                    sha256_file(&path).unwrap(),
                    "{name}-{k}"
                );
                let measured = replay::score_measured(finished.measured.unwrap(), &options);
                let read = replay::score_file_kept(&path, &options).unwrap();
                assert_eq!(measured, read, "{name}-{k}");
                assert_eq!(
                    postcard::to_allocvec(&measured).unwrap(),
                    postcard::to_allocvec(&read).unwrap(),
                    "{name}-{k}: to the bit"
                );
                let r = &measured.result().experiments[0];
                if outcome.outcome == Outcome::Aborted {
                    kinds.insert("aborted");
                } else if r.verdict.is_pass() {
                    kinds.insert("pass");
                } else if r.verdict == Verdict::Fail {
                    kinds.insert("fail");
                }
                if r.settle_timeout() == Some(true) {
                    kinds.insert("settle timeout");
                }
                if name == "corrupt" {
                    let end = measured.result().stats.messages;
                    assert!(end > 0);
                    assert!(
                        r.reason
                            .as_deref()
                            .is_some_and(|w| w.contains("received twice")),
                        "{:?}",
                        r.reason
                    );
                }
                flown += 1;
            }
        }
        assert_eq!(flown, 9 + 2 + 2);
        assert_eq!(
            kinds.into_iter().collect::<Vec<_>>(),
            ["aborted", "fail", "pass", "settle timeout"]
        );
    }

    /// The closing report is the replay of the folder afresh in memory, to the byte
    /// of its JSON, table and CSV.
    fn assert_same_as_a_fresh_replay(p: &Prepared, out: &Path, report: &SpooledReport) {
        let fresh = replay::score_paths(&[out.to_path_buf()], &p.replay_options(None)).unwrap();
        assert_eq!(experiments_of(report), fresh.experiments);
        assert_eq!(report.summary, fresh.summary);
        assert_eq!(report.to_json().unwrap(), fresh.to_json());
        assert_eq!(
            crate::replay::report::PrettyJson(report.json()).to_string(),
            serde_json::to_string_pretty(&fresh.to_json()).unwrap()
        );
        assert_eq!(report.render_table(), fresh.render_table());
        assert_eq!(report.csv().to_string(), fresh.to_csv());
        assert_eq!(report.summary_csv(), fresh.summary_csv());
    }

    #[test]
    fn the_closing_report_is_the_replay_of_the_folder() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("out");
        let p = prepared(
            dir.path(),
            &TINY.replace(
                "distances_m = [30]",
                "distances_m = [30, 50]\nrepetitions = 2",
            ),
        );
        let mut o = options(&out, false);
        o.workers = Some(2);
        let s = run(&p, &o, &CancellationToken::new(), |_| {}).unwrap();
        assert_eq!(s.flown, 4);
        let report = s.report.as_ref().unwrap();
        assert_eq!(report.experiments(), 4);
        assert!(report.scored() > 0, "{}", report.render_table());
        assert_same_as_a_fresh_replay(&p, &out, report);
        assert_json_is_the_whole_value(&p, &s);
    }

    /// `--json`'s streamed result is the bytes of the whole value printed at once.
    fn assert_json_is_the_whole_value(p: &Prepared, s: &RunSummary) {
        let whole = serde_json::json!({
            "campaign": p.campaign.name,
            "out": s.out,
            "plan": p.plan,
            "interrupted": s.interrupted,
            "resumed_attempts": s.resumed_attempts,
            "attempts": journaled(s),
            "retried": s.retried().unwrap(),
            "still_invalid": s.still_invalid().unwrap(),
            "flown": s.flown,
            "workers": s.workers,
            "device_time_s": s.device_time_s,
            "wall_s": s.wall_s,
            "report": s.report.as_ref().map(|r| r.to_json().unwrap()),
        });
        let streamed = crate::replay::report::PrettyJson(s.json(p)).to_string();
        assert_eq!(streamed, serde_json::to_string_pretty(&whole).unwrap());
    }

    #[test]
    fn invalid_experiments_are_retried_at_the_end_with_their_reason() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("out");
        let p = prepared(
            dir.path(),
            &TINY.replace(
                "distances_m = [30]",
                "distances_m = [30, 50]\n[retry]\nmax_attempts = 2",
            ),
        );
        let mut o = options(&out, false);
        // A link that corrupts bytes loses telemetry in every brake window.
        o.mock_faults = FaultConfig {
            corrupt_rate: 0.003,
            ..FaultConfig::default()
        };
        let mut reports = Vec::new();
        let s = run(&p, &o, &CancellationToken::new(), |p| {
            let step = p.step.map(|s| match s {
                Step::Attempt { entry, tally } => {
                    assert_eq!(tally.attempts(), p.done, "the tally counts this one");
                    (entry.id.clone(), entry.attempt)
                }
                Step::Hop(_) => panic!("a campaign has no hops"),
            });
            reports.push((p.done, p.total, step));
        })
        .unwrap();
        // One report at the start and one per journaled attempt; the retries join the
        // total when their round is scheduled.
        let counts: Vec<(u64, u64)> = reports.iter().map(|r| (r.0, r.1)).collect();
        assert_eq!(counts, [(0, 2), (1, 2), (2, 2), (3, 4), (4, 4)]);
        assert!(reports[0].2.is_none());
        let order: Vec<(String, u32)> = journaled(&s)
            .iter()
            .map(|e| (e.id.clone(), e.attempt))
            .collect();
        assert_eq!(order.len(), 4, "{order:?}");
        let reported: Vec<(String, u32)> = reports.into_iter().filter_map(|r| r.2).collect();
        assert_eq!(reported, order, "reported in the order journaled");
        assert!(
            order[..2].iter().all(|(_, a)| *a == 1),
            "first attempts first"
        );
        assert!(order[2..].iter().all(|(_, a)| *a == 2), "then the retries");
        for e in journaled(&s) {
            assert_eq!(e.verdict, AttemptVerdict::Invalid);
            assert!(e.reason.as_deref().is_some_and(|r| !r.is_empty()));
            assert!(out.join(&e.file).is_file());
        }
        assert_eq!(s.still_invalid().unwrap().len(), 2);
        assert_eq!(s.retried().unwrap().len(), 2);
        assert_eq!(s.tally.count(AttemptVerdict::Invalid), 2);
        // Every attempt's recording is in the report, invalid.
        let report = s.report.as_ref().unwrap();
        assert_eq!(report.experiments(), 4);
        assert_eq!(report.count(Verdict::Invalid), 4);
        assert_same_as_a_fresh_replay(&p, &out, report);
        assert_json_is_the_whole_value(&p, &s);
        // Resuming does not retry beyond the limit.
        let again = run(&p, &options(&out, true), &CancellationToken::new(), |_| {}).unwrap();
        assert_eq!(again.flown, 0);
    }

    #[test]
    fn a_shutdown_before_the_start_flies_nothing() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("out");
        let p = prepared(dir.path(), TINY);
        let stop = CancellationToken::new();
        stop.cancel();
        let s = run(&p, &options(&out, false), &stop, |_| {}).unwrap();
        assert!(s.interrupted);
        assert!(s.flown == 0 && s.report.is_none());
        // The campaign resumes from its first experiment.
        let s = run(&p, &options(&out, true), &CancellationToken::new(), |_| {}).unwrap();
        assert_eq!(s.flown, 1);
        assert_eq!(journaled(&s)[0].attempt, 1);
    }

    #[test]
    fn an_interrupted_campaign_resumes_to_the_report_of_an_uninterrupted_one() {
        let dir = tempfile::tempdir().unwrap();
        let p = prepared(
            dir.path(),
            &TINY.replace(
                "distances_m = [30]",
                "distances_m = [30, 50]\nrepetitions = 2",
            ),
        );
        let whole = dir.path().join("whole");
        let w = run(
            &p,
            &options(&whole, false),
            &CancellationToken::new(),
            |_| {},
        )
        .unwrap();
        assert_eq!(w.flown, 4);

        // Stopped after the second journaled attempt (one worker: one at a time).
        let cut = dir.path().join("cut");
        let stop = CancellationToken::new();
        let first = run(&p, &options(&cut, false), &stop, |progress| {
            if progress.done == 2 {
                stop.cancel();
            }
        })
        .unwrap();
        assert!(first.interrupted && first.report.is_none());
        // The attempt that landed while the second settled is settled and journaled
        // too (a shutdown loses no flown attempt): two or three, as the threads ran.
        let cut_at = first.flown;
        assert!(
            (2..=3).contains(&cut_at),
            "{cut_at} attempts before the stop"
        );
        assert_eq!(first.tally.attempts(), cut_at as u64);
        let mut starts = Vec::new();
        let resumed = run(
            &p,
            &options(&cut, true),
            &CancellationToken::new(),
            |progress| starts.push((progress.done, progress.total)),
        )
        .unwrap();
        assert_eq!(
            starts.first(),
            Some(&(cut_at as u64, 4)),
            "the resume starts where the stop left it"
        );
        assert_eq!(
            (resumed.resumed_attempts, resumed.flown),
            (cut_at, 4 - cut_at)
        );
        assert_eq!(resumed.tally, w.tally);
        let (a, b) = (resumed.report.as_ref().unwrap(), w.report.as_ref().unwrap());
        assert_eq!(a.summary, b.summary);
        assert_eq!(a.render_table().replace("cut", "whole"), b.render_table());
        let strip = |mut v: Vec<JournalEntry>| {
            for e in &mut v {
                e.sha256.clear();
            }
            v
        };
        let cut_entries = strip(journaled(&resumed));
        assert_eq!(cut_entries.len(), 4);
        assert_eq!(
            cut_entries.iter().map(|e| &e.id).collect::<Vec<_>>(),
            strip(journaled(&w))
                .iter()
                .map(|e| &e.id)
                .collect::<Vec<_>>()
        );
    }

    #[test]
    fn real_devices_fly_one_at_a_time() {
        let dir = tempfile::tempdir().unwrap();
        let p = prepared(dir.path(), TINY);
        let mut o = options(&dir.path().join("out"), false);
        o.target = Target::serial("/dev/null-device");
        o.workers = Some(2);
        assert!(matches!(
            run(&p, &o, &CancellationToken::new(), |_| {}),
            Err(RunError::Workers(2))
        ));
        assert!(!dir.path().join("out").exists(), "nothing written");
    }

    #[test]
    fn summaries_name_retries_and_what_stayed_invalid() {
        use crate::campaign::journal::{JournalHeader, RunKind};
        let e = |id: &str, attempt, verdict| JournalEntry {
            id: id.into(),
            attempt,
            file: format!("{id}.{attempt}.mcap"),
            sha256: String::new(),
            outcome: Outcome::Completed,
            verdict,
            reason: Some(format!("gap {id} {attempt}")),
            settle_timeout: None,
        };
        use AttemptVerdict::{Fail, Invalid, Pass};
        let entries = [
            e("a", 1, Invalid),
            e("b", 1, Invalid),
            e("c", 1, Fail),
            e("d", 1, Invalid),
            e("a", 2, Pass),
            e("d", 2, Invalid),
            e("b", 2, Invalid),
            e("d", 3, Invalid),
        ];
        let dir = tempfile::tempdir().unwrap();
        let header = JournalHeader {
            run: RunKind::Campaign,
            campaign: Some("t".into()),
            plan_sha256: "0".into(),
            host_version: "0".into(),
        };
        let mut journal = Journal::create(dir.path(), &header).unwrap();
        let mut tally = Tally::new(4);
        for x in &entries {
            journal.append(x).unwrap();
            let index = ["a", "b", "c", "d"].iter().position(|i| *i == x.id);
            tally.record(index, x.attempt, x.verdict);
        }
        let s = RunSummary {
            out: dir.path().to_path_buf(),
            resumed_attempts: 0,
            flown: 0,
            samples: 0,
            tally,
            interrupted: false,
            device_time_s: 0.0,
            wall_s: 0.0,
            workers: 1,
            report: None,
        };
        let ids = |v: Vec<JournalEntry>| -> Vec<(String, u32)> {
            v.into_iter().map(|e| (e.id, e.attempt)).collect()
        };
        let owned = |v: &[(&str, u32)]| -> Vec<(String, u32)> {
            v.iter().map(|(i, a)| (i.to_string(), *a)).collect()
        };
        assert_eq!(
            ids(s.retried().unwrap()),
            owned(&[("a", 1), ("b", 1), ("d", 1), ("d", 2)])
        );
        let still = s.still_invalid().unwrap();
        assert_eq!(still[0].reason.as_deref(), Some("gap b 2"));
        assert_eq!(ids(still), owned(&[("b", 2), ("d", 3)]));
        // The same as the lists over every entry held in memory.
        let mut latest: Vec<&JournalEntry> = Vec::new();
        for x in &entries {
            match latest.iter_mut().find(|l| l.id == x.id) {
                Some(l) if l.attempt < x.attempt => *l = x,
                Some(_) => {}
                None => latest.push(x),
            }
        }
        let want: Vec<JournalEntry> = latest
            .into_iter()
            .filter(|x| x.verdict == Invalid)
            .cloned()
            .collect();
        assert_eq!(s.still_invalid().unwrap(), want);
        let mut all = Vec::new();
        s.for_each_attempt(|x| all.push(x)).unwrap();
        assert_eq!(all, entries);
        assert_eq!(s.tally.attempts(), 8);
        assert_eq!(s.tally.experiments(), 4);
        assert_eq!(s.tally.latest(3), Some((3, Invalid)));
        // a passed, c failed, b and d still invalid.
        assert_eq!(progress_message(&s.tally), "pass rate 50.0 %, 2 invalid");
        // A summary whose journal is gone says so.
        drop(journal);
        std::fs::remove_file(s.journal_path()).unwrap();
        assert!(matches!(s.retried(), Err(JournalError::Io { .. })));
    }
}
