//! `hopbench replay` end to end: synthetic recordings in a temporary folder, scored by
//! the binary; JSON and CSV output, plots, sidecars and the error paths.
use std::path::PathBuf;

use hopbench_recording::synthetic::{write_recording, SyntheticExperiment};

use crate::common::{run, stderr, stdout};

/// A fresh folder under the system temporary directory for one test.
fn scratch(name: &str) -> PathBuf {
    let dir =
        std::env::temp_dir().join(format!("hopbench-e2e-replay-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("scratch folder");
    dir
}

fn campaign(dir: &std::path::Path) {
    for (f, (slope, target, omega, dt)) in [(20.0, 50.0, 256.67, 0.80), (0.0, 5.0, 62.83, 0.06)]
        .into_iter()
        .enumerate()
    {
        let exps: Vec<_> = (0..2)
            .map(|k| SyntheticExperiment::new(&format!("f{f}_r{k}"), slope, target, omega, dt))
            .collect();
        write_recording(&dir.join(format!("run{f}.mcap")), &exps, 64 * 1024).expect("recording");
    }
}

#[test]
fn replay_scores_a_campaign_folder_as_json() {
    let dir = scratch("json");
    campaign(&dir);
    let out = run(&["replay", dir.to_str().unwrap(), "--json"]);
    assert!(out.status.success(), "{}", stderr(&out));
    let v: serde_json::Value = serde_json::from_str(&stdout(&out)).expect("JSON report");
    let exps = v["experiments"].as_array().unwrap();
    assert_eq!(exps.len(), 4);
    let verdicts: Vec<&str> = exps
        .iter()
        .map(|e| e["verdict"].as_str().unwrap())
        .collect();
    assert_eq!(verdicts, ["pass", "pass", "fail", "fail"]);
    assert_eq!(v["summary"].as_array().unwrap().len(), 2);
    assert_eq!(v["overall"]["pass_rate"], 0.5);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn replay_writes_csv_plots_and_sidecars() {
    let dir = scratch("outputs");
    campaign(&dir);
    let figs = dir.join("figs");
    let out = run(&[
        "replay",
        dir.join("run0.mcap").to_str().unwrap(),
        "--csv",
        "--model",
        "both",
        "--plots",
        figs.to_str().unwrap(),
        "--sidecar",
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    let csv = stdout(&out);
    assert!(csv.starts_with("id,slope_deg,target_m,"), "{csv}");
    assert_eq!(csv.lines().count(), 3);
    assert!(figs.join("pass_rate.png").is_file() && figs.join("pass_rate.svg").is_file());
    assert!(dir.join("run0.mcap.replay.json").is_file());
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn replay_refuses_bad_paths_with_clear_messages() {
    let dir = scratch("errors");
    let missing = dir.join("missing.mcap");
    let out = run(&["replay", missing.to_str().unwrap()]);
    assert!(!out.status.success());
    assert!(
        stderr(&out).contains("no such file or folder"),
        "{}",
        stderr(&out)
    );
    let text = dir.join("text.mcap");
    std::fs::write(&text, "hello").unwrap();
    let out = run(&["replay", text.to_str().unwrap()]);
    assert!(!out.status.success());
    assert!(
        stderr(&out).contains("is not an MCAP file"),
        "{}",
        stderr(&out)
    );
    let empty = dir.join("empty");
    std::fs::create_dir(&empty).unwrap();
    let out = run(&["replay", empty.to_str().unwrap()]);
    assert!(!out.status.success());
    assert!(
        stderr(&out).contains("holds no .mcap recordings"),
        "{}",
        stderr(&out)
    );
    let _ = std::fs::remove_dir_all(&dir);
}
