//! `controller bench`: the figures behind the speed and memory claims, in one process run.
//!
//! - `online_solve_us`: every formulation and vertex set, every solver, on the states of a
//!   closed-loop run of the paper's scenario (not one state repeated);
//! - `offline_step_us`: the ellipsoid-table law on the same states;
//! - `allocations_per_step`: calls of the global allocator per step of each hot-path piece,
//!   after warm-up (the binary's global allocator counts per thread);
//! - `round_trip_us`: plant-side round trip to a zero-work controller process over iceoryx2
//!   (spin and blocking waits), the same with the `recorder` attached, polling (its default)
//!   and `--listen`, and without it again (the noise floor), alternated twelve times
//!   (`recorder_p99_ratio`, docs/recording.md), and in
//!   the same run over a Unix-domain socket of the same payload sizes (spin and blocking, and
//!   blocking paced at 1 kHz like the paced iceoryx2 rows) as the baseline;
//! - with the IPM among the solvers: `ipm_warm_cold` (the raw solve, cold against warm
//!   starts, on the same states), `ipm_phases_us` (where a solve's time goes, phase by phase,
//!   and the caller's verification) and `ipm_kernels_ns` (its dense kernels one by one).

use std::path::PathBuf;
use std::time::{Duration, Instant};

use serde::Serialize;
use runtime::alloc_count::count_allocations;
use shared::config::{Config, Formulation, PlantCase, VertexSet};
use shared::contract::{mono_now_ns, new_run_id, StateSample, TorqueSample};
use runtime::ipc::{ControllerEndpoint, IpcConfig, PlantEndpoint};
use shared::model::{integrate_zoh, State};
use shared::timing::{LatencyRecorder, LatencyStats};

use lmi::formulation::{empty_problem, fill_problem, ModelSpec};
use lmi::ipm::{IpmSettings, IpmSolver};
use controller::law::{model_spec, ControlLaw, RhcController};
use lmi::problem::{verify, LmiSolution, ProblemData};
use controller::offline::{make_solver, simulate_case, SolverKind};
use controller::records::{write_row, Percentiles, StepRecord};
use controller::deadline::DeadlineMonitor;

mod transport;
pub use transport::{echo_peer, uds_echo_peer};

/// Why a benchmark stopped (exit 1; an unusable `--out`, 2).
#[derive(Debug, thiserror::Error)]
pub enum BenchError {
    /// `--out` could not be made a folder.
    #[error("--out {}: {source}", path.display())]
    OutDir { path: std::path::PathBuf, source: std::io::Error },
    #[error("iceoryx2: {0}")]
    Ipc(#[from] runtime::ipc::IpcError),
    /// A file, a socket or a process start: what, and why.
    #[error("{what}: {source}")]
    Io { what: String, source: std::io::Error },
    /// A peer process (the echo peer, the recorder) did not appear or stopped answering.
    #[error("{0}")]
    Peer(String),
    #[error(transparent)]
    Table(#[from] controller::table::TableError),
    /// SIGINT/SIGTERM/SIGHUP ([`runtime::signals`]): the bench ends at its next phase or
    /// sample, its peers ended, and writes nothing (an earlier bench.json stays as it was).
    #[error("stopped by a signal; bench.json and bench.txt not written")]
    Stopped(#[from] runtime::signals::Stopped),
}

impl BenchError {
    /// 128 + n after signal n, 2 for bad input (an unusable `--out`), 1 for failures.
    pub fn exit_code(&self) -> u8 {
        match self {
            // a signal first (a wait it interrupted fails as IPC): as every labmate binary
            _ if runtime::signals::stop_requested() => runtime::signals::exit_code(),
            BenchError::OutDir { .. } => 2,
            _ => 1,
        }
    }

    fn io(what: impl Into<String>) -> impl FnOnce(std::io::Error) -> BenchError {
        let what = what.into();
        move |source| BenchError::Io { what, source }
    }
}
use transport::{recorder_pair, uds_round_trip};
use lmi::solver::{solve_and_verify, LmiSolver, RawStatus, SolveStatus};

pub struct BenchOptions {
    pub out: PathBuf,
    /// How many of the closed-loop states to solve per configuration (at most the run's).
    pub states: usize,
    pub solvers: Vec<SolverKind>,
    pub round_trips: usize,
    pub skip_round_trip: bool,
    /// This executable, started again as the echo peers.
    pub exe: PathBuf,
    /// Phase lines and the online solves' live status (`--quiet`: none).
    pub display: report::progress::Display,
}

#[derive(Serialize)]
pub struct SolveFigures {
    pub formulation: &'static str,
    pub vertices: &'static str,
    pub solver: &'static str,
    pub n: usize,
    pub solved: usize,
    pub infeasible: usize,
    pub other: usize,
    pub p50: f64,
    pub p99: f64,
    pub max: f64,
    pub iterations_p50: f64,
    pub iterations_max: f64,
    /// gamma at the first state (null unless solved).
    pub gamma0: Option<f64>,
}

#[derive(Serialize)]
pub struct Ratio {
    pub formulation: &'static str,
    pub vertices: &'static str,
    pub reference_solver: &'static str,
    pub solver: &'static str,
    /// reference p50 / solver p50, and the same for p99.
    pub p50_ratio: f64,
    pub p99_ratio: f64,
    /// Largest |gamma difference| / max(gamma, 1) over states both solved.
    pub max_gamma_rel_diff: f64,
    /// The same over the states where clarabel reported Solved (not AlmostSolved: its reduced
    /// accuracy tolerances), i.e. how the solvers agree where the reference is at full accuracy.
    pub max_gamma_rel_diff_reference_solved: f64,
    /// States both accepted on which clarabel reported AlmostSolved.
    pub reference_almost_solved: usize,
}

#[derive(Serialize, Default)]
pub struct Allocations {
    pub plant_step: f64,
    pub ipc_publish_state: f64,
    pub ipc_receive_state: f64,
    pub ipc_publish_torque: f64,
    pub ipc_receive_torque: f64,
    pub deadline_monitor: f64,
    pub assurance_monitor: f64,
    pub timing_recorder: f64,
    pub csv_record: f64,
    pub offline_law: f64,
    pub online_law_clarabel: f64,
    pub online_law_ipm: f64,
}

#[derive(Serialize, Clone)]
pub struct RoundTrip {
    pub transport: &'static str,
    pub wait: &'static str,
    pub payload_bytes: (usize, usize),
    pub n: u64,
    pub p50: f64,
    pub p99: f64,
    pub p999: f64,
    pub max: f64,
    pub min: f64,
    pub mean: f64,
}

/// The IPM's raw solve (no verification) on the closed-loop states from a cold start, warm
/// starts along the run (the default) and warm starts without the refinement pass.
#[derive(Serialize)]
pub struct IpmStartFigures {
    pub formulation: &'static str,
    pub vertices: &'static str,
    /// "cold", "warm" or "warm-no-refine".
    pub start: &'static str,
    pub n: usize,
    /// Wall time of the solve call (us).
    pub solve_us: Percentiles,
    /// CPU time of the calling thread during the solve (us): what other processes on the
    /// cores do not inflate.
    pub thread_cpu_us: Percentiles,
    pub iterations: Percentiles,
    /// By the solver's own status: Solved or AlmostSolved, infeasible, anything else.
    pub solved: usize,
    pub infeasible: usize,
    pub failed: usize,
    /// Claimed solved but rejected by the verification.
    pub unverified: usize,
}

/// Where the IPM's time goes (default settings, warm starts along the run): wall time per
/// solve of each phase (`IpmInfo::phase_times`) and of the caller's verification.
#[derive(Serialize)]
pub struct IpmPhaseFigures {
    pub formulation: &'static str,
    pub vertices: &'static str,
    pub n: usize,
    pub iterations_mean: f64,
    /// The median over the states of each phase's time (us): robust to the preemptions of a
    /// shared machine (the medians need not add up to the solve's).
    pub p50: PhaseUs,
    /// The mean (us): these add up to the solve's.
    pub mean: PhaseUs,
}

/// Time per solve (us) of each phase of the IPM, and of the verification.
#[derive(Serialize)]
pub struct PhaseUs {
    /// The data update and the problem structure (F0, structure vectors, rank-2 terms).
    pub structure: f64,
    /// The starting point and its factorisations.
    pub start: f64,
    /// S^-1, residuals and the termination check.
    pub residuals: f64,
    pub schur_assembly: f64,
    /// The Schur complement's Cholesky factorisation.
    pub factorisation: f64,
    /// The tau-row elimination, the affine and combined directions, the centring.
    pub directions: f64,
    /// Both step lengths, with the trial point's factorisations.
    pub step_length: f64,
    /// Taking the step and ending the run.
    pub update: f64,
    /// `solve_and_verify`'s work after the solver returned: the classification, the
    /// verification of every LMI block and the gain.
    pub verification: f64,
    /// The solve call, and the solve plus the verification.
    pub solve: f64,
    pub solve_and_verify: f64,
}

impl PhaseUs {
    /// From the columns of `ns` (one row per solve, in the order of the fields) by `stat`.
    fn of(ns: &[[f64; 11]], stat: impl Fn(&[f64]) -> f64) -> PhaseUs {
        let col = |k: usize| stat(&ns.iter().map(|r| r[k] / 1e3).collect::<Vec<_>>());
        PhaseUs {
            structure: col(0),
            start: col(1),
            residuals: col(2),
            schur_assembly: col(3),
            factorisation: col(4),
            directions: col(5),
            step_length: col(6),
            update: col(7),
            verification: col(8),
            solve: col(9),
            solve_and_verify: col(10),
        }
    }
}

/// One dense kernel of the IPM on 17 x 17 matrices.
#[derive(Serialize)]
pub struct KernelTiming {
    pub kernel: &'static str,
    /// Mean nanoseconds per call, the fastest of several batches.
    pub ns: f64,
}

#[derive(Serialize)]
pub struct BenchReport {
    pub machine: String,
    pub states_from: String,
    pub online_solve_us: Vec<SolveFigures>,
    pub solver_ratios: Vec<Ratio>,
    pub offline_step_us: Option<LatencyStats>,
    /// `--gain-update ahead` with the ipm: the answer's path of a step (the measured problem,
    /// the check of the solution made ahead, the command), on the same states in order, and
    /// how many of them applied the solution made ahead (None without the ipm).
    pub ahead_step_us: Option<AheadStep>,
    /// `assurance::AssuranceMonitor::observe` on the same states (certificates of the ipm law).
    pub assurance_step_us: LatencyStats,
    pub allocations_per_step: Allocations,
    pub round_trip_us: Vec<RoundTrip>,
    /// Per wait mode and recorder mode: round-trip p99 with the recorder attached / p99
    /// without, pooled over rounds that alternate in the same run.
    pub recorder_p99_ratio: Vec<(&'static str, f64)>,
    pub ipm_warm_cold: Vec<IpmStartFigures>,
    pub ipm_phases_us: Vec<IpmPhaseFigures>,
    pub ipm_kernels_ns: Vec<KernelTiming>,
}

fn machine() -> String {
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|t| t.lines().find(|l| l.starts_with("model name")).map(|l| l.split(':').nth(1).unwrap_or("").trim().to_string()))
        .unwrap_or_else(|| "unknown CPU".into());
    let kernel = std::fs::read_to_string("/proc/sys/kernel/osrelease").unwrap_or_default();
    format!("{cpu}, {} CPUs, Linux {}", std::thread::available_parallelism().map_or(0, |n| n.get()), kernel.trim())
}

#[derive(Serialize)]
pub struct AheadStep {
    pub step_us: LatencyStats,
    /// Steps whose gain was the solution made ahead (`GainSource::Ahead`).
    pub applied: u64,
}

/// Times `ControlLaw::update` of the ahead law along the closed loop (five passes, each from
/// the start); the solve after each answer is not timed. The states come from the nominal
/// closed loop, so the predictions are exact and every step should apply its solution.
fn ahead_step(config: &Config, spec: ModelSpec, states: &[(f64, State)]) -> AheadStep {
    let mut rec = LatencyRecorder::new(0);
    let mut applied = 0;
    for _ in 0..5 {
        let mut law = RhcController::new(config, spec, make_solver(SolverKind::Ipm), None).solving_ahead(config);
        if let Some((t, z)) = states.first() {
            law.before_first_step(*t, z);
        }
        for (t, z) in states {
            let start = Instant::now();
            let out = std::hint::black_box(ControlLaw::update(&mut law, *t, z));
            rec.record_ns(start.elapsed().as_nanos() as u64);
            applied += u64::from(out.gain_source == controller::law::GainSource::Ahead);
            law.after_answer(*t, z, &out.u);
        }
    }
    AheadStep { step_us: rec.stats(), applied }
}

/// The paper's default problem (the reference-frame model, independent vertices: 4 vertices),
/// on which the closed loop runs and the allocations, the assurance and the table are measured.
const PAPER_PROBLEM: (Formulation, VertexSet) = (Formulation::ReferenceFrame, VertexSet::Independent);

/// The (t, z) states of a closed-loop run of the paper's scenario (nominal plant).
fn closed_loop_states(config: &Config, spec: ModelSpec) -> Result<Vec<(f64, State)>, BenchError> {
    let mut law = RhcController::new(config, spec, make_solver(SolverKind::Ipm), None);
    let case = PlantCase { mass_scale: 1.0, inertia_scale: 1.0 };
    let records = simulate_case(config, &mut law, &case, |_| Ok(()), |_, _| {}, None).map_err(BenchError::io("the closed-loop run"))?;
    Ok(records.iter().map(|r| (r.t, r.z)).collect())
}

const COMBOS: [(Formulation, VertexSet); 5] = [
    (Formulation::Printed, VertexSet::Independent),
    (Formulation::FrozenHeading, VertexSet::Paired),
    (Formulation::FrozenHeading, VertexSet::Independent),
    (Formulation::ReferenceFrame, VertexSet::Paired),
    (Formulation::ReferenceFrame, VertexSet::Independent),
];

/// Each state's LMI problem for a formulation and vertex set.
fn problems(config: &Config, states: &[(f64, State)], formulation: Formulation, vertices: VertexSet) -> Vec<ProblemData> {
    let spec = model_spec(config, formulation, vertices);
    let reference = config.reference.reference();
    let nominal = config.nominal().gains();
    let mut data = empty_problem(&spec);
    states
        .iter()
        .map(|(t, z)| {
            let r = reference.at(*t);
            fill_problem(&spec, z, &r, r.feed_forward(&nominal).norm(), &mut data);
            data.clone()
        })
        .collect()
}

/// The printed formulation has one vertex set ("paper-4").
fn vertices_name(formulation: Formulation, vertices: VertexSet) -> &'static str {
    if formulation == Formulation::Printed {
        "paper-4"
    } else {
        vertices.name()
    }
}

fn time_solves(
    config: &Config,
    problems: &[ProblemData],
    formulation: Formulation,
    vertices: VertexSet,
    solver: SolverKind,
    display: report::progress::Display,
) -> (SolveFigures, Vec<Option<(f64, bool)>>) {
    let mut s = make_solver(solver);
    let meter = report::progress::Meter::new("controller bench", "solves", problems.len() as u64, display);
    let (mut us, mut its, mut gammas) = (Vec::new(), Vec::new(), Vec::new());
    let (mut solved, mut infeasible, mut other) = (0, 0, 0);
    for data in problems {
        if runtime::signals::stop_requested() {
            break; // the next phase boundary ends the bench
        }
        let start = Instant::now();
        let out = solve_and_verify(s.as_mut(), data, None, config.controller.verify_tolerance);
        us.push(start.elapsed().as_secs_f64() * 1e6);
        its.push(out.iterations as f64);
        match out.status {
            SolveStatus::Solved => solved += 1,
            SolveStatus::Infeasible => infeasible += 1,
            _ => other += 1,
        }
        // (gamma, the solver only reached its reduced "almost solved" accuracy)
        gammas.push(out.accepted.map(|a| (a.0.gamma, out.raw == RawStatus::AlmostSolved)));
        // outside the timed solve
        meter.set(us.len() as u64, || format!("{} / {} / {}: max so far {:.0} us", formulation.name(), vertices.name(), solver.name(), us.iter().copied().fold(0.0, f64::max)));
    }
    meter.finish(&format!("{} / {} / {}", formulation.name(), vertices.name(), solver.name()));
    let p = Percentiles::of(&us);
    let it = Percentiles::of(&its);
    let figures = SolveFigures {
        formulation: formulation.name(),
        vertices: vertices_name(formulation, vertices),
        solver: solver.name(),
        n: us.len(),
        solved,
        infeasible,
        other,
        p50: p.p50,
        p99: p.p99,
        max: p.max,
        iterations_p50: it.p50,
        iterations_max: it.max,
        gamma0: gammas.first().copied().flatten().map(|g| g.0),
    };
    (figures, gammas)
}

/// CPU time of the calling thread (us).
fn thread_cpu_us() -> f64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: clock_gettime writes into the timespec we own.
    unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    ts.tv_sec as f64 * 1e6 + ts.tv_nsec as f64 * 1e-3
}

/// The IPM's raw solve along the run from one kind of start (see `IpmStartFigures`).
fn ipm_start_figures(config: &Config, problems: &[ProblemData], f: Formulation, v: VertexSet, start: &'static str) -> IpmStartFigures {
    let settings = IpmSettings { warm_start: start != "cold", refine: start != "warm-no-refine", ..IpmSettings::default() };
    let mut ipm = IpmSolver::new(settings);
    let (mut us, mut cpu, mut its) = (Vec::new(), Vec::new(), Vec::new());
    let (mut solved, mut infeasible, mut failed, mut unverified) = (0, 0, 0, 0);
    for d in problems {
        let c0 = thread_cpu_us();
        let t0 = Instant::now();
        let raw = ipm.solve(d, None);
        us.push(t0.elapsed().as_secs_f64() * 1e6);
        cpu.push(thread_cpu_us() - c0);
        its.push(raw.iterations as f64);
        match raw.status {
            RawStatus::Solved | RawStatus::AlmostSolved => {
                solved += 1;
                if !verify(d, &LmiSolution::from_x(&raw.x), config.controller.verify_tolerance).accepted {
                    unverified += 1;
                }
            }
            RawStatus::PrimalInfeasible | RawStatus::DualInfeasible => infeasible += 1,
            _ => failed += 1,
        }
    }
    IpmStartFigures {
        formulation: f.name(),
        vertices: vertices_name(f, v),
        start,
        n: problems.len(),
        solve_us: Percentiles::of(&us),
        thread_cpu_us: Percentiles::of(&cpu),
        iterations: Percentiles::of(&its),
        solved,
        infeasible,
        failed,
        unverified,
    }
}

/// The IPM's time per phase along the run (see `IpmPhaseFigures`).
fn ipm_phase_figures(config: &Config, problems: &[ProblemData], f: Formulation, v: VertexSet) -> IpmPhaseFigures {
    let mut ipm = IpmSolver::new(IpmSettings { phase_times: true, ..IpmSettings::default() });
    let mut rows = Vec::with_capacity(problems.len());
    let mut iterations = 0u64;
    for d in problems {
        let t0 = Instant::now();
        let out = solve_and_verify(&mut ipm as &mut dyn LmiSolver, d, None, config.controller.verify_tolerance);
        let both = t0.elapsed().as_nanos() as u64;
        iterations += out.iterations as u64;
        let p = ipm.info().phase_times.unwrap_or_default();
        rows.push(
            [
                p.structure_ns,
                p.start_ns,
                p.residuals_ns,
                p.schur_assembly_ns,
                p.factorisation_ns,
                p.directions_ns,
                p.step_length_ns,
                p.update_ns,
                both.saturating_sub(p.total_ns),
                p.total_ns,
                both,
            ]
            .map(|ns| ns as f64),
        );
    }
    let n = problems.len().max(1) as f64;
    IpmPhaseFigures {
        formulation: f.name(),
        vertices: vertices_name(f, v),
        n: problems.len(),
        iterations_mean: iterations as f64 / n,
        p50: PhaseUs::of(&rows, |c| Percentiles::of(c).p50),
        mean: PhaseUs::of(&rows, |c| c.iter().sum::<f64>() / n),
    }
}

/// The IPM's sections for one formulation and vertex set: cold, warm (and, on the default
/// problem, warm without refinement) starts, and the time per phase.
fn ipm_figures(
    config: &Config,
    problems: &[ProblemData],
    f: Formulation,
    v: VertexSet,
    warm_cold: &mut Vec<IpmStartFigures>,
    phases: &mut Vec<IpmPhaseFigures>,
) {
    warm_cold.push(ipm_start_figures(config, problems, f, v, "cold"));
    warm_cold.push(ipm_start_figures(config, problems, f, v, "warm"));
    if (f, v) == PAPER_PROBLEM {
        warm_cold.push(ipm_start_figures(config, problems, f, v, "warm-no-refine"));
    }
    phases.push(ipm_phase_figures(config, problems, f, v));
}

/// The IPM's dense kernels one by one.
fn ipm_kernel_figures() -> Vec<KernelTiming> {
    lmi::ipm::kernel_timings(20_000, 5).into_iter().map(|(kernel, ns)| KernelTiming { kernel, ns }).collect()
}

/// Mean allocations per call of `f` after `warmup` calls, over `n` calls.
fn allocs_per_call(warmup: usize, n: usize, mut f: impl FnMut()) -> f64 {
    for _ in 0..warmup {
        f();
    }
    let ((), count) = count_allocations(|| {
        for _ in 0..n {
            f();
        }
    });
    count as f64 / n as f64
}

/// The monitor's inputs along the closed-loop states: the ipm law's outputs and certificates.
fn assurance_observations(config: &Config, spec: ModelSpec, states: &[(f64, State)]) -> Vec<(f64, controller::assurance::Observation)> {
    let mut law = RhcController::new(config, spec, make_solver(SolverKind::Ipm), None);
    states
        .iter()
        .enumerate()
        .map(|(k, (t, z))| {
            let out = law.update(*t, z);
            let z_d = law.reference_at(*t).z;
            (*t, controller::assurance::observation(PAPER_PROBLEM.0, k as u64, z, &z_d, &out, ControlLaw::certificate(&law), true))
        })
        .collect()
}

fn measure_allocations(
    config: &Config,
    spec: ModelSpec,
    states: &[(f64, State)],
    observations: &[(f64, controller::assurance::Observation)],
    table: Option<&controller::table::EllipsoidTable>,
    prefix: &str,
) -> Result<Allocations, BenchError> {
    let mut a = Allocations::default();
    let gains = config.nominal().gains();
    let u = shared::model::Input::new(0.5, -0.2);
    let mut z = config.simulation.initial_state();
    a.plant_step = allocs_per_call(10, 1000, || {
        z = integrate_zoh(&gains, &z, &u, config.simulation.period_s, config.simulation.rk4_substeps);
    });

    let mut k = 0usize;
    let mut next_state = || {
        k = (k + 1) % states.len();
        states[k]
    };
    for (solver, slot) in [(SolverKind::Clarabel, 0), (SolverKind::Ipm, 1)] {
        runtime::signals::unless_stopped()?;
        let mut law = RhcController::new(config, spec, make_solver(solver), None);
        let v = allocs_per_call(5, 40, || {
            if runtime::signals::stop_requested() {
                return; // 45 clarabel solves take seconds; the figure is dropped below
            }
            let (t, z) = next_state();
            std::hint::black_box(law.update(t, &z));
        });
        if slot == 0 {
            a.online_law_clarabel = v;
        } else {
            a.online_law_ipm = v;
        }
    }
    runtime::signals::unless_stopped()?;
    if let Some(table) = table {
        let mut law = controller::table::TableController::new(config, spec, table.clone(), true)?;
        a.offline_law = allocs_per_call(10, 1000, || {
            let (t, z) = next_state();
            std::hint::black_box(ControlLaw::update(&mut law, t, &z));
        });
    }
    let mut law = RhcController::new(config, spec, make_solver(SolverKind::Ipm), None);
    let (t0, z0) = states[0];
    let output = law.update(t0, &z0);
    let mut monitor = DeadlineMonitor::default();
    let mut step = 0u64;
    a.deadline_monitor = allocs_per_call(10, 1000, || {
        step += 1;
        monitor.observe(step, &output, Some(Duration::from_millis(90)));
    });
    let mut assurance = controller::assurance::AssuranceMonitor::new(config);
    let mut i = 0usize;
    a.assurance_monitor = allocs_per_call(10, 1000, || {
        i += 1;
        let (t, o) = &observations[i % observations.len()];
        std::hint::black_box(assurance.observe(*t, &controller::assurance::Observation { seq: i as u64, ..*o }));
    });
    let mut rec = LatencyRecorder::new(2000);
    a.timing_recorder = allocs_per_call(10, 1000, || rec.record_ns(12_345));
    let mut buf: Vec<u8> = Vec::with_capacity(1 << 20);
    let record = StepRecord { t: t0, z: z0, z_d: z0, output, gain_age_steps: 0, assurance: Default::default(), state_recv_mono_ns: Some(t0 as u64) };
    a.csv_record = allocs_per_call(10, 1000, || {
        buf.clear();
        let _ = write_row(&mut buf, &record);
    });

    // Both endpoints in this thread: publish and receive each way.
    let ipc = IpcConfig::new(prefix)?;
    let mut plant = PlantEndpoint::new(&ipc)?;
    let mut ctrl = ControllerEndpoint::new(&ipc)?;
    let run = new_run_id();
    let mut seq = 0u64;
    let mut state = StateSample::new(run, 0, 0.0, [0.0; 5], 0);
    let mut torque = TorqueSample::answering(&state, run, [0.0, 0.0], 0);
    for _ in 0..20 {
        let _ = plant.publish_state(&state);
        let _ = ctrl.try_state();
        let _ = ctrl.publish_torque(&torque);
        let _ = plant.try_torque();
    }
    let n = 500;
    let (mut pub_s, mut rec_s, mut pub_t, mut rec_t) = (0u64, 0u64, 0u64, 0u64);
    for _ in 0..n {
        seq += 1;
        state.seq = seq;
        pub_s += count_allocations(|| plant.publish_state(&state)).1;
        rec_s += count_allocations(|| ctrl.try_state()).1;
        torque.answers_seq = seq;
        pub_t += count_allocations(|| ctrl.publish_torque(&torque)).1;
        rec_t += count_allocations(|| plant.try_torque()).1;
    }
    a.ipc_publish_state = pub_s as f64 / n as f64;
    a.ipc_receive_state = rec_s as f64 / n as f64;
    a.ipc_publish_torque = pub_t as f64 / n as f64;
    a.ipc_receive_torque = rec_t as f64 / n as f64;
    drop(ctrl);
    drop(plant);
    let _ = ipc.remove_leftovers();
    Ok(a)
}

/// Every measurement of `controller bench`, in order. One piece: the phases share the
/// closed-loop states and each is a few lines calling its own function.
pub fn run_bench(config: &Config, opts: &BenchOptions) -> Result<BenchReport, BenchError> {
    std::fs::create_dir_all(&opts.out).map_err(|source| BenchError::OutDir { path: opts.out.clone(), source })?;
    // each phase starts here: a stop requested before it ends the bench
    let say = |line: std::fmt::Arguments| -> Result<(), BenchError> {
        runtime::signals::unless_stopped()?;
        if opts.display != report::progress::Display::Quiet {
            eprintln!("bench: {line}");
        }
        Ok(())
    };
    say(format_args!("closed-loop states of the paper scenario (reference-frame/independent, ipm, nominal plant)"))?;
    let paper = model_spec(config, PAPER_PROBLEM.0, PAPER_PROBLEM.1);
    let mut states = closed_loop_states(config, paper)?;
    states.truncate(opts.states.max(1));
    let mut online = Vec::new();
    let mut ratios = Vec::new();
    let (mut ipm_warm_cold, mut ipm_phases_us) = (Vec::new(), Vec::new());
    let with_ipm = opts.solvers.contains(&SolverKind::Ipm);
    for (f, v) in COMBOS {
        let problems = problems(config, &states, f, v);
        let mut per_solver = Vec::new();
        for &solver in &opts.solvers {
            // The rebuild comparison is only measured on the default problem.
            if solver == SolverKind::ClarabelRebuild && (f, v) != PAPER_PROBLEM {
                continue;
            }
            say(format_args!("online solve {} / {} / {} on {} states", f.name(), v.name(), solver.name(), states.len()))?;
            let (fig, gammas) = time_solves(config, &problems, f, v, solver, opts.display);
            per_solver.push((solver, fig.p50, fig.p99, gammas));
            online.push(fig);
        }
        if let Some((ref_solver, rp50, rp99, rg)) = per_solver.iter().find(|p| p.0 == SolverKind::Clarabel) {
            for (solver, p50, p99, g) in per_solver.iter().filter(|p| p.0 != SolverKind::Clarabel) {
                // (difference, clarabel was only almost solved) over the states both accepted
                let both: Vec<(f64, bool)> = rg
                    .iter()
                    .zip(g)
                    .filter_map(|(a, b)| Some((a.as_ref()?, b.as_ref()?)))
                    // Relative for gamma >= 1, absolute below: near the origin gamma -> 0 and
                    // both solvers' tolerances are absolute, so a pure ratio means nothing there.
                    .map(|(a, b)| ((a.0 - b.0).abs() / a.0.abs().max(1.0), a.1))
                    .collect();
                let diff = both.iter().map(|d| d.0).fold(0.0, f64::max);
                let diff_solved = both.iter().filter(|d| !d.1).map(|d| d.0).fold(0.0, f64::max);
                let almost = both.iter().filter(|d| d.1).count();
                ratios.push(Ratio {
                    formulation: f.name(),
                    vertices: vertices_name(f, v),
                    reference_solver: ref_solver.name(),
                    solver: solver.name(),
                    p50_ratio: rp50 / p50,
                    p99_ratio: rp99 / p99,
                    max_gamma_rel_diff: diff,
                    max_gamma_rel_diff_reference_solved: diff_solved,
                    reference_almost_solved: almost,
                });
            }
        }
        if with_ipm {
            say(format_args!("ipm cold and warm starts, phases, on {} / {}", f.name(), v.name()))?;
            ipm_figures(config, &problems, f, v, &mut ipm_warm_cold, &mut ipm_phases_us);
        }
    }
    if with_ipm {
        say(format_args!("ipm kernels"))?;
    }
    let ipm_kernels_ns = if with_ipm { ipm_kernel_figures() } else { Vec::new() };
    say(format_args!("offline-table step on the same states"))?;
    let spec = paper;
    // built once, for this figure and the allocations; a stop ends the build at its next level
    let table = controller::table::EllipsoidTable::build_for_config_reporting(config, &spec, &mut |_, _| runtime::signals::unless_stopped()).ok();
    runtime::signals::unless_stopped()?;
    let offline_step_us = table.clone().and_then(|table| {
        let mut law = controller::table::TableController::new(config, spec, table, true).ok()?;
        let mut rec = LatencyRecorder::new(0);
        for _ in 0..5 {
            for (t, z) in &states {
                let start = Instant::now();
                std::hint::black_box(ControlLaw::update(&mut law, *t, z));
                rec.record_ns(start.elapsed().as_nanos() as u64);
            }
        }
        Some(rec.stats())
    });
    let ahead_step_us = if with_ipm {
        say(format_args!("ahead step (ipm) on the same states"))?;
        Some(ahead_step(config, paper, &states))
    } else {
        None
    };
    say(format_args!("assurance monitor step on the same states"))?;
    let observations = assurance_observations(config, paper, &states);
    let mut assurance = controller::assurance::AssuranceMonitor::new(config);
    let mut rec = LatencyRecorder::new(0);
    for round in 0..20u64 {
        for (k, (t, o)) in observations.iter().enumerate() {
            let obs = controller::assurance::Observation { seq: round * observations.len() as u64 + k as u64, ..*o };
            let start = Instant::now();
            std::hint::black_box(assurance.observe(*t, &obs));
            rec.record_ns(start.elapsed().as_nanos() as u64);
        }
    }
    let assurance_step_us = rec.stats();
    let prefix = format!("bench{}x{}", std::process::id(), mono_now_ns() % 1_000_000_000);
    say(format_args!("allocations per step"))?;
    let allocations = measure_allocations(config, paper, &states, &observations, table.as_ref(), &format!("{prefix}a"))?;
    let mut round_trips = Vec::new();
    let mut recorder_p99_ratio = Vec::new();
    if !opts.skip_round_trip {
        for wait in ["spin", "block"] {
            say(format_args!("round trip iceoryx2 ({wait}, back to back), {} samples, without and with the recorder, alternated", opts.round_trips))?;
            recorder_pair(&opts.exe, &format!("{prefix}{wait}"), wait, opts.round_trips, false, &mut round_trips, &mut recorder_p99_ratio)?;
            if wait == "block" {
                // as a 1 kHz loop: the recorder's work then fits between samples
                say(format_args!("round trip iceoryx2 ({wait}, paced at 1 kHz), {} samples, without and with the recorder, alternated", opts.round_trips.min(3000)))?;
                recorder_pair(&opts.exe, &format!("{prefix}{wait}k"), wait, opts.round_trips.min(3000), true, &mut round_trips, &mut recorder_p99_ratio)?;
            }
            say(format_args!("round trip unix socket ({wait}), {} samples", opts.round_trips))?;
            let path = std::env::temp_dir().join(format!("{prefix}{wait}.sock"));
            round_trips.push(uds_round_trip(&opts.exe, &path, wait, opts.round_trips, false)?);
            if wait == "block" {
                // the baseline of the paced rows: a waiter that sleeps between samples wakes
                // from idle, which costs both transports more than back to back
                say(format_args!("round trip unix socket ({wait}, paced at 1 kHz), {} samples", opts.round_trips.min(3000)))?;
                round_trips.push(uds_round_trip(&opts.exe, &path, wait, opts.round_trips.min(3000), true)?);
            }
        }
    }
    // a phase cut short by a stop is no figure
    runtime::signals::unless_stopped()?;
    let report = BenchReport {
        machine: machine(),
        states_from: format!("{} states of a closed-loop run of the paper scenario (nominal plant)", states.len()),
        online_solve_us: online,
        solver_ratios: ratios,
        offline_step_us,
        ahead_step_us,
        assurance_step_us,
        allocations_per_step: allocations,
        round_trip_us: round_trips,
        recorder_p99_ratio,
        ipm_warm_cold,
        ipm_phases_us,
        ipm_kernels_ns,
    };
    let text = shared::records::json_text(&report).map_err(|e| BenchError::Io { what: "bench.json".into(), source: e.into() })?;
    // replaced, never written through a link someone left at the name
    runtime::files::write_atomic(&opts.out.join("bench.json"), &text).map_err(BenchError::io("bench.json"))?;
    runtime::files::write_atomic(&opts.out.join("bench.txt"), &table_text(&report)).map_err(BenchError::io("bench.txt"))?;
    Ok(report)
}

/// The readable table printed at the end (and written to bench.txt).
pub fn table_text(r: &BenchReport) -> String {
    use std::fmt::Write as _;
    let mut s = String::new();
    let _ = writeln!(s, "machine: {}", r.machine);
    let _ = writeln!(s, "states: {}\n", r.states_from);
    let _ = writeln!(s, "online solve (us)            solver             n  solved  p50       p99       max       iters p50/max  gamma0");
    for f in &r.online_solve_us {
        let _ = writeln!(
            s,
            "{:<16} {:<11} {:<17} {:>4} {:>6}  {:>9.0} {:>9.0} {:>9.0} {:>6.0}/{:<6.0} {}",
            f.formulation,
            f.vertices,
            f.solver,
            f.n,
            f.solved,
            f.p50,
            f.p99,
            f.max,
            f.iterations_p50,
            f.iterations_max,
            f.gamma0.map_or("-".into(), |g| format!("{g:.3}"))
        );
    }
    if !r.solver_ratios.is_empty() {
        let _ = writeln!(s, "\nspeed-up against clarabel      solver            p50 x    p99 x   max |dgamma|/max(gamma,1): all   clarabel Solved   (AlmostSolved states)");
        for q in &r.solver_ratios {
            let _ = writeln!(
                s,
                "{:<16} {:<13} {:<17} {:>6.1} {:>8.1}   {:>28.2e}   {:>15.2e}   ({})",
                q.formulation,
                q.vertices,
                q.solver,
                q.p50_ratio,
                q.p99_ratio,
                q.max_gamma_rel_diff,
                q.max_gamma_rel_diff_reference_solved,
                q.reference_almost_solved
            );
        }
    }
    ipm_tables(&mut s, r);
    if let Some(o) = &r.offline_step_us {
        let _ = writeln!(s, "\noffline-table step (us): n {} p50 {:.3} p99 {:.3} max {:.3}", o.n, o.p50, o.p99, o.max);
    }
    if let Some(a) = &r.ahead_step_us {
        let o = &a.step_us;
        let _ = writeln!(s, "ahead step, the answer's path (us): n {} p50 {:.3} p99 {:.3} max {:.3}; the solution made ahead applied at {} of {} steps", o.n, o.p50, o.p99, o.max, a.applied, o.n);
    }
    let m = &r.assurance_step_us;
    let _ = writeln!(s, "\nassurance monitor step (us): n {} p50 {:.3} p99 {:.3} max {:.3}", m.n, m.p50, m.p99, m.max);
    let a = &r.allocations_per_step;
    let _ = writeln!(s, "\nallocations per step (after warm-up):");
    for (name, v) in [
        ("plant step (RK4, 10 substeps)", a.plant_step),
        ("iceoryx2 publish state", a.ipc_publish_state),
        ("iceoryx2 receive state", a.ipc_receive_state),
        ("iceoryx2 publish torque", a.ipc_publish_torque),
        ("iceoryx2 receive torque", a.ipc_receive_torque),
        ("deadline monitor", a.deadline_monitor),
        ("assurance monitor", a.assurance_monitor),
        ("timing recorder", a.timing_recorder),
        ("CSV record", a.csv_record),
        ("offline-table law", a.offline_law),
        ("online law, clarabel", a.online_law_clarabel),
        ("online law, ipm", a.online_law_ipm),
    ] {
        let _ = writeln!(s, "  {name:<32} {v:>10.2}");
    }
    if !r.round_trip_us.is_empty() {
        let _ = writeln!(s, "\nround trip (us), zero-work controller   n       min     p50     p99    p99.9     max");
        for t in &r.round_trip_us {
            let _ = writeln!(
                s,
                "  {:<14} {:<6} {:>3}/{:<3} B  {:>7} {:>7.1} {:>7.1} {:>7.1} {:>8.1} {:>7.1}",
                t.transport, t.wait, t.payload_bytes.0, t.payload_bytes.1, t.n, t.min, t.p50, t.p99, t.p999, t.max
            );
        }
        for (key, ratio) in &r.recorder_p99_ratio {
            match key.strip_suffix(", none") {
                Some(wait) => {
                    let _ = writeln!(s, "  no recorder again ({wait}): p99 x{ratio:.2} of the first bare loop's (the noise floor)");
                }
                None => {
                    let _ = writeln!(s, "  recorder attached ({key}): p99 x{ratio:.2} of the bare loop's (bound 1.1)");
                }
            }
        }
    }
    s
}

/// The IPM's sections of the table: cold against warm starts, time per phase, kernels.
fn ipm_tables(s: &mut String, r: &BenchReport) {
    use std::fmt::Write as _;
    if !r.ipm_warm_cold.is_empty() {
        let _ = writeln!(s, "\nipm raw solve (us)                  start             n      p50      p99      max  cpu p50  cpu p99  iters p50/p99/max  solved/infeasible/failed  unverified");
        for f in &r.ipm_warm_cold {
            let _ = writeln!(
                s,
                "{:<16} {:<11}        {:<14} {:>4} {:>8.0} {:>8.0} {:>8.0} {:>8.0} {:>8.0}  {:>17}  {:>24}  {:>10}",
                f.formulation,
                f.vertices,
                f.start,
                f.n,
                f.solve_us.p50,
                f.solve_us.p99,
                f.solve_us.max,
                f.thread_cpu_us.p50,
                f.thread_cpu_us.p99,
                format!("{:.0}/{:.0}/{:.0}", f.iterations.p50, f.iterations.p99, f.iterations.max),
                format!("{}/{}/{}", f.solved, f.infeasible, f.failed),
                f.unverified
            );
        }
    }
    if !r.ipm_phases_us.is_empty() {
        let _ = writeln!(s, "\nipm phases (us per solve, warm; p50 over states, mean in brackets)");
        let _ = writeln!(s, "                              iters  structure     start  residuals     schur    factor  directions      step    update |     solve  verification");
        for p in &r.ipm_phases_us {
            let (a, m) = (&p.p50, &p.mean);
            let cell = |x: f64, y: f64| format!("{x:.0} ({y:.0})");
            let _ = writeln!(
                s,
                "{:<16} {:<11} {:>6.1} {:>10} {:>9} {:>10} {:>9} {:>9} {:>11} {:>9} {:>9} | {:>9} {:>13}",
                p.formulation,
                p.vertices,
                p.iterations_mean,
                cell(a.structure, m.structure),
                cell(a.start, m.start),
                cell(a.residuals, m.residuals),
                cell(a.schur_assembly, m.schur_assembly),
                cell(a.factorisation, m.factorisation),
                cell(a.directions, m.directions),
                cell(a.step_length, m.step_length),
                cell(a.update, m.update),
                cell(a.solve, m.solve),
                cell(a.verification, m.verification)
            );
        }
    }
    if !r.ipm_kernels_ns.is_empty() {
        let _ = writeln!(s, "\nipm kernels on 17 x 17, or K x K where named (ns per call, fastest batch)");
        for k in &r.ipm_kernels_ns {
            let _ = writeln!(s, "  {:<34} {:>9.1}", k.kernel, k.ns);
        }
    }
}
