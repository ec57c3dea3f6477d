//! Planning with the closed loop in it: the device's own control step
//! (`hopbench_firmware::step`, the code the board and the mock run) on the robot file's
//! nominal motor, bridge and supply (`hopbench_sim::Plant` with the `[mock]` table's
//! encoder and PWM but no friction and no sensor noise: what the planner knows of the
//! bench), measured as replay measures a recording
//! (`hopbench_recording::measurement`).
//!
//! [`ClosedLoop::plan`] is the compensated planner of `plan --compensate` and of
//! campaigns with `planner = "compensated"`. It starts from the model's ideal
//! supply-limited plan and then solves, on the simulated loop:
//! - the brake reference: the fastest ramp flown is the ideal supply-limited braking
//!   time `I_f omega_f / (K I_max)`; where the hop needs a slower brake to aim at 45
//!   deg, the ramp is lengthened (secant iteration) until the *simulated* braking
//!   time gives the aimed deflection;
//! - omega_f: the commanded speed is corrected (secant iteration) until the simulated
//!   landing (closed-form model, from the simulated speed at brake start and braking
//!   time) is the target within [`DISTANCE_TOLERANCE`].
//!
//! The loop's lag, the saturation of the voltage and the supply's current limit are
//! thus in the plan; the friction the robot file does not model is not (the integral
//! controller removes its steady error on the bench).
use hopbench_firmware::controller::saturate;
use hopbench_firmware::params::validate_config;
use hopbench_firmware::profile::{validate_brake, validate_spin_up, Events, TARGET_TRIP_MARGIN};
use hopbench_firmware::safety::SafetyLimits;
use hopbench_firmware::step::{control_in_place, Core, Inputs, StepContext};
use hopbench_firmware::watchdog::Watchdog;
use hopbench_model::experiment::{
    device_config, BrakeMode, ConfigError, ControllerSpec, DeviceFacts, SpinUpProfile,
};
use hopbench_model::hop::HopError;
use hopbench_model::mock::MockParams;
use hopbench_model::params::Params;
use hopbench_model::planner::{
    min_brake_time, plan as ideal_plan, spinup_time_min, ClosedLoopFigures, Plan, PlanError,
    PlanMode,
};
use hopbench_protocol::{Brake, Config, EventKind, NackReason, Phase, SpinUp};
use hopbench_recording::measurement::{BrakeMeasurement, ExperimentAccumulator};
use hopbench_recording::telemetry_json::ReplaySample;
use hopbench_recording::ExperimentStart;
use hopbench_sim::device::mock_device_params;
use hopbench_sim::{MockError, Plant, PlantError};

use crate::replay::closed_form::closed_form;

/// Relative distance error at which the planner stops correcting omega_f.
pub const DISTANCE_TOLERANCE: f64 = 1e-4;
/// Relative distance error of the best simulated landing above which the plan is
/// refused. Looser than [`DISTANCE_TOLERANCE`]: the speed at brake start is measured
/// from the quantized encoder estimate (steps of about 0.2 % of omega_f at 400
/// rad/s), so the simulated landing moves in steps too.
pub const DISTANCE_REFUSAL: f64 = 0.01;
/// Braking-time error at which the planner stops lengthening the brake ramp, s.
pub const BRAKE_TIME_TOLERANCE_S: f64 = 1e-4;
/// Device time allowed for settling after the ramp and the hold, s (as the bench's
/// experiments allow).
pub const SETTLE_TIMEOUT_S: f64 = 1.0;
/// Device time allowed after the braking time for the flywheel to stop, s.
pub const STOP_TIMEOUT_S: f64 = 2.0;
/// Corrections of omega_f at most.
const MAX_OMEGA_STEPS: usize = 16;
/// Corrections of the brake ramp at most.
const MAX_RAMP_STEPS: usize = 12;

/// Why the closed loop could not be simulated or planned with.
#[derive(Debug, thiserror::Error)]
pub enum ClosedLoopError {
    /// The ideal planner refuses the hop (its reason stands for the loop's).
    #[error(transparent)]
    Plan(#[from] PlanError),
    /// No device configuration for the controller.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// The simulated device could not be built from the robot file.
    #[error(transparent)]
    Mock(#[from] MockError),
    /// The simulated device refused a configuration or a command.
    #[error("the simulated device refused the {what}: {}", reason.name())]
    Refused {
        /// Which command.
        what: &'static str,
        /// Its Nack reason.
        reason: NackReason,
    },
    /// The simulated device refused the spin-up the plan needs.
    #[error("the simulated device refused the spin-up to {omega_rad_s:.2} rad/s ({}): targets must stay below {limit_rad_s:.2} rad/s", reason.name())]
    SpinUpRefused {
        /// Commanded speed, rad/s.
        omega_rad_s: f64,
        /// Highest target the device accepts, rad/s.
        limit_rad_s: f64,
        /// Its Nack reason.
        reason: NackReason,
    },
    /// A safety check tripped in the simulation.
    #[error("the simulated device tripped {code} ({value}) at {speed_rad_s:.1} rad/s")]
    Fault {
        /// The fault's name.
        code: &'static str,
        /// Its value.
        value: f32,
        /// Speed when it tripped, rad/s.
        speed_rad_s: f32,
    },
    /// The simulated brake gave no measurement.
    #[error("the simulated brake from {omega_rad_s:.2} rad/s could not be measured: {why}")]
    Unmeasured {
        /// Commanded speed, rad/s.
        omega_rad_s: f64,
        /// The measurement's reason.
        why: String,
    },
    /// The simulated brake does not hop.
    #[error(transparent)]
    Hop(#[from] HopError),
    /// The corrections did not bring the simulated landing to the target.
    #[error("the closed loop did not converge on {distance_m} m at {slope_deg} deg: the simulated landing is {landed_m:.3} m")]
    NoConvergence {
        /// Target, m.
        distance_m: f64,
        /// Slope, deg.
        slope_deg: f64,
        /// Closest simulated landing, m.
        landed_m: f64,
    },
}

/// The simulated device's state between ticks.
#[derive(Debug, Clone)]
struct Run {
    core: Core,
    plant: Plant,
    tick: u32,
    settled: bool,
}

/// What one simulated brake gave.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SimulatedBrake {
    /// Speed at brake start and braking time, measured as replay measures them.
    pub measurement: BrakeMeasurement,
    /// Whether the spin-up reported Settled before the brake.
    pub settled: bool,
}

/// A spin-up held at its target, ready to brake (cloned for every brake tried).
#[derive(Debug, Clone)]
pub struct Held {
    run: Run,
    omega_rad_s: f64,
}

impl Held {
    /// Whether the spin-up reported Settled (otherwise the settle timeout ended it).
    pub fn settled(&self) -> bool {
        self.run.settled
    }

    /// Speed estimate at the end of the hold, rad/s.
    pub fn speed_rad_s(&self) -> f32 {
        self.run.core.estimate.speed_rad_s
    }

    /// The controller's integrator at the end of the hold, V.
    pub fn integral_v(&self) -> f32 {
        self.run.core.integral_v
    }
}

/// One tick's record of a simulated run (for tests and plots).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LoopSample {
    /// Device time, s.
    pub t_s: f64,
    /// True flywheel speed, rad/s.
    pub speed_rad_s: f64,
    /// Estimated speed, rad/s.
    pub estimate_rad_s: f32,
    /// Reference, rad/s.
    pub reference_rad_s: f32,
    /// Voltage the controller applied, V.
    pub voltage_v: f32,
    /// True motor current, A.
    pub current_a: f64,
    /// Phase after the tick.
    pub phase: Phase,
}

/// The device's control step on the nominal bench; see the module docs.
#[derive(Debug, Clone)]
pub struct ClosedLoop {
    params: Params,
    mock: MockParams,
    ctx: StepContext,
    counts_per_rev: u32,
    sample_time_us: u32,
    kind: &'static str,
}

impl ClosedLoop {
    /// The loop of `controller` configured as the bench configures a device built
    /// from `params` (the mock's device parameters, the same `Config`).
    pub fn new(params: &Params, controller: &ControllerSpec) -> Result<Self, ClosedLoopError> {
        let mut mock = params.mock_params();
        mock.coulomb_friction_n_m = 0.0;
        mock.static_friction_n_m = 0.0;
        mock.current_noise_a = 0.0;
        mock.current_offset_a = 0.0;
        Self::with_mock(params, controller, mock)
    }

    /// [`ClosedLoop::new`] on a plant with these `[mock]` parameters (friction the
    /// controller does not know of, sensor offsets): how host tests load the loop
    /// with an unmodelled torque.
    pub fn with_mock(
        params: &Params,
        controller: &ControllerSpec,
        mock: MockParams,
    ) -> Result<Self, ClosedLoopError> {
        mock.validate()
            .map_err(|e| MockError::Plant(PlantError::Mock(e)))?;
        let device = mock_device_params(params, &mock)?;
        let facts = DeviceFacts {
            sample_time_us: device.sample_time_us,
            limits: device.limits,
        };
        let config = device_config(params, controller, &facts, 1)?;
        validate_config(&config, &device).map_err(|reason| ClosedLoopError::Refused {
            what: "configuration",
            reason,
        })?;
        let ts = device.sample_time_s();
        let core = Core::new(device.counts_per_rev, ts, Watchdog::new(1, 1));
        let resolution = core.estimator.resolution_rad_s();
        let safety = SafetyLimits::new(&device.limits, device.counts_per_rev, ts, resolution);
        Ok(Self {
            params: params.clone(),
            mock,
            ctx: StepContext::new(config, device.limits, ts, safety),
            counts_per_rev: device.counts_per_rev,
            sample_time_us: device.sample_time_us,
            kind: controller.kind_name(),
        })
    }

    /// The configuration simulated (what the bench sends the device).
    pub fn config(&self) -> &Config {
        &self.ctx.config
    }

    fn ts(&self) -> f64 {
        f64::from(self.sample_time_us) * 1e-6
    }

    fn fresh(&self) -> Result<Run, ClosedLoopError> {
        let plant = Plant::new(self.params.motor, self.params.bench, self.mock, self.ts())
            .map_err(MockError::from)?;
        // The host's heartbeats keep the watchdog fed: fed every tick here.
        let watchdog = Watchdog::new(u32::MAX / 2, self.sample_time_us);
        Ok(Run {
            core: Core::new(self.counts_per_rev, self.ctx.ts_s, watchdog),
            plant,
            tick: 0,
            settled: false,
        })
    }

    /// One control period; returns the tick's sample.
    fn step(&self, run: &mut Run) -> Result<(LoopSample, ReplaySample), ClosedLoopError> {
        let inputs = Inputs {
            count: run.plant.encoder_count(),
            current_a: run.plant.sense_current_a() as f32,
        };
        run.core.watchdog.feed();
        let (out, events) = control_in_place(&mut run.core, &inputs, &self.ctx);
        run.plant.set_enabled(out.enabled);
        run.plant.set_voltage(f64::from(out.voltage_v));
        run.plant.step();
        for e in &events {
            match *e {
                EventKind::Settled { .. } => run.settled = true,
                EventKind::Fault { code, value } => {
                    return Err(ClosedLoopError::Fault {
                        code: code.name(),
                        value,
                        speed_rad_s: run.core.estimate.speed_rad_s,
                    })
                }
                _ => {}
            }
        }
        let time_us = u64::from(run.tick) * u64::from(self.sample_time_us);
        let replay = ReplaySample {
            index: run.tick,
            time_us,
            speed_rad_s: run.core.estimate.speed_rad_s,
            current_a: inputs.current_a,
            reference_rad_s: run.core.profile.reference(),
            phase: run.core.profile.phase(),
        };
        let sample = LoopSample {
            t_s: time_us as f64 * 1e-6,
            speed_rad_s: run.plant.speed_rad_s(),
            estimate_rad_s: replay.speed_rad_s,
            reference_rad_s: replay.reference_rad_s,
            voltage_v: saturate(out.voltage_v, self.ctx.config.max_voltage_v),
            current_a: run.plant.current_a(),
            phase: replay.phase,
        };
        run.tick = run.tick.wrapping_add(1);
        Ok((sample, replay))
    }

    /// Spins up to `omega_rad_s` under `profile` and holds until Settled (or the
    /// settle timeout, as an experiment does); `trace` gets every tick.
    pub fn spin_up(
        &self,
        omega_rad_s: f64,
        profile: &SpinUpProfile,
        mut trace: impl FnMut(&LoopSample),
    ) -> Result<Held, ClosedLoopError> {
        let mut run = self.fresh()?;
        let spin = SpinUp {
            target_rad_s: omega_rad_s as f32,
            ramp_rad_s2: profile.ramp_rad_s2 as f32,
            settle_tolerance_rad_s: profile.settle_tolerance_rad_s as f32,
            hold_ms: (profile.hold_s * 1e3).round() as u32,
        };
        let limits = &self.ctx.limits;
        validate_spin_up(
            &spin,
            limits.max_speed_rad_s,
            self.ctx.config.max_speed_rad_s,
        )
        .map_err(|reason| ClosedLoopError::SpinUpRefused {
            omega_rad_s,
            limit_rad_s: f64::from(
                limits
                    .max_speed_rad_s
                    .min(TARGET_TRIP_MARGIN * self.ctx.config.max_speed_rad_s),
            ),
            reason,
        })?;
        run.core
            .profile
            .start_spin_up(&spin, 0.0, self.ctx.ts_s, &mut Events::new());
        let deadline = omega_rad_s / profile.ramp_rad_s2 + profile.hold_s + SETTLE_TIMEOUT_S;
        let ticks = (deadline / self.ts()).ceil() as u64;
        for _ in 0..ticks {
            let (s, _) = self.step(&mut run)?;
            trace(&s);
            if run.settled {
                break;
            }
        }
        Ok(Held { run, omega_rad_s })
    }

    /// Brakes the held flywheel as `brake` says and measures it; `trace` gets every
    /// tick of the brake.
    pub fn brake(
        &self,
        held: &Held,
        brake: BrakeMode,
        mut trace: impl FnMut(&LoopSample),
    ) -> Result<SimulatedBrake, ClosedLoopError> {
        let mut run = held.run.clone();
        let (command, planned_s) = match brake {
            BrakeMode::Ramp { time_s } => (
                Brake::Ramp {
                    duration_us: (time_s * 1e6).round().clamp(1.0, f64::from(u32::MAX)) as u32,
                },
                time_s,
            ),
            BrakeMode::MaxEffort => (Brake::MaxEffort, 0.0),
        };
        validate_brake(&command).map_err(|reason| ClosedLoopError::Refused {
            what: "brake",
            reason,
        })?;
        if run.core.profile.phase() != Phase::Hold {
            return Err(ClosedLoopError::Refused {
                what: "brake",
                reason: NackReason::InvalidInState,
            });
        }
        run.core
            .profile
            .start_brake(&command, self.sample_time_us, &mut Events::new());
        let mut acc = ExperimentAccumulator::new(ExperimentStart {
            id: "closed-loop".into(),
            epoch_ns: 0,
            omega_target_rad_s: held.omega_rad_s,
            brake_time_s: (planned_s > 0.0).then_some(planned_s),
            planned_brake_time_s: None,
            ramp_rad_s2: 0.0,
            settle_tolerance_rad_s: 0.0,
            hold_s: 0.0,
            decimation: 1,
            sample_time_s: self.ts(),
            slope_deg: None,
            target_m: None,
        });
        let ticks = ((planned_s + STOP_TIMEOUT_S) / self.ts()).ceil() as u64;
        for _ in 0..ticks {
            let (s, r) = self.step(&mut run)?;
            trace(&s);
            acc.telemetry(&r);
            if run.core.profile.phase() == Phase::Idle {
                break;
            }
        }
        let data = acc.finish(None);
        let measurement = data
            .measurement
            .map_err(|why| ClosedLoopError::Unmeasured {
                omega_rad_s: held.omega_rad_s,
                why,
            })?;
        Ok(SimulatedBrake {
            measurement,
            settled: held.run.settled,
        })
    }

    /// The ramp (no shorter than `floor_s`) whose simulated braking time is
    /// `wanted_s`, with its brake; the floor's brake when that is already slower.
    fn ramp_for(
        &self,
        held: &Held,
        floor_s: f64,
        floor: SimulatedBrake,
        wanted_s: f64,
    ) -> Result<(f64, SimulatedBrake), ClosedLoopError> {
        if floor.measurement.brake_time_s >= wanted_s {
            return Ok((floor_s, floor));
        }
        // Secant on ramp -> measured time (monotone, nearly a unit slope plus the lag).
        let (mut t0, mut d0) = (floor_s, floor.measurement.brake_time_s - wanted_s);
        let mut t1 = floor_s + (wanted_s - floor.measurement.brake_time_s);
        let mut best = (floor_s, floor);
        for _ in 0..MAX_RAMP_STEPS {
            let b = self.brake(held, BrakeMode::Ramp { time_s: t1 }, |_| {})?;
            let d1 = b.measurement.brake_time_s - wanted_s;
            if d1.abs() < (best.1.measurement.brake_time_s - wanted_s).abs() {
                best = (t1, b);
            }
            if d1.abs() < BRAKE_TIME_TOLERANCE_S {
                break;
            }
            let slope = if (d1 - d0).abs() > 1e-12 {
                (d1 - d0) / (t1 - t0)
            } else {
                1.0
            };
            let next = (t1 - d1 / slope.max(0.1)).max(floor_s);
            (t0, d0, t1) = (t1, d1, next);
        }
        Ok(best)
    }

    /// The compensated plan of `distance_m` on `slope_deg` with this loop in it; see
    /// the module docs. The plan's `omega_f_rad_s` and `brake_time_s` are what the
    /// device is commanded; `closed_loop` says what the simulation did with them.
    pub fn plan(
        &self,
        distance_m: f64,
        slope_deg: f64,
        profile: &SpinUpProfile,
    ) -> Result<Plan, ClosedLoopError> {
        let ideal = ideal_plan(&self.params, distance_m, slope_deg, PlanMode::Compensated)?;
        let r = &self.params.robot;
        let eta = r.eta();
        let aim = ((r.alpha_deg + slope_deg).to_radians() - std::f64::consts::FRAC_PI_4).max(0.0);
        let attempt = |omega: f64| -> Result<(f64, SimulatedBrake, f64), ClosedLoopError> {
            let held = self.spin_up(omega, profile, |_| {})?;
            let floor_s = min_brake_time(&self.params, omega);
            let floor = self.brake(&held, BrakeMode::Ramp { time_s: floor_s }, |_| {})?;
            let wanted = 2.0 * aim / (eta * floor.measurement.omega_f_rad_s);
            let (ramp, b) = self.ramp_for(&held, floor_s, floor, wanted)?;
            let m = &b.measurement;
            let landed = closed_form(&self.params, m.omega_f_rad_s, m.brake_time_s, slope_deg)?;
            Ok((ramp, b, landed.distance_m))
        };
        // Secant on the commanded speed; the distance grows about as omega^2.
        let mut w0 = ideal.omega_f_rad_s;
        let mut a0 = attempt(w0)?;
        let mut best = (w0, a0);
        let mut w1 = w0 * (distance_m / a0.2).sqrt();
        for _ in 0..MAX_OMEGA_STEPS {
            if ((best.1 .2 - distance_m) / distance_m).abs() < DISTANCE_TOLERANCE {
                break;
            }
            let a1 = attempt(w1)?;
            if (a1.2 - distance_m).abs() < (best.1 .2 - distance_m).abs() {
                best = (w1, a1);
            }
            let slope = (a1.2 - a0.2) / (w1 - w0);
            let next = if slope > 0.0 && slope.is_finite() {
                w1 + (distance_m - a1.2) / slope
            } else {
                w1 * (distance_m / a1.2).sqrt()
            };
            (w0, a0, w1) = (w1, a1, next.clamp(0.5 * w1, 1.5 * w1));
        }
        let (omega, (ramp, b, landed_m)) = best;
        if ((landed_m - distance_m) / distance_m).abs() >= DISTANCE_REFUSAL {
            return Err(ClosedLoopError::NoConvergence {
                distance_m,
                slope_deg,
                landed_m,
            });
        }
        let m = b.measurement;
        let landing = closed_form(&self.params, m.omega_f_rad_s, m.brake_time_s, slope_deg)?;
        let mut warnings = Vec::new();
        if !b.settled {
            warnings.push(format!(
                "the simulated spin-up to {omega:.2} rad/s did not settle within {} rad/s before its brake",
                profile.settle_tolerance_rad_s
            ));
        }
        Ok(Plan {
            mode: PlanMode::Compensated,
            distance_m,
            slope_deg,
            omega_f_rad_s: omega,
            brake_time_s: ramp,
            brake_torque_nm: Some(r.flywheel_inertia_kg_m2 * m.omega_f_rad_s / m.brake_time_s),
            launch_angle_deg: landing.launch_angle_deg,
            launch_speed_m_s: landing.launch_speed_m_s,
            spinup_time_min_s: spinup_time_min(&self.params, omega, slope_deg),
            flight_time_s: landing.flight_time_s,
            warnings,
            closed_loop: Some(ClosedLoopFigures {
                controller_kind: self.kind.to_string(),
                ideal_brake_time_s: ideal.brake_time_s,
                ideal_omega_f_rad_s: ideal.omega_f_rad_s,
                simulated_omega_f_rad_s: m.omega_f_rad_s,
                simulated_brake_time_s: m.brake_time_s,
                simulated_distance_m: landing.distance_m,
                settled: b.settled,
            }),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use hopbench_model::design::{design_integral, Plant as DesignPlant, PoleSpec, SimSpec};
    use hopbench_model::motor::MotorModel;

    const INTEGRAL: ControllerSpec = ControllerSpec::Integral {
        settling_time_s: 0.1,
        overshoot_pct: 0.0,
    };

    /// The mock's default friction (Coulomb and static, unknown to the controller's
    /// design) without sensor noise, so that a steady error is the controller's.
    fn with_friction(controller: &ControllerSpec) -> ClosedLoop {
        let params = Params::default_paper();
        let mock = MockParams {
            current_noise_a: 0.0,
            current_offset_a: 0.0,
            ..MockParams::default()
        };
        assert!(mock.coulomb_friction_n_m > 0.0);
        ClosedLoop::with_mock(&params, controller, mock).unwrap()
    }

    fn hold_error(l: &ClosedLoop, omega: f64) -> (Held, f64) {
        let held = l.spin_up(omega, &SpinUpProfile::DEFAULT, |_| {}).unwrap();
        // Mean true speed over the last window: the estimate's quantization averaged.
        let mut run = held.run.clone();
        let n = 400;
        let mut sum = 0.0;
        for _ in 0..n {
            sum += l.step(&mut run).unwrap().0.speed_rad_s;
        }
        (held, sum / n as f64 - omega)
    }

    #[test]
    fn integral_action_holds_the_reference_under_unmodelled_friction() {
        let (held, err) = hold_error(&with_friction(&INTEGRAL), 150.0);
        assert!(held.settled());
        assert!(err.abs() < 0.2, "integral: {err} rad/s");
        assert!(held.integral_v() > 0.05, "{} V", held.integral_v());
        // The same bench under plain state feedback keeps a steady deficit.
        let (held, err) = hold_error(&with_friction(&ControllerSpec::DEFAULT), 150.0);
        assert!(err < -3.0, "state feedback: {err} rad/s");
        assert!(!held.settled());
    }

    /// On the mock's default bench (friction, the current sensor's noise and offset),
    /// the integral controller settles at every speed of the paper's grid within the
    /// settle timeout even when asked to hold for a full second: the settle check
    /// judges the estimator's window mean, not its extrapolation (whose quantization
    /// alone spans 1.53 rad/s and restarted the hold every few hundred ticks).
    #[test]
    fn the_integral_controller_settles_on_the_noisy_bench_at_every_speed() {
        let params = Params::default_paper();
        let profile = SpinUpProfile {
            hold_s: 1.0,
            ..SpinUpProfile::DEFAULT
        };
        for omega in [84.0, 160.0, 305.0, 366.0, 420.0] {
            for seed in 1..=3 {
                let mock = MockParams {
                    seed,
                    ..MockParams::default()
                };
                assert!(mock.current_noise_a > 0.0);
                let l = ClosedLoop::with_mock(&params, &INTEGRAL, mock).unwrap();
                let mut true_error = 0.0f64;
                let held = l
                    .spin_up(omega, &profile, |s| {
                        if s.phase == Phase::Hold {
                            true_error = s.speed_rad_s - omega;
                        }
                    })
                    .unwrap();
                assert!(held.settled(), "{omega} rad/s, seed {seed}: not settled");
                assert!(
                    true_error.abs() < profile.settle_tolerance_rad_s,
                    "{omega} rad/s, seed {seed}: {true_error} rad/s off when settled"
                );
            }
        }
    }

    /// The speed at brake start as replay measures it (the first brake sample's
    /// estimate) against the plant's true speed at that tick, on the noisy mock bench:
    /// the measurement is within the estimate's quantization (two resolutions) of the
    /// truth, and the true speed itself is what scatters around the target (the
    /// figures the README gives: about 1.3 rad/s, 1.6 % at 84 rad/s).
    #[test]
    fn the_measured_speed_at_brake_start_is_the_true_one_within_the_estimate_s_quantization() {
        let params = Params::default_paper();
        let mut worst_true = 0.0f64;
        for omega in [84.0, 250.0, 366.0] {
            for seed in 1..=4 {
                let mock = MockParams {
                    seed,
                    ..MockParams::default()
                };
                let l = ClosedLoop::with_mock(&params, &INTEGRAL, mock).unwrap();
                let resolution = 2.0 * std::f64::consts::PI / (1024.0 * 16.0 * 0.0005);
                let held = l.spin_up(omega, &SpinUpProfile::DEFAULT, |_| {}).unwrap();
                assert!(held.settled(), "{omega} rad/s, seed {seed}");
                let mut true_at_start = None;
                let b = l
                    .brake(&held, BrakeMode::Ramp { time_s: 0.3 }, |s| {
                        true_at_start.get_or_insert(s.speed_rad_s);
                    })
                    .unwrap();
                let truth = true_at_start.unwrap();
                let measured = b.measurement.omega_f_rad_s;
                assert!(
                    (measured - truth).abs() <= 2.0 * resolution + 0.1,
                    "{omega} rad/s, seed {seed}: measured {measured}, true {truth}"
                );
                worst_true = worst_true.max((truth - omega).abs());
            }
        }
        // Settled within the 2 rad/s tolerance, and not closer than the loop holds it.
        assert!(worst_true < 2.0, "{worst_true}");
    }

    #[test]
    fn integral_action_tracks_a_ramp_under_unmodelled_friction() {
        let ramp_error = |controller: &ControllerSpec| {
            let l = with_friction(controller);
            let held = l.spin_up(200.0, &SpinUpProfile::DEFAULT, |_| {}).unwrap();
            let mut errors = Vec::new();
            let t0 = held.run.tick as f64 * 5e-4;
            l.brake(&held, BrakeMode::Ramp { time_s: 1.0 }, |s| {
                let t = s.t_s - t0;
                // The second half of the ramp, from 100 rad/s down to 20 rad/s.
                if (0.5..0.9).contains(&t) {
                    errors.push(s.speed_rad_s - f64::from(s.reference_rad_s));
                }
            })
            .unwrap();
            errors
        };
        let errors = ramp_error(&INTEGRAL);
        let mean = errors.iter().sum::<f64>() / errors.len() as f64;
        assert!(
            mean.abs() < 0.3,
            "integral: mean error {mean} rad/s on the ramp"
        );
        let errors = ramp_error(&ControllerSpec::DEFAULT);
        let mean = errors.iter().sum::<f64>() / errors.len() as f64;
        assert!(
            mean.abs() > 3.0,
            "state feedback: mean error {mean} rad/s on the ramp"
        );
    }

    #[test]
    fn a_step_into_the_voltage_limit_recovers_without_overshoot_beyond_the_design() {
        let params = Params::default_paper();
        let motor = MotorModel::new(params.motor);
        let d = motor.discretize(params.bench.sample_time_s).unwrap();
        let plant = DesignPlant {
            phi: d.phi,
            gamma: d.gamma,
            ts: params.bench.sample_time_s,
            continuous: None,
        };
        let poles = PoleSpec::Response {
            settling_s: 0.1,
            overshoot_pct: 0.0,
        };
        let sim = SimSpec {
            step_rad_s: 50.0,
            supply_v: params.bench.supply_voltage_v,
            duration_s: 1.0,
        };
        let design = design_integral(&plant, &poles, &sim).unwrap();
        let l = with_friction(&INTEGRAL);
        // A ramp far faster than the motor: a step for the controller.
        let step = SpinUpProfile {
            ramp_rad_s2: 1e6,
            ..SpinUpProfile::DEFAULT
        };
        let target = 400.0;
        let (mut peak, mut clipped) = (0.0f64, 0);
        let held = l
            .spin_up(target, &step, |s| {
                peak = peak.max(s.speed_rad_s);
                if s.voltage_v >= 24.0 {
                    clipped += 1;
                }
            })
            .unwrap();
        assert!(clipped > 100, "{clipped} ticks at the voltage limit");
        assert!(held.settled());
        let overshoot_pct = (peak / target - 1.0) * 100.0;
        assert!(
            overshoot_pct <= design.overshoot_pct,
            "{overshoot_pct} % vs the design's {} %",
            design.overshoot_pct
        );
    }

    #[test]
    fn the_brake_starts_without_a_kick() {
        // Three times the mock's friction, so that what the integrator carries stands
        // well above the quantized speed's tick-to-tick variation.
        let params = Params::default_paper();
        let d = MockParams::default();
        let mock = MockParams {
            current_noise_a: 0.0,
            current_offset_a: 0.0,
            coulomb_friction_n_m: 3.0 * d.coulomb_friction_n_m,
            static_friction_n_m: 3.0 * d.static_friction_n_m,
            ..d
        };
        let l = ClosedLoop::with_mock(&params, &INTEGRAL, mock).unwrap();
        let mut hold = Vec::new();
        let held = l
            .spin_up(250.0, &SpinUpProfile::DEFAULT, |s| {
                if s.phase == Phase::Hold {
                    hold.push(s.voltage_v);
                }
            })
            .unwrap();
        // The tick-to-tick variation of the held voltage (the quantized speed).
        let tail = &hold[hold.len() - 200..];
        let jitter = tail
            .windows(2)
            .map(|w| (w[1] - w[0]).abs())
            .fold(0.0f32, f32::max);
        let mut first = None;
        l.brake(&held, BrakeMode::Ramp { time_s: 0.5 }, |s| {
            first.get_or_insert(s.voltage_v);
        })
        .unwrap();
        let kick = (first.unwrap() - hold.last().unwrap()).abs();
        // The integrator holds the friction's share of the voltage; dropping it at the
        // brake would kick by that much, several times the hold's own variation.
        let carried = held.integral_v().abs();
        assert!(
            carried > 3.0 * jitter,
            "{carried} V carried, jitter {jitter} V"
        );
        assert!(kick <= jitter, "{kick} V at brake start, jitter {jitter} V");
    }

    #[test]
    fn the_plan_lands_the_simulated_brake_on_the_target() {
        let params = Params::default_paper();
        let l = ClosedLoop::new(&params, &INTEGRAL).unwrap();
        let p = l.plan(100.0, -15.0, &SpinUpProfile::DEFAULT).unwrap();
        let c = p.closed_loop.as_ref().unwrap();
        assert_eq!(c.controller_kind, "integral");
        assert!(
            ((c.simulated_distance_m - 100.0) / 100.0).abs() < 3e-3,
            "{c:?}"
        );
        // The loop's lag: the measured brake is slower than the ideal one.
        assert!(c.simulated_brake_time_s > c.ideal_brake_time_s, "{c:?}");
        assert!(c.settled);
        // Flying the plan again on the loop gives the same landing.
        let held = l
            .spin_up(p.omega_f_rad_s, &SpinUpProfile::DEFAULT, |_| {})
            .unwrap();
        let b = l
            .brake(
                &held,
                BrakeMode::Ramp {
                    time_s: p.brake_time_s,
                },
                |_| {},
            )
            .unwrap();
        assert_eq!(b.measurement.brake_time_s, c.simulated_brake_time_s);
        // A hop that aims at 45 deg: the brake is lengthened to the aimed deflection.
        let p = l.plan(50.0, 20.0, &SpinUpProfile::DEFAULT).unwrap();
        let c = p.closed_loop.as_ref().unwrap();
        assert!(
            ((c.simulated_distance_m - 50.0) / 50.0).abs() < 3e-3,
            "{c:?}"
        );
        assert!(
            (p.launch_angle_deg - 45.0).abs() < 0.1,
            "{}",
            p.launch_angle_deg
        );
        // The ideal planner's refusals stand.
        assert!(matches!(
            l.plan(200.0, 0.0, &SpinUpProfile::DEFAULT),
            Err(ClosedLoopError::Plan(PlanError::EscapeSpeed { .. }))
        ));
    }
}
