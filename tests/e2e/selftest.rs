//! `hopbench selftest` against the mock: the healthy bench passes every check, and
//! each wiring or sensor fault is found with its cause named, the sequence stopping
//! where the next step would be unsafe.
use std::path::{Path, PathBuf};

use serde_json::Value;

use crate::common::{run, scratch_dir, stderr, stdout};

/// The compiled-in robot file, to write variants of.
fn default_robot() -> String {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../model/robot/default.toml");
    std::fs::read_to_string(path).expect("model/robot/default.toml")
}

/// Writes `text` as a robot file in `dir`.
fn robot_file(dir: &Path, text: &str) -> PathBuf {
    let path = dir.join("robot.toml");
    std::fs::write(&path, text).unwrap();
    path
}

/// Runs the self-test on the mock with `extra` arguments; returns the exit code,
/// the JSON report from stdout and the output folder.
fn selftest(name: &str, extra: &[&str]) -> (i32, Value, PathBuf) {
    let dir = scratch_dir(name);
    let out = dir.join("run");
    let out_s = out.to_str().unwrap().to_string();
    let mut args = vec!["selftest", "--device", "mock", "--out", &out_s, "--json"];
    args.extend_from_slice(extra);
    let o = run(&args);
    let code = o.status.code().expect("exit code");
    let report: Value = serde_json::from_str(&stdout(&o))
        .unwrap_or_else(|e| panic!("{name}: no JSON report ({e}): {}", stderr(&o)));
    (code, report, out)
}

fn check<'a>(report: &'a Value, name: &str) -> &'a Value {
    report["checks"]
        .as_array()
        .unwrap()
        .iter()
        .find(|c| c["name"] == name)
        .unwrap_or_else(|| panic!("no check {name} in {report}"))
}

fn status(report: &Value, name: &str) -> String {
    check(report, name)["status"].as_str().unwrap().to_string()
}

fn cause(report: &Value, name: &str) -> String {
    check(report, name)["cause"]
        .as_str()
        .unwrap_or_default()
        .to_string()
}

/// The checks after `name` in the report's order are all skipped.
fn skipped_after(report: &Value, name: &str) {
    let checks = report["checks"].as_array().unwrap();
    let at = checks.iter().position(|c| c["name"] == name).unwrap();
    for c in &checks[at + 1..] {
        assert_eq!(c["status"], "skipped", "after {name}: {c}");
        assert!(!c["detail"].as_str().unwrap().is_empty(), "why: {c}");
    }
}

#[test]
fn the_healthy_mock_passes_every_check_and_is_recorded() {
    let (code, report, out) = selftest("selftest-healthy", &[]);
    assert_eq!(code, 0, "{report:#}");
    assert_eq!(report["passed"], true);
    let checks = report["checks"].as_array().unwrap();
    assert_eq!(checks.len(), 12);
    for c in checks {
        assert_eq!(c["status"], "pass", "{c}");
    }
    // The report is written beside the recording, as printed.
    let written: Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("selftest.json")).unwrap()).unwrap();
    assert_eq!(written, report);
    // The recording is an experiment recording: identify reads it.
    let mcap = out.join("selftest.mcap");
    let o = run(&["identify", mcap.to_str().unwrap(), "--coulomb", "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
}

#[test]
fn swapped_encoder_channels_are_named_and_closed_loop_is_not_tried() {
    let (code, report, _) = selftest("selftest-encoder", &["--encoder-swapped"]);
    assert_eq!(code, 1);
    assert_eq!(status(&report, "current_sign"), "pass");
    assert_eq!(status(&report, "direction"), "fail");
    assert!(cause(&report, "direction").contains("encoder channels A and B swapped"));
    let detail = check(&report, "direction")["detail"].as_str().unwrap();
    assert!(detail.contains("reverse-motion trip"), "{detail}");
    skipped_after(&report, "direction");
}

#[test]
fn swapped_motor_leads_are_named() {
    let (code, report, _) = selftest("selftest-leads", &["--motor-leads-swapped"]);
    assert_eq!(code, 1);
    for name in ["current_sign", "direction"] {
        assert_eq!(status(&report, name), "fail", "{name}");
        assert!(
            cause(&report, name).contains("motor leads swapped"),
            "{name}"
        );
    }
    skipped_after(&report, "direction");
}

#[test]
fn a_reversed_current_sensor_is_named() {
    let (code, report, _) = selftest("selftest-current", &["--current-sensor-reversed"]);
    assert_eq!(code, 1);
    assert_eq!(status(&report, "current_sign"), "fail");
    assert!(cause(&report, "current_sign").contains("current sensor reversed"));
    assert_eq!(status(&report, "direction"), "pass");
    skipped_after(&report, "direction");
}

#[test]
fn a_current_offset_far_from_zero_stops_before_the_pulse() {
    let (code, report, _) = selftest("selftest-offset", &["--current-offset", "0.3"]);
    assert_eq!(code, 1);
    assert_eq!(status(&report, "current_offset"), "fail");
    assert!(cause(&report, "current_offset").contains("zero is off"));
    skipped_after(&report, "current_offset");
}

#[test]
fn a_wrong_counts_per_revolution_figure_in_the_robot_file_is_found_with_the_right_one() {
    let dir = scratch_dir("selftest-cpr-robot");
    let text = default_robot().replace(
        "sample_time_s = 0.0005",
        "sample_time_s = 0.0005\nencoder_counts_per_rev = 2048",
    );
    let robot = robot_file(&dir, &text);
    let (code, report, _) = selftest("selftest-cpr", &["--robot", robot.to_str().unwrap()]);
    assert_eq!(code, 1);
    assert_eq!(status(&report, "direction"), "pass");
    assert_eq!(status(&report, "counts_per_rev"), "fail");
    let c = cause(&report, "counts_per_rev");
    assert!(c.contains("not the 2048"), "{c}");
    // The encoder's figure, measured through the back-emf: the mock's 1024 within 5 %.
    let about: f64 = c
        .split("about ")
        .nth(1)
        .and_then(|rest| rest.split_whitespace().next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("no figure in {c}"));
    assert!((about - 1024.0).abs() < 0.05 * 1024.0, "{c}");
    skipped_after(&report, "counts_per_rev");
}

#[test]
fn a_motor_whose_k_differs_by_20_percent_is_named_and_the_sequence_goes_on() {
    let (code, report, _) = selftest("selftest-k", &["--emf-constant-factor", "1.2"]);
    assert_eq!(code, 1);
    assert_eq!(status(&report, "counts_per_rev"), "pass");
    assert_eq!(status(&report, "motor_parameters"), "fail");
    let c = cause(&report, "motor_parameters");
    assert!(c.contains("K = ") && !c.contains("R = "), "{c}");
    // Not unsafe: the closed-loop checks still ran.
    assert_ne!(status(&report, "emergency_stop"), "skipped");
}

#[test]
fn a_motor_whose_r_differs_by_20_percent_is_named() {
    let (code, report, _) = selftest("selftest-r", &["--resistance-factor", "1.2"]);
    assert_eq!(code, 1);
    assert_eq!(status(&report, "motor_parameters"), "fail");
    let c = cause(&report, "motor_parameters");
    assert!(c.contains("R = ") && !c.contains("K = "), "{c}");
}

#[test]
fn wiring_faults_are_read_from_the_mock_table_and_unknown_keys_refused() {
    let dir = scratch_dir("selftest-mock-table");
    let robot = robot_file(
        &dir,
        &format!("{}\n[mock]\nencoder_swapped = true\n", default_robot()),
    );
    let (code, report, _) = selftest("selftest-table", &["--robot", robot.to_str().unwrap()]);
    assert_eq!(code, 1);
    assert!(cause(&report, "direction").contains("encoder channels"));

    let bad = robot_file(
        &dir,
        &format!("{}\n[mock]\nencoder_swaped = true\n", default_robot()),
    );
    let o = run(&[
        "selftest",
        "--device",
        "mock",
        "--robot",
        bad.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("encoder_swaped"), "{}", stderr(&o));

    let o = run(&["selftest", "--device", "mock", "--emf-constant-factor", "0"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("emf_constant_factor"), "{}", stderr(&o));
}

#[test]
fn brake_takes_the_wiring_flags_too() {
    let dir = scratch_dir("selftest-brake-flag");
    let out = dir.join("b.mcap");
    let o = run(&[
        "brake",
        "--device",
        "mock",
        "--omega",
        "200",
        "--max-effort",
        "--encoder-swapped",
        "--out",
        out.to_str().unwrap(),
    ]);
    let text = format!("{}{}", stdout(&o), stderr(&o));
    assert!(text.contains("reverse_motion"), "{text}");
}

#[test]
fn a_campaign_on_a_mock_with_a_swapped_encoder_trips_instead_of_running_away() {
    let dir = scratch_dir("selftest-campaign-flag");
    let file = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../bench/campaigns/quick.toml");
    let out = dir.join("run");
    let o = run(&[
        "campaign",
        "run",
        file.to_str().unwrap(),
        "--device",
        "mock",
        "--encoder-swapped",
        "--out",
        out.to_str().unwrap(),
    ]);
    let text = format!("{}{}", stdout(&o), stderr(&o));
    assert!(text.contains("device fault: reverse_motion"), "{text}");
}

#[test]
fn a_device_of_another_build_fails_the_fingerprint_and_nothing_moves() {
    let (code, report, out) = selftest(
        "selftest-fingerprint",
        &["--advertise-fingerprint", "12345678"],
    );
    assert_eq!(code, 1);
    assert_eq!(status(&report, "fingerprint"), "fail", "{report:#}");
    skipped_after(&report, "fingerprint");
    assert!(
        !out.join("selftest.mcap").exists(),
        "no session, no recording"
    );
}
