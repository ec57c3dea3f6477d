//! The worker: takes jobs off the queue one at a time and runs them on the device.
//!
//! It keeps the device connected (reconnecting after an unplug), starts the next job
//! when the queue is not paused, and settles each job's end: done, failed, cancelled
//! by a client, or left `running` for a resume (emergency stop, shutdown, device
//! lost). A job that is resumed runs through the same library code with its journal,
//! so nothing it finished is redone.
//!
//! Each job runs with a child of the daemon's shutdown token: a client's cancel, an
//! emergency stop and the shutdown all stop it through that one token, and the
//! reason recorded with it (none: the shutdown) decides how the job is settled.
//! "Device lost" is a kind of [`JobError`], chosen by the executor from the kind of
//! the library's error, never from its text.

use std::future::Future;
use std::path::PathBuf;
use std::pin::Pin;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use tokio::sync::watch;
use tokio_util::sync::CancellationToken;

use super::api::{JobInfo, JobState, Progress};
use super::device::{Connected, DeviceError, DeviceManager};
use super::state::{RunningJob, Shared, StopReason};
use hopbench_bench::campaign::plan::PlanningError;
use hopbench_bench::campaign::runner::RunError;
use hopbench_bench::campaign::traverse::TraverseError;
use hopbench_bench::campaign::CampaignFileError;
use hopbench_bench::experiment::ExperimentError;
use hopbench_bench::link::session::SessionError;
use hopbench_model::experiment::ConfigError;
use hopbench_model::params::ParamsError;
use hopbench_model::planner::PlanError;
use hopbench_recording::writer::RecorderError;

/// Device time allowed to bring the device to Idle before a job.
pub const IDLE_WITHIN: Duration = Duration::from_secs(10);
/// How often an idle daemon checks that the device is still there.
pub const IDLE_PROBE: Duration = Duration::from_secs(1);
/// An idle daemon reads the device at most once per this (about 40 samples at
/// 2 kHz, 1 KiB: far from filling the system's buffer or the board's), so that
/// reading costs little CPU.
pub const IDLE_READ_PAUSE: Duration = Duration::from_millis(20);

/// How a job ended, as the executor saw it.
#[derive(Debug, thiserror::Error)]
pub enum JobError {
    /// The job cannot succeed (bad file, planning error, recorder failure).
    #[error(transparent)]
    Failed(#[from] JobFailure),
    /// The device went away mid-job: resumed after the reconnection.
    #[error("device lost: {0}")]
    DeviceLost(#[source] JobFailure),
    /// The job stopped because it was told to (cancel, emergency stop, shutdown).
    #[error("stopped")]
    Stopped,
}

impl JobError {
    /// A job that cannot succeed, because of `e`.
    pub fn failed(e: impl Into<JobFailure>) -> Self {
        JobError::Failed(e.into())
    }

    /// A job cut short by the device going away, because of `e`.
    pub fn device_lost(e: impl Into<JobFailure>) -> Self {
        JobError::DeviceLost(e.into())
    }
}

/// What went wrong in a job, with its source.
#[derive(Debug, thiserror::Error)]
pub enum JobFailure {
    /// The robot file was refused.
    #[error(transparent)]
    Params(#[from] ParamsError),
    /// The campaign file was refused.
    #[error(transparent)]
    CampaignFile(#[from] CampaignFileError),
    /// The campaign could not be planned.
    #[error(transparent)]
    Planning(#[from] PlanningError),
    /// A brake could not be planned.
    #[error(transparent)]
    Plan(#[from] PlanError),
    /// The campaign stopped.
    #[error(transparent)]
    Campaign(#[from] RunError),
    /// The traverse stopped.
    #[error(transparent)]
    Traverse(#[from] TraverseError),
    /// The device could not be opened.
    #[error(transparent)]
    Device(#[from] DeviceError),
    /// The session with the device failed.
    #[error(transparent)]
    Session(#[from] SessionError),
    /// No controller configuration fits the device.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// The recording could not be written.
    #[error(transparent)]
    Recorder(#[from] RecorderError),
    /// The experiment could not run.
    #[error(transparent)]
    Experiment(#[from] ExperimentError),
    /// The job's folder could not be made.
    #[error("{path}: {source}")]
    Io {
        /// The folder.
        path: PathBuf,
        /// What the system said.
        #[source]
        source: std::io::Error,
    },
    /// The job's task panicked.
    #[error("the job's task ended abnormally: {0}")]
    Task(#[from] tokio::task::JoinError),
    /// The job's result could not be written out.
    #[error("cannot write the job's result: {0}")]
    Result(#[from] serde_json::Error),
    /// The job's spec cannot be run (jobs are checked when submitted).
    #[error("{0}")]
    Spec(&'static str),
    /// The job's checks refused it ([`crate::jobs::check`]): the reason.
    #[error("refused: {0}")]
    Refused(String),
    /// The experiment was refused by the device or aborted: its reason.
    #[error("experiment aborted: {0}")]
    Aborted(String),
}

/// Reports progress of the running job (from any thread).
pub type ProgressFn = Arc<dyn Fn(Progress) + Send + Sync>;

/// The future an [`Executor`] returns.
pub type JobFuture<'a> =
    Pin<Box<dyn Future<Output = Result<serde_json::Value, JobError>> + Send + 'a>>;

/// Runs one job on the device: the bridge to the campaign, brake and traverse code.
/// The worker closes its own session first; the executor opens the device through
/// the [`DeviceManager`] (tapped, so the live feed and emergency stop keep working).
pub trait Executor: Send + Sync {
    /// Runs `job` (resuming its journal when `resume`) until done or `stop` fires;
    /// on `stop` the motor is stopped and the recording finished before returning.
    fn execute<'a>(
        &'a self,
        device: &'a mut DeviceManager,
        job: &'a JobInfo,
        resume: bool,
        stop: &'a CancellationToken,
        progress: ProgressFn,
    ) -> JobFuture<'a>;
}

/// Runs the queue until the daemon's shutdown token fires.
pub async fn run(shared: Arc<Shared>, mut device: DeviceManager, executor: Arc<dyn Executor>) {
    let shutdown = shared.shutdown().clone();
    let mut conn: Option<Connected> = None;
    loop {
        if shutdown.is_cancelled() {
            return;
        }
        let Some(c) = conn.as_mut() else {
            conn = device.connect(&shutdown).await;
            continue;
        };
        // A profile left running by a killed host, or a fault latched by an
        // emergency stop, is settled before a job starts.
        if shared.with_queue(|q| q.has_work()) {
            if let Err(e) = c.session.ensure_idle(IDLE_WITHIN).await {
                device.mark_disconnected(Some(e.to_string()));
                conn = None;
                continue;
            }
        }
        let next = shared.with_queue(|q| q.start_next());
        let (job, resume) = match next {
            Err(e) => {
                eprintln!("hopbench daemon: queue: {e}");
                tokio::select! {
                    _ = tokio::time::sleep(IDLE_PROBE) => {}
                    _ = shutdown.cancelled() => return,
                }
                continue;
            }
            Ok(None) => {
                // Idle: the device is read all the time (its telemetry dropped here;
                // the tap has fed the live view), so a board streaming at full rate
                // never overflows its buffer, until a job is submitted, the daemon
                // stops or IDLE_PROBE passes, when a status request checks that it
                // is still there (an unplug while idle is noticed here, not at the
                // next job). Reading every IDLE_READ_PAUSE with nothing sent between
                // probes, the idle daemon wakes about 50 times a second.
                let notified = shared.wake.notified();
                let wake = async {
                    tokio::select! {
                        _ = notified => {}
                        _ = shutdown.cancelled() => {}
                    }
                };
                let until = tokio::time::Instant::now() + IDLE_PROBE;
                // No heartbeats while idle: the firmware's watchdog acts only while
                // the motor runs (it then stops a profile a killed host left
                // running, as it should), and the reads alone watch the link.
                c.session.set_quiet(true);
                let drained = c.session.drain_until(until, IDLE_READ_PAUSE, wake).await;
                c.session.set_quiet(false);
                let probe = match drained {
                    Ok(d) if d.interrupted => Ok(()),
                    Ok(_) => c.session.status().await.map(|_| ()),
                    Err(e) => Err(e),
                };
                if let Err(e) = probe {
                    device.mark_disconnected(Some(e.to_string()));
                    conn = None;
                }
                continue;
            }
            Ok(Some(j)) => j,
        };
        shared.publish_job(&job);
        let stop = shared.job_token();
        let (done_tx, done_rx) = watch::channel(false);
        let running = RunningJob {
            id: job.id,
            stop: stop.clone(),
            stop_reason: Arc::new(Mutex::new(None)),
            finished: done_rx,
        };
        shared.set_current(Some(running.clone()));
        let progress_shared = shared.clone();
        let id = job.id;
        let progress: ProgressFn = Arc::new(move |p: Progress| {
            if let Some(j) = progress_shared.with_queue(|q| q.set_progress(id, p)) {
                progress_shared.publish_job(&j);
            }
        });
        // The job opens the device itself; the idle session is closed for it.
        conn = None;
        let result = executor
            .execute(&mut device, &job, resume, &stop, progress)
            .await;
        let asked = *running
            .stop_reason
            .lock()
            .unwrap_or_else(|p| p.into_inner());
        let reason = asked.or(shutdown.is_cancelled().then_some(StopReason::Shutdown));
        match (reason, result) {
            (Some(StopReason::Cancel), _) => shared.end_job(
                id,
                JobState::Cancelled,
                Some("cancelled by a client".into()),
                None,
            ),
            // Left running in the queue: resumed when the queue resumes or the
            // daemon restarts.
            (Some(StopReason::EmergencyStop | StopReason::Shutdown), _) => {}
            // Left running: the job resumes through its journal once reconnected.
            (None, Err(JobError::DeviceLost(e))) => device.mark_disconnected(Some(e.to_string())),
            (None, Ok(result)) => shared.end_job(id, JobState::Done, None, Some(result)),
            (None, Err(e)) => shared.end_job(id, JobState::Failed, Some(e.to_string()), None),
        }
        shared.set_current(None);
        let _ = done_tx.send(true);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::api::{JobSpec, Reply, Request};
    use crate::device::MockOpener;
    use crate::live::LiveFeed;
    use crate::queue::Queue;
    use hopbench_bench::link::session::SessionOptions;
    use hopbench_bench::link::transport::{BoxStream, DeviceSpec, OpenError};
    use tokio::sync::mpsc;

    /// Runs until stopped, reporting each start.
    struct UntilStopped(mpsc::UnboundedSender<u64>);

    impl Executor for UntilStopped {
        fn execute<'a>(
            &'a self,
            _device: &'a mut DeviceManager,
            job: &'a JobInfo,
            _resume: bool,
            stop: &'a CancellationToken,
            _progress: ProgressFn,
        ) -> JobFuture<'a> {
            Box::pin(async move {
                let _ = self.0.send(job.id);
                stop.cancelled().await;
                Err(JobError::Stopped)
            })
        }
    }

    fn mock() -> MockOpener {
        let params = hopbench_model::params::Params::default_paper();
        Box::new(move || {
            hopbench_sim::spawn_in_process(
                &params,
                hopbench_sim::MockOptions::default(),
                CancellationToken::new(),
            )
            .map(|(stream, _)| Box::new(stream) as BoxStream)
            .map_err(OpenError::from)
        })
    }

    /// The daemon's shared state over a queue in `dir`, stopped by `shutdown`.
    fn shared_in(dir: &std::path::Path, shutdown: &CancellationToken) -> Arc<Shared> {
        Arc::new(
            Shared::new(
                dir.to_path_buf(),
                Queue::open(dir).unwrap(),
                "mock".into(),
                LiveFeed::new(16),
            )
            .with_shutdown(shutdown.clone()),
        )
    }

    fn submit(shared: &Shared) -> u64 {
        let job = JobSpec::Brake {
            omega_rad_s: Some(300.0),
            brake_time_s: Some(0.2),
            slope_deg: None,
            distance_m: None,
            controller: None,
        };
        match shared.with_queue(|q| q.submit(job)) {
            Ok(j) => {
                shared.wake.notify_one();
                j.id
            }
            Err(e) => panic!("{e}"),
        }
    }

    fn state(shared: &Shared, id: u64) -> JobState {
        shared.with_queue(|q| q.get(id).map(|j| j.state)).unwrap()
    }

    /// Host-side buffer of the idle test's link, bytes: what a tty keeps for a
    /// reader (its 4 KiB line buffer) before a USB CDC host stops taking bytes from
    /// the board, far less than a PTY's.
    const HOST_BUFFER: usize = 4096;

    /// An idle daemon holding a real-time mock (paced by tokio's paused clock, so
    /// the run is the same however loaded the machine is) reads it often enough
    /// that the board's 1024-byte transmit buffer never overflows: every sample of
    /// `DEVICE_S` seconds at 2 kHz reaches the tap, across the periodic status
    /// probes, with nothing dropped by the mock and no gap in the indices.
    #[tokio::test(start_paused = true)]
    async fn an_idle_daemon_loses_no_telemetry_from_a_real_time_board() {
        const DEVICE_S: u64 = 30;
        let dir = tempfile::tempdir().unwrap();
        let shutdown = CancellationToken::new();
        let shared = shared_in(dir.path(), &shutdown);
        let mocks: Arc<Mutex<Vec<tokio::task::JoinHandle<hopbench_sim::MockSummary>>>> =
            Arc::default();
        let mock_stop = CancellationToken::new();
        let opener: MockOpener = {
            let mocks = mocks.clone();
            let stop = mock_stop.clone();
            let params = hopbench_model::params::Params::default_paper();
            Box::new(move || {
                let options = hopbench_sim::MockOptions {
                    realtime: true,
                    ..hopbench_sim::MockOptions::default()
                };
                let device =
                    hopbench_sim::MockDevice::new(&params, options).map_err(OpenError::from)?;
                let (host, dev) = tokio::io::duplex(HOST_BUFFER);
                let task = tokio::spawn(device.serve(dev, stop.clone()));
                mocks.lock().unwrap().push(task);
                Ok(Box::new(host) as BoxStream)
            })
        };
        let device = DeviceManager::new(
            DeviceSpec::Mock,
            shared.clone(),
            SessionOptions::default(),
            Some(opener),
        )
        .unwrap();
        let (tx, mut started) = mpsc::unbounded_channel();
        let worker = tokio::spawn(run(shared.clone(), device, Arc::new(UntilStopped(tx))));
        tokio::time::sleep(Duration::from_secs(DEVICE_S)).await;
        shutdown.cancel();
        worker.await.unwrap();
        mock_stop.cancel();
        let tasks = std::mem::take(&mut *mocks.lock().unwrap());
        assert_eq!(tasks.len(), 1, "one connection, never lost");
        let summary = tasks.into_iter().next().unwrap().await.unwrap();
        assert!(started.try_recv().is_err(), "no job ran");
        let ticks = 2000 * DEVICE_S;
        assert!(
            summary.ticks >= ticks - 10 && summary.ticks <= ticks + 10,
            "{} ticks",
            summary.ticks
        );
        assert_eq!(summary.link.telemetry_dropped, 0, "{summary:?}");
        let link = shared.with_link(|l| *l);
        assert_eq!(link.samples_lost, 0, "{link:?}");
        // Every sample but the last few (still in flight at the stop) was read.
        assert!(link.samples + 100 >= ticks, "{} samples read", link.samples);
        assert_eq!(shared.with_device(|d| d.reconnects), 0);
    }

    #[tokio::test]
    async fn a_cancel_ends_the_job_and_the_shutdown_token_stops_the_next_for_a_resume() {
        let dir = tempfile::tempdir().unwrap();
        let shutdown = CancellationToken::new();
        let shared = shared_in(dir.path(), &shutdown);
        let device = DeviceManager::new(
            DeviceSpec::Mock,
            shared.clone(),
            SessionOptions::default(),
            Some(mock()),
        )
        .unwrap();
        let (tx, mut started) = mpsc::unbounded_channel();
        let worker = tokio::spawn(run(shared.clone(), device, Arc::new(UntilStopped(tx))));

        // A client's cancel stops the job through its child token: it ends cancelled
        // and the daemon goes on.
        let first = submit(&shared);
        assert_eq!(started.recv().await, Some(first));
        let reply = shared.handle(Request::Cancel { id: first }).await;
        assert!(matches!(reply, Reply::Cancelled { .. }), "{reply:?}");
        assert_eq!(state(&shared, first), JobState::Cancelled);
        assert!(!shutdown.is_cancelled());

        // The daemon's shutdown token stops the running job too, which stays running
        // in the queue to be resumed, and ends the worker.
        let second = submit(&shared);
        assert_eq!(started.recv().await, Some(second));
        shutdown.cancel();
        worker.await.unwrap();
        assert_eq!(state(&shared, second), JobState::Running);
        assert!(shared.shutting_down());
    }
}
