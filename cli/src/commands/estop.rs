//! `hopbench estop`: emergency stop through the daemon: outputs off, job aborted,
//! queue paused.
use std::process::ExitCode;

use super::daemon::{runtime, ConnectArgs};
use super::Global;
use hopbench_daemon::api::{Reply, Request};

/// Arguments of `hopbench estop`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Where the daemon is.
    #[command(flatten)]
    pub connect: ConnectArgs,
}

/// Sends the emergency stop.
pub fn run(args: Args, _global: &Global) -> anyhow::Result<ExitCode> {
    runtime()?.block_on(async {
        let mut c = args.connect.connect().await?;
        if let Reply::EmergencyStopped {
            device_reached,
            aborted_job,
        } = c.request(&Request::EmergencyStop).await?
        {
            outln!(
                "emergency stop {}; {}; queue paused (resume with `hopbench jobs --resume`)",
                if device_reached {
                    "sent to the device"
                } else {
                    "NOT delivered: no device connected"
                },
                aborted_job
                    .map(|id| format!("job {id} aborted"))
                    .unwrap_or_else(|| "no job was running".into())
            );
            if !device_reached {
                return Ok(ExitCode::FAILURE);
            }
        }
        Ok(ExitCode::SUCCESS)
    })
}
