//! A scatter map: points over two axes coloured by a value, points without a value marked
//! apart, and an outlined region (for a campaign's margin map over the design polytope).

use std::path::Path;

use plotters::prelude::*;

/// One point: where, and its value (None: drawn as a cross in the "missing" colour).
pub struct MapPoint {
    pub x: f64,
    pub y: f64,
    pub value: Option<f64>,
    /// Ringed in black (with [`MapSpec::marked_label`] in the legend).
    pub marked: bool,
}

/// What a map shows besides its points.
pub struct MapSpec<'a> {
    pub title: &'a str,
    pub x_label: &'a str,
    pub y_label: &'a str,
    /// Legend text of the coloured points' value and of the points without one.
    pub value_label: &'a str,
    pub missing_label: &'a str,
    /// Rectangle to outline: (x0, x1, y0, y1).
    pub region: Option<(f64, f64, f64, f64)>,
    pub region_label: &'a str,
    /// Legend text of the ringed points.
    pub marked_label: &'a str,
}

/// A perceptually ordered ramp (dark blue, teal, green, yellow) at s in [0, 1].
pub fn ramp(s: f64) -> RGBColor {
    const STOPS: [(u8, u8, u8); 5] = [(68, 1, 84), (59, 82, 139), (33, 145, 140), (94, 201, 98), (253, 231, 37)];
    let s = if s.is_finite() { s.clamp(0.0, 1.0) } else { 0.0 } * (STOPS.len() - 1) as f64;
    let i = (s.floor() as usize).min(STOPS.len() - 2);
    let f = s - i as f64;
    let mix = |a: u8, b: u8| (a as f64 + (b as f64 - a as f64) * f).round() as u8;
    let (a, b) = (STOPS[i], STOPS[i + 1]);
    RGBColor(mix(a.0, b.0), mix(a.1, b.1), mix(a.2, b.2))
}

fn span(values: impl Iterator<Item = f64>) -> (f64, f64) {
    let (lo, hi) = values.filter(|v| v.is_finite()).fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| (a.min(v), b.max(v)));
    if !lo.is_finite() {
        (0.0, 1.0)
    } else if hi - lo < 1e-12 {
        (lo - 0.5, hi + 0.5)
    } else {
        let pad = 0.05 * (hi - lo);
        (lo - pad, hi + pad)
    }
}

/// Draws the map to a PNG file; the colour bar's ends are the values' range.
pub fn scatter_map(path: &Path, spec: &MapSpec<'_>, points: &[MapPoint]) -> Result<(), crate::PlotError> {
    crate::placed(path, |path| draw_scatter_map(path, spec, points))
}

fn draw_scatter_map(path: &Path, spec: &MapSpec<'_>, points: &[MapPoint]) -> Result<(), crate::PlotError> {
    let e = |x: &dyn std::fmt::Display| crate::PlotError::new(path, x);
    let root = BitMapBackend::new(path, (1000, 800)).into_drawing_area();
    root.fill(&WHITE).map_err(|x| e(&x))?;
    let (plot, bar) = root.split_horizontally(880);
    let region_xy = spec.region.map(|(x0, x1, y0, y1)| [(x0, y0), (x1, y1)]).unwrap_or_default();
    let (x0, x1) = span(points.iter().map(|p| p.x).chain(region_xy.iter().map(|p| p.0)));
    let (y0, y1) = span(points.iter().map(|p| p.y).chain(region_xy.iter().map(|p| p.1)));
    let (v0, v1) = points.iter().filter_map(|p| p.value).filter(|v| v.is_finite()).fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| (a.min(v), b.max(v)));
    let (v0, v1) = if v0.is_finite() { (v0, if v1 > v0 { v1 } else { v0 + 1.0 }) } else { (0.0, 1.0) };
    let mut chart = ChartBuilder::on(&plot)
        .caption(spec.title, ("sans-serif", 24))
        .margin(15)
        .x_label_area_size(45)
        .y_label_area_size(60)
        .build_cartesian_2d(x0..x1, y0..y1)
        .map_err(|x| e(&x))?;
    chart.configure_mesh().x_desc(spec.x_label).y_desc(spec.y_label).light_line_style(RGBColor(235, 235, 235)).draw().map_err(|x| e(&x))?;
    let valued = points.iter().filter_map(|p| p.value.map(|v| (p, v)));
    chart
        .draw_series(valued.map(|(p, v)| Circle::new((p.x, p.y), 4, ramp((v - v0) / (v1 - v0)).filled())))
        .map_err(|x| e(&x))?
        .label(spec.value_label)
        .legend(|(x, y)| Circle::new((x + 10, y), 4, ramp(0.5).filled()));
    let missing = RGBColor(214, 39, 40);
    chart
        .draw_series(points.iter().filter(|p| p.value.is_none()).map(|p| Cross::new((p.x, p.y), 5, ShapeStyle::from(&missing).stroke_width(2))))
        .map_err(|x| e(&x))?
        .label(spec.missing_label)
        .legend(move |(x, y)| Cross::new((x + 10, y), 5, ShapeStyle::from(&missing).stroke_width(2)));
    if points.iter().any(|p| p.marked) {
        chart
            .draw_series(points.iter().filter(|p| p.marked).map(|p| Circle::new((p.x, p.y), 8, ShapeStyle::from(&BLACK).stroke_width(2))))
            .map_err(|x| e(&x))?
            .label(spec.marked_label)
            .legend(|(x, y)| Circle::new((x + 10, y), 8, ShapeStyle::from(&BLACK).stroke_width(2)));
    }
    if let Some((rx0, rx1, ry0, ry1)) = spec.region {
        let outline = vec![(rx0, ry0), (rx1, ry0), (rx1, ry1), (rx0, ry1), (rx0, ry0)];
        chart
            .draw_series(std::iter::once(PathElement::new(outline, ShapeStyle::from(&BLACK).stroke_width(3))))
            .map_err(|x| e(&x))?
            .label(spec.region_label)
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], ShapeStyle::from(&BLACK).stroke_width(3)));
    }
    chart.configure_series_labels().background_style(WHITE.mix(0.85)).border_style(BLACK).position(SeriesLabelPosition::UpperRight).draw().map_err(|x| e(&x))?;
    // colour bar
    let mut bar_chart = ChartBuilder::on(&bar)
        .margin_top(60)
        .margin_bottom(60)
        .margin_right(10)
        .y_label_area_size(70)
        .build_cartesian_2d(0.0..1.0, v0..v1)
        .map_err(|x| e(&x))?;
    bar_chart
        .configure_mesh()
        .disable_x_mesh()
        .disable_x_axis()
        .y_desc(spec.value_label)
        .y_label_style(("sans-serif", 14))
        .axis_desc_style(("sans-serif", 16))
        .draw().map_err(|x| e(&x))?;
    let steps = 100;
    bar_chart
        .draw_series((0..steps).map(|i| {
            let a = v0 + (v1 - v0) * i as f64 / steps as f64;
            let b = v0 + (v1 - v0) * (i + 1) as f64 / steps as f64;
            Rectangle::new([(0.0, a), (1.0, b)], ramp((i as f64 + 0.5) / steps as f64).filled())
        }))
        .map_err(|x| e(&x))?;
    root.present().map_err(|x| e(&x))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ramp_runs_from_dark_to_yellow_and_clamps() {
        assert_eq!(ramp(0.0), RGBColor(68, 1, 84));
        assert_eq!(ramp(1.0), RGBColor(253, 231, 37));
        assert_eq!(ramp(-3.0), ramp(0.0));
        assert_eq!(ramp(f64::NAN), ramp(0.0));
        assert_eq!(ramp(0.5), RGBColor(33, 145, 140));
    }
}
