//! The campaign's figures and the worst runs' trajectories.

use std::io::Write;

use report::plots::{line_chart, Series, PALETTE};
use report::scatter::{scatter_map, MapPoint, MapSpec};

use super::aggregate::{ecdf, RunResult};
use super::{run_one, CampaignError, Plan};
use crate::records::{write_row, StepRecord, CSV_HEADER};

/// What a campaign writes, for `campaign.json`.
pub const FILES: [&str; 8] = [
    "campaign.csv",
    "solver_times.csv",
    "campaign.json",
    "margin_map.png",
    "settle_ecdf.png",
    "worst_position_error.png",
    "worst_xy.png",
    "worst/run<N>/trajectory.csv",
];

/// Refuses, before any run, what a campaign would write through or into at its end: one of
/// its files that is a link, a FIFO or another file's hard link, `worst/` or a `worst/run<N>`
/// folder that is not a folder (a link to one elsewhere), or a file in one of those.
pub fn check_outputs(out: &runtime::files::OutDir) -> Result<(), CampaignError> {
    use runtime::files::{check_output_file, output_subdir};
    for name in FILES.iter().filter(|f| !f.contains('/')) {
        check_output_file("--out", &out.join(name))?;
    }
    // rehearse --campaign's campaign.json (the same role) is another table: not replaced
    runtime::files::check_replaceable("--out", &out.join("campaign.json"), "controller campaign's campaign.json", |t| {
        serde_json::from_str::<serde_json::Value>(t).is_ok_and(|v| v.get("inside").is_some() && v.get("runs").is_some())
    })?;
    if std::fs::symlink_metadata(out.join("worst")).is_err() {
        return Ok(()); // made at the end
    }
    let worst = output_subdir("--out", out.path(), "worst")?;
    let entries = std::fs::read_dir(&worst).map_err(|e| CampaignError::Io { path: worst.clone(), source: e })?;
    for entry in entries {
        let entry = entry.map_err(|e| CampaignError::Io { path: worst.clone(), source: e })?;
        let Some(name) = entry.file_name().to_str().filter(|n| n.starts_with("run")).map(str::to_owned) else { continue };
        let run = output_subdir("--out", &worst, &name)?;
        check_output_file("--out", &run.join("trajectory.csv"))?;
    }
    Ok(())
}

/// Runs the worst cases again (runs are deterministic) and writes their trajectories in
/// `offline`'s format to `worst/run<N>/trajectory.csv`.
pub fn write_worst(plan: &Plan, out: &runtime::files::OutDir, worst: &[&RunResult]) -> Result<Vec<(String, Vec<StepRecord>)>, CampaignError> {
    let mut drawn = Vec::new();
    for r in worst {
        let (_, records) = run_one(plan, &r.case)?;
        let name = format!("run{}", r.case.run);
        // not through a link to a folder elsewhere (checked at the start, and again now)
        let dir = runtime::files::output_subdir("--out", &runtime::files::output_subdir("--out", out.path(), "worst")?, &name)?;
        let path = dir.join("trajectory.csv");
        let io = |e| CampaignError::Io { path: path.clone(), source: e };
        let mut w = std::io::BufWriter::new(runtime::files::create_regular(&path)?);
        writeln!(w, "{CSV_HEADER}").map_err(io)?;
        for rec in &records {
            write_row(&mut w, rec).map_err(io)?;
        }
        w.flush().map_err(io)?;
        let label = format!("{name}: m x{:.3}, I x{:.3}, delay {}", r.case.mass_scale, r.case.inertia_scale, r.case.input_delay_periods);
        drawn.push((label, records));
    }
    Ok(drawn)
}

/// Margin map, settle-time ECDFs, worst runs' position error and paths.
pub fn draw(plan: &Plan, out: &runtime::files::OutDir, results: &[RunResult], worst: &[(String, Vec<StepRecord>)]) -> Result<(), CampaignError> {
    let fig = CampaignError::Figure;
    let u = &plan.config.uncertainty;
    let by = plan.criteria.settle_by_s;
    let points: Vec<MapPoint> = results
        .iter()
        .map(|r| {
            // the scales the dynamics see (r and l folded in): the polytope's box is drawn in them
            let (x, y) = r.case.effective_scales();
            MapPoint { x, y, value: r.settled.then_some(r.settle_time_s).flatten(), marked: r.outside_design_events > 0 }
        })
        .collect();
    let value_label = "settle time (s)".to_string();
    let missing_label = format!("not settled by {by} s");
    let title = format!("Margin map: settle time over (mass, inertia), {} runs", results.len());
    let spec = MapSpec {
        title: &title,
        x_label: "mass scale (x nominal; with r varied: r m)",
        y_label: "inertia scale (x nominal; with r, l varied: r I / l)",
        value_label: &value_label,
        missing_label: &missing_label,
        region: Some((u.mass_scale[0], u.mass_scale[1], u.inertia_scale[0], u.inertia_scale[1])),
        region_label: "design polytope",
        marked_label: "outside_design raised (run-time assurance)",
    };
    scatter_map(&out.join("margin_map.png"), &spec, &points).map_err(fig)?;

    let t_end = plan.config.simulation.duration_s;
    let side = |inside: bool| results.iter().filter(|r| r.inside_design_polytope == inside).map(|r| r.settle_time_s).collect::<Vec<_>>();
    let (inside, outside) = (side(true), side(false));
    let ecdfs = [
        Series { label: format!("inside the design polytope ({} runs)", inside.len()), points: ecdf(&inside, t_end), dashed: false, color: &PALETTE[0] },
        Series { label: format!("outside ({} runs)", outside.len()), points: ecdf(&outside, t_end), dashed: false, color: &PALETTE[1] },
    ];
    line_chart(&out.join("settle_ecdf.png"), "Settle time ECDF (never settled: curve ends below 1)", "settle time (s)", "share of runs", &ecdfs, false, false)
        .map_err(fig)?;

    let series = |f: &dyn Fn(&StepRecord) -> (f64, f64)| -> Vec<Series<'static>> {
        worst
            .iter()
            .enumerate()
            .map(|(i, (label, recs))| Series { label: label.clone(), points: recs.iter().map(f).collect(), dashed: false, color: &PALETTE[i % 5] })
            .collect()
    };
    line_chart(&out.join("worst_position_error.png"), "Worst runs: position error", "t (s)", "m (log scale)", &series(&|r| (r.t, r.position_error())), true, false)
        .map_err(fig)?;
    let mut xy = series(&|r| (r.z[0], r.z[1]));
    let reference = plan.config.reference.reference();
    let pts = (0..=400).map(|i| reference.at(t_end * i as f64 / 400.0).z).map(|z| (z[0], z[1])).collect();
    xy.push(Series { label: "reference".into(), points: pts, dashed: true, color: &PALETTE[5] });
    line_chart(&out.join("worst_xy.png"), "Worst runs: paths", "x (m)", "y (m)", &xy, false, true).map_err(fig)
}
