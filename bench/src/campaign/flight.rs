//! Flying one experiment spec on the campaign's device and recording it: a fresh,
//! seeded in-process mock per experiment, or one session with a serial device kept
//! for the whole run. Used by the campaign runner and by traverses.
use std::path::Path;

use hopbench_protocol::Config;
use tokio_util::sync::CancellationToken;

use super::file::{ControllerSpec, SpinUp};
use crate::experiment::{run_experiment, BrakeMode, ExperimentOutcome, ExperimentSpec};
use crate::link::session::{Session, SessionOptions};
use crate::link::transport::{BoxStream, DeviceSpec};
use hopbench_model::design::{design, PoleSpec, SimSpec};
use hopbench_model::motor::MotorModel;
use hopbench_model::params::Params;
use hopbench_model::planner::Plan;
use hopbench_recording::writer::{Recorder, RecordingInfo};
use hopbench_sim::{FaultConfig, MockOptions};

/// Host silence after which the device stops the motor, ms.
pub const WATCHDOG_MS: u32 = 500;

/// Why an experiment could not be flown or recorded (the device could not be
/// reached, configured, or the file written). An experiment that ran and was
/// aborted is not an error: see [`ExperimentOutcome::outcome`].
#[derive(Debug, thiserror::Error)]
pub enum FlightError {
    /// The device could not be found, opened or talked to.
    #[error("device: {0}")]
    Device(String),
    /// The controller could not be designed.
    #[error("controller design: {0}")]
    Design(String),
    /// The recording could not be written.
    #[error("recording: {0}")]
    Recording(String),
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
                crate::link::transport::serial::find_auto()
                    .map_err(|e| FlightError::Device(e.to_string()))?,
            ),
            DeviceSpec::Path(p) => Target::Serial(p.display().to_string()),
        })
    }

    /// Whether experiments can fly concurrently (one simulated device each).
    pub fn is_mock(&self) -> bool {
        matches!(self, Target::Mock)
    }
}

/// The controller gains of `spec`: designed on the robot file's motor for the
/// settling time and overshoot, or given.
pub fn controller_gains(
    params: &Params,
    spec: &ControllerSpec,
) -> Result<(f64, f64, f64), FlightError> {
    match *spec {
        ControllerSpec::Gains { k1, k2, g } => Ok((k1, k2, g)),
        ControllerSpec::Design {
            settling_time_s,
            overshoot_pct,
        } => {
            let ts = params.bench.sample_time_s;
            let motor = MotorModel::new(params.motor);
            let d = motor
                .discretize(ts)
                .map_err(|e| FlightError::Design(e.to_string()))?;
            let plant = hopbench_model::design::Plant {
                phi: d.phi,
                gamma: d.gamma,
                ts,
                continuous: Some(motor.continuous()),
            };
            let sim = SimSpec {
                step_rad_s: 100.0,
                supply_v: params.bench.supply_voltage_v,
                duration_s: (settling_time_s * 5.0).max(0.1),
            };
            let dz = design(
                &plant,
                &PoleSpec::Response {
                    settling_s: settling_time_s,
                    overshoot_pct,
                },
                &sim,
            )
            .map_err(|e| FlightError::Design(e.to_string()))?;
            Ok((dz.k[0], dz.k[1], dz.g))
        }
    }
}

/// The configuration sent to the device: the gains of the controller `spec`, the
/// robot file's control period and supply, the device's own trip limits, the
/// telemetry decimation.
pub fn device_config(
    params: &Params,
    spec: &ControllerSpec,
    session: &Session,
    decimation: u16,
) -> Result<Config, FlightError> {
    Ok(config_with_gains(
        params,
        controller_gains(params, spec)?,
        session,
        decimation,
    ))
}

fn config_with_gains(
    params: &Params,
    gains: (f64, f64, f64),
    session: &Session,
    decimation: u16,
) -> Config {
    let limits = session.info().limits;
    Config {
        k1: gains.0 as f32,
        k2: gains.1 as f32,
        g: gains.2 as f32,
        sample_time_us: (params.bench.sample_time_s * 1e6).round() as u32,
        max_speed_rad_s: limits.max_speed_rad_s,
        max_voltage_v: (params.bench.supply_voltage_v as f32).min(limits.supply_voltage_v),
        max_current_a: limits.max_current_a,
        telemetry_decimation: decimation,
        watchdog_timeout_ms: WATCHDOG_MS,
    }
}

/// The experiment that flies `plan`: its omega_f, a ramp brake over its braking
/// time (maximum effort where the plan brakes instantly), the hop's slope and
/// target, under the spin-up profile and decimation given.
pub fn spec_for_plan(id: &str, plan: &Plan, spin_up: &SpinUp, decimation: u16) -> ExperimentSpec {
    let brake = if plan.brake_time_s > 0.0 {
        BrakeMode::Ramp {
            time_s: plan.brake_time_s,
        }
    } else {
        BrakeMode::MaxEffort
    };
    let mut spec = ExperimentSpec::new(id, plan.omega_f_rad_s, brake);
    spec.ramp_rad_s2 = spin_up.ramp_rad_s2;
    spec.hold_s = spin_up.hold_s;
    spec.settle_tolerance_rad_s = spin_up.settle_tolerance_rad_s;
    spec.decimation = decimation;
    spec.slope_deg = Some(plan.slope_deg);
    spec.target_m = Some(plan.distance_m);
    spec
}

/// Flies experiments on one [`Target`]; one per worker.
pub struct Flyer {
    target: Target,
    params: Params,
    gains: (f64, f64, f64),
    serial: Option<Session>,
    faults: FaultConfig,
}

async fn configured(
    stream: BoxStream,
    params: &Params,
    gains: (f64, f64, f64),
    decimation: u16,
) -> Result<Session, FlightError> {
    let mut s = Session::connect(stream, SessionOptions::default())
        .await
        .map_err(|e| FlightError::Device(e.to_string()))?;
    let cfg = config_with_gains(params, gains, &s, decimation);
    s.configure(cfg)
        .await
        .map_err(|e| FlightError::Device(e.to_string()))?;
    Ok(s)
}

impl Flyer {
    /// A flyer for `target` with the robot file `params` and the controller `spec`.
    pub fn new(target: Target, params: Params, spec: &ControllerSpec) -> Result<Self, FlightError> {
        let gains = controller_gains(&params, spec)?;
        Ok(Flyer {
            target,
            params,
            gains,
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
                params
                    .mock
                    .get_or_insert_with(Default::default)
                    .insert("seed".into(), toml::Value::Integer((mock_seed >> 1) as i64));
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
                        .map_err(|e| FlightError::Device(format!("mock device: {e}")))?;
                let result = async {
                    let mut session =
                        configured(Box::new(stream), &params, self.gains, spec.decimation).await?;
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
                        crate::link::transport::serial::open(&port)
                            .map_err(|e| FlightError::Device(e.to_string()))?,
                    );
                    self.serial =
                        Some(configured(stream, &self.params, self.gains, spec.decimation).await?);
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
    let mut recorder =
        Recorder::create(path, &info).map_err(|e| FlightError::Recording(e.to_string()))?;
    let outcome = run_experiment(session, spec, &mut recorder, shutdown)
        .await
        .map_err(|e| FlightError::Recording(e.to_string()))?;
    recorder
        .finish()
        .map_err(|e| FlightError::Recording(e.to_string()))?;
    Ok(outcome)
}
