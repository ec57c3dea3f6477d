//! The controller on the paper's discretized motor: step response, profiles, braking.
mod common;

use common::*;
use hopbench_protocol::{Brake, DeviceMessage, EventKind, HostMessage, NackReason, Phase};

#[test]
fn zoh_matches_an_independent_series_expansion() {
    // exp(M) of the augmented [[A, B], [0, 0]] Ts by a long Taylor series after scaling.
    let ts = 0.5e-3;
    let a = [
        [-B / J, KE / J, 0.0],
        [-KE / L, -R / L, 1.0 / L],
        [0.0, 0.0, 0.0],
    ];
    let scale = 2f64.powi(10);
    let m: Vec<Vec<f64>> = a
        .iter()
        .map(|r| r.iter().map(|v| v * ts / scale).collect())
        .collect();
    let mul = |x: &Vec<Vec<f64>>, y: &Vec<Vec<f64>>| -> Vec<Vec<f64>> {
        (0..3)
            .map(|i| {
                (0..3)
                    .map(|j| (0..3).map(|k| x[i][k] * y[k][j]).sum())
                    .collect()
            })
            .collect()
    };
    let mut e: Vec<Vec<f64>> = (0..3)
        .map(|i| (0..3).map(|j| if i == j { 1.0 } else { 0.0 }).collect())
        .collect();
    let mut term = e.clone();
    for k in 1..20 {
        term = mul(&term, &m)
            .iter()
            .map(|r| r.iter().map(|v| v / k as f64).collect())
            .collect();
        for i in 0..3 {
            for j in 0..3 {
                e[i][j] += term[i][j];
            }
        }
    }
    for _ in 0..10 {
        e = mul(&e, &e);
    }
    let (phi, gamma) = zoh(ts);
    for i in 0..2 {
        for j in 0..2 {
            assert!((phi[i][j] - e[i][j]).abs() < 1e-9, "phi {i}{j}");
        }
        assert!((gamma[i] - e[i][2]).abs() < 1e-9, "gamma {i}");
    }
}

#[test]
fn default_gains_place_a_critically_damped_pair_for_0_1_s() {
    // Closed loop Phi - Gamma K with the compiled-in gains has the double pole
    // z = exp(-40 Ts) and unit DC gain from r to omega.
    let b = Bench::new();
    let c = b.default_config();
    let (phi, gamma) = zoh(0.5e-3);
    let k = [c.k1 as f64, c.k2 as f64];
    let cl = [
        [phi[0][0] - gamma[0] * k[0], phi[0][1] - gamma[0] * k[1]],
        [phi[1][0] - gamma[1] * k[0], phi[1][1] - gamma[1] * k[1]],
    ];
    let p = (-40.0f64 * 0.5e-3).exp();
    let tr = cl[0][0] + cl[1][1];
    let det = cl[0][0] * cl[1][1] - cl[0][1] * cl[1][0];
    assert!((tr - 2.0 * p).abs() < 1e-5, "trace {tr}");
    assert!((det - p * p).abs() < 1e-5, "det {det}");
    // DC gain: omega_ss = [1 0] (I - CL)^-1 Gamma G.
    let m = [[1.0 - cl[0][0], -cl[0][1]], [-cl[1][0], 1.0 - cl[1][1]]];
    let d = m[0][0] * m[1][1] - m[0][1] * m[1][0];
    let dc = (m[1][1] * gamma[0] - m[0][1] * gamma[1]) / d * c.g as f64;
    assert!((dc - 1.0).abs() < 1e-3, "dc gain {dc}");
}

/// A reference step through the firmware's own loop on the simulated motor.
#[test]
fn step_settles_in_about_the_designed_time_without_overshoot() {
    let mut b = Bench::new();
    let c = b.default_config();
    b.configure(c);
    // Small enough for the voltage to stay below the supply: the linear response.
    let target = 100.0;
    assert!(matches!(
        b.send(spin(target, 1e9)),
        DeviceMessage::Ack { .. }
    ));
    let mut speeds = Vec::new();
    for _ in 0..900 {
        b.tick();
        speeds.push(b.plant.omega);
        assert!(b.plant.volts.abs() < c.max_voltage_v as f64, "saturated");
    }
    let peak = speeds.iter().cloned().fold(f64::MIN, f64::max);
    let overshoot = (peak - target as f64) / target as f64 * 100.0;
    assert!(overshoot <= 1.0, "overshoot {overshoot} %");
    let band = 0.02 * target as f64;
    let last_out = speeds
        .iter()
        .rposition(|w| (w - target as f64).abs() > band)
        .unwrap();
    let settling_s = (last_out + 1) as f64 * 0.5e-3;
    // Poles at -4/0.1 s: the 2 % band is reached at about 5.83/40 = 0.146 s for a
    // critically damped pair (the t_s = 4/(zeta wn) rule is the design's nominal 0.1 s).
    assert!(
        (0.09..0.17).contains(&settling_s),
        "settling {settling_s} s"
    );
    assert_eq!(b.fw.phase(), Phase::Hold);
    assert!(b
        .events()
        .iter()
        .any(|e| matches!(e, EventKind::Settled { .. })));
}

#[test]
fn full_profile_emits_every_transition_in_order() {
    let mut b = Bench::new();
    let c = b.default_config();
    b.configure(c);
    b.send(spin(150.0, 2000.0));
    b.run_until(Phase::Hold, 400);
    b.ticks(400);
    assert!(b
        .events()
        .iter()
        .any(|e| matches!(e, EventKind::Settled { .. })));
    let r = b.send(HostMessage::Brake(Brake::Ramp {
        duration_us: 200_000,
    }));
    assert!(matches!(r, DeviceMessage::Ack { .. }));
    b.run_until(Phase::Idle, 4000);
    assert_eq!(
        b.phase_changes(),
        vec![
            (Phase::Idle, Phase::SpinUp),
            (Phase::SpinUp, Phase::Hold),
            (Phase::Hold, Phase::Brake),
            (Phase::Brake, Phase::Idle),
        ]
    );
    assert!(
        b.plant.min_omega > -0.5,
        "reversed to {}",
        b.plant.min_omega
    );
    // Outputs are off in Idle.
    b.tick();
    assert!(!b.plant.enabled);
}

#[test]
fn max_effort_brake_inverts_fully_and_never_reverses() {
    for target in [60.0f32, 200.0, 390.0] {
        let mut b = Bench::new();
        let c = b.default_config();
        b.configure(c);
        b.send(spin(target, 3000.0));
        b.run_until(Phase::Hold, 2000);
        b.ticks(600);
        b.send(HostMessage::Brake(Brake::MaxEffort));
        b.tick();
        assert_eq!(b.plant.volts, -c.max_voltage_v as f64, "full inversion");
        let n = b.run_until(Phase::Idle, 4000);
        assert!(
            b.plant.min_omega > -0.5,
            "target {target}: reversed to {}",
            b.plant.min_omega
        );
        assert!(b.plant.omega.abs() < 2.0, "stopped, at {}", b.plant.omega);
        assert!(n < 2000, "stop took {n} ticks");
        assert!(b.fw.latched_faults() == 0, "{:?}", b.events());
    }
}

/// From a low speed full inversion stops the flywheel within a few ticks, before
/// the windowed speed estimate shows the deceleration: the brake must still end at
/// rest, not with the flywheel turning backwards.
#[test]
fn a_max_effort_brake_from_a_low_speed_does_not_reverse() {
    for target in [2.0f32, 5.0, 10.0, 20.0, 30.0, 35.0, 45.0] {
        let mut b = Bench::new();
        // A watchdog longer than the test.
        let c = hopbench_protocol::Config {
            watchdog_timeout_ms: 600_000,
            ..b.default_config()
        };
        b.configure(c);
        b.send(spin(target, 3000.0));
        b.run_until(Phase::Hold, 2000);
        b.ticks(600);
        let r = b.send(HostMessage::Brake(Brake::MaxEffort));
        assert!(matches!(r, DeviceMessage::Ack { .. }), "{r:?}");
        b.run_until(Phase::Idle, 4000);
        assert!(
            b.plant.min_omega > -0.5,
            "target {target}: reversed to {}",
            b.plant.min_omega
        );
        assert!(b.plant.omega.abs() < 2.0, "stopped, at {}", b.plant.omega);
        assert_eq!(b.fw.latched_faults(), 0, "{:?}", b.events());
    }
}

#[test]
fn stop_ramps_down_to_idle_from_every_moving_phase() {
    for stop_in in [Phase::SpinUp, Phase::Hold, Phase::Brake] {
        let mut b = Bench::new();
        let c = b.default_config();
        b.configure(c);
        b.send(spin(200.0, 500.0));
        b.ticks(20);
        if stop_in != Phase::SpinUp {
            b.run_until(Phase::Hold, 2000);
        }
        if stop_in == Phase::Brake {
            b.send(HostMessage::Brake(Brake::Ramp {
                duration_us: 2_000_000,
            }));
        }
        assert_eq!(b.fw.phase(), stop_in);
        assert!(matches!(
            b.send(HostMessage::Stop),
            DeviceMessage::Ack { .. }
        ));
        assert_eq!(b.fw.phase(), Phase::Stopping);
        b.run_until(Phase::Idle, 6000);
        let changes = b.phase_changes();
        assert_eq!(changes[changes.len() - 2], (stop_in, Phase::Stopping));
        assert_eq!(changes[changes.len() - 1], (Phase::Stopping, Phase::Idle));
        assert!(b.plant.min_omega > -0.5);
    }
}

#[test]
fn out_of_state_commands_are_refused_and_change_nothing() {
    let mut b = Bench::new();
    // SpinUp before Configure.
    let r = b.send(spin(100.0, 100.0));
    assert!(matches!(
        r,
        DeviceMessage::Nack {
            reason: NackReason::NotConfigured,
            ..
        }
    ));
    let c = b.default_config();
    b.configure(c);
    // Brake in Idle.
    let r = b.send(HostMessage::Brake(Brake::MaxEffort));
    assert!(matches!(
        r,
        DeviceMessage::Nack {
            reason: NackReason::InvalidInState,
            ..
        }
    ));
    // ClearFault without a fault.
    let r = b.send(HostMessage::ClearFault);
    assert!(matches!(
        r,
        DeviceMessage::Nack {
            reason: NackReason::InvalidInState,
            ..
        }
    ));
    assert_eq!(b.fw.phase(), Phase::Idle);
    b.send(spin(100.0, 100.0));
    b.ticks(10);
    // Configure and SpinUp while spinning up; Brake before Hold.
    for m in [
        HostMessage::Configure(c),
        spin(50.0, 100.0),
        HostMessage::Brake(Brake::MaxEffort),
    ] {
        let r = b.send(m);
        assert!(
            matches!(
                r,
                DeviceMessage::Nack {
                    reason: NackReason::InvalidInState,
                    ..
                }
            ),
            "{r:?}"
        );
    }
    assert_eq!(b.fw.phase(), Phase::SpinUp);
    assert_eq!(b.phase_changes(), vec![(Phase::Idle, Phase::SpinUp)]);
}

#[test]
fn out_of_limit_commands_are_refused_and_change_nothing() {
    let mut b = Bench::new();
    let c = b.default_config();
    let limits = b.fw.params().limits;
    let bad = [
        (c.max_voltage_v + 1.0, NackReason::OutOfLimits, "voltage"),
        (f32::NAN, NackReason::BadParameter, "nan voltage"),
    ];
    for (v, reason, what) in bad {
        let r = b.send(HostMessage::Configure(hopbench_protocol::Config {
            max_voltage_v: v,
            ..c
        }));
        assert_eq!(
            r,
            DeviceMessage::Nack {
                seq: b.host_seq - 1,
                reason
            },
            "{what}"
        );
    }
    for cfg in [
        hopbench_protocol::Config {
            max_current_a: limits.max_current_a * 2.0,
            ..c
        },
        hopbench_protocol::Config {
            max_speed_rad_s: limits.max_speed_rad_s + 1.0,
            ..c
        },
    ] {
        let r = b.send(HostMessage::Configure(cfg));
        assert!(matches!(
            r,
            DeviceMessage::Nack {
                reason: NackReason::OutOfLimits,
                ..
            }
        ));
    }
    for cfg in [
        hopbench_protocol::Config {
            telemetry_decimation: 0,
            ..c
        },
        hopbench_protocol::Config {
            sample_time_us: 1000,
            ..c
        },
        hopbench_protocol::Config {
            k2: f32::INFINITY,
            ..c
        },
    ] {
        let r = b.send(HostMessage::Configure(cfg));
        assert!(matches!(
            r,
            DeviceMessage::Nack {
                reason: NackReason::BadParameter,
                ..
            }
        ));
    }
    assert!(!b.fw.configured(), "nothing applied");
    b.configure(c);
    let r = b.send(spin(limits.max_speed_rad_s + 1.0, 100.0));
    assert!(matches!(
        r,
        DeviceMessage::Nack {
            reason: NackReason::OutOfLimits,
            ..
        }
    ));
    let r = b.send(spin(-5.0, 100.0));
    assert!(matches!(
        r,
        DeviceMessage::Nack {
            reason: NackReason::BadParameter,
            ..
        }
    ));
    let r = b.send(spin(100.0, f32::NAN));
    assert!(matches!(
        r,
        DeviceMessage::Nack {
            reason: NackReason::BadParameter,
            ..
        }
    ));
    assert_eq!(b.fw.phase(), Phase::Idle);
    b.send(spin(100.0, 1e9));
    b.run_until(Phase::Hold, 10);
    let r = b.send(HostMessage::Brake(Brake::Ramp { duration_us: 0 }));
    assert!(matches!(
        r,
        DeviceMessage::Nack {
            reason: NackReason::BadParameter,
            ..
        }
    ));
    assert_eq!(b.fw.phase(), Phase::Hold);
}
