//! `controller offline`: the paper's Section 4 in one process, one run per plant case.

use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use serde::Serialize;
use shared::config::{Config, Formulation, PlantCase, VertexSet};
use shared::model::integrate_zoh;

use crate::assurance::{observation, AssuranceMonitor};
use crate::law::{model_spec, ControlLaw, RhcController};
use report::plots::{line_chart, Series, PALETTE};
use crate::records::{write_row, RunLabels, StepRecord, TrackingSummary, CSV_HEADER};
use lmi::solver::LmiSolver;

pub use shared::choice::{GainUpdate, LawKind, SolverKind};

/// A new solver of this kind for the online law.
pub fn make_solver(kind: SolverKind) -> Box<dyn LmiSolver> {
    match kind {
        SolverKind::Clarabel => Box::new(lmi::clarabel_solver::ClarabelSolver::new(true)),
        SolverKind::ClarabelRebuild => Box::new(lmi::clarabel_solver::ClarabelSolver::new(false)),
        SolverKind::Ipm => Box::new(lmi::ipm::IpmSolver::new(lmi::ipm::IpmSettings::default())),
    }
}

/// Why a law could not be chosen or built (bad input: the options or the table file).
#[derive(Debug, thiserror::Error)]
pub enum LawError {
    /// `--table` given to the online law.
    #[error("--table needs --law offline-table")]
    TableWithoutTableLaw,
    /// The `--table` file is unusable (unreadable, another model, failed verification).
    #[error("--table {}: {source}", path.display())]
    TableFile { path: PathBuf, source: crate::table::TableError },
    /// The ellipsoid table cannot be built or used for this configuration.
    #[error("offline table: {0}")]
    Table(crate::table::TableError),
}

impl LawError {
    /// 2 (bad input), or the stop signal's code when a signal ended the table's build.
    pub fn exit_code(&self) -> u8 {
        match self {
            LawError::Table(e) => e.exit_code(),
            _ => 2,
        }
    }
}

/// Why `controller offline` stopped.
#[derive(Debug, thiserror::Error)]
pub enum OfflineError {
    #[error(transparent)]
    Law(#[from] LawError),
    /// `--out`, a case directory or a file in it.
    #[error("{}: {source}", path.display())]
    Io { path: PathBuf, source: std::io::Error },
    #[error(transparent)]
    Figure(#[from] report::PlotError),
    /// A file in `--out` is not a regular file (or `--out` is claimed by a live process).
    #[error(transparent)]
    Output(#[from] runtime::files::OutputError),
    /// `--out` or a case folder in it could not be claimed (in use, a link, not a directory,
    /// not writable): bad input.
    #[error(transparent)]
    OutDir(runtime::files::OutputError),
    /// SIGINT/SIGTERM/SIGHUP ([`runtime::signals`]) ended the run at a step: `summary.json`
    /// lists the `finished` cases, the running case's CSV holds the steps it ran.
    #[error("stopped by a signal after {finished} finished case(s); summary.json lists them, the running case's trajectory.csv holds the steps it ran; no figures")]
    Stopped { finished: usize },
}

impl OfflineError {
    /// 2 for an `--out` that cannot be claimed or holds something other than a file where a
    /// record goes (bad input), 1 for every other failure.
    pub fn exit_code(&self) -> u8 {
        match self {
            OfflineError::OutDir(_) => 2,
            OfflineError::Output(e) if e.is_refusal() => 2,
            OfflineError::Stopped { .. } => runtime::signals::exit_code(),
            _ => 1,
        }
    }
}

impl OfflineError {
    fn io(path: &Path) -> impl FnOnce(std::io::Error) -> OfflineError + '_ {
        move |source| OfflineError::Io { path: path.to_path_buf(), source }
    }
}

/// Everything that selects and builds a law; the table (if any) is built or loaded once.
#[derive(Clone)]
pub struct LawChoice {
    pub law: LawKind,
    pub formulation: Formulation,
    pub vertices: VertexSet,
    pub solver: SolverKind,
    pub gain_update: GainUpdate,
    pub interpolate: bool,
    pub table: Option<crate::table::EllipsoidTable>,
}

impl LawChoice {
    /// Builds (or loads from `table_path`) the ellipsoid table when the law needs one.
    #[allow(clippy::too_many_arguments)]
    pub fn prepare(
        config: &Config,
        law: LawKind,
        formulation: Formulation,
        vertices: VertexSet,
        solver: SolverKind,
        gain_update: GainUpdate,
        interpolate: bool,
        table_path: Option<&Path>,
    ) -> Result<LawChoice, LawError> {
        let table = match law {
            LawKind::Online => None,
            LawKind::OfflineTable => {
                let spec = model_spec(config, formulation, vertices);
                let table = match table_path {
                    Some(p) => crate::table::EllipsoidTable::load_for_config(p, config, &spec)
                        .map_err(|source| LawError::TableFile { path: p.to_path_buf(), source })?,
                    // a stop (signals installed by the caller) ends the seconds-long build
                    None => crate::table::EllipsoidTable::build_for_config_reporting(config, &spec, &mut |_, _| runtime::signals::unless_stopped())
                        .map_err(LawError::Table)?,
                };
                Some(table)
            }
        };
        Ok(LawChoice { law, formulation, vertices, solver, gain_update, interpolate, table })
    }

    /// A fresh law instance (one per run / plant case).
    pub fn make(&self, config: &Config, budget: Option<std::time::Duration>) -> Result<Box<dyn ControlLaw>, LawError> {
        let spec = model_spec(config, self.formulation, self.vertices);
        match (&self.table, self.gain_update) {
            (Some(table), _) => crate::table::TableController::new(config, spec, table.clone(), self.interpolate)
                .map(|c| Box::new(c) as Box<dyn ControlLaw>)
                .map_err(LawError::Table),
            (None, GainUpdate::Sync) => Ok(Box::new(RhcController::new(config, spec, make_solver(self.solver), budget))),
            (None, GainUpdate::Async) => Ok(Box::new(crate::async_law::AsyncRhc::new(config, spec, make_solver(self.solver), budget))),
            (None, GainUpdate::Ahead) => Ok(Box::new(RhcController::new(config, spec, make_solver(self.solver), budget).solving_ahead(config))),
        }
    }

    /// "online / reference-frame / independent / clarabel / sync" and the like.
    pub fn label(&self) -> String {
        match self.law {
            LawKind::Online => format!(
                "online / {} / {} / {} / {}",
                self.formulation.name(),
                self.vertices.name(),
                self.solver.name(),
                self.gain_update.name()
            ),
            LawKind::OfflineTable => format!(
                "offline-table ({} entries{}) / {} / {}",
                self.table.as_ref().map_or(0, |t| t.len()),
                if self.interpolate { ", interpolated" } else { "" },
                self.formulation.name(),
                self.vertices.name()
            ),
        }
    }
}

pub struct OfflineRun {
    pub law: LawChoice,
    /// Wall-clock duration of one period when paced (async laws need real time to pass).
    pub pace: Option<std::time::Duration>,
    pub cases: Vec<PlantCase>,
    pub out: PathBuf,
    /// Live status of each case (`--quiet`: none).
    pub display: report::progress::Display,
}

/// Name of a case's output directory.
pub fn case_name(case: &PlantCase) -> String {
    format!("m{:.3}_i{:.3}", case.mass_scale, case.inertia_scale)
}

/// Closed loop of one plant case: sample, update, integrate under zero-order hold.
/// Each record is handed to `sink` as soon as it exists (so a CSV is written as it goes).
pub fn simulate_case(
    config: &Config,
    controller: &mut dyn ControlLaw,
    case: &PlantCase,
    sink: impl FnMut(&StepRecord) -> std::io::Result<()>,
    progress: impl FnMut(usize, usize),
    pace: Option<std::time::Duration>,
) -> std::io::Result<Vec<StepRecord>> {
    simulate_monitored(config, controller, &mut AssuranceMonitor::new(config), case, sink, progress, pace)
}

/// [`simulate_case`] with the run-time assurance's monitor supplied by the caller (who reads
/// its summary afterwards).
pub fn simulate_monitored(
    config: &Config,
    controller: &mut dyn ControlLaw,
    monitor: &mut AssuranceMonitor,
    case: &PlantCase,
    mut sink: impl FnMut(&StepRecord) -> std::io::Result<()>,
    mut progress: impl FnMut(usize, usize),
    pace: Option<std::time::Duration>,
) -> std::io::Result<Vec<StepRecord>> {
    let sim = &config.simulation;
    let start = std::time::Instant::now();
    let truth = config.nominal().with_scales(case.mass_scale, case.inertia_scale).gains();
    let steps = sim.steps();
    let mut z = sim.initial_state();
    let mut records = Vec::with_capacity(steps);
    controller.before_first_step(0.0, &z);
    for k in 0..steps {
        if let Some(period) = pace {
            // Absolute schedule: sample k at start + k period, never bursting to catch up;
            // slept in slices, so a stop does not wait out a long period (time scale 0.01: 10 s)
            let due = start + period * k as u32;
            while let Some(rest) = due.checked_duration_since(std::time::Instant::now()).filter(|r| !r.is_zero()) {
                if runtime::signals::stop_requested() {
                    break;
                }
                std::thread::sleep(rest.min(std::time::Duration::from_millis(50)));
            }
        }
        let t = k as f64 * sim.period_s;
        let output = controller.update(t, &z);
        let z_d = controller.reference_at(t).z;
        let obs = observation(config.controller.formulation, k as u64, &z, &z_d, &output, controller.certificate(), true);
        let assurance = monitor.observe(t, &obs);
        let record = StepRecord { t, z, z_d, output, gain_age_steps: controller.gain_age_steps(), assurance, state_recv_mono_ns: None };
        sink(&record)?;
        records.push(record);
        controller.after_answer(t, &z, &output.u);
        z = integrate_zoh(&truth, &z, &output.u, sim.period_s, sim.rk4_substeps);
        progress(k + 1, steps);
    }
    Ok(records)
}

#[derive(Serialize)]
struct OfflineSummary<'a> {
    cases: &'a [TrackingSummary],
}

/// Runs every case, writing `out/<case>/trajectory.csv`, `out/summary.json` and the figures.
/// The summary is rewritten after each case, so an interrupted run leaves a valid file; a
/// stop ([`runtime::signals`], installed by the caller) ends the run at the next step with the
/// summary of the finished cases written.
pub fn run_offline(config: &Config, run: &OfflineRun) -> Result<Vec<TrackingSummary>, OfflineError> {
    // as every run's --out: not the folder of a live plant, controller or other offline run
    let _claim = runtime::files::OutDir::claim("--out", &run.out, runtime::files::Role::Offline).map_err(OfflineError::OutDir)?;
    let mut summaries = Vec::new();
    let mut all_records = Vec::new();
    for (i, case) in run.cases.iter().enumerate() {
        if runtime::signals::stop_requested() {
            // before the next case's files are made: an earlier run's stay as they were
            write_summary(&run.out, &summaries)?;
            return Err(OfflineError::Stopped { finished: summaries.len() });
        }
        let name = case_name(case);
        // a case folder is an output folder too: not a link, not a live run's
        let dir = runtime::files::output_subdir("--out", &run.out, &name)?;
        let _case_claim = runtime::files::OutDir::claim("--out", &dir, runtime::files::Role::Offline).map_err(OfflineError::OutDir)?;
        let csv_path = dir.join("trajectory.csv");
        let file = runtime::files::create_regular(&csv_path)?;
        let mut csv = BufWriter::new(file);
        writeln!(csv, "{CSV_HEADER}").map_err(OfflineError::io(&csv_path))?;
        let mut controller = run.law.make(config, None)?;
        let label = format!("{}, mass x{}, inertia x{}", run.law.label(), case.mass_scale, case.inertia_scale);
        let mut monitor = AssuranceMonitor::new(config);
        let meter = report::progress::Meter::new("controller offline", "steps", config.simulation.steps() as u64, run.display);
        let case_label = format!("case {}/{}: {label}", i + 1, run.cases.len());
        let ran = simulate_monitored(
            config,
            controller.as_mut(),
            &mut monitor,
            case,
            |r| write_row(&mut csv, r).and_then(|()| Ok(runtime::signals::unless_stopped()?)),
            |k, _| meter.set(k as u64, || case_label.clone()),
            run.pace,
        );
        let records = match ran {
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted && runtime::signals::stop_requested() => {
                meter.finish(&format!("{case_label}; stopped by a signal"));
                csv.flush().map_err(OfflineError::io(&csv_path))?;
                // written now even before any case finished: never an earlier run's summary
                write_summary(&run.out, &summaries)?;
                return Err(OfflineError::Stopped { finished: summaries.len() });
            }
            other => other.map_err(OfflineError::io(&csv_path))?,
        };
        meter.finish(&case_label);
        csv.flush().map_err(OfflineError::io(&csv_path))?;
        // The printed polytope's defect is structural: the same at every step.
        let reason = controller.structural_infeasibility();
        let labels = RunLabels {
            law: run.law.law.name(),
            formulation: run.law.formulation.name(),
            vertices: run.law.vertices.name(),
            solver: run.law.solver.name(),
            reference: config.reference.kind.name(),
            mass_scale: case.mass_scale,
            inertia_scale: case.inertia_scale,
            infeasibility_reason: reason,
        };
        let mut summary = TrackingSummary::from_records(labels, &records, None);
        summary.assurance = Some(monitor.summary());
        summaries.push(summary);
        write_summary(&run.out, &summaries)?;
        all_records.push((name, records));
    }
    draw_figures(&run.out, config, &all_records)?;
    Ok(summaries)
}

/// `out/summary.json`, replaced whole: a reader never sees a half-written summary, and a
/// failed write leaves no temporary.
pub fn write_summary(out: &Path, cases: &[TrackingSummary]) -> Result<(), OfflineError> {
    let path = out.join("summary.json");
    let text = shared::records::json_text(&OfflineSummary { cases }).map_err(|e| OfflineError::Io { path: path.clone(), source: e.into() })?;
    runtime::files::write_atomic(&path, &text).map_err(OfflineError::io(&path))
}

/// The paper's Fig. 2-4 (u_e1, u_e2, x-y paths) plus the position error, all cases per figure.
pub fn draw_figures(out: &Path, config: &Config, runs: &[(String, Vec<StepRecord>)]) -> Result<(), report::PlotError> {
    let series = |f: &dyn Fn(&StepRecord) -> (f64, f64)| -> Vec<Series<'static>> {
        runs.iter()
            .enumerate()
            .map(|(i, (name, recs))| Series {
                label: name.clone(),
                points: recs.iter().map(f).collect(),
                dashed: false,
                color: &PALETTE[i % PALETTE.len()],
            })
            .collect()
    };
    line_chart(&out.join("ue1.png"), "Control input error u_e1", "t (s)", "u_e1 (N m)", &series(&|r| (r.t, r.output.u_e[0])), false, false)?;
    line_chart(&out.join("ue2.png"), "Control input error u_e2", "t (s)", "u_e2 (N m)", &series(&|r| (r.t, r.output.u_e[1])), false, false)?;
    line_chart(
        &out.join("position_error.png"),
        "Position error ||(e1, e2)||",
        "t (s)",
        "m (log scale)",
        &series(&|r| (r.t, r.position_error())),
        true,
        false,
    )?;
    let mut xy = series(&|r| (r.z[0], r.z[1]));
    if let Some((_, recs)) = runs.first() {
        // The reference over the same time span, dashed.
        let reference = config.reference.reference();
        let t_end = recs.last().map_or(0.0, |r| r.t);
        let pts = (0..=400).map(|i| reference.at(t_end * i as f64 / 400.0).z).map(|z| (z[0], z[1])).collect();
        xy.push(Series { label: "reference".into(), points: pts, dashed: true, color: &PALETTE[5] });
    }
    line_chart(&out.join("xy.png"), "Position trajectories", "x (m)", "y (m)", &xy, false, true)?;
    draw_assurance(&out.join("assurance.png"), &config.nominal(), runs)
}

/// `assurance.png`: the relative decrease margin of every case (clipped to [-2, 2]: 0 is the
/// certificate's bound, 1 no decrease at all), and `mass_estimate.png`: the estimated mass and
/// inertia scales nominal beta / beta_hat and nominal alpha / alpha_hat.
fn draw_assurance(path: &std::path::Path, nominal: &shared::model::RobotParams, runs: &[(String, Vec<StepRecord>)]) -> Result<(), report::PlotError> {
    let series = |f: &dyn Fn(&StepRecord) -> Option<f64>| -> Vec<Series<'static>> {
        runs.iter()
            .enumerate()
            .map(|(i, (name, recs))| Series {
                label: name.clone(),
                points: recs.iter().filter_map(|r| f(r).map(|v| (r.t, v))).collect(),
                dashed: false,
                color: &PALETTE[i % PALETTE.len()],
            })
            .collect()
    };
    line_chart(
        path,
        "Decrease margin / required decrease (<= 0: certificate holds)",
        "t (s)",
        "relative margin",
        &series(&|r| r.assurance.relative_margin.map(|v| v.clamp(-2.0, 2.0))),
        false,
        false,
    )?;
    let mut scales = series(&|r| r.assurance.beta.map(|e| nominal.beta() / e.value));
    for s in &mut scales {
        s.label = format!("{} mass", s.label);
    }
    let mut inertia = series(&|r| r.assurance.alpha.map(|e| nominal.alpha() / e.value));
    for s in &mut inertia {
        s.label = format!("{} inertia", s.label);
        s.dashed = true;
    }
    scales.extend(inertia);
    line_chart(&path.with_file_name("mass_estimate.png"), "Estimated mass (solid) and inertia (dashed) scales", "t (s)", "x nominal", &scales, false, false)
}

/// Builds the law before any plant connects, seeding its gain if asked (`controller run` and
/// `controller replay` build it the same way). Returns the law and whether the start-up solve gave a gain (None:
/// not attempted).
pub fn build_law(config: &Config, choice: &LawChoice, seed: bool) -> Result<(Box<dyn ControlLaw>, Option<bool>), LawError> {
    let mut law = choice.make(config, None)?;
    let mut seeded = None;
    if seed && choice.law == LawKind::Online {
        let z0 = config.simulation.initial_state();
        let start = std::time::Instant::now();
        let spec = crate::law::model_spec(config, choice.formulation, choice.vertices);
        let gain = crate::law::initial_gain(config, &spec, make_solver(choice.solver).as_mut(), 0.0, &z0);
        seeded = Some(gain.is_some());
        match gain {
            Some(f) => {
                law.set_initial_gain(f);
                eprintln!("controller: initial gain solved for the configured z(0) in {:.1} ms", start.elapsed().as_secs_f64() * 1e3);
            }
            None => eprintln!("controller: no initial gain for the configured z(0) (problem not solved); steps fall back to u = u_d until one is"),
        }
    }
    // as the offline loop does (`simulate_monitored`), so that lockstep stays its bits
    law.before_first_step(0.0, &config.simulation.initial_state());
    Ok((law, seeded))
}
