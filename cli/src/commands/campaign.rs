//! `hopbench campaign`: check a campaign file and its plan, or run it.
use std::path::PathBuf;
use std::process::ExitCode;

use std::io::IsTerminal;

use indicatif::{ProgressBar, ProgressStyle};

use super::Global;
use crate::shutdown::{self, EXIT_INTERRUPTED};
use hopbench_bench::campaign::flight::Target;
use hopbench_bench::campaign::runner::{self, Prepared, RunOptions, RunSummary};
use hopbench_bench::campaign::{Progress, Step};
use hopbench_bench::link::transport::DeviceSpec;

/// Arguments of `hopbench campaign`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// What to do with the campaign.
    #[command(subcommand)]
    pub action: Action,
}

/// The campaign actions.
#[derive(Debug, clap::Subcommand)]
pub enum Action {
    /// Validate the file and print the plan, with every skipped point and the
    /// planner's reason; nothing moves.
    Check(CheckArgs),
    /// Fly the campaign: plan, run and record every experiment, retry invalid ones,
    /// print the replay report.
    Run(RunArgs),
}

/// Arguments of `hopbench campaign check`.
#[derive(Debug, clap::Args)]
pub struct CheckArgs {
    /// Campaign file (TOML).
    pub file: PathBuf,
    /// Print the resolved plan as JSON.
    #[arg(long)]
    pub json: bool,
}

/// Arguments of `hopbench campaign run`.
#[derive(Debug, clap::Args)]
pub struct RunArgs {
    /// Campaign file (TOML).
    pub file: PathBuf,
    /// Device: `auto` (the attached MKR1000), `mock` (simulated, in process) or a
    /// serial device path.
    #[arg(long, default_value = "auto")]
    pub device: DeviceSpec,
    /// Output folder for recordings, journal, campaign, robot file and plan
    /// (default: `campaign-runs/<name>-<UTC time>` under the current folder; with
    /// `--resume`, the latest such folder).
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
    /// Continue the campaign journaled in the output folder with its first
    /// unfinished experiment.
    #[arg(long)]
    pub resume: bool,
    /// Print the result as JSON (plan, attempts, report); no progress bar.
    #[arg(long)]
    pub json: bool,
    /// Experiments flown at once with the mock (default: one per core); a real
    /// device always flies one at a time.
    #[arg(long, value_name = "N")]
    pub workers: Option<usize>,
    /// Wiring faults of `--device mock`.
    #[command(flatten)]
    pub wiring: super::mock::WiringArgs,
}

/// Folder under the current one that holds campaign runs without `--out`.
pub const RUNS_DIR: &str = "campaign-runs";

/// `YYYYmmdd-HHMMSS` (UTC) of `t`, for run folder names that sort by time.
pub fn utc_stamp(t: std::time::SystemTime) -> String {
    let secs = t
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs()) as i64;
    let (days, rem) = (secs.div_euclid(86_400), secs.rem_euclid(86_400));
    // Civil date from days since 1970-01-01 (proleptic Gregorian calendar).
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!(
        "{year:04}{month:02}{day:02}-{:02}{:02}{:02}",
        rem / 3600,
        rem / 60 % 60,
        rem % 60
    )
}

/// The most recent run folder of campaign `name` under [`RUNS_DIR`] (for
/// `--resume` without `--out`).
fn latest_run(name: &str) -> anyhow::Result<PathBuf> {
    let prefix = format!("{name}-");
    let mut runs: Vec<PathBuf> = std::fs::read_dir(RUNS_DIR)
        .map(|d| {
            d.filter_map(Result::ok)
                .filter(|e| e.file_name().to_string_lossy().starts_with(&prefix))
                .map(|e| e.path())
                .collect()
        })
        .unwrap_or_default();
    runs.sort();
    runs.pop().ok_or_else(|| {
        anyhow::anyhow!(
            "nothing to resume: no run of campaign {name:?} under {RUNS_DIR}/; pass --out DIR"
        )
    })
}

/// Runs the chosen action.
pub fn run(args: Args, global: &Global) -> anyhow::Result<ExitCode> {
    match args.action {
        Action::Check(a) => check(a, global),
        Action::Run(a) => run_campaign(a, global),
    }
}

fn check(args: CheckArgs, global: &Global) -> anyhow::Result<ExitCode> {
    let prepared = Prepared::load(&args.file, global.robot.as_deref())?;
    if args.json {
        outln!("{}", prepared.plan.to_json());
    } else {
        out!("{}", prepared.plan.render());
    }
    Ok(ExitCode::SUCCESS)
}

fn run_campaign(args: RunArgs, global: &Global) -> anyhow::Result<ExitCode> {
    // Everything is checked before anything moves.
    let mut prepared = Prepared::load(&args.file, global.robot.as_deref())?;
    args.wiring.apply(&mut prepared.params)?;
    let out = match (&args.out, args.resume) {
        (Some(out), _) => out.clone(),
        (None, false) => PathBuf::from(RUNS_DIR).join(format!(
            "{}-{}",
            prepared.campaign.name,
            utc_stamp(std::time::SystemTime::now())
        )),
        (None, true) => latest_run(&prepared.campaign.name)?,
    };
    if !args.json {
        out!("{}", prepared.plan.render());
        outln!("output folder: {}", out.display());
    }
    let options = RunOptions {
        target: Target::from_spec(&args.device)?,
        out,
        resume: args.resume,
        workers: args.workers,
        mock_faults: Default::default(),
    };
    let shutdown = shutdown::token()?;
    let bar = progress_bar(!args.json);
    let summary = runner::run(&prepared, &options, &shutdown, |p| show_progress(&bar, p));
    bar.finish_and_clear();
    let summary = summary?;
    if args.json {
        print_json(&prepared, &summary)?;
    } else {
        print_text(&prepared, &summary)?;
    }
    if summary.interrupted {
        eprintln!(
            "hopbench: campaign interrupted (motor stopped); {} of {} experiments done; \
             continue with: hopbench campaign run {} --out {} --resume",
            summary.tally.experiments(),
            prepared.plan.experiments.len(),
            args.file.display(),
            summary.out.display()
        );
        return Ok(ExitCode::from(EXIT_INTERRUPTED));
    }
    Ok(ExitCode::SUCCESS)
}

/// The progress bar on stderr (hidden unless `show` and stderr is a terminal).
fn progress_bar(show: bool) -> ProgressBar {
    let bar = if show && std::io::stderr().is_terminal() {
        ProgressBar::new(0)
    } else {
        ProgressBar::hidden()
    };
    bar.set_style(
        ProgressStyle::with_template(
            "{spinner} [{elapsed_precise}] {bar:30} {pos}/{len} experiments, ETA {eta} · {msg}",
        )
        .expect("valid template"),
    );
    bar
}

/// Draws one report of the runner's progress.
fn show_progress(bar: &ProgressBar, p: Progress<'_>) {
    bar.set_length(p.total);
    bar.set_position(p.done);
    match p.step {
        None => bar.reset_eta(),
        Some(Step::Attempt { tally, .. }) => bar.set_message(runner::progress_message(tally)),
        Some(Step::Hop(_)) => {}
    }
}

fn print_text(prepared: &Prepared, s: &RunSummary) -> anyhow::Result<()> {
    if let Some(report) = &s.report {
        // Written as it is rendered, a file's experiments at a time.
        out!("{}", report.table());
    }
    if s.resumed_attempts > 0 {
        outln!(
            "resumed: {} attempt(s) were already journaled",
            s.resumed_attempts
        );
    }
    let retried = s.retried()?;
    if !retried.is_empty() {
        outln!("retried ({}):", retried.len());
        for e in retried {
            outln!(
                "  {} attempt {}: {}",
                e.id,
                e.attempt,
                e.reason.as_deref().unwrap_or("invalid")
            );
        }
    }
    let invalid = s.still_invalid()?;
    if !invalid.is_empty() {
        outln!(
            "still invalid after {} attempt(s) ({}):",
            prepared.campaign.max_attempts,
            invalid.len()
        );
        for e in invalid {
            outln!("  {}: {}", e.id, e.reason.as_deref().unwrap_or("invalid"));
        }
    }
    if !prepared.plan.skipped.is_empty() {
        outln!("skipped (the planner cannot fly them):");
        for p in &prepared.plan.skipped {
            outln!("  {p}");
        }
    }
    let ratio = if s.wall_s > 0.0 {
        s.device_time_s / s.wall_s
    } else {
        0.0
    };
    outln!(
        "flew {} attempt(s) on {} worker(s): {:.1} s of device time in {:.2} s wall ({:.0}x); \
         recordings in {}",
        s.flown,
        s.workers,
        s.device_time_s,
        s.wall_s,
        ratio,
        s.out.display()
    );
    Ok(())
}

fn print_json(prepared: &Prepared, s: &RunSummary) -> anyhow::Result<()> {
    // Streamed: a long campaign's result is never held whole as JSON.
    outln!(
        "{}",
        hopbench_bench::replay::report::PrettyJson(s.json(prepared))
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::{Duration, UNIX_EPOCH};

    #[test]
    fn stamps_are_utc_civil_times() {
        assert_eq!(utc_stamp(UNIX_EPOCH), "19700101-000000");
        let t = |s: u64| utc_stamp(UNIX_EPOCH + Duration::from_secs(s));
        assert_eq!(t(951_782_400), "20000229-000000");
        assert_eq!(t(1_765_596_599), "20251213-032959");
        assert_eq!(t(4_107_542_400), "21000301-000000");
    }
}
