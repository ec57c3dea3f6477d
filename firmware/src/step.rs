//! The control step as a pure function of the state and the inputs:
//! [`control`]`(core, inputs, ctx) -> (core', outputs, events)`. [`crate::Firmware::tick`]
//! runs it between reading the hardware and writing it, as [`control_in_place`] (the
//! same step, the state updated where it lies instead of copied in and out).
//!
//! Order within the step (as in ODrive's control loop): estimate the speed, run the
//! safety checks (a trip latches the fault and enters Fault), run the watchdog (expiry
//! in a moving phase starts a controlled stop, and ends an open-loop pulse), disarm when in Idle or Fault, then the
//! profile and the controller produce the outputs.
//!
//! The integrator of the speed controller ([`Core::integral_v`]) follows the phases:
//! - Idle and Fault (outputs off) reset it to 0, so every spin-up starts from 0;
//! - SpinUp -> Hold, Hold -> Brake (ramp) and every move to Stopping hand it over
//!   unchanged: the reference is continuous across those changes, so the voltage is
//!   too, and the brake starts from the voltage that held omega_f (no kick);
//! - a maximum-effort brake and the short-brake tail freeze it (the output is not the
//!   controller's then), so a Stop during them resumes from the held value;
//! - it integrates only while tracking, with the anti-windup of
//!   [`crate::controller::integrate`]. The voltage-inversion brake and its no-reverse
//!   rule are unchanged.

use hopbench_protocol::{Config, EventKind, Limits, Phase};

use crate::controller::{integrate, law_with_reference_term, no_reverse, saturate};
use crate::estimator::{Estimate, Lead, SpeedEstimator};
use crate::profile::{Demand, Events, Profile};
use crate::safety::{SafetyInputs, SafetyLimits, SafetyMonitor};
use crate::soft_f32::{add, lt, mul, sub};
use crate::watchdog::Watchdog;

/// Extra lead, beyond one period (the estimate is already compensated for its
/// delay), with which a braking
/// inversion is released before the predicted zero crossing, s. It covers the decay of
/// the winding current after the release (L/R = 0.68 ms for the paper's motor, three
/// time constants here); the shorted winding then stops the rest without reversing.
pub const BRAKE_LEAD_S: f32 = 0.002;

/// Sensor readings of one tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Inputs {
    /// Encoder count (wrapping).
    pub count: i32,
    /// Motor current, A.
    pub current_a: f32,
}

/// What to write to the motor driver.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Outputs {
    /// Bridge enabled.
    pub enabled: bool,
    /// Signed voltage, V (0 when disabled).
    pub voltage_v: f32,
}

/// Everything fixed during a step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepContext {
    /// Active configuration.
    pub config: Config,
    /// Device limits.
    pub limits: Limits,
    /// Control period, s.
    pub ts_s: f32,
    /// Safety thresholds derived from the device.
    pub safety: SafetyLimits,
    /// The integral gain times the control period (`config.ki * ts_s`), V per rad/s
    /// per tick: computed once per Configure so the tick multiplies once.
    pub integral_per_tick: f32,
}

impl StepContext {
    /// The context of `config` on a device with these limits, period and thresholds.
    pub fn new(config: Config, limits: Limits, ts_s: f32, safety: SafetyLimits) -> Self {
        Self {
            config,
            limits,
            ts_s,
            safety,
            integral_per_tick: config.ki * ts_s,
        }
    }
}

/// The controller's state between ticks.
#[derive(Debug, Clone, PartialEq)]
pub struct Core {
    /// Speed estimator.
    pub estimator: SpeedEstimator,
    /// Profile state machine.
    pub profile: Profile,
    /// Windowed safety checks.
    pub safety: SafetyMonitor,
    /// Host-link watchdog.
    pub watchdog: Watchdog,
    /// Latched faults, one `FaultCode::bit` each.
    pub latched_faults: u16,
    /// Latest estimate.
    pub estimate: Estimate,
    /// Voltage applied since the last tick, V.
    pub applied_v: f32,
    /// The speed controller's integrator, V (see the module docs for its resets).
    pub integral_v: f32,
    /// How far the speed is extrapolated when it falls: one period plus
    /// [`BRAKE_LEAD_S`], as the estimator's [`Lead`], taken once here instead of on
    /// every decelerating tick.
    pub ahead: Lead,
    /// The reference term `g r` of the last tracking tick, with the bits of the `g`
    /// and the `r` it was taken for: a tick whose gain and reference are the same
    /// (the whole Hold) reuses it instead of multiplying again.
    pub reference_term: ReferenceTerm,
}

/// `g r` for one gain and reference (see [`Core::reference_term`]).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ReferenceTerm {
    /// The bits of the gain `g`.
    pub gain_bits: u32,
    /// The bits of the reference `r`.
    pub reference_bits: u32,
    /// `g r` (`soft_f32::mul`), V.
    pub value_v: f32,
}

impl ReferenceTerm {
    /// `g * r`, the kept product when `g` and `r` are the ones it was taken for
    /// (bit for bit: the same product), else taken and kept.
    pub fn get(&mut self, g: f32, r: f32) -> f32 {
        if self.gain_bits != g.to_bits() || self.reference_bits != r.to_bits() {
            *self = Self {
                gain_bits: g.to_bits(),
                reference_bits: r.to_bits(),
                value_v: mul(g, r),
            };
        }
        self.value_v
    }
}

impl Core {
    /// Initial state: Idle, nothing latched.
    pub fn new(counts_per_rev: u32, ts_s: f32, watchdog: Watchdog) -> Self {
        let estimator = SpeedEstimator::new(counts_per_rev, ts_s);
        Self {
            ahead: estimator.lead(add(ts_s, BRAKE_LEAD_S)),
            reference_term: ReferenceTerm::default(),
            estimator,
            profile: Profile::default(),
            safety: SafetyMonitor::default(),
            watchdog,
            latched_faults: 0,
            estimate: Estimate::default(),
            applied_v: 0.0,
            integral_v: 0.0,
        }
    }

    /// Whether the flywheel is at rest: at most one count over the estimator window
    /// (the window mean at most [`SpeedEstimator::at_rest_rad_s`], 1.5 resolutions,
    /// compared in counts: the same outcome).
    pub fn stopped(&self) -> bool {
        self.estimate.window_counts.unsigned_abs() <= 1
    }

    /// The latest estimate's window mean, rad/s.
    pub fn mean_rad_s(&self) -> f32 {
        self.estimator.mean_rad_s(&self.estimate)
    }

    /// The latest estimate's speed extrapolated over one period and
    /// [`BRAKE_LEAD_S`] with its deceleration, if it decelerates (else the speed
    /// itself), rad/s.
    pub fn predicted_rad_s(&self) -> f32 {
        predict(&self.estimate, self.ahead)
    }
}

/// The speed of `est` extrapolated `ahead` when it decelerates, else the speed
/// itself ([`Core::predicted_rad_s`]).
#[inline(always)]
fn predict(est: &Estimate, ahead: Lead) -> f32 {
    if est.decelerating() {
        est.ahead_rad_s(ahead)
    } else {
        est.speed_rad_s
    }
}

/// One control step; see the module docs.
pub fn control(core: &Core, inputs: &Inputs, ctx: &StepContext) -> (Core, Outputs, Events) {
    let mut c = core.clone();
    let (out, events) = control_in_place(&mut c, inputs, ctx);
    (c, out, events)
}

/// [`control`] with the state updated in place: `c` becomes the step's new state, the
/// outputs and events are returned. The same step without copying the state in and
/// out (on the M0 those copies cost more than the estimator); [`crate::Firmware::tick`]
/// uses it.
pub fn control_in_place(c: &mut Core, inputs: &Inputs, ctx: &StepContext) -> (Outputs, Events) {
    let mut events = Events::new();
    let out = control_into(c, inputs, ctx, &mut events);
    (out, events)
}

/// [`control_in_place`] with the events appended to the caller's `events` (which
/// should start empty: a step adds at most [`crate::profile::EVENTS_MAX`]) instead of
/// returned: on the M0 returning the events' vector by value copies it, a hundred
/// bytes, every tick. [`crate::Firmware::tick`] uses it.
pub fn control_into(
    c: &mut Core,
    inputs: &Inputs,
    ctx: &StepContext,
    events: &mut Events,
) -> Outputs {
    let est = c.estimator.update(inputs.count);
    c.estimate = est;

    if c.profile.phase() != Phase::Fault {
        let checked = SafetyInputs {
            speed_rad_s: est.speed_rad_s,
            current_a: inputs.current_a,
            step_counts: est.step_counts,
            applied_v: c.applied_v,
        };
        if let Some((code, value)) = c
            .safety
            .check(&checked, &ctx.config, &ctx.limits, &ctx.safety)
        {
            c.latched_faults |= code.bit();
            let _ = events.push(EventKind::Fault { code, value });
            c.profile.fault(events);
        }
    }

    if c.watchdog.tick() {
        match c.profile.phase() {
            Phase::SpinUp | Phase::Hold | Phase::Brake => {
                let _ = events.push(EventKind::WatchdogExpired);
                c.profile.stop(est.speed_rad_s, events);
            }
            Phase::OpenLoop => {
                let _ = events.push(EventKind::WatchdogExpired);
                c.profile.end_open_loop(events);
            }
            Phase::Idle | Phase::Stopping | Phase::Fault => {}
        }
    }

    // The speed extrapolated over the lag with the deceleration, if any (with none, the
    // speed itself: no soft-float work on the ticks that do not slow down), and the
    // window mean: each only on a tick that uses it (the mean in Hold, the
    // extrapolation in the brakes and before a negative voltage), once.
    let mut predicted = None;
    let stopped = c.stopped();
    // Settling is judged on the window mean, not on the extrapolated speed: in Hold
    // the reference is constant, so the extrapolation adds only its quantization
    // (two resolutions, 1.53 rad/s, against the mean's one), which at a 2 rad/s
    // tolerance restarted the hold time on a flywheel within 1.3 rad/s of its target.
    let ahead = c.ahead;
    let demand = {
        let estimator = &c.estimator;
        c.profile.advance_with(
            || estimator.mean_rad_s(&est),
            || *predicted.get_or_insert_with(|| predict(&est, ahead)),
            stopped,
            events,
        )
    };
    let mut predicted = || *predicted.get_or_insert_with(|| predict(&est, ahead));
    let out = match demand {
        Demand::Off => {
            c.integral_v = 0.0;
            Outputs {
                enabled: false,
                voltage_v: 0.0,
            }
        }
        Demand::ShortBrake => Outputs {
            enabled: true,
            voltage_v: 0.0,
        },
        Demand::Open(v) => Outputs {
            enabled: true,
            voltage_v: v,
        },
        Demand::FullInversion => Outputs {
            enabled: true,
            voltage_v: no_reverse(-ctx.config.max_voltage_v, predicted()),
        },
        Demand::Track(r) => {
            let (w, i) = (est.speed_rad_s, inputs.current_a);
            let gr = c.reference_term.get(ctx.config.g, r);
            let wanted = law_with_reference_term(&ctx.config, c.integral_v, w, i, gr);
            let saturated = saturate(wanted, ctx.config.max_voltage_v);
            // The no-reverse rule looks at the prediction only for a negative voltage.
            let u = if lt(saturated, 0.0) {
                no_reverse(saturated, predicted())
            } else {
                saturated
            };
            if lt(0.0, ctx.integral_per_tick.abs()) {
                let step = mul(ctx.integral_per_tick, sub(r, w));
                let limit = ctx.limits.supply_current_a;
                c.integral_v = integrate(c.integral_v, step, wanted, u, i, limit);
            }
            Outputs {
                enabled: true,
                voltage_v: u,
            }
        }
    };
    c.applied_v = out.voltage_v;
    out
}

#[cfg(test)]
mod tests {
    extern crate std;

    use super::*;
    use crate::DeviceParams;
    use hopbench_protocol::SpinUp;

    /// The tick's in-place step and the pure one give the same state, outputs and
    /// events, tick after tick, through a spin-up, a stop and a fault.
    #[test]
    fn the_in_place_step_is_the_pure_step() {
        let p = DeviceParams::mkr1000_default();
        let ts = p.sample_time_s();
        let mut pure = Core::new(p.counts_per_rev, ts, Watchdog::new(50, p.sample_time_us));
        let config = Config {
            ki: 2.0,
            ..p.default_config
        };
        let ctx = StepContext::new(
            config,
            p.limits,
            ts,
            SafetyLimits::new(&p.limits, p.counts_per_rev, ts, 0.77),
        );
        let spin = SpinUp {
            target_rad_s: 200.0,
            ramp_rad_s2: 2000.0,
            settle_tolerance_rad_s: 2.0,
            hold_ms: 10,
        };
        pure.profile
            .start_spin_up(&spin, 0.0, ts, &mut Events::new());
        let mut in_place = pure.clone();
        let mut count = 0i32;
        let mut events_seen = 0;
        for k in 0..400 {
            count = count.wrapping_add((k / 8).min(20));
            let current_a = if k == 390 { f32::NAN } else { 0.3 };
            let inputs = Inputs { count, current_a };
            let (next, out, events) = control(&pure, &inputs, &ctx);
            let (out2, events2) = control_in_place(&mut in_place, &inputs, &ctx);
            // Compared as printed: a NaN current's fault carries a NaN, unequal to itself.
            assert_eq!(
                std::format!("{:?}", (&next, out, &events)),
                std::format!("{:?}", (&in_place, out2, &events2)),
                "tick {k}"
            );
            events_seen += events.len();
            pure = next;
        }
        assert!(
            events_seen >= 3,
            "a spin-up, a stop and a fault: {events_seen} events"
        );
    }

    /// The kept `g r` is the product of the gain and reference of the tick, when
    /// either changes as when both stay.
    #[test]
    fn the_reference_term_is_the_product_of_the_tick() {
        let mut term = ReferenceTerm::default();
        for (g, r) in [
            (0.0, 0.0),
            (0.5, 3.0),
            (0.5, 3.0),
            (0.25, 3.0),
            (0.25, -7.5),
            (0.0, -7.5),
        ] {
            assert_eq!(term.get(g, r).to_bits(), (g * r).to_bits(), "{g} * {r}");
        }
    }

    /// At rest in counts is at rest by the window mean against 1.5 resolutions.
    #[test]
    fn stopped_in_counts_is_the_mean_against_the_rest_threshold() {
        let p = DeviceParams::mkr1000_default();
        for cpr in [256, 1024, 4096, 100_000] {
            let mut core = Core::new(cpr, p.sample_time_s(), Watchdog::new(50, p.sample_time_us));
            for d in -6..=6 {
                core.estimate.window_counts = d;
                let mean = core.mean_rad_s();
                let want = mean.abs() <= core.estimator.at_rest_rad_s();
                assert_eq!(
                    core.stopped(),
                    want,
                    "{d} counts at {cpr} counts a revolution"
                );
            }
        }
    }
}
