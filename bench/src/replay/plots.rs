//! Replay figures, each as PNG and SVG: every braking response (reference and
//! measured speed, current: the paper's figSixExamples), per (slope, target) the hop
//! trajectories with the ideal one and a top view of the landings against the
//! tolerance band (the paper's figure "average"), and a pass-rate heat map over
//! slope x distance. Text uses an embedded DejaVu font (no system font needed).
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Once;

use plotters::coord::Shift;
use plotters::prelude::*;
use rayon::prelude::*;

use super::closed_form::{closed_form, Landing};
use super::report::Report;
use super::{ExperimentResult, OutputError, ReplayError, ReplayOptions};

const FONT: &str = "sans-serif";
const SIZE: (u32, u32) = (900, 600);

fn register_font() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        // The embedded font is valid TrueType; a failure would only lose the text.
        let _ = plotters::style::register_font(FONT, FontStyle::Normal, dejavu::sans::regular());
    });
}

type DrawResult<DB> = Result<(), DrawingAreaErrorKind<<DB as DrawingBackend>::ErrorType>>;

/// Draws `$draw` (an expression over the drawing area `$a`) into `dir/stem.png` and
/// `dir/stem.svg`, returning both paths; a macro because the two backends are
/// different types.
macro_rules! both {
    ($dir:expr, $stem:expr, |$a:ident| $draw:expr) => {{
        let dir: &Path = $dir;
        let stem: String = $stem;
        let png = dir.join(format!("{stem}.png"));
        let svg = dir.join(format!("{stem}.svg"));
        let fail = |path: &Path, e: Box<dyn std::error::Error + Send + Sync>| ReplayError::Write {
            path: path.to_path_buf(),
            source: OutputError::Draw(e),
        };
        (|| {
            {
                let $a = BitMapBackend::new(&png, SIZE).into_drawing_area();
                $draw.map_err(|e| fail(&png, e.into()))?;
                $a.present().map_err(|e| fail(&png, e.into()))?;
            }
            {
                let $a = SVGBackend::new(&svg, SIZE).into_drawing_area();
                $draw.map_err(|e| fail(&svg, e.into()))?;
                $a.present().map_err(|e| fail(&svg, e.into()))?;
            }
            Ok::<Vec<PathBuf>, ReplayError>(vec![png.clone(), svg.clone()])
        })()
    }};
}

/// A file-name-safe form of an experiment id.
fn safe(id: &str) -> String {
    id.chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' || c == '_' {
                c
            } else {
                '_'
            }
        })
        .collect()
}

fn fmt_num(v: f64) -> String {
    let s = format!("{v:.2}");
    s.trim_end_matches('0').trim_end_matches('.').to_string()
}

/// Writes every figure of `report` into `dir` (created if needed); returns the files.
/// Braking responses need traces (`ReplayOptions::keep_traces`).
///
/// Errors: the folder or a figure cannot be written.
pub fn write_plots(
    report: &Report,
    options: &ReplayOptions,
    dir: &Path,
) -> Result<Vec<PathBuf>, ReplayError> {
    register_font();
    std::fs::create_dir_all(dir).map_err(|e| ReplayError::Write {
        path: dir.to_path_buf(),
        source: e.into(),
    })?;
    let mut files: Vec<PathBuf> = report
        .experiments
        .par_iter()
        .enumerate()
        .filter(|(_, e)| e.trace.is_some())
        .map(|(i, e)| {
            both!(dir, format!("brake_{i:04}_{}", safe(&e.id)), |a| {
                brake_response(&a, e)
            })
        })
        .collect::<Result<Vec<_>, _>>()?
        .into_iter()
        .flatten()
        .collect();
    let mut groups: BTreeMap<(i64, i64), Vec<&ExperimentResult>> = BTreeMap::new();
    for e in &report.experiments {
        if let (Some(s), Some(t)) = (e.slope_deg, e.target_m) {
            let k = ((s * 1000.0).round() as i64, (t * 1000.0).round() as i64);
            groups.entry(k).or_default().push(e);
        }
    }
    let group_files: Vec<Vec<PathBuf>> = groups
        .par_iter()
        .map(|(_, es)| {
            let (s, t) = (
                es[0].slope_deg.unwrap_or(0.0),
                es[0].target_m.unwrap_or(0.0),
            );
            let stem = format!("hops_s{}_d{}", fmt_num(s), fmt_num(t));
            both!(dir, stem, |a| hops(&a, es, options, s, t))
        })
        .collect::<Result<_, _>>()?;
    files.extend(group_files.into_iter().flatten());
    if !report.summary.is_empty() {
        files.extend(both!(dir, "pass_rate".to_string(), |a| heat_map(
            &a, report
        ))?);
    }
    Ok(files)
}

fn brake_response<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    e: &ExperimentResult,
) -> DrawResult<DB> {
    root.fill(&WHITE)?;
    let samples = e
        .trace
        .as_ref()
        .map(|t| t.samples.as_slice())
        .unwrap_or(&[]);
    let (t0, t1) = samples
        .iter()
        .fold((0.0f64, 0.1f64), |(a, b), s| (a.min(s.t_s), b.max(s.t_s)));
    let vmax = samples
        .iter()
        .map(|s| s.speed_rad_s.max(s.reference_rad_s) as f64)
        .fold(1.0f64, f64::max)
        * 1.1;
    let (imin, imax) = samples.iter().fold((-0.1f64, 0.1f64), |(a, b), s| {
        (a.min(s.current_a as f64), b.max(s.current_a as f64))
    });
    let (upper, lower) = root.split_vertically(SIZE.1 * 3 / 5);
    let title = match (e.distance_m, e.target_m) {
        (Some(d), Some(t)) => format!(
            "{}: {:.2} m of {} m ({})",
            e.id,
            d,
            fmt_num(t),
            e.verdict.as_str()
        ),
        _ => format!("{} ({})", e.id, e.verdict.as_str()),
    };
    let mut c = ChartBuilder::on(&upper)
        .caption(title, (FONT, 20))
        .margin(10)
        .x_label_area_size(30)
        .y_label_area_size(60)
        .build_cartesian_2d(t0..t1, 0.0..vmax)?;
    c.configure_mesh().y_desc("speed [rad/s]").draw()?;
    c.draw_series(LineSeries::new(
        samples.iter().map(|s| (s.t_s, s.reference_rad_s as f64)),
        RED.stroke_width(2),
    ))?
    .label("reference")
    .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], RED));
    c.draw_series(LineSeries::new(
        samples.iter().map(|s| (s.t_s, s.speed_rad_s as f64)),
        &BLACK,
    ))?
    .label("measured")
    .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLACK));
    c.configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .label_font((FONT, 14))
        .draw()?;
    let mut c = ChartBuilder::on(&lower)
        .margin(10)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(t0..t1, imin * 1.1..imax * 1.1)?;
    c.configure_mesh()
        .x_desc("time since brake start [s]")
        .y_desc("current [A]")
        .draw()?;
    c.draw_series(LineSeries::new(
        samples.iter().map(|s| (s.t_s, s.current_a as f64)),
        &BLUE,
    ))?;
    Ok(())
}

fn trajectory(l: &Landing, g: f64) -> Vec<(f64, f64)> {
    let th = l.launch_angle_deg.to_radians();
    let (vx, vy) = (l.launch_speed_m_s * th.cos(), l.launch_speed_m_s * th.sin());
    let tf = l.flight_time_s.max(0.0);
    (0..=100)
        .map(|k| {
            let t = tf * k as f64 / 100.0;
            (vx * t, vy * t - 0.5 * g * t * t)
        })
        .collect()
}

fn hops<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    es: &[&ExperimentResult],
    options: &ReplayOptions,
    slope: f64,
    target: f64,
) -> DrawResult<DB> {
    root.fill(&WHITE)?;
    let g = options.params.robot.gravity_m_s2;
    let ideal = closed_form(
        &options.params,
        es[0].omega_target_rad_s,
        es[0].brake_time_target_s.unwrap_or(0.0),
        slope,
    )
    .ok();
    let landings: Vec<Landing> = es
        .iter()
        .filter(|e| e.distance_m.is_some())
        .filter_map(|e| match options.model {
            super::ModelChoice::Leverage => e.leverage.map(|l| l.landing),
            _ => e.closed_form,
        })
        .collect();
    let mut paths: Vec<Vec<(f64, f64)>> = landings.iter().map(|l| trajectory(l, g)).collect();
    let ideal_path = ideal.map(|l| trajectory(&l, g));
    if let Some(p) = &ideal_path {
        paths.push(p.clone());
    }
    let xmax = paths
        .iter()
        .flatten()
        .map(|p| p.0)
        .fold(target * (1.0 + options.tolerance), f64::max)
        * 1.05;
    let ymax = paths.iter().flatten().map(|p| p.1).fold(1e-3, f64::max) * 1.1;
    let (left, right) = root.split_horizontally(SIZE.0 * 3 / 5);
    let mut c = ChartBuilder::on(&left)
        .caption(
            format!("slope {} deg, target {} m", fmt_num(slope), fmt_num(target)),
            (FONT, 18),
        )
        .margin(10)
        .x_label_area_size(40)
        .y_label_area_size(50)
        .build_cartesian_2d(0.0..xmax, 0.0..ymax)?;
    c.configure_mesh()
        .x_desc("distance [m]")
        .y_desc("height [m]")
        .draw()?;
    for p in paths.iter().take(landings.len()) {
        c.draw_series(LineSeries::new(p.iter().copied(), BLACK.mix(0.4)))?;
    }
    if let Some(p) = ideal_path {
        c.draw_series(LineSeries::new(p, RED.stroke_width(2)))?
            .label("ideal")
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], RED));
        c.configure_series_labels()
            .border_style(BLACK)
            .label_font((FONT, 14))
            .draw()?;
    }
    // Top view: the target with its tolerance band, the landings as crosses.
    let band = target * options.tolerance;
    let half = band * 1.6
        + landings
            .iter()
            .map(|l| (l.distance_m - target).abs())
            .fold(0.0, f64::max);
    let mut c = ChartBuilder::on(&right)
        .caption("landings (top view)", (FONT, 18))
        .margin(10)
        .x_label_area_size(40)
        .y_label_area_size(50)
        .build_cartesian_2d(target - half..target + half, -half..half)?;
    c.configure_mesh()
        .x_desc("distance [m]")
        .y_desc("lateral [m]")
        .draw()?;
    c.draw_series(std::iter::once(Polygon::new(
        (0..=72)
            .map(|k| {
                let a = k as f64 / 72.0 * std::f64::consts::TAU;
                (target + band * a.cos(), band * a.sin())
            })
            .collect::<Vec<_>>(),
        GREEN.mix(0.2),
    )))?;
    c.draw_series(std::iter::once(Circle::new(
        (target, 0.0),
        5,
        BLUE.stroke_width(2),
    )))?;
    c.draw_series(
        landings
            .iter()
            .map(|l| Cross::new((l.distance_m, 0.0), 6, BLACK.stroke_width(2))),
    )?;
    Ok(())
}

fn heat_map<DB: DrawingBackend>(root: &DrawingArea<DB, Shift>, report: &Report) -> DrawResult<DB> {
    root.fill(&WHITE)?;
    let mut slopes: Vec<f64> = report.summary.iter().map(|r| r.slope_deg).collect();
    let mut targets: Vec<f64> = report.summary.iter().map(|r| r.target_m).collect();
    for v in [&mut slopes, &mut targets] {
        v.sort_by(f64::total_cmp);
        v.dedup();
    }
    let (ns, nt) = (slopes.len(), targets.len());
    let slope_label = slopes.clone();
    let target_label = targets.clone();
    let mut c = ChartBuilder::on(root)
        .caption("pass rate over slope x distance", (FONT, 20))
        .margin(15)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(0.0..nt as f64, 0.0..ns as f64)?;
    c.configure_mesh()
        .disable_mesh()
        .x_labels(nt)
        .y_labels(ns)
        .x_label_formatter(&|x| {
            target_label
                .get(x.floor() as usize)
                .map(|v| format!("{} m", fmt_num(*v)))
                .unwrap_or_default()
        })
        .y_label_formatter(&|y| {
            slope_label
                .get(y.floor() as usize)
                .map(|v| format!("{} deg", fmt_num(*v)))
                .unwrap_or_default()
        })
        .x_desc("target distance")
        .y_desc("slope")
        .draw()?;
    for r in &report.summary {
        let xi = targets.iter().position(|v| *v == r.target_m).unwrap_or(0) as f64;
        let yi = slopes.iter().position(|v| *v == r.slope_deg).unwrap_or(0) as f64;
        let (color, text) = match r.pass_rate {
            Some(p) => (
                RGBColor((255.0 * (1.0 - p)) as u8, (200.0 * p) as u8, 60).to_rgba(),
                format!("{:.0} %", p * 100.0),
            ),
            None => (RGBColor(180, 180, 180).to_rgba(), "-".to_string()),
        };
        c.draw_series(std::iter::once(Rectangle::new(
            [(xi, yi), (xi + 1.0, yi + 1.0)],
            color.filled(),
        )))?;
        c.draw_series(std::iter::once(Text::new(
            text,
            (xi + 0.35, yi + 0.55),
            (FONT, 16).into_font().color(&BLACK),
        )))?;
    }
    Ok(())
}

/// Colours of the compared columns, in order (then repeated).
const COLUMN_COLOURS: [RGBColor; 6] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
];

/// Writes the comparison's figure into `dir` (created if needed) as
/// `compare.png` and `compare.svg`: per (slope, target) one bar per folder for the
/// pass rate, the relative error of the mean distance and the RMS tracking error.
///
/// Errors: the folder or the figure cannot be written.
pub fn write_compare_plot(
    cmp: &super::compare::Comparison,
    dir: &Path,
) -> Result<Vec<PathBuf>, ReplayError> {
    register_font();
    std::fs::create_dir_all(dir).map_err(|e| ReplayError::Write {
        path: dir.to_path_buf(),
        source: e.into(),
    })?;
    both!(dir, "compare".to_string(), |a| compare_figure(&a, cmp))
}

/// One figure of a summary row, for a panel of the comparison.
type RowFigure = fn(&super::report::SummaryRow) -> Option<f64>;

fn compare_figure<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    cmp: &super::compare::Comparison,
) -> DrawResult<DB> {
    root.fill(&WHITE)?;
    let panels = root.split_evenly((3, 1));
    let metrics: [(&str, RowFigure); 3] = [
        ("pass rate [%]", |r| r.pass_rate.map(|p| p * 100.0)),
        ("relative error of the mean [%]", |r| {
            r.rel_error.map(|e| e * 100.0)
        }),
        ("RMS tracking error [rad/s]", |r| r.tracking_rms_rad_s),
    ];
    let n = cmp.cells.len();
    let k = cmp.columns.len().max(1);
    let names: Vec<String> = cmp
        .cells
        .iter()
        .map(|c| {
            format!(
                "{}°/{}m",
                fmt_num(c.cell.slope_deg),
                fmt_num(c.cell.target_m)
            )
        })
        .collect();
    for (p, (title, value)) in panels.iter().zip(metrics) {
        let top = cmp
            .cells
            .iter()
            .flat_map(|c| c.rows.iter().filter_map(value))
            .filter(|v| v.is_finite())
            .fold(0.0f64, f64::max);
        // Headroom for the cell names and the legend above the bars.
        let top = if top > 0.0 { top * 1.4 } else { 1.0 };
        let mut c = ChartBuilder::on(p)
            .caption(title, (FONT, 16))
            .margin(8)
            .x_label_area_size(24)
            .y_label_area_size(50)
            .build_cartesian_2d(0.0..n as f64, 0.0..top)?;
        c.configure_mesh().disable_x_mesh().x_labels(0).draw()?;
        // Each cell's name above its group of bars.
        c.draw_series(names.iter().enumerate().map(|(i, name)| {
            Text::new(
                name.clone(),
                (i as f64 + 0.1, top * 0.97),
                (FONT, 13).into_font().color(&BLACK),
            )
        }))?;
        for (j, col) in cmp.columns.iter().enumerate() {
            let colour = COLUMN_COLOURS[j % COLUMN_COLOURS.len()];
            let w = 0.8 / k as f64;
            let bars = cmp.cells.iter().enumerate().filter_map(|(i, cell)| {
                let v = value(&cell.rows[j]).filter(|v| v.is_finite())?;
                let x0 = i as f64 + 0.1 + j as f64 * w;
                Some(Rectangle::new([(x0, 0.0), (x0 + w, v)], colour.filled()))
            });
            c.draw_series(bars)?
                .label(col.title())
                .legend(move |(x, y)| {
                    Rectangle::new([(x, y - 5), (x + 10, y + 5)], colour.filled())
                });
        }
        c.configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .label_font((FONT, 12))
            .draw()?;
    }
    Ok(())
}
