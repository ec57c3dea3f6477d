//! Safety trips at their edges. Through the firmware's own tick, with scripted
//! sensors: every check one tick (or one step of its value) short of its threshold,
//! then at it, in SpinUp, Hold, both kinds of Brake and Stopping; the trip latches
//! Fault and turns the outputs off on the tick it happens. Then the checks on their
//! own, and the simulated motor for the realistic cases (locked rotor, overload,
//! latching).
//!
//! The windows are the safety module's documented ones, in ticks of the default
//! 0.5 ms period: they are written out here, not read from the firmware, so that a
//! window changed there fails here.
mod common;

use common::*;
use hopbench_protocol::{Config, DeviceMessage, EventKind, FaultCode, HostMessage, Phase};

/// 0.25 s above the supply rating, in ticks of 0.5 ms.
const SUPPLY_TICKS: usize = 500;
/// 0.2 s of at least half the supply voltage without motion, in ticks of 0.5 ms.
const STALL_TICKS: usize = 400;
/// Half the paper's 24 V supply: the smallest voltage the stall check counts.
const STALL_VOLTS: f32 = 12.0;

/// The next f32 away from zero (`f32::next_up` is newer than the workspace's MSRV).
fn above(x: f32) -> f32 {
    f32::from_bits(x.to_bits() + 1)
}

/// The next f32 towards zero.
fn below(x: f32) -> f32 {
    f32::from_bits(x.to_bits() - 1)
}

fn assert_running(rig: &Rig, m: Moving, when: &str) {
    assert_eq!(
        (rig.fw.phase(), rig.fw.latched_faults()),
        (m.phase(), 0),
        "{m:?}, {when}: {:?}",
        rig.faults()
    );
    assert!(rig.bridge.enabled, "{m:?}, {when}: bridge off");
}

/// Tripped on the tick just run: Fault entered from `m`'s phase, `code` alone
/// latched and reported once, outputs already off. Returns the reported value.
fn assert_tripped_now(rig: &Rig, m: Moving, code: FaultCode) -> f32 {
    let faults = rig.faults();
    assert_eq!(rig.fw.phase(), Phase::Fault, "{m:?}: {faults:?}");
    assert_eq!(rig.fw.latched_faults(), code.bit(), "{m:?}: {faults:?}");
    assert_eq!(faults.len(), 1, "{m:?}: {faults:?}");
    assert_eq!(faults[0].0, code, "{m:?}");
    let last_change = rig.events().into_iter().rev().find_map(|k| match k {
        EventKind::PhaseChange { from, to } => Some((from, to)),
        _ => None,
    });
    assert_eq!(last_change, Some((m.phase(), Phase::Fault)), "{m:?}");
    assert_eq!(
        rig.bridge,
        Bridge {
            enabled: false,
            volts: 0.0
        },
        "{m:?}: outputs off on the tick of the trip"
    );
    faults[0].1
}

/// Encoder counts per tick of the wheel in [`turning`].
const TURNING_STEP: i64 = 8;

/// A rig in `m` with the wheel turning at eight counts per tick (98 rad/s: moving,
/// so no stall, and fast enough for a maximum-effort brake to invert) and its
/// estimate settled.
fn turning(m: Moving) -> (Rig, Config) {
    let mut rig = Rig::new();
    let config = rig.quiet_config();
    rig.counts_per_window = TURNING_STEP * 16;
    rig.ticks(40);
    rig.enter(m, config);
    rig.ticks(40);
    assert_running(&rig, m, "entered");
    (rig, config)
}

#[test]
fn overspeed_trips_on_the_first_tick_above_the_threshold_in_every_phase() {
    for m in DRIVEN {
        let mut rig = Rig::new();
        // A threshold on an exact multiple of the estimator's resolution.
        let n = 320;
        let threshold = rig.speed_of(n);
        let config = Config {
            max_speed_rad_s: threshold,
            ..rig.quiet_config()
        };
        rig.counts_per_window = TURNING_STEP * 16;
        rig.ticks(40);
        rig.enter(m, config);
        // The wheel runs up to one count per window below the threshold and stays.
        rig.spin_wheel_to(n - 1, 8);
        for _ in 0..1000 {
            rig.tick();
            assert_running(&rig, m, "one count below");
        }
        assert_eq!(rig.fw.speed_rad_s(), rig.speed_of(n - 1), "{m:?}");
        // One count more in the window: above the threshold on this very tick.
        rig.jump(1);
        rig.tick();
        let v = assert_tripped_now(&rig, m, FaultCode::Overspeed);
        assert!(
            v > threshold && v <= threshold + rig.speed_of(1),
            "{m:?}: {v}"
        );
    }
}

#[test]
fn overcurrent_trips_just_above_the_threshold_in_every_phase_and_direction() {
    for m in DRIVEN {
        for sign in [1.0f32, -1.0] {
            let (mut rig, config) = turning(m);
            let max = config.max_current_a;
            // At the threshold (shorter than the supply window, which it also feeds).
            rig.current = sign * max;
            for _ in 0..100 {
                rig.tick();
                assert_running(&rig, m, "at the threshold");
            }
            rig.current = sign * above(max);
            rig.tick();
            let v = assert_tripped_now(&rig, m, FaultCode::Overcurrent);
            assert_eq!(v, rig.current, "{m:?}");
        }
    }
}

/// The largest plausible encoder step: four times the device's maximum speed over
/// one period, in whole counts (safety module docs), computed here in f64.
fn largest_step(rig: &Rig) -> i64 {
    let p = rig.fw.params();
    let counts = 4.0 * p.limits.max_speed_rad_s as f64 * p.counts_per_rev as f64
        / (2.0 * std::f64::consts::PI)
        * (p.sample_time_us as f64 * 1e-6);
    let frac = counts - counts.floor();
    assert!(
        (0.01..0.99).contains(&frac),
        "{counts}: too close to a whole count to test in f32"
    );
    counts.floor() as i64
}

#[test]
fn encoder_jumps_trip_the_sensor_check_one_count_past_the_largest_step() {
    for m in DRIVEN {
        let (mut rig, _) = turning(m);
        let largest = largest_step(&rig);
        assert_eq!(largest, 163, "1024 counts per turn, 500 rad/s, 0.5 ms");
        // The wheel's own counts per tick plus the jump make the step.
        for step in [largest, -largest] {
            rig.jump(step - TURNING_STEP);
            rig.tick();
            assert_running(&rig, m, &format!("step of {step} counts"));
            rig.ticks(40);
            assert_running(&rig, m, &format!("after a step of {step} counts"));
        }
        for step in [largest + 1, -(largest + 1)] {
            let (mut rig, _) = turning(m);
            rig.jump(step - TURNING_STEP);
            rig.tick();
            let v = assert_tripped_now(&rig, m, FaultCode::Sensor);
            assert_eq!(v, step as f32, "{m:?}");
        }
    }
}

#[test]
fn unreadable_currents_trip_the_sensor_check_in_every_phase() {
    for m in DRIVEN {
        for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
            let (mut rig, _) = turning(m);
            rig.current = bad;
            rig.tick();
            let v = assert_tripped_now(&rig, m, FaultCode::Sensor);
            assert_eq!(v.to_bits(), bad.to_bits(), "{m:?}");
        }
    }
}

/// One tick drawing `magnitude` from the supply: the current has the sign of the
/// voltage applied during the period (the one the firmware set on its last tick).
fn draw(rig: &mut Rig, magnitude: f32) {
    assert_ne!(rig.bridge.volts, 0.0, "no voltage, no supply current");
    rig.current = magnitude.copysign(rig.bridge.volts);
    rig.tick();
}

#[test]
fn supply_trips_after_exactly_its_window_in_every_phase() {
    for m in DRIVEN {
        let (mut rig, _) = turning(m);
        let over = above(rig.fw.params().limits.supply_current_a);
        for _ in 1..SUPPLY_TICKS {
            draw(&mut rig, over);
            assert_running(&rig, m, "inside the supply window");
        }
        draw(&mut rig, over);
        let v = assert_tripped_now(&rig, m, FaultCode::Supply);
        assert_eq!(v, rig.current, "{m:?}");
        assert!(v.abs() > 2.0, "{m:?}: {v}");
    }
}

#[test]
fn the_supply_window_restarts_after_a_dip_or_a_regenerating_tick() {
    for m in DRIVEN {
        let (mut rig, _) = turning(m);
        let rating = rig.fw.params().limits.supply_current_a;
        let over = above(rating);
        for _ in 1..SUPPLY_TICKS {
            draw(&mut rig, over);
        }
        // At the rating exactly: not over it, the count starts again.
        draw(&mut rig, rating);
        assert_running(&rig, m, "dip to the rating");
        for _ in 1..SUPPLY_TICKS {
            draw(&mut rig, over);
            assert_running(&rig, m, "a window after the dip");
        }
        // Current against the voltage (power flowing back, as at the start of a
        // braking inversion): not drawn from the supply.
        rig.current = -over.copysign(rig.bridge.volts);
        rig.tick();
        assert_running(&rig, m, "regenerating");
        for _ in 1..SUPPLY_TICKS {
            draw(&mut rig, over);
            assert_running(&rig, m, "a window after regenerating");
        }
        draw(&mut rig, over);
        assert_tripped_now(&rig, m, FaultCode::Supply);
    }
}

/// A rig in `m` with the wheel at 98 rad/s and 1.5 A measured (under the supply
/// rating; the state feedback asks for about 16 V, the maximum-effort brake applies
/// the full supply anyway).
fn loaded(m: Moving) -> Rig {
    let (mut rig, _) = turning(m);
    rig.current = 1.5;
    rig
}

/// Counts, tick by tick, what the stall check is documented to count: periods
/// under at least half the supply with the speed estimate below 2 rad/s.
#[derive(Default)]
struct StallClock {
    run: usize,
}

impl StallClock {
    fn tick(&mut self, rig: &mut Rig) {
        let large = rig.bridge.volts.abs() >= STALL_VOLTS;
        rig.tick();
        if large && rig.fw.speed_rad_s().abs() < 2.0 {
            self.run += 1;
        } else {
            self.run = 0;
        }
    }
}

/// Slows the wheel to `counts` per window as [`Rig::spin_wheel_to`] would (gently
/// enough for no brake to let go), then holds it there for `hold` ticks, counting
/// with `clock` and asserting `m` holds until the clock reaches the stall window.
/// Returns whether the stall tripped, on the tick the clock reached the window.
fn slow_down(rig: &mut Rig, m: Moving, counts: i64, hold: usize, clock: &mut StallClock) -> bool {
    let w = hopbench_firmware::estimator::WINDOW;
    let mut schedule = Vec::new();
    let mut speed = rig.counts_per_window;
    while speed != counts {
        let rest = counts - speed;
        let d = (rest / 2).clamp(-4, 4);
        speed += if d == 0 { rest.signum() } else { d };
        schedule.extend(std::iter::repeat_n(speed, w));
    }
    schedule.extend(std::iter::repeat_n(counts, hold));
    for speed in schedule {
        rig.counts_per_window = speed;
        clock.tick(rig);
        if clock.run >= STALL_TICKS {
            let v = assert_tripped_now(rig, m, FaultCode::Stall);
            assert!(v.abs() >= STALL_VOLTS, "{m:?}: {v}");
            return true;
        }
        assert_running(rig, m, &format!("{} ticks of stall", clock.run));
    }
    false
}

#[test]
fn stall_trips_after_exactly_its_window_of_large_voltage_in_every_phase() {
    for m in DRIVEN {
        let mut rig = loaded(m);
        let mut clock = StallClock::default();
        // Down to two counts per window (1.5 rad/s: under the 2 rad/s the stall
        // check calls motion, over what the profile calls stopped).
        assert!(rig.speed_of(2) < 2.0 && rig.speed_of(2) > 1.5 * rig.speed_of(1));
        assert!(
            slow_down(&mut rig, m, 2, 2 * STALL_TICKS, &mut clock),
            "{m:?}: no stall"
        );
    }
}

#[test]
fn a_wheel_turning_at_2_rad_s_is_not_stalled_in_any_phase() {
    for m in DRIVEN {
        // Three counts per window: 2.3 rad/s.
        let mut rig = loaded(m);
        assert!(rig.speed_of(3) >= 2.0);
        let mut clock = StallClock::default();
        assert!(!slow_down(&mut rig, m, 3, 2 * STALL_TICKS, &mut clock));
        assert_eq!(clock.run, 0, "{m:?}");
        assert!(rig.bridge.volts.abs() >= STALL_VOLTS, "{m:?}");
    }
}

#[test]
fn a_moment_of_motion_restarts_the_stall_window() {
    for m in DRIVEN {
        let mut rig = loaded(m);
        let mut clock = StallClock::default();
        // Stalled to one tick before the trip.
        let mut k = 0;
        while clock.run < STALL_TICKS - 1 {
            assert!(!slow_down(&mut rig, m, 2, 1, &mut clock), "{m:?}");
            k += 1;
            assert!(k < 4000, "{m:?}: no stall building up");
        }
        // The wheel jumps a count: the estimate rises over 2 rad/s for one window
        // and the count starts again.
        rig.jump(1);
        clock.tick(&mut rig);
        assert_eq!(clock.run, 0, "{m:?}");
        assert_running(&rig, m, "after the jump");
        assert!(
            slow_down(&mut rig, m, 2, 2 * STALL_TICKS, &mut clock),
            "{m:?}"
        );
    }
}

/// The bench's checks on their own, at the edges of their values and windows.
mod rules {
    use super::{above, below, STALL_TICKS, SUPPLY_TICKS};
    use hopbench_firmware::estimator::SpeedEstimator;
    use hopbench_firmware::safety::{SafetyInputs, SafetyLimits, SafetyMonitor};
    use hopbench_firmware::DeviceParams;
    use hopbench_protocol::{Config, FaultCode, Limits};

    struct Checks {
        config: Config,
        limits: Limits,
        fixed: SafetyLimits,
        monitor: SafetyMonitor,
    }

    impl Checks {
        fn new() -> Self {
            let p = DeviceParams::mkr1000_default();
            Self::with(&p, p.sample_time_s())
        }

        fn with(p: &DeviceParams, ts_s: f32) -> Self {
            let resolution = SpeedEstimator::new(p.counts_per_rev, ts_s).resolution_rad_s();
            Self {
                config: p.default_config,
                limits: p.limits,
                fixed: SafetyLimits::new(&p.limits, p.counts_per_rev, ts_s, resolution),
                monitor: SafetyMonitor::default(),
            }
        }

        fn check(&mut self, input: SafetyInputs) -> Option<(FaultCode, f32)> {
            self.monitor
                .check(&input, &self.config, &self.limits, &self.fixed)
        }

        /// Runs `input` `n` times; the first trip, with its tick (1-based).
        fn run(&mut self, input: SafetyInputs, n: usize) -> Option<(usize, FaultCode)> {
            (1..=n).find_map(|k| self.check(input).map(|(code, _)| (k, code)))
        }
    }

    /// A flywheel at 100 rad/s with nothing applied.
    fn calm() -> SafetyInputs {
        SafetyInputs {
            speed_rad_s: 100.0,
            current_a: 0.0,
            step_counts: 13,
            applied_v: 0.0,
        }
    }

    #[test]
    fn value_thresholds_trip_strictly_above_in_both_directions() {
        let mut c = Checks::new();
        let (speed, current) = (c.config.max_speed_rad_s, c.config.max_current_a);
        for sign in [1.0f32, -1.0] {
            let at = |s: f32| SafetyInputs {
                speed_rad_s: s,
                ..calm()
            };
            assert_eq!(c.check(at(sign * speed)), None);
            let v = sign * above(speed);
            assert_eq!(c.check(at(v)), Some((FaultCode::Overspeed, v)));
            let at = |i: f32| SafetyInputs {
                current_a: i,
                ..calm()
            };
            assert_eq!(c.check(at(sign * current)), None);
            let v = sign * above(current);
            assert_eq!(c.check(at(v)), Some((FaultCode::Overcurrent, v)));
        }
    }

    #[test]
    fn encoder_steps_trip_past_four_times_the_maximum_speed_with_an_8_count_floor() {
        let mut c = Checks::new();
        let step = |n: i32| SafetyInputs {
            step_counts: n,
            ..calm()
        };
        for n in [163, -163, 0] {
            assert_eq!(c.check(step(n)), None, "{n}");
        }
        for n in [164, -164, i32::MAX, i32::MIN] {
            assert_eq!(c.check(step(n)), Some((FaultCode::Sensor, n as f32)), "{n}");
        }
        // A slow device: four times its speed is under one count per tick.
        let mut p = DeviceParams::mkr1000_default();
        p.limits.max_speed_rad_s = 1.0;
        let mut slow = Checks::with(&p, p.sample_time_s());
        assert_eq!(slow.check(step(-8)), None);
        assert_eq!(slow.check(step(9)), Some((FaultCode::Sensor, 9.0)));
        for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
            let r = c.check(SafetyInputs {
                current_a: bad,
                ..calm()
            });
            assert!(matches!(r, Some((FaultCode::Sensor, v)) if v.to_bits() == bad.to_bits()));
        }
    }

    #[test]
    fn the_first_failing_check_in_the_documented_order_is_reported() {
        let mut c = Checks::new();
        let everything = SafetyInputs {
            speed_rad_s: 1e4,
            current_a: f32::NAN,
            step_counts: 1000,
            applied_v: 24.0,
        };
        assert_eq!(c.check(everything).map(|r| r.0), Some(FaultCode::Sensor));
        let r = c.check(SafetyInputs {
            current_a: 100.0,
            step_counts: 0,
            ..everything
        });
        assert_eq!(r, Some((FaultCode::Overspeed, 1e4)));
        let r = c.check(SafetyInputs {
            speed_rad_s: 0.0,
            current_a: 100.0,
            step_counts: 0,
            ..everything
        });
        assert_eq!(r, Some((FaultCode::Overcurrent, 100.0)));
    }

    fn drawing(c: &Checks) -> SafetyInputs {
        SafetyInputs {
            current_a: above(c.limits.supply_current_a),
            applied_v: 24.0,
            ..calm()
        }
    }

    #[test]
    fn supply_window_is_a_quarter_second_rounded_up_to_whole_ticks() {
        let mut c = Checks::new();
        let over = drawing(&c);
        assert_eq!(c.run(over, SUPPLY_TICKS - 1), None);
        let r = c.check(over);
        assert_eq!(r, Some((FaultCode::Supply, over.current_a)));
        // Drawn the other way (negative voltage and current) counts the same.
        let mut c = Checks::new();
        let negative = SafetyInputs {
            current_a: -over.current_a,
            applied_v: -24.0,
            ..over
        };
        assert_eq!(
            c.run(negative, SUPPLY_TICKS),
            Some((SUPPLY_TICKS, FaultCode::Supply))
        );
        // A 0.3 ms period: 833.3 ticks, so 834.
        let p = DeviceParams::mkr1000_default();
        let mut c = Checks::with(&p, 0.0003);
        assert_eq!(c.run(over, 834), Some((834, FaultCode::Supply)));
    }

    #[test]
    fn supply_window_restarts_whenever_the_supply_is_not_over_its_rating() {
        let c0 = Checks::new();
        let over = drawing(&c0);
        let rating = c0.limits.supply_current_a;
        let breaks = [
            (
                "at the rating",
                SafetyInputs {
                    current_a: rating,
                    ..over
                },
            ),
            (
                "regenerating",
                SafetyInputs {
                    applied_v: -24.0,
                    ..over
                },
            ),
            (
                "no voltage",
                SafetyInputs {
                    applied_v: 0.0,
                    ..over
                },
            ),
            (
                "no current",
                SafetyInputs {
                    current_a: 0.0,
                    ..over
                },
            ),
        ];
        for (what, pause) in breaks {
            let mut c = Checks::new();
            assert_eq!(c.run(over, SUPPLY_TICKS - 1), None, "{what}");
            assert_eq!(c.check(pause), None, "{what}");
            assert_eq!(c.run(over, SUPPLY_TICKS - 1), None, "{what}");
            assert_eq!(
                c.check(over).map(|r| r.0),
                Some(FaultCode::Supply),
                "{what}"
            );
        }
        // reset() forgets a window in progress.
        let mut c = Checks::new();
        assert_eq!(c.run(over, SUPPLY_TICKS - 1), None);
        c.monitor.reset();
        assert_eq!(c.run(over, SUPPLY_TICKS - 1), None);
        assert_eq!(c.check(over).map(|r| r.0), Some(FaultCode::Supply));
    }

    fn stalled() -> SafetyInputs {
        SafetyInputs {
            speed_rad_s: below(2.0),
            current_a: 1.0,
            step_counts: 0,
            applied_v: 12.0,
        }
    }

    #[test]
    fn stall_window_is_a_fifth_of_a_second_at_half_the_supply_both_ways() {
        for v in [12.0f32, -12.0, 24.0] {
            for speed in [below(2.0), 0.0, -below(2.0)] {
                let mut c = Checks::new();
                let input = SafetyInputs {
                    applied_v: v,
                    speed_rad_s: speed,
                    current_a: 1.0f32.copysign(v),
                    ..stalled()
                };
                assert_eq!(c.run(input, STALL_TICKS - 1), None, "{v} V, {speed} rad/s");
                assert_eq!(c.check(input), Some((FaultCode::Stall, v)), "{v} V");
            }
        }
    }

    #[test]
    fn stall_needs_half_the_supply_and_less_than_2_rad_s() {
        let not_stalled = [
            (
                "2 rad/s",
                SafetyInputs {
                    speed_rad_s: 2.0,
                    ..stalled()
                },
            ),
            (
                "-2 rad/s",
                SafetyInputs {
                    speed_rad_s: -2.0,
                    ..stalled()
                },
            ),
            (
                "under 12 V",
                SafetyInputs {
                    applied_v: below(12.0),
                    ..stalled()
                },
            ),
            (
                "under -12 V",
                SafetyInputs {
                    applied_v: -below(12.0),
                    ..stalled()
                },
            ),
        ];
        for (what, input) in not_stalled {
            let mut c = Checks::new();
            assert_eq!(c.run(input, 4 * STALL_TICKS), None, "{what}");
            // And one such tick restarts a window in progress.
            assert_eq!(c.run(stalled(), STALL_TICKS - 1), None, "{what}");
            assert_eq!(c.check(input), None, "{what}");
            assert_eq!(c.run(stalled(), STALL_TICKS - 1), None, "{what}");
            assert_eq!(
                c.check(stalled()).map(|r| r.0),
                Some(FaultCode::Stall),
                "{what}"
            );
        }
    }

    #[test]
    fn a_coarse_estimator_moves_the_stall_speed_to_two_resolutions() {
        // 256 counts per turn: 3.07 rad/s per count over the window.
        let mut p = DeviceParams::mkr1000_default();
        p.counts_per_rev = 256;
        let ts = p.sample_time_s();
        let two = 2.0 * SpeedEstimator::new(256, ts).resolution_rad_s();
        assert!(two > 6.0);
        let mut c = Checks::with(&p, ts);
        let slow = SafetyInputs {
            speed_rad_s: below(two),
            ..stalled()
        };
        assert_eq!(
            c.run(slow, STALL_TICKS),
            Some((STALL_TICKS, FaultCode::Stall))
        );
        let mut c = Checks::with(&p, ts);
        let moving = SafetyInputs {
            speed_rad_s: two,
            ..stalled()
        };
        assert_eq!(c.run(moving, 2 * STALL_TICKS), None);
    }
}

// The simulated motor: realistic causes, latching, and clearing.

fn spinning(target: f32) -> Bench {
    let mut b = Bench::new();
    let c = b.default_config();
    b.configure(c);
    b.send(spin(target, 2000.0));
    b.run_until(Phase::Hold, 2000);
    b
}

fn assert_tripped(b: &mut Bench, code: FaultCode) {
    assert_eq!(b.fw.phase(), Phase::Fault);
    assert_ne!(b.fw.latched_faults() & code.bit(), 0);
    assert!(b
        .events()
        .iter()
        .any(|e| matches!(e, EventKind::Fault { code: c, .. } if *c == code)));
    b.tick();
    assert!(!b.plant.enabled && b.plant.volts == 0.0, "outputs off");
    // Latched: commands other than ClearFault are refused.
    let r = b.send(spin(10.0, 10.0));
    assert!(matches!(
        r,
        DeviceMessage::Nack {
            reason: hopbench_protocol::NackReason::Faulted,
            ..
        }
    ));
}

#[test]
fn a_flywheel_driven_past_the_threshold_trips_overspeed() {
    let mut b = spinning(100.0);
    // A second configuration would need Idle; push the flywheel instead.
    let max = b.default_config().max_speed_rad_s as f64;
    b.plant.omega = max + 20.0;
    b.ticks(20);
    assert_tripped(&mut b, FaultCode::Overspeed);
}

#[test]
fn a_locked_rotor_trips_stall_a_window_after_the_voltage_rises() {
    let mut b = Bench::new();
    let c = b.default_config();
    b.configure(c);
    b.plant.locked = true;
    b.send(spin(300.0, 1e9));
    let mut large = None;
    for k in 1..=2 * STALL_TICKS {
        let current = b.plant.current;
        b.tick();
        if b.fw.phase() == Phase::Fault {
            let first = large.expect("tripped before a large voltage");
            assert_eq!(k - first, STALL_TICKS, "tick {k}");
            // The locked rotor draws more than the supply's rating too (the supply
            // window is longer).
            assert!(current > 2.0, "{current} A");
            assert_tripped(&mut b, FaultCode::Stall);
            return;
        }
        if large.is_none() && b.plant.volts.abs() >= STALL_VOLTS as f64 {
            large = Some(k);
        }
    }
    panic!("no stall");
}

#[test]
fn a_sustained_overload_trips_supply_a_window_after_it_starts() {
    let mut b = spinning(100.0);
    let limit = b.fw.params().limits.supply_current_a;
    b.plant.current_override = Some(limit + 0.5);
    for _ in 1..SUPPLY_TICKS {
        assert!(b.plant.volts > 0.0, "drawing from the supply");
        b.tick();
        assert_eq!(b.fw.phase(), Phase::Hold, "short peaks pass");
    }
    b.tick();
    assert_tripped(&mut b, FaultCode::Supply);
}

#[test]
fn emergency_stop_latches_and_clear_fault_needs_rest() {
    let mut b = spinning(150.0);
    assert!(matches!(
        b.send(HostMessage::EmergencyStop),
        DeviceMessage::Ack { .. }
    ));
    assert_tripped(&mut b, FaultCode::EmergencyStop);
    let r = b.send(HostMessage::ClearFault);
    assert!(
        matches!(r, DeviceMessage::Nack { .. }),
        "still spinning: {r:?}"
    );
    b.plant.omega = 0.0;
    b.ticks(40);
    assert!(matches!(
        b.send(HostMessage::ClearFault),
        DeviceMessage::Ack { .. }
    ));
    assert_eq!(b.fw.phase(), Phase::Idle);
    assert_eq!(b.fw.latched_faults(), 0);
    assert!(b.events().contains(&EventKind::FaultCleared));
    assert_eq!(
        b.phase_changes()[b.phase_changes().len() - 2..],
        [(Phase::Hold, Phase::Fault), (Phase::Fault, Phase::Idle)]
    );
}

#[test]
fn a_run_after_a_cleared_fault_gets_a_whole_supply_window() {
    // A supply window nearly full, then an emergency stop and a clear: the next run
    // gets a whole window again (the outputs are off in between, which restarts it).
    let (mut rig, config) = turning(Moving::Hold);
    let over = above(rig.fw.params().limits.supply_current_a);
    for _ in 1..SUPPLY_TICKS {
        draw(&mut rig, over);
    }
    rig.accept(HostMessage::EmergencyStop);
    rig.current = 0.0;
    rig.counts_per_window = 0;
    rig.ticks(40);
    rig.accept(HostMessage::ClearFault);
    rig.counts_per_window = 16;
    rig.ticks(40);
    rig.wire.received.clear();
    rig.enter(Moving::Hold, config);
    rig.ticks(40);
    for _ in 1..SUPPLY_TICKS {
        draw(&mut rig, over);
        assert_running(&rig, Moving::Hold, "a new window after the clear");
    }
    draw(&mut rig, over);
    assert_tripped_now(&rig, Moving::Hold, FaultCode::Supply);
}
