//! Traverses resumed after SIGKILL: the finished hops are kept, the rest flown as an
//! uninterrupted traverse flies them, and a resume with other parameters is refused.
use std::path::Path;
use std::process::Stdio;
use std::time::{Duration, Instant};

use serde_json::Value;

use crate::common::{hopbench, run, scratch_dir, stderr, stdout};

/// The traverse flown by every test: several hops of at most 50 m.
const TRAVERSE: [&str; 10] = [
    "traverse",
    "--distance",
    "300",
    "--max-hop",
    "50",
    "--slope",
    "0",
    "--device",
    "mock",
    "--json",
];

fn traverse(out: &Path, extra: &[&str]) -> std::process::Output {
    let mut args: Vec<&str> = TRAVERSE.to_vec();
    args.extend(["--out", out.to_str().unwrap()]);
    args.extend(extra);
    run(&args)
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

/// Journaled hop attempts.
fn journaled(dir: &Path) -> Vec<String> {
    std::fs::read_to_string(dir.join("journal.jsonl"))
        .unwrap_or_default()
        .lines()
        .filter(|l| l.contains("\"experiment\""))
        .map(str::to_string)
        .collect()
}

/// What must match between two runs of the same traverse, hop by hop.
fn hops(v: &Value) -> Vec<(u64, String, u64, f64, f64, f64)> {
    v["hops"]
        .as_array()
        .expect("hops")
        .iter()
        .map(|h| {
            (
                h["hop"].as_u64().unwrap(),
                h["file"].as_str().unwrap().to_string(),
                h["attempt"].as_u64().unwrap(),
                h["target_m"].as_f64().unwrap(),
                h["landing_m"].as_f64().unwrap(),
                h["total_m"].as_f64().unwrap(),
            )
        })
        .collect()
}

#[test]
fn a_traverse_killed_after_its_first_hop_resumes_to_the_same_hops() {
    let dir = scratch_dir("traverse-resume");
    let whole = dir.join("whole");
    let cut = dir.join("cut");
    let out = traverse(&whole, &[]);
    assert!(out.status.success(), "{}", stderr(&out));
    let whole_v = json(&out);
    let n = whole_v["hops"].as_array().unwrap().len();
    assert!(n >= 3, "too few hops to cut: {whole_v}");

    let mut args: Vec<&str> = TRAVERSE.to_vec();
    args.extend(["--out", cut.to_str().unwrap()]);
    let mut child = hopbench()
        .args(&args)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let deadline = Instant::now() + Duration::from_secs(60);
    while !cut.join("hop01.mcap").is_file() || journaled(&cut).is_empty() {
        assert!(
            child.try_wait().unwrap().is_none(),
            "the traverse ended before it could be killed"
        );
        assert!(Instant::now() < deadline, "no hop was recorded");
        std::thread::sleep(Duration::from_millis(2));
    }
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();
    let before = journaled(&cut);
    assert!(before.len() < n, "the kill came too late to test a resume");
    let first = std::fs::read(cut.join("hop01.mcap")).unwrap();

    let out = traverse(&cut, &["--resume"]);
    assert!(out.status.success(), "resume failed: {}", stderr(&out));
    let cut_v = json(&out);
    // The same hops as the uninterrupted traverse: targets, landings and files.
    assert_eq!(hops(&cut_v), hops(&whole_v));
    assert_eq!(cut_v["position_m"], whole_v["position_m"]);
    assert_eq!(cut_v["reached"], whole_v["reached"]);
    assert_eq!(cut_v["hops"][0]["resumed"], true);
    assert_eq!(cut_v["hops"][n - 1]["resumed"], false);
    assert!(cut_v["resumed_hops"].as_u64().unwrap() >= 1);
    // Nothing finished before the kill was flown again or lost.
    assert_eq!(std::fs::read(cut.join("hop01.mcap")).unwrap(), first);
    let after = journaled(&cut);
    assert_eq!(&after[..before.len()], &before[..]);
    assert_eq!(after.len(), n, "every hop journaled once: {after:?}");
    for entry in std::fs::read_dir(&cut).unwrap() {
        let name = entry.unwrap().file_name().into_string().unwrap();
        assert!(!name.ends_with(".partial"), "left over: {name}");
    }
    // The replay of the folder finds one experiment per hop.
    let replay = run(&["replay", cut.to_str().unwrap(), "--json"]);
    assert!(replay.status.success(), "{}", stderr(&replay));
    assert_eq!(json(&replay)["experiments"].as_array().unwrap().len(), n);
}

#[test]
fn a_resume_with_other_parameters_is_refused_and_flies_nothing() {
    let dir = scratch_dir("traverse-refuse").join("t");
    let out = traverse(&dir, &["--hops", "1"]);
    assert_eq!(
        out.status.code(),
        Some(1),
        "one hop does not reach the goal"
    );
    let before = journaled(&dir);
    assert_eq!(before.len(), 1);

    let mut args: Vec<&str> = TRAVERSE.to_vec();
    args[6] = "2"; // --slope
    args.extend(["--out", dir.to_str().unwrap(), "--resume"]);
    let out = run(&args);
    assert!(!out.status.success());
    let err = stderr(&out);
    assert!(err.contains("started with other parameters"), "{err}");
    assert!(
        err.contains("slope_deg: stored 0.0, requested 2.0"),
        "{err}"
    );
    assert!(!err.contains("max_hop_m"), "{err}");

    let mut args: Vec<&str> = TRAVERSE.to_vec();
    args[4] = "60"; // --max-hop
    args.extend(["--out", dir.to_str().unwrap(), "--resume"]);
    let out = run(&args);
    assert!(!out.status.success());
    assert!(stderr(&out).contains("max_hop_m"), "{}", stderr(&out));

    // A new traverse in the folder is refused too.
    let out = traverse(&dir, &[]);
    assert!(!out.status.success());
    assert!(stderr(&out).contains("--resume"), "{}", stderr(&out));
    assert_eq!(journaled(&dir), before, "nothing was flown");
}

#[test]
fn a_traverse_of_too_many_hops_is_refused_before_anything_moves() {
    let dir = scratch_dir("traverse-bounded");
    let out = dir.join("out");
    let o = run(&[
        "traverse",
        "--distance",
        "1e12",
        "--slope",
        "0",
        "--device",
        "mock",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    let e = stderr(&o);
    assert!(
        e.contains("needs 10000000000 hops, more than the 1000"),
        "{e}"
    );
    assert!(!out.exists(), "nothing written, nothing flown");
}
