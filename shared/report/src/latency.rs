//! Latency figures as latency engineers read them: HdrHistogram's percentile distribution on
//! the "nines" axis, histograms with log-spaced bins, readable units, and the deadline and
//! budget drawn as labelled lines.

use std::path::Path;

use plotters::prelude::*;

use crate::style::{short_number, PALETTE};

/// Labelled percentile ticks of the nines axis: (percentile as a fraction, label in %).
pub const NINES: [(f64, &str); 5] = [(0.5, "50"), (0.9, "90"), (0.99, "99"), (0.999, "99.9"), (0.9999, "99.99")];

/// Position of percentile `p` (a fraction in [0, 1)) on the nines axis: 1 / (1 - p), drawn on
/// a log scale, so 90, 99, 99.9 % are one decade apart. Infinite at p = 1.
pub fn nines_x(p: f64) -> f64 {
    1.0 / (1.0 - p)
}

/// The tick label at nines-axis position `x`: the percentile when `x` is one of [`NINES`] or a
/// further decade (99.999 ...), empty otherwise.
pub fn nines_label(x: f64) -> String {
    let near = |a: f64| (x / a - 1.0).abs() < 1e-6;
    if let Some((_, l)) = NINES.iter().find(|(p, _)| near(nines_x(*p))) {
        return (*l).to_string();
    }
    let k = x.log10().round();
    if k > 4.0 && near(10f64.powf(k)) {
        return format!("{:.*}", k as usize - 2, 100.0 * (1.0 - 1.0 / x));
    }
    String::new()
}

/// A display unit for values given in microseconds.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Unit {
    pub name: &'static str,
    /// Microseconds per unit.
    pub us: f64,
}

impl Unit {
    /// us up to 10 ms, ms up to 10 s, s beyond, so labels stay short (no `70000.0`).
    pub fn for_max_us(max_us: f64) -> Unit {
        match max_us {
            m if m >= 1e7 => Unit { name: "s", us: 1e6 },
            m if m >= 1e4 => Unit { name: "ms", us: 1e3 },
            _ => Unit { name: "us", us: 1.0 },
        }
    }
}


/// A horizontal (percentile plot, series) or vertical (histogram) reference line in us.
#[derive(Debug, Clone, PartialEq)]
pub struct Level {
    pub label: String,
    pub us: f64,
}

/// Log-spaced bins over the positive values of `(value, count)`: `(low, high, count)`, equal
/// ratios high / low. Values at or below 0 count in the first bin. `n_bins` at least 1.
pub fn log_bins(values: &[(f64, u64)], n_bins: usize) -> Vec<(f64, f64, u64)> {
    let positive = values.iter().filter(|v| v.0 > 0.0 && v.1 > 0).map(|v| v.0);
    let (lo, hi) = positive.fold((f64::INFINITY, 0.0f64), |(a, b), v| (a.min(v), b.max(v)));
    if !lo.is_finite() {
        return Vec::new();
    }
    // a little room either side, and a range even when every value is the same
    let (lo, hi) = (lo / 1.02, hi * 1.02);
    let n = n_bins.max(1);
    let ratio = (hi / lo).powf(1.0 / n as f64);
    let mut bins: Vec<(f64, f64, u64)> = (0..n).map(|i| (lo * ratio.powi(i as i32), lo * ratio.powi(i as i32 + 1), 0)).collect();
    for &(v, c) in values {
        let i = if v <= lo { 0 } else { (((v / lo).ln() / ratio.ln()) as usize).min(n - 1) };
        bins[i].2 += c;
    }
    bins
}

/// Bins for `n` samples: twice the cube root (Rice's rule), 10 to 80.
pub fn bin_count(n: u64) -> usize {
    ((2.0 * (n as f64).cbrt()).ceil() as usize).clamp(10, 80)
}

/// Reference lines that fit the plot (within 3 x `data_max`): those drawn, and the labels of
/// those left off, with their values, for the caption.
pub fn split_levels(levels: &[Level], data_max: f64) -> (Vec<&Level>, Vec<String>) {
    let (shown, off): (Vec<&Level>, Vec<&Level>) = levels.iter().partition(|l| l.us <= 3.0 * data_max);
    (shown, off.iter().map(|l| format!("{} off scale", level_label(l, Unit::for_max_us(l.us)))).collect())
}

/// `deadline 100 ms`: the line's label with its value in `unit`.
pub fn level_label(l: &Level, unit: Unit) -> String {
    format!("{} {} {}", l.label, short_number(l.us / unit.us), unit.name)
}

const LEVEL_COLORS: [RGBColor; 2] = [PALETTE[1], PALETTE[4]];
const GREY: RGBColor = RGBColor(150, 150, 150);

/// HdrHistogram's percentile distribution: latency (y) against percentile on the nines axis.
/// `points` are `(percentile fraction, us)` from a `.hgrm` file; those beyond what `n` samples
/// support (p > 1 - 1/n) are drawn dashed grey; p = 1 has no place on the axis.
pub fn percentile_chart(path: &Path, title: &str, name: &str, points: &[(f64, f64)], n: u64, levels: &[Level]) -> Result<(), crate::PlotError> {
    crate::placed(path, |path| draw_percentile_chart(path, title, name, points, n, levels))
}

fn draw_percentile_chart(path: &Path, title: &str, name: &str, points: &[(f64, f64)], n: u64, levels: &[Level]) -> Result<(), crate::PlotError> {
    let e = |x: &dyn std::fmt::Display| crate::PlotError::new(path, x);
    let root = BitMapBackend::new(path, (1000, 600)).into_drawing_area();
    root.fill(&WHITE).map_err(|x| e(&x))?;
    let pts: Vec<(f64, f64)> = points.iter().filter(|p| p.0 < 1.0 && p.1.is_finite()).map(|&(p, v)| (nines_x(p), v)).collect();
    let data_max = pts.iter().map(|p| p.1).fold(0.0, f64::max);
    let unit = Unit::for_max_us(data_max);
    let (shown, off) = split_levels(levels, data_max.max(1e-9));
    let y1 = shown.iter().map(|l| l.us).fold(data_max, f64::max) * 1.1 / unit.us;
    let x1 = pts.iter().map(|p| p.0).fold(nines_x(0.9999), f64::max) * 1.5;
    let caption = if off.is_empty() { title.to_string() } else { format!("{title} ({})", off.join("; ")) };
    let mut chart = ChartBuilder::on(&root)
        .caption(caption, ("sans-serif", 22))
        .margin(15)
        .x_label_area_size(45)
        .y_label_area_size(70)
        .build_cartesian_2d((1.0..x1).log_scale(), 0.0..y1.max(1e-9))
        .map_err(|x| e(&x))?;
    chart
        .configure_mesh()
        // grid lines at the nines only (drawn below); labels at them among the key points
        .disable_x_mesh()
        .x_labels(100)
        .x_label_formatter(&|x| nines_label(*x))
        .y_label_formatter(&|y| short_number(*y))
        .x_desc("percentile (%), log scale of 1/(1-p)")
        .y_desc(format!("{name} ({})", unit.name))
        .light_line_style(RGBColor(240, 240, 240))
        .draw()
        .map_err(|x| e(&x))?;
    let grid = RGBColor(215, 215, 215);
    let decades = (0..).map(|k| 10f64.powi(k)).take_while(|x| *x <= x1);
    for x in decades.chain([2.0]).filter(|x| *x > 1.0) {
        chart.draw_series(std::iter::once(PathElement::new(vec![(x, 0.0), (x, y1)], grid))).map_err(|x| e(&x))?;
    }
    // p <= 1 - 1/n (x <= n) is supported by the sample; beyond it every percentile of the
    // sample is its max, drawn out to the end of the axis
    let cut = n.max(1) as f64 * (1.0 + 1e-9);
    let max = points.iter().map(|p| p.1).fold(data_max, f64::max) / unit.us;
    let supported: Vec<(f64, f64)> = pts.iter().filter(|p| p.0 <= cut).map(|&(x, v)| (x, v / unit.us)).collect();
    // (the table's lines beyond the cut are at the max by construction)
    let mut beyond: Vec<(f64, f64)> = supported.last().copied().into_iter().collect();
    if n > 0 {
        beyond.push((cut.max(beyond.last().map_or(1.0, |p| p.0)), max));
        beyond.push((x1, max));
    }
    let color = PALETTE[0];
    chart
        .draw_series(LineSeries::new(supported, color.stroke_width(2)))
        .map_err(|x| e(&x))?
        .label(format!("{name}, n = {n}"))
        .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2)));
    if beyond.len() > 1 {
        chart
            .draw_series(DashedLineSeries::new(beyond, 5, 4, GREY.stroke_width(2)))
            .map_err(|x| e(&x))?
            .label(format!("p > 1 - 1/n = {}: not supported by n = {n}, shown as the max", short_number(100.0 * (1.0 - 1.0 / n as f64)) + " %"))
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], GREY.stroke_width(2)));
    }
    for (l, c) in shown.iter().zip(LEVEL_COLORS.iter().cycle()) {
        let y = l.us / unit.us;
        chart
            .draw_series(DashedLineSeries::new(vec![(1.0, y), (x1, y)], 8, 4, c.stroke_width(2)))
            .map_err(|x| e(&x))?
            .label(level_label(l, unit))
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2)));
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .position(SeriesLabelPosition::UpperLeft)
        .draw()
        .map_err(|x| e(&x))?;
    root.present().map_err(|x| e(&x))
}

/// A histogram of `(value us, count)` in [`bin_count`] log-spaced bins, count on a log scale,
/// values in a readable unit, with `levels` as labelled vertical lines.
pub fn log_histogram(path: &Path, title: &str, name: &str, values: &[(f64, u64)], levels: &[Level]) -> Result<(), crate::PlotError> {
    crate::placed(path, |path| draw_log_histogram(path, title, name, values, levels))
}

fn draw_log_histogram(path: &Path, title: &str, name: &str, values: &[(f64, u64)], levels: &[Level]) -> Result<(), crate::PlotError> {
    let e = |x: &dyn std::fmt::Display| crate::PlotError::new(path, x);
    let root = BitMapBackend::new(path, (1000, 600)).into_drawing_area();
    root.fill(&WHITE).map_err(|x| e(&x))?;
    let n: u64 = values.iter().map(|v| v.1).sum();
    let bins = log_bins(values, bin_count(n));
    let data_max = bins.last().map_or(1.0, |b| b.1);
    let unit = Unit::for_max_us(data_max);
    let (shown, off) = split_levels(levels, data_max);
    let x0 = bins.first().map_or(0.5, |b| b.0) / unit.us;
    let x1 = shown.iter().map(|l| l.us * 1.05).fold(data_max, f64::max) / unit.us;
    let ymax = bins.iter().map(|b| b.2).max().unwrap_or(1).max(1) as f64;
    let caption = if off.is_empty() { title.to_string() } else { format!("{title} ({})", off.join("; ")) };
    let mut builder = ChartBuilder::on(&root);
    builder.caption(caption, ("sans-serif", 22)).margin(15).x_label_area_size(45).y_label_area_size(70);
    let x_desc = format!("{name} ({}), {} log-spaced bins, n = {n}", unit.name, bins.len());
    let y_desc = "count (log scale)";
    // A log value axis only pays over a wide range; below 20 x its ticks would be too few
    // (the bins stay log-spaced: wider to the right).
    macro_rules! draw {
        ($xr:expr) => {{
            let mut chart = builder.build_cartesian_2d($xr, (0.7f64..ymax * 1.6).log_scale()).map_err(|x| e(&x))?;
            chart
                .configure_mesh()
                .x_labels(12)
                .x_label_formatter(&|x| short_number(*x))
                .y_label_formatter(&|y| if (y.log10() - y.log10().round()).abs() < 1e-9 || *y < 10.0 { format!("{y:.0}") } else { String::new() })
                .x_desc(x_desc.as_str())
                .y_desc(y_desc)
                .light_line_style(RGBColor(240, 240, 240))
                .draw()
                .map_err(|x| e(&x))?;
            let color = PALETTE[0];
            chart
                .draw_series(bins.iter().filter(|b| b.2 > 0).map(|&(lo, hi, c)| Rectangle::new([(lo / unit.us, 0.7), (hi / unit.us, c as f64)], color.filled())))
                .map_err(|x| e(&x))?;
            for (l, c) in shown.iter().zip(LEVEL_COLORS.iter().cycle()) {
                let x = l.us / unit.us;
                chart
                    .draw_series(DashedLineSeries::new(vec![(x, 0.7), (x, ymax * 1.6)], 8, 4, c.stroke_width(2)))
                    .map_err(|x| e(&x))?
                    .label(level_label(l, unit))
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2)));
            }
            if !shown.is_empty() {
                chart.configure_series_labels().background_style(WHITE.mix(0.85)).border_style(BLACK).draw().map_err(|x| e(&x))?;
            }
        }};
    }
    if x1 / x0 >= 20.0 {
        draw!((x0..x1).log_scale());
    } else {
        let pad = (x1 - x0) * 0.02;
        draw!((x0 - pad)..(x1 + pad));
    }
    root.present().map_err(|x| e(&x))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_nines_axis_puts_each_nine_one_decade_further() {
        assert!((nines_x(0.5) - 2.0).abs() < 1e-12);
        for (k, p) in [0.9, 0.99, 0.999, 0.9999].into_iter().enumerate() {
            assert!((nines_x(p).log10() - (k + 1) as f64).abs() < 1e-9, "{p}");
        }
        assert_eq!(nines_x(0.0), 1.0);
        assert!(nines_x(1.0).is_infinite());
        let labels: Vec<String> = [2.0, 10.0, 100.0, 1000.0, 10000.0, 100000.0, 3.0, 20.0].map(nines_label).into();
        assert_eq!(labels, ["50", "90", "99", "99.9", "99.99", "99.999", "", ""]);
    }

    #[test]
    fn units_keep_labels_short() {
        assert_eq!(Unit::for_max_us(170_000.0).name, "ms");
        assert_eq!(Unit::for_max_us(900.0).name, "us");
        assert_eq!(Unit::for_max_us(2e7).name, "s");
        assert_eq!(short_number(70.0), "70");
        assert_eq!(short_number(70000.0), "70000");
        assert_eq!(short_number(1.5), "1.5");
        assert_eq!(short_number(0.25), "0.25");
        assert_eq!(short_number(65.4321), "65.4");
    }

    #[test]
    fn log_bins_have_equal_ratios_and_keep_every_count() {
        let values: Vec<(f64, u64)> = (1..=1000).map(|v| (f64::from(v), 1)).collect();
        let bins = log_bins(&values, 20);
        assert_eq!(bins.len(), 20);
        assert_eq!(bins.iter().map(|b| b.2).sum::<u64>(), 1000);
        let r0 = bins[0].1 / bins[0].0;
        assert!(bins.iter().all(|b| (b.1 / b.0 - r0).abs() < 1e-9));
        assert!(bins.windows(2).all(|w| (w[0].1 - w[1].0).abs() < 1e-9));
        assert!(bins[0].0 <= 1.0 && bins[19].1 >= 1000.0);
        // a log-uniform sample fills log bins evenly; a uniform one piles up to the right
        assert!(bins[19].2 > 10 * bins[0].2.max(1));
        assert_eq!(log_bins(&[(5.0, 3)], 4).iter().map(|b| b.2).sum::<u64>(), 3);
        assert!(log_bins(&[], 4).is_empty());
        assert_eq!((bin_count(200), bin_count(1), bin_count(1_000_000_000)), (12, 10, 80));
    }
}
