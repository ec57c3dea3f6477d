//! `hopbench hop`: the forward hop model, one braking response or a torque sweep
//! (the paper's figTauTheta and figTauDh), optionally drawn to an SVG or PNG file.
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{bail, Context};
use plotters::prelude::*;
use serde_json::json;

use super::Global;
use hopbench_model::hop::{forward, log_space, BrakeSpec, HopError, HopPrediction};
use hopbench_model::params::Params;

/// Arguments of `hopbench hop`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Flywheel speed when braking starts, rad/s.
    #[arg(long, value_name = "RAD_S", allow_hyphen_values = true)]
    pub omega: f64,
    /// Braking time, s (0 = instant).
    #[arg(long, value_name = "S", allow_hyphen_values = true, conflicts_with_all = ["torque", "sweep_torque"])]
    pub brake_time: Option<f64>,
    /// Average braking torque, N m.
    #[arg(
        long,
        value_name = "NM",
        allow_hyphen_values = true,
        conflicts_with = "sweep_torque"
    )]
    pub torque: Option<f64>,
    /// Surface slope, degrees (positive uphill in the hop's direction).
    #[arg(long, value_name = "DEG", allow_hyphen_values = true)]
    pub slope: f64,
    /// Log-spaced torque sweep "LO:HI" in N m, e.g. 0.01:10.
    #[arg(long, value_name = "LO:HI")]
    pub sweep_torque: Option<String>,
    /// Number of sweep points.
    #[arg(
        long,
        value_name = "N",
        default_value_t = 61,
        requires = "sweep_torque"
    )]
    pub points: usize,
    /// Draw the sweep's launch angle and distance to FILE.svg or FILE.png.
    #[arg(long, value_name = "FILE", requires = "sweep_torque")]
    pub plot: Option<PathBuf>,
    /// Print JSON (unrounded) instead of text.
    #[arg(long)]
    pub json: bool,
}

/// A prediction as the JSON object of `--json`.
pub fn prediction_json(h: &HopPrediction) -> serde_json::Value {
    json!({
        "omega_f_rad_s": h.omega_f_rad_s,
        "slope_deg": h.slope_deg,
        "brake_time_s": h.brake_time_s,
        "brake_torque_nm": h.brake_torque_nm,
        "deflection_deg": h.deflection_deg,
        "launch_angle_deg": h.launch_angle_deg,
        "launch_speed_m_s": h.launch_speed_m_s,
        "distance_m": h.distance_m,
        "flight_time_s": h.flight_time_s,
    })
}

fn parse_range(text: &str) -> anyhow::Result<(f64, f64)> {
    let (a, b) = text
        .split_once(':')
        .with_context(|| format!("--sweep-torque `{text}` must be LO:HI, e.g. 0.01:10"))?;
    let num = |s: &str| {
        s.trim()
            .parse::<f64>()
            .ok()
            .filter(|x| x.is_finite() && *x > 0.0)
            .with_context(|| format!("--sweep-torque: `{s}` is not a torque > 0 N m"))
    };
    let (lo, hi) = (num(a)?, num(b)?);
    if lo >= hi {
        bail!("--sweep-torque: LO {lo} must be below HI {hi}");
    }
    Ok((lo, hi))
}

/// Runs the forward model and prints it.
pub fn run(args: Args, global: &Global) -> anyhow::Result<ExitCode> {
    let params = Params::load_or_default(global.robot.as_deref())?;
    if let Some(range) = &args.sweep_torque {
        return sweep(&params, &args, range);
    }
    let brake = match (args.brake_time, args.torque) {
        (Some(dt), None) => BrakeSpec::Time(dt),
        (None, Some(tau)) => BrakeSpec::Torque(tau),
        _ => bail!("give one of --brake-time S, --torque NM or --sweep-torque LO:HI"),
    };
    let h = forward(&params, args.omega, brake, args.slope)?;
    if args.json {
        outln!("{}", serde_json::to_string_pretty(&prediction_json(&h))?);
    } else {
        outln!(
            "omega_f        {:.2} rad/s on {:.2} deg",
            h.omega_f_rad_s,
            h.slope_deg
        );
        match h.brake_torque_nm {
            Some(t) => outln!("brake          {:.4} s at {:.4} N m", h.brake_time_s, t),
            None => outln!("brake          instant"),
        }
        outln!("deflection     {:.2} deg", h.deflection_deg);
        outln!("launch angle   {:.2} deg", h.launch_angle_deg);
        outln!("launch speed   {:.2} cm/s", h.launch_speed_m_s * 100.0);
        outln!("distance       {:.2} m", h.distance_m);
        outln!("flight time    {:.1} s", h.flight_time_s);
    }
    Ok(ExitCode::SUCCESS)
}

fn sweep(params: &Params, args: &Args, range: &str) -> anyhow::Result<ExitCode> {
    let (lo, hi) = parse_range(range)?;
    if args.points < 2 {
        bail!("--points must be at least 2, got {}", args.points);
    }
    let mut points: Vec<(f64, Result<HopPrediction, HopError>)> = Vec::new();
    for tau in log_space(lo, hi, args.points) {
        let r = forward(params, args.omega, BrakeSpec::Torque(tau), args.slope);
        if let Err(e @ (HopError::BadOmega(_) | HopError::BadSlope { .. })) = &r {
            bail!("{e}");
        }
        points.push((tau, r));
    }
    if args.json {
        let v: Vec<_> = points
            .iter()
            .map(|(tau, r)| match r {
                Ok(h) => prediction_json(h),
                Err(e) => json!({ "brake_torque_nm": tau, "error": e.to_string() }),
            })
            .collect();
        outln!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        outln!(
            "{:>12}  {:>10}  {:>12}  {:>10}",
            "torque [Nm]",
            "dt [s]",
            "angle [deg]",
            "d_h [m]"
        );
        for (tau, r) in &points {
            match r {
                Ok(h) => outln!(
                    "{:>12.4}  {:>10.4}  {:>12.2}  {:>10.2}",
                    tau,
                    h.brake_time_s,
                    h.launch_angle_deg,
                    h.distance_m
                ),
                Err(_) => outln!("{tau:>12.4}  no hop: the launch angle would be <= 0"),
            }
        }
    }
    if let Some(path) = &args.plot {
        plot(path, args, &points)?;
        if !args.json {
            outln!("plot written to {}", path.display());
        }
    }
    Ok(ExitCode::SUCCESS)
}

/// One plotted curve: axis label, value of a prediction, colour.
type Series = (&'static str, fn(&HopPrediction) -> f64, RGBColor);

fn register_font() -> anyhow::Result<()> {
    static ONCE: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    let ok = *ONCE.get_or_init(|| {
        plotters::style::register_font("sans-serif", FontStyle::Normal, dejavu::sans::regular())
            .is_ok()
    });
    if !ok {
        bail!("the embedded plot font could not be loaded");
    }
    Ok(())
}

fn plot(
    path: &Path,
    args: &Args,
    points: &[(f64, Result<HopPrediction, HopError>)],
) -> anyhow::Result<()> {
    register_font()?;
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase);
    let size = (900, 700);
    match ext.as_deref() {
        Some("svg") => draw(
            SVGBackend::new(path, size).into_drawing_area(),
            args,
            points,
        ),
        Some("png") => draw(
            BitMapBackend::new(path, size).into_drawing_area(),
            args,
            points,
        ),
        _ => bail!(
            "--plot {}: the file name must end in .svg or .png",
            path.display()
        ),
    }
    .with_context(|| format!("cannot draw {}", path.display()))
}

fn draw<DB: DrawingBackend>(
    root: DrawingArea<DB, plotters::coord::Shift>,
    args: &Args,
    points: &[(f64, Result<HopPrediction, HopError>)],
) -> anyhow::Result<()>
where
    DB::ErrorType: 'static,
{
    let err = |e: DrawingAreaErrorKind<DB::ErrorType>| anyhow::anyhow!("{e}");
    root.fill(&WHITE).map_err(err)?;
    let ok: Vec<(f64, &HopPrediction)> = points
        .iter()
        .filter_map(|(t, r)| r.as_ref().ok().map(|h| (*t, h)))
        .collect();
    if ok.is_empty() {
        bail!("no torque of the sweep gives a hop: nothing to plot");
    }
    let (lo, hi) = (points[0].0, points[points.len() - 1].0);
    let panels = root.split_evenly((2, 1));
    let series: [Series; 2] = [
        ("launch angle [deg]", |h| h.launch_angle_deg, BLUE),
        ("distance d_h [m]", |h| h.distance_m, RED),
    ];
    for (area, (label, f, color)) in panels.iter().zip(series) {
        let ys: Vec<f64> = ok.iter().map(|(_, h)| f(h)).collect();
        let ymax = ys.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        let ymin = ys.iter().cloned().fold(f64::INFINITY, f64::min).min(0.0);
        let mut chart = ChartBuilder::on(area)
            .caption(
                format!(
                    "{label} vs braking torque, omega_f {} rad/s, slope {} deg",
                    args.omega, args.slope
                ),
                ("sans-serif", 18),
            )
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d((lo..hi).log_scale(), ymin..ymax * 1.05)
            .map_err(err)?;
        chart
            .configure_mesh()
            .x_desc("braking torque [N m]")
            .y_desc(label)
            .draw()
            .map_err(err)?;
        chart
            .draw_series(LineSeries::new(
                ok.iter().map(|(t, h)| (*t, f(h))),
                color.stroke_width(2),
            ))
            .map_err(err)?;
    }
    root.present().map_err(err)?;
    Ok(())
}
