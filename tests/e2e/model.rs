//! `hopbench design`, `hop` and `plan` run as a user would: outputs and refusals.
use crate::common::{run, scratch_dir, stderr, stdout};
use serde_json::Value;

fn json(args: &[&str]) -> Value {
    let o = run(args);
    assert!(o.status.success(), "{args:?}: {}", stderr(&o));
    serde_json::from_slice(&o.stdout).unwrap_or_else(|e| panic!("{args:?}: {e}: {}", stdout(&o)))
}

fn f(v: &Value, key: &str) -> f64 {
    v[key].as_f64().unwrap_or_else(|| panic!("{key} in {v}"))
}

/// Runs a command that must fail; returns its stderr.
fn refused(args: &[&str]) -> String {
    let o = run(args);
    assert!(!o.status.success(), "{args:?} should fail: {}", stdout(&o));
    stderr(&o)
}

fn robot_file(name: &str, from: &str, to: &str) -> String {
    let text = hopbench_model::params::DEFAULT_TOML;
    assert!(text.contains(from), "{from}");
    let path = scratch_dir(name).join("robot.toml");
    std::fs::write(&path, text.replace(from, to)).unwrap();
    path.display().to_string()
}

#[test]
fn design_reproduces_the_printed_k_from_the_printed_matrices() {
    let args = [
        "design",
        "--phi",
        "0.9992,0.5821,-0.0012,0.7242",
        "--gamma",
        "0.0090,0.0252",
        "--poles-s",
        "-38.85+12.59j,-38.85-12.59j",
    ];
    let mut with_json = args.to_vec();
    with_json.push("--json");
    let v = json(&with_json);
    let k = v["k"].as_array().unwrap();
    assert!((k[0].as_f64().unwrap() + 0.0246).abs() < 1e-3, "{v}");
    assert!((k[1].as_f64().unwrap() + 9.4392).abs() < 1e-3, "{v}");
    for key in [
        "phi",
        "gamma",
        "g",
        "poles_z",
        "poles_s",
        "settling_time_s",
        "overshoot_pct",
    ] {
        assert!(v.get(key).is_some(), "{key} missing in {v}");
    }
    assert_eq!(v["phi"][0][1].as_f64(), Some(0.5821));
    let ps = &v["poles_s"][0];
    assert!(
        (ps[0].as_f64().unwrap() + 38.85).abs() < 1e-6
            && (ps[1].as_f64().unwrap().abs() - 12.59).abs() < 1e-6
    );
    let text = stdout(&run(&args));
    assert!(text.contains("K     = [-0.0246, -9.439"), "{text}");
}

#[test]
fn design_integral_leaves_the_electrical_pole_and_prints_its_rule_for_g() {
    let v = json(&["design", "--integral", "--json"]);
    // The third pole at the winding's open-loop mode, the current gain far from
    // cancelling its 11.36 ohm.
    let s3 = v["integral_pole_s"][0].as_f64().unwrap();
    assert!((s3 + 1459.86).abs() < 0.1, "{v}");
    assert!(v["k"][1].as_f64().unwrap().abs() < 1.0, "{v}");
    // G below dC21's, chosen on the 100 rad/s step: the printed step's size does not
    // change the gains, only the figures.
    let (g, g_dc) = (f(&v, "g"), f(&v, "g_dc21"));
    assert!(g > 0.0 && g < g_dc, "{v}");
    let w = json(&["design", "--integral", "--step", "100", "--json"]);
    assert_eq!(
        (w["k"].clone(), w["g"].clone(), w["ki"].clone()),
        (v["k"].clone(), v["g"].clone(), v["ki"].clone())
    );
    assert!(f(&w, "overshoot_pct") < 1e-5, "{w}");
    assert!(f(&w, "settling_time_s") <= 0.1, "{w}");
    assert!(
        v["linear_step"]["overshoot_pct"].as_f64().unwrap() > 0.0,
        "{v}"
    );
    let text = stdout(&run(&["design", "--integral"]));
    assert!(
        text.contains("100 rad/s step meets the overshoot target"),
        "{text}"
    );
    assert!(text.contains("the open-loop electrical pole"), "{text}");
    assert!(text.contains("step too small to clip"), "{text}");
}

#[test]
fn design_from_the_motor_table_settles() {
    let v = json(&["design", "--settling", "0.1", "--overshoot", "0", "--json"]);
    // Computed from the motor table, not copied from the paper's printed canonD1
    // (Phi12 0.5821, Gamma2 0.0252, which match no sample time for that table): the
    // zero-order hold of dC10 with model/robot/default.toml's motor at Ts = 0.5 ms,
    // exp([[A, B], [0, 0]] Ts) summed as a Taylor series, gives Phi12 = 0.49673 and
    // Gamma2 = 0.045713.
    assert!(
        (v["phi"][0][1].as_f64().unwrap() - 0.4967).abs() < 1e-4,
        "{v}"
    );
    assert!(
        (v["gamma"][1].as_f64().unwrap() - 0.0457).abs() < 1e-4,
        "{v}"
    );
    // Critically damped: a double pole at s = -4 / 0.1 s, z = exp(s Ts).
    let z = v["poles_z"][0][0].as_f64().unwrap();
    assert!((z - (-40.0f64 * 5e-4).exp()).abs() < 1e-6, "{v}");
    // The same poles given in the z-plane give the same gains.
    let zs = format!("{z},{z}");
    let w = json(&["design", "--poles-z", &zs, "--json"]);
    assert!(
        (f(&w, "g") - f(&v, "g")).abs() < 1e-6 * f(&v, "g").abs(),
        "{w}"
    );
    let st = f(&v, "settling_time_s");
    assert!(st > 0.05 && st < 0.3, "{v}");
    assert!(f(&v, "overshoot_pct") < 0.5, "{v}");
    assert!(v["k_continuous"].is_array());
}

#[test]
fn design_refusals_name_the_problem() {
    assert!(refused(&["design", "--poles-s", "abc"]).contains("--poles-s"));
    assert!(refused(&["design", "--phi", "1,2,3", "--gamma", "1,2"]).contains("--phi needs 4"));
    assert!(refused(&["design", "--ts", "0"]).contains("sample time"));
    assert!(refused(&["design", "--overshoot", "120"]).contains("overshoot"));
    assert!(refused(&["design", "--poles-s", "-10+1j,-20+3j"]).contains("conjugate"));
}

#[test]
fn hop_tau_sweep_point_and_errors() {
    let v = json(&[
        "hop", "--omega", "366.5", "--torque", "0.03", "--slope", "15", "--json",
    ]);
    assert!((f(&v, "launch_angle_deg") - 45.09).abs() < 0.005, "{v}");
    assert!((f(&v, "distance_m") - 101.6).abs() < 0.05, "{v}");
    let text = stdout(&run(&[
        "hop", "--omega", "366.5", "--torque", "0.03", "--slope", "15",
    ]));
    assert!(
        text.contains("45.09 deg") && text.contains("101.6"),
        "{text}"
    );
    assert!(refused(&["hop", "--omega", "300", "--slope", "0"]).contains("--brake-time"));
    assert!(
        refused(&["hop", "--omega", "-3", "--brake-time", "1", "--slope", "0"])
            .contains("flywheel speed")
    );
    assert!(refused(&[
        "hop",
        "--omega",
        "300",
        "--brake-time",
        "1",
        "--slope",
        "60"
    ])
    .contains("slope"));
    assert!(
        refused(&["hop", "--omega", "400", "--torque", "0.001", "--slope", "0"])
            .contains("launch angle")
    );
}

#[test]
fn hop_sweep_plots_svg_and_png() {
    let dir = scratch_dir("hop-plot");
    for ext in ["svg", "png"] {
        let file = dir.join(format!("sweep.{ext}"));
        let file_s = file.display().to_string();
        let o = run(&[
            "hop",
            "--omega",
            "366.5",
            "--slope",
            "15",
            "--sweep-torque",
            "0.01:10",
            "--plot",
            &file_s,
        ]);
        assert!(o.status.success(), "{}", stderr(&o));
        let bytes = std::fs::read(&file).unwrap();
        assert!(bytes.len() > 1000, "{ext}: {} bytes", bytes.len());
        if ext == "svg" {
            assert!(String::from_utf8_lossy(&bytes).contains("<svg"));
        } else {
            assert_eq!(&bytes[1..4], b"PNG");
        }
    }
    let v = json(&[
        "hop",
        "--omega",
        "366.5",
        "--slope",
        "15",
        "--sweep-torque",
        "0.01:10",
        "--points",
        "7",
        "--json",
    ]);
    assert_eq!(v.as_array().unwrap().len(), 7);
    let bad = dir.join("sweep.gif").display().to_string();
    assert!(refused(&[
        "hop",
        "--omega",
        "366.5",
        "--slope",
        "15",
        "--sweep-torque",
        "0.01:10",
        "--plot",
        &bad
    ])
    .contains(".svg or .png"));
    assert!(refused(&[
        "hop",
        "--omega",
        "366.5",
        "--slope",
        "15",
        "--sweep-torque",
        "10:1"
    ])
    .contains("below"));
}

#[test]
fn plan_paper_mode_warns_about_the_real_brake() {
    let o = run(&["plan", "--distance", "100", "--slope", "-15", "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: Value = serde_json::from_slice(&o.stdout).unwrap();
    assert!(v["brake_torque_nm"].is_null());
    assert_eq!(f(&v, "brake_time_s"), 0.0);
    let w = v["warnings"][0].as_str().unwrap();
    assert!(
        w.contains("shortest") && w.contains("deg") && w.contains(" m"),
        "{w}"
    );
    for key in [
        "distance_m",
        "slope_deg",
        "omega_f_rad_s",
        "launch_angle_deg",
        "launch_speed_m_s",
        "spinup_time_min_s",
        "flight_time_s",
    ] {
        assert!(v[key].is_f64(), "{key} in {v}");
    }
    // Never rounded in JSON.
    let w = f(&v, "omega_f_rad_s");
    assert!((w * 100.0).fract().abs() > 1e-6, "{w}");
    // Human output rounds and shows the warning on stderr.
    let o = run(&["plan", "--distance", "100", "--slope", "-15"]);
    assert!(
        stdout(&o).contains(&format!("{w:.2} rad/s")),
        "{}",
        stdout(&o)
    );
    assert!(
        stderr(&o).contains("warning: an instant brake is shorter than the supply can brake"),
        "{}",
        stderr(&o)
    );
}

#[test]
fn plan_compensated_lands_on_target_through_the_hop_command() {
    let v = json(&[
        "plan",
        "--distance",
        "100",
        "--slope",
        "-15",
        "--compensate",
        "--controller",
        "integral",
        "--json",
    ]);
    assert!(v["warnings"].as_array().unwrap().is_empty(), "{v}");
    let c = &v["closed_loop"];
    assert_eq!(c["controller_kind"], "integral", "{v}");
    let hop = |w: f64, dt: f64| {
        let h = json(&[
            "hop",
            "--omega",
            &w.to_string(),
            "--brake-time",
            &dt.to_string(),
            "--slope",
            "-15",
            "--json",
        ]);
        f(&h, "distance_m")
    };
    // The ideal supply-limited brake lands on the target in the hop model...
    let ideal = hop(f(c, "ideal_omega_f_rad_s"), f(c, "ideal_brake_time_s"));
    assert!((ideal - 100.0).abs() < 1e-7, "{ideal}");
    // ...and so does the simulated loop's brake, which is slower: the loop's lag is
    // in the plan.
    let (w, dt) = (
        f(c, "simulated_omega_f_rad_s"),
        f(c, "simulated_brake_time_s"),
    );
    let simulated = hop(w, dt);
    assert!((simulated - 100.0).abs() < 0.3, "{simulated}");
    assert!((simulated - f(c, "simulated_distance_m")).abs() < 1e-6);
    assert!(dt > f(c, "ideal_brake_time_s"), "{v}");
    // The plain state feedback's loop lags more: 100 m at -15 deg needs a spin-up
    // beyond what the device accepts; the planner tries none above it and says so.
    let e = refused(&[
        "plan",
        "--distance",
        "100",
        "--slope",
        "-15",
        "--compensate",
        "--controller",
        "state-feedback",
    ]);
    assert!(
        e.contains("needs a flywheel speed above the device's spin-up limit 475.40 rad/s"),
        "{e}"
    );
    // An unknown controller kind is refused by name.
    let e = refused(&[
        "plan",
        "--distance",
        "100",
        "--slope",
        "-15",
        "--compensate",
        "--controller",
        "pid",
    ]);
    assert!(e.contains("unknown controller kind `pid`"), "{e}");
}

#[test]
fn plan_refusals_name_the_problem() {
    let e = refused(&["plan", "--distance", "200", "--slope", "0"]);
    assert!(e.contains("escape speed"), "{e}");
    let weak = robot_file("weak", "supply_voltage_v = 24.0", "supply_voltage_v = 12.0");
    let e = refused(&[
        "--robot",
        &weak,
        "plan",
        "--distance",
        "100",
        "--slope",
        "0",
    ]);
    assert!(e.contains("above what the motor reaches at 12 V"), "{e}");
    let neg = robot_file("neg", "platform_mass_kg = 1.5", "platform_mass_kg = -1.5");
    let line = std::fs::read_to_string(&neg)
        .unwrap()
        .lines()
        .position(|l| l.starts_with("platform_mass_kg"))
        .unwrap()
        + 1;
    let e = refused(&["--robot", &neg, "plan", "--distance", "10", "--slope", "0"]);
    assert!(
        e.contains("robot.platform_mass_kg") && e.contains(&format!(":{line}:")),
        "{e}"
    );
    let unknown = robot_file("unknown", "[bench]\n", "[bench]\nsupply_amps = 3\n");
    let e = refused(&["--robot", &unknown, "design"]);
    assert!(e.contains("supply_amps"), "{e}");
    let e = refused(&[
        "--robot",
        "/nonexistent/robot.toml",
        "hop",
        "--omega",
        "1",
        "--brake-time",
        "0",
        "--slope",
        "0",
    ]);
    assert!(e.contains("/nonexistent/robot.toml"), "{e}");
    assert!(refused(&["plan", "--distance", "-1", "--slope", "0"]).contains("distance"));
    assert!(refused(&["plan", "--slope", "0"]).contains("--distance"));
    assert!(refused(&[
        "plan",
        "--traverse",
        "385",
        "--slope",
        "0",
        "--tolerance",
        "200"
    ])
    .contains("tolerance"));
}

#[test]
fn plan_table_and_compare() {
    let o = run(&["plan", "--slope", "20", "--table"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let t = stdout(&o);
    for row in ["omega_f", "T_min", "dt [s]", "L_s", "theta_h", "T_f"] {
        assert!(t.contains(row), "{row}: {t}");
    }
    let v = json(&[
        "plan",
        "--slope",
        "20",
        "--table",
        "--distances",
        "5,100",
        "--json",
    ]);
    let rows = v.as_array().unwrap();
    assert_eq!(rows.len(), 2);
    assert!((f(&rows[1], "omega_f_rad_s") - 363.0).abs() / 363.0 < 0.005);
    // The compensated rows simulate the integral controller's loop.
    let o = run(&[
        "plan",
        "--slope",
        "-15",
        "--table",
        "--compare",
        "--controller",
        "integral",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let t = stdout(&o);
    assert!(
        t.contains("compensated") && t.contains("Real-brake landing"),
        "{t}"
    );
    // A refused column makes the table exit non-zero and say why.
    let o = run(&["plan", "--slope", "0", "--table", "--distances", "50,300"]);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("300 m") && stderr(&o).contains("escape"),
        "{}",
        stderr(&o)
    );
}

#[test]
fn plan_traverse_385() {
    let v = json(&["plan", "--traverse", "385", "--slope", "0", "--json"]);
    let d: Vec<f64> = v["hops"]
        .as_array()
        .unwrap()
        .iter()
        .map(|h| f(&h["plan"], "distance_m"))
        .collect();
    assert_eq!(d, vec![100.0, 100.0, 100.0, 85.0]);
    let t = stdout(&run(&["plan", "--traverse", "385", "--slope", "0"]));
    assert!(t.contains("4 hop(s)"), "{t}");
}

#[test]
fn plan_refuses_a_traverse_of_too_many_hops_before_planning_it() {
    for args in [
        [
            "plan",
            "--traverse",
            "1e12",
            "--slope",
            "0",
            "--max-hop",
            "100",
            "--tolerance",
            "5",
        ],
        [
            "plan",
            "--traverse",
            "385",
            "--slope",
            "0",
            "--max-hop",
            "1e-9",
            "--tolerance",
            "0",
        ],
    ] {
        let o = run(&args);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {}", stderr(&o));
        let e = stderr(&o);
        assert!(e.contains("more than the 1000"), "{args:?}: {e}");
    }
}

/// A `hopbench` whose stdout is a pipe nobody reads any more (`... | head -1` after
/// head has exited).
pub(crate) fn with_closed_stdout(cmd: &mut std::process::Command) -> std::process::Output {
    use std::os::fd::{FromRawFd, OwnedFd};
    let mut fds = [0; 2];
    // SAFETY: pipe writes two new descriptors into the array it is given.
    assert_eq!(unsafe { libc::pipe(fds.as_mut_ptr()) }, 0);
    // SAFETY: both descriptors were just created and are owned here alone.
    let (read, write) = unsafe { (OwnedFd::from_raw_fd(fds[0]), OwnedFd::from_raw_fd(fds[1])) };
    drop(read);
    cmd.stdout(std::process::Stdio::from(write))
        .output()
        .expect("hopbench runs")
}

#[test]
fn output_into_a_closed_pipe_ends_quietly() {
    for args in [
        &["design"][..],
        &["plan", "--table", "--slope", "20"],
        &["info"],
    ] {
        let o = with_closed_stdout(crate::common::hopbench().args(args));
        let e = stderr(&o);
        assert_eq!(o.status.code(), Some(0), "{args:?}: {e}");
        assert!(!e.contains("panicked") && e.is_empty(), "{args:?}: {e}");
    }
}

#[test]
fn info_and_devices_use_the_robot_file_or_refuse_it() {
    let weak = robot_file(
        "info-weak",
        "supply_voltage_v = 24.0",
        "supply_voltage_v = 12.0",
    );
    let v = json(&["--robot", &weak, "info", "--json"]);
    assert_eq!(v["robot"], weak.as_str());
    assert_eq!(f(&v, "supply_voltage_v"), 12.0);
    let default = json(&["info", "--json"]);
    assert_eq!(default["robot"], Value::Null);
    assert!(f(&default, "max_motor_speed_rad_s") > f(&v, "max_motor_speed_rad_s"));
    let unknown = robot_file("info-unknown", "[bench]\n", "[bench]\nsupply_amps = 3\n");
    for cmd in ["info", "devices"] {
        let e = refused(&["--robot", "/nonexistent/robot.toml", cmd]);
        assert!(e.contains("/nonexistent/robot.toml"), "{cmd}: {e}");
        let e = refused(&["--robot", &unknown, cmd]);
        assert!(e.contains("supply_amps"), "{cmd}: {e}");
    }
}
