//! The profile state machine: Idle -> SpinUp -> Hold -> Brake -> Idle, with Stopping
//! (controlled stop) and Fault (outputs off, latched) reachable from every phase.
//! Every transition pushes an [`EventKind::PhaseChange`].
//!
//! - SpinUp ramps the reference from the present speed to the target at the commanded
//!   rate, then enters Hold.
//! - Hold keeps the reference at the target and reports [`EventKind::Settled`] once the
//!   speed has stayed within the tolerance for the hold time.
//! - Brake either ramps the reference from the held speed omega_f to 0 over dt
//!   (`Ramp`), or applies full inversion (`MaxEffort`; from below
//!   [`MAX_EFFORT_MIN_SPEED_RAD_S`], short braking).
//! - Stopping ramps the reference from the present speed to 0 at the spin-up rate.
//! - OpenLoop applies a fixed voltage (an [`OpenLoop`] pulse) for its duration, then
//!   returns to Idle by itself; a Stop or the watchdog ends it early.
//!
//! Braking never drives the flywheel past zero: once the speed, extrapolated over the
//! estimator delay with the measured deceleration, reaches zero, the demand becomes
//! [`Demand::ShortBrake`] (0 V with the bridge enabled: the shorted winding brakes
//! without reversing) until the flywheel is stopped; then the phase returns to Idle.

use hopbench_protocol::{
    Brake, EventKind, NackReason, OpenLoop, Phase, SpinUp, OPEN_LOOP_MAX_MS, OPEN_LOOP_MAX_V,
};

use crate::soft_f32::{add, le, lt, mul, sub};

/// Most events one tick or one command can produce.
pub const EVENTS_MAX: usize = 8;
/// Events produced by one tick or command, in order.
pub type Events = heapless::Vec<EventKind, EVENTS_MAX>;

/// A spin-up target must stay below this fraction of the overspeed trip threshold.
pub const TARGET_TRIP_MARGIN: f32 = 0.95;

/// A maximum-effort brake that starts below this speed short-brakes (0 V, winding
/// shorted) instead of inverting, rad/s. Full inversion decelerates the paper's motor
/// at about 3000 rad/s^2 (24 V over 11.36 ohm, K = 47.96e-3 V s/rad, J = 3.42e-5
/// kg m^2): from below about 40 rad/s it stops the flywheel before the windowed speed
/// estimate shows the deceleration, and the inversion would turn it backwards. From
/// above, the estimate sees the deceleration in time to release the inversion.
pub const MAX_EFFORT_MIN_SPEED_RAD_S: f32 = 50.0;

/// What the profile asks of the motor this tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Demand {
    /// Bridge disabled.
    Off,
    /// State feedback towards this reference, rad/s.
    Track(f32),
    /// Full voltage inversion (−max voltage).
    FullInversion,
    /// 0 V with the bridge enabled: dynamic braking to rest.
    ShortBrake,
    /// This voltage, open loop (an [`OpenLoop`] pulse), V.
    Open(f32),
}

/// The state machine's variables; see the module docs.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Profile {
    phase: Phase,
    reference: f32,
    target: f32,
    ramp_per_tick: f32,
    tolerance: f32,
    hold_ticks: u32,
    settled_ticks: u32,
    settled: bool,
    down_per_tick: f32,
    max_effort: bool,
    ending: bool,
    /// A brake that has not run a tick yet.
    brake_starting: bool,
    /// Voltage of the open-loop pulse, V.
    open_v: f32,
    /// Ticks of the open-loop pulse left.
    open_ticks: u32,
}

fn finite_positive(x: f32) -> bool {
    // In integer compares (each float comparison is a call on the M0): positive and
    // below infinity, which also excludes NaN.
    lt(0.0, x) && lt(x, f32::INFINITY)
}

/// Checks a spin-up request: `BadParameter` for a non-finite or non-positive target,
/// ramp or tolerance; `OutOfLimits` for a target above the device's maximum speed or
/// not below [`TARGET_TRIP_MARGIN`] of the overspeed threshold.
pub fn validate_spin_up(s: &SpinUp, max_speed: f32, trip_speed: f32) -> Result<(), NackReason> {
    if !finite_positive(s.target_rad_s)
        || !finite_positive(s.ramp_rad_s2)
        || !finite_positive(s.settle_tolerance_rad_s)
    {
        return Err(NackReason::BadParameter);
    }
    if lt(max_speed, s.target_rad_s) || le(mul(TARGET_TRIP_MARGIN, trip_speed), s.target_rad_s) {
        return Err(NackReason::OutOfLimits);
    }
    Ok(())
}

/// Checks a brake request: a ramp must last at least one microsecond.
pub fn validate_brake(b: &Brake) -> Result<(), NackReason> {
    match b {
        Brake::Ramp { duration_us: 0 } => Err(NackReason::BadParameter),
        _ => Ok(()),
    }
}

/// Checks an open-loop pulse: `BadParameter` for a non-finite or non-positive
/// voltage or a zero duration; `OutOfLimits` for a voltage above [`OPEN_LOOP_MAX_V`]
/// or `max_voltage_v` (the configured maximum) or a duration above
/// [`OPEN_LOOP_MAX_MS`].
pub fn validate_open_loop(o: &OpenLoop, max_voltage_v: f32) -> Result<(), NackReason> {
    if !finite_positive(o.voltage_v) || o.duration_ms == 0 {
        return Err(NackReason::BadParameter);
    }
    if o.voltage_v > OPEN_LOOP_MAX_V
        || o.voltage_v > max_voltage_v
        || o.duration_ms > OPEN_LOOP_MAX_MS
    {
        return Err(NackReason::OutOfLimits);
    }
    Ok(())
}

impl Profile {
    /// The current phase.
    pub fn phase(&self) -> Phase {
        self.phase
    }

    /// The speed reference, rad/s (0 when not tracking).
    pub fn reference(&self) -> f32 {
        match self.phase {
            Phase::Idle | Phase::Fault | Phase::OpenLoop => 0.0,
            _ => self.reference,
        }
    }

    /// Whether Hold has reported Settled.
    pub fn settled(&self) -> bool {
        self.settled
    }

    fn go(&mut self, to: Phase, events: &mut Events) {
        if self.phase != to {
            let _ = events.push(EventKind::PhaseChange {
                from: self.phase,
                to,
            });
            self.phase = to;
        }
        self.ending = false;
    }

    /// Idle -> SpinUp (the caller checked phase and parameters).
    pub fn start_spin_up(&mut self, s: &SpinUp, speed: f32, ts_s: f32, events: &mut Events) {
        self.target = s.target_rad_s;
        // `speed.clamp(0.0, target)` (the target is positive: validated) in integer
        // compares; a NaN speed stays NaN, as with clamp.
        self.reference = if lt(speed, 0.0) {
            0.0
        } else if lt(s.target_rad_s, speed) {
            s.target_rad_s
        } else {
            speed
        };
        self.ramp_per_tick = mul(s.ramp_rad_s2, ts_s);
        self.tolerance = s.settle_tolerance_rad_s;
        let ticks = libm::ceilf(s.hold_ms as f32 * 1e-3 / ts_s);
        self.hold_ticks = ticks.clamp(0.0, u32::MAX as f32) as u32;
        self.settled_ticks = 0;
        self.settled = false;
        self.max_effort = false;
        self.go(Phase::SpinUp, events);
    }

    /// Hold -> Brake (the caller checked phase and parameters).
    pub fn start_brake(&mut self, b: &Brake, sample_time_us: u32, events: &mut Events) {
        self.reference = self.target;
        match *b {
            Brake::Ramp { duration_us } => {
                let ticks = duration_us.div_ceil(sample_time_us.max(1)).max(1);
                self.down_per_tick = self.target / ticks as f32;
                self.max_effort = false;
            }
            Brake::MaxEffort => self.max_effort = true,
        }
        self.go(Phase::Brake, events);
        self.brake_starting = true;
    }

    /// Any moving phase -> Stopping: the reference ramps from the present speed to 0.
    pub fn stop(&mut self, speed: f32, events: &mut Events) {
        self.reference = self.reference.min(speed.max(0.0));
        self.down_per_tick = self.ramp_per_tick;
        self.max_effort = false;
        self.go(Phase::Stopping, events);
    }

    /// Idle -> OpenLoop for `o.duration_ms` (the caller checked phase and
    /// parameters).
    pub fn start_open_loop(&mut self, o: &OpenLoop, sample_time_us: u32, events: &mut Events) {
        self.open_v = o.voltage_v;
        self.open_ticks = o
            .duration_ms
            .saturating_mul(1000)
            .div_ceil(sample_time_us.max(1))
            .max(1);
        self.reference = 0.0;
        self.go(Phase::OpenLoop, events);
    }

    /// OpenLoop -> Idle before the pulse's end (a Stop, the watchdog).
    pub fn end_open_loop(&mut self, events: &mut Events) {
        if self.phase == Phase::OpenLoop {
            self.open_ticks = 0;
            self.go(Phase::Idle, events);
        }
    }

    /// Any phase -> Fault.
    pub fn fault(&mut self, events: &mut Events) {
        self.go(Phase::Fault, events);
    }

    /// Fault -> Idle (the caller cleared the latched faults).
    pub fn clear_fault(&mut self, events: &mut Events) {
        self.go(Phase::Idle, events);
    }

    /// Advances one tick. `speed` is the speed Hold's settle check judges (the
    /// control step gives the estimator's window mean, whose quantization is one
    /// resolution), `predicted` is the speed extrapolated over the estimator delay,
    /// `stopped` says the flywheel is at rest.
    pub fn advance(
        &mut self,
        speed: f32,
        predicted: f32,
        stopped: bool,
        events: &mut Events,
    ) -> Demand {
        self.advance_with(|| speed, || predicted, stopped, events)
    }

    /// [`Self::advance`] with the two speeds computed only by the phases that use
    /// them (`speed` by Hold, `predicted` by the brakes), each at most once: the
    /// control step's estimate gives them on demand, so a tick that does not need
    /// one skips its arithmetic.
    pub fn advance_with(
        &mut self,
        speed: impl FnOnce() -> f32,
        predicted: impl FnOnce() -> f32,
        stopped: bool,
        events: &mut Events,
    ) -> Demand {
        match self.phase {
            Phase::Idle | Phase::Fault => Demand::Off,
            Phase::OpenLoop => match self.open_ticks.checked_sub(1) {
                Some(left) => {
                    self.open_ticks = left;
                    Demand::Open(self.open_v)
                }
                None => {
                    self.go(Phase::Idle, events);
                    Demand::Off
                }
            },
            Phase::SpinUp => {
                let up = add(self.reference, self.ramp_per_tick);
                self.reference = if lt(self.target, up) { self.target } else { up };
                if le(self.target, self.reference) {
                    self.go(Phase::Hold, events);
                }
                Demand::Track(self.reference)
            }
            Phase::Hold => {
                let speed = speed();
                self.reference = self.target;
                if le(sub(speed, self.target).abs(), self.tolerance) {
                    self.settled_ticks = self.settled_ticks.saturating_add(1);
                } else {
                    self.settled_ticks = 0;
                }
                if !self.settled && self.settled_ticks > self.hold_ticks {
                    self.settled = true;
                    let _ = events.push(EventKind::Settled { speed_rad_s: speed });
                }
                Demand::Track(self.reference)
            }
            Phase::Brake | Phase::Stopping => {
                let predicted = predicted();
                if !self.max_effort {
                    let down = sub(self.reference, self.down_per_tick);
                    self.reference = if lt(down, 0.0) { 0.0 } else { down };
                }
                let too_slow_to_invert = self.phase == Phase::Brake
                    && self.brake_starting
                    && self.max_effort
                    && lt(predicted, MAX_EFFORT_MIN_SPEED_RAD_S);
                self.brake_starting = false;
                if le(predicted, 0.0) || too_slow_to_invert {
                    self.ending = true;
                }
                let at_zero = self.ending || self.max_effort || le(self.reference, 0.0);
                if at_zero && stopped {
                    self.reference = 0.0;
                    self.go(Phase::Idle, events);
                    Demand::Off
                } else if self.ending {
                    Demand::ShortBrake
                } else if self.max_effort {
                    Demand::FullInversion
                } else {
                    Demand::Track(self.reference)
                }
            }
        }
    }
}
