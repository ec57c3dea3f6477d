//! `hopbench info`: versions and the protocol fingerprint, for bug reports.
use std::process::ExitCode;

use super::Global;

/// Arguments of `hopbench info`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Print JSON instead of text.
    #[arg(long)]
    pub json: bool,
}

/// Prints the versions.
pub fn run(args: Args, _global: &Global) -> anyhow::Result<ExitCode> {
    let host = env!("CARGO_PKG_VERSION");
    let proto = hopbench_protocol::PROTOCOL_VERSION;
    let fp = hopbench_protocol::SCHEMA_FINGERPRINT;
    if args.json {
        println!(
            "{}",
            serde_json::json!({
                "host_version": host,
                "protocol_version": proto,
                "schema_fingerprint": format!("{fp:#010x}"),
            })
        );
    } else {
        println!("hopbench {host}\nprotocol version {proto}\nschema fingerprint {fp:#010x}");
    }
    Ok(ExitCode::SUCCESS)
}
