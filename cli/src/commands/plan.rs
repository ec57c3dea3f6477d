//! `hopbench plan`: the inverse planner (one hop, the paper's table, or a traverse).
use std::process::ExitCode;

use anyhow::{bail, Context};
use comfy_table::{presets::UTF8_FULL_CONDENSED, Cell, CellAlignment, Table};
use serde_json::json;

use super::Global;
use hopbench_bench::closed_loop::ClosedLoop;
use hopbench_model::experiment::{ControllerSpec, SpinUpProfile};
use hopbench_model::hop::{forward, BrakeSpec};
use hopbench_model::params::Params;
use hopbench_model::planner::{
    min_brake_time, plan, plan_traverse, Plan, PlanMode, TraversePlan, TABLE_DISTANCES_M,
};

/// Arguments of `hopbench plan`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Target horizontal distance of one hop, m.
    #[arg(long, value_name = "M", allow_hyphen_values = true, conflicts_with_all = ["table", "traverse"])]
    pub distance: Option<f64>,
    /// Surface slope, degrees (positive uphill in the hop's direction).
    #[arg(long, value_name = "DEG", allow_hyphen_values = true)]
    pub slope: f64,
    /// Plan with the closed loop in it: simulate the controller (the firmware's
    /// control step) on the robot file's motor and supply to choose omega_f and the
    /// brake reference so that the simulated landing hits the target (--traverse:
    /// the supply-limited brake without the loop).
    #[arg(long)]
    pub compensate: bool,
    /// Controller simulated by --compensate: paper, state-feedback or integral (the
    /// paper's design targets, 0.1 s and 0 %).
    #[arg(long, value_name = "KIND", default_value = "state-feedback", value_parser = parse_kind)]
    pub controller: ControllerSpec,
    /// Print the paper's table layout over --distances.
    #[arg(long, conflicts_with = "traverse")]
    pub table: bool,
    /// Distances of --table, m, comma-separated.
    #[arg(long, value_name = "LIST", requires = "table", value_delimiter = ',')]
    pub distances: Option<Vec<f64>>,
    /// With --table: print both the paper's and the compensated plans.
    #[arg(long, requires = "table", conflicts_with = "compensate")]
    pub compare: bool,
    /// Split this long distance into hops, m.
    #[arg(long, value_name = "M", allow_hyphen_values = true)]
    pub traverse: Option<f64>,
    /// A traverse is done when within this of the goal, m.
    #[arg(long, value_name = "M", default_value_t = 5.0, requires = "traverse")]
    pub tolerance: f64,
    /// Longest single hop of a traverse, m.
    #[arg(long, value_name = "M", default_value_t = 100.0, requires = "traverse")]
    pub max_hop: f64,
    /// Print JSON (unrounded) instead of text.
    #[arg(long)]
    pub json: bool,
}

/// A controller kind as campaign files name it, with the default design targets
/// (the one parser of `--controller`, [`ControllerSpec::from_kind_name`]).
pub(crate) fn parse_kind(text: &str) -> Result<ControllerSpec, String> {
    ControllerSpec::from_kind_name(text).map_err(|e| e.to_string())
}

/// The plan of one hop: the paper's, or the compensated one with the closed loop.
fn plan_one(
    params: &Params,
    closed: Option<&ClosedLoop>,
    distance: f64,
    slope: f64,
    mode: PlanMode,
) -> Result<Plan, String> {
    match (mode, closed) {
        (PlanMode::Compensated, Some(l)) => l
            .plan(distance, slope, &SpinUpProfile::DEFAULT)
            .map_err(|e| e.to_string()),
        _ => plan(params, distance, slope, mode).map_err(|e| e.to_string()),
    }
}

/// Runs the planner and prints the plan(s).
pub fn run(args: Args, global: &Global) -> anyhow::Result<ExitCode> {
    let params = Params::load_or_default(global.robot.as_deref())?;
    let mode = if args.compensate {
        PlanMode::Compensated
    } else {
        PlanMode::Paper
    };
    let closed = if args.compensate || args.compare {
        Some(ClosedLoop::new(&params, &args.controller)?)
    } else {
        None
    };
    if args.table {
        return table(&params, &args, mode, closed.as_ref());
    }
    if let Some(total) = args.traverse {
        let t = plan_traverse(
            &params,
            total,
            args.slope,
            args.max_hop,
            args.tolerance,
            mode,
        )?;
        if args.json {
            outln!("{}", serde_json::to_string_pretty(&t)?);
        } else {
            print_traverse(&t);
        }
        return Ok(ExitCode::SUCCESS);
    }
    let Some(distance) = args.distance else {
        bail!("give --distance M, --table or --traverse M");
    };
    let p = plan_one(&params, closed.as_ref(), distance, args.slope, mode)
        .map_err(anyhow::Error::msg)?;
    if args.json {
        outln!("{}", serde_json::to_string_pretty(&p)?);
    } else {
        print_plan(&params, &p);
    }
    Ok(ExitCode::SUCCESS)
}

fn print_plan(params: &Params, p: &Plan) {
    let mode = match p.mode {
        PlanMode::Paper => "paper planner (ideal brake)",
        PlanMode::Compensated => "compensated planner (supply-limited brake)",
    };
    outln!("{} m on {} deg, {mode}", p.distance_m, p.slope_deg);
    if let Some(c) = &p.closed_loop {
        outln!("closed loop    {} controller, simulated", c.controller_kind);
    }
    outln!("omega_f        {:.2} rad/s", p.omega_f_rad_s);
    match p.brake_torque_nm {
        Some(t) => outln!("brake time     {:.4} s ({:.4} N m)", p.brake_time_s, t),
        None => outln!(
            "brake time     0 s (instant; the supply needs at least {:.4} s)",
            min_brake_time(params, p.omega_f_rad_s)
        ),
    }
    if let Some(c) = &p.closed_loop {
        outln!(
            "simulated      omega_f {:.2} rad/s, brake {:.4} s (ideal {:.4} s from {:.2} rad/s), landing {:.3} m",
            c.simulated_omega_f_rad_s,
            c.simulated_brake_time_s,
            c.ideal_brake_time_s,
            c.ideal_omega_f_rad_s,
            c.simulated_distance_m
        );
    }
    outln!("launch angle   {:.2} deg", p.launch_angle_deg);
    outln!("launch speed   {:.2} cm/s", p.launch_speed_m_s * 100.0);
    outln!("spin-up T_min  {:.0} s", p.spinup_time_min_s);
    outln!("flight time    {:.0} s", p.flight_time_s);
    for w in &p.warnings {
        eprintln!("warning: {w}");
    }
}

fn print_traverse(t: &TraversePlan) {
    outln!(
        "traverse to {} m on {} deg from {} m: {} hop(s), max {} m, tolerance {} m",
        t.target_m,
        t.slope_deg,
        t.start_m,
        t.hops.len(),
        t.max_hop_m,
        t.tolerance_m
    );
    let mut table = Table::new();
    table.load_preset(UTF8_FULL_CONDENSED).set_header(vec![
        "#",
        "from [m]",
        "to [m]",
        "d_h [m]",
        "slope [deg]",
        "omega_f [rad/s]",
        "dt [s]",
        "theta_h [deg]",
        "L_s [cm/s]",
        "T_f [s]",
    ]);
    for (i, h) in t.hops.iter().enumerate() {
        let p = &h.plan;
        table.add_row(vec![
            format!("{}", i + 1),
            format!("{:.1}", h.from_m),
            format!("{:.1}", h.to_m),
            format!("{:.1}", p.distance_m),
            format!("{:.1}", p.slope_deg),
            format!("{:.1}", p.omega_f_rad_s),
            format!("{:.3}", p.brake_time_s),
            format!("{:.1}", p.launch_angle_deg),
            format!("{:.1}", p.launch_speed_m_s * 100.0),
            format!("{:.0}", p.flight_time_s),
        ]);
    }
    outln!("{table}");
    for (i, h) in t.hops.iter().enumerate() {
        for w in &h.plan.warnings {
            eprintln!("warning: hop {}: {w}", i + 1);
        }
    }
}

fn table(
    params: &Params,
    args: &Args,
    mode: PlanMode,
    closed: Option<&ClosedLoop>,
) -> anyhow::Result<ExitCode> {
    let distances = args
        .distances
        .clone()
        .unwrap_or_else(|| TABLE_DISTANCES_M.to_vec());
    if distances.is_empty() {
        bail!("--distances is empty");
    }
    let modes: Vec<PlanMode> = if args.compare {
        vec![PlanMode::Paper, PlanMode::Compensated]
    } else {
        vec![mode]
    };
    let results: Vec<(PlanMode, Vec<Result<Plan, String>>)> = modes
        .iter()
        .map(|&m| {
            let rows = distances
                .iter()
                .map(|&d| plan_one(params, closed, d, args.slope, m))
                .collect();
            (m, rows)
        })
        .collect();
    if args.json {
        let v: Vec<_> = results
            .iter()
            .flat_map(|(_, rows)| rows.iter().zip(&distances))
            .map(|(r, d)| match r {
                Ok(p) => serde_json::to_value(p).context("plan to JSON"),
                Err(e) => {
                    Ok(json!({ "distance_m": d, "slope_deg": args.slope, "error": e.to_string() }))
                }
            })
            .collect::<anyhow::Result<_>>()?;
        outln!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        for (m, rows) in &results {
            print_table(params, args, &distances, *m, rows);
        }
    }
    let refused = results.iter().flat_map(|(_, r)| r).any(|r| r.is_err());
    Ok(if refused {
        ExitCode::from(1)
    } else {
        ExitCode::SUCCESS
    })
}

fn print_table(
    params: &Params,
    args: &Args,
    distances: &[f64],
    mode: PlanMode,
    rows: &[Result<Plan, String>],
) {
    let title = match mode {
        PlanMode::Paper => "paper planner (ideal brake)",
        PlanMode::Compensated => "compensated planner (supply-limited brake)",
    };
    outln!("Surface slope beta = {} deg, {title}", args.slope);
    let mut table = Table::new();
    table.load_preset(UTF8_FULL_CONDENSED);
    let mut header = vec![Cell::new("Distance"), Cell::new("d_h [m]")];
    header.extend(distances.iter().map(|d| Cell::new(format!("{d}"))));
    table.set_header(header);
    type Row = (&'static str, &'static str, fn(&Params, &Plan) -> String);
    let mut spec: Vec<Row> = vec![
        ("Angular speed", "omega_f [rad/s]", |_, p| {
            format!("{:.1}", p.omega_f_rad_s)
        }),
        ("Speed-up time", "T_min [s]", |_, p| {
            format!("{:.1}", p.spinup_time_min_s)
        }),
        ("Braking time", "dt [s]", |_, p| {
            format!("{:.3}", p.brake_time_s)
        }),
        ("Launch speed", "L_s [cm/s]", |_, p| {
            format!("{:.2}", p.launch_speed_m_s * 100.0)
        }),
        ("Launch angle", "theta_h [deg]", |_, p| {
            format!("{:.2}", p.launch_angle_deg)
        }),
        ("Fly time", "T_f [s]", |_, p| {
            format!("{:.1}", p.flight_time_s)
        }),
    ];
    if args.compare && mode == PlanMode::Paper {
        spec.push(("Real-brake landing", "d_h [m]", |params, p| {
            let dt = p.brake_time_s.max(min_brake_time(params, p.omega_f_rad_s));
            match forward(params, p.omega_f_rad_s, BrakeSpec::Time(dt), p.slope_deg) {
                Ok(h) => format!("{:.1}", h.distance_m),
                Err(_) => "no hop".into(),
            }
        }));
    }
    for (name, sym, f) in spec {
        let mut row = vec![Cell::new(name), Cell::new(sym)];
        row.extend(rows.iter().map(|r| {
            let text = match r {
                Ok(p) => f(params, p),
                Err(_) => "refused".into(),
            };
            Cell::new(text).set_alignment(CellAlignment::Right)
        }));
        table.add_row(row);
    }
    outln!("{table}");
    for (r, d) in rows.iter().zip(distances) {
        match r {
            Err(e) => eprintln!("error: {d} m: {e}"),
            Ok(p) => {
                for w in &p.warnings {
                    eprintln!("warning: {d} m: {w}");
                }
            }
        }
    }
}
