//! The committed sample recording `recordings/brake-s+15-d100.mcap` (made as
//! recordings/README.md says) still loads: replay and identify read it and give the
//! figures they gave when the file was committed. A change of the recording format or
//! of the readers that old files no longer follow fails here.
use std::path::PathBuf;

use serde_json::Value;

use crate::common::{run, stderr, stdout};

fn sample() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../recordings/brake-s+15-d100.mcap")
}

fn json(args: &[&str]) -> Value {
    let o = run(args);
    assert!(o.status.success(), "{args:?}: {}", stderr(&o));
    serde_json::from_str(&stdout(&o)).expect("JSON output")
}

fn close(v: &Value, expected: f64, rel: f64) -> bool {
    v.as_f64()
        .is_some_and(|x| ((x - expected) / expected).abs() <= rel)
}

#[test]
fn the_committed_sample_replays_to_its_figures() {
    let path = sample();
    // Expected figures from
    //   hopbench replay recordings/brake-s+15-d100.mcap --json --model both
    // when the sample was committed, and again when omega_f became the hold's mean
    // over its last 25 ms (it was the first brake sample's estimate, 358.568 rad/s;
    // the braking time, distance, error and launch angle follow from it); replay is
    // closed-form arithmetic on the recorded samples, so they are pinned to 1e-9
    // relative.
    let v = json(&[
        "replay",
        path.to_str().unwrap(),
        "--json",
        "--model",
        "both",
    ]);
    let f = &v["files"][0];
    assert_eq!(f["telemetry_samples"], 2097, "{f}");
    assert_eq!(f["messages"], 2107, "{f}");
    assert_eq!(f["undecodable"], 0, "{f}");
    assert_eq!(f["truncation"], Value::Null, "{f}");
    let exps = v["experiments"].as_array().unwrap();
    assert_eq!(exps.len(), 1, "{v}");
    let e = &exps[0];
    assert_eq!(e["id"], "s+15_d100_r01");
    assert_eq!(e["slope_deg"], 15.0);
    assert_eq!(e["target_m"], 100.0);
    assert_eq!(e["verdict"], "pass");
    for (field, expected) in [
        ("omega_f_rad_s", 357.8777001953125),
        ("brake_time_s", 0.4760383838594839),
        ("distance_m", 96.72821930062965),
        ("rel_error", 0.03271780699370353),
    ] {
        assert!(close(&e[field], expected, 1e-9), "{field}: {e}");
    }
    let d = &v["details"][0];
    let m = &d["measurement"];
    assert_eq!(m["window_samples"], 944, "{m}");
    assert_eq!(m["samples_lost"], 0, "{m}");
    assert!(close(&m["peak_current_a"], 0.5704972743988037, 1e-9), "{m}");
    assert!(
        close(
            &d["closed_form"]["launch_angle_deg"],
            43.41052580726502,
            1e-9
        ),
        "{d}"
    );
    let lev = &d["leverage"];
    assert!(
        close(&lev["landing"]["distance_m"], 88.93752594407587, 1e-9),
        "{lev}"
    );
    // The leverage model's torque from a speed fit: the spike lets go as the torque
    // falls off at the stop (95 % of the momentum handed over), not early.
    assert!(
        close(&lev["lift_off_s"], 0.45080433081127497, 1e-9),
        "{lev}"
    );
    assert_eq!(lev["lifted_off_early"], false, "{lev}");
}

#[test]
fn the_committed_sample_identifies_to_its_figures() {
    let path = sample();
    // Expected figures from
    //   hopbench identify recordings/brake-s+15-d100.mcap --json
    // when the sample was committed. The fit is deterministic; the tolerances
    // (1e-4 relative, 1e-3 for the least determined L, std error 6.9 %) only
    // absorb floating-point differences between platforms, far inside each
    // parameter's standard error.
    let v = json(&["identify", path.to_str().unwrap(), "--json"]);
    let series = &v["series"][0];
    assert_eq!(series["samples"], 2097, "{series}");
    assert_eq!(series["step_s"], 0.0005, "{series}");
    for (phase, n) in [("spin_up", 363), ("hold", 766), ("brake", 967), ("idle", 1)] {
        assert_eq!(series["phases"][phase], n, "{series}");
    }
    let params = v["params"].as_array().unwrap();
    for (param, expected, rel) in [
        ("J", 3.482876962605561e-05, 1e-4),
        ("b", 3.66194055724321e-05, 1e-4),
        ("K", 0.0481579339316412, 1e-4),
        ("L", 0.009425938143379324, 1e-3),
        ("R", 11.168062504633282, 1e-4),
    ] {
        let p = params
            .iter()
            .find(|p| p["param"] == param)
            .unwrap_or_else(|| panic!("no {param}: {v}"));
        assert_eq!(p["fixed"], false, "{p}");
        assert!(close(&p["value"], expected, rel), "{p}");
    }
    assert!(close(&v["rms_speed_rad_s"], 4.895346813417493, 1e-3), "{v}");
    assert!(
        close(&v["rms_current_a"], 0.023039231137616356, 1e-3),
        "{v}"
    );
    assert_eq!(v["poorly_determined"], serde_json::json!([]), "{v}");
}
