//! PNG figures (plotters): line charts of several series on shared axes.

use std::path::Path;

use plotters::prelude::*;

/// One named series of (x, y) points.
pub struct Series<'a> {
    pub label: String,
    pub points: Vec<(f64, f64)>,
    pub dashed: bool,
    pub color: &'a RGBColor,
}

pub use crate::style::PALETTE;

fn bounds(series: &[Series<'_>], log_y: bool, equal_aspect: bool) -> ((f64, f64), (f64, f64)) {
    let (mut x0, mut x1, mut y0, mut y1) = (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY);
    for s in series {
        for &(x, y) in &s.points {
            if !x.is_finite() || !y.is_finite() || (log_y && y <= 0.0) {
                continue;
            }
            x0 = x0.min(x);
            x1 = x1.max(x);
            y0 = y0.min(y);
            y1 = y1.max(y);
        }
    }
    if !x0.is_finite() {
        return ((0.0, 1.0), (if log_y { 1e-3 } else { 0.0 }, 1.0));
    }
    if x1 - x0 < 1e-12 {
        x1 = x0 + 1.0;
    }
    if log_y {
        return ((x0, x1), (y0 * 0.8, y1 * 1.25));
    }
    if y1 - y0 < 1e-12 {
        y0 -= 0.5;
        y1 += 0.5;
    }
    let pad_y = 0.05 * (y1 - y0);
    let (mut xr, mut yr) = ((x0, x1), (y0 - pad_y, y1 + pad_y));
    if equal_aspect {
        // Same scale on both axes for a 1:1 picture of the path.
        let half = 0.55 * (x1 - x0).max(y1 - y0);
        let (cx, cy) = (0.5 * (x0 + x1), 0.5 * (y0 + y1));
        xr = (cx - half, cx + half);
        yr = (cy - half, cy + half);
    }
    (xr, yr)
}

/// Draws a line chart to a PNG file.
pub fn line_chart(path: &Path, title: &str, x_label: &str, y_label: &str, series: &[Series<'_>], log_y: bool, equal_aspect: bool) -> Result<(), crate::PlotError> {
    crate::placed(path, |path| draw_line_chart(path, title, x_label, y_label, series, log_y, equal_aspect))
}

fn draw_line_chart(
    path: &Path,
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[Series<'_>],
    log_y: bool,
    equal_aspect: bool,
) -> Result<(), crate::PlotError> {
    let size = if equal_aspect { (800, 800) } else { (1000, 600) };
    let root = BitMapBackend::new(path, size).into_drawing_area();
    root.fill(&WHITE).map_err(|e| crate::PlotError::new(path, &e))?;
    let ((x0, x1), (y0, y1)) = bounds(series, log_y, equal_aspect);
    let mut builder = ChartBuilder::on(&root);
    builder.caption(title, ("sans-serif", 24)).margin(15).x_label_area_size(45).y_label_area_size(70);
    macro_rules! draw {
        ($chart:expr) => {{
            let mut chart = $chart;
            chart
                .configure_mesh()
                .x_label_formatter(&|x| crate::style::short_number(*x))
                .y_label_formatter(&|y| crate::style::short_number(*y))
                .x_desc(x_label)
                .y_desc(y_label)
                .light_line_style(RGBColor(235, 235, 235))
                .draw()
                .map_err(|e| crate::PlotError::new(path, &e))?;
            for s in series {
                let color = *s.color;
                let pts: Vec<(f64, f64)> =
                    s.points.iter().copied().filter(|(x, y)| x.is_finite() && y.is_finite() && (!log_y || *y > 0.0)).collect();
                let style = ShapeStyle { color: color.to_rgba(), filled: false, stroke_width: 2 };
                if s.dashed {
                    chart
                        .draw_series(DashedLineSeries::new(pts, 6, 4, style))
                        .map_err(|e| crate::PlotError::new(path, &e))?
                        .label(s.label.clone())
                        .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color));
                } else {
                    chart
                        .draw_series(LineSeries::new(pts, style))
                        .map_err(|e| crate::PlotError::new(path, &e))?
                        .label(s.label.clone())
                        .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color));
                }
            }
            chart
                .configure_series_labels()
                .background_style(WHITE.mix(0.85))
                .border_style(BLACK)
                .position(SeriesLabelPosition::UpperRight)
                .draw()
                .map_err(|e| crate::PlotError::new(path, &e))?;
        }};
    }
    if log_y {
        draw!(builder.build_cartesian_2d(x0..x1, (y0..y1).log_scale()).map_err(|e| crate::PlotError::new(path, &e))?);
    } else {
        draw!(builder.build_cartesian_2d(x0..x1, y0..y1).map_err(|e| crate::PlotError::new(path, &e))?);
    }
    root.present().map_err(|e| crate::PlotError::new(path, &e))?;
    Ok(())
}
