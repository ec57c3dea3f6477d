//! Starting and stopping the daemon: folders, locks, listeners, the worker.
//!
//! The daemon stops on the one shutdown token its caller hands it (the command
//! line's, cancelled by SIGINT or SIGTERM): the running job's stop token is a child
//! of it, so the job stops its motor and finishes its recording; once the worker has
//! returned, the listeners are stopped (until then they answer `shutting_down`) and
//! the queue is saved.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;

use tokio_util::sync::CancellationToken;

use super::device::{DeviceManager, MockOpener};
use super::foxglove::{self, Channel};
use super::live::{LiveFeed, DEFAULT_CAPACITY};
use super::lock::{LockError, LockFile};
use super::paths::{self, PathError};
use super::queue::{Queue, QueueError};
use super::server::{self, ServerError};
use super::state::Shared;
use super::worker::{self, Executor};
use hopbench_bench::link::session::SessionOptions;
use hopbench_bench::link::transport::DeviceSpec;
use hopbench_recording::{
    SCHEMA_EVENT, SCHEMA_EXPERIMENT, SCHEMA_LINK, SCHEMA_TELEMETRY, TOPIC_EVENTS, TOPIC_EXPERIMENT,
    TOPIC_LINK, TOPIC_TELEMETRY,
};

/// How the daemon was asked to run.
#[derive(Debug, Clone)]
pub struct DaemonConfig {
    /// The device.
    pub device: DeviceSpec,
    /// The data folder (`None`: the default).
    pub data_dir: Option<PathBuf>,
    /// The socket (`None`: the default).
    pub socket: Option<PathBuf>,
    /// Optional TCP listener.
    pub listen: Option<SocketAddr>,
    /// Token required on the TCP listener.
    pub token: Option<String>,
    /// Optional Foxglove live view (loopback).
    pub foxglove: Option<SocketAddr>,
    /// Messages kept per live subscriber.
    pub live_capacity: usize,
    /// Robot file jobs are checked with (`--robot`; `None`: the compiled-in one).
    pub robot: Option<PathBuf>,
}

impl DaemonConfig {
    /// A configuration with defaults for everything but the device.
    pub fn new(device: DeviceSpec) -> Self {
        Self {
            device,
            data_dir: None,
            socket: None,
            listen: None,
            token: None,
            foxglove: None,
            live_capacity: DEFAULT_CAPACITY,
            robot: None,
        }
    }
}

/// Why the daemon could not start.
#[derive(Debug, thiserror::Error)]
pub enum DaemonError {
    /// Folders.
    #[error(transparent)]
    Path(#[from] PathError),
    /// A second daemon on the same socket or device.
    #[error(transparent)]
    Lock(#[from] LockError),
    /// The queue.
    #[error(transparent)]
    Queue(#[from] QueueError),
    /// A listener.
    #[error(transparent)]
    Server(#[from] ServerError),
    /// The Foxglove view.
    #[error(transparent)]
    Foxglove(#[from] foxglove::FoxgloveError),
}

/// The channels of the live view: those of the recordings, same schemas.
pub fn foxglove_channels() -> Vec<Channel> {
    use hopbench_recording::writer::{
        json_schema_experiment, json_schema_link, JSON_SCHEMA_EVENT, JSON_SCHEMA_TELEMETRY,
    };
    [
        (
            TOPIC_TELEMETRY,
            SCHEMA_TELEMETRY,
            JSON_SCHEMA_TELEMETRY.to_string(),
        ),
        (TOPIC_EVENTS, SCHEMA_EVENT, JSON_SCHEMA_EVENT.to_string()),
        (
            TOPIC_EXPERIMENT,
            SCHEMA_EXPERIMENT,
            json_schema_experiment(),
        ),
        (TOPIC_LINK, SCHEMA_LINK, json_schema_link()),
    ]
    .into_iter()
    .enumerate()
    .map(|(i, (topic, name, schema))| Channel {
        id: i as u32 + 1,
        topic: topic.into(),
        schema_name: name.into(),
        schema,
    })
    .collect()
}

/// What a started daemon prints: where it is.
#[derive(Debug, Clone)]
pub struct Started {
    /// The socket.
    pub socket: PathBuf,
    /// The data folder.
    pub data_dir: PathBuf,
    /// The Foxglove address, if served.
    pub foxglove: Option<SocketAddr>,
    /// The TCP address, if served.
    pub listen: Option<SocketAddr>,
}

/// Runs the daemon until `shutdown` is cancelled (the process's shutdown signal,
/// SIGINT or SIGTERM): then the running job stops the motor and finishes its
/// recording, the queue is saved (the job stays `running` for a resume) and this
/// returns `Ok`. `on_start` is called once everything listens.
pub async fn run(
    config: DaemonConfig,
    executor: Arc<dyn Executor>,
    mock: Option<MockOpener>,
    shutdown: CancellationToken,
    on_start: impl FnOnce(&Started),
) -> Result<(), DaemonError> {
    let data_dir = paths::data_dir(config.data_dir.as_deref())?;
    paths::ensure_private_dir(&data_dir)?;
    let socket = paths::socket_path(config.socket.as_deref(), &data_dir);
    if let Some(parent) = socket.parent().filter(|p| !p.as_os_str().is_empty()) {
        if let Some(mode) = paths::ensure_socket_dir(parent)? {
            eprintln!(
                "hopbench daemon: socket folder {} was mode {mode:o}; tightened to 700",
                parent.display()
            );
        }
    }
    let lock_path = PathBuf::from(format!("{}.lock", socket.display()));
    let _socket_lock =
        LockFile::try_acquire(&lock_path, &format!("the socket {}", socket.display()))?;
    let _data_lock = LockFile::try_acquire(
        &data_dir.join("daemon.lock"),
        &format!("the data folder {}", data_dir.display()),
    )?;
    let mut queue = Queue::open(&data_dir)?;
    if queue.torn_bytes() > 0 {
        eprintln!(
            "hopbench daemon: warning: {} ended in a torn record ({} bytes, a crash while \
             it was written, never acknowledged): cut off",
            queue.path().display(),
            queue.torn_bytes()
        );
    }
    // A stored job that fails its checks now (device limits are not known yet: the
    // host's checks) ends failed with the reason instead of being started.
    for id in
        queue.fail_refused(|spec| super::jobs::check(spec, config.robot.as_deref(), None).err())?
    {
        eprintln!("hopbench daemon: job {id} refused at start-up (see `hopbench jobs`)");
    }
    let live = LiveFeed::new(config.live_capacity);
    let shared = Arc::new(
        Shared::new(
            data_dir.clone(),
            queue,
            config.device.to_string(),
            live.clone(),
        )
        .with_shutdown(shutdown.clone())
        .with_robot(config.robot.clone()),
    );
    let device = DeviceManager::new(
        config.device.clone(),
        shared.clone(),
        SessionOptions::default(),
        mock,
    )?;

    let unix = server::bind_unix(&socket)?;
    let tcp = match config.listen {
        Some(addr) => Some(server::bind_tcp(addr, config.token.as_deref()).await?),
        None => None,
    };
    let fox = match config.foxglove {
        Some(addr) => Some(foxglove::bind(addr).await?),
        None => None,
    };
    let started = Started {
        socket: socket.clone(),
        data_dir: data_dir.clone(),
        foxglove: fox.as_ref().and_then(|l| l.local_addr().ok()),
        listen: tcp.as_ref().and_then(|l| l.local_addr().ok()),
    };

    // Stopped after the worker, so that clients hear `shutting_down` until then.
    let listeners = CancellationToken::new();
    let mut tasks = Vec::new();
    tasks.push(tokio::spawn(server::serve_unix(
        unix,
        shared.clone(),
        listeners.clone(),
    )));
    if let Some(l) = tcp {
        tasks.push(tokio::spawn(server::serve_tcp(
            l,
            shared.clone(),
            config.token.clone(),
            listeners.clone(),
        )));
    }
    if let Some(l) = fox {
        tasks.push(tokio::spawn(foxglove::serve(
            l,
            Arc::new(foxglove_channels()),
            live.clone(),
            listeners.clone(),
        )));
    }
    let worker = tokio::spawn(worker::run(shared.clone(), device, executor));
    on_start(&started);

    // Controlled stop: the job stops the motor and finishes its file; the queue keeps
    // it as running, so a restart resumes it.
    shutdown.cancelled().await;
    let _ = worker.await;
    listeners.cancel();
    for t in tasks {
        let _ = t.await;
    }
    // The queue as it stands (running jobs' progress included), its log compacted.
    shared.with_queue(|q| q.compact())?;
    let _ = std::fs::remove_file(&socket);
    Ok(())
}
