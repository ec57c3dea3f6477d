//! `hopbench traverse`: a long distance flown hop after hop on the device, each hop
//! planned from where the replay says the previous one landed.
use std::path::PathBuf;
use std::process::ExitCode;

use super::Global;
use crate::shutdown::{self, EXIT_INTERRUPTED};
use hopbench_bench::campaign::file::DEFAULT_SPIN_UP;
use hopbench_bench::campaign::flight::Target;
use hopbench_bench::campaign::traverse::{run_traverse, TraverseOptions};
use hopbench_bench::campaign::Step;
use hopbench_bench::link::transport::DeviceSpec;
use hopbench_model::params::Params;
use hopbench_model::planner::PlanMode;

/// Arguments of `hopbench traverse`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Distance to cover, m.
    #[arg(long)]
    pub distance: f64,
    /// Done when the robot lands within this of the goal, m.
    #[arg(long, default_value_t = 5.0)]
    pub tolerance: f64,
    /// Ground slope in the direction of travel, deg.
    #[arg(long, allow_hyphen_values = true)]
    pub slope: f64,
    /// Longest single hop, m.
    #[arg(long, default_value_t = 100.0)]
    pub max_hop: f64,
    /// Most hops flown before giving up.
    #[arg(long, default_value_t = 10)]
    pub hops: u32,
    /// Plan each hop for the supply-limited brake instead of the paper's ideal one.
    #[arg(long)]
    pub compensate: bool,
    /// Controller configured on the device for every hop: paper, state-feedback or
    /// integral (the designed kinds for the paper's targets, 0.1 s and 0 %; as a
    /// campaign file's `[controller] kind`). A resumed traverse must name the same.
    #[arg(long, value_name = "KIND", default_value = "state-feedback", value_parser = super::plan::parse_kind)]
    pub controller: hopbench_model::experiment::ControllerSpec,
    /// Device: `auto`, `mock` or a serial device path.
    #[arg(long, default_value = "auto")]
    pub device: DeviceSpec,
    /// Output folder for the hops' recordings (must hold none yet, unless --resume).
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
    /// Continue the interrupted traverse in --out: its finished hops are kept (after
    /// checking their recordings) and the flight goes on from the next hop. The
    /// traverse parameters and robot must be the ones it was started with.
    #[arg(long)]
    pub resume: bool,
    /// Seed of the simulated device.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Print the traverse as JSON.
    #[arg(long)]
    pub json: bool,
    /// Wiring faults of `--device mock`.
    #[command(flatten)]
    pub wiring: super::mock::WiringArgs,
}

/// Flies the traverse and prints each hop.
pub fn run(args: Args, global: &Global) -> anyhow::Result<ExitCode> {
    let mut params = Params::load_or_default(global.robot.as_deref())?;
    args.wiring.apply(&mut params)?;
    let out = args.out.clone().unwrap_or_else(|| {
        PathBuf::from("traverses").join(format!("{}m_{:+}deg", args.distance, args.slope))
    });
    let options = TraverseOptions {
        distance_m: args.distance,
        tolerance_m: args.tolerance,
        slope_deg: args.slope,
        max_hop_m: args.max_hop,
        max_hops: args.hops,
        attempts: 2,
        mode: if args.compensate {
            PlanMode::Compensated
        } else {
            PlanMode::Paper
        },
        controller: args.controller,
        spin_up: DEFAULT_SPIN_UP,
        decimation: 1,
        seed: args.seed,
        out: out.clone(),
        resume: args.resume,
    };
    let target = Target::from_spec(&args.device)?;
    let json = args.json;
    if !json {
        outln!(
            "{} {} m on {:+} deg, tolerance {} m, hops of at most {} m, {} controller; recordings in {}",
            if args.resume {
                "resuming traverse"
            } else {
                "traverse"
            },
            args.distance,
            args.slope,
            args.tolerance,
            args.max_hop,
            args.controller.kind_name(),
            out.display()
        );
    }
    let shutdown = shutdown::token()?;
    let result = run_traverse(&params, &options, target, &shutdown, |p| {
        if let (false, Some(Step::Hop(h))) = (json, p.step) {
            outln!(
                "hop {:>2}: target {:>7.2} m {} (omega_f {:.2} rad/s, dt {:.3} s) -> landed {:>7.2} m ({}) | total {:>8.2} m, {:>+8.2} m to go  [{}{}]",
                h.hop,
                h.target_m,
                if h.backwards { "back" } else { "fwd " },
                h.omega_f_rad_s,
                h.brake_time_s,
                h.landing_m,
                h.rel_error
                    .map(|e| format!("{:.1} %", e * 100.0))
                    .unwrap_or_else(|| "-".into()),
                h.total_m,
                h.remaining_m,
                h.file,
                if h.resumed { ", from the journal" } else { "" }
            );
        }
    })?;
    if json {
        outln!("{}", serde_json::to_string_pretty(&result)?);
    } else {
        for name in &result.discarded {
            outln!("discarded the unfinished recording {name}; its hop was flown again");
        }
        outln!(
            "{} after {} hop(s): at {:.2} m of {} m ({:+.2} m){}",
            if result.reached {
                "reached"
            } else {
                "not reached"
            },
            result.hops.len(),
            result.position_m,
            result.distance_m,
            result.position_m - result.distance_m,
            if result.interrupted {
                "; interrupted (motor stopped)"
            } else {
                ""
            }
        );
    }
    Ok(if result.interrupted {
        ExitCode::from(EXIT_INTERRUPTED)
    } else if result.reached {
        ExitCode::SUCCESS
    } else {
        ExitCode::from(1)
    })
}
