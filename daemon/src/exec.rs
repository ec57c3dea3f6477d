//! The executor the daemon runs jobs with: the same library code as the one-shot
//! commands (`campaign::runner` for campaigns, `experiment::run_experiment` for single
//! brakes), with the daemon's device underneath.
//!
//! The campaign runner opens its device by path. With a board (or a PTY mock) the
//! daemon keeps owning it: it opens the device itself, through its tap, and serves it
//! to the runner on a private pseudo-terminal relay, so the live feed, link health
//! and emergency stop work during campaigns, and an unplug ends the relay (the
//! experiment in flight aborts) until the daemon has reconnected and resumes the job
//! through its journal. With `--device mock` the runner flies a fresh seeded mock per
//! experiment exactly as `hopbench campaign run --device mock` does. Traverses
//! resume the same way: through their journal, in the job's own folder.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use tokio_util::sync::CancellationToken;

use super::api::{JobInfo, JobSpec, Progress};
use super::device::DeviceManager;
use super::worker::{Executor, JobError, JobFuture, ProgressFn};
use hopbench_bench::campaign::file::{DEFAULT_CONTROLLER, DEFAULT_SPIN_UP};
use hopbench_bench::campaign::flight::Target;
use hopbench_bench::campaign::journal::{Journal, JOURNAL_FILE};
use hopbench_bench::campaign::plan::campaign_params;
use hopbench_bench::campaign::runner::{self, Prepared, RunError, RunOptions};
use hopbench_bench::campaign::traverse::{run_traverse, TraverseError, TraverseOptions};
use hopbench_bench::campaign::{Campaign, ResolvedPlan};
use hopbench_bench::experiment::{run_experiment, BrakeMode, ExperimentSpec};
use hopbench_bench::link::session::{Session, SessionOptions};
use hopbench_bench::link::transport::pty::PtyPair;
use hopbench_bench::link::transport::DeviceSpec;
use hopbench_model::experiment::{device_config, spec_for_plan, ControllerSpec, SpinUpProfile};
use hopbench_model::params::Params;
use hopbench_model::planner::PlanMode;
use hopbench_recording::writer::{Recorder, RecordingInfo};

/// How often the progress of a running campaign is read from its journal.
pub const PROGRESS_PERIOD: Duration = Duration::from_millis(250);

/// Longest hop of a traverse that names none, m (as `hopbench traverse`).
pub const TRAVERSE_MAX_HOP_M: f64 = 100.0;
/// Most hops of a traverse (as `hopbench traverse`).
pub const TRAVERSE_MAX_HOPS: u32 = 10;

/// Runs jobs with the library; `robot` is the daemon's `--robot`.
#[derive(Debug, Clone, Default)]
pub struct LibraryExecutor {
    /// Robot file for jobs that do not name one.
    pub robot: Option<PathBuf>,
}

fn failed(e: impl std::fmt::Display) -> JobError {
    JobError::Failed(e.to_string())
}

fn prepare(path: &Path, toml: &str, robot: Option<&Path>) -> Result<Prepared, JobError> {
    let campaign = Campaign::parse(toml, path).map_err(failed)?;
    let params = campaign_params(&campaign, robot).map_err(failed)?;
    let plan = ResolvedPlan::resolve(&campaign, &params).map_err(failed)?;
    Ok(Prepared {
        text: toml.to_string(),
        campaign,
        params,
        plan,
    })
}

fn journal_progress(out: &Path, total: u64) -> Option<Progress> {
    let contents = Journal::read(&out.join(JOURNAL_FILE)).ok()?;
    let done = contents.attempts().len() as u64;
    Some(Progress { done, total })
}

/// The device for a library call that opens its device by path: the daemon's device
/// (opened through its tap) served on a private PTY, or the in-process mock as is.
/// The relay task ends when the device's link does (unplug).
type Relay = Option<tokio::task::JoinHandle<std::io::Result<(u64, u64)>>>;

fn relay(device: &mut DeviceManager) -> Result<(DeviceSpec, Relay), JobError> {
    if matches!(device.spec(), DeviceSpec::Mock) {
        return Ok((DeviceSpec::Mock, None));
    }
    let (mut dev, _tap, _port) = device
        .open_tapped()
        .map_err(|e| JobError::DeviceLost(e.to_string()))?;
    let pty = PtyPair::open().map_err(failed)?;
    let slave = PathBuf::from(pty.path());
    let (mut master, guard) = pty.into_parts();
    let task = tokio::spawn(async move {
        let r = tokio::io::copy_bidirectional(&mut master, &mut dev).await;
        // Closing both ends makes the library's session see the unplug at once.
        drop(guard);
        r
    });
    Ok((DeviceSpec::Path(slave), Some(task)))
}

impl LibraryExecutor {
    #[allow(clippy::too_many_arguments)] // each is one part of the job's context
    async fn campaign(
        &self,
        device: &mut DeviceManager,
        job: &JobInfo,
        path: &Path,
        toml: &str,
        resume: bool,
        stop: &CancellationToken,
        progress: ProgressFn<'_>,
    ) -> Result<serde_json::Value, JobError> {
        let prepared = prepare(path, toml, self.robot.as_deref())?;
        let total = prepared.plan.experiments.len() as u64;
        progress(Progress { done: 0, total });
        let out = job.out_dir.clone();
        let resume = resume || out.join(JOURNAL_FILE).exists();
        let mock = matches!(device.spec(), DeviceSpec::Mock);
        let (runner_device, relay) = relay(device)?;
        let options = RunOptions {
            device: runner_device,
            out: out.clone(),
            resume,
            workers: if mock { None } else { Some(1) },
            progress: false,
            mock_faults: Default::default(),
        };
        let token = stop.clone();
        let mut run = tokio::task::spawn_blocking(move || runner::run(&prepared, &options, &token));
        let result = loop {
            tokio::select! {
                r = &mut run => break r,
                _ = tokio::time::sleep(PROGRESS_PERIOD) => {
                    if let Some(p) = journal_progress(&out, total) {
                        progress(p);
                    }
                }
            }
        };
        let relay_ended = relay.as_ref().map(|r| r.is_finished()).unwrap_or(false);
        if let Some(r) = relay {
            // Waiting for the aborted relay closes the device before the next open.
            r.abort();
            let _ = r.await;
        }
        if let Some(p) = journal_progress(&out, total) {
            progress(p);
        }
        let summary = match result.map_err(failed)? {
            Ok(s) => s,
            // The device failed under the runner: resumed once reconnected.
            Err(RunError::Experiment { id, reason }) if !mock || relay_ended => {
                return Err(JobError::DeviceLost(format!("experiment {id}: {reason}")))
            }
            Err(e) => return Err(failed(e)),
        };
        if summary.interrupted {
            return Err(JobError::Stopped("interrupted".into()));
        }
        if relay_ended {
            // Unplugged after the last experiment: the results are complete anyway.
            device.mark_disconnected(Some("device link ended".into()));
        }
        let mut value = serde_json::to_value(&summary).map_err(failed)?;
        value["still_invalid"] = serde_json::json!(summary.still_invalid().len());
        Ok(value)
    }

    async fn traverse(
        &self,
        device: &mut DeviceManager,
        job: &JobInfo,
        resume: bool,
        stop: &CancellationToken,
        progress: ProgressFn<'_>,
    ) -> Result<serde_json::Value, JobError> {
        let JobSpec::Traverse {
            distance_m,
            tolerance_m,
            slope_deg,
            max_hop_m,
        } = &job.spec
        else {
            return Err(failed("not a traverse job"));
        };
        let params = Params::load_or_default(self.robot.as_deref()).map_err(failed)?;
        // An interrupted traverse resumes through its journal in the same folder.
        let out = job.out_dir.clone();
        let resume = resume || out.join(JOURNAL_FILE).exists();
        let options = TraverseOptions {
            distance_m: *distance_m,
            tolerance_m: *tolerance_m,
            slope_deg: *slope_deg,
            max_hop_m: max_hop_m.unwrap_or(TRAVERSE_MAX_HOP_M),
            max_hops: TRAVERSE_MAX_HOPS,
            attempts: 2,
            mode: PlanMode::Paper,
            controller: DEFAULT_CONTROLLER,
            spin_up: DEFAULT_SPIN_UP,
            decimation: 1,
            seed: 1,
            out,
            resume,
        };
        let (spec, relay) = relay(device)?;
        let target = Target::from_spec(&spec).map_err(failed)?;
        let token = stop.clone();
        let hops = Arc::new(std::sync::atomic::AtomicU64::new(0));
        let counter = hops.clone();
        let mut run = tokio::task::spawn_blocking(move || {
            run_traverse(&params, &options, target, &token, |_| {
                counter.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            })
        });
        let result = loop {
            tokio::select! {
                r = &mut run => break r,
                _ = tokio::time::sleep(PROGRESS_PERIOD) => {
                    let done = hops.load(std::sync::atomic::Ordering::Relaxed);
                    progress(Progress { done, total: 0 });
                }
            }
        };
        let relay_ended = relay.as_ref().is_some_and(|r| r.is_finished());
        if let Some(r) = relay {
            // Waiting for the aborted relay closes the device before the next open.
            r.abort();
            let _ = r.await;
        }
        match result.map_err(failed)? {
            Ok(r) if r.interrupted => Err(JobError::Stopped("interrupted".into())),
            Ok(r) => {
                let n = r.hops.len() as u64;
                progress(Progress { done: n, total: n });
                serde_json::to_value(&r).map_err(failed)
            }
            Err(TraverseError::Flight(e)) if relay_ended => {
                Err(JobError::DeviceLost(e.to_string()))
            }
            Err(e) => Err(failed(e)),
        }
    }

    async fn brake(
        &self,
        device: &mut DeviceManager,
        job: &JobInfo,
        stop: &CancellationToken,
        progress: ProgressFn<'_>,
    ) -> Result<serde_json::Value, JobError> {
        let JobSpec::Brake {
            omega_rad_s,
            brake_time_s,
            slope_deg,
            distance_m,
        } = &job.spec
        else {
            return Err(failed("not a brake job"));
        };
        let params = Params::load_or_default(self.robot.as_deref()).map_err(failed)?;
        let id = format!("job{}", job.id);
        let spec = match (omega_rad_s, brake_time_s, slope_deg, distance_m) {
            (Some(w), Some(t), _, _) => {
                let brake = if *t > 0.0 {
                    BrakeMode::Ramp { time_s: *t }
                } else {
                    BrakeMode::MaxEffort
                };
                let mut spec = ExperimentSpec::new(id, *w, brake);
                spec.slope_deg = *slope_deg;
                spec.target_m = *distance_m;
                spec
            }
            (_, _, Some(s), Some(d)) => {
                let p = hopbench_model::planner::plan(&params, *d, *s, PlanMode::default())
                    .map_err(failed)?;
                spec_for_plan(&id, &p, &SpinUpProfile::DEFAULT, 1)
            }
            _ => {
                return Err(failed(
                    "a brake needs omega and time, or slope and distance",
                ))
            }
        };
        progress(Progress { done: 0, total: 1 });
        let lost = |e: &dyn std::fmt::Display| JobError::DeviceLost(e.to_string());
        let (stream, _tap, _port) = device.open_tapped().map_err(|e| lost(&e))?;
        let mut session = Session::connect(Box::new(stream), SessionOptions::default())
            .await
            .map_err(|e| lost(&e))?;
        session
            .ensure_idle(Duration::from_secs(10))
            .await
            .map_err(|e| lost(&e))?;
        let cfg = device_config(
            &params,
            &ControllerSpec::DEFAULT,
            &session.info().facts(),
            spec.decimation,
        )
        .map_err(failed)?;
        session.configure(cfg).await.map_err(|e| lost(&e))?;
        std::fs::create_dir_all(&job.out_dir).map_err(failed)?;
        let path = job.out_dir.join("brake.mcap");
        let info = RecordingInfo {
            run: session.run_metadata(),
            robot_toml: params.to_toml_string(),
        };
        let mut recorder = Recorder::create(&path, &info).map_err(failed)?;
        let outcome = run_experiment(&mut session, &spec, &mut recorder, stop)
            .await
            .map_err(failed)?;
        recorder.finish().map_err(failed)?;
        if let Some(why) = session.closed() {
            return Err(JobError::DeviceLost(why.to_string()));
        }
        if stop.is_cancelled() {
            return Err(JobError::Stopped("interrupted".into()));
        }
        progress(Progress { done: 1, total: 1 });
        let mut v = serde_json::to_value(&outcome).map_err(failed)?;
        v["recording"] = serde_json::Value::String(path.display().to_string());
        Ok(v)
    }
}

impl Executor for LibraryExecutor {
    fn execute<'a>(
        &'a self,
        device: &'a mut DeviceManager,
        job: &'a JobInfo,
        resume: bool,
        stop: &'a CancellationToken,
        progress: ProgressFn<'a>,
    ) -> JobFuture<'a> {
        Box::pin(async move {
            match &job.spec {
                JobSpec::Campaign { path, toml } => {
                    self.campaign(device, job, path, toml, resume, stop, progress)
                        .await
                }
                JobSpec::Brake { .. } => self.brake(device, job, stop, progress).await,
                JobSpec::Traverse { .. } => {
                    self.traverse(device, job, resume, stop, progress).await
                }
            }
        })
    }
}

/// The executor as the daemon holds it.
pub fn library(robot: Option<PathBuf>) -> Arc<dyn Executor> {
    Arc::new(LibraryExecutor { robot })
}
