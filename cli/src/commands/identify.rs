//! `hopbench identify`: fits the motor parameters J, b, K, L, R to recordings and
//! prints them with their uncertainty; optionally writes a robot file and a plot.
use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use comfy_table::{presets::UTF8_FULL_CONDENSED, Table};

use super::Global;
use hopbench_bench::identify::{self, plot, Dataset, Extra, Fixed, Identification, Options};
use hopbench_model::params::Params;

/// Arguments of `hopbench identify`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Recordings (MCAP) with spin-up, hold and braking phases, fitted together.
    #[arg(required = true, value_name = "PATH")]
    pub paths: Vec<PathBuf>,
    /// Parameters held at known values, e.g. `J=3.42e-5,R=11.36` (names J, b, K, L, R).
    #[arg(long, value_name = "NAME=VALUE,...")]
    pub fix: Option<String>,
    /// Writes a robot file: the `--robot` file (or the default) with the identified
    /// motor section, accepted by every command through `--robot`.
    #[arg(long, value_name = "FILE")]
    pub out: Option<PathBuf>,
    /// Prints JSON instead of a table.
    #[arg(long)]
    pub json: bool,
    /// Also fits a Coulomb friction torque (not in dC10; its mock has one). Without
    /// it such friction shows up as a too-large b.
    #[arg(long)]
    pub coulomb: bool,
    /// Also fits an offset of the current sensor (measured = true + offset).
    #[arg(long)]
    pub current_offset: bool,
    /// Writes measured and simulated speed and current (PNG, or SVG for `.svg`).
    #[arg(long, value_name = "FILE")]
    pub plot: Option<PathBuf>,
}

/// Runs the identification and reports it.
pub fn run(args: Args, global: &Global) -> anyhow::Result<ExitCode> {
    let base = Params::load_or_default(global.robot.as_deref())?;
    let fixed = match &args.fix {
        Some(text) => Fixed::parse(text)?,
        None => Fixed::none(),
    };
    let data = Dataset::read(&args.paths)?.with_current_limit(base.bench.supply_current_limit_a);
    let id = identify::identify(
        &data,
        &Options {
            fixed,
            fallback: base.motor,
            extras: [
                (args.coulomb, Extra::Coulomb),
                (args.current_offset, Extra::CurrentOffset),
            ]
            .into_iter()
            .filter_map(|(on, x)| on.then_some(x))
            .collect(),
        },
    )?;
    if let Some(out) = &args.out {
        let mut robot = base.clone();
        robot.motor = id.motor;
        let sources: Vec<String> = data.series.iter().map(|s| s.source.clone()).collect();
        let text = format!(
            "# Motor section identified by hopbench identify from {}.\n{}",
            sources.join(", "),
            robot.to_toml_string()
        );
        // Never write a file that the other commands would refuse.
        Params::from_toml_str(&text, &out.display().to_string())
            .context("the identified robot file does not validate")?;
        std::fs::write(out, text).with_context(|| format!("cannot write {}", out.display()))?;
    }
    if let Some(path) = &args.plot {
        plot::write_plot(path, &data, &id)?;
    }
    if args.json {
        outln!("{}", serde_json::to_string_pretty(&id)?);
    } else {
        print_text(&data, &id);
        if let Some(out) = &args.out {
            outln!("robot file written: {}", out.display());
        }
        if let Some(p) = &args.plot {
            outln!("plot written: {}", p.display());
        }
    }
    Ok(ExitCode::SUCCESS)
}

fn print_text(data: &Dataset, id: &Identification) {
    for s in &id.series {
        let phases: Vec<String> = s.phases.iter().map(|(k, v)| format!("{k} {v}")).collect();
        outln!(
            "{}: {} samples every {} ms ({})",
            s.source,
            s.samples,
            s.step_s * 1e3,
            phases.join(", ")
        );
        for d in &s.damage {
            outln!("{}: {d}", s.source);
        }
    }
    let mut t = Table::new();
    t.load_preset(UTF8_FULL_CONDENSED).set_header(vec![
        "param",
        "value",
        "unit",
        "std error",
        "95 % interval",
        "linear start",
        "",
    ]);
    for e in &id.params {
        let (se, ci) = match (e.std_error, e.relative_std_error, e.ci95) {
            (Some(se), Some(rel), Some([lo, hi])) => (
                format!("{se:.3e} ({:.2} %)", rel * 100.0),
                format!("[{lo:.4e}, {hi:.4e}]"),
            ),
            _ => ("-".into(), "-".into()),
        };
        let note = if e.fixed {
            "fixed"
        } else if e.poorly_determined {
            "poorly determined"
        } else {
            ""
        };
        t.add_row(vec![
            e.param.symbol().to_string(),
            format!("{:.4e}", e.value),
            e.unit.to_string(),
            se,
            ci,
            format!("{:.3e}", e.linear_start),
            note.to_string(),
        ]);
    }
    outln!("{t}");
    for e in &id.effects {
        outln!(
            "{}: {:.4e} {} (std error {:.2e})",
            e.name,
            e.value,
            e.unit,
            e.std_error
        );
    }
    outln!(
        "RMS residual: speed {:.4} rad/s, current {:.5} A ({} samples, {} residuals, {} evaluations)",
        id.rms_speed_rad_s,
        id.rms_current_a,
        data.samples(),
        id.residuals,
        id.evaluations
    );
    if id.poorly_determined.is_empty() {
        outln!(
            "every free parameter is determined to within {:.0} %",
            identify::uncertainty::POORLY_DETERMINED * 100.0
        );
    }
    for w in &id.weak_directions {
        let combo: Vec<String> = w
            .components
            .iter()
            .map(|(p, c)| format!("{c:+.2} ln {p}"))
            .collect();
        outln!(
            "the data cannot distinguish: {} (standard error {:.1} %)",
            combo.join(" "),
            w.std_error * 100.0
        );
    }
}
