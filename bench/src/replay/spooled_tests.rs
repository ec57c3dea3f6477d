//! The spooled report against the report built in memory: the same bytes of text,
//! JSON and CSV for the same folder.
use std::path::PathBuf;

use super::*;
use hopbench_recording::measurement::Settle;
use hopbench_recording::synthetic::{write_recording, SyntheticExperiment};

fn opts(model: ModelChoice, threads: usize) -> ReplayOptions {
    ReplayOptions {
        model,
        threads: Some(threads),
        ..ReplayOptions::default()
    }
}

/// Every output of the two reports, compared to the byte.
fn assert_same(spooled: &SpooledReport, memory: &Report) {
    let mut experiments = Vec::new();
    spooled
        .for_each_experiment(|e| experiments.push(e))
        .unwrap();
    assert_eq!(experiments, memory.experiments);
    assert_eq!(spooled.summary, memory.summary);
    assert_eq!(
        spooled.speed_at_brake_start(),
        memory.speed_at_brake_start()
    );
    assert_eq!(spooled.render_table(), memory.render_table());
    assert_eq!(
        report::PrettyJson(spooled.json()).to_string(),
        serde_json::to_string_pretty(&memory.to_json()).unwrap()
    );
    assert_eq!(spooled.to_json().unwrap(), memory.to_json());
    assert_eq!(spooled.csv().to_string(), memory.to_csv());
    assert_eq!(spooled.summary_csv(), memory.summary_csv());
    assert_eq!(spooled.file_notes().unwrap(), memory.file_notes());
    assert_eq!(spooled.unreadable, memory.unreadable);
    assert_eq!(spooled.files(), memory.files.len());
    assert_eq!(spooled.experiments(), memory.experiments.len());
    assert_eq!(spooled.telemetry_samples(), memory.telemetry_samples());
    assert_eq!(spooled.settle_timeouts(), memory.settle_timeouts());
    assert_eq!(spooled.overall_pass_rate(), memory.overall_pass_rate());
    for v in [
        Verdict::Pass,
        Verdict::Marginal,
        Verdict::Fail,
        Verdict::Invalid,
    ] {
        assert_eq!(spooled.count(v), memory.count(v), "{v:?}");
    }
}

/// A campaign-like folder: four slopes and two targets over 31 files of 10
/// experiments (more rows than one table batch), speeds off their target, settle
/// timeouts recorded and inferred, planned braking times, a retried experiment (an
/// invalid attempt, then a valid one), an invalid recording, a truncated one, an
/// unreadable one, one of another tool's files' kind (no experiment), a not-a-hop
/// experiment and a late row wider than every row before it.
fn campaign_folder(dir: &Path) {
    let slopes = [20.0, 10.0, 0.0, -10.0];
    let targets = [30.0, 50.0];
    for f in 0..31 {
        let exps: Vec<SyntheticExperiment> = (0..10)
            .map(|k| {
                let i = f * 10 + k;
                let (slope, target) = (slopes[i % 4], targets[(i / 4) % 2]);
                let omega = 200.0 + (i % 7) as f64 * 9.0;
                let mut e =
                    SyntheticExperiment::new(&format!("e{i:03}"), slope, target, omega, 0.3);
                e.settle = [Settle::Settled, Settle::Timeout, Settle::TimeoutInferred][i % 3];
                e.planned_brake_time_s = (i % 5 == 0).then_some(0.25);
                e
            })
            .collect();
        write_recording(&dir.join(format!("r{f:02}.mcap")), &exps, 64 * 1024).unwrap();
    }
    // The retry: attempt 1 lost samples in its brake window, attempt 2 did not.
    let mut first = SyntheticExperiment::new("retried", 10.0, 30.0, 220.0, 0.3);
    first.dropped.push(300..303);
    write_recording(&dir.join("s-retried.1.mcap"), &[first], 64 * 1024).unwrap();
    let second = SyntheticExperiment::new("retried", 10.0, 30.0, 221.0, 0.3);
    write_recording(&dir.join("s-retried.2.mcap"), &[second], 64 * 1024).unwrap();
    // Invalid: a gap in the brake window.
    let mut gap = SyntheticExperiment::new("gap", 0.0, 50.0, 210.0, 0.3);
    gap.dropped.push(250..260);
    write_recording(&dir.join("t-invalid.mcap"), &[gap], 64 * 1024).unwrap();
    // Damaged: cut inside its last experiment.
    let exps: Vec<_> = (0..3)
        .map(|k| SyntheticExperiment::new(&format!("cut{k}"), 20.0, 50.0, 240.0, 0.26))
        .collect();
    let whole = dir.join("u-whole.tmp");
    write_recording(&whole, &exps, 16 * 1024).unwrap();
    let bytes = std::fs::read(&whole).unwrap();
    std::fs::write(dir.join("u-damaged.mcap"), &bytes[..bytes.len() * 5 / 6]).unwrap();
    std::fs::remove_file(whole).unwrap();
    std::fs::write(dir.join("v-unreadable.mcap"), b"not a recording").unwrap();
    // Not a hop, and the widest id and note of the folder, last.
    let odd = SyntheticExperiment {
        slope_deg: None,
        target_m: None,
        ..SyntheticExperiment::new(
            "w-an-experiment-id-wider-than-any-before-it",
            0.0,
            0.0,
            150.0,
            0.2,
        )
    };
    write_recording(&dir.join("w-not-a-hop.mcap"), &[odd], 64 * 1024).unwrap();
}

#[test]
fn the_spooled_report_is_the_in_memory_report_to_the_byte() {
    let dir = tempfile::tempdir().unwrap();
    campaign_folder(dir.path());
    let folder = [dir.path().to_path_buf()];
    for model in [ModelChoice::ClosedForm, ModelChoice::Both] {
        let memory = score_paths(&folder, &opts(model, 2)).unwrap();
        // The folder has what the test says it has.
        assert!(
            memory.experiments.len() > 300,
            "{}",
            memory.experiments.len()
        );
        assert_eq!(memory.summary.len(), 8);
        assert_eq!(memory.unreadable.len(), 1);
        assert!(memory.count(Verdict::Invalid) >= 3);
        assert!(memory.settle_timeouts() > 0);
        assert!(memory.files.iter().any(|f| f.stats.truncation.is_some()));
        let table = memory.render_table();
        assert!(
            table.contains("timeout*") && table.contains("truncated"),
            "{table}"
        );
        for threads in [1, 3] {
            let spooled = score_paths_spooled(&folder, &opts(model, threads)).unwrap();
            assert_same(&spooled, &memory);
        }
    }
}

#[test]
fn a_report_without_experiments_is_the_same_too() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("a.mcap"), b"not a recording").unwrap();
    let folder = [dir.path().to_path_buf()];
    let o = opts(ModelChoice::ClosedForm, 1);
    let memory = score_paths(&folder, &o).unwrap();
    let spooled = score_paths_spooled(&folder, &o).unwrap();
    assert_eq!(spooled.experiments(), 0);
    assert_eq!(spooled.files(), 0);
    assert_same(&spooled, &memory);
}

#[test]
fn the_spooled_replay_refuses_what_the_in_memory_one_refuses() {
    let dir = tempfile::tempdir().unwrap();
    let missing: PathBuf = dir.path().join("nope.mcap");
    let e = score_paths_spooled(&[missing], &ReplayOptions::default()).unwrap_err();
    assert!(matches!(e, ReplayError::Missing { .. }), "{e}");
    let e = score_paths_spooled(&[], &ReplayOptions::default()).unwrap_err();
    assert!(matches!(e, ReplayError::NoPaths), "{e}");
    let bad = ReplayOptions {
        tolerance: 1.5,
        ..ReplayOptions::default()
    };
    let e = score_paths_spooled(&[dir.path().to_path_buf()], &bad).unwrap_err();
    assert!(matches!(e, ReplayError::BadTolerance(_)), "{e}");
}
