//! The fit overlay: measured and simulated speed (top) and current (bottom) against
//! time, the series one after the other. PNG, or SVG when the file name ends in
//! `.svg`; text uses the embedded DejaVu font (no system font needed).
use std::path::Path;
use std::sync::Once;

use plotters::coord::Shift;
use plotters::prelude::*;

use super::{Dataset, Identification, IdentifyError};

const FONT: &str = "sans-serif";
const SIZE: (u32, u32) = (1000, 700);
/// Measured curves: wide and grey, so the thin simulated curve shows on top.
const MEASURED: RGBColor = RGBColor(150, 150, 150);

fn register_font() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        // The embedded font is valid TrueType; a failure would only lose the text.
        let _ = plotters::style::register_font(FONT, FontStyle::Normal, dejavu::sans::regular());
    });
}

/// One channel's curves: (time, measured, simulated) per sample.
struct Curves {
    t: Vec<f64>,
    measured: Vec<f64>,
    simulated: Vec<f64>,
}

fn curves(data: &Dataset, id: &Identification, speed: bool) -> Curves {
    let mut c = Curves {
        t: vec![],
        measured: vec![],
        simulated: vec![],
    };
    let mut offset = 0.0;
    for (s, y) in data.series.iter().zip(&id.simulated) {
        for k in 0..s.len() {
            c.t.push(offset + s.t(k));
            if speed {
                c.measured.push(s.speed_rad_s[k]);
                c.simulated.push(y.speed_rad_s[k]);
            } else {
                c.measured.push(s.current_a[k]);
                c.simulated.push(y.current_a[k]);
            }
        }
        offset += s.t(s.len() - 1) + s.step_s;
    }
    c
}

fn panel<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    c: &Curves,
    caption: &str,
    y_label: &str,
) -> Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
    let t1 = c.t.last().copied().unwrap_or(1.0).max(1e-3);
    let (lo, hi) = c
        .measured
        .iter()
        .chain(&c.simulated)
        .fold((0.0f64, 0.0f64), |(a, b), &v| (a.min(v), b.max(v)));
    let pad = 0.05 * (hi - lo).max(1e-6);
    let mut chart = ChartBuilder::on(area)
        .caption(caption, (FONT, 20))
        .margin(10)
        .x_label_area_size(35)
        .y_label_area_size(60)
        .build_cartesian_2d(0.0..t1, (lo - pad)..(hi + pad))?;
    chart
        .configure_mesh()
        .x_desc("time [s]")
        .y_desc(y_label)
        .label_style((FONT, 14))
        .draw()?;
    chart
        .draw_series(LineSeries::new(
            c.t.iter().copied().zip(c.measured.iter().copied()),
            MEASURED.stroke_width(3),
        ))?
        .label("measured")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], MEASURED.stroke_width(3)));
    chart
        .draw_series(LineSeries::new(
            c.t.iter().copied().zip(c.simulated.iter().copied()),
            RED.stroke_width(1),
        ))?
        .label("simulated (identified model)")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], RED));
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .label_font((FONT, 14))
        .draw()?;
    Ok(())
}

fn draw<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    data: &Dataset,
    id: &Identification,
) -> Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
    root.fill(&WHITE)?;
    let (upper, lower) = root.split_vertically(SIZE.1 / 2);
    let speed = curves(data, id, true);
    let current = curves(data, id, false);
    panel(
        &upper,
        &speed,
        &format!("flywheel speed (RMS error {:.3} rad/s)", id.rms_speed_rad_s),
        "speed [rad/s]",
    )?;
    panel(
        &lower,
        &current,
        &format!("motor current (RMS error {:.4} A)", id.rms_current_a),
        "current [A]",
    )?;
    root.present()
}

/// Writes the overlay of `id`'s simulated response on `data` to `path`.
pub fn write_plot(path: &Path, data: &Dataset, id: &Identification) -> Result<(), IdentifyError> {
    register_font();
    let fail = |e: Box<dyn std::error::Error + Send + Sync>| IdentifyError::Plot {
        path: path.display().to_string(),
        source: e,
    };
    let svg = path
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("svg"));
    if svg {
        draw(SVGBackend::new(path, SIZE).into_drawing_area(), data, id).map_err(|e| fail(e.into()))
    } else {
        draw(BitMapBackend::new(path, SIZE).into_drawing_area(), data, id)
            .map_err(|e| fail(e.into()))
    }
}
