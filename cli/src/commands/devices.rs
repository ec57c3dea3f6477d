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

/// Lists the ports.
pub fn run(args: Args, _global: &Global) -> anyhow::Result<ExitCode> {
    let ports = list_ports()?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&ports)?);
        return Ok(ExitCode::SUCCESS);
    }
    if ports.is_empty() {
        println!("no serial ports found");
        return Ok(ExitCode::SUCCESS);
    }
    let hex = |v: Option<u16>| v.map(|v| format!("{v:04x}")).unwrap_or_else(|| "-".into());
    println!(
        "{:<24} {:>4} {:>4}  {:<20} PRODUCT",
        "PORT", "VID", "PID", "SERIAL"
    );
    for p in &ports {
        println!(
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
