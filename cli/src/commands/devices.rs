//! `hopbench devices`: the serial ports with their USB ids, MKR1000 boards marked.
use std::process::ExitCode;

use super::Global;
use hopbench_bench::link::transport::serial::{list_ports, ARDUINO_VID};

/// Arguments of `hopbench devices`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
}

/// Lists the ports. A `--robot FILE` is checked (refused when it cannot be read or
/// parsed), as for the commands that fly: the listing itself does not depend on it.
pub fn run(args: Args, global: &Global) -> anyhow::Result<ExitCode> {
    hopbench_model::params::Params::load_or_default(global.robot.as_deref())?;
    let ports = list_ports()?;
    if args.json {
        outln!("{}", serde_json::to_string_pretty(&ports)?);
        return Ok(ExitCode::SUCCESS);
    }
    if ports.is_empty() {
        outln!("no serial ports found");
        return Ok(ExitCode::SUCCESS);
    }
    let hex = |v: Option<u16>| v.map(|v| format!("{v:04x}")).unwrap_or_else(|| "-".into());
    outln!(
        "{:<24} {:>4} {:>4}  {:<20} PRODUCT",
        "PORT",
        "VID",
        "PID",
        "SERIAL"
    );
    for p in &ports {
        outln!(
            "{:<24} {:>4} {:>4}  {:<20} {}{}",
            p.path,
            hex(p.vid),
            hex(p.pid),
            p.serial_number.as_deref().unwrap_or("-"),
            p.product.as_deref().unwrap_or("-"),
            if p.is_arduino() {
                format!("  <- Arduino (VID {ARDUINO_VID:#06x}), used by --device auto")
            } else {
                String::new()
            }
        );
    }
    Ok(ExitCode::SUCCESS)
}
