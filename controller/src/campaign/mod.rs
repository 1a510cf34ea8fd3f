//! `controller campaign`: many offline closed-loop runs in one process, in parallel (rayon).
//!
//! Cases are drawn up front from the seed ([`sample`]), each run is `offline`'s closed loop
//! for one case (the same law, model and substeps; [`channel`] adds noise and delay when
//! asked), and the rows are written in run order, chunk by chunk, so the output does not
//! depend on the number of threads and an interrupted campaign leaves the rows it finished.

pub mod aggregate;
pub mod args;
pub mod channel;
mod figures;
pub mod sample;

use std::io::Write;
use std::path::PathBuf;
use std::time::Instant;

use rayon::prelude::*;
use serde::Serialize;
use shared::config::{Config, PlantCase};
use shared::records::Percentiles;

use crate::assurance::AssuranceMonitor;
use crate::offline::{simulate_monitored, LawChoice};
use crate::records::{RunLabels, StepRecord, TrackingSummary};
use aggregate::{Criteria, DesignPolytope, Outcome, RunResult};
use sample::{Case, Sampling, Space};

/// Format version of `campaign.json`.
pub const SCHEMA_VERSION: u32 = 1;
/// Most threads `--threads` accepts.
pub const MAX_THREADS: usize = 256;
/// Worst runs whose trajectories are written and drawn.
pub const WORST_DRAWN: usize = 5;

/// Why a campaign stopped.
#[derive(Debug, thiserror::Error)]
pub enum CampaignError {
    /// Bad input, naming the option (exit 2).
    #[error("{option}: {message}")]
    BadInput { option: String, message: String },
    /// `--out` could not be claimed as the campaign's folder: bad input (exit 2).
    #[error(transparent)]
    OutDir(runtime::files::OutputError),
    /// The output could not be written (exit 1).
    #[error(transparent)]
    Output(#[from] runtime::files::OutputError),
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("figure: {0}")]
    Figure(#[from] report::PlotError),
    #[error("law: {0}")]
    Law(#[from] crate::offline::LawError),
    /// A run ended early on SIGINT/SIGTERM/SIGHUP ([`runtime::signals`]).
    #[error(transparent)]
    Stopped(#[from] runtime::signals::Stopped),
}

impl CampaignError {
    pub fn bad(option: impl Into<String>, message: impl Into<String>) -> CampaignError {
        CampaignError::BadInput { option: option.into(), message: message.into() }
    }

    pub fn exit_code(&self) -> u8 {
        match self {
            CampaignError::BadInput { .. } | CampaignError::OutDir(_) => 2,
            CampaignError::Output(e) if e.is_refusal() => 2,
            CampaignError::Stopped(_) => runtime::signals::exit_code(),
            _ => 1,
        }
    }
}

/// How progress is shown.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Progress {
    /// A bar on a terminal, a status line every few seconds and at the end otherwise.
    Auto,
    Quiet,
}

/// Everything a campaign needs, validated.
pub struct Plan {
    pub config: Config,
    pub law: LawChoice,
    pub space: Space,
    pub sampling: Sampling,
    pub runs: usize,
    pub grid_points: usize,
    pub seed: u64,
    /// Standard deviation of the measurement noise on [x, y, phi, v, omega].
    pub noise_sigma: [f64; 5],
    pub criteria: Criteria,
    pub threads: usize,
    pub out: PathBuf,
    pub progress: Progress,
}

impl Plan {
    pub fn polytope(&self) -> DesignPolytope {
        let nominal = self.config.nominal();
        DesignPolytope {
            beta: self.config.uncertainty.beta_interval(&nominal),
            alpha: self.config.uncertainty.alpha_interval(&nominal),
            vertices: self.law.vertices,
        }
    }

    pub fn cases(&self) -> Vec<Case> {
        sample::draw_cases(&self.space, self.sampling, self.runs, self.grid_points, self.seed)
    }
}

/// The configuration `controller offline` would need for this one case: the same scenario
/// with z(0) perturbed and the case's (effective) scales as its only plant case.
pub fn case_config(config: &Config, case: &Case) -> Config {
    let mut c = config.clone();
    for (v, d) in c.simulation.initial_state.iter_mut().zip(case.initial_offset) {
        *v += d;
    }
    let (mass_scale, inertia_scale) = case.effective_scales();
    c.simulation.cases = vec![PlantCase { mass_scale, inertia_scale }];
    c
}

/// One run: its row and its records.
pub fn run_one(plan: &Plan, case: &Case) -> Result<(RunResult, Vec<StepRecord>), CampaignError> {
    runtime::signals::unless_stopped()?; // before the law's initial solve
    let config = case_config(&plan.config, case);
    let plant = config.simulation.cases[0];
    let mut law = plan.law.make(&config, None).map_err(CampaignError::Law)?;
    if plan.noise_sigma.iter().any(|s| *s > 0.0) || case.input_delay_periods > 0 {
        law = Box::new(channel::Channel::new(law, plan.noise_sigma, sample::noise_rng(plan.seed, case.run), case.input_delay_periods));
    }
    let mut monitor = AssuranceMonitor::new(&config);
    // a stop ends a run at its next step (a clarabel run is seconds long)
    let records = simulate_monitored(&config, law.as_mut(), &mut monitor, &plant, |_| Ok(runtime::signals::unless_stopped()?), |_, _| {}, None).map_err(|e| match e.kind() {
        std::io::ErrorKind::Interrupted => CampaignError::Stopped(runtime::signals::Stopped),
        _ => CampaignError::Io { path: plan.out.clone(), source: e },
    })?;
    let labels = RunLabels {
        law: plan.law.law.name(),
        formulation: plan.law.formulation.name(),
        vertices: plan.law.vertices.name(),
        solver: plan.law.solver.name(),
        reference: config.reference.kind.name(),
        mass_scale: plant.mass_scale,
        inertia_scale: plant.inertia_scale,
        infeasibility_reason: None,
    };
    let mut summary = TrackingSummary::from_records(labels, &records, None);
    summary.assurance = Some(monitor.summary());
    let worst = records.iter().map(StepRecord::position_error).fold(0.0, f64::max);
    let gains = config.nominal().with_scales(plant.mass_scale, plant.inertia_scale).gains();
    let result = aggregate::run_result(*case, (gains.beta, gains.alpha), &plan.polytope(), &plan.criteria, &summary, worst);
    Ok((result, records))
}

/// Wall-clock facts of a campaign (not reproducible).
#[derive(Debug, Clone, Serialize)]
pub struct Timing {
    pub wall_s: f64,
    pub threads: usize,
    pub runs_per_s: f64,
    /// Over every run's median and 99th percentile solve time.
    pub solve_ms_p50_of_runs: Percentiles,
    pub solve_ms_p99_of_runs: Percentiles,
}

#[derive(Serialize)]
struct CampaignJson<'a> {
    schema_version: u32,
    #[serde(flatten)]
    outcome: &'a Outcome,
    seed: u64,
    sampling: Sampling,
    space: &'a Space,
    noise_sigma: [f64; 5],
    criteria: Criteria,
    settle_threshold_m: f64,
    law: String,
    reference: &'static str,
    duration_s: f64,
    design_polytope: serde_json::Value,
    worst_cases: Vec<&'a RunResult>,
    timing: Timing,
    /// The files this run wrote (a stopped run: the tables and this file, no figures).
    files: &'static [&'static str],
    /// The signal that stopped the campaign early (absent when it ran every case).
    #[serde(skip_serializing_if = "Option::is_none")]
    stopped_by_signal: Option<i32>,
}

/// How a campaign ended: every case run, or stopped early by a signal with the finished runs
/// in the tables and `campaign.json`.
pub struct CampaignEnd {
    pub outcome: Outcome,
    pub timing: Timing,
    /// The signal that stopped it early.
    pub stopped_by_signal: Option<i32>,
}

struct Rows {
    csv: std::io::BufWriter<std::fs::File>,
    times: std::io::BufWriter<std::fs::File>,
    path: PathBuf,
}

impl Rows {
    fn create(out: &runtime::files::OutDir) -> Result<Rows, CampaignError> {
        let open = |name: &str, header: &str| -> Result<std::io::BufWriter<std::fs::File>, CampaignError> {
            let path = out.join(name);
            let mut w = std::io::BufWriter::new(runtime::files::create_regular(&path)?);
            writeln!(w, "{header}").map_err(|e| CampaignError::Io { path, source: e })?;
            Ok(w)
        };
        Ok(Rows {
            csv: open("campaign.csv", aggregate::CAMPAIGN_CSV_HEADER)?,
            times: open("solver_times.csv", aggregate::SOLVER_TIMES_CSV_HEADER)?,
            path: out.join("campaign.csv"),
        })
    }

    fn append(&mut self, results: &[RunResult]) -> Result<(), CampaignError> {
        let io = |e| CampaignError::Io { path: self.path.clone(), source: e };
        for r in results {
            self.csv.write_all(aggregate::csv_row(r).as_bytes()).map_err(io)?;
            self.times.write_all(aggregate::solver_times_row(r).as_bytes()).map_err(io)?;
        }
        self.csv.flush().map_err(io)?;
        self.times.flush().map_err(io)
    }
}

/// Runs the campaign and writes `campaign.csv`, `solver_times.csv`, `campaign.json`, the
/// worst runs' trajectories and the figures to `plan.out`.
pub fn run_campaign(plan: &Plan) -> Result<CampaignEnd, CampaignError> {
    let out = runtime::files::OutDir::claim("--out", &plan.out, runtime::files::Role::Campaign).map_err(CampaignError::OutDir)?;
    figures::check_outputs(&out)?;
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(plan.threads)
        .build()
        .map_err(|e| CampaignError::bad("--threads", e.to_string()))?;
    let cases = plan.cases();
    let mut rows = Rows::create(&out)?;
    let display = report::progress::Display::for_stderr(plan.progress == Progress::Quiet);
    let meter = report::progress::Meter::new("controller campaign", "runs", cases.len() as u64, display);
    let start = Instant::now();
    let mut results: Vec<RunResult> = Vec::with_capacity(cases.len());
    // for the status line, counted chunk by chunk
    let (mut lost, mut raised) = (0, 0);
    // chunks keep rows in run order on disk while every thread stays busy
    let chunk = (plan.threads * 16).max(32);
    let mut stopped = false;
    for part in cases.chunks(chunk) {
        if runtime::signals::stop_requested() {
            stopped = true;
            break;
        }
        let ran: Vec<Result<RunResult, CampaignError>> = pool.install(|| {
            part.par_iter()
                .map(|case| {
                    let r = run_one(plan, case).map(|(r, _)| r);
                    meter.inc();
                    r
                })
                .collect()
        });
        let mut done = Vec::with_capacity(ran.len());
        for r in ran {
            match r {
                Ok(r) => done.push(r),
                Err(CampaignError::Stopped(_)) => stopped = true,
                Err(e) => return Err(e),
            }
        }
        rows.append(&done)?;
        lost += done.iter().filter(|r| !r.settled).count();
        raised += done.iter().filter(|r| r.outside_design_events > 0).count();
        results.extend(done);
        meter.set(results.len() as u64, || format!("not settled {lost}, outside_design raised {raised}"));
        if stopped {
            break;
        }
    }
    let stopped_by_signal = stopped.then(runtime::signals::stop_signal);
    meter.finish(&match stopped_by_signal {
        Some(sig) => format!("stopped by signal {sig}; not settled {lost}, outside_design raised {raised}"),
        None => format!("not settled {lost}, outside_design raised {raised}"),
    });
    let wall_s = start.elapsed().as_secs_f64();
    let outcome = aggregate::outcome(&results);
    let of = |f: fn(&RunResult) -> f64| Percentiles::of(&results.iter().map(f).collect::<Vec<_>>());
    let timing = Timing {
        wall_s,
        threads: plan.threads,
        runs_per_s: results.len() as f64 / wall_s.max(1e-9),
        solve_ms_p50_of_runs: of(|r| r.solve_ms.p50),
        solve_ms_p99_of_runs: of(|r| r.solve_ms.p99),
    };
    let worst = aggregate::worst_runs(&results, 10);
    if stopped_by_signal.is_none() {
        let drawn = figures::write_worst(plan, &out, &worst[..worst.len().min(WORST_DRAWN)])?;
        figures::draw(plan, &out, &results, &drawn)?;
    }
    write_json(plan, &out, &outcome, worst, timing.clone(), stopped_by_signal)?;
    Ok(CampaignEnd { outcome, timing, stopped_by_signal })
}

fn write_json(plan: &Plan, out: &runtime::files::OutDir, outcome: &Outcome, worst: Vec<&RunResult>, timing: Timing, stopped_by_signal: Option<i32>) -> Result<(), CampaignError> {
    let u = &plan.config.uncertainty;
    let p = plan.polytope();
    let json = CampaignJson {
        schema_version: SCHEMA_VERSION,
        outcome,
        seed: plan.seed,
        sampling: plan.sampling,
        space: &plan.space,
        noise_sigma: plan.noise_sigma,
        criteria: plan.criteria,
        settle_threshold_m: shared::records::SETTLE_THRESHOLD_M,
        law: plan.law.label(),
        reference: plan.config.reference.kind.name(),
        duration_s: plan.config.simulation.duration_s,
        design_polytope: serde_json::json!({
            "mass_scale": u.mass_scale, "inertia_scale": u.inertia_scale,
            "wheel_radius_scale": u.wheel_radius_scale, "half_axle_scale": u.half_axle_scale,
            "beta": [p.beta.min, p.beta.max], "alpha": [p.alpha.min, p.alpha.max], "vertices": p.vertices.name(),
        }),
        worst_cases: worst,
        timing,
        files: if stopped_by_signal.is_some() { &figures::FILES[..3] } else { &figures::FILES },
        stopped_by_signal,
    };
    let path = out.join("campaign.json");
    let text = serde_json::to_string_pretty(&json).map_err(|e| CampaignError::Io { path: path.clone(), source: e.into() })?;
    runtime::files::write_atomic(&path, &(text + "\n")).map_err(|e| CampaignError::Io { path, source: e })
}
