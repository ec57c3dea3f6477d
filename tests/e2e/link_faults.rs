//! The mock's device faults through `hopbench brake` and `hopbench replay`: a frame
//! sent twice, the board rebooting mid-experiment, the brake command lost. Each ends
//! with what happened in the recording and replay's verdict saying so.
use serde_json::Value;

use crate::common::{run, stderr};

/// [`crate::common::brake_then_replay`] with seed 3 and `extra` flags.
fn brake_then_replay(name: &str, extra: &[&str]) -> (Value, Value) {
    let mut args = vec!["--seed", "3"];
    args.extend_from_slice(extra);
    crate::common::brake_then_replay(name, &args)
}

fn verdict(replay: &Value) -> (&str, &str) {
    (
        replay["experiments"][0]["verdict"].as_str().unwrap_or(""),
        replay["details"][0]["note"].as_str().unwrap_or(""),
    )
}

#[test]
fn duplicated_frames_are_dropped_counted_and_change_nothing() {
    let (clean, _) = brake_then_replay("faults-dup-clean", &[]);
    let (dup, replay) = brake_then_replay(
        "faults-dup",
        &["--duplicate-rate", "0.05", "--fault-seed", "2"],
    );
    let r = &dup["result"];
    assert_eq!(r["outcome"], "completed", "{r}");
    assert!(r["host_link"]["duplicates"].as_u64().unwrap() > 0, "{r}");
    assert_eq!(clean["result"]["host_link"]["duplicates"], 0);
    for field in ["samples", "omega_f_rad_s", "braking_time_s"] {
        assert_eq!(r[field], clean["result"][field], "{field}");
    }
    let (v, note) = verdict(&replay);
    assert_eq!(v, clean["replay"]["verdict"]);
    let n = r["host_link"]["duplicates"].as_u64().unwrap();
    assert!(
        note.contains(&format!("{n} frames received twice, the copies dropped")),
        "{note}"
    );
}

#[test]
fn a_reset_mid_experiment_is_recorded_and_invalid() {
    let (brake, replay) = brake_then_replay("faults-reset", &["--reset-at-ms", "400"]);
    let r = &brake["result"];
    assert_eq!(r["outcome"], "aborted", "{r}");
    let why = r["reason"].as_str().unwrap();
    assert!(
        why.starts_with("device reset: its frame sequence numbers restarted"),
        "{why}"
    );
    let (v, note) = verdict(&replay);
    assert_eq!(v, "invalid");
    assert!(note.contains("device reset"), "{note}");
}

#[test]
fn a_lost_brake_command_is_named_with_its_attempts() {
    let (brake, replay) = brake_then_replay("faults-lost-brake", &["--drop-request", "brake"]);
    let why = brake["result"]["reason"].as_str().unwrap();
    assert!(
        why.starts_with("the brake command was lost: no reply to brake: sent 3 time(s)"),
        "{why}"
    );
    assert!(why.contains("its ack never came"), "{why}");
    let (v, note) = verdict(&replay);
    assert_eq!(v, "invalid");
    assert!(note.contains("the brake command was lost"), "{note}");
}

#[test]
fn an_unknown_request_name_is_refused_naming_the_names() {
    let o = run(&["brake", "--device", "mock", "--drop-request", "brakes"]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    let err = stderr(&o);
    assert!(err.contains("no host request is named \"brakes\""), "{err}");
    assert!(err.contains("spin_up, brake, stop"), "{err}");
}
