//! `hopbench design`: the motor's discrete model, the pole-placement gains K and G, the
//! closed-loop poles and the simulated step response's settling time and overshoot;
//! `--integral` designs the integral state feedback (the state augmented with the
//! integral of the speed error, the dominant pair from the same targets, the third pole
//! at the open-loop electrical pole and G from its step, `hopbench_model::design`).
use std::process::ExitCode;

use anyhow::{bail, Context};
use nalgebra::{Matrix2, Vector2};
use serde_json::json;

use super::Global;
use hopbench_model::design::{
    design, design_integral, Design, PoleSpec, SimSpec, C64, INTEGRAL_RULE_STEP_RAD_S,
};
use hopbench_model::motor::MotorModel;
use hopbench_model::params::Params;

/// Arguments of `hopbench design`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Sample time, s (default: the robot file's bench.sample_time_s).
    #[arg(long, value_name = "S")]
    pub ts: Option<f64>,
    /// 2 % settling time the poles are derived from, s.
    #[arg(long, value_name = "S", default_value_t = 0.1, conflicts_with_all = ["poles_s", "poles_z"])]
    pub settling: f64,
    /// Overshoot the poles are derived from, percent (0 = critically damped).
    #[arg(long, value_name = "PCT", default_value_t = 0.0, conflicts_with_all = ["poles_s", "poles_z"])]
    pub overshoot: f64,
    /// Explicit s-plane poles: two reals or a conjugate pair, e.g. "-38.85+12.59j,-38.85-12.59j"
    /// (one complex pole implies its conjugate).
    #[arg(
        long,
        value_name = "LIST",
        allow_hyphen_values = true,
        conflicts_with = "poles_z"
    )]
    pub poles_s: Option<String>,
    /// Explicit z-plane poles, same format as --poles-s.
    #[arg(long, value_name = "LIST", allow_hyphen_values = true)]
    pub poles_z: Option<String>,
    /// Replace the computed Phi by this one, row-major "a,b,c,d".
    #[arg(
        long,
        value_name = "a,b,c,d",
        allow_hyphen_values = true,
        requires = "gamma"
    )]
    pub phi: Option<String>,
    /// Replace the computed Gamma by this one, "e,f".
    #[arg(long, value_name = "e,f", allow_hyphen_values = true, requires = "phi")]
    pub gamma: Option<String>,
    /// Reference of the simulated step from rest, rad/s.
    #[arg(long, value_name = "RAD_S", default_value_t = 300.0)]
    pub step: f64,
    /// Simulated duration, s.
    #[arg(long, value_name = "S", default_value_t = 1.0)]
    pub duration: f64,
    /// Integral state feedback: pole placement on [omega, i, z], z the integral of
    /// the speed error, the third pole at the open-loop electrical pole, G the largest
    /// whose 100 rad/s step meets the overshoot target; prints the integral gain ki
    /// beside K and G.
    #[arg(long)]
    pub integral: bool,
    /// Print JSON (unrounded) instead of text.
    #[arg(long)]
    pub json: bool,
}

/// Parses "a,b,..." into exactly `n` finite numbers.
fn parse_list(what: &str, text: &str, n: usize) -> anyhow::Result<Vec<f64>> {
    let v: Vec<f64> = text
        .split(',')
        .map(|s| {
            let s = s.trim();
            s.parse::<f64>()
                .ok()
                .filter(|x| x.is_finite())
                .with_context(|| format!("{what}: `{s}` is not a finite number"))
        })
        .collect::<anyhow::Result<_>>()?;
    if v.len() != n {
        bail!("{what} needs {n} comma-separated numbers, got {}", v.len());
    }
    Ok(v)
}

/// Parses one or two complex poles; a single complex pole brings its conjugate.
pub fn parse_poles(what: &str, text: &str) -> anyhow::Result<[C64; 2]> {
    let v: Vec<C64> = text
        .split(',')
        .map(|s| {
            let s = s.trim();
            s.parse::<C64>()
                .ok()
                .filter(|c| c.re.is_finite() && c.im.is_finite())
                .with_context(|| {
                    format!("{what}: `{s}` is not a complex number like -38.85+12.59j")
                })
        })
        .collect::<anyhow::Result<_>>()?;
    match v.as_slice() {
        [p] if p.im != 0.0 => Ok([*p, p.conj()]),
        [p] => bail!("{what}: a single real pole {} needs a second one", p.re),
        [p, q] => Ok([*p, *q]),
        _ => bail!("{what} needs one or two poles, got {}", v.len()),
    }
}

fn c_json(c: &C64) -> serde_json::Value {
    json!([c.re, c.im])
}

fn c_text(c: &C64) -> String {
    format!("{:.4}{:+.4}j", c.re, c.im)
}

/// Runs the design and prints it.
pub fn run(args: Args, global: &Global) -> anyhow::Result<ExitCode> {
    let params = Params::load_or_default(global.robot.as_deref())?;
    let ts = args.ts.unwrap_or(params.bench.sample_time_s);
    let motor = MotorModel::new(params.motor);
    let plant = match (&args.phi, &args.gamma) {
        (Some(phi), Some(gamma)) => {
            let p = parse_list("--phi", phi, 4)?;
            let g = parse_list("--gamma", gamma, 2)?;
            hopbench_model::design::Plant {
                phi: Matrix2::new(p[0], p[1], p[2], p[3]),
                gamma: Vector2::new(g[0], g[1]),
                ts,
                continuous: None,
            }
        }
        _ => {
            let d = motor.discretize(ts)?;
            hopbench_model::design::Plant {
                phi: d.phi,
                gamma: d.gamma,
                ts,
                continuous: Some(motor.continuous()),
            }
        }
    };
    let poles = match (&args.poles_s, &args.poles_z) {
        (Some(s), _) => PoleSpec::S(parse_poles("--poles-s", s)?),
        (None, Some(z)) => PoleSpec::Z(parse_poles("--poles-z", z)?),
        (None, None) => PoleSpec::Response {
            settling_s: args.settling,
            overshoot_pct: args.overshoot,
        },
    };
    let sim = SimSpec {
        step_rad_s: args.step,
        supply_v: params.bench.supply_voltage_v,
        duration_s: args.duration,
    };
    let d = if args.integral {
        design_integral(&plant, &poles, &sim)?
    } else {
        design(&plant, &poles, &sim)?
    };
    if args.json {
        outln!("{}", serde_json::to_string_pretty(&to_json(&d))?);
    } else {
        print_text(&d, &sim);
    }
    Ok(ExitCode::SUCCESS)
}

/// The design as the JSON object of `--json` (never rounded).
pub fn to_json(d: &Design) -> serde_json::Value {
    json!({
        "ts_s": d.ts,
        "phi": [[d.phi[(0, 0)], d.phi[(0, 1)]], [d.phi[(1, 0)], d.phi[(1, 1)]]],
        "gamma": [d.gamma[0], d.gamma[1]],
        "k": [d.k[0], d.k[1]],
        "g": d.g,
        "k_continuous": d.k_continuous.map(|k| [k[0], k[1]]),
        "g_continuous": d.g_continuous,
        "poles_z": d.poles_z.iter().map(c_json).collect::<Vec<_>>(),
        "poles_s": d.poles_s.iter().map(c_json).collect::<Vec<_>>(),
        "settling_time_s": d.settling_time_s,
        "overshoot_pct": d.overshoot_pct,
        "integral": d.integral_pole.is_some(),
        "ki": d.ki,
        "integral_pole_z": d.integral_pole.map(|(z, _)| c_json(&z)),
        "integral_pole_s": d.integral_pole.map(|(_, s)| c_json(&s)),
        "g_dc21": d.g_dc21,
        "linear_step": d.linear_step.map(|l| json!({
            "settling_time_s": l.settling_time_s,
            "overshoot_pct": l.overshoot_pct,
        })),
    })
}

fn print_text(d: &Design, sim: &SimSpec) {
    outln!("sample time  Ts = {} s", d.ts);
    outln!(
        "Phi   = [[{:.4}, {:.4}], [{:.4}, {:.4}]]",
        d.phi[(0, 0)],
        d.phi[(0, 1)],
        d.phi[(1, 0)],
        d.phi[(1, 1)]
    );
    outln!("Gamma = [{:.4}, {:.4}]", d.gamma[0], d.gamma[1]);
    outln!(
        "K     = [{:.4}, {:.4}]   (discrete, Ackermann)",
        d.k[0],
        d.k[1]
    );
    match d.g_dc21 {
        Some(g_dc) => outln!(
            "G     = {:.4}   (largest in [0, {g_dc:.4} (dC21)] whose {} rad/s step meets the overshoot target)",
            d.g,
            INTEGRAL_RULE_STEP_RAD_S
        ),
        None => outln!("G     = {:.4}   (dC21)", d.g),
    }
    if let Some((z, s)) = d.integral_pole {
        outln!(
            "ki    = {:.4}   (integral gain, V per rad; Ackermann on [omega, i, z])",
            d.ki
        );
        outln!(
            "third pole z = {}, s = {}   (the open-loop electrical pole, or the pair's real part if faster)",
            c_text(&z),
            c_text(&s)
        );
    }
    if let (Some(k), Some(g)) = (d.k_continuous, d.g_continuous) {
        outln!(
            "Kc    = [{:.4}, {:.4}]   (continuous, Ackermann)",
            k[0],
            k[1]
        );
        outln!("Gc    = {g:.4}   (dC20)");
    }
    outln!(
        "poles z = {}, {}",
        c_text(&d.poles_z[0]),
        c_text(&d.poles_z[1])
    );
    outln!(
        "poles s = {}, {}",
        c_text(&d.poles_s[0]),
        c_text(&d.poles_s[1])
    );
    match d.settling_time_s {
        Some(t) => outln!(
            "step to {} rad/s at +/-{} V: settling (2 %) {:.4} s, overshoot {:.2} %",
            sim.step_rad_s,
            sim.supply_v,
            t,
            d.overshoot_pct
        ),
        None => outln!(
            "step to {} rad/s at +/-{} V: not settled within {} s, overshoot {:.2} %",
            sim.step_rad_s,
            sim.supply_v,
            sim.duration_s,
            d.overshoot_pct
        ),
    }
    if let Some(l) = d.linear_step {
        match l.settling_time_s {
            Some(t) => outln!(
                "step too small to clip: settling (2 %) {t:.4} s, overshoot {:.2} %",
                l.overshoot_pct
            ),
            None => outln!(
                "step too small to clip: not settled, overshoot {:.2} %",
                l.overshoot_pct
            ),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pole_lists() {
        let p = parse_poles("x", "-38.85+12.59j").unwrap();
        assert_eq!(p, [C64::new(-38.85, 12.59), C64::new(-38.85, -12.59)]);
        let p = parse_poles("x", "-40, -50").unwrap();
        assert_eq!(p, [C64::new(-40.0, 0.0), C64::new(-50.0, 0.0)]);
        assert!(parse_poles("x", "-40").is_err());
        assert!(parse_poles("x", "abc").is_err());
        assert!(parse_poles("x", "1,2,3").is_err());
        assert!(parse_list("--phi", "1,2,3", 4).is_err());
        assert!(parse_list("--phi", "1,2,nan,4", 4).is_err());
    }
}
