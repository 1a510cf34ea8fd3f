//! The solver object: its state, its public methods and the `LmiSolver` entry point.

use std::time::{Duration, Instant};

use super::blocks::Block;
use super::info::{Phase, PhaseClock};
use super::{IpmInfo, IpmSettings, Mat, D, NV};
use crate::problem::{BlockLmi, ProblemData};
use crate::solver::{LmiSolver, RawSolve, RawStatus};

/// The structure-exploiting interior-point solver (see the module documentation).
pub struct IpmSolver {
    pub(super) settings: IpmSettings,
    pub(super) lmi: Option<BlockLmi>,
    pub(super) blocks: Vec<Box<Block>>,
    /// Total dimension sum_b dim_b (the barrier parameter's degree, plus 1 for tau).
    pub(super) degree: usize,
    pub(super) c: [f64; NV],
    pub(super) norm_f0: f64,
    pub(super) x: [f64; NV],
    pub(super) tau: f64,
    pub(super) kappa: f64,
    /// Scale of the primal residual: S - F(x) - F0 tau = theta rz0.
    pub(super) theta: f64,
    /// Schur complement (full symmetric), its upper Cholesky factor and that factor's
    /// transpose.
    pub(super) h: [f64; NV * NV],
    pub(super) uh: [f64; NV * NV],
    pub(super) lh: [f64; NV * NV],
    /// 2 * block + (0 for S, 1 for Z) of the matrix that limited the last step.
    pub(super) bind: usize,
    /// Best iterate meeting the reduced tolerances in this run (see `give_up`); the blocks
    /// hold its S and Z.
    pub(super) best_valid: bool,
    pub(super) best_score: f64,
    pub(super) best_x: [f64; NV],
    pub(super) best_tkt: (f64, f64, f64),
    pub(super) best_info: IpmInfo,
    pub(super) info: IpmInfo,
    /// Previous solution for warm starts: x̄ and the blocks' S̄, Z̄.
    pub(super) warm_valid: bool,
    pub(super) warm_x: [f64; NV],
    pub(super) warm_s: Vec<Mat>,
    pub(super) warm_z: Vec<Mat>,
    /// Time per phase (with `settings.phase_times`).
    pub(super) clock: PhaseClock,
    /// The longest iteration of the warm run under a time limit: what the first iteration of
    /// its cold repeat is expected to take. Zero at the start of every solve, so that one
    /// long (pre-empted) iteration cannot stop later solves before their first iteration.
    pub(super) iteration_estimate: Duration,
}

impl Default for IpmSolver {
    fn default() -> Self {
        IpmSolver::new(IpmSettings::default())
    }
}

impl IpmSolver {
    pub fn new(settings: IpmSettings) -> IpmSolver {
        IpmSolver {
            settings,
            lmi: None,
            blocks: Vec::new(),
            degree: 0,
            c: [0.0; NV],
            norm_f0: 0.0,
            x: [0.0; NV],
            tau: 1.0,
            kappa: 1.0,
            theta: 1.0,
            h: [0.0; NV * NV],
            uh: [0.0; NV * NV],
            lh: [0.0; NV * NV],
            bind: 0,
            best_valid: false,
            best_score: f64::INFINITY,
            best_x: [0.0; NV],
            best_tkt: (1.0, 1.0, 1.0),
            best_info: IpmInfo::default(),
            info: IpmInfo::default(),
            warm_valid: false,
            warm_x: [0.0; NV],
            warm_s: Vec::new(),
            warm_z: Vec::new(),
            clock: PhaseClock::new(),
            iteration_estimate: Duration::ZERO,
        }
    }

    pub fn settings(&self) -> &IpmSettings {
        &self.settings
    }

    pub fn settings_mut(&mut self) -> &mut IpmSettings {
        &mut self.settings
    }

    /// Start each solve from the previous solution pushed back into the interior (when the
    /// previous solve succeeded with the same vertex count); otherwise cold.
    pub fn set_warm_start(&mut self, on: bool) {
        self.settings.warm_start = on;
    }

    /// Diagnostics of the last solve.
    pub fn info(&self) -> &IpmInfo {
        &self.info
    }

    /// The last iterate's dual blocks Z_b (divided by tau when `normalise`): after `Solved`
    /// an approximate dual optimum, after `PrimalInfeasible` the infeasibility certificate.
    /// Allocates (diagnostics and tests only).
    pub fn dual_blocks(&self, normalise: bool) -> Vec<nalgebra::DMatrix<f64>> {
        let s = if normalise { 1.0 / self.tau } else { 1.0 };
        self.blocks.iter().map(|b| nalgebra::DMatrix::from_fn(b.dim, b.dim, |r, c| s * b.z[r * D + c])).collect()
    }
}

impl LmiSolver for IpmSolver {
    fn name(&self) -> &'static str {
        "ipm"
    }

    fn solve(&mut self, data: &ProblemData, time_limit: Option<Duration>) -> RawSolve {
        let start = Instant::now();
        self.iteration_estimate = Duration::ZERO;
        self.clock.start(self.settings.phase_times, start);
        let nv = data.vertices.len();
        let finite = data.e.iter().all(|v| v.is_finite())
            && data.u_tilde_max.is_finite()
            && data.q1_sqrt.iter().chain(data.r_sqrt.iter()).all(|v| v.is_finite())
            && data.vertices.iter().all(|vx| vx.a.iter().chain(vx.b.iter()).all(|v| v.is_finite()));
        if nv == 0 || !finite {
            self.warm_valid = false;
            return RawSolve { status: RawStatus::SetupFailed, x: [0.0; NV], iterations: 0 };
        }
        let same = self.lmi.as_ref().is_some_and(|l| l.vertex_count() == nv);
        if same {
            if self.lmi.as_mut().expect("set up").update(data).is_err() {
                return RawSolve { status: RawStatus::SetupFailed, x: [0.0; NV], iterations: 0 };
            }
            self.build_structure(data);
        } else {
            self.setup(data);
        }
        self.clock.lap(Phase::Structure);
        let warm = self.settings.warm_start && self.warm_valid;
        let mut raw = self.run(start, time_limit);
        if warm && !matches!(raw.status, RawStatus::Solved | RawStatus::AlmostSolved | RawStatus::MaxTime) {
            // A warm start that did not end solved is repeated cold (`finish` cleared the
            // warm data): infeasibility certificates and hard instances fare better from
            // the well-centred cold point. The iterations of both runs are reported.
            let cold = self.run(start, time_limit);
            raw = RawSolve { iterations: raw.iterations + cold.iterations, ..cold };
        }
        self.info.phase_times = self.clock.finish(start);
        raw
    }
}

