//! Flying one experiment spec on the campaign's device and recording it: a fresh,
//! seeded in-process mock per experiment, or one session with a serial device kept
//! for the whole run. Used by the campaign runner and by traverses.
use std::path::Path;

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

/// Which device experiments fly on.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Target {
    /// A fresh in-process mock for each experiment.
    Mock,
    /// One serial device (a board or a PTY from `hopbench mock --pty`).
    Serial(String),
}

impl Target {
    /// Resolves `--device`: `auto` finds the attached board now.
    pub fn from_spec(spec: &DeviceSpec) -> Result<Self, FlightError> {
        Ok(match spec {
            DeviceSpec::Mock => Target::Mock,
            DeviceSpec::Auto => Target::Serial(
                crate::link::transport::serial::find_auto().map_err(OpenError::from)?,
            ),
            DeviceSpec::Path(p) => Target::Serial(p.display().to_string()),
        })
    }

    /// Whether experiments can fly concurrently (one simulated device each).
    pub fn is_mock(&self) -> bool {
        matches!(self, Target::Mock)
    }
}

pub use hopbench_model::experiment::spec_for_plan;

/// Flies experiments on one [`Target`]; one per worker.
pub struct Flyer {
    target: Target,
    params: Params,
    controller: ControllerSpec,
    serial: Option<Session>,
    faults: FaultConfig,
}

/// Connects to the device and sends it [`device_config`], the one configuration
/// every command sends for `controller`.
async fn configured(
    stream: BoxStream,
    params: &Params,
    controller: &ControllerSpec,
    decimation: u16,
) -> Result<Session, FlightError> {
    let mut s = Session::connect(stream, SessionOptions::default()).await?;
    let cfg = device_config(params, controller, &s.info().facts(), decimation)?;
    s.configure(cfg).await?;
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
            serial: None,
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
        match self.target.clone() {
            Target::Mock => {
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
                    let mut session =
                        configured(Box::new(stream), &params, &self.controller, spec.decimation)
                            .await?;
                    record(&mut session, &params, spec, path, shutdown).await
                }
                .await;
                stop.cancel();
                let _ = handle.await;
                result
            }
            Target::Serial(port) => {
                if self.serial.is_none() {
                    let stream: BoxStream = Box::new(
                        crate::link::transport::serial::open(&port).map_err(OpenError::from)?,
                    );
                    let session =
                        configured(stream, &self.params, &self.controller, spec.decimation).await?;
                    self.serial = Some(session);
                }
                let session = self.serial.as_mut().expect("connected above");
                let result = record(session, &self.params, spec, path, shutdown).await;
                if session.closed().is_some() {
                    // The device went away: reconnect before the next experiment.
                    self.serial = None;
                }
                result
            }
        }
    }
}

async fn record(
    session: &mut Session,
    params: &Params,
    spec: &ExperimentSpec,
    path: &Path,
    shutdown: &CancellationToken,
) -> Result<ExperimentOutcome, FlightError> {
    let info = RecordingInfo {
        run: session.run_metadata(),
        robot_toml: params.to_toml_string(),
    };
    let mut recorder = Recorder::create(path, &info)?;
    let outcome = run_experiment(session, spec, &mut recorder, shutdown).await?;
    recorder.finish()?;
    Ok(outcome)
}
