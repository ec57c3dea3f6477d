//! `hopbench jobs`: list the daemon's queue; pause or resume it.
use std::process::ExitCode;

use comfy_table::{presets::UTF8_FULL_CONDENSED, Table};

use super::daemon::{runtime, ConnectArgs};
use super::Global;
use hopbench_daemon::api::{Reply, Request};

/// Arguments of `hopbench jobs`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Pause the queue (the running job goes on; no new one starts).
    #[arg(long, conflicts_with = "resume")]
    pub pause: bool,
    /// Resume the queue.
    #[arg(long)]
    pub resume: bool,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
    /// Where the daemon is.
    #[command(flatten)]
    pub connect: ConnectArgs,
}

/// Lists the jobs.
pub fn run(args: Args, _global: &Global) -> anyhow::Result<ExitCode> {
    runtime()?.block_on(async {
        let mut c = args.connect.connect().await?;
        if args.pause {
            c.request(&Request::Pause).await?;
        }
        if args.resume {
            c.request(&Request::Resume).await?;
        }
        let Reply::Jobs { paused, jobs } = c.request(&Request::Jobs).await? else {
            anyhow::bail!("the daemon answered jobs with something else");
        };
        if args.json {
            outln!("{}", serde_json::json!({"paused": paused, "jobs": jobs}));
            return Ok(ExitCode::SUCCESS);
        }
        let mut t = Table::new();
        t.load_preset(UTF8_FULL_CONDENSED);
        t.set_header(["id", "state", "progress", "job", "note"]);
        for j in &jobs {
            t.add_row([
                j.id.to_string(),
                format!("{:?}", j.state).to_lowercase(),
                if j.progress.total > 0 {
                    format!("{}/{}", j.progress.done, j.progress.total)
                } else {
                    "-".into()
                },
                j.spec.describe(),
                j.error.clone().unwrap_or_default(),
            ]);
        }
        outln!("queue {}", if paused { "paused" } else { "running" });
        outln!("{t}");
        Ok(ExitCode::SUCCESS)
    })
}
