//! One home per decision: every way of asking for the same experiment (`brake`,
//! `campaign run`, a daemon brake job, a daemon campaign) configures the device the
//! same way and targets the same omega_f, and `brake` and `replay` measure one file
//! the same way.
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde_json::Value;

use crate::common::{run, scratch_dir, stderr, stdout};
use crate::daemon::Daemon;
use crate::recording::read_recording;

/// The experiment every path asks for: the paper's plan for 30 m on 10 deg.
const SLOPE: &str = "10";
const DISTANCE: &str = "30";

/// What a recording says was asked of the device: the Config the host sent (the
/// `hopbench.run` metadata) and the experiment's start record, less its id.
#[derive(Debug, PartialEq)]
struct Asked {
    config: Value,
    start: Value,
}

fn asked(path: &Path) -> Asked {
    let rec = read_recording(path);
    let run = rec
        .metadata
        .iter()
        .find(|m| m.name == "hopbench.run")
        .expect("hopbench.run metadata");
    let config = serde_json::from_str(&run.metadata["controller"]).unwrap();
    let mut start = rec
        .of("/experiment")
        .into_iter()
        .find(|v| v["kind"] == "start")
        .expect("an experiment start record")
        .clone();
    let o = start.as_object_mut().unwrap();
    o.remove("id");
    o.remove("epoch_ns");
    Asked { config, start }
}

fn mcaps(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            out.extend(mcaps(&p));
        } else if p.extension().is_some_and(|x| x == "mcap") {
            out.push(p);
        }
    }
    out.sort();
    out
}

fn campaign_file(dir: &Path) -> PathBuf {
    let path = dir.join("one.toml");
    std::fs::write(
        &path,
        format!(
            "name = \"one\"\nseed = 7\nslopes_deg = [{SLOPE}]\n\
             distances_m = [{DISTANCE}]\nrepetitions = 1\n"
        ),
    )
    .unwrap();
    path
}

#[test]
fn every_path_sends_the_same_config_and_targets_the_same_omega_f() {
    let dir = scratch_dir("decisions-config");
    let mut seen: BTreeMap<&str, Asked> = BTreeMap::new();

    let brake = dir.join("brake.mcap");
    let o = run(&[
        "brake",
        "--device",
        "mock",
        "--plan",
        "--slope",
        SLOPE,
        "--distance",
        DISTANCE,
        "--out",
        brake.to_str().unwrap(),
        "--json",
    ]);
    assert!(o.status.success(), "{}\n{}", stdout(&o), stderr(&o));
    seen.insert("brake", asked(&brake));

    let file = campaign_file(&dir);
    let direct = dir.join("direct");
    let o = run(&[
        "campaign",
        "run",
        file.to_str().unwrap(),
        "--device",
        "mock",
        "--out",
        direct.to_str().unwrap(),
        "--json",
    ]);
    assert!(o.status.success(), "{}\n{}", stdout(&o), stderr(&o));
    let files = mcaps(&direct);
    assert_eq!(files.len(), 1, "{files:?}");
    seen.insert("campaign run", asked(&files[0]));

    let d = Daemon::start(&dir, "mock");
    // Submits a job, waits for it to end done, and reads its one recording.
    let job = |submit: &[&str]| -> Asked {
        let id = d.json(submit)["id"].as_u64().unwrap();
        let j = d.wait_job(id, "ended", |j| {
            j["state"] != "queued" && j["state"] != "running"
        });
        assert_eq!(j["state"], "done", "{j}");
        let files = mcaps(&dir.join("data/jobs").join(id.to_string()));
        assert_eq!(files.len(), 1, "{files:?}");
        asked(&files[0])
    };
    seen.insert(
        "daemon brake",
        job(&["submit", "--slope", SLOPE, "--distance", DISTANCE, "--json"]),
    );
    seen.insert(
        "daemon campaign",
        job(&["submit", file.to_str().unwrap(), "--json"]),
    );

    let reference = &seen["campaign run"];
    let target = reference.start["omega_target_rad_s"].as_f64().unwrap();
    assert!(target > 100.0, "the plan's omega_f: {target}");
    for (path, a) in &seen {
        assert_eq!(
            a.config, reference.config,
            "{path} configures the device differently"
        );
        assert_eq!(
            a.start, reference.start,
            "{path} asks for a different experiment"
        );
    }
}

#[test]
fn brake_and_replay_measure_one_file_the_same_way() {
    let dir = scratch_dir("decisions-measure");
    let out = dir.join("m.mcap");
    let o = run(&[
        "brake",
        "--device",
        "mock",
        "--omega",
        "250",
        "--brake-time",
        "0.6",
        "--slope",
        "15",
        "--distance",
        "50",
        "--out",
        out.to_str().unwrap(),
        "--json",
    ]);
    assert!(o.status.success(), "{}\n{}", stdout(&o), stderr(&o));
    let b: Value = serde_json::from_str(&stdout(&o)).unwrap();
    let o = run(&["replay", out.to_str().unwrap(), "--json"]);
    assert!(o.status.success(), "{}\n{}", stdout(&o), stderr(&o));
    let r: Value = serde_json::from_str(&stdout(&o)).unwrap();
    let e = &r["experiments"][0];
    for (brake_key, replay_key) in [
        ("omega_f_rad_s", "omega_f_rad_s"),
        ("braking_time_s", "brake_time_s"),
    ] {
        let got = b["result"][brake_key].as_f64().unwrap();
        let want = e[replay_key]
            .as_f64()
            .unwrap_or_else(|| panic!("{replay_key} in {e}"));
        assert!(
            (got - want).abs() <= 1e-9 * want.abs(),
            "{brake_key}: brake says {got}, replay says {want}"
        );
    }
}
