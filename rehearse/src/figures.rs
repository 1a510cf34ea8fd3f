//! The rehearsal's figures from the processes' outputs: per latency a percentile distribution
//! (from its `.hgrm`), a histogram (from its `.hist.txt`) and a series, and the path.

use std::fs;
use std::path::Path;

use report::latency::{level_label, log_histogram, percentile_chart, split_levels, Level, Unit};
use report::plots::{line_chart, Series, PALETTE};
use report::PlotError;
use serde_json::Value;
use shared::config::Config;
use shared::timing::{parse_hgrm, percentile_supported};

use crate::merge::read_json;

/// Latency figures that go into timing.json: (name, source summary, key).
pub(crate) const TIMING: [(&str, &str); 5] = [
    ("solve_us", "controller"),
    ("step_us", "controller"),
    ("round_trip_us", "plant"),
    ("wakeup_jitter_us", "plant"),
    ("period_us", "plant"),
];

/// Parses a `.hist.txt` histogram (`shared::timing`): `(us, count)`.
pub(crate) fn read_hist(path: &Path) -> Vec<(u64, u64)> {
    let Ok(text) = fs::read_to_string(path) else { return Vec::new() };
    text.lines()
        .filter(|l| !l.starts_with('#'))
        .filter_map(|l| {
            let mut it = l.split_whitespace();
            Some((it.next()?.parse().ok()?, it.next()?.parse().ok()?))
        })
        .collect()
}

/// Reads numeric columns of a CSV by name: rows of (x, y), skipping empty cells.
pub(crate) fn csv_points(path: &Path, x: &str, y: &str) -> Vec<(f64, f64)> {
    let Ok(text) = fs::read_to_string(path) else { return Vec::new() };
    let mut lines = text.lines();
    let Some(header) = lines.next() else { return Vec::new() };
    let cols: Vec<&str> = header.split(',').collect();
    let (Some(ix), Some(iy)) = (cols.iter().position(|c| *c == x), cols.iter().position(|c| *c == y)) else {
        return Vec::new();
    };
    lines
        .filter_map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            Some((f.get(ix)?.parse().ok()?, f.get(iy)?.parse().ok()?))
        })
        .collect()
}

/// A per-step series in a readable unit, with `levels` drawn as labelled dashed lines.
pub(crate) fn series_png(path: &Path, title: &str, name: &str, points_us: Vec<(f64, f64)>, levels: &[Level]) -> Result<(), PlotError> {
    let data_max = points_us.iter().map(|p| p.1).fold(0.0, f64::max);
    let unit = Unit::for_max_us(data_max);
    let (shown, off) = split_levels(levels, data_max.max(1e-9));
    let (x0, x1) = points_us.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| (a.min(p.0), b.max(p.0)));
    let y_label = format!("{name} ({})", unit.name);
    let mut s = vec![Series { label: y_label.clone(), points: points_us.iter().map(|&(x, y)| (x, y / unit.us)).collect(), dashed: false, color: &PALETTE[0] }];
    if x0.is_finite() {
        for (l, color) in shown.into_iter().zip([&PALETTE[1], &PALETTE[4]].into_iter().cycle()) {
            s.push(Series { label: level_label(l, unit), points: vec![(x0, l.us / unit.us), (x1, l.us / unit.us)], dashed: true, color });
        }
    }
    let title = if off.is_empty() { title.to_string() } else { format!("{title} ({})", off.join("; ")) };
    line_chart(path, &title, "step", &y_label, &s, false, false)
}

/// The labelled lines of figure `name`: the solve budget on the solve time; in realtime the
/// deadline (the wall-clock period, period / time scale) on what must finish within a period,
/// and the nominal period on the measured one.
fn levels_of(name: &str, budget_us: Option<f64>, wall_period_us: Option<f64>) -> Vec<Level> {
    let mut levels = Vec::new();
    if let (Some(us), "solve_us") = (budget_us, name) {
        levels.push(Level { label: "solve budget".into(), us });
    }
    match (wall_period_us, name) {
        (Some(us), "step_us" | "round_trip_us" | "wakeup_jitter_us") => levels.push(Level { label: "deadline (period / time scale)".into(), us }),
        (Some(us), "period_us") => levels.push(Level { label: "period / time scale".into(), us }),
        _ => {}
    }
    levels
}

pub(crate) fn draw(dir: &Path, plant_dir: &Path, ctl_dir: &Path, realtime: bool, config: &Config) -> Vec<String> {
    let mut errors = Vec::new();
    let mut note = |r: Result<(), PlotError>| {
        if let Err(e) = r {
            errors.push(e.to_string());
        }
    };
    let key = |file: &str, k: &str| read_json(&dir.join(file)).and_then(|v| v.get(k).and_then(Value::as_f64));
    let budget_us = key("summary.json", "solve_budget_ms").map(|ms| ms * 1e3);
    let wall_period_us = if realtime { key("timing.json", "wall_period_us") } else { None };
    for (name, _) in TIMING {
        if !realtime && matches!(name, "wakeup_jitter_us" | "period_us") {
            continue;
        }
        let levels = levels_of(name, budget_us, wall_period_us);
        let bins: Vec<(f64, u64)> = read_hist(&dir.join(format!("{name}.hist.txt"))).into_iter().map(|(us, n)| (us as f64, n)).collect();
        note(log_histogram(&dir.join(format!("{name}_hist.png")), &format!("{name}: histogram"), name, &bins, &levels));
        let hgrm = parse_hgrm(&fs::read_to_string(dir.join(format!("{name}.hgrm"))).unwrap_or_default());
        let points: Vec<(f64, f64)> = hgrm.rows.iter().map(|&(us, p, _)| (p, us)).collect();
        note(percentile_chart(&dir.join(format!("{name}_percentile.png")), &format!("{name}: percentile distribution"), name, &points, hgrm.total_count, &levels));
    }
    let ctl = ctl_dir.join("series.csv");
    let plant = plant_dir.join("plant.csv");
    let series = [
        ("solve_us", "solve time per step", csv_points(&ctl, "step", "solve_us")),
        ("step_us", "controller step time per step", csv_points(&ctl, "step", "step_us")),
        ("round_trip_us", "round trip per step (plant)", csv_points(&plant, "seq", "round_trip_us")),
        ("wakeup_jitter_us", "plant wake-up jitter per period", if realtime { csv_points(&plant, "seq", "wakeup_jitter_us") } else { Vec::new() }),
    ];
    for (name, title, points) in series {
        if realtime || name != "wakeup_jitter_us" {
            note(series_png(&dir.join(format!("{name}_series.png")), title, name, points, &levels_of(name, budget_us, wall_period_us)));
        }
    }
    // the path, with the reference dashed
    let path = csv_points(&dir.join("trajectory.csv"), "x", "y");
    let t_end = csv_points(&dir.join("trajectory.csv"), "t", "t").last().map_or(0.0, |p| p.0);
    let reference = config.reference.reference();
    let refpts = (0..=400).map(|i| reference.at(t_end * i as f64 / 400.0).z).map(|z| (z[0], z[1])).collect();
    let xy = [
        Series { label: "robot".into(), points: path, dashed: false, color: &PALETTE[0] },
        Series { label: "reference".into(), points: refpts, dashed: true, color: &PALETTE[5] },
    ];
    note(line_chart(&dir.join("xy.png"), "Position trajectory (two-process run)", "x (m)", "y (m)", &xy, false, true));
    errors
}

/// The one-screen report's cell of percentile `p` (0.99, 0.999) of a timing entry:
/// `formatted`, marked `*` when the entry's n does not support it (p > 1 - 1/n: fewer than 100
/// samples for p99, 1000 for p99.9; it is then the max).
pub(crate) fn percentile_cell(entry: &Value, p: f64, formatted: String) -> String {
    match entry.get("n").and_then(Value::as_u64) {
        Some(n) if n > 0 && !percentile_supported(p, n) => formatted + "*",
        _ => formatted,
    }
}

/// The footnote of [`percentile_cell`]'s marks, when a row of `timing` carries one.
pub(crate) fn percentile_note(timing: &serde_json::Map<String, Value>) -> Option<String> {
    let rows: Vec<&Value> = TIMING.iter().filter_map(|(name, _)| timing.get(*name)).collect();
    let marked = |p: f64| rows.iter().any(|v| percentile_cell(v, p, String::new()) == "*");
    let which: Vec<&str> = [(0.99, "p99 by n < 100"), (0.999, "p99.9 by n < 1000")].into_iter().filter(|(p, _)| marked(*p)).map(|(_, w)| w).collect();
    (!which.is_empty()).then(|| format!("               * not supported ({}; p > 1 - 1/n): the largest sample", which.join(", ")))
}
