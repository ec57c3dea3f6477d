//! The executor the daemon runs jobs with: the same library code as the one-shot
//! commands (`campaign::runner` for campaigns, `campaign::traverse` for traverses,
//! `experiment::run_experiment` for single brakes), with the daemon's device
//! underneath.
//!
//! The daemon keeps owning its device during campaigns and traverses. With a board
//! (or a PTY mock) it opens the device itself and lends the open stream to the
//! runner ([`LentDevice`]); with `--device mock` the runner flies a fresh seeded mock
//! per experiment exactly as `hopbench campaign run --device mock` does (one at a
//! time, as on a board, so that the live view follows one experiment after another),
//! so a daemon campaign lands where a direct one does. Either way every link passes
//! through the daemon's tap ([`TapWatch`](super::tap::TapWatch)): the live feed
//! (stamped with the recordings' log times), link health and the emergency stop
//! work during every job.
//!
//! An unplug ends the lent link: the experiment in flight aborts, and the next one
//! finds the link ended ([`OpenError::Ended`]). The job then ends as
//! [`JobError::DeviceLost`], decided from the error's kind
//! ([`FlightError::is_device_lost`](hopbench_bench::campaign::flight::FlightError::is_device_lost)),
//! and resumes through its journal, in its own folder, once the daemon has
//! reconnected. Progress comes from the runner's and the traverse's one progress
//! call ([`hopbench_bench::campaign::progress`]).

use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use tokio_util::sync::CancellationToken;

use super::api::{JobInfo, JobSpec, Progress};
use super::device::DeviceManager;
use super::jobs::{self, Checked};
use super::worker::{Executor, JobError, JobFailure, JobFuture, ProgressFn};
use hopbench_bench::campaign::file::DEFAULT_SPIN_UP;
use hopbench_bench::campaign::flight::{OpenDevice, Target};
use hopbench_bench::campaign::journal::{AttemptVerdict, JOURNAL_FILE};
use hopbench_bench::campaign::runner::{self, RunError, RunOptions, RunSummary};
use hopbench_bench::campaign::traverse::{run_traverse, TraverseError, TraverseOptions};
use hopbench_bench::experiment::{run_experiment, ExperimentOutcome};
use hopbench_bench::link::session::{Session, SessionError, SessionOptions};
use hopbench_bench::link::transport::{BoxStream, DeviceSpec, OpenError};
use hopbench_model::experiment::device_config;
use hopbench_model::params::Params;
use hopbench_model::planner::PlanMode;
use hopbench_protocol::Limits;
use hopbench_recording::writer::{Recorder, RecordingInfo};
use hopbench_recording::Outcome;

pub use super::jobs::TRAVERSE_MAX_HOP_M;
/// Most hops of a traverse (as `hopbench traverse`).
pub const TRAVERSE_MAX_HOPS: u32 = 10;

/// Runs jobs with the library; `robot` is the daemon's `--robot`.
#[derive(Debug, Clone, Default)]
pub struct LibraryExecutor {
    /// Robot file for jobs that do not name one.
    pub robot: Option<PathBuf>,
}

/// The job's checks ([`jobs::check`], the ones it passed at submission), run again
/// with the device's limits as they are now: what the job flies.
fn checked(
    job: &JobInfo,
    robot: Option<&Path>,
    limits: Option<&Limits>,
) -> Result<Checked, JobError> {
    jobs::check(&job.spec, robot, limits).map_err(|why| JobError::failed(JobFailure::Refused(why)))
}

/// A brake's outcome as the job's result: an experiment that was refused or
/// aborted makes the job fail with the device's (or the experiment's) reason.
pub fn brake_result(
    outcome: &ExperimentOutcome,
    recording: &Path,
) -> Result<serde_json::Value, JobError> {
    if outcome.outcome == Outcome::Aborted {
        let why = outcome
            .reason
            .clone()
            .unwrap_or_else(|| "the experiment was aborted".into());
        return Err(JobError::failed(JobFailure::Aborted(format!(
            "{why} (recording {})",
            recording.display()
        ))));
    }
    let mut v = serde_json::to_value(outcome).map_err(JobError::failed)?;
    v["recording"] = serde_json::Value::String(recording.display().to_string());
    Ok(v)
}

/// A finished campaign as its job's result: counts, times and where its journal is,
/// not every attempt. The attempts stay in the journal of the job's folder (which
/// `hopbench replay` reads); the queue keeps every job in memory and in its log, so
/// a finished job costs it the same few hundred bytes whether it flew ten
/// experiments or ten thousand.
///
/// `verdicts` counts each experiment's latest attempt; `retried` counts the attempts
/// beyond each experiment's first.
pub fn campaign_result(summary: &RunSummary) -> serde_json::Value {
    let t = &summary.tally;
    serde_json::json!({
        "out": summary.out,
        "journal": summary.out.join(JOURNAL_FILE),
        "experiments": t.experiments(),
        "attempts": t.attempts(),
        "resumed_attempts": summary.resumed_attempts,
        "flown": summary.flown,
        "samples": summary.samples,
        "retried": t.attempts() - t.experiments(),
        "verdicts": {
            "pass": t.count(AttemptVerdict::Pass),
            "marginal": t.count(AttemptVerdict::Marginal),
            "fail": t.count(AttemptVerdict::Fail),
            "invalid": t.count(AttemptVerdict::Invalid),
        },
        "still_invalid": t.count(AttemptVerdict::Invalid),
        "device_time_s": summary.device_time_s,
        "wall_s": summary.wall_s,
        "workers": summary.workers,
        "interrupted": summary.interrupted,
    })
}

/// The daemon's open device, lent to a campaign or traverse: its stream for the
/// run's one session, then [`OpenError::Ended`] once that link is gone (the daemon
/// reconnects between jobs).
pub struct LentDevice {
    stream: Mutex<Option<BoxStream>>,
}

impl LentDevice {
    /// Lends `stream`, opened by the daemon.
    pub fn new(stream: BoxStream) -> Self {
        Self {
            stream: Mutex::new(Some(stream)),
        }
    }
}

impl OpenDevice for LentDevice {
    fn open(&self) -> Result<BoxStream, OpenError> {
        self.stream
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .take()
            .ok_or(OpenError::Ended)
    }
}

/// The target a campaign or traverse flies on: fresh seeded mocks with `--device
/// mock`, else the daemon's device, opened now and lent; every link through the
/// daemon's tap.
fn target(device: &mut DeviceManager) -> Result<Target, JobError> {
    let watch = device.link_watch();
    let target = if matches!(device.spec(), DeviceSpec::Mock) {
        Target::mock()
    } else {
        let (stream, _port) = device.open().map_err(JobError::device_lost)?;
        Target::open(Arc::new(LentDevice::new(stream)))
    };
    Ok(target.watched(watch))
}

impl LibraryExecutor {
    async fn campaign(
        &self,
        device: &mut DeviceManager,
        job: &JobInfo,
        resume: bool,
        stop: &CancellationToken,
        progress: ProgressFn,
    ) -> Result<serde_json::Value, JobError> {
        let Checked::Campaign(prepared) =
            checked(job, self.robot.as_deref(), device.limits().as_ref())?
        else {
            return Err(JobError::failed(JobFailure::Spec("not a campaign job")));
        };
        let prepared = *prepared;
        let out = job.out_dir.clone();
        let resume = resume || out.join(JOURNAL_FILE).exists();
        let mock = matches!(device.spec(), DeviceSpec::Mock);
        let options = RunOptions {
            target: target(device)?,
            out,
            resume,
            // One experiment at a time, as on a board, so that the live view shows one
            // coherent experiment after another (the results do not depend on it).
            workers: Some(1),
            mock_faults: Default::default(),
        };
        let token = stop.clone();
        let result = tokio::task::spawn_blocking(move || {
            runner::run(&prepared, &options, &token, |p| {
                progress(Progress {
                    done: p.done,
                    total: p.total,
                })
            })
        })
        .await
        .map_err(JobError::failed)?;
        let summary = match result {
            Ok(s) => s,
            // The device failed under the runner: resumed once reconnected.
            Err(e) if !mock && lost_under_runner(&e) => return Err(JobError::device_lost(e)),
            Err(e) => return Err(JobError::failed(e)),
        };
        if summary.interrupted {
            return Err(JobError::Stopped);
        }
        Ok(campaign_result(&summary))
    }

    async fn traverse(
        &self,
        device: &mut DeviceManager,
        job: &JobInfo,
        resume: bool,
        stop: &CancellationToken,
        progress: ProgressFn,
    ) -> Result<serde_json::Value, JobError> {
        let JobSpec::Traverse {
            distance_m,
            tolerance_m,
            slope_deg,
            ..
        } = &job.spec
        else {
            return Err(JobError::failed(JobFailure::Spec("not a traverse job")));
        };
        let Checked::Traverse {
            max_hop_m,
            controller,
            ..
        } = checked(job, self.robot.as_deref(), device.limits().as_ref())?
        else {
            return Err(JobError::failed(JobFailure::Spec("not a traverse job")));
        };
        let params = Params::load_or_default(self.robot.as_deref()).map_err(JobError::failed)?;
        // An interrupted traverse resumes through its journal in the same folder.
        let out = job.out_dir.clone();
        let resume = resume || out.join(JOURNAL_FILE).exists();
        let options = TraverseOptions {
            distance_m: *distance_m,
            tolerance_m: *tolerance_m,
            slope_deg: *slope_deg,
            max_hop_m,
            max_hops: TRAVERSE_MAX_HOPS,
            attempts: 2,
            mode: PlanMode::Paper,
            controller,
            spin_up: DEFAULT_SPIN_UP,
            decimation: 1,
            seed: 1,
            out,
            resume,
        };
        let mock = matches!(device.spec(), DeviceSpec::Mock);
        let target = target(device)?;
        let token = stop.clone();
        let result = tokio::task::spawn_blocking(move || {
            run_traverse(&params, &options, target, &token, |p| {
                progress(Progress {
                    done: p.done,
                    total: p.total,
                })
            })
        })
        .await
        .map_err(JobError::failed)?;
        match result {
            Ok(r) if r.interrupted => Err(JobError::Stopped),
            Ok(r) => serde_json::to_value(&r).map_err(JobError::failed),
            Err(TraverseError::Flight(e)) if !mock && e.is_device_lost() => {
                Err(JobError::device_lost(TraverseError::Flight(e)))
            }
            Err(e) => Err(JobError::failed(e)),
        }
    }

    async fn brake(
        &self,
        device: &mut DeviceManager,
        job: &JobInfo,
        stop: &CancellationToken,
        progress: ProgressFn,
    ) -> Result<serde_json::Value, JobError> {
        // Refused before the device is opened when the last known limits refuse it.
        checked(job, self.robot.as_deref(), device.limits().as_ref())?;
        let params = Params::load_or_default(self.robot.as_deref()).map_err(JobError::failed)?;
        progress(Progress { done: 0, total: 1 });
        // The device not answering as it should means it went away: reconnected.
        let (stream, tap, _port) = device.open_tapped().map_err(JobError::device_lost)?;
        let mut session = Session::connect(Box::new(stream), SessionOptions::default())
            .await
            .map_err(JobError::device_lost)?;
        tap.set_epoch(session.epoch_ns());
        session
            .ensure_idle(Duration::from_secs(10))
            .await
            .map_err(JobError::device_lost)?;
        // Checked against the limits of the device it is about to fly on.
        let Checked::Brake { spec, controller } =
            checked(job, self.robot.as_deref(), Some(&session.info().limits))?
        else {
            return Err(JobError::failed(JobFailure::Spec("not a brake job")));
        };
        let mut spec = *spec;
        spec.id = format!("job{}", job.id);
        let cfg = device_config(
            &params,
            &controller,
            &session.info().facts(),
            spec.decimation,
        )
        .map_err(JobError::failed)?;
        session
            .configure_controller(cfg, controller.kind_name())
            .await
            .map_err(JobError::device_lost)?;
        std::fs::create_dir_all(&job.out_dir).map_err(|source| {
            JobError::failed(JobFailure::Io {
                path: job.out_dir.clone(),
                source,
            })
        })?;
        let path = job.out_dir.join("brake.mcap");
        let info = RecordingInfo {
            run: session.run_metadata(),
            robot_toml: params.to_toml_string(),
        };
        let mut recorder = Recorder::create(&path, &info).map_err(JobError::failed)?;
        let outcome = run_experiment(&mut session, &spec, &mut recorder, stop)
            .await
            .map_err(JobError::failed)?;
        recorder.finish().map_err(JobError::failed)?;
        if let Some(why) = session.closed() {
            return Err(JobError::device_lost(SessionError::Disconnected(
                why.clone(),
            )));
        }
        if stop.is_cancelled() {
            return Err(JobError::Stopped);
        }
        progress(Progress { done: 1, total: 1 });
        brake_result(&outcome, &path)
    }
}

impl Executor for LibraryExecutor {
    fn execute<'a>(
        &'a self,
        device: &'a mut DeviceManager,
        job: &'a JobInfo,
        resume: bool,
        stop: &'a CancellationToken,
        progress: ProgressFn,
    ) -> JobFuture<'a> {
        Box::pin(async move {
            match &job.spec {
                JobSpec::Campaign { .. } => {
                    self.campaign(device, job, resume, stop, progress).await
                }
                JobSpec::Brake { .. } => self.brake(device, job, stop, progress).await,
                JobSpec::Traverse { .. } => {
                    self.traverse(device, job, resume, stop, progress).await
                }
            }
        })
    }
}

/// Whether a campaign stopped because the device itself failed under it (not a
/// refused design, an unwritable recording or a device that said no).
fn lost_under_runner(e: &RunError) -> bool {
    matches!(e, RunError::Experiment { source, .. } if source.is_device_lost())
}

/// The executor as the daemon holds it.
pub fn library(robot: Option<PathBuf>) -> Arc<dyn Executor> {
    Arc::new(LibraryExecutor { robot })
}

#[cfg(test)]
mod tests {
    use super::*;
    use hopbench_bench::campaign::journal::JournalEntry;
    use hopbench_bench::campaign::tally::Tally;
    use tokio::io::{AsyncReadExt, AsyncWriteExt};

    fn outcome(outcome: Outcome, reason: Option<&str>) -> ExperimentOutcome {
        ExperimentOutcome {
            id: "job3".into(),
            outcome,
            reason: reason.map(str::to_string),
            settled: false,
            settle_timeout: false,
            omega_f_rad_s: None,
            braking_time_s: None,
            tracking: None,
            planned_brake_time_s: None,
            brake_time_vs_plan: None,
            not_measured: None,
            peak_current_a: 0.0,
            samples: 12,
            samples_lost: 0,
            duration_s: 0.006,
            host_link: Default::default(),
            device_link: None,
        }
    }

    #[test]
    fn a_refused_or_aborted_brake_fails_its_job_with_the_reason() {
        let rec = Path::new("/data/jobs/3/brake.mcap");
        let refused = outcome(
            Outcome::Aborted,
            Some("device refused spin_up: out_of_limits"),
        );
        let e = brake_result(&refused, rec).unwrap_err();
        assert!(
            matches!(e, JobError::Failed(JobFailure::Aborted(_))),
            "{e:?}"
        );
        assert_eq!(
            e.to_string(),
            "experiment aborted: device refused spin_up: out_of_limits \
             (recording /data/jobs/3/brake.mcap)"
        );
        // Aborted without a reason still says so.
        let e = brake_result(&outcome(Outcome::Aborted, None), rec).unwrap_err();
        assert!(e.to_string().contains("the experiment was aborted"), "{e}");
        // A completed brake is the job's result, with its recording.
        let v = brake_result(&outcome(Outcome::Completed, None), rec).unwrap();
        assert_eq!(v["outcome"], "completed");
        assert_eq!(v["recording"], "/data/jobs/3/brake.mcap");
    }

    fn summary(experiments: usize, retried_invalid: usize) -> RunSummary {
        let entry = |i: usize, attempt: u32, verdict: AttemptVerdict| JournalEntry {
            id: format!("e{i}"),
            attempt,
            file: format!("e{i}-{attempt}.mcap"),
            sha256: "0".repeat(64),
            outcome: Outcome::Completed,
            verdict,
            reason: None,
            settle_timeout: Some(false),
        };
        let mut entries = Vec::new();
        for i in 0..experiments {
            if i < retried_invalid {
                // Invalid, retried, and invalid again at the last attempt for e0.
                entries.push(entry(i, 1, AttemptVerdict::Invalid));
                let last = if i == 0 {
                    AttemptVerdict::Invalid
                } else {
                    AttemptVerdict::Marginal
                };
                entries.push(entry(i, 2, last));
            } else if i % 2 == 0 {
                entries.push(entry(i, 1, AttemptVerdict::Pass));
            } else {
                entries.push(entry(i, 1, AttemptVerdict::Fail));
            }
        }
        let mut tally = Tally::new(experiments);
        for e in &entries {
            let index = e.id[1..].parse().ok();
            tally.record(index, e.attempt, e.verdict);
        }
        RunSummary {
            out: "/data/jobs/4".into(),
            resumed_attempts: 0,
            flown: entries.len(),
            samples: 4000 * entries.len() as u64,
            tally,
            interrupted: false,
            device_time_s: 2.0 * experiments as f64,
            wall_s: 1.0,
            workers: 1,
            report: None,
        }
    }

    #[test]
    fn a_campaign_result_counts_the_attempts_and_stays_small_however_many() {
        let v = campaign_result(&summary(10, 3));
        assert_eq!(v["experiments"], 10);
        assert_eq!(v["attempts"], 13);
        assert_eq!(v["flown"], 13);
        assert_eq!(v["samples"], 13 * 4000);
        assert_eq!(v["retried"], 3);
        // The latest attempt of each: e0 invalid twice, e1 and e2 marginal at the
        // second, then e3..e9 alternately fail and pass.
        assert_eq!(v["verdicts"]["invalid"], 1);
        assert_eq!(v["still_invalid"], 1);
        assert_eq!(v["verdicts"]["marginal"], 2);
        assert_eq!(v["verdicts"]["pass"], 3);
        assert_eq!(v["verdicts"]["fail"], 4);
        assert_eq!(v["journal"], "/data/jobs/4/journal.jsonl");
        // What the queue keeps of a campaign does not grow with its experiments.
        let small = serde_json::to_string(&v).unwrap().len();
        let large = serde_json::to_string(&campaign_result(&summary(10_000, 3)))
            .unwrap()
            .len();
        assert!(
            large < small + 40,
            "{small} bytes for 10, {large} for 10 000"
        );
    }

    #[tokio::test]
    async fn a_lent_device_gives_its_stream_once_then_says_its_link_ended() {
        let (mut device, host) = tokio::io::duplex(64);
        let lent = LentDevice::new(Box::new(host));
        let mut stream = lent.open().unwrap();
        stream.write_all(b"hi").await.unwrap();
        let mut got = [0u8; 2];
        device.read_exact(&mut got).await.unwrap();
        assert_eq!(&got, b"hi");
        assert!(matches!(lent.open(), Err(OpenError::Ended)));
    }
}
