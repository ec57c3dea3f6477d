//! `hopbench cancel ID`: cancel a job; a running one stops the motor first.
use std::process::ExitCode;

use super::daemon::{runtime, ConnectArgs};
use super::Global;
use hopbench_daemon::api::{Reply, Request};

/// Arguments of `hopbench cancel`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Job id (from `hopbench jobs`).
    pub id: u64,
    /// Where the daemon is.
    #[command(flatten)]
    pub connect: ConnectArgs,
}

/// Cancels the job.
pub fn run(args: Args, _global: &Global) -> anyhow::Result<ExitCode> {
    runtime()?.block_on(async {
        let mut c = args.connect.connect().await?;
        if let Reply::Cancelled { job } = c.request(&Request::Cancel { id: args.id }).await? {
            outln!("job {} cancelled ({})", job.id, job.spec.describe());
        }
        Ok(ExitCode::SUCCESS)
    })
}
