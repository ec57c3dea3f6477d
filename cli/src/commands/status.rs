//! `hopbench status`: the daemon, its device, link and current job.
use std::process::ExitCode;

use super::daemon::{runtime, ConnectArgs};
use super::Global;
use hopbench_daemon::api::{DeviceState, Reply, Request};

/// Arguments of `hopbench status`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
    /// Where the daemon is.
    #[command(flatten)]
    pub connect: ConnectArgs,
}

/// Prints the status.
pub fn run(args: Args, _global: &Global) -> anyhow::Result<ExitCode> {
    runtime()?.block_on(async {
        let mut c = args.connect.connect().await?;
        let Reply::Status(s) = c.request(&Request::Status).await? else {
            anyhow::bail!("the daemon answered status with something else");
        };
        if args.json {
            outln!("{}", serde_json::to_string(&s)?);
            return Ok(ExitCode::SUCCESS);
        }
        let d = &s.device;
        outln!("hopbench daemon {} (pid {}, up {} s), data {}", s.version, s.pid, s.uptime_s, s.data_dir.display());
        match d.state {
            DeviceState::Connected => outln!(
                "device {}: connected on {}, firmware {} ({}), id {}, protocol {}, {} reconnection(s)",
                d.requested,
                d.port.as_deref().unwrap_or("?"),
                d.firmware_version.as_deref().unwrap_or("?"),
                d.build_id.as_deref().unwrap_or("?"),
                d.device_id.as_deref().unwrap_or("?"),
                d.protocol_version.map(|v| v.to_string()).unwrap_or_else(|| "?".into()),
                d.reconnects
            ),
            DeviceState::Disconnected => outln!(
                "device {}: DISCONNECTED{}",
                d.requested,
                d.last_error.as_deref().map(|e| format!(" ({e})")).unwrap_or_default()
            ),
        }
        let h = &s.link.host;
        outln!(
            "link: {} frames, {} rejected (crc {}, cobs {}, undecodable {}), {} gaps; {} samples, {} lost",
            h.frames_received,
            h.bad_crc + h.bad_cobs + h.undecodable + h.oversize + h.wrong_version,
            h.bad_crc,
            h.bad_cobs,
            h.undecodable,
            h.sequence_gaps,
            s.link.samples,
            s.link.samples_lost
        );
        if let Some(dev) = &s.link.device {
            outln!(
                "device link: {} frames sent, {} samples dropped for a full transmit buffer, {} tick overruns",
                dev.frames_sent,
                dev.telemetry_dropped,
                dev.tick_overruns
            );
        }
        outln!("queue {}, {} waiting", if s.paused { "paused" } else { "running" }, s.queued);
        match &s.current {
            Some(j) => outln!("current: job {} {} ({}/{})", j.id, j.spec.describe(), j.progress.done, j.progress.total),
            None => outln!("current: none"),
        }
        outln!("live: {} subscriber(s), {} message(s) dropped for slow ones", s.live.subscribers, s.live.dropped);
        Ok(ExitCode::SUCCESS)
    })
}
