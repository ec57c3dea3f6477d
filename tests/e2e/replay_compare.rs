//! `hopbench replay A B --compare` end to end: two small campaigns flown on the mock
//! with different controller designs, compared side by side as a table, JSON and a
//! figure; the refusals (one folder, an empty folder, a file, grids that do not
//! overlap) with their messages and exit status.
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use crate::common::{run, scratch_dir, stderr, stdout};

/// A campaign of 1 slope x 2 distances x 1 repetition whose controller is designed
/// for `settling_time_s`: seconds on the mock.
fn campaign_file(dir: &Path, name: &str, settling_time_s: f64) -> PathBuf {
    let path = dir.join(format!("{name}.toml"));
    std::fs::write(
        &path,
        format!(
            r#"name = "{name}"
slopes_deg = [15]
distances_m = [10, 50]
repetitions = 1
order = "grid"
planner = "paper"
infeasible = "skip"
tolerance = 0.10

[controller]
settling_time_s = {settling_time_s}
overshoot_pct = 0

[spin_up]
ramp_rad_s2 = 1000
hold_s = 0.2
settle_tolerance_rad_s = 2

[telemetry]
decimation = 1

[retry]
max_attempts = 1
"#
        ),
    )
    .expect("campaign file");
    path
}

/// The two campaigns, flown once for the whole module: (slow, fast) run folders.
fn flown() -> &'static (PathBuf, PathBuf) {
    static FLOWN: OnceLock<(PathBuf, PathBuf)> = OnceLock::new();
    FLOWN.get_or_init(|| {
        let dir = scratch_dir("replay-compare");
        let fly = |name: &str, settling: f64| {
            let file = campaign_file(&dir, name, settling);
            let out = dir.join(name);
            let o = run(&[
                "campaign",
                "run",
                file.to_str().unwrap(),
                "--device",
                "mock",
                "--out",
                out.to_str().unwrap(),
            ]);
            assert!(o.status.success(), "campaign {name}: {}", stderr(&o));
            out
        };
        (fly("slow", 0.1), fly("fast", 0.05))
    })
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

#[test]
fn two_campaigns_side_by_side_as_table_json_and_figure() {
    let (slow, fast) = flown();
    let out = run(&["replay", s(slow), s(fast), "--compare"]);
    assert!(out.status.success(), "{}", stderr(&out));
    let table = stdout(&out);
    for want in [
        "Surface slope beta = 15 deg",
        "settle timeouts",
        "tracking rms [rad/s]",
        "dt vs plan",
        "10 m",
        "50 m",
    ] {
        assert!(table.contains(want), "{want} missing from\n{table}");
    }
    // Each column is labelled by its folder and its controller kind (from the
    // recordings' metadata), with its gains.
    assert!(
        table.contains(&format!(
            "slow (state-feedback): {}, gains ",
            slow.display()
        )),
        "{table}"
    );
    assert!(
        table.contains(&format!(
            "fast (state-feedback): {}, gains ",
            fast.display()
        )),
        "{table}"
    );

    let figs = slow.parent().unwrap().join("figs");
    let out = run(&[
        "replay",
        s(slow),
        s(fast),
        "--compare",
        "--json",
        "--plots",
        s(&figs),
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    let v: serde_json::Value = serde_json::from_str(&stdout(&out)).expect("JSON comparison");
    let columns = v["columns"].as_array().unwrap();
    let labels: Vec<&str> = columns
        .iter()
        .map(|c| c["label"].as_str().unwrap())
        .collect();
    assert_eq!(labels, ["slow", "fast"]);
    // Different designs fly with different gains, and the metadata says which.
    assert!(columns[0]["controller_gains"].is_string());
    assert_ne!(
        columns[0]["controller_gains"],
        columns[1]["controller_gains"]
    );
    let cells = v["cells"].as_array().unwrap();
    let grid: Vec<(f64, f64)> = cells
        .iter()
        .map(|c| {
            (
                c["slope_deg"].as_f64().unwrap(),
                c["target_m"].as_f64().unwrap(),
            )
        })
        .collect();
    assert_eq!(grid, [(15.0, 10.0), (15.0, 50.0)]);
    for cell in cells {
        let rows = cell["columns"].as_array().unwrap();
        assert_eq!(rows.len(), 2);
        for (row, label) in rows.iter().zip(["slow", "fast"]) {
            assert_eq!(row["label"], label);
            assert_eq!(
                row["n"].as_u64().unwrap() + row["invalid"].as_u64().unwrap(),
                1
            );
            assert!(row["settle_timeouts"].as_u64().unwrap() <= 1);
            // Ramp brakes: tracking and braking time against the plan are reported.
            assert!(row["tracking_rms_rad_s"].as_f64().unwrap() > 0.0, "{row}");
            assert!(row["brake_time_vs_plan"].is_number(), "{row}");
        }
        // The faster design tracks the brake's ramp more closely.
        assert!(
            rows[1]["tracking_rms_rad_s"].as_f64() < rows[0]["tracking_rms_rad_s"].as_f64(),
            "{cell}"
        );
    }
    // The per-column settle timeouts add up to the columns' own replay.
    for (col, folder) in columns.iter().zip([slow, fast]) {
        let r = run(&["replay", s(folder), "--json"]);
        let own: serde_json::Value = serde_json::from_str(&stdout(&r)).unwrap();
        assert_eq!(col["settle_timeouts"], own["overall"]["settle_timeouts"]);
        assert_eq!(col["pass_rate"], own["overall"]["pass_rate"]);
    }
    assert!(figs.join("compare.png").is_file() && figs.join("compare.svg").is_file());
}

#[test]
fn compare_refuses_what_it_cannot_compare() {
    let (slow, fast) = flown();
    let dir = scratch_dir("replay-compare-errors");
    let refused = |args: &[&str], want: &str| {
        let out = run(args);
        assert_eq!(out.status.code(), Some(2), "{args:?}: {}", stderr(&out));
        assert!(stderr(&out).contains(want), "{args:?}: {}", stderr(&out));
    };
    refused(
        &["replay", s(slow), "--compare"],
        "--compare needs at least two folders of campaigns, got 1",
    );
    let empty = dir.join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    refused(
        &["replay", s(slow), s(&empty), "--compare"],
        &format!("folder {} holds no .mcap recordings", empty.display()),
    );
    let file = slow.join("journal.jsonl");
    refused(
        &["replay", s(slow), s(&file), "--compare"],
        "is not a folder",
    );
    // One folder with the 10 m recording of one campaign, one with the 50 m of the
    // other: no cell in common, and the message says which cells each lacks.
    let pick = |from: &Path, to: &Path, target: &str| {
        std::fs::create_dir_all(to).unwrap();
        let f = std::fs::read_dir(from)
            .unwrap()
            .map(|e| e.unwrap().path())
            .find(|p| {
                let n = p.file_name().unwrap().to_string_lossy().into_owned();
                n.contains(&format!("_d{target}_")) && n.ends_with(".mcap")
            })
            .unwrap_or_else(|| panic!("no {target} m recording in {}", from.display()));
        std::fs::copy(&f, to.join(f.file_name().unwrap())).unwrap();
    };
    let (ten, fifty) = (dir.join("ten"), dir.join("fifty"));
    pick(slow, &ten, "10");
    pick(fast, &fifty, "50");
    refused(
        &["replay", s(&ten), s(&fifty), "--compare"],
        "the folders' grids do not overlap: no (slope, target) is in every folder; \
         ten lacks 15 deg / 50 m; fifty lacks 15 deg / 10 m",
    );
    // A partial overlap is compared on the common cells, the others named.
    let out = run(&["replay", s(slow), s(&fifty), "--compare"]);
    assert!(out.status.success(), "{}", stderr(&out));
    assert!(
        stdout(&out)
            .contains("note: cells not in every folder are left out: fifty lacks 15 deg / 10 m"),
        "{}",
        stdout(&out)
    );
    // A recording that cannot be read is named, the rest compared, exit status 3.
    let bad = dir.join("with-bad");
    pick(slow, &bad, "10");
    pick(slow, &bad, "50");
    std::fs::write(bad.join("bad.mcap"), "not a recording").unwrap();
    let out = run(&["replay", s(&bad), s(fast), "--compare"]);
    assert_eq!(out.status.code(), Some(3), "{}", stderr(&out));
    assert!(stdout(&out).contains("50 m"), "{}", stdout(&out));
    assert!(
        stderr(&out).contains("bad.mcap") && stderr(&out).contains("is not an MCAP file"),
        "{}",
        stderr(&out)
    );
    refused(
        &["replay", s(slow), s(fast), "--compare", "--csv"],
        "cannot be used with",
    );
}
