//! `hopbench brake` prints the replay's verdict of the file it just wrote: on a clean
//! and on a lossy link, its verdict and reason are exactly `hopbench replay`'s.
use serde_json::Value;

use crate::common::brake_then_replay;

fn assert_same_verdict(brake: &Value, replay: &Value) {
    let row = &replay["experiments"][0];
    let note = &replay["details"][0]["note"];
    assert_eq!(brake["replay"]["verdict"], row["verdict"], "{brake}\n{row}");
    assert_eq!(brake["replay"]["reason"], *note, "{brake}\n{note}");
    match row["verdict"].as_str() {
        Some("invalid") => assert!(brake["hop"].is_null(), "{}", brake["hop"]),
        _ => assert_eq!(brake["hop"]["distance_m"], row["distance_m"]),
    }
}

#[test]
fn brake_on_a_clean_link_prints_the_replay_verdict_and_landing() {
    let (brake, replay) = brake_then_replay("brake-verdict-clean", &["--seed", "3"]);
    assert_same_verdict(&brake, &replay);
    assert_ne!(brake["replay"]["verdict"], "invalid", "{brake}");
    // The live tracking, planned braking time and settle outcome are replay's.
    let (live, row) = (&brake["result"], &replay["experiments"][0]);
    assert_eq!(
        live["tracking"]["rms_error_rad_s"], row["tracking_rms_rad_s"],
        "{live}\n{row}"
    );
    assert_eq!(
        live["tracking"]["peak_error_rad_s"],
        row["tracking_peak_rad_s"]
    );
    assert_eq!(live["planned_brake_time_s"], row["planned_brake_time_s"]);
    assert_eq!(live["brake_time_vs_plan"], row["brake_time_vs_plan"]);
    assert_eq!(live["settle_timeout"], row["settle_timeout"]);
    assert!(row["tracking_rms_rad_s"].as_f64().unwrap() > 0.0, "{row}");
}

#[test]
fn brake_on_a_lossy_link_prints_the_replay_verdict_and_reason() {
    let (brake, replay) = brake_then_replay(
        "brake-verdict-lossy",
        &["--seed", "3", "--drop-rate", "0.01", "--fault-seed", "7"],
    );
    assert_same_verdict(&brake, &replay);
    assert_eq!(brake["replay"]["verdict"], "invalid", "{brake}");
    let why = brake["replay"]["reason"].as_str().unwrap();
    assert!(why.contains("samples lost in the brake window"), "{why}");
}
