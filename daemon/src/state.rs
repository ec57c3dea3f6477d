//! What the daemon's tasks share: the queue, the device's state, the running job and
//! the live feed, and the operations the API offers on them.
//!
//! Stopping has one mechanism: the daemon's shutdown token (the process's one
//! shutdown signal) and its child tokens. The running job's stop token is a child
//! ([`Shared::job_token`]), cancelled by a client's cancel, an emergency stop or the
//! shutdown itself; [`RunningJob::stop_reason`] says which.

use std::path::PathBuf;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use tokio::sync::{watch, Notify};
use tokio_util::sync::CancellationToken;

use super::api::{
    DeviceState, DeviceStatus, ErrorCode, JobInfo, JobSpec, JobState, LinkHealth, LiveMessage,
    Reply, Request, StatusReply,
};
use super::live::LiveFeed;
use super::queue::{Queue, QueueError};
use hopbench_protocol::Limits;

/// Longest wait for a running job to stop the motor after a cancel.
pub const CANCEL_TIMEOUT: Duration = Duration::from_secs(60);

/// The job on the device now.
#[derive(Debug, Clone)]
pub struct RunningJob {
    /// Its id.
    pub id: u64,
    /// Cancelled to make the job stop the motor and return (a child of the
    /// daemon's shutdown token).
    pub stop: CancellationToken,
    /// Why it was stopped by a client (none: not, or by the shutdown).
    pub stop_reason: Arc<Mutex<Option<StopReason>>>,
    /// Turns true once the job has returned (motor stopped, recording finished).
    pub finished: watch::Receiver<bool>,
}

/// Why a running job was told to stop.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StopReason {
    /// A client cancelled it: it ends as cancelled.
    Cancel,
    /// Emergency stop: it stays in the queue (resumed when the queue resumes).
    EmergencyStop,
    /// The daemon is shutting down: it stays running in the queue file.
    Shutdown,
}

/// Something able to send an EmergencyStop to the device at once, bypassing the
/// session (which may be blocked in the middle of an experiment).
pub trait EmergencyLine: Send + Sync {
    /// Queues the EmergencyStop frame for the device; returns whether a device is
    /// connected to receive it.
    fn emergency_stop(&self) -> bool;
}

/// State shared by the API, the worker and the device manager.
pub struct Shared {
    /// The live feed.
    pub live: LiveFeed,
    /// The data folder.
    pub data_dir: PathBuf,
    /// Signalled when the queue may have work (submit, resume, reconnect).
    pub wake: Notify,
    started: Instant,
    queue: Mutex<Queue>,
    device: Mutex<DeviceStatus>,
    link: Mutex<LinkHealth>,
    current: Mutex<Option<RunningJob>>,
    emergency: Mutex<Option<Arc<dyn EmergencyLine>>>,
    shutdown: CancellationToken,
    robot: Option<PathBuf>,
    limits: Mutex<Option<Limits>>,
}

impl std::fmt::Debug for Shared {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Shared")
            .field("data_dir", &self.data_dir)
            .finish_non_exhaustive()
    }
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    // A panic in another task while holding the lock leaves plain data behind.
    m.lock().unwrap_or_else(|p| p.into_inner())
}

fn queue_error(e: QueueError) -> Reply {
    match e {
        QueueError::NoSuchJob(_) => Reply::error(ErrorCode::NoSuchJob, e.to_string()),
        QueueError::Finished { .. } => Reply::error(ErrorCode::JobFinished, e.to_string()),
        _ => Reply::error(ErrorCode::Internal, e.to_string()),
    }
}

impl Shared {
    /// State over an opened queue; `requested` is what `--device` named.
    pub fn new(data_dir: PathBuf, queue: Queue, requested: String, live: LiveFeed) -> Self {
        Self {
            live,
            data_dir,
            wake: Notify::new(),
            started: Instant::now(),
            queue: Mutex::new(queue),
            device: Mutex::new(DeviceStatus {
                state: DeviceState::Disconnected,
                requested,
                port: None,
                usb_serial: None,
                firmware_version: None,
                build_id: None,
                device_id: None,
                protocol_version: None,
                reconnects: 0,
                last_error: None,
            }),
            link: Mutex::new(LinkHealth::default()),
            current: Mutex::new(None),
            emergency: Mutex::new(None),
            shutdown: CancellationToken::new(),
            robot: None,
            limits: Mutex::new(None),
        }
    }

    /// The same state checking jobs with the robot file `robot` (the daemon's
    /// `--robot`; `None`: the compiled-in parameters).
    pub fn with_robot(mut self, robot: Option<PathBuf>) -> Self {
        self.robot = robot;
        self
    }

    /// The robot file jobs are checked and flown with.
    pub fn robot(&self) -> Option<&std::path::Path> {
        self.robot.as_deref()
    }

    /// Records the limits the device gave at its last handshake; submitted jobs are
    /// checked against them from then on.
    pub fn set_device_limits(&self, limits: Limits) {
        *lock(&self.limits) = Some(limits);
    }

    /// The device's limits from its last handshake, if it ever connected.
    pub fn device_limits(&self) -> Option<Limits> {
        *lock(&self.limits)
    }

    /// The same state stopped by `shutdown` (the process's shutdown token) instead of
    /// a token of its own.
    pub fn with_shutdown(mut self, shutdown: CancellationToken) -> Self {
        self.shutdown = shutdown;
        self
    }

    /// The daemon's shutdown token: cancelled once, by the process's shutdown
    /// signal. Cancelling it stops the daemon: no new job starts; the running one is
    /// stopped through its child token (motor stopped, recording finished) and stays
    /// `running` in the queue for a resume.
    pub fn shutdown(&self) -> &CancellationToken {
        &self.shutdown
    }

    /// A stop token for the next job: a child of the shutdown token.
    pub fn job_token(&self) -> CancellationToken {
        self.shutdown.child_token()
    }

    /// Runs `f` on the queue.
    pub fn with_queue<R>(&self, f: impl FnOnce(&mut Queue) -> R) -> R {
        f(&mut lock(&self.queue))
    }

    /// Runs `f` on the device status.
    pub fn with_device<R>(&self, f: impl FnOnce(&mut DeviceStatus) -> R) -> R {
        f(&mut lock(&self.device))
    }

    /// Runs `f` on the link health.
    pub fn with_link<R>(&self, f: impl FnOnce(&mut LinkHealth) -> R) -> R {
        f(&mut lock(&self.link))
    }

    /// Whether the device is connected and handshaken.
    pub fn device_connected(&self) -> bool {
        lock(&self.device).state == DeviceState::Connected
    }

    /// Sets (or clears) the emergency line of the connected device.
    pub fn set_emergency_line(&self, line: Option<Arc<dyn EmergencyLine>>) {
        *lock(&self.emergency) = line;
    }

    /// Records the running job (or none).
    pub fn set_current(&self, job: Option<RunningJob>) {
        *lock(&self.current) = job;
    }

    /// The running job, if any.
    pub fn current(&self) -> Option<RunningJob> {
        lock(&self.current).clone()
    }

    /// Publishes a job's new state on the live feed.
    pub fn publish_job(&self, job: &JobInfo) {
        self.live.publish(LiveMessage::Job(Box::new(job.clone())));
    }

    /// Whether shutdown has begun.
    pub fn shutting_down(&self) -> bool {
        self.shutdown.is_cancelled()
    }

    fn stop_current(&self, reason: StopReason) -> Option<RunningJob> {
        let job = self.current()?;
        lock(&job.stop_reason).get_or_insert(reason);
        job.stop.cancel();
        Some(job)
    }

    /// The answer to a request (every request but `auth` and `subscribe`).
    pub async fn handle(&self, req: Request) -> Reply {
        if self.shutting_down() && !matches!(req, Request::Status | Request::Jobs) {
            return Reply::error(ErrorCode::ShuttingDown, "the daemon is shutting down");
        }
        match req {
            Request::Status => Reply::Status(Box::new(self.status())),
            Request::Submit { job } => self.submit(job),
            Request::Jobs => self.with_queue(|q| Reply::Jobs {
                paused: q.paused(),
                jobs: q.jobs().to_vec(),
            }),
            Request::Cancel { id } => self.cancel(id).await,
            Request::Pause => match self.with_queue(|q| q.set_paused(true)) {
                Ok(()) => Reply::Paused,
                Err(e) => queue_error(e),
            },
            Request::Resume => match self.with_queue(|q| q.set_paused(false)) {
                Ok(()) => {
                    self.wake.notify_one();
                    Reply::Resumed
                }
                Err(e) => queue_error(e),
            },
            Request::EmergencyStop => self.emergency_stop().await,
            Request::Auth { .. } => Reply::Authenticated,
            Request::Subscribe => Reply::error(
                ErrorCode::BadRequest,
                "subscribe is served by the connection, not here",
            ),
        }
    }

    /// The daemon at a glance.
    pub fn status(&self) -> StatusReply {
        let (paused, queued, current) =
            self.with_queue(|q| (q.paused(), q.queued(), q.running().cloned()));
        StatusReply {
            version: env!("CARGO_PKG_VERSION").to_string(),
            pid: std::process::id(),
            uptime_s: self.started.elapsed().as_secs(),
            data_dir: self.data_dir.clone(),
            device: lock(&self.device).clone(),
            link: *lock(&self.link),
            paused,
            queued,
            current,
            live: self.live.status(),
        }
    }

    fn submit(&self, spec: JobSpec) -> Reply {
        let limits = self.device_limits();
        if let Err(msg) = super::jobs::check(&spec, self.robot(), limits.as_ref()) {
            return Reply::error(ErrorCode::InvalidJob, msg);
        }
        match self.with_queue(|q| q.submit(spec)) {
            Ok(job) => {
                self.publish_job(&job);
                self.wake.notify_one();
                Reply::Submitted { job: Box::new(job) }
            }
            Err(e) => queue_error(e),
        }
    }

    async fn cancel(&self, id: u64) -> Reply {
        let running = self.current().filter(|j| j.id == id);
        if let Some(job) = running {
            // Stop the motor first: the job returns only once the device is stopped
            // and its recording finished; the worker then marks it cancelled.
            self.stop_current(StopReason::Cancel);
            let mut finished = job.finished.clone();
            let waited = tokio::time::timeout(CANCEL_TIMEOUT, finished.wait_for(|d| *d)).await;
            if waited.is_err() {
                return Reply::error(
                    ErrorCode::Internal,
                    format!(
                        "job {id} did not stop within {} s",
                        CANCEL_TIMEOUT.as_secs()
                    ),
                );
            }
            return match self.with_queue(|q| q.get(id).cloned()) {
                Some(job) => Reply::Cancelled { job: Box::new(job) },
                None => Reply::error(ErrorCode::NoSuchJob, format!("no job {id} in the queue")),
            };
        }
        match self.with_queue(|q| q.cancel(id)) {
            Ok(job) => {
                self.publish_job(&job);
                Reply::Cancelled { job: Box::new(job) }
            }
            Err(e) => queue_error(e),
        }
    }

    async fn emergency_stop(&self) -> Reply {
        // Outputs off first, before anything else is done.
        let line = lock(&self.emergency).clone();
        let device_reached = line.map(|l| l.emergency_stop()).unwrap_or(false);
        if let Err(e) = self.with_queue(|q| q.set_paused(true)) {
            return queue_error(e);
        }
        let aborted = self.stop_current(StopReason::EmergencyStop);
        if let Some(job) = &aborted {
            let mut finished = job.finished.clone();
            let _ = tokio::time::timeout(CANCEL_TIMEOUT, finished.wait_for(|d| *d)).await;
        }
        Reply::EmergencyStopped {
            device_reached,
            aborted_job: aborted.map(|j| j.id),
        }
    }

    /// Marks the end of a job the worker ran, unless a cancel already did.
    pub fn end_job(
        &self,
        id: u64,
        state: JobState,
        error: Option<String>,
        result: Option<serde_json::Value>,
    ) {
        let ended = self.with_queue(|q| q.finish(id, state, error, result));
        match ended {
            Ok(job) => self.publish_job(&job),
            Err(e) => eprintln!("hopbench daemon: cannot record the end of job {id}: {e}"),
        }
    }
}
