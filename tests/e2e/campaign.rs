//! Campaigns and traverses against the mock device: recordings, report, resume
//! after SIGKILL, refusal of bad campaign files.
use sha2::Digest;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::time::{Duration, Instant};

use serde_json::Value;

use crate::common::{hopbench, run, scratch_dir, stderr, stdout};

fn campaigns_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("..")
        .join("bench")
        .join("campaigns")
}

fn json(out: &std::process::Output) -> Value {
    serde_json::from_str(&stdout(out)).unwrap_or_else(|e| {
        panic!(
            "not JSON ({e}):\nstdout: {}\nstderr: {}",
            stdout(out),
            stderr(out)
        )
    })
}

fn journal(dir: &Path) -> Vec<Value> {
    std::fs::read_to_string(dir.join("journal.jsonl"))
        .expect("journal")
        .lines()
        .map(|l| serde_json::from_str(l).expect("journal line"))
        .collect()
}

fn replay_json(dir: &Path) -> Value {
    let out = run(&["replay", dir.to_str().unwrap(), "--json"]);
    assert!(out.status.success(), "replay failed: {}", stderr(&out));
    json(&out)
}

#[test]
fn quick_campaign_records_every_experiment_and_reports_like_replay() {
    let dir = scratch_dir("campaign-quick");
    let out_dir = dir.join("out");
    let quick = campaigns_dir().join("quick.toml");
    let started = Instant::now();
    let out = run(&[
        "campaign",
        "run",
        quick.to_str().unwrap(),
        "--device",
        "mock",
        "--out",
        out_dir.to_str().unwrap(),
        "--json",
    ]);
    let wall = started.elapsed();
    assert!(out.status.success(), "campaign failed: {}", stderr(&out));
    let v = json(&out);
    let planned: Vec<String> = v["plan"]["experiments"]
        .as_array()
        .expect("plan experiments")
        .iter()
        .map(|e| e["id"].as_str().unwrap().to_string())
        .collect();
    assert!(!planned.is_empty());
    // One valid recording per planned experiment.
    for id in &planned {
        let file = out_dir.join(format!("{id}.mcap"));
        assert!(file.is_file(), "missing recording {}", file.display());
    }
    let report = &v["report"];
    let rows = report["experiments"].as_array().expect("report rows");
    let mut by_id: BTreeMap<&str, Vec<&Value>> = BTreeMap::new();
    for r in rows {
        by_id.entry(r["id"].as_str().unwrap()).or_default().push(r);
    }
    for id in &planned {
        let attempts = &by_id[id.as_str()];
        let last = attempts.last().unwrap();
        assert_ne!(last["verdict"], "invalid", "{id} has no valid recording");
        assert!(last["distance_m"].as_f64().unwrap() > 0.0);
    }
    // The campaign, robot file and plan are stored beside the recordings.
    for f in ["campaign.toml", "robot.toml", "plan.json", "journal.jsonl"] {
        assert!(out_dir.join(f).is_file(), "{f} missing");
    }
    // The printed report is replay's on the same folder, whole: the rows, the
    // summary and each file's read statistics (the campaign scored each attempt from
    // what its recorder measured, not by reading the file).
    let replayed = replay_json(&out_dir);
    assert_eq!(report["experiments"], replayed["experiments"]);
    assert_eq!(report["summary"], replayed["summary"]);
    assert_eq!(report["files"], replayed["files"]);
    assert_eq!(report, &replayed);
    // Journal: one line per recording, with its checksum.
    let entries: Vec<Value> = journal(&out_dir)
        .into_iter()
        .filter(|e| e["kind"] == "experiment")
        .collect();
    assert_eq!(entries.len(), rows.len());
    for e in &entries {
        // Computed as the file was written: the SHA-256 of its bytes.
        let bytes = std::fs::read(out_dir.join(e["file"].as_str().unwrap())).unwrap();
        let sha: String = sha2::Sha256::digest(&bytes)
            .iter()
            .map(|b| format!("{b:02x}"))
            .collect();
        assert_eq!(e["sha256"].as_str().unwrap(), sha);
    }
    // A second run into the same folder is refused (it would mix campaigns).
    let again = run(&[
        "campaign",
        "run",
        quick.to_str().unwrap(),
        "--device",
        "mock",
        "--out",
        out_dir.to_str().unwrap(),
    ]);
    assert!(!again.status.success());
    assert!(stderr(&again).contains("--resume"), "{}", stderr(&again));
    eprintln!("quick campaign: {:.2} s wall", wall.as_secs_f64());
}

const SMALL: &str = r#"
name = "small"
slopes_deg = [-10, 0, 10, 20]
distances_m = [10, 30]
repetitions = 2
order = "shuffled"
seed = 42
infeasible = "skip"
[spin_up]
ramp_rad_s2 = 2000
hold_s = 0.05
settle_tolerance_rad_s = 2
[telemetry]
decimation = 1
"#;

fn scored(v: &Value) -> Vec<(String, String, String)> {
    let mut rows: Vec<(String, String, String)> = v["experiments"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| {
            (
                r["id"].as_str().unwrap().to_string(),
                r["distance_m"].to_string(),
                r["verdict"].to_string(),
            )
        })
        .collect();
    rows.sort();
    rows
}

#[test]
fn campaign_killed_mid_run_resumes_to_the_same_results() {
    let dir = scratch_dir("campaign-resume");
    let file = dir.join("small.toml");
    std::fs::write(&file, SMALL).unwrap();
    let whole = dir.join("whole");
    let cut = dir.join("cut");

    let out = run(&[
        "campaign",
        "run",
        file.to_str().unwrap(),
        "--device",
        "mock",
        "--out",
        whole.to_str().unwrap(),
        "--json",
    ]);
    assert!(out.status.success(), "{}", stderr(&out));

    // Same campaign, killed with SIGKILL once two experiments are journaled.
    let mut child = hopbench()
        .args([
            "campaign",
            "run",
            file.to_str().unwrap(),
            "--device",
            "mock",
            "--workers",
            "1",
            "--out",
            cut.to_str().unwrap(),
            "--json",
        ])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        let n = std::fs::read_to_string(cut.join("journal.jsonl"))
            .map(|t| t.lines().filter(|l| l.contains("\"experiment\"")).count())
            .unwrap_or(0);
        if n >= 2 {
            break;
        }
        assert!(
            child.try_wait().unwrap().is_none(),
            "campaign ended before it could be killed"
        );
        assert!(Instant::now() < deadline, "no progress in the journal");
        std::thread::sleep(Duration::from_millis(5));
    }
    assert!(
        child.try_wait().unwrap().is_none(),
        "campaign finished before the kill"
    );
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();
    let before: Vec<Value> = journal(&cut)
        .into_iter()
        .filter(|e| e["kind"] == "experiment")
        .collect();
    assert!(before.len() < 16, "the kill came too late to test a resume");

    let out = run(&[
        "campaign",
        "run",
        file.to_str().unwrap(),
        "--device",
        "mock",
        "--out",
        cut.to_str().unwrap(),
        "--resume",
        "--json",
    ]);
    assert!(out.status.success(), "resume failed: {}", stderr(&out));

    // Nothing finished before the kill was redone or lost.
    let after: Vec<Value> = journal(&cut)
        .into_iter()
        .filter(|e| e["kind"] == "experiment")
        .collect();
    for b in &before {
        let same: Vec<&Value> = after
            .iter()
            .filter(|a| a["id"] == b["id"] && a["attempt"] == b["attempt"])
            .collect();
        assert_eq!(same.len(), 1, "{} was redone or lost", b["id"]);
        assert_eq!(same[0]["sha256"], b["sha256"]);
    }
    let mut first_attempts: Vec<&str> = after
        .iter()
        .filter(|a| a["attempt"] == 1)
        .map(|a| a["id"].as_str().unwrap())
        .collect();
    first_attempts.sort();
    let n = first_attempts.len();
    first_attempts.dedup();
    assert_eq!(first_attempts.len(), n, "an experiment ran twice");
    assert_eq!(n, 16);
    // No stale partial file is left.
    for entry in std::fs::read_dir(&cut).unwrap() {
        let name = entry.unwrap().file_name().into_string().unwrap();
        assert!(!name.ends_with(".partial"), "left over: {name}");
    }
    // Same results as the uninterrupted run.
    assert_eq!(scored(&replay_json(&whole)), scored(&replay_json(&cut)));
}

#[test]
fn invalid_campaign_files_are_refused_with_their_line() {
    let dir = scratch_dir("campaign-invalid");
    let cases = [
        (
            "unknown.toml",
            "name = \"x\"\nslopes_deg = [0]\ndistances_m = [10]\nrepetitons = 2\n",
            4,
            "repetitons",
        ),
        (
            "slope.toml",
            "name = \"x\"\ndistances_m = [10]\nslopes_deg = [0,\n  45]\n",
            4,
            "out of the range",
        ),
        (
            "list.toml",
            "name = \"x\"\ndistances_m = [10]\nslopes_deg = [0, 5\norder = \"grid\"\n",
            3,
            "array",
        ),
        (
            "elem.toml",
            "name = \"x\"\nslopes_deg = [0]\n\ndistances_m = [10, \"far\"]\n",
            4,
            "",
        ),
    ];
    for (name, text, line, what) in cases {
        let file = dir.join(name);
        std::fs::write(&file, text).unwrap();
        let out_dir = dir.join(format!("{name}.out"));
        for args in [
            vec!["campaign", "check", file.to_str().unwrap()],
            vec![
                "campaign",
                "run",
                file.to_str().unwrap(),
                "--device",
                "mock",
                "--out",
                out_dir.to_str().unwrap(),
            ],
        ] {
            let out = run(&args);
            assert!(!out.status.success(), "{name} accepted");
            let err = stderr(&out);
            assert!(
                err.contains(&format!("{name}:{line}:")),
                "{name}: expected line {line} in: {err}"
            );
            assert!(err.contains(what), "{name}: expected {what:?} in: {err}");
        }
        assert!(!out_dir.exists(), "{name}: something was written");
    }
}

#[test]
fn check_prints_the_plan_with_skipped_points() {
    let paper = campaigns_dir().join("paper.toml");
    let out = run(&["campaign", "check", paper.to_str().unwrap()]);
    assert!(out.status.success(), "{}", stderr(&out));
    let text = stdout(&out);
    assert!(text.contains("skipped"), "{text}");
    let out = run(&["campaign", "check", paper.to_str().unwrap(), "--json"]);
    let v = json(&out);
    let experiments = v["experiments"].as_array().unwrap().len();
    let skipped = v["skipped"].as_array().unwrap();
    let skipped_runs: u64 = skipped
        .iter()
        .map(|s| s["repetitions"].as_u64().unwrap())
        .sum();
    assert_eq!(experiments as u64 + skipped_runs, 1092);
    let has = |slope: f64, d: f64| {
        skipped.iter().any(|s| {
            s["slope_deg"].as_f64() == Some(slope)
                && s["distance_m"].as_f64() == Some(d)
                && !s["reason"].as_str().unwrap().is_empty()
        })
    };
    assert!(has(-30.0, 100.0), "{skipped:?}");
    assert!(has(-25.0, 100.0), "{skipped:?}");
}

#[test]
fn traverse_hops_until_within_tolerance_and_records_each_hop() {
    let dir = scratch_dir("traverse");
    let out = run(&[
        "traverse",
        "--distance",
        "385",
        "--tolerance",
        "5",
        "--slope",
        "0",
        "--device",
        "mock",
        "--out",
        dir.to_str().unwrap(),
        "--json",
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    let v = json(&out);
    let hops = v["hops"].as_array().unwrap();
    assert!(hops.len() >= 4, "{hops:?}");
    let mut total = 0.0;
    for (i, h) in hops.iter().enumerate() {
        let target = h["target_m"].as_f64().unwrap();
        assert!(target > 0.0 && target <= 100.0 + 1e-9, "hop {i}: {target}");
        let landing = h["landing_m"].as_f64().unwrap();
        total += if h["backwards"].as_bool().unwrap() {
            -landing
        } else {
            landing
        };
        assert!((h["total_m"].as_f64().unwrap() - total).abs() < 1e-6);
        if i + 1 < hops.len() {
            assert!(
                (total - 385.0).abs() > 5.0,
                "hop {i} already within tolerance"
            );
        }
        assert!(dir.join(h["file"].as_str().unwrap()).is_file());
    }
    // It stops only once within tolerance (the mock's seed is fixed, so it gets
    // there), and where it says it is.
    assert_eq!(v["reached"], true, "{v}");
    assert!((total - 385.0).abs() <= 5.0, "{total}");
    assert!(
        (v["position_m"].as_f64().unwrap() - total).abs() < 1e-6,
        "{v}"
    );
    let text = run(&["replay", dir.to_str().unwrap(), "--json"]);
    assert!(text.status.success());
    assert_eq!(
        json(&text)["experiments"].as_array().unwrap().len(),
        hops.len()
    );
}

/// Starts `hopbench campaign run FILE --out OUT --workers 1` and returns it once
/// `n` experiments are journaled.
fn start_and_wait(file: &Path, out: &Path, n: usize) -> std::process::Child {
    let mut child = hopbench()
        .args([
            "campaign",
            "run",
            file.to_str().unwrap(),
            "--device",
            "mock",
            "--workers",
            "1",
            "--out",
            out.to_str().unwrap(),
            "--json",
        ])
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        let done = std::fs::read_to_string(out.join("journal.jsonl"))
            .map(|t| t.lines().filter(|l| l.contains("\"experiment\"")).count())
            .unwrap_or(0);
        if done >= n {
            return child;
        }
        assert!(
            child.try_wait().unwrap().is_none(),
            "campaign ended before {n} experiments were journaled"
        );
        assert!(Instant::now() < deadline, "no progress in the journal");
        std::thread::sleep(Duration::from_millis(5));
    }
}

#[test]
fn sigterm_stops_the_motor_and_resume_finishes_the_campaign() {
    let dir = scratch_dir("campaign-sigterm");
    let file = dir.join("small.toml");
    std::fs::write(&file, SMALL).unwrap();
    let out_dir = dir.join("out");
    let child = start_and_wait(&file, &out_dir, 1);
    let status = std::process::Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(status.success());
    let out = child.wait_with_output().unwrap();
    assert_eq!(out.status.code(), Some(130), "{}", stderr(&out));
    let err = stderr(&out);
    assert!(
        err.contains("interrupted") && err.contains("--resume"),
        "{err}"
    );
    let journaled: Vec<String> = journal(&out_dir)
        .iter()
        .filter(|e| e["kind"] == "experiment")
        .map(|e| e["file"].as_str().unwrap().to_string())
        .collect();
    assert!(!journaled.is_empty() && journaled.len() < 16);
    // The experiment cut short, if one was flying, stopped its motor under control
    // and is not journaled: it is flown again on resume.
    for entry in std::fs::read_dir(&out_dir).unwrap() {
        let path = entry.unwrap().path();
        let name = path.file_name().unwrap().to_string_lossy().into_owned();
        if name.ends_with(".mcap") && !journaled.contains(&name) {
            let v = replay_json(&path);
            let row = &v["experiments"][0];
            assert_eq!(row["verdict"], "invalid", "{row}");
            let note = v["details"][0]["note"].to_string();
            assert!(note.contains("interrupted"), "{v}");
        }
    }
    let out = run(&[
        "campaign",
        "run",
        file.to_str().unwrap(),
        "--device",
        "mock",
        "--out",
        out_dir.to_str().unwrap(),
        "--resume",
        "--json",
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    let v = json(&out);
    assert_eq!(v["interrupted"], false);
    assert_eq!(
        v["resumed_attempts"].as_u64().unwrap() as usize,
        journaled.len()
    );
    let rows = v["report"]["experiments"].as_array().unwrap();
    assert!(rows.len() >= 16);
}

#[test]
fn a_huge_grid_is_refused_by_count_and_a_name_cannot_leave_campaign_runs() {
    let dir = scratch_dir("campaign-bounds");
    // 60001 slopes x 10000 distances x 10000 repetitions.
    let slopes: Vec<String> = (0..=60_000)
        .map(|i| format!("{}", i as f64 / 1000.0 - 30.0))
        .collect();
    let distances: Vec<String> = (1..=10_000).map(|d| d.to_string()).collect();
    let huge = dir.join("huge.toml");
    std::fs::write(
        &huge,
        format!(
            "name = \"huge\"\nslopes_deg = [{}]\ndistances_m = [{}]\nrepetitions = 10000\n",
            slopes.join(", "),
            distances.join(", ")
        ),
    )
    .unwrap();
    for action in ["check", "run"] {
        let mut args = vec!["campaign", action, huge.to_str().unwrap()];
        if action == "run" {
            args.extend(["--device", "mock"]);
        }
        let o = hopbench().args(&args).current_dir(&dir).output().unwrap();
        assert_eq!(o.status.code(), Some(2), "{action}: {}", stderr(&o));
        let e = stderr(&o);
        assert!(
            e.contains("huge.toml:2:")
                && e.contains("60001 slopes x 10000 distances x 10000 repetitions")
                && e.contains("more than the 10000 experiments"),
            "{action}: {e}"
        );
    }
    // A name that would climb out of campaign-runs/ is refused with its rule and
    // line, and nothing is written anywhere.
    let work = dir.join("a").join("b");
    std::fs::create_dir_all(&work).unwrap();
    let evil = work.join("evil.toml");
    std::fs::write(
        &evil,
        "slopes_deg = [0]\ndistances_m = [10]\nname = \"../../evil\"\n",
    )
    .unwrap();
    let o = hopbench()
        .args(["campaign", "run", "evil.toml", "--device", "mock"])
        .current_dir(&work)
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    let e = stderr(&o);
    assert!(
        e.contains("evil.toml:3:") && e.contains("path separator"),
        "{e}"
    );
    assert!(!work.join("campaign-runs").exists());
    // campaign-runs/../../ from a/b is a/.
    let leaked: Vec<_> = std::fs::read_dir(dir.join("a"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with("evil"))
        .collect();
    assert!(leaked.is_empty(), "{leaked:?}");
}

/// Every `.mcap` under `dir`, sorted.
fn recordings_under(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            out.extend(recordings_under(&p));
        } else if p.extension().is_some_and(|x| x == "mcap") {
            out.push(p);
        }
    }
    out.sort();
    out
}

#[test]
fn the_campaign_file_chooses_the_controller_and_recordings_name_it() {
    let dir = scratch_dir("campaign-controller-kind");
    for (kind, extra, planner) in [
        ("paper", "", "paper"),
        (
            "integral",
            "settling_time_s = 0.1\novershoot_pct = 0\n",
            "compensated",
        ),
    ] {
        let file = dir.join(format!("{kind}.toml"));
        std::fs::write(
            &file,
            format!(
                "name = \"{kind}\"\nslopes_deg = [-15]\ndistances_m = [30]\nrepetitions = 1\n\
                 planner = \"{planner}\"\n[controller]\nkind = \"{kind}\"\n{extra}"
            ),
        )
        .unwrap();
        let out_dir = dir.join(kind);
        let out = run(&[
            "campaign",
            "run",
            file.to_str().unwrap(),
            "--device",
            "mock",
            "--out",
            out_dir.to_str().unwrap(),
        ]);
        assert!(out.status.success(), "{kind}: {}", stderr(&out));
        let files = recordings_under(&out_dir);
        assert_eq!(files.len(), 1, "{files:?}");
        let rec = crate::recording::read_recording(&files[0]);
        let run_meta = &rec
            .metadata
            .iter()
            .find(|m| m.name == "hopbench.run")
            .expect("run metadata")
            .metadata;
        assert_eq!(run_meta["controller_kind"], kind);
        let gains: Value = serde_json::from_str(&run_meta["controller_gains"]).unwrap();
        if kind == "paper" {
            // The paper's printed gains, as f32 on the wire.
            assert!(
                (gains["k1"].as_f64().unwrap() + 0.0246).abs() < 1e-6,
                "{gains}"
            );
            assert!(
                (gains["k2"].as_f64().unwrap() + 9.4392).abs() < 1e-5,
                "{gains}"
            );
            assert!(
                (gains["g"].as_f64().unwrap() - 0.0229).abs() < 1e-6,
                "{gains}"
            );
            assert_eq!(gains["ki"], 0.0);
        } else {
            assert!(gains["ki"].as_f64().unwrap() > 0.0, "{gains}");
        }
    }
    // An unknown kind is refused with its line before anything flies.
    let bad = dir.join("bad.toml");
    std::fs::write(
        &bad,
        "name = \"bad\"\nslopes_deg = [0]\ndistances_m = [5]\n[controller]\nkind = \"pid\"\n",
    )
    .unwrap();
    let out = run(&["campaign", "check", bad.to_str().unwrap()]);
    assert!(!out.status.success());
    let e = stderr(&out);
    assert!(
        e.contains(":5:") && e.contains("unknown controller kind \"pid\""),
        "{e}"
    );
}
