//! `hopbench replay`: score recorded braking responses through the ballistic model.
use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;

use super::Global;
use hopbench_bench::replay::report::PrettyJson;
use hopbench_bench::replay::{
    compare, plots, score_paths, score_paths_spooled, sidecar, ModelChoice, ReplayOptions,
};
use hopbench_model::params::Params;

/// Parses `--model` by [`ModelChoice`]'s own names, which `--help` lists (the library
/// stays free of clap).
fn model_parser() -> impl clap::builder::TypedValueParser<Value = ModelChoice> {
    use clap::builder::TypedValueParser;
    clap::builder::PossibleValuesParser::new(ModelChoice::ALL.map(ModelChoice::as_str))
        .map(|name| ModelChoice::from_name(&name).expect("one of the possible values"))
}

/// Exit status when some recording could not be read at all (the others are scored
/// and reported; each unreadable file is named on stderr).
pub const EXIT_UNREADABLE: u8 = 3;

/// Arguments of `hopbench replay`.
///
/// Exit status: 0 when every recording was read (whatever the verdicts), 3 when some
/// file could not be read at all (the readable ones are still scored), 2 for any other
/// error (no recordings, a bad tolerance, a plot that cannot be written).
#[derive(Debug, clap::Args)]
#[command(
    after_help = "Exit status: 0 every recording read (whatever the verdicts); \
    3 some file could not be read (each named on stderr; the readable ones are scored); \
    2 any other error."
)]
pub struct Args {
    /// Recordings (.mcap) or folders of them (searched recursively): a whole campaign.
    #[arg(required = true, value_name = "PATH")]
    pub paths: Vec<PathBuf>,
    /// Model that turns a braking response into a landing; `both` scores with the
    /// closed form and reports the leverage landing beside it.
    #[arg(long, value_parser = model_parser(), default_value = "closed-form")]
    pub model: ModelChoice,
    /// Tolerance on the relative distance error (0.10 = 10 %).
    #[arg(long, default_value_t = 0.10)]
    pub tolerance: f64,
    /// Print the report as JSON.
    #[arg(long, conflicts_with = "csv")]
    pub json: bool,
    /// Print the experiment rows as CSV.
    #[arg(long)]
    pub csv: bool,
    /// With --csv, print the summary rows (per slope and target) instead.
    #[arg(long, requires = "csv")]
    pub summary: bool,
    /// Write the figures (PNG and SVG) into this folder.
    #[arg(long, value_name = "DIR")]
    pub plots: Option<PathBuf>,
    /// Write the scoring results next to each recording (`<file>.replay.json`).
    #[arg(long)]
    pub sidecar: bool,
    /// Worker threads (default: one per core).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Compare the folders given (two or more, each a campaign, e.g. one per
    /// controller) side by side per slope and target: mean, spread, relative error,
    /// pass rate, settle timeouts, tracking error and braking time against the plan.
    /// With --json the comparison as JSON; with --plots its figure (compare.png/.svg).
    #[arg(long, conflicts_with_all = ["csv", "sidecar"])]
    pub compare: bool,
}

/// Replays the recordings and prints the report.
pub fn run(args: Args, global: &Global) -> anyhow::Result<ExitCode> {
    let params = Params::load_or_default(global.robot.as_deref())?;
    let options = ReplayOptions {
        params,
        model: args.model,
        tolerance: args.tolerance,
        keep_traces: args.plots.is_some() && !args.compare,
        threads: args.threads,
    };
    if args.compare {
        return run_compare(&args, &options);
    }
    if args.plots.is_none() && !args.sidecar {
        return run_spooled(&args, &options);
    }
    // Plots and sidecars need every experiment (and its trace) at hand.
    let report = score_paths(&args.paths, &options)?;
    if args.json {
        outln!("{}", serde_json::to_string_pretty(&report.to_json())?);
    } else if args.csv {
        if args.summary {
            out!("{}", report.summary_csv());
        } else {
            out!("{}", report.to_csv());
        }
    } else {
        out!("{}", report.render_table());
    }
    if args.json || args.csv {
        // The table carries the notes itself; machine formats get them on stderr.
        for note in report.file_notes() {
            eprintln!("hopbench: note: {note}");
        }
    }
    for u in &report.unreadable {
        eprintln!("hopbench: error: {}: {}", u.path.display(), u.error);
    }
    if let Some(dir) = &args.plots {
        let files = plots::write_plots(&report, &options, dir)
            .with_context(|| format!("writing plots into {}", dir.display()))?;
        eprintln!(
            "hopbench: wrote {} figures into {}",
            files.len(),
            dir.display()
        );
    }
    if args.sidecar {
        let files = sidecar::write_sidecars(&report, &options.params)?;
        eprintln!("hopbench: wrote {} sidecars", files.len());
    }
    if !report.unreadable.is_empty() {
        eprintln!(
            "hopbench: {} of {} recordings could not be read",
            report.unreadable.len(),
            report.unreadable.len() + report.files.len()
        );
        return Ok(ExitCode::from(EXIT_UNREADABLE));
    }
    Ok(ExitCode::SUCCESS)
}

/// The report of a replay without plots or sidecars, each file's experiments in a
/// temporary file and written out as they are read back: the same bytes as the
/// in-memory report, in memory that does not grow with the recordings.
fn run_spooled(args: &Args, options: &ReplayOptions) -> anyhow::Result<ExitCode> {
    let report = score_paths_spooled(&args.paths, options)?;
    if args.json {
        outln!("{}", PrettyJson(report.json()));
    } else if args.csv {
        if args.summary {
            out!("{}", report.summary_csv());
        } else {
            out!("{}", report.csv());
        }
    } else {
        out!("{}", report.table());
    }
    if args.json || args.csv {
        // The table carries the notes itself; machine formats get them on stderr.
        for note in report.file_notes()? {
            eprintln!("hopbench: note: {note}");
        }
    }
    for u in &report.unreadable {
        eprintln!("hopbench: error: {}: {}", u.path.display(), u.error);
    }
    if !report.unreadable.is_empty() {
        eprintln!(
            "hopbench: {} of {} recordings could not be read",
            report.unreadable.len(),
            report.unreadable.len() + report.files()
        );
        return Ok(ExitCode::from(EXIT_UNREADABLE));
    }
    Ok(ExitCode::SUCCESS)
}

/// `replay --compare`: the folders side by side.
fn run_compare(args: &Args, options: &ReplayOptions) -> anyhow::Result<ExitCode> {
    let cmp = compare::compare(&args.paths, options)?;
    if args.json {
        outln!("{}", serde_json::to_string_pretty(&cmp.to_json())?);
        for note in cmp.notes() {
            eprintln!("hopbench: note: {note}");
        }
    } else {
        out!("{}", cmp.render_table());
    }
    if let Some(dir) = &args.plots {
        let files = plots::write_compare_plot(&cmp, dir)
            .with_context(|| format!("writing the comparison's figure into {}", dir.display()))?;
        eprintln!(
            "hopbench: wrote {} figures into {}",
            files.len(),
            dir.display()
        );
    }
    for c in &cmp.columns {
        for u in &c.report.unreadable {
            eprintln!("hopbench: error: {}: {}", u.path.display(), u.error);
        }
    }
    Ok(if cmp.has_unreadable() {
        ExitCode::from(EXIT_UNREADABLE)
    } else {
        ExitCode::SUCCESS
    })
}
