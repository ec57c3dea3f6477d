//! Replay tests on synthetic recordings.
use std::path::PathBuf;

use super::*;
use hopbench_model::hop::{forward, BrakeSpec};
use hopbench_recording::synthetic::{write_recording, SyntheticExperiment};

fn opts(model: ModelChoice) -> ReplayOptions {
    ReplayOptions {
        model,
        threads: Some(2),
        ..ReplayOptions::default()
    }
}

fn write(dir: &Path, name: &str, exps: &[SyntheticExperiment]) -> PathBuf {
    let path = dir.join(name);
    write_recording(&path, exps, 64 * 1024).expect("synthetic recording");
    path
}

/// Every experiment of a spooled report, read back.
fn experiments_of(r: &SpooledReport) -> Vec<ExperimentResult> {
    let mut all = Vec::new();
    r.for_each_experiment(|e| all.push(e)).unwrap();
    all
}

fn model_distance(omega: f64, dt: f64, slope: f64) -> f64 {
    forward(&Params::default_paper(), omega, BrakeSpec::Time(dt), slope)
        .expect("model")
        .distance_m
}

#[test]
fn synthetic_response_reproduces_the_closed_form() {
    let dir = tempfile::tempdir().unwrap();
    let p = write(
        dir.path(),
        "a.mcap",
        &[SyntheticExperiment::new("e1", 20.0, 50.0, 256.67, 0.80)],
    );
    let r = score_paths(&[p], &opts(ModelChoice::ClosedForm)).unwrap();
    let e = &r.experiments[0];
    let m = e.measurement.unwrap();
    assert!((m.omega_f_rad_s - 256.67).abs() < 1e-4, "{m:?}");
    assert!((m.brake_time_s - 0.80).abs() < 1e-9, "{m:?}");
    let expect = model_distance(m.omega_f_rad_s, m.brake_time_s, 20.0);
    assert_eq!(e.distance_m, Some(expect));
    // The measured response is the commanded one up to the f32 speed in the file.
    let commanded = model_distance(256.67, 0.80, 20.0);
    assert!((expect - commanded).abs() / commanded < 1e-6);
    let i_f = Params::default_paper().robot.flywheel_inertia_kg_m2;
    assert!((m.avg_torque_nm - i_f * m.omega_f_rad_s / 0.8).abs() < 1e-9 * m.avg_torque_nm);
    assert_eq!(m.peak_current_a, 1.5);
    assert_eq!(m.samples_lost, 0);
}

/// The paper's six example responses (tabSixExamples): the replayed distances agree
/// with the model exactly and with the paper's printed distances within 0.5 %; the
/// remaining difference is the paper's rounding of eta (all six printed values are
/// 0.3-0.5 % above the model, the same factor each time).
#[test]
fn six_examples_of_the_paper() {
    // (omega_f, dt, slope, target, printed distance)
    let cases = [
        (62.83, 0.06, 0.0, 5.0, 3.00),
        (104.51, 0.86, 10.0, 10.0, 8.29),
        (195.3, 0.30, 5.0, 30.0, 28.96),
        (207.97, 1.31, 30.0, 30.0, 32.62),
        (260.02, 0.79, 20.0, 50.0, 51.35),
        (400.13, 0.16, -15.0, 100.0, 89.59),
    ];
    let dir = tempfile::tempdir().unwrap();
    let exps: Vec<_> = cases
        .iter()
        .enumerate()
        .map(|(i, c)| SyntheticExperiment::new(&format!("ex{i}"), c.2, c.3, c.0, c.1))
        .collect();
    let p = write(dir.path(), "six.mcap", &exps);
    let r = score_paths(&[p], &opts(ModelChoice::Both)).unwrap();
    assert_eq!(r.experiments.len(), 6);
    for (e, c) in r.experiments.iter().zip(cases) {
        let d = e.distance_m.unwrap();
        let model = model_distance(c.0, c.1, c.2);
        assert!(
            (d - model).abs() / model < 1e-5,
            "{}: {d} vs model {model}",
            e.id
        );
        let off = (c.4 - d) / c.4;
        assert!(off > 0.0 && off < 0.006, "{}: {d} vs printed {}", e.id, c.4);
        let (err, verdict) = score::score(d, c.3, 0.10);
        assert_eq!(e.rel_error, Some(err));
        assert_eq!(e.verdict, verdict);
    }
    let verdicts: Vec<_> = r.experiments.iter().map(|e| e.verdict).collect();
    // 0 deg 5 m lands at 3 m (40 %), 10 deg 10 m at 8.3 m (17 %): fails; 5 deg 30 m,
    // 20 deg 50 m pass; 30 deg 30 m lands 8.3 % long: within 10 %, 1.7 % to spare.
    assert_eq!(verdicts[0], Verdict::Fail);
    assert_eq!(verdicts[1], Verdict::Fail);
    assert_eq!(verdicts[2], Verdict::Pass);
    assert_eq!(verdicts[3], Verdict::Pass);
    assert_eq!(verdicts[4], Verdict::Pass);
    assert_eq!(verdicts[5], Verdict::Fail);
    // The leverage model: the long brakes on steep slopes (20 and 30 deg, deflections
    // of about 20 and 26 deg) lift off before the brake ends, the others do not.
    let early: Vec<bool> = r
        .experiments
        .iter()
        .map(|e| e.leverage.unwrap().lifted_off_early)
        .collect();
    assert_eq!(early, [false, false, false, true, true, false]);
    for e in &r.experiments {
        let lev = e.leverage.unwrap();
        if lev.lifted_off_early {
            assert!(lev.transfer_fraction < 0.99, "{lev:?}");
            assert!(e.reason.as_deref().unwrap().contains("lift-off"));
        } else {
            assert!(lev.transfer_fraction > 0.99, "{lev:?}");
        }
    }
}

#[test]
fn leverage_converges_to_the_closed_form_as_the_brake_shortens() {
    let dir = tempfile::tempdir().unwrap();
    let dts = [0.4, 0.1, 0.02, 0.005];
    let exps: Vec<_> = dts
        .iter()
        .map(|dt| SyntheticExperiment::new(&format!("dt{dt}"), 0.0, 50.0, 300.0, *dt))
        .collect();
    let p = write(dir.path(), "conv.mcap", &exps);
    let r = score_paths(&[p], &opts(ModelChoice::Both)).unwrap();
    let gaps: Vec<f64> = r
        .experiments
        .iter()
        .map(|e| (e.models_apart_m().unwrap() / e.closed_form.unwrap().distance_m).abs())
        .collect();
    for w in gaps.windows(2) {
        assert!(w[1] < w[0], "not converging: {gaps:?}");
    }
    assert!(gaps[3] < 2e-3, "{gaps:?}");
    let ideal = model_distance(300.0, 0.0, 0.0);
    let lev = r.experiments[3].leverage.unwrap().landing.distance_m;
    assert!((lev - ideal).abs() / ideal < 3e-3, "{lev} vs {ideal}");
}

#[test]
fn a_gap_in_the_brake_window_is_invalid_and_one_in_the_hold_is_not() {
    let dir = tempfile::tempdir().unwrap();
    let mut in_brake = SyntheticExperiment::new("gap_brake", 10.0, 30.0, 200.0, 0.3);
    in_brake.dropped.push(300..303); // hold is 200 ticks: these are in the brake
    let mut in_hold = SyntheticExperiment::new("gap_hold", 10.0, 30.0, 200.0, 0.3);
    in_hold.dropped.push(50..60);
    let p = write(dir.path(), "gaps.mcap", &[in_brake, in_hold]);
    let r = score_paths(&[p], &opts(ModelChoice::ClosedForm)).unwrap();
    assert_eq!(r.experiments[0].verdict, Verdict::Invalid);
    assert_eq!(r.experiments[0].distance_m, None);
    let why = r.experiments[0].reason.as_deref().unwrap();
    assert!(why.contains("3 samples lost in the brake window"), "{why}");
    assert_ne!(r.experiments[1].verdict, Verdict::Invalid);
    assert_eq!(r.summary[0].invalid, 1);
    assert_eq!(r.summary[0].n, 1);
}

#[test]
fn a_truncated_recording_keeps_its_complete_experiments_and_says_what_it_skipped() {
    let dir = tempfile::tempdir().unwrap();
    let exps: Vec<_> = (0..3)
        .map(|k| SyntheticExperiment::new(&format!("t{k}"), 5.0, 30.0, 198.76, 0.26))
        .collect();
    let full = write(dir.path(), "full.mcap", &exps);
    let bytes = std::fs::read(&full).unwrap();
    // Cut inside the last experiment's chunk: a writer killed mid-experiment.
    let cut_at = bytes.len() * 5 / 6;
    let cut = dir.path().join("cut.mcap");
    std::fs::write(&cut, &bytes[..cut_at]).unwrap();
    let r = score_paths(&[cut], &opts(ModelChoice::ClosedForm)).unwrap();
    let t = r.files[0]
        .stats
        .truncation
        .as_ref()
        .expect("truncation reported");
    assert!(t.skipped_bytes > 0 && t.last_good_offset + t.skipped_bytes == cut_at as u64);
    let scored: Vec<_> = r
        .experiments
        .iter()
        .filter(|e| e.verdict != Verdict::Invalid)
        .map(|e| e.id.as_str())
        .collect();
    assert_eq!(&scored[..2], ["t0", "t1"]);
    assert!(r.render_table().contains("truncated"));
    // The complete file reads without a truncation.
    let r = score_paths(&[full], &opts(ModelChoice::ClosedForm)).unwrap();
    assert!(r.files[0].stats.truncation.is_none());
    assert_eq!(r.count(Verdict::Pass), 3);
}

#[test]
fn bad_paths_are_refused_with_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("nope.mcap");
    let e = score_paths(&[missing], &ReplayOptions::default()).unwrap_err();
    assert!(e.to_string().starts_with("no such file or folder"), "{e}");
    let empty = dir.path().join("empty");
    std::fs::create_dir(&empty).unwrap();
    let e = score_paths(&[empty], &ReplayOptions::default()).unwrap_err();
    assert!(e.to_string().contains("holds no .mcap recordings"), "{e}");
    let text = dir.path().join("notes.mcap");
    std::fs::write(&text, "not a recording").unwrap();
    // A file that is not MCAP is not scored, and named with why.
    let r = score_paths(std::slice::from_ref(&text), &ReplayOptions::default()).unwrap();
    assert_eq!(r.unreadable.len(), 1);
    assert_eq!(r.unreadable[0].path, text);
    assert!(
        r.unreadable[0].error.contains("is not an MCAP file"),
        "{r:?}"
    );
    let e = score_paths(&[], &ReplayOptions::default()).unwrap_err();
    assert!(matches!(e, ReplayError::NoPaths));
    let bad = ReplayOptions {
        tolerance: 1.5,
        ..ReplayOptions::default()
    };
    let e = score_paths(&[dir.path().to_path_buf()], &bad).unwrap_err();
    assert!(e.to_string().contains("tolerance"), "{e}");
}

#[test]
fn verdict_bands() {
    assert_eq!(score::score(100.0, 100.0, 0.1).1, Verdict::Pass);
    assert_eq!(score::score(108.9, 100.0, 0.1).1, Verdict::Pass);
    assert_eq!(score::score(109.5, 100.0, 0.1).1, Verdict::Marginal);
    assert_eq!(score::score(90.5, 100.0, 0.1).1, Verdict::Marginal);
    assert_eq!(score::score(110.5, 100.0, 0.1).1, Verdict::Fail);
    assert_eq!(score::score(f64::NAN, 100.0, 0.1).1, Verdict::Invalid);
}

#[test]
fn summary_json_and_csv_of_a_campaign_folder() {
    let dir = tempfile::tempdir().unwrap();
    for f in 0..3 {
        let exps: Vec<_> = (0..2)
            .map(|k| {
                SyntheticExperiment::new(
                    &format!("f{f}k{k}"),
                    0.0,
                    50.0,
                    256.0 + 4.0 * k as f64,
                    0.0,
                )
            })
            .collect();
        write(dir.path(), &format!("r{f}.mcap"), &exps);
    }
    let r = score_paths(&[dir.path().to_path_buf()], &opts(ModelChoice::ClosedForm)).unwrap();
    assert_eq!(r.experiments.len(), 6);
    let d: Vec<f64> = r
        .experiments
        .iter()
        .map(|e| e.distance_m.unwrap())
        .collect();
    let mean = d.iter().sum::<f64>() / 6.0;
    let std = (d.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / 5.0).sqrt();
    let s = &r.summary[0];
    assert_eq!(s.n, 6);
    assert!((s.mean_m.unwrap() - mean).abs() < 1e-9);
    assert!((s.std_m.unwrap() - std).abs() < 1e-9);
    let j = r.to_json();
    let keys = |v: &serde_json::Value| {
        let mut k: Vec<String> = v.as_object().unwrap().keys().cloned().collect();
        k.sort();
        k
    };
    assert_eq!(
        keys(&j["experiments"][0]),
        [
            "brake_time_s",
            "brake_time_vs_plan",
            "distance_m",
            "id",
            "omega_f_rad_s",
            "omega_f_source",
            "planned_brake_time_s",
            "rel_error",
            "settle",
            "settle_timeout",
            "slope_deg",
            "target_m",
            "tracking_peak_rad_s",
            "tracking_rms_rad_s",
            "verdict"
        ]
    );
    assert_eq!(
        keys(&j["summary"][0]),
        [
            "brake_time_vs_plan",
            "invalid",
            "mean_m",
            "n",
            "pass_rate",
            "rel_error",
            "settle_timeouts",
            "slope_deg",
            "std_m",
            "target_m",
            "tracking_peak_rad_s",
            "tracking_rms_rad_s"
        ]
    );
    let csv = r.to_csv();
    assert_eq!(csv.lines().count(), 7);
    assert!(csv.starts_with(
        "id,slope_deg,target_m,omega_f_rad_s,brake_time_s,distance_m,rel_error,verdict,\
         planned_brake_time_s,brake_time_vs_plan,tracking_rms_rad_s,tracking_peak_rad_s,settle,\
         settle_timeout\n"
    ));
    let table = r.render_table();
    assert!(table.contains("Surface slope beta = 0 deg"), "{table}");
}

#[test]
fn plots_and_sidecars_are_written() {
    let dir = tempfile::tempdir().unwrap();
    let p = write(
        dir.path(),
        "p.mcap",
        &[
            SyntheticExperiment::new("a", 20.0, 50.0, 256.67, 0.8),
            SyntheticExperiment::new("b", 0.0, 5.0, 81.16, 0.0),
        ],
    );
    let options = ReplayOptions {
        keep_traces: true,
        ..opts(ModelChoice::Both)
    };
    let r = score_paths(std::slice::from_ref(&p), &options).unwrap();
    let out = dir.path().join("fig");
    let files = plots::write_plots(&r, &options, &out).unwrap();
    // 2 braking responses, 2 groups, 1 heat map; each PNG and SVG.
    assert_eq!(files.len(), 10);
    for f in &files {
        assert!(
            std::fs::metadata(f).unwrap().len() > 1000,
            "{}",
            f.display()
        );
    }
    let written = sidecar::write_sidecars(&r, &options.params).unwrap();
    assert_eq!(written, [sidecar::sidecar_path(&p)]);
    let doc: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&written[0]).unwrap()).unwrap();
    assert_eq!(doc["model"], "both");
    assert_eq!(doc["tolerance"], 0.10);
    assert_eq!(doc["experiments"].as_array().unwrap().len(), 2);
    assert!(doc["hopbench_version"].is_string());
}

#[test]
fn an_unwritable_figure_names_its_file_and_keeps_the_cause() {
    let dir = tempfile::tempdir().unwrap();
    let p = write(
        dir.path(),
        "p.mcap",
        &[SyntheticExperiment::new("a", 20.0, 50.0, 256.67, 0.8)],
    );
    let options = ReplayOptions {
        keep_traces: true,
        ..opts(ModelChoice::ClosedForm)
    };
    let r = score_paths(std::slice::from_ref(&p), &options).unwrap();
    // The folder is a file.
    let taken = dir.path().join("taken");
    std::fs::write(&taken, b"").unwrap();
    match plots::write_plots(&r, &options, &taken) {
        Err(ReplayError::Write {
            path,
            source: OutputError::Io(_),
        }) => assert_eq!(path, taken),
        other => panic!("expected an I/O error, got {other:?}"),
    }
    // A figure's file name is taken by a folder: the backend's error is the source.
    let out = dir.path().join("fig");
    std::fs::create_dir_all(out.join("pass_rate.png")).unwrap();
    match plots::write_plots(&r, &options, &out) {
        Err(e @ ReplayError::Write { .. }) => {
            assert!(
                e.to_string().starts_with(&format!(
                    "cannot write {}",
                    out.join("pass_rate.png").display()
                )),
                "{e}"
            );
            assert!(matches!(
                e,
                ReplayError::Write {
                    source: OutputError::Draw(_),
                    ..
                }
            ));
            assert!(std::error::Error::source(&e).is_some());
        }
        other => panic!("expected a drawing error, got {other:?}"),
    }
}

#[test]
fn settle_timeouts_and_tracking_are_counted_per_slope_and_target() {
    use hopbench_recording::measurement::Settle;
    let dir = tempfile::tempdir().unwrap();
    let exps: Vec<SyntheticExperiment> =
        [Settle::Timeout, Settle::Settled, Settle::TimeoutInferred]
            .into_iter()
            .enumerate()
            .map(|(i, settle)| SyntheticExperiment {
                settle,
                planned_brake_time_s: (i == 0).then_some(0.4),
                ..SyntheticExperiment::new(&format!("e{i}"), 20.0, 50.0, 256.67, 0.80)
            })
            .collect();
    let p = write(dir.path(), "a.mcap", &exps);
    let r = score_paths(&[p], &opts(ModelChoice::ClosedForm)).unwrap();
    let settles: Vec<Settle> = r.experiments.iter().map(|e| e.settle).collect();
    assert_eq!(
        settles,
        [Settle::Timeout, Settle::Settled, Settle::TimeoutInferred]
    );
    assert_eq!(r.settle_timeouts(), 2);
    let row = &r.summary[0];
    assert_eq!(row.settle_timeouts, 2);
    // The synthetic brake follows its reference exactly.
    assert_eq!(row.tracking_rms_rad_s, Some(0.0));
    assert_eq!(row.tracking_peak_rad_s, Some(0.0));
    // e0 planned 0.4 s and took 0.8 s (+100 %); the others planned their 0.8 s ramp.
    let vs = row.brake_time_vs_plan.unwrap();
    assert!((vs - 1.0 / 3.0).abs() < 1e-6, "{vs}");
    let v = r.to_json();
    assert_eq!(v["summary"][0]["settle_timeouts"], 2);
    assert_eq!(v["overall"]["settle_timeouts"], 2);
    assert_eq!(v["experiments"][0]["settle"], "timeout");
    assert_eq!(v["experiments"][2]["settle"], "timeout_inferred");
    assert_eq!(v["experiments"][2]["settle_timeout"], true);
    assert_eq!(v["experiments"][1]["settle_timeout"], false);
    assert_eq!(v["experiments"][0]["planned_brake_time_s"], 0.4);
    let table = r.render_table();
    assert!(table.contains("timeout*"), "{table}");
    assert!(table.contains("2 settle timeouts"), "{table}");
    let csv = r.summary_csv();
    assert!(csv
        .lines()
        .next()
        .unwrap()
        .ends_with("settle_timeouts,tracking_rms_rad_s,tracking_peak_rad_s,brake_time_vs_plan"));
    assert!(csv.lines().nth(1).unwrap().contains(",2,0,0,"), "{csv}");
}

#[test]
fn a_known_replay_stands_for_its_file_only_while_the_file_is_unchanged() {
    let dir = tempfile::tempdir().unwrap();
    let a = write(
        dir.path(),
        "a.mcap",
        &[SyntheticExperiment::new("a", 20.0, 50.0, 256.67, 0.80)],
    );
    write(
        dir.path(),
        "b.mcap",
        &[SyntheticExperiment::new("b", 10.0, 30.0, 200.0, 0.50)],
    );
    let o = opts(ModelChoice::ClosedForm);
    let fresh = score_paths(&[dir.path().to_path_buf()], &o).unwrap();
    // With a's replay known, the report is the same as the fresh replay.
    let known = |path: &Path| {
        std::collections::HashMap::from([(path.to_path_buf(), score_file_kept(path, &o).unwrap())])
    };
    let reused = score_paths_known(&[dir.path().to_path_buf()], &o, known(&a)).unwrap();
    assert_eq!(experiments_of(&reused), fresh.experiments);
    let mut files = Vec::new();
    reused.for_each_file(|f| files.push(f)).unwrap();
    let fresh_files: Vec<_> = fresh
        .files
        .iter()
        .map(|f| (&f.stats, f.orphan_samples, f.experiments_read))
        .collect();
    let reused_files: Vec<_> = files
        .iter()
        .map(|f| (&f.stats, f.orphan_samples, f.experiments_read))
        .collect();
    assert_eq!(reused_files, fresh_files);
    // The known replay is what is used: the file is not read again.
    let mut kept = known(&a);
    let k = kept.get_mut(&a).unwrap();
    k.result.experiments[0].id = "from the known replay".into();
    let used = score_paths_known(&[dir.path().to_path_buf()], &o, kept.clone()).unwrap();
    let used = experiments_of(&used);
    assert_eq!(used[0].id, "from the known replay");
    assert_eq!(used[1].id, "b", "b is read");
    // Once the file changed, it is read again.
    write(
        dir.path(),
        "a.mcap",
        &[
            SyntheticExperiment::new("a2", 20.0, 50.0, 256.67, 0.80),
            SyntheticExperiment::new("a3", 20.0, 50.0, 250.0, 0.80),
        ],
    );
    let reread = experiments_of(&score_paths_known(&[dir.path().to_path_buf()], &o, kept).unwrap());
    let ids: Vec<&str> = reread.iter().map(|e| e.id.as_str()).collect();
    assert_eq!(ids, ["a2", "a3", "b"]);
}

#[test]
fn the_speed_at_brake_start_is_reported_against_its_target_per_distance() {
    let dir = tempfile::tempdir().unwrap();
    let exps: Vec<SyntheticExperiment> = (0..4)
        .map(|i| {
            let target = if i < 3 { 10.0 } else { 50.0 };
            SyntheticExperiment::new(&format!("e{i}"), 0.0, target, 200.0, 0.3)
        })
        .collect();
    let p = write(dir.path(), "a.mcap", &exps);
    let mut r = score_paths(&[p], &opts(ModelChoice::ClosedForm)).unwrap();
    let reached: Vec<f64> = r
        .experiments
        .iter()
        .map(|e| e.measurement.unwrap().omega_f_rad_s)
        .collect();
    // Commanded speeds around what was reached: +0.5 %, -2 % and exactly, at 10 m;
    // +1.5 % at 50 m.
    for (e, f) in r.experiments.iter_mut().zip([1.005, 0.98, 1.0, 1.015]) {
        let w = e.measurement.unwrap().omega_f_rad_s;
        e.omega_target_rad_s = w / f;
    }
    let rows = r.speed_at_brake_start();
    assert_eq!(rows.len(), 2, "{rows:?}");
    assert_eq!((rows[0].target_m, rows[0].n), (10.0, 3));
    assert!((rows[0].within - 2.0 / 3.0).abs() < 1e-12, "{rows:?}");
    assert!((rows[0].worst_deviation + 0.02).abs() < 1e-9, "{rows:?}");
    assert!(
        (rows[0].mean_deviation - (0.005 - 0.02) / 3.0).abs() < 1e-9,
        "{rows:?}"
    );
    assert_eq!(
        (rows[1].target_m, rows[1].n, rows[1].within),
        (50.0, 1, 0.0)
    );
    assert!((rows[1].worst_deviation - 0.015).abs() < 1e-9);
    assert!(reached.iter().all(|w| *w > 0.0));
    let v = r.to_json();
    assert_eq!(v["speed_at_brake_start"][0]["n"], 3);
    assert_eq!(v["speed_at_brake_start"][1]["target_m"], 50.0);
    // What is measured is named: the hold's mean over its last 25 ms.
    assert_eq!(v["speed_at_brake_start"][0]["hold_window_s"], 0.025);
    assert_eq!(v["speed_at_brake_start"][0]["first_brake_sample"], 0);
    assert_eq!(v["experiments"][0]["omega_f_source"], "hold_mean");
    let table = r.render_table();
    assert!(
        table.contains(
            "speed at brake start (mean over the last 25 ms of hold) within 1 % of its target"
        ),
        "{table}"
    );
    assert!(
        table.contains("10 m: 2 of 3 (66.7 %), worst -2.00 %"),
        "{table}"
    );
}

#[test]
fn kept_replays_read_back_exactly_and_a_replay_that_cannot_be_kept_drops_them_all() {
    let dir = tempfile::tempdir().unwrap();
    let a = write(
        dir.path(),
        "a.mcap",
        &[
            SyntheticExperiment::new("a1", 20.0, 50.0, 256.67, 0.80),
            SyntheticExperiment::new("a2", 10.0, 30.0, 200.0, 0.50),
        ],
    );
    let b = write(
        dir.path(),
        "b.mcap",
        &[SyntheticExperiment::new("b", -10.0, 70.0, 300.0, 0.60)],
    );
    let o = opts(ModelChoice::Both);
    let scored_a = score_file_kept(&a, &o).unwrap();
    let scored_b = score_file_kept(&b, &o).unwrap();
    assert!(scored_a.result().experiments[0].leverage.is_some());
    let mut kept = KeptReplays::new();
    assert!(kept.is_empty());
    assert!(kept.keep(&a, &scored_a));
    assert!(kept.keep(&b, &scored_b));
    assert_eq!(kept.len(), 2);
    let known = kept.into_known();
    assert_eq!(known.len(), 2);
    assert_eq!(known.get(&a).unwrap(), scored_a);
    assert_eq!(known.get(&b).unwrap(), scored_b);
    assert_eq!(known.get(&dir.path().join("c.mcap")), None);
    // Nothing kept: nothing known, and every file is read.
    assert!(KeptReplays::new().into_known().is_empty());

    // A path serde cannot write (not UTF-8) is not kept, and nothing else is used.
    use std::os::unix::ffi::OsStrExt;
    let odd = dir.path().join(std::ffi::OsStr::from_bytes(b"\xff.mcap"));
    let mut kept = KeptReplays::new();
    assert!(kept.keep(&a, &scored_a));
    assert!(!kept.keep(&odd, &scored_b));
    assert!(!kept.keep(&b, &scored_b), "none kept after a failure");
    assert_eq!(kept.len(), 1);
    assert!(kept.into_known().is_empty());
}

#[test]
fn files_handed_out_largest_first_are_reported_in_path_order_on_any_thread_count() {
    let dir = tempfile::tempdir().unwrap();
    // Sizes that do not follow the names: the largest file is in the middle.
    for (name, n) in [("a.mcap", 1), ("b.mcap", 4), ("c.mcap", 2), ("d.mcap", 6)] {
        let exps: Vec<SyntheticExperiment> = (0..n)
            .map(|k| SyntheticExperiment::new(&format!("{name}-{k}"), 10.0, 30.0, 200.0, 0.5))
            .collect();
        let path = dir.path().join(name);
        // Small chunks for the small files, 1 MiB ones for the others: each thread's
        // chunk buffer, kept from file to file, serves both.
        let chunk = if n < 3 { 16 * 1024 } else { 1 << 20 };
        write_recording(&path, &exps, chunk).unwrap();
    }
    let with = |threads| {
        let o = ReplayOptions {
            threads: Some(threads),
            ..ReplayOptions::default()
        };
        score_paths(&[dir.path().to_path_buf()], &o).unwrap()
    };
    let one = with(1);
    let ids: Vec<&str> = one.experiments.iter().map(|e| e.id.as_str()).collect();
    let mut sorted = ids.clone();
    sorted.sort();
    assert_eq!(ids, sorted, "path order, then file order");
    assert_eq!(ids.len(), 13);
    // The report holds each experiment once, without slack: the files' own lists
    // were freed as they were moved.
    assert_eq!(one.experiments.capacity(), 13);
    assert!(one.files.iter().all(|f| f.experiments.capacity() == 0));
    for threads in [2, 3, 8] {
        let r = with(threads);
        assert_eq!(r, one, "{threads} threads");
        assert_eq!(r.render_table(), one.render_table());
    }
    // Each file read alone on a fresh thread gives what the shared pass gave.
    for f in &one.files {
        let path = f.stats.path.clone();
        let alone =
            std::thread::spawn(move || score_file(&path, &ReplayOptions::default()).unwrap().stats)
                .join()
                .unwrap();
        assert_eq!(&alone, &f.stats);
    }
}
