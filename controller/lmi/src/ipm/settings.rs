//! Tunable parameters of the solver.

/// Tunable parameters of [`IpmSolver`](super::IpmSolver).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IpmSettings {
    /// Iteration cap (`RawStatus::MaxIterations`). Default 100 (typical runs take 10-25).
    pub max_iterations: u32,
    /// Primal and dual relative residual tolerance. Default 1e-9: the gap test usually binds
    /// last, so this costs under 1% more iterations than 1e-8, and it keeps the returned
    /// gamma within ~1e-6 relative of the optimum (at 1e-8 the residual allowed gamma errors
    /// of ~1e-6).
    pub tol_feas: f64,
    /// Absolute duality gap tolerance. Default 1e-8.
    pub tol_gap_abs: f64,
    /// Relative duality gap tolerance. Default 1e-8.
    pub tol_gap_rel: f64,
    /// Relative complementarity gap <S̄, Z̄> / max(1, |p|) required for `Solved` besides the
    /// objective gap (see the module docs). Default 1e-6 (it bounds the gamma error at about that
    /// level; 1e-7 leaves twice as many runs AlmostSolved).
    pub tol_compl: f64,
    /// Infeasibility certificate tolerance (see the module docs). Default 1e-8.
    pub tol_infeas: f64,
    /// Tolerances used when the iteration stalls (`AlmostSolved`). Default 1e-5.
    pub reduced_tol: f64,
    /// Fraction of the distance to the boundary taken per step. Default 0.99.
    pub max_step_fraction: f64,
    /// Scale zeta of the cold start's dual Z = zeta I (with S = I, tau = 1,
    /// kappa = sqrt(zeta)). Default 10: the dual optimum of this family is large (<F0, Z> =
    /// -gamma, gamma ~ 10^2); against zeta = 1 it saves 1-2 iterations at the median and 1-4 at
    /// p99 on the closed-loop states and 4% of the iterations on the random instances (close to
    /// SDPT3's max(10, sqrt(n), n max_i (1 + |c_i|) / (1 + ||F_i||)) ~ 10-30 here).
    pub start_dual_scale: f64,
    /// Start from the previous solution (see
    /// [`IpmSolver::set_warm_start`](super::IpmSolver::set_warm_start)). Default true: on the
    /// closed-loop states of the paper scenario (three plant cases, four formulations/vertex
    /// sets) it takes about 30% fewer iterations (p99 15-17 against 20-24) with no failure and
    /// every solution verified, like the cold start.
    pub warm_start: bool,
    /// Weight w of the previous solution in the warm start (the rest is the cold start).
    /// Default 0.97 (0.9-0.98 all work; 0.999 sometimes stalls).
    pub warm_weight: f64,
    /// Refine the combined direction once against the full Newton system when its residuals
    /// are not negligible (two more 17 x 17 products per block in those iterations, in
    /// practice the last few; keeps the dual residual falling on ill-conditioned instances and
    /// the infeasibility certificates sharp). Default true.
    pub refine: bool,
    /// Print one line per iteration to stderr (diagnostics only; allocates). Default false.
    pub trace: bool,
    /// Measure the wall time of each phase into [`IpmInfo::phase_times`](super::IpmInfo)
    /// (for benchmarks: about ten clock reads per iteration, well under 1% of a solve;
    /// allocation-free; the results are the same). Default false.
    pub phase_times: bool,
}

impl Default for IpmSettings {
    fn default() -> Self {
        IpmSettings {
            max_iterations: 100,
            tol_feas: 1e-9,
            tol_gap_abs: 1e-8,
            tol_gap_rel: 1e-8,
            tol_compl: 1e-6,
            tol_infeas: 1e-8,
            reduced_tol: 1e-5,
            max_step_fraction: 0.99,
            start_dual_scale: 10.0,
            warm_start: true,
            warm_weight: 0.97,
            refine: true,
            trace: false,
            phase_times: false,
        }
    }
}
