//! `hopbench identify` on recordings the mock makes through `hopbench brake`, with a
//! plant unlike the paper's and the mock's noise and quantization on.
use std::path::{Path, PathBuf};

use hopbench_model::params::{Params, DEFAULT_TOML};
use serde_json::Value;

use crate::common::{hopbench, run, scratch_dir, stderr, stdout};

/// The plant the mock simulates (and the robot file says): not the paper's motor.
const TRUTH: [(&str, f64); 5] = [
    ("J", 4.1e-5),
    ("b", 3.0e-5),
    ("K", 0.055),
    ("L", 6.0e-3),
    ("R", 9.5),
];

/// A robot file with `TRUTH` (inductance `l`) as its motor and a `[mock]` table with
/// the default encoder, PWM and current-sensor noise and quantization, but without
/// the effects dC10 does not model (Coulomb friction, a current-sensor offset).
fn robot_file(dir: &Path, l: f64) -> PathBuf {
    let text = DEFAULT_TOML
        .replace("inertia_kg_m2 = 3.42e-5", "inertia_kg_m2 = 4.1e-5")
        .replace("friction_n_m_s = 2.20e-5", "friction_n_m_s = 3.0e-5")
        .replace("emf_constant_v_s_rad = 47.96e-3", "emf_constant_v_s_rad = 0.055")
        .replace("inductance_h = 7.75e-3", &format!("inductance_h = {l:e}"))
        .replace("resistance_ohm = 11.36", "resistance_ohm = 9.5")
        + "\n[mock]\nseed = 7\ncoulomb_friction_n_m = 0.0\nstatic_friction_n_m = 0.0\ncurrent_offset_a = 0.0\n";
    let p = Params::from_toml_str(&text, "test robot").expect("test robot file is valid");
    assert_eq!(p.motor.inertia_kg_m2, 4.1e-5, "the replacements took");
    let path = dir.join(format!("robot-l{l:e}.toml"));
    std::fs::write(&path, text).unwrap();
    path
}

/// Records one spin-up, hold and timed brake on the mock.
fn record(dir: &Path, robot: &Path, name: &str) -> PathBuf {
    record_with(dir, robot, name, &["--brake-time", "0.3"])
}

/// Records one spin-up to 300 rad/s, hold and brake (`brake` arguments) on the mock.
fn record_with(dir: &Path, robot: &Path, name: &str, brake: &[&str]) -> PathBuf {
    let out = dir.join(name);
    let mut args = vec![
        "--robot",
        robot.to_str().unwrap(),
        "brake",
        "--device",
        "mock",
        "--omega",
        "300",
        "--out",
        out.to_str().unwrap(),
    ];
    args.extend_from_slice(brake);
    let o = run(&args);
    assert!(
        o.status.success(),
        "brake failed: {}{}",
        stdout(&o),
        stderr(&o)
    );
    out
}

fn identify_json(args: &[&str]) -> Value {
    let mut all = vec!["identify", "--json"];
    all.extend_from_slice(args);
    let o = run(&all);
    assert!(o.status.success(), "identify failed: {}", stderr(&o));
    serde_json::from_slice(&o.stdout).expect("identify --json prints JSON")
}

fn estimate<'a>(v: &'a Value, p: &str) -> &'a Value {
    v["params"]
        .as_array()
        .unwrap()
        .iter()
        .find(|e| e["param"] == p)
        .unwrap_or_else(|| panic!("no estimate of {p} in {v}"))
}

fn rel_se(v: &Value, p: &str) -> f64 {
    estimate(v, p)["relative_std_error"].as_f64().unwrap()
}

#[test]
fn recovers_the_mock_plant_and_round_trips_through_robot() {
    let dir = scratch_dir("identify-recover");
    let robot = robot_file(&dir, 6.0e-3);
    let rec = record(&dir, &robot, "rec.mcap");
    let out = dir.join("identified.toml");
    let plot = dir.join("fit.png");
    let v = identify_json(&[
        rec.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--plot",
        plot.to_str().unwrap(),
    ]);
    for (p, truth) in TRUTH {
        let e = estimate(&v, p)["value"].as_f64().unwrap();
        let err = (e - truth) / truth;
        if p != "L" {
            assert!(
                err.abs() < 0.05,
                "{p}: {e} vs {truth} ({:+.2} %)",
                err * 100.0
            );
        }
    }
    // L/R = 0.63 ms at a 0.5 ms step: visible in the current, so not flagged here.
    assert_eq!(
        v["poorly_determined"],
        serde_json::json!([]),
        "{}",
        v["params"]
    );
    assert!(v["rms_speed_rad_s"].as_f64().unwrap() < 2.0);
    assert!(v["rms_current_a"].as_f64().unwrap() < 0.05);
    assert!(
        std::fs::metadata(&plot).unwrap().len() > 10_000,
        "plot written"
    );

    // --out: a robot file with the identified motor, everything else from the default.
    // Exactly: the tests parse JSON floats exactly (serde_json's float_roundtrip).
    let p = Params::load(&out).expect("the written robot file loads");
    for (got, key) in [
        (p.motor.inertia_kg_m2, "inertia_kg_m2"),
        (p.motor.resistance_ohm, "resistance_ohm"),
    ] {
        assert_eq!(got, v["motor"][key].as_f64().unwrap(), "{key}");
    }
    assert_eq!(p.robot, Params::default_paper().robot);
    // ... accepted through --robot by other commands, and used there as the start.
    let again = identify_json(&["--robot", out.to_str().unwrap(), rec.to_str().unwrap()]);
    let (a, b) = (
        estimate(&v, "K")["value"].as_f64().unwrap(),
        estimate(&again, "K")["value"].as_f64().unwrap(),
    );
    assert!(
        ((a - b) / a).abs() < 1e-3,
        "same optimum from the identified start: {a} vs {b}"
    );
    let o = hopbench()
        .args(["--robot", out.to_str().unwrap(), "design", "--json"])
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "design --robot identified.toml: {}",
        stderr(&o)
    );
}

#[test]
fn l_is_reported_poorly_determined_when_the_current_settles_within_a_sample() {
    let dir = scratch_dir("identify-small-l");
    // L/R = 0.05 ms against a 0.5 ms step.
    let robot = robot_file(&dir, 0.5e-3);
    let rec = record(&dir, &robot, "rec.mcap");
    let o = run(&["identify", rec.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    let text = stdout(&o);
    assert!(text.contains("poorly determined"), "{text}");
    assert!(
        text.contains("cannot distinguish") && text.contains("ln L"),
        "{text}"
    );
    let v = identify_json(&[rec.to_str().unwrap()]);
    assert_eq!(
        v["poorly_determined"],
        serde_json::json!(["L"]),
        "{}",
        v["params"]
    );
    for (p, truth) in TRUTH.iter().filter(|(p, _)| *p != "L") {
        let e = estimate(&v, p)["value"].as_f64().unwrap();
        assert!(((e - truth) / truth).abs() < 0.05, "{p}: {e} vs {truth}");
    }
}

#[test]
fn maximum_effort_braking_at_the_supply_limit_is_fitted() {
    let dir = scratch_dir("identify-max-effort");
    let robot = robot_file(&dir, 6.0e-3);
    // (24 V + K 300 rad/s) / R = 4.3 A: the 2 A supply limits the whole brake.
    let rec = record_with(&dir, &robot, "rec.mcap", &["--max-effort"]);
    let v = identify_json(&["--robot", robot.to_str().unwrap(), rec.to_str().unwrap()]);
    for (p, truth) in TRUTH.iter().filter(|(p, _)| *p != "L") {
        let e = estimate(&v, p)["value"].as_f64().unwrap();
        assert!(((e - truth) / truth).abs() < 0.05, "{p}: {e} vs {truth}");
    }
}

#[test]
fn fixing_j_to_its_true_value_tightens_the_others() {
    let dir = scratch_dir("identify-fix");
    let robot = robot_file(&dir, 6.0e-3);
    let rec = record(&dir, &robot, "rec.mcap");
    let free = identify_json(&[rec.to_str().unwrap()]);
    let fixed = identify_json(&[rec.to_str().unwrap(), "--fix", "J=4.1e-5"]);
    assert_eq!(estimate(&fixed, "J")["fixed"], true);
    assert_eq!(estimate(&fixed, "J")["value"], 4.1e-5);
    assert!(estimate(&fixed, "J")["std_error"].is_null());
    for p in ["b", "K", "R"] {
        let (a, b) = (rel_se(&free, p), rel_se(&fixed, p));
        assert!(
            b < a,
            "{p}: relative standard error {b} with J fixed, {a} free"
        );
    }
    assert!(rel_se(&fixed, "L") <= rel_se(&free, "L") * 1.01);
}

/// Writes a recording of `n` samples from `sample(k) = (speed, current, voltage)`
/// through the library's recorder.
fn synthetic_recording(path: &Path, n: u32, sample: impl Fn(u32) -> (f32, f32, f32)) {
    use hopbench_recording::writer::{Recorder, RecordingInfo};
    let mut r = Recorder::create(
        path,
        &RecordingInfo {
            run: Default::default(),
            robot_toml: DEFAULT_TOML.to_string(),
        },
    )
    .unwrap();
    for k in 0..n {
        let (w, i, u) = sample(k);
        r.telemetry(&hopbench_protocol::Sample {
            index: k,
            time_us: 500 * u64::from(k),
            speed_rad_s: w,
            current_a: i,
            voltage_v: u,
            reference_rad_s: 0.0,
            phase: hopbench_protocol::Phase::Hold,
        })
        .unwrap();
    }
    r.finish().unwrap();
}

#[test]
fn data_without_excitation_is_refused_with_the_reason() {
    let dir = scratch_dir("identify-refuse");
    let still = dir.join("still.mcap");
    // At rest: current-sensor noise, a few volts that never turn the shaft.
    synthetic_recording(&still, 2000, |k| {
        (0.0, 0.004 * (k % 3) as f32, 0.3 * (k % 2) as f32)
    });
    let o = run(&["identify", still.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2), "{}", stdout(&o));
    let e = stderr(&o);
    assert!(e.contains("no motion"), "{e}");

    let constant = dir.join("constant.mcap");
    synthetic_recording(&constant, 2000, |k| {
        (300.0 + 0.77 * (k % 2) as f32, 0.16, 18.0)
    });
    let o = run(&["identify", constant.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2));
    let e = stderr(&o);
    assert!(e.contains("constant voltage"), "{e}");

    let o = run(&["identify", dir.join("missing.mcap").to_str().unwrap()]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("missing.mcap"), "{}", stderr(&o));
    let o = run(&["identify", constant.to_str().unwrap(), "--fix", "Q=1"]);
    assert!(stderr(&o).contains("Q=1") && stderr(&o).contains("unknown parameter"));
}
