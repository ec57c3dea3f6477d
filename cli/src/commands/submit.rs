//! `hopbench submit`: queue a campaign file or a single brake on the daemon.
use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;

use super::daemon::{runtime, ConnectArgs};
use super::Global;
use hopbench_daemon::api::{JobSpec, Reply, Request};

/// Arguments of `hopbench submit`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Campaign file (TOML) to queue; omit with --omega/--brake-time or --slope/--distance.
    pub file: Option<PathBuf>,
    /// Queue a traverse of this many metres (with --slope, --tolerance, --max-hop).
    #[arg(long, conflicts_with_all = ["file", "omega", "brake_time"])]
    pub traverse: Option<f64>,
    /// Traverse: done within this distance of the goal, m.
    #[arg(long, default_value_t = 5.0)]
    pub tolerance: f64,
    /// Traverse: longest single hop, m.
    #[arg(long)]
    pub max_hop: Option<f64>,
    /// Single brake: flywheel speed, rad/s.
    #[arg(long, allow_hyphen_values = true)]
    pub omega: Option<f64>,
    /// Single brake: braking time, s.
    #[arg(long)]
    pub brake_time: Option<f64>,
    /// Single brake planned from a slope, deg.
    #[arg(long, allow_hyphen_values = true)]
    pub slope: Option<f64>,
    /// Single brake planned for a distance, m.
    #[arg(long)]
    pub distance: Option<f64>,
    /// Brake or traverse: controller kind (paper, state-feedback or integral; the
    /// daemon checks it at submission). A campaign file names its own.
    #[arg(long, value_name = "KIND", conflicts_with = "file")]
    pub controller: Option<String>,
    /// Print the reply as JSON.
    #[arg(long)]
    pub json: bool,
    /// Where the daemon is.
    #[command(flatten)]
    pub connect: ConnectArgs,
}

/// Queues the job and prints its id.
pub fn run(args: Args, _global: &Global) -> anyhow::Result<ExitCode> {
    let job = match (&args.file, args.traverse) {
        (None, Some(distance_m)) => JobSpec::Traverse {
            distance_m,
            tolerance_m: args.tolerance,
            slope_deg: args.slope.unwrap_or(0.0),
            max_hop_m: args.max_hop,
            controller: args.controller.clone(),
        },
        _ => match &args.file {
            Some(file) => {
                let path = std::fs::canonicalize(file)
                    .with_context(|| format!("campaign file {}", file.display()))?;
                let toml = std::fs::read_to_string(&path)
                    .with_context(|| format!("campaign file {}", path.display()))?;
                JobSpec::Campaign { path, toml }
            }
            None => JobSpec::Brake {
                omega_rad_s: args.omega,
                brake_time_s: args.brake_time,
                slope_deg: args.slope,
                distance_m: args.distance,
                controller: args.controller.clone(),
            },
        },
    };
    runtime()?.block_on(async {
        let mut c = args.connect.connect().await?;
        let reply = c.request(&Request::Submit { job }).await?;
        if let Reply::Submitted { job } = &reply {
            if args.json {
                outln!("{}", serde_json::to_string(job)?);
            } else {
                outln!("job {} queued: {}", job.id, job.spec.describe());
            }
        }
        Ok(ExitCode::SUCCESS)
    })
}
