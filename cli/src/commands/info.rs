//! `hopbench info`: versions and the protocol fingerprint, for bug reports.
use std::process::ExitCode;

use super::Global;
use hopbench_model::params::Params;

/// Arguments of `hopbench info`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Print JSON instead of text.
    #[arg(long)]
    pub json: bool,
}

/// Prints the versions and the robot parameters in use (`--robot FILE`, refused when
/// it cannot be read or parsed, or the compiled-in ones).
pub fn run(args: Args, global: &Global) -> anyhow::Result<ExitCode> {
    let host = env!("CARGO_PKG_VERSION");
    let proto = hopbench_protocol::PROTOCOL_VERSION;
    let fp = hopbench_protocol::SCHEMA_FINGERPRINT;
    let params = Params::load_or_default(global.robot.as_deref())?;
    let robot = global.robot.as_ref().map(|p| p.display().to_string());
    let motor = &params.motor;
    if args.json {
        outln!(
            "{}",
            serde_json::json!({
                "host_version": host,
                "protocol_version": proto,
                "schema_fingerprint": format!("{fp:#010x}"),
                "robot": robot,
                "supply_voltage_v": params.bench.supply_voltage_v,
                "max_motor_speed_rad_s": params.max_motor_speed_rad_s(),
            })
        );
    } else {
        outln!("hopbench {host}\nprotocol version {proto}\nschema fingerprint {fp:#010x}");
        outln!(
            "robot {} (K {} V s/rad, R {} ohm, supply {} V: motor reaches {:.1} rad/s)",
            robot
                .as_deref()
                .unwrap_or("compiled in (the paper's tables)"),
            motor.emf_constant_v_s_rad,
            motor.resistance_ohm,
            params.bench.supply_voltage_v,
            params.max_motor_speed_rad_s()
        );
    }
    Ok(ExitCode::SUCCESS)
}
