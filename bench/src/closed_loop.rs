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
//!   time) is the target within [`DISTANCE_TOLERANCE`]. No speed above the device's
//!   spin-up limit ([`ClosedLoop::spin_up_limit_rad_s`]) is tried: a hop that still
//!   lands short from the limit is refused ([`ClosedLoopError::BeyondSpinUpLimit`]),
//!   as is one whose simulated spin-up under a controller with integral action does
//!   not settle before its brake ([`ClosedLoopError::NotSettled`], a speed near the
//!   motor's reach), which the device would brake on the settle timeout. (Without
//!   integral action the nominal loop keeps a steady error and never settles: its
//!   plans only warn, as before.)
//!
//! The loop's lag, the saturation of the voltage and the supply's current limit are
//! thus in the plan; the friction the robot file does not model is not (the integral
//! controller removes its steady error on the bench).
use std::collections::VecDeque;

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
use hopbench_recording::measurement::{
    BrakeMeasurement, ExperimentAccumulator, BRAKE_START_WINDOW_S,
};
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
    /// The hop needs a spin-up faster than the device accepts: up to the highest speed
    /// it accepts the simulated brake lands short.
    #[error("{distance_m} m on {slope_deg} deg needs a flywheel speed above the device's spin-up limit {limit_rad_s:.2} rad/s: spun up to at most the limit, the simulated brake lands at {landed_m:.3} m at best")]
    BeyondSpinUpLimit {
        /// Target, m.
        distance_m: f64,
        /// Slope, deg.
        slope_deg: f64,
        /// Highest target the device accepts, rad/s.
        limit_rad_s: f64,
        /// Closest simulated landing, m.
        landed_m: f64,
    },
    /// The simulated spin-up the hop needs does not settle before its brake under a
    /// controller with integral action (a speed near what the motor reaches on the
    /// supply): the device would brake on the settle timeout.
    #[error("{distance_m} m on {slope_deg} deg needs {omega_rad_s:.2} rad/s, and the simulated spin-up to it does not settle within {tolerance_rad_s} rad/s (the motor reaches {reach_rad_s:.2} rad/s on the supply): it would brake on the settle timeout")]
    NotSettled {
        /// Target, m.
        distance_m: f64,
        /// Slope, deg.
        slope_deg: f64,
        /// Commanded speed of the closest landing, rad/s.
        omega_rad_s: f64,
        /// Settle tolerance, rad/s.
        tolerance_rad_s: f64,
        /// The motor's steady speed at the supply voltage, rad/s.
        reach_rad_s: f64,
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
    /// The latest samples as the device sends them (the span replay averages for the
    /// speed at brake start, [`BRAKE_START_WINDOW_S`]), for the brake's measurement.
    recent: VecDeque<ReplaySample>,
    recent_cap: usize,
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

    /// The plant's true speed at the end of the hold (at brake start), rad/s.
    pub fn true_speed_rad_s(&self) -> f64 {
        self.run.plant.speed_rad_s()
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

    /// The highest spin-up target the device accepts, rad/s: its speed limit, and
    /// below [`TARGET_TRIP_MARGIN`] of the configured overspeed threshold (the
    /// device's `validate_spin_up`, in its own f32 arithmetic).
    pub fn spin_up_limit_rad_s(&self) -> f64 {
        let trip = TARGET_TRIP_MARGIN * self.ctx.config.max_speed_rad_s;
        // The largest f32 strictly below the trip margin.
        let below_trip = if trip > 0.0 {
            f32::from_bits(trip.to_bits() - 1)
        } else {
            0.0
        };
        f64::from(self.ctx.limits.max_speed_rad_s.min(below_trip))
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
        let recent_cap = (BRAKE_START_WINDOW_S / self.ts()).ceil() as usize + 2;
        Ok(Run {
            core: Core::new(self.counts_per_rev, self.ctx.ts_s, watchdog),
            plant,
            tick: 0,
            settled: false,
            recent: VecDeque::with_capacity(recent_cap),
            recent_cap,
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
        if run.recent.len() == run.recent_cap {
            run.recent.pop_front();
        }
        run.recent.push_back(replay);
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
            limit_rad_s: self.spin_up_limit_rad_s(),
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
        // The hold's last samples, from which replay measures the speed at brake start.
        for r in &run.recent {
            acc.telemetry(r);
        }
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
        // Secant on the commanded speed; the distance grows about as omega^2. No
        // speed above the device's spin-up limit is tried or planned.
        let limit = self.spin_up_limit_rad_s();
        let mut w0 = ideal.omega_f_rad_s.min(limit);
        let mut a0 = attempt(w0)?;
        // The closest landing, preferring a spin-up that settled (one that did not
        // would brake on the settle timeout).
        let better = |a: &(f64, SimulatedBrake, f64), b: &(f64, SimulatedBrake, f64)| {
            (a.1.settled, -(a.2 - distance_m).abs()) > (b.1.settled, -(b.2 - distance_m).abs())
        };
        let mut best = (w0, a0);
        let mut hit_limit = w0 == limit;
        // The slowest spin-up tried that did not settle.
        let mut unsettled = (!a0.1.settled).then_some(w0);
        let mut w1 = (w0 * (distance_m / a0.2).sqrt()).min(limit);
        for _ in 0..MAX_OMEGA_STEPS {
            let close = ((best.1 .2 - distance_m) / distance_m).abs() < DISTANCE_TOLERANCE;
            if (close && best.1 .1.settled) || w1 == w0 {
                break;
            }
            let a1 = attempt(w1)?;
            hit_limit |= w1 == limit;
            if !a1.1.settled {
                unsettled = Some(unsettled.map_or(w1, |u: f64| u.min(w1)));
            }
            if better(&a1, &best.1) {
                best = (w1, a1);
            }
            let slope = (a1.2 - a0.2) / (w1 - w0);
            let next = if slope > 0.0 && slope.is_finite() {
                w1 + (distance_m - a1.2) / slope
            } else {
                w1 * (distance_m / a1.2).sqrt()
            };
            (w0, a0, w1) = (w1, a1, next.clamp(0.5 * w1, 1.5 * w1).min(limit));
        }
        let (omega, (ramp, b, landed_m)) = best;
        let off = ((landed_m - distance_m) / distance_m).abs() >= DISTANCE_REFUSAL;
        let not_settled = |omega_rad_s: f64| ClosedLoopError::NotSettled {
            distance_m,
            slope_deg,
            omega_rad_s,
            tolerance_rad_s: profile.settle_tolerance_rad_s,
            reach_rad_s: self.params.max_motor_speed_rad_s(),
        };
        // A loop with integral action settles wherever the motor can hold the speed:
        // not settling is out of its reach. One without (the paper's gains, plain
        // state feedback) keeps a steady error and brakes on the timeout anyway,
        // which the plan's warning says.
        let integral = self.ctx.config.ki != 0.0;
        if integral && !b.settled {
            return Err(not_settled(omega));
        }
        if off {
            if let (true, Some(w), true) = (integral, unsettled, landed_m < distance_m) {
                return Err(not_settled(w));
            }
            if hit_limit && landed_m < distance_m {
                return Err(ClosedLoopError::BeyondSpinUpLimit {
                    distance_m,
                    slope_deg,
                    limit_rad_s: limit,
                    landed_m,
                });
            }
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
    use hopbench_model::design::{
        ackermann3, augmented, design_integral, poles_from_response, reference_gain_discrete,
        Plant as DesignPlant, PoleSpec, SimSpec,
    };
    use hopbench_model::motor::MotorModel;
    use hopbench_recording::measurement::OmegaFSource;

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

    /// The paper's parameters and their motor discretized at the bench's period, as
    /// the designs of these tests take them.
    fn paper_design_plant() -> (Params, DesignPlant) {
        let params = Params::default_paper();
        let motor = MotorModel::new(params.motor);
        let d = motor.discretize(params.bench.sample_time_s).unwrap();
        let plant = DesignPlant {
            phi: d.phi,
            gamma: d.gamma,
            ts: params.bench.sample_time_s,
            continuous: None,
        };
        (params, plant)
    }

    /// The design targets the integral kind is flown with: 0.1 s, 0 %.
    const PAPER_TARGETS: PoleSpec = PoleSpec::Response {
        settling_s: 0.1,
        overshoot_pct: 0.0,
    };

    /// The gains of the integral design as it placed its poles before: the third
    /// pole at the pair's real part (the electrical pole pulled in to -40/s), G of
    /// dC21. Kept to show what the electrical-pole rule changed.
    fn pulled_in_third_pole() -> ControllerSpec {
        let (_, plant) = paper_design_plant();
        let s = poles_from_response(0.1, 0.0).unwrap();
        let z = s.map(|p| (p * plant.ts).exp());
        let (phi_a, gamma_a) = augmented(&plant);
        let ka = ackermann3(&phi_a, &gamma_a, z, z[0].re).unwrap();
        let k = nalgebra::RowVector2::new(ka[0], ka[1]);
        let g = reference_gain_discrete(&plant.phi, &plant.gamma, &k).unwrap();
        ControllerSpec::Gains {
            k1: ka[0],
            k2: ka[1],
            g,
            ki: ka[2],
        }
    }

    /// The largest |true speed - target| over a second of settled hold on the mock's
    /// default bench (friction, the current sensor's noise and offset).
    fn hold_wander(controller: &ControllerSpec, omega: f64, seed: u64) -> f64 {
        let params = Params::default_paper();
        let mock = MockParams {
            seed,
            ..MockParams::default()
        };
        assert!(mock.current_noise_a > 0.0);
        let l = ClosedLoop::with_mock(&params, controller, mock).unwrap();
        let held = l.spin_up(omega, &SpinUpProfile::DEFAULT, |_| {}).unwrap();
        assert!(held.settled(), "{omega} rad/s, seed {seed}");
        let mut run = held.run.clone();
        let mut worst = 0.0f64;
        for _ in 0..2000 {
            let (s, _) = l.step(&mut run).unwrap();
            assert_eq!(s.phase, Phase::Hold);
            worst = worst.max((s.speed_rad_s - omega).abs());
        }
        worst
    }

    /// The 5 m hop's speed, 84 rad/s, held within 1 % by the flywheel itself: the
    /// electrical pole left where it is keeps the current sensor's noise out of the
    /// speed (about 0.07 rad/s of wander), where the pulled-in third pole (k2 = -10.1
    /// V/A against the 11.36 ohm winding) let it wander past 1 %.
    #[test]
    fn the_true_speed_stays_within_one_percent_in_a_steady_hold_at_84_rad_s() {
        let omega = 84.0;
        let (mut new, mut old) = (0.0f64, 0.0f64);
        for seed in 1..=3 {
            new = new.max(hold_wander(&INTEGRAL, omega, seed));
            old = old.max(hold_wander(&pulled_in_third_pole(), omega, seed));
        }
        assert!(new < 0.01 * omega, "integral: {new} rad/s off 84 rad/s");
        assert!(new < 0.2, "{new} rad/s");
        assert!(old > 0.01 * omega, "pulled-in third pole: {old} rad/s");
    }

    /// The speed at brake start as replay measures it (the mean of the hold's last
    /// 25 ms, `hopbench_recording::measurement`) against the plant's true speed when
    /// the brake starts, on the noisy mock bench: within 0.2 rad/s at every speed,
    /// where the first brake sample's estimate (the earlier measurement) is off by up
    /// to about 0.8 rad/s, 1 % at the 5 m hop's speed.
    #[test]
    fn the_speed_at_brake_start_is_the_hold_s_mean_within_0_2_rad_s_of_the_truth() {
        let params = Params::default_paper();
        let (mut worst_mean, mut worst_first) = (0.0f64, 0.0f64);
        for omega in [84.0, 160.0, 250.0, 366.0] {
            for seed in 1..=4 {
                let mock = MockParams {
                    seed,
                    ..MockParams::default()
                };
                let l = ClosedLoop::with_mock(&params, &INTEGRAL, mock).unwrap();
                let held = l.spin_up(omega, &SpinUpProfile::DEFAULT, |_| {}).unwrap();
                assert!(held.settled(), "{omega} rad/s, seed {seed}");
                let truth = held.true_speed_rad_s();
                let mut first = None;
                let b = l
                    .brake(&held, BrakeMode::Ramp { time_s: 0.3 }, |s| {
                        first.get_or_insert(s.estimate_rad_s);
                    })
                    .unwrap();
                assert_eq!(b.measurement.omega_f_source, OmegaFSource::HoldMean);
                let measured = b.measurement.omega_f_rad_s;
                worst_mean = worst_mean.max((measured - truth).abs());
                worst_first = worst_first.max((f64::from(first.unwrap()) - truth).abs());
            }
        }
        assert!(worst_mean <= 0.2, "hold mean: {worst_mean} rad/s off");
        // The first brake sample would not meet that tolerance.
        assert!(
            worst_first > 0.4,
            "first brake sample: {worst_first} rad/s off"
        );
    }

    /// The mean of speed - reference over the second half of a 1 s brake ramp from
    /// 200 rad/s (100 rad/s down to 20 rad/s).
    fn ramp_error(l: &ClosedLoop) -> f64 {
        let held = l.spin_up(200.0, &SpinUpProfile::DEFAULT, |_| {}).unwrap();
        let mut errors = Vec::new();
        let t0 = held.run.tick as f64 * 5e-4;
        l.brake(&held, BrakeMode::Ramp { time_s: 1.0 }, |s| {
            let t = s.t_s - t0;
            if (0.5..0.9).contains(&t) {
                errors.push(s.speed_rad_s - f64::from(s.reference_rad_s));
            }
        })
        .unwrap();
        errors.iter().sum::<f64>() / errors.len() as f64
    }

    /// The design's own steady lag behind a ramp of `rate` rad/s^2 (speed minus
    /// reference), from its discrete linear loop.
    fn designed_ramp_lag(rate: f64) -> f64 {
        let (_, plant) = paper_design_plant();
        let poles = PAPER_TARGETS;
        let sim = SimSpec {
            step_rad_s: 1.0,
            supply_v: 24.0,
            duration_s: 1.0,
        };
        let des = design_integral(&plant, &poles, &sim).unwrap();
        let (mut x, mut vz) = (nalgebra::Vector2::zeros(), 0.0);
        let mut e = 0.0;
        for k in 0..4000 {
            let r = rate * k as f64 * plant.ts;
            let u = -(des.k * x)[0] + des.g * r + vz;
            vz += des.ki * plant.ts * (r - x[0]);
            x = plant.phi * x + plant.gamma * u;
            e = x[0] - rate * (k + 1) as f64 * plant.ts;
        }
        e
    }

    /// The unmodelled friction leaves no steady error on a ramp under integral
    /// action: the loop lags the ramp by the design's own lag (about 15 ms of the
    /// ramp's rate, `hopbench_model::design`), with friction as without. The
    /// plain state feedback falls short by the friction's share instead.
    #[test]
    fn integral_action_tracks_a_ramp_under_unmodelled_friction() {
        let params = Params::default_paper();
        let nominal = ramp_error(&ClosedLoop::new(&params, &INTEGRAL).unwrap());
        let loaded = ramp_error(&with_friction(&INTEGRAL));
        // The brake ramp falls at 200 rad/s^2: the speed stays above it.
        let lag = designed_ramp_lag(-200.0);
        assert!(lag > 2.0 && lag < 4.0, "designed lag {lag} rad/s");
        assert!(
            (nominal - lag).abs() < 0.3,
            "nominal {nominal} vs {lag} rad/s"
        );
        assert!(
            (loaded - nominal).abs() < 0.3,
            "integral: {loaded} rad/s with friction, {nominal} without"
        );
        let nominal = ramp_error(&ClosedLoop::new(&params, &ControllerSpec::DEFAULT).unwrap());
        let loaded = ramp_error(&with_friction(&ControllerSpec::DEFAULT));
        assert!(
            (loaded - nominal).abs() > 3.0,
            "state feedback: {loaded} rad/s with friction, {nominal} without"
        );
    }

    #[test]
    fn a_step_into_the_voltage_limit_recovers_without_overshoot_beyond_the_design() {
        let (params, plant) = paper_design_plant();
        let poles = PAPER_TARGETS;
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

    /// No plan asks the device for a spin-up above its limit: on a 30 V supply (the
    /// motor then reaches beyond the device's limit) a hop that needs more is refused
    /// naming the limit, one just within it is planned below it.
    #[test]
    fn the_planner_never_plans_above_the_device_s_spin_up_limit() {
        let mut params = Params::default_paper();
        params.bench.supply_voltage_v = 30.0;
        assert!(params.max_motor_speed_rad_s() > 500.0);
        let l = ClosedLoop::new(&params, &INTEGRAL).unwrap();
        let limit = l.spin_up_limit_rad_s();
        // The device's own check accepts the limit and nothing above it.
        let c = l.config();
        let at = |w: f64| SpinUp {
            target_rad_s: w as f32,
            ramp_rad_s2: 1000.0,
            settle_tolerance_rad_s: 2.0,
            hold_ms: 200,
        };
        let max = l.ctx.limits.max_speed_rad_s;
        assert!(validate_spin_up(&at(limit), max, c.max_speed_rad_s).is_ok());
        let above = f64::from(f32::from_bits((limit as f32).to_bits() + 1));
        assert!(validate_spin_up(&at(above), max, c.max_speed_rad_s).is_err());
        let p = l.plan(80.0, -20.0, &SpinUpProfile::DEFAULT).unwrap();
        assert!(p.omega_f_rad_s <= limit, "{} > {limit}", p.omega_f_rad_s);
        assert!(p.closed_loop.unwrap().settled);
        let e = l.plan(90.0, -20.0, &SpinUpProfile::DEFAULT).unwrap_err();
        assert!(
            matches!(e, ClosedLoopError::BeyondSpinUpLimit { limit_rad_s, landed_m, .. }
                if limit_rad_s == limit && landed_m < 90.0),
            "{e}"
        );
        let text = e.to_string();
        assert!(text.contains(&format!("{limit:.2} rad/s")), "{text}");
        // Past the distance's peak too: the limit, not a failure to converge.
        let e = l.plan(65.0, -25.0, &SpinUpProfile::DEFAULT).unwrap_err();
        assert!(
            matches!(e, ClosedLoopError::BeyondSpinUpLimit { .. }),
            "{e}"
        );
    }

    /// On the robot file's 24 V the motor reaches less than the device accepts: a hop
    /// that needs more than the motor's reach is refused, since its spin-up would not
    /// settle and the device would brake on the settle timeout.
    #[test]
    fn a_hop_whose_spin_up_would_not_settle_is_refused() {
        let mut params = Params::default_paper();
        params.bench.supply_voltage_v = 22.0;
        let l = ClosedLoop::new(&params, &INTEGRAL).unwrap();
        assert!(params.max_motor_speed_rad_s() < l.spin_up_limit_rad_s());
        // The ideal plan is within the motor's reach, the loop's lag needs more.
        let ideal = ideal_plan(&params, 95.0, -15.0, PlanMode::Compensated).unwrap();
        assert!(ideal.omega_f_rad_s < params.max_motor_speed_rad_s());
        let e = l.plan(95.0, -15.0, &SpinUpProfile::DEFAULT).unwrap_err();
        assert!(matches!(e, ClosedLoopError::NotSettled { .. }), "{e}");
        assert!(e.to_string().contains("settle timeout"), "{e}");
        // Without integral action the nominal loop never settles (its steady error):
        // the plan is made, with a warning, as the comparison's columns need.
        let l = ClosedLoop::new(&Params::default_paper(), &ControllerSpec::Paper).unwrap();
        let p = l.plan(30.0, 0.0, &SpinUpProfile::DEFAULT).unwrap();
        assert!(!p.closed_loop.as_ref().unwrap().settled);
        assert!(p.warnings[0].contains("did not settle"), "{:?}", p.warnings);
    }
}
