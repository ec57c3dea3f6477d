//! Every flying command chooses the controller: `brake --controller`, `traverse
//! --controller` (stored with the traverse's parameters) and the daemon's brake and
//! traverse jobs (`controller` in the job); each recording names the kind flown, and
//! an unknown kind is refused naming it and the kinds there are.
use std::path::{Path, PathBuf};

use serde_json::Value;

use crate::common::{run, scratch_dir, stderr, stdout};
use crate::daemon::Daemon;
use crate::recording::read_recording;

/// The `hopbench.run` metadata of a recording: (controller kind, controller gains).
fn controller_of(path: &Path) -> (String, Value) {
    let rec = read_recording(path);
    let run = rec
        .metadata
        .iter()
        .find(|m| m.name == "hopbench.run")
        .expect("run metadata");
    let gains = serde_json::from_str(&run.metadata["controller_gains"]).unwrap();
    (run.metadata["controller_kind"].clone(), gains)
}

fn recordings(dir: &Path) -> Vec<PathBuf> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "mcap"))
        .collect();
    files.sort();
    files
}

fn assert_names_the_kinds(err: &str, bad: &str) {
    assert!(err.contains(&format!("`{bad}`")), "{err}");
    assert!(err.contains("paper, state-feedback or integral"), "{err}");
}

#[test]
fn brake_flies_the_controller_it_is_given_and_names_it() {
    let dir = scratch_dir("controller-brake");
    for (kind, ki_positive) in [("integral", true), ("paper", false)] {
        let out = dir.join(format!("{kind}.mcap"));
        let o = run(&[
            "brake",
            "--device",
            "mock",
            "--omega",
            "200",
            "--brake-time",
            "0.2",
            "--controller",
            kind,
            "--json",
            "--out",
            out.to_str().unwrap(),
        ]);
        assert!(o.status.success(), "{}", stderr(&o));
        let v: Value = serde_json::from_str(&stdout(&o)).unwrap();
        assert_eq!(v["controller"], kind, "{v}");
        let (named, gains) = controller_of(&out);
        assert_eq!(named, kind);
        assert_eq!(gains["ki"].as_f64().unwrap() > 0.0, ki_positive, "{gains}");
        if kind == "paper" {
            // The paper's printed gains, as the f32 the device is sent.
            let k1 = gains["k1"].as_f64().unwrap();
            assert!((k1 + 0.0246).abs() < 1e-6, "{gains}");
        }
    }
    let out = dir.join("pid.mcap");
    let o = run(&[
        "brake",
        "--device",
        "mock",
        "--omega",
        "200",
        "--brake-time",
        "0.2",
        "--controller",
        "pid",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert_names_the_kinds(&stderr(&o), "pid");
    assert!(!out.exists(), "nothing flown for an unknown kind");
}

#[test]
fn a_traverse_flies_every_hop_with_its_controller_and_a_resume_must_name_the_same() {
    let dir = scratch_dir("controller-traverse");
    let out = dir.join("t");
    let args = |kind: &'static str, resume: bool| {
        let mut a = vec![
            "traverse",
            "--distance",
            "80",
            "--max-hop",
            "50",
            "--slope",
            "0",
            "--device",
            "mock",
            "--json",
            "--controller",
            kind,
            "--out",
        ];
        a.push(out.to_str().unwrap());
        if resume {
            a.push("--resume");
        }
        a.into_iter().map(String::from).collect::<Vec<_>>()
    };
    let argv = args("integral", false);
    let o = run(&argv.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(o.status.code().is_some(), "{}", stderr(&o));
    let files = recordings(&out);
    assert!(files.len() >= 2, "several hops: {files:?}");
    for f in &files {
        assert_eq!(controller_of(f).0, "integral", "{}", f.display());
    }
    let stored = std::fs::read_to_string(out.join("traverse.json")).unwrap();
    assert!(stored.contains("\"integral\""), "{stored}");
    // Resumed with another controller: refused, naming what changed.
    let argv = args("paper", true);
    let o = run(&argv.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(!o.status.success());
    let err = stderr(&o);
    assert!(err.contains("controller: stored"), "{err}");
    assert_eq!(recordings(&out), files, "nothing more flown");
    let o = run(&[
        "traverse",
        "--distance",
        "80",
        "--slope",
        "0",
        "--device",
        "mock",
        "--controller",
        "lqr",
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert_names_the_kinds(&stderr(&o), "lqr");
}

#[test]
fn daemon_brake_and_traverse_jobs_fly_their_controller_and_refuse_unknown_kinds() {
    let dir = scratch_dir("controller-daemon");
    let daemon = Daemon::start(&dir, "mock");
    let brake = daemon.json(&[
        "submit",
        "--omega",
        "200",
        "--brake-time",
        "0.2",
        "--controller",
        "integral",
        "--json",
    ]);
    assert_eq!(brake["spec"]["controller"], "integral", "{brake}");
    let id = brake["id"].as_u64().unwrap();
    let done = daemon.wait_job(id, "finished", |j| j["state"] == "done");
    let out = PathBuf::from(done["out_dir"].as_str().unwrap());
    let (kind, gains) = controller_of(&out.join("brake.mcap"));
    assert_eq!(kind, "integral");
    assert!(gains["ki"].as_f64().unwrap() > 0.0, "{gains}");

    let hops = daemon.json(&[
        "submit",
        "--traverse",
        "80",
        "--max-hop",
        "50",
        "--controller",
        "paper",
        "--json",
    ]);
    let id = hops["id"].as_u64().unwrap();
    let done = daemon.wait_job(id, "finished", |j| {
        j["state"] == "done" || j["state"] == "failed"
    });
    let out = PathBuf::from(done["out_dir"].as_str().unwrap());
    let files = recordings(&out);
    assert!(!files.is_empty(), "{done}");
    for f in &files {
        assert_eq!(controller_of(f).0, "paper", "{}", f.display());
    }

    // Unknown kinds are refused at submission, naming the value and the kinds.
    for args in [
        &[
            "submit",
            "--omega",
            "200",
            "--brake-time",
            "0.2",
            "--controller",
            "pid",
        ][..],
        &["submit", "--traverse", "80", "--controller", "pid"][..],
    ] {
        let o = daemon.client(args);
        assert!(!o.status.success(), "{args:?} was queued");
        assert_names_the_kinds(&stderr(&o), "pid");
    }
    let jobs = daemon.json(&["jobs", "--json"]);
    assert_eq!(jobs["jobs"].as_array().unwrap().len(), 2, "{jobs}");
}
