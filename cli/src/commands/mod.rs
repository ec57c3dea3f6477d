//! The command line: one module per subcommand, each with its `Args` and `run`.
//!
//! This is the edge of the program, so errors are `anyhow` here and typed
//! (`thiserror`) everywhere below.
use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};

pub mod brake;
pub mod campaign;
pub mod cancel;
pub mod daemon;
pub mod design;
pub mod devices;
pub mod estop;
pub mod hop;
pub mod identify;
pub mod info;
pub mod jobs;
pub mod mock;
pub mod plan;
pub mod replay;
pub mod selftest;
pub mod status;
pub mod submit;
pub mod traverse;
pub mod watch;

/// hopbench: design, plan, run, record and score flywheel-brake hops of INAHOPPER.
#[derive(Debug, Parser)]
#[command(name = "hopbench", version, about, long_about = None)]
pub struct Cli {
    /// Options shared by every command.
    #[command(flatten)]
    pub global: Global,
    /// What to do.
    #[command(subcommand)]
    pub command: Command,
}

/// Options accepted by every command.
#[derive(Debug, Clone, clap::Args)]
pub struct Global {
    /// Robot, motor and bench parameter file (TOML) replacing the compiled-in
    /// defaults (the paper's tables).
    #[arg(long, global = true, value_name = "FILE")]
    pub robot: Option<PathBuf>,
}

/// The subcommands.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Print the host version, protocol version and schema fingerprint.
    Info(info::Args),
    /// Run one braking experiment (spin-up, hold, brake) and record it to MCAP.
    Brake(brake::Args),
    /// Serve the simulated bench on a pseudo-terminal.
    Mock(mock::Args),
    /// List serial ports with their USB ids.
    Devices(devices::Args),
    /// Identify the motor parameters J, b, K, L, R from recordings.
    Identify(identify::Args),
    /// Check a bench's wiring and sensors, open loop first, before the first brake.
    Selftest(selftest::Args),
    /// Design the speed controller: discrete model, K, G, poles, simulated step.
    Design(design::Args),
    /// Predict a hop from a braking response (or sweep the braking torque).
    Hop(hop::Args),
    /// Plan a hop, the paper's table, or a traverse of several hops.
    Plan(plan::Args),
    /// Score recorded braking responses: landing distances, verdicts, summaries.
    Replay(replay::Args),
    /// Fly a campaign of braking experiments, or check its plan.
    Campaign(campaign::Args),
    /// Cover a long distance hop after hop, each planned from the last landing.
    Traverse(traverse::Args),
    /// Run the bench daemon: owns the device, runs the job queue, serves the API.
    Daemon(daemon::Args),
    /// Queue a campaign file or a single brake on the daemon.
    Submit(submit::Args),
    /// List the daemon's jobs; pause or resume its queue.
    Jobs(jobs::Args),
    /// Cancel a daemon job (a running one stops the motor first).
    Cancel(cancel::Args),
    /// Show the daemon, device, link and current job.
    Status(status::Args),
    /// Draw the live speed and current from the daemon.
    Watch(watch::Args),
    /// Emergency stop through the daemon.
    Estop(estop::Args),
}

/// Parses the process arguments and runs the chosen command.
/// A default output path named after the unix time, `{prefix}{seconds}{suffix}` (a
/// run without `--out` never overwrites an earlier one started a second before).
pub fn stamped_path(prefix: &str, suffix: &str) -> PathBuf {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0);
    PathBuf::from(format!("{prefix}{secs}{suffix}"))
}

pub fn main() -> anyhow::Result<ExitCode> {
    let cli = Cli::parse();
    match cli.command {
        Command::Info(args) => info::run(args, &cli.global),
        Command::Brake(args) => brake::run(args, &cli.global),
        Command::Mock(args) => mock::run(args, &cli.global),
        Command::Devices(args) => devices::run(args, &cli.global),
        Command::Identify(args) => identify::run(args, &cli.global),
        Command::Selftest(args) => selftest::run(args, &cli.global),
        Command::Design(args) => design::run(args, &cli.global),
        Command::Hop(args) => hop::run(args, &cli.global),
        Command::Plan(args) => plan::run(args, &cli.global),
        Command::Replay(args) => replay::run(args, &cli.global),
        Command::Campaign(args) => campaign::run(args, &cli.global),
        Command::Traverse(args) => traverse::run(args, &cli.global),
        Command::Daemon(args) => daemon::run(args, &cli.global),
        Command::Submit(args) => submit::run(args, &cli.global),
        Command::Jobs(args) => jobs::run(args, &cli.global),
        Command::Cancel(args) => cancel::run(args, &cli.global),
        Command::Status(args) => status::run(args, &cli.global),
        Command::Watch(args) => watch::run(args, &cli.global),
        Command::Estop(args) => estop::run(args, &cli.global),
    }
}
