//! What one experiment is, decided once for every way of asking for it: the
//! [`ExperimentSpec`] a [`Plan`] becomes ([`spec_for_plan`]), and the device
//! [`Config`] the bench sends before flying it ([`device_config`]). `hopbench brake`,
//! campaigns, traverses and the daemon's jobs all go through these two functions,
//! so the same experiment configures the same board the same way.
use hopbench_protocol::{Config, Limits};
use serde::{Deserialize, Serialize};

use crate::design::{design, design_integral, Plant, PoleSpec, SimSpec};
use crate::motor::MotorModel;
use crate::params::Params;
use crate::planner::Plan;

/// Host-link watchdog the host configures, ms: far above the heartbeat period, far
/// below the time a runaway flywheel needs to become dangerous.
pub const WATCHDOG_TIMEOUT_MS: u32 = 500;

/// How to brake.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum BrakeMode {
    /// Linear reference ramp to zero in this many seconds.
    Ramp {
        /// Braking time dt, s.
        time_s: f64,
    },
    /// Full voltage inversion until stopped.
    MaxEffort,
}

/// What to run.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ExperimentSpec {
    /// Identifier, unique within a campaign; names the record in the file.
    pub id: String,
    /// Target flywheel speed omega_f, rad/s.
    pub omega_rad_s: f64,
    /// How to brake.
    pub brake: BrakeMode,
    /// Braking time the plan expects, s, when it is not the commanded ramp's (a
    /// planner that allows for the closed loop's lag commands a different ramp);
    /// `None`: the commanded ramp's, or none for maximum effort. Recorded in the
    /// `/experiment` start so replay reports the measured time against it.
    pub planned_brake_time_s: Option<f64>,
    /// Spin-up ramp, rad/s^2.
    pub ramp_rad_s2: f64,
    /// Settle tolerance, rad/s.
    pub settle_tolerance_rad_s: f64,
    /// Time the speed must stay settled before braking, s.
    pub hold_s: f64,
    /// Extra device time allowed for settling after the ramp and the hold, s; when it
    /// runs out in Hold, the brake starts anyway (the speed under-tracks) and the
    /// outcome says `settled: false`.
    pub settle_timeout_s: f64,
    /// Device time allowed after the braking time for the flywheel to stop, s.
    pub stop_timeout_s: f64,
    /// Telemetry decimation (1 = every tick).
    pub decimation: u16,
    /// Slope of the planned hop, deg, if this is a hop.
    pub slope_deg: Option<f64>,
    /// Target distance of the planned hop, m, if this is a hop.
    pub target_m: Option<f64>,
}

impl BrakeMode {
    /// A ramp over `time_s`, or maximum effort for a braking time of zero (or less).
    pub fn for_time(time_s: f64) -> BrakeMode {
        if time_s > 0.0 {
            BrakeMode::Ramp { time_s }
        } else {
            BrakeMode::MaxEffort
        }
    }
}

impl ExperimentSpec {
    /// An experiment with the bench's usual profile ([`SpinUpProfile::DEFAULT`]),
    /// every sample recorded, no hop attached.
    pub fn new(id: impl Into<String>, omega_rad_s: f64, brake: BrakeMode) -> Self {
        let profile = SpinUpProfile::DEFAULT;
        Self {
            id: id.into(),
            omega_rad_s,
            brake,
            planned_brake_time_s: None,
            ramp_rad_s2: profile.ramp_rad_s2,
            settle_tolerance_rad_s: profile.settle_tolerance_rad_s,
            hold_s: profile.hold_s,
            settle_timeout_s: 1.0,
            stop_timeout_s: 2.0,
            decimation: 1,
            slope_deg: None,
            target_m: None,
        }
    }

    /// This experiment under the spin-up `profile` (ramp, hold, settle tolerance).
    pub fn with_profile(mut self, profile: &SpinUpProfile) -> Self {
        self.ramp_rad_s2 = profile.ramp_rad_s2;
        self.hold_s = profile.hold_s;
        self.settle_tolerance_rad_s = profile.settle_tolerance_rad_s;
        self
    }

    /// Checks the numbers before anything moves.
    pub fn validate(&self) -> Result<(), SpecError> {
        let bad = |field: &'static str, value: f64| SpecError { field, value };
        let pos = |x: f64| x.is_finite() && x > 0.0;
        let nonneg = |x: f64| x.is_finite() && x >= 0.0;
        if !pos(self.omega_rad_s) {
            return Err(bad("omega", self.omega_rad_s));
        }
        if let BrakeMode::Ramp { time_s } = self.brake {
            if !pos(time_s) || time_s * 1e6 > u32::MAX as f64 {
                return Err(bad("brake time", time_s));
            }
        }
        for (field, v) in [
            ("ramp", self.ramp_rad_s2),
            ("settle tolerance", self.settle_tolerance_rad_s),
        ] {
            if !pos(v) {
                return Err(bad(field, v));
            }
        }
        for (field, v) in [
            ("hold time", self.hold_s),
            ("settle timeout", self.settle_timeout_s),
            ("stop timeout", self.stop_timeout_s),
        ] {
            if !nonneg(v) || v > 3600.0 {
                return Err(bad(field, v));
            }
        }
        if self.decimation == 0 {
            return Err(bad("decimation", 0.0));
        }
        Ok(())
    }

    /// The planned braking time, s (`None` for a maximum-effort brake).
    pub fn brake_time_s(&self) -> Option<f64> {
        match self.brake {
            BrakeMode::Ramp { time_s } => Some(time_s),
            BrakeMode::MaxEffort => None,
        }
    }
}

/// A number of an [`ExperimentSpec`] that cannot be flown.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("experiment {field} = {value} is invalid")]
pub struct SpecError {
    /// Which field.
    pub field: &'static str,
    /// Its value.
    pub value: f64,
}

/// Spin-up, hold and settle parameters of an experiment.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SpinUpProfile {
    /// Reference ramp rate, rad/s^2.
    pub ramp_rad_s2: f64,
    /// Hold at the target before braking, s.
    pub hold_s: f64,
    /// Speed error under which the flywheel counts as settled, rad/s.
    pub settle_tolerance_rad_s: f64,
}

impl SpinUpProfile {
    /// The bench's usual profile: 1000 rad/s^2 ramp, 0.2 s hold, 2 rad/s settle
    /// tolerance.
    pub const DEFAULT: SpinUpProfile = SpinUpProfile {
        ramp_rad_s2: 1000.0,
        hold_s: 0.2,
        settle_tolerance_rad_s: 2.0,
    };
}

impl Default for SpinUpProfile {
    fn default() -> Self {
        Self::DEFAULT
    }
}

/// The brake that flies `plan`: a ramp over its braking time, or maximum effort
/// where the plan brakes instantly (negative slopes).
pub fn brake_for_plan(plan: &Plan) -> BrakeMode {
    BrakeMode::for_time(plan.brake_time_s)
}

/// The experiment that flies `plan`: its omega_f, [`brake_for_plan`], the hop's
/// slope and target, under the spin-up profile and decimation given.
pub fn spec_for_plan(
    id: &str,
    plan: &Plan,
    profile: &SpinUpProfile,
    decimation: u16,
) -> ExperimentSpec {
    let mut spec =
        ExperimentSpec::new(id, plan.omega_f_rad_s, brake_for_plan(plan)).with_profile(profile);
    spec.decimation = decimation;
    spec.slope_deg = Some(plan.slope_deg);
    spec.target_m = Some(plan.distance_m);
    spec
}

/// The controller to configure on the device: the paper's gains, a design target
/// (plain or integral state feedback) or explicit gains.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum ControllerSpec {
    /// The gains the paper printed and ran ([`PAPER_GAINS`]), as they are.
    Paper,
    /// Design the state feedback for this settling time and overshoot.
    Design {
        /// 2 % settling time, s.
        settling_time_s: f64,
        /// Overshoot, percent.
        overshoot_pct: f64,
    },
    /// Design the integral state feedback ([`crate::design::design_integral`]) for
    /// this settling time and overshoot.
    Integral {
        /// 2 % settling time, s.
        settling_time_s: f64,
        /// Overshoot, percent.
        overshoot_pct: f64,
    },
    /// Use these gains as they are: u = -(k1 omega + k2 i) + g r + ki ∫(r - omega) dt.
    Gains {
        /// Speed gain.
        k1: f64,
        /// Current gain.
        k2: f64,
        /// Reference gain.
        g: f64,
        /// Integral gain (0: none).
        #[serde(default)]
        ki: f64,
    },
}

/// The paper's printed gains, section "State Feedback by Pole Placement": K =
/// [-0.0246, -9.4392], G = 0.0229, for its 0.5 ms control period and no integral
/// action. They are the paper's numbers on purpose (a lab reproduces the paper's
/// bench with them); every other controller is designed from the robot file.
pub const PAPER_GAINS: Gains = Gains {
    k1: -0.0246,
    k2: -9.4392,
    g: 0.0229,
    ki: 0.0,
};

impl ControllerSpec {
    /// The bench's controller: the paper's targets, 0.1 s settling, no overshoot.
    pub const DEFAULT: ControllerSpec = ControllerSpec::Design {
        settling_time_s: 0.1,
        overshoot_pct: 0.0,
    };

    /// The kind as campaign files and recordings name it: `paper`, `state-feedback`,
    /// `integral`, or `gains` for explicit gains.
    pub fn kind_name(&self) -> &'static str {
        match self {
            ControllerSpec::Paper => "paper",
            ControllerSpec::Design { .. } => "state-feedback",
            ControllerSpec::Integral { .. } => "integral",
            ControllerSpec::Gains { .. } => "gains",
        }
    }
}

/// The controller kinds a flying command may name (`--controller`, a daemon job's
/// `controller`, a campaign file's `[controller] kind`), as [`ControllerSpec::kind_name`]
/// writes them.
pub const CONTROLLER_KINDS: [&str; 3] = ["paper", "state-feedback", "integral"];

/// A controller kind that is none of [`CONTROLLER_KINDS`].
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown controller kind `{0}`: give paper, state-feedback or integral")]
pub struct UnknownControllerKind(pub String);

impl ControllerSpec {
    /// The controller of kind `name` ([`CONTROLLER_KINDS`]) with the default design
    /// targets of [`ControllerSpec::DEFAULT`] (0.1 s settling, 0 % overshoot) for the
    /// designed kinds: what `--controller KIND` and a job's `controller` fly.
    pub fn from_kind_name(name: &str) -> Result<ControllerSpec, UnknownControllerKind> {
        let ControllerSpec::Design {
            settling_time_s,
            overshoot_pct,
        } = ControllerSpec::DEFAULT
        else {
            unreachable!("the default controller is a design")
        };
        match name {
            "paper" => Ok(ControllerSpec::Paper),
            "state-feedback" => Ok(ControllerSpec::DEFAULT),
            "integral" => Ok(ControllerSpec::Integral {
                settling_time_s,
                overshoot_pct,
            }),
            other => Err(UnknownControllerKind(other.to_string())),
        }
    }
}

impl Default for ControllerSpec {
    fn default() -> Self {
        Self::DEFAULT
    }
}

/// State-feedback gains u = -(k1 omega + k2 i) + g r + ki ∫(r - omega) dt.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Gains {
    /// Speed gain, V per rad/s.
    pub k1: f64,
    /// Current gain, V per A.
    pub k2: f64,
    /// Reference gain, V per rad/s.
    pub g: f64,
    /// Integral gain, V per rad (0: no integral action).
    pub ki: f64,
}

/// Why no device configuration could be made.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The motor model could not be discretized at the device's control period.
    #[error(transparent)]
    Motor(#[from] crate::motor::MotorError),
    /// The pole placement failed.
    #[error(transparent)]
    Design(#[from] crate::design::DesignError),
}

/// The gains of `controller` for a device ticking every `sample_time_s`: designed
/// on the robot file's motor for the settling time and overshoot (with or without
/// integral action), the paper's, or as given.
pub fn controller_gains(
    params: &Params,
    controller: &ControllerSpec,
    sample_time_s: f64,
) -> Result<Gains, ConfigError> {
    let (settling_time_s, overshoot_pct, integral) = match *controller {
        ControllerSpec::Paper => return Ok(PAPER_GAINS),
        ControllerSpec::Gains { k1, k2, g, ki } => return Ok(Gains { k1, k2, g, ki }),
        ControllerSpec::Design {
            settling_time_s,
            overshoot_pct,
        } => (settling_time_s, overshoot_pct, false),
        ControllerSpec::Integral {
            settling_time_s,
            overshoot_pct,
        } => (settling_time_s, overshoot_pct, true),
    };
    let motor = MotorModel::new(params.motor);
    let d = motor.discretize(sample_time_s)?;
    let plant = Plant {
        phi: d.phi,
        gamma: d.gamma,
        ts: sample_time_s,
        continuous: Some(motor.continuous()),
    };
    let sim = SimSpec {
        step_rad_s: 100.0,
        supply_v: params.bench.supply_voltage_v,
        duration_s: (settling_time_s * 5.0).max(0.1),
    };
    let poles = PoleSpec::Response {
        settling_s: settling_time_s,
        overshoot_pct,
    };
    let dz = if integral {
        design_integral(&plant, &poles, &sim)?
    } else {
        design(&plant, &poles, &sim)?
    };
    Ok(Gains {
        k1: dz.k[0],
        k2: dz.k[1],
        g: dz.g,
        ki: dz.ki,
    })
}

/// What the device said about itself that the configuration depends on.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DeviceFacts {
    /// The device's fixed control period, µs (the Config must repeat it).
    pub sample_time_us: u32,
    /// The device's limits.
    pub limits: Limits,
}

/// The configuration sent to the device before an experiment: the gains of
/// `controller` designed for the device's own control period, the device's speed
/// and current limits as they are (the device's current limit already sits below
/// its sensor's range), the lower of the robot file's and the device's supply, the
/// telemetry decimation and [`WATCHDOG_TIMEOUT_MS`].
pub fn device_config(
    params: &Params,
    controller: &ControllerSpec,
    device: &DeviceFacts,
    decimation: u16,
) -> Result<Config, ConfigError> {
    let gains = controller_gains(params, controller, f64::from(device.sample_time_us) * 1e-6)?;
    Ok(config_with_gains(params, gains, device, decimation))
}

/// [`device_config`] with gains already computed (a worker designs once and
/// configures many sessions).
pub fn config_with_gains(
    params: &Params,
    gains: Gains,
    device: &DeviceFacts,
    decimation: u16,
) -> Config {
    Config {
        k1: gains.k1 as f32,
        k2: gains.k2 as f32,
        g: gains.g as f32,
        ki: gains.ki as f32,
        sample_time_us: device.sample_time_us,
        max_speed_rad_s: device.limits.max_speed_rad_s,
        max_voltage_v: (params.bench.supply_voltage_v as f32).min(device.limits.supply_voltage_v),
        max_current_a: device.limits.max_current_a,
        telemetry_decimation: decimation.max(1),
        watchdog_timeout_ms: WATCHDOG_TIMEOUT_MS,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_kind_name_parses_back_to_its_kind() {
        for name in CONTROLLER_KINDS {
            let spec = ControllerSpec::from_kind_name(name).unwrap();
            assert_eq!(spec.kind_name(), name);
        }
        assert_eq!(
            ControllerSpec::from_kind_name("state-feedback").unwrap(),
            ControllerSpec::DEFAULT
        );
        assert_eq!(
            ControllerSpec::from_kind_name("integral").unwrap(),
            ControllerSpec::Integral {
                settling_time_s: 0.1,
                overshoot_pct: 0.0
            }
        );
    }

    #[test]
    fn an_unknown_kind_is_refused_naming_it_and_the_kinds() {
        let e = ControllerSpec::from_kind_name("pid").unwrap_err();
        assert_eq!(e, UnknownControllerKind("pid".into()));
        let text = e.to_string();
        assert!(text.contains("`pid`"), "{text}");
        for name in CONTROLLER_KINDS {
            assert!(text.contains(name), "{text}");
        }
        // `gains` is what a recording names for explicit gains, not a kind to ask for.
        assert!(ControllerSpec::from_kind_name("gains").is_err());
    }
}
