//! Flying one experiment spec on the campaign's device and recording it: a fresh,
//! seeded in-process mock per experiment, one session with a serial device kept for
//! the whole run, or one session on a device the caller already holds open (the
//! daemon's). Used by the campaign runner and by traverses.
//!
//! Every link a flyer opens can pass through the caller's [`LinkWatch`] before the
//! handshake: the daemon sees the bytes of every experiment that way (its live feed,
//! link health and emergency stop), whichever device they fly on.
use std::path::Path;
use std::sync::Arc;

use tokio_util::sync::CancellationToken;

use super::file::ControllerSpec;
use crate::experiment::{run_experiment, ExperimentError, ExperimentOutcome, ExperimentSpec};
use crate::link::session::{Session, SessionError, SessionOptions};
use crate::link::transport::{BoxStream, DeviceSpec, OpenError};
use hopbench_model::experiment::{controller_gains, device_config, ConfigError};
use hopbench_model::params::Params;
use hopbench_recording::writer::{Recorder, RecorderError, RecordingInfo};
use hopbench_sim::{FaultConfig, MockOptions};

/// Why an experiment could not be flown or recorded (the device could not be
/// reached, configured, or the file written). An experiment that ran and was
/// aborted is not an error: see [`ExperimentOutcome::outcome`].
#[derive(Debug, thiserror::Error)]
pub enum FlightError {
    /// The device could not be found or opened.
    #[error("device: {0}")]
    Open(#[from] OpenError),
    /// The device did not answer the handshake or refused the configuration.
    #[error("device: {0}")]
    Session(#[from] SessionError),
    /// The controller could not be designed.
    #[error("controller design: {0}")]
    Design(#[from] ConfigError),
    /// The experiment could not be run or its recording written.
    #[error("recording: {0}")]
    Experiment(#[from] ExperimentError),
    /// The recording could not be finished.
    #[error("recording: {0}")]
    Recording(#[from] RecorderError),
}

impl FlightError {
    /// Whether the device itself failed: it could not be opened or its link ended or
    /// went silent, as opposed to a refused design, a device that answered "no", or
    /// a recording that could not be written. A holder of the device (the daemon)
    /// reconnects and resumes after the first kind.
    pub fn is_device_lost(&self) -> bool {
        match self {
            FlightError::Open(e) => !matches!(e, OpenError::Mock(_)),
            FlightError::Session(e) => matches!(
                e,
                SessionError::Disconnected(_)
                    | SessionError::LinkSilent(_)
                    | SessionError::NoReply { .. }
            ),
            FlightError::Design(_) | FlightError::Experiment(_) | FlightError::Recording(_) => {
                false
            }
        }
    }
}

/// A device the caller holds open and lends to a flyer (the daemon lends its board):
/// one session over it for the whole run.
pub trait OpenDevice: Send + Sync {
    /// The device's stream for a new session. Once the link has ended (an unplug),
    /// [`OpenError::Ended`] until the holder has reconnected it.
    fn open(&self) -> Result<BoxStream, OpenError>;
}

/// Sees every device link a flyer opens, before its handshake.
pub trait LinkWatch: Send + Sync {
    /// Wraps the stream of a new link; the session runs on the returned one.
    fn watch(&self, stream: BoxStream) -> WatchedLink;
}

/// A link as a [`LinkWatch`] handed it back.
pub struct WatchedLink {
    /// The stream the session runs on.
    pub stream: BoxStream,
    /// Told the session's clock once the handshake is done: the host wall-clock time
    /// at device time 0, ns since the Unix epoch, the time base of the recording
    /// (`log_time_ns = epoch_ns + time_us * 1000`).
    pub on_connected: Box<dyn FnOnce(u64) + Send>,
}

/// The kinds of device experiments fly on.
#[derive(Clone)]
pub enum Device {
    /// A fresh in-process mock for each experiment.
    Mock,
    /// One serial device (a board or a PTY from `hopbench mock --pty`).
    Serial(String),
    /// A device the caller holds open.
    Open(Arc<dyn OpenDevice>),
}

/// Which device experiments fly on, and who watches their links.
#[derive(Clone)]
pub struct Target {
    /// The device.
    pub device: Device,
    /// Sees every link opened to it, if set.
    pub watch: Option<Arc<dyn LinkWatch>>,
}

impl std::fmt::Debug for Target {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let device = match &self.device {
            Device::Mock => "mock".to_string(),
            Device::Serial(p) => p.clone(),
            Device::Open(_) => "an open device".to_string(),
        };
        f.debug_struct("Target")
            .field("device", &device)
            .field("watched", &self.watch.is_some())
            .finish()
    }
}

impl Target {
    /// A fresh in-process mock per experiment, unwatched.
    pub fn mock() -> Self {
        Self::of(Device::Mock)
    }

    /// One serial device by path, unwatched.
    pub fn serial(path: impl Into<String>) -> Self {
        Self::of(Device::Serial(path.into()))
    }

    /// A device the caller holds open, unwatched.
    pub fn open(device: Arc<dyn OpenDevice>) -> Self {
        Self::of(Device::Open(device))
    }

    fn of(device: Device) -> Self {
        Self {
            device,
            watch: None,
        }
    }

    /// The same device with every link passing through `watch`.
    pub fn watched(self, watch: Arc<dyn LinkWatch>) -> Self {
        Self {
            watch: Some(watch),
            ..self
        }
    }

    /// Resolves `--device`: `auto` finds the attached board now.
    pub fn from_spec(spec: &DeviceSpec) -> Result<Self, FlightError> {
        Ok(match spec {
            DeviceSpec::Mock => Target::mock(),
            DeviceSpec::Auto => Target::serial(
                crate::link::transport::serial::find_auto().map_err(OpenError::from)?,
            ),
            DeviceSpec::Path(p) => Target::serial(p.display().to_string()),
        })
    }

    /// Whether experiments can fly concurrently (one simulated device each).
    pub fn is_mock(&self) -> bool {
        matches!(self.device, Device::Mock)
    }
}

pub use hopbench_model::experiment::spec_for_plan;

/// Flies experiments on one [`Target`]; one per worker.
pub struct Flyer {
    target: Target,
    params: Params,
    controller: ControllerSpec,
    /// The session kept for the run on a serial or open device.
    session: Option<Session>,
    faults: FaultConfig,
}

/// Connects to the device (through `watch`, if any) and sends it [`device_config`],
/// the one configuration every command sends for `controller`.
async fn configured(
    stream: BoxStream,
    watch: Option<&Arc<dyn LinkWatch>>,
    params: &Params,
    controller: &ControllerSpec,
    decimation: u16,
) -> Result<Session, FlightError> {
    let (stream, on_connected) = match watch {
        Some(w) => {
            let l = w.watch(stream);
            (l.stream, Some(l.on_connected))
        }
        None => (stream, None),
    };
    let mut s = Session::connect(stream, SessionOptions::default()).await?;
    if let Some(f) = on_connected {
        f(s.epoch_ns());
    }
    let cfg = device_config(params, controller, &s.info().facts(), decimation)?;
    s.configure_controller(cfg, controller.kind_name()).await?;
    Ok(s)
}

impl Flyer {
    /// A flyer for `target` with the robot file `params` and the controller `spec`.
    pub fn new(target: Target, params: Params, spec: &ControllerSpec) -> Result<Self, FlightError> {
        // Refused before anything moves: a target the design cannot meet at the
        // robot file's control period (the device's own is used once connected).
        controller_gains(&params, spec, params.bench.sample_time_s)?;
        Ok(Flyer {
            target,
            params,
            controller: *spec,
            session: None,
            faults: FaultConfig::default(),
        })
    }

    /// Injects these link faults into every simulated device (for tests of
    /// invalid experiments and retries); their seed follows each experiment's.
    pub fn with_mock_faults(mut self, faults: FaultConfig) -> Self {
        self.faults = faults;
        self
    }

    /// Flies `spec` and records it to `path` (written as `.partial`, then renamed).
    /// `mock_seed` seeds the simulated device (ignored for a real one). `shutdown`
    /// asks for a controlled stop of the motor.
    pub async fn fly(
        &mut self,
        spec: &ExperimentSpec,
        mock_seed: u64,
        path: &Path,
        shutdown: &CancellationToken,
    ) -> Result<ExperimentOutcome, FlightError> {
        let (outcome, recorder) = self
            .fly_recording(spec, mock_seed, path, shutdown, false)
            .await?;
        recorder.finish()?;
        Ok(outcome)
    }

    /// [`Flyer::fly`] that hands back the recording unfinished: every message is
    /// written, and [`Recorder::finish_measured`] (the file's sync and rename) is the
    /// caller's, so that a campaign can sync one recording while the device flies the
    /// next. The recorder measured every message it wrote ([`Recorder::measure`]):
    /// the recording is scored without reading it back.
    pub async fn fly_unfinished(
        &mut self,
        spec: &ExperimentSpec,
        mock_seed: u64,
        path: &Path,
        shutdown: &CancellationToken,
    ) -> Result<(ExperimentOutcome, Recorder), FlightError> {
        self.fly_recording(spec, mock_seed, path, shutdown, true)
            .await
    }

    /// Flies `spec` into a recorder left unfinished, measuring what it writes if
    /// `measure`.
    async fn fly_recording(
        &mut self,
        spec: &ExperimentSpec,
        mock_seed: u64,
        path: &Path,
        shutdown: &CancellationToken,
        measure: bool,
    ) -> Result<(ExperimentOutcome, Recorder), FlightError> {
        let watch = self.target.watch.clone();
        if self.session.is_some() && !self.target.is_mock() {
            return self.fly_kept(spec, path, shutdown, measure).await;
        }
        let stream: BoxStream = match &self.target.device {
            Device::Mock => {
                let mut params = self.params.clone();
                params.set_mock_seed(mock_seed >> 1);
                let stop = CancellationToken::new();
                let options = MockOptions {
                    faults: FaultConfig {
                        seed: mock_seed,
                        ..self.faults
                    },
                    ..MockOptions::default()
                };
                let (stream, handle) =
                    hopbench_sim::spawn_in_process(&params, options, stop.clone())
                        .map_err(OpenError::from)?;
                let result = async {
                    let mut session = configured(
                        Box::new(stream),
                        watch.as_ref(),
                        &params,
                        &self.controller,
                        spec.decimation,
                    )
                    .await?;
                    record(&mut session, &params, spec, path, shutdown, measure).await
                }
                .await;
                stop.cancel();
                let _ = handle.await;
                return result;
            }
            Device::Serial(port) => {
                Box::new(crate::link::transport::serial::open(port).map_err(OpenError::from)?)
            }
            Device::Open(device) => device.open()?,
        };
        let session = configured(
            stream,
            watch.as_ref(),
            &self.params,
            &self.controller,
            spec.decimation,
        )
        .await?;
        self.session = Some(session);
        self.fly_kept(spec, path, shutdown, measure).await
    }

    /// Flies on the session kept for the run.
    async fn fly_kept(
        &mut self,
        spec: &ExperimentSpec,
        path: &Path,
        shutdown: &CancellationToken,
        measure: bool,
    ) -> Result<(ExperimentOutcome, Recorder), FlightError> {
        let session = self.session.as_mut().expect("connected before");
        let result = record(session, &self.params, spec, path, shutdown, measure).await;
        if session.closed().is_some() {
            // The device went away: reconnect before the next experiment.
            self.session = None;
        }
        result
    }
}

async fn record(
    session: &mut Session,
    params: &Params,
    spec: &ExperimentSpec,
    path: &Path,
    shutdown: &CancellationToken,
    measure: bool,
) -> Result<(ExperimentOutcome, Recorder), FlightError> {
    let info = RecordingInfo {
        run: session.run_metadata(),
        robot_toml: params.to_toml_string(),
    };
    let mut recorder = Recorder::create(path, &info)?;
    if measure {
        recorder.measure();
    }
    let outcome = run_experiment(session, spec, &mut recorder, shutdown).await?;
    Ok((outcome, recorder))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::link::session::Disconnect;
    use hopbench_protocol::NackReason;
    use std::time::Duration;

    /// One in-process mock, lent once like the daemon lends its board.
    struct OneMock(std::sync::Mutex<Option<BoxStream>>);

    impl OpenDevice for OneMock {
        fn open(&self) -> Result<BoxStream, OpenError> {
            self.0.lock().unwrap().take().ok_or(OpenError::Ended)
        }
    }

    /// The board reboots during the first experiment of a run on a kept session:
    /// that one is lost and says why, and the next runs the handshake and the
    /// configuration again and completes (the campaign goes on).
    #[tokio::test(start_paused = true)]
    async fn a_run_goes_on_after_the_device_resets() {
        let params = Params::default_paper();
        let stop = CancellationToken::new();
        let options = MockOptions {
            faults: FaultConfig {
                reset_at_ms: Some(300),
                ..FaultConfig::default()
            },
            ..MockOptions::default()
        };
        let (stream, task) =
            hopbench_sim::spawn_in_process(&params, options, stop.clone()).unwrap();
        let device = OneMock(std::sync::Mutex::new(Some(Box::new(stream))));
        let target = Target::open(Arc::new(device));
        let mut flyer = Flyer::new(target, params, &ControllerSpec::DEFAULT).unwrap();
        let mut spec = ExperimentSpec::new(
            "a",
            300.0,
            crate::experiment::BrakeMode::Ramp { time_s: 0.3 },
        );
        spec.settle_tolerance_rad_s = 9.0;
        let dir = tempfile::tempdir().unwrap();
        let none = CancellationToken::new();
        let first = flyer
            .fly(&spec, 1, &dir.path().join("a.mcap"), &none)
            .await
            .unwrap();
        assert_eq!(first.outcome, hopbench_recording::Outcome::Aborted);
        let why = first.reason.unwrap_or_default();
        assert!(why.starts_with("device reset:"), "{why}");
        spec.id = "b".into();
        let second = flyer
            .fly(&spec, 2, &dir.path().join("b.mcap"), &none)
            .await
            .unwrap();
        assert_eq!(
            second.outcome,
            hopbench_recording::Outcome::Completed,
            "{:?}",
            second.reason
        );
        stop.cancel();
        assert_eq!(task.await.unwrap().faults.resets, 1);
    }

    #[test]
    fn a_lost_device_is_told_apart_by_the_kind_of_error() {
        let lost = [
            FlightError::Open(OpenError::Ended),
            FlightError::Session(SessionError::Disconnected(Disconnect::EndOfStream)),
            FlightError::Session(SessionError::LinkSilent(Duration::from_secs(5))),
            FlightError::Session(SessionError::NoReply {
                request: "status",
                attempts: 3,
                timeout: Duration::from_millis(200),
                seqs: vec![4, 5, 6],
                detail: String::new(),
            }),
        ];
        for e in &lost {
            assert!(e.is_device_lost(), "{e}");
        }
        let not_lost = [
            FlightError::Session(SessionError::Nack {
                request: "configure",
                reason: NackReason::OutOfLimits,
            }),
            FlightError::Experiment(ExperimentError::NotConfigured),
        ];
        for e in &not_lost {
            assert!(!e.is_device_lost(), "{e}");
        }
    }
}
