//! The leverage model against the truth: ramp brakes flown on the mock device (encoder
//! quantization and current noise on), the lift-off the replay finds from the recording
//! against the same contact model integrated on the plant's true torque (logged by the
//! mock, never recorded), and both against the analytic condition for a constant
//! torque (`2 phi < tan(alpha - phi)`).
use std::sync::{Arc, Mutex};

use tokio_util::sync::CancellationToken;

use super::leverage::{constant_torque_lift_off_rad, contact_phase, TorqueSample, EARLY_TRANSFER};
use super::*;
use crate::experiment::run_experiment;
use crate::link::session::{Session, SessionOptions};
use hopbench_model::experiment::{device_config, spec_for_plan, ControllerSpec, SpinUpProfile};
use hopbench_model::planner::{plan, PlanMode};
use hopbench_recording::writer::{Recorder, RecordingInfo};
use hopbench_sim::{MockDevice, MockOptions, TruthSample};

/// The target distance of every brake here, m.
const DISTANCE_M: f64 = 100.0;

/// Flies the planned brake for `slope` on a fresh mock; returns the recording's path
/// and the plant's true state per tick.
fn fly(dir: &Path, slope: f64) -> (PathBuf, Vec<TruthSample>) {
    let params = Params::default_paper();
    let p = plan(&params, DISTANCE_M, slope, PlanMode::Paper).expect("plan");
    let spec = spec_for_plan(&format!("s{slope}"), &p, &SpinUpProfile::DEFAULT, 1);
    let path = dir.join(format!("slope{slope}.mcap"));
    let truth = Arc::new(Mutex::new(Vec::new()));
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        let mut device = MockDevice::new(&params, MockOptions::default()).expect("mock");
        device.log_truth(truth.clone());
        let (host, dev) = tokio::io::duplex(hopbench_sim::IN_PROCESS_PIPE);
        let served = tokio::spawn(device.serve(dev, CancellationToken::new()));
        let mut session = Session::connect(host, SessionOptions::default())
            .await
            .expect("handshake");
        let config = device_config(
            &params,
            &ControllerSpec::DEFAULT,
            &session.info().facts(),
            spec.decimation,
        )
        .expect("config");
        session.configure(config).await.expect("configure");
        let info = RecordingInfo {
            run: session.run_metadata(),
            robot_toml: params.to_toml_string(),
        };
        let mut recorder = Recorder::create(&path, &info).expect("recorder");
        run_experiment(
            &mut session,
            &spec,
            &mut recorder,
            &CancellationToken::new(),
        )
        .await
        .expect("experiment");
        recorder.finish().expect("finish");
        drop(session);
        let _ = served.await;
    });
    let truth = truth.lock().unwrap().clone();
    (path, truth)
}

/// The contact model on the plant's true torque `I_f (-d omega/dt)`, from the tick
/// at brake start `t0_us` to the true stop.
fn on_true_torque(truth: &[TruthSample], t0_us: u64, slope: f64) -> (LeverageOutcome, f64) {
    let params = Params::default_paper();
    let i_f = params.robot.flywheel_inertia_kg_m2;
    let start = truth.iter().position(|s| s.time_us == t0_us).expect("t0");
    let brake = &truth[start..];
    let stop = brake
        .iter()
        .position(|s| s.speed_rad_s <= 0.0)
        .unwrap_or(brake.len() - 1);
    let t = |k: usize| (brake[k].time_us - t0_us) as f64 * 1e-6;
    // Where the true speed reaches zero, interpolated.
    let (w0, w1) = (brake[stop - 1].speed_rad_s, brake[stop].speed_rad_s);
    let stop_s = t(stop - 1) + (t(stop) - t(stop - 1)) * w0 / (w0 - w1);
    let end = brake
        .iter()
        .position(|s| (s.time_us - t0_us) as f64 * 1e-6 > stop_s * 1.25)
        .unwrap_or(brake.len() - 1);
    let torque: Vec<TorqueSample> = (0..end)
        .map(|k| {
            let (a, b) = (k.saturating_sub(1), k + 1);
            TorqueSample {
                t_s: t(k),
                torque_nm: -i_f * (brake[b].speed_rad_s - brake[a].speed_rad_s) / (t(b) - t(a)),
                sigma_nm: 0.0,
                momentum_sigma: 0.0,
            }
        })
        .collect();
    let omega_f = brake[0].speed_rad_s;
    let out = contact_phase(&params, &torque, slope, omega_f, stop_s).expect("true torque");
    (out, stop_s)
}

/// The analytic lift-off of a constant torque over a brake of `dt` from `omega_f`:
/// `None` when the deflection at the end stays below the condition's root.
fn analytic_lift_off_s(omega_f: f64, dt: f64) -> Option<f64> {
    let r = &Params::default_paper().robot;
    let phi_star = constant_torque_lift_off_rad(r.alpha_deg.to_radians());
    let phi_end = r.flywheel_inertia_kg_m2 * omega_f * dt / (2.0 * r.pivot_inertia_kg_m2());
    (phi_end > phi_star).then(|| dt * (phi_star / phi_end).sqrt())
}

#[test]
fn replayed_lift_off_matches_the_true_torque_and_the_constant_torque_condition() {
    let dir = tempfile::tempdir().unwrap();
    let mut lines = Vec::new();
    for slope in [5.0, 10.0, 15.0, 20.0, 25.0, 30.0] {
        let (path, truth) = fly(dir.path(), slope);
        let file = score_file(&path, &ReplayOptions::default()).expect("replay");
        let e = &file.experiments[0];
        let m = e.measurement.expect("measured");
        let lev = e.leverage.expect("leverage");
        // The recording's brake start, on the device clock.
        let t0_us = first_brake_time_us(&path);
        let (truth_lev, true_dt) = on_true_torque(&truth, t0_us, slope);
        let analytic = analytic_lift_off_s(m.omega_f_rad_s, m.brake_time_s);
        let frac = |t: f64| t / m.brake_time_s;
        lines.push(format!(
            "{slope:>4} deg: replay lift-off {:.3} ({}, sigma {:.4}), true torque {:.3} ({}), \
             analytic {}; transfer {:.3} / {:.3}",
            frac(lev.lift_off_s),
            lev.lifted_off_early,
            frac(lev.lift_off_sigma_s),
            frac(truth_lev.lift_off_s),
            truth_lev.lifted_off_early,
            analytic
                .map(|a| format!("{:.3}", frac(a)))
                .unwrap_or("none".into()),
            lev.transfer_fraction,
            truth_lev.transfer_fraction,
        ));
        eprintln!(
            "{} (true stop {:.4} s, measured {:.4} s)",
            lines.last().unwrap(),
            true_dt,
            m.brake_time_s
        );
        assert!(lev.transfer_fraction <= 1.0, "{lev:?}");
        assert_eq!(
            lev.lifted_off_early, truth_lev.lifted_off_early,
            "{slope} deg: {lines:#?}"
        );
        // Within 4 % of the brake: measured up to 3.8 % (5 deg, whose lift-off comes
        // at the brake's end, where the estimate follows the stop's tail; the
        // estimator's rounding alone moved it from 1.7 %).
        assert!(
            (lev.lift_off_s - truth_lev.lift_off_s).abs() <= 0.04 * m.brake_time_s,
            "{slope} deg: {lines:#?}"
        );
        // The analytic lift-off of a constant torque is early when it comes before
        // EARLY_TRANSFER of the brake (the momentum grows linearly under it).
        let analytic_early = analytic.is_some_and(|a| a / m.brake_time_s < EARLY_TRANSFER);
        assert_eq!(
            lev.lifted_off_early, analytic_early,
            "{slope} deg: {lines:#?}"
        );
        if let Some(a) = analytic {
            // The mock's torque is not constant: it builds up over the controller's first
            // milliseconds and falls at the stop, which delays the lift-off a little
            // (measured: 3-6 % of the brake on 20..30 deg); 7 %.
            assert!(
                (lev.lift_off_s - a).abs() <= 0.07 * m.brake_time_s,
                "{slope} deg: {lines:#?}"
            );
        }
        if lev.lifted_off_early {
            assert!(frac(lev.lift_off_s) > 0.5, "late in the brake: {lines:#?}");
        }
        // Lift-off is decided beyond the propagated uncertainty, which is reported.
        assert!(lev.normal_force_sigma_n.is_finite() && lev.normal_force_sigma_n > 0.0);
        if lev.lifted_off_early {
            assert!(lev.lift_off_sigma_s < 0.03 * m.brake_time_s, "{lines:#?}");
        }
    }
    // The contact condition's verdict per slope: the spike holds to the stop on the
    // gentle slopes, and lets go early on the steep ones (the planner's brakes there are
    // long enough for the deflection to pass the condition's root well before the end).
    let early: Vec<bool> = lines.iter().map(|l| l.contains("(true, sigma")).collect();
    assert_eq!(early, [false, false, false, true, true, true], "{lines:#?}");
}

/// The device time of the first brake-phase sample of a recording, µs.
fn first_brake_time_us(path: &Path) -> u64 {
    let mut t0 = None;
    hopbench_recording::reader::read_recording(path, |item| {
        if let hopbench_recording::reader::RecordItem::Telemetry(t) = item {
            if t0.is_none() && t.phase == hopbench_recording::Phase::Brake {
                t0 = Some(t.time_us);
            }
        }
    })
    .expect("read");
    t0.expect("a brake sample")
}

#[test]
fn a_constant_torque_lifts_off_where_the_analytic_condition_says() {
    // Linear brakes (an exact constant torque), speeds stored as f32 like a recording:
    // the lift-off is the analytic one within 1 % of the brake, and there is none when
    // the deflection at the end stays below the condition's root.
    let params = Params::default_paper();
    let omega = 250.0;
    let mut seen = (0, 0);
    for dt in [0.2, 0.5, 1.0, 2.0, 3.0] {
        let n = (dt / 0.0005) as usize;
        let window: Vec<BrakeSample> = (0..=n + 100)
            .map(|k| {
                let t = k as f64 * 0.0005;
                BrakeSample {
                    t_s: t,
                    speed_rad_s: (omega * (1.0 - t / dt)).max(0.0) as f32,
                    reference_rad_s: 0.0,
                    current_a: 0.0,
                }
            })
            .collect();
        for slope in [5.0, 30.0] {
            let lev = super::leverage::leverage(&params, &window, slope, dt).unwrap();
            match analytic_lift_off_s(omega, dt) {
                Some(a) if a / dt < EARLY_TRANSFER => {
                    seen.1 += 1;
                    assert!(lev.lifted_off_early, "dt {dt}: {lev:?}");
                    assert!(
                        (lev.lift_off_s - a).abs() < 0.01 * dt,
                        "dt {dt}: {a} {lev:?}"
                    );
                    assert!(lev.transfer_fraction < 1.0, "{lev:?}");
                }
                _ => {
                    seen.0 += 1;
                    assert!(!lev.lifted_off_early, "dt {dt}: {lev:?}");
                    assert!(lev.transfer_fraction >= EARLY_TRANSFER, "{lev:?}");
                }
            }
        }
    }
    // Both sides of the condition were tried.
    assert!(seen.0 > 0 && seen.1 > 0, "{seen:?}");
}
