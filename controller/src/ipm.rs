//! A structure-exploiting primal-dual interior-point solver for the LMI family of
//! [`crate::lmi`] (issue 6).
//!
//! # Problem
//! The LMI problem is `min c'x  s.t.  F_b(x) = F_b0 + sum_i x_i F_bi  PSD` for every block b
//! (26 variables; blocks of size 6, 7 and one of size 17 per vertex). In SDPA terms this is
//! the "dual" form; its conic dual is `max -<F0, Z>  s.t.  <F_i, Z> = c_i,  Z PSD`.
//!
//! # Algorithm
//! - **Homogeneous self-dual embedding** (as in SeDuMi, MOSEK, ECOS, clarabel) with variables
//!   (x, S, Z, tau, kappa):
//!   `<F_i, Z> = c_i tau`, `S = sum_i x_i F_i + F0 tau`, `kappa = -c'x - <F0, Z>`, S, Z PSD,
//!   tau, kappa >= 0. Started infeasibly from x = 0, S = I, Z = 10 I, tau = 1,
//!   kappa = sqrt(10) (or warm, below). At optimality tau > 0 and (x, S, Z)/tau solves the
//!   pair; if tau -> 0 with kappa > 0 the iterate is an infeasibility certificate. No phase 1
//!   and no big-M.
//!   The primal residual `S - F(x) - F0 tau` is `theta * R0` for the residual `R0` of the
//!   starting point: every step scales it by `(1 - alpha eta)` exactly, so it is carried as
//!   the scalar `theta`, and each new S is formed as `F(x) + F0 tau + theta R0` (not as
//!   `S + alpha dS`, whose rounding drift from early, larger iterates would dominate once tau
//!   is small). For the vertex blocks `R0` is a multiple of the identity.
//! - **HKM direction** (Helmberg-Rendl-Vanderbei-Wolkowicz / Kojima-Shindoh-Hara /
//!   Monteiro): complementarity `ZS = mu I` linearised and symmetrised,
//!   `dZ = R - sym(Z dS S^-1)`. Its Schur complement is `H_ij = sum_b tr(F_bi Z_b F_bj S_b^-1)`
//!   (26 x 26, symmetric positive definite). HKM needs only Cholesky factors and inverses of
//!   S, no eigen-decomposition or SVD per iteration (which NT scaling would).
//! - **Schur complement in closed form**: every coefficient matrix is a short sum of
//!   symmetric rank-2 terms `w (u v' + v u')` over a few vectors per block (for a vertex
//!   block: the 17 unit vectors and the columns of K = [0; A; Q1^1/2; 0], J = [0; B; 0; R^1/2]),
//!   so `tr(F_i Z F_j S^-1)` only involves the Gram matrices `V' Z V`, `V' S^-1 V`. The solver
//!   uses closed forms derived from that (the generic rank-2 version is the tests' reference):
//!   for a vertex block, with `F_Q(A) = E0 A E0' + E1 A E1' + K A E0' + E0 A K'`,
//!   `tr(F_Q(A) Z F_Q(B) S^-1) = sum_{b,c} tr(A X_bc B Y_bc)` over 9 pairs of 5 x 5 Gram
//!   blocks (one rank-9 update of a 25 x 25 table), the Q-Y terms from two rank-3 tables and
//!   the Y and gamma terms directly; the small blocks are `tr(A Z_QQ B S^-1_QQ)` plus, in
//!   block 1, the same Y terms. The forward map and its adjoint for a vertex block are
//!   `[K | J] [Q; Y]` and `[K | J]' X[5.., ..5]` plus diagonal blocks.
//! - **Mehrotra predictor-corrector**: affine direction, sigma = (mu_aff / mu)^3, combined
//!   direction with the second-order correction `dZ_aff dS_aff S^-1`; one common step length
//!   for all variables (required by the embedding), 0.99 of the distance to the boundary.
//!   The tau-row of the embedding is eliminated by solving the Schur system for two
//!   right-hand sides with one Cholesky factorisation, cancellation-free: every term with
//!   `w2 = H^-1 F*(W(F0))` goes through the dense `R0 = F0 - F(w2)` (the forward map cancels
//!   far less than the sum of `w2_i <F_i, .>`), and `h0 - g'w2 = sum_b ||U_Z R0 U_S^-1||_F^2`.
//!   Six 17 x 17 products per vertex block and iteration (`Z S^-1` for W(R0); `dS S^-1`,
//!   shared by the HKM term and the corrector, and Z times it, for each direction; the
//!   corrector). The combined direction is refined once against the full Newton system when
//!   its residuals exceed 1e-6 of the reduction the step aims for (in practice in the last few
//!   iterations; two more products).
//! - **Step length**: the exact bound of the matrix (S or Z of one block) that limited the
//!   last step, from the smallest eigenvalue of `L^-1 dS L^-T` (L the Cholesky factor of S,
//!   likewise for Z): Householder tridiagonalisation and Sturm multisection to 1e-3 relative
//!   (1e-2 for the affine step), always from below. Then every block is factored at 0.99 of
//!   it: these factorisations screen the other matrices (one that fails gets its exact bound
//!   and the step is repeated) and are the next iteration's factors. The affine step, which
//!   only sets sigma, uses the limiting matrix alone.
//!
//! # Stopping rules (defaults in [`IpmSettings`])
//! With x̄ = x / tau, S̄ = S / tau, Z̄ = Z / tau, p = c'x̄, d = -<F0, Z̄>:
//! (the same normalisations as clarabel, so the two are comparable):
//! - primal residual `||S̄ - F(x̄)||_F / max(1, ||F0||_F + ||x̄|| + ||S̄||_F) <= tol_feas` (1e-9);
//! - dual residual `||F*(Z̄) - c|| / max(1, ||c|| + ||x̄|| + ||Z̄||_F) <= tol_feas` (1e-9);
//! - gap `|p - d| <= 1e-8` or `|p - d| / max(1, min(|p|, |d|)) <= 1e-8`, and kappa / tau <= 1;
//! - complementarity `<S̄, Z̄> / max(1, min(|p|, |d|)) <= tol_compl` (1e-6): it differs from
//!   the objective gap by residual terms weighted by the iterate, which the relative residual
//!   tests let grow with ||x̄|| and which would otherwise hide gamma errors of ~1e-6
//!
//! give `Solved`.
//! - LMI infeasible (`RawStatus::PrimalInfeasible`): kappa / tau > 1e9 and the iterate Z
//!   (positive definite) has `<F0, Z> < -tol_infeas` and
//!   `||F*(Z)|| / max(1, ||Z||_F) <= tol_infeas * (-<F0, Z>)` (1e-8). For any x,
//!   `<F(x), Z> <= <F0, Z> + ||x|| ||F*(Z)||`, so no x with `||x|| < -<F0, Z> / ||F*(Z)||`
//!   satisfies the LMI. Note the printed polytope is only *weakly* infeasible (a vertex with
//!   B = 0 and a unit eigenvalue: no exact Farkas certificate exists, only approximate ones
//!   whose norm grows), so there the certificate is approximate by nature.
//! - unbounded (`RawStatus::DualInfeasible`): kappa / tau > 1e9, `c'x < -tol_infeas` and
//!   `||S - F_lin(x)||_F / max(1, ||x|| + ||S||) <= tol_infeas * (-c'x)`.
//! - stall (step below 1e-4 twice), Schur/iterate factorisation failure or the iteration cap:
//!   the same tests with reduced tolerances (feasibility 1e-4, gap 5e-5, infeasibility 5e-5
//!   with kappa / tau > 1e7; clarabel's reduced values) give `AlmostSolved` /
//!   `PrimalInfeasible`; otherwise `NumericalError` / `MaxIterations`.
//! - `MaxIterations`, `MaxTime` (checked every iteration), `NumericalError` (Cholesky
//!   failure, NaN or infinity anywhere).
//! - best iterate: the best iterate within 10 times the full tolerances (AlmostSolved by
//!   the reduced ones) is kept; after 3 iterations without improvement, or on any of the
//!   failures above, it is returned as `AlmostSolved` (near the end the direction, dtau above
//!   all, can lose accuracy and the iterates get worse for many iterations).
//!
//! # Warm start (default on)
//! From the previous solution mixed with the cold start (Skajaa, Andersen and Ye 2013):
//! `x = w x̄`, `Z = w Z̄ + (1 - w) I`, `S = F(x) + F0 + shift I` for the new data with the
//! smallest `shift >= 1 - w` (doubling) making S positive definite, w = 0.97. A warm run that
//! does not end (almost) solved or out of time is repeated cold in the same call. On the
//! closed-loop states of the paper scenario it takes about 30% fewer iterations than cold.
//!
//! # Storage and kernels
//! All buffers are fixed-size arrays inside boxed per-block workspaces created at set-up for
//! the vertex count; `solve` allocates only when the vertex count changes (re-set-up). The
//! dense kernels are generic over the block dimension (6, 7, 17: fixed trip counts) and
//! written as full-width row updates of fixed-size rows (triangles zero-padded, no
//! floating-point reductions in inner loops) so that they vectorise; a block's trial S and Z
//! are factored in lockstep so that the Cholesky latency chains overlap. On x86-64 the
//! iteration is compiled a second time with AVX2 enabled and chosen at run time (AVX-512 was
//! slower on the Zen 4 test machine).

use std::time::{Duration, Instant};

use crate::lmi::{BlockLmi, ConstEntry, Entry, ProblemData, GAMMA, M, N, N_VARS, VERTEX_BLOCK_DIM};
use crate::solver::{LmiSolver, RawSolve, RawStatus};

/// Storage stride and largest block dimension.
const D: usize = VERTEX_BLOCK_DIM;
const DD: usize = D * D;
/// Dimensions of the two small blocks.
const D0: usize = 1 + N;
const D1: usize = M + N;
/// Most structure vectors in one block (vertex: 17 unit vectors, K (5) and J (2)).
const MAXV: usize = D + N + M;
const NV: usize = N_VARS;

type Mat = [f64; DD];

/// Iterations without improvement of the best AlmostSolved iterate before it is returned.
const STALL_ITERATIONS: u32 = 3;
/// The refinement of the combined direction is skipped when its Newton residuals are below
/// this fraction of the residual reduction eta * |r| the step aims for.
const REFINE_SKIP: f64 = 1e-6;
/// Largest max(pres / tol_feas, dres / tol_feas, gap / tol_gap) of a kept best iterate.
const BEST_SCORE_MAX: f64 = 10.0;

/// Calls a kernel generic over the block dimension with the block's dimension.
macro_rules! by_dim {
    ($d:expr, $f:ident ( $($arg:expr),* $(,)? )) => {
        match $d {
            D => $f::<D>($($arg),*),
            D1 => $f::<D1>($($arg),*),
            D0 => $f::<D0>($($arg),*),
            _ => unreachable!("block dimension"),
        }
    };
}

/// Tunable parameters of [`IpmSolver`].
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
    /// Start from the previous solution (see [`IpmSolver::set_warm_start`]). Default true:
    /// on the closed-loop states of the paper scenario (three plant cases, four
    /// formulations/vertex sets) it takes about 30% fewer iterations (p99 15-17 against
    /// 20-24) with no failure and every solution verified, like the cold start.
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
        }
    }
}

/// Diagnostics of the last solve (for tests and benchmarks).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct IpmInfo {
    pub iterations: u32,
    pub primal_objective: f64,
    pub dual_objective: f64,
    pub primal_residual: f64,
    pub dual_residual: f64,
    pub tau: f64,
    pub kappa: f64,
    /// ||F*(Z)|| / (-<F0, Z>) at the last iterate (infinity when <F0, Z> >= 0).
    pub infeasibility_ratio: f64,
}

/// One symmetric rank-2 term w (u v' + v u') of a coefficient matrix, u, v block vectors
/// (the generic structure; the solver uses the closed forms derived from it, the tests check
/// them against it).
#[derive(Debug, Clone, Copy)]
#[cfg_attr(not(test), allow(dead_code))]
struct Pair {
    u: u8,
    v: u8,
    w: f64,
}

/// Per-block structure and workspace.
#[derive(Clone)]
struct Block {
    dim: usize,
    /// A vertex block (structure vectors as in [`vix`], no constant term).
    vertex: bool,
    /// Ranges of this block's coefficient and constant entries in the BlockLmi lists.
    e_lo: usize,
    e_hi: usize,
    c_lo: usize,
    c_hi: usize,
    /// Structure vectors (dense, length dim) and their non-zero rows.
    nvec: usize,
    vecs: [[f64; D]; MAXV],
    vnz: [[u8; D]; MAXV],
    vnnz: [u8; MAXV],
    /// Rank-2 terms of F_i: pairs[prange[i].0 .. prange[i].1].
    pairs: [Pair; 4 * NV],
    prange: [(u16, u16); NV],
    /// Variables with at least one term in this block.
    vars: [u8; NV],
    nvars: usize,
    /// Dense constant F0.
    f0: Mat,
    has_f0: bool,
    /// Vertex blocks: [K | J] below the first five rows.
    kj: Kj,
    /// Primal residual of the starting point (the residual is theta * rz0), a multiple
    /// `rz0_iso` of the identity when that is finite, and ||rz0||_F^2.
    rz0: Mat,
    rz0_iso: f64,
    rz0_n2: f64,
    // Iterates, upper Cholesky factors (S = us' us), S^-1 and its factors.
    s: Mat,
    z: Mat,
    s_best: Mat,
    z_best: Mat,
    us: Mat,
    uz: Mat,
    /// Factors of the trial point of the step (become us, uz when it is accepted).
    us_t: Mat,
    uz_t: Mat,
    /// U_Z^-1 and its transpose, valid for this iteration when zinv_valid.
    uzinv: Mat,
    lzinv: Mat,
    zinv_valid: bool,
    usinv: Mat,
    lsinv: Mat,
    sinv: Mat,
    // Per-iteration matrices.
    wrz: Mat,
    wf0: Mat,
    r0: Mat,
    dsa: Mat,
    dza: Mat,
    ta: Mat,
    ds: Mat,
    dz: Mat,
    rzc: Mat,
    t1: Mat,
    t2: Mat,
    t3: Mat,
    zv: [[f64; D]; MAXV],
    sv: [[f64; D]; MAXV],
    gz: [[f64; MAXV]; MAXV],
    gs: [[f64; MAXV]; MAXV],
}

/// What `forward` needs of a block.
#[derive(Debug, Clone, Copy)]
struct Geo {
    dim: usize,
    e_lo: usize,
    e_hi: usize,
    has_f0: bool,
    vertex: bool,
}

/// Rows 5..17 of a vertex block's injections [K | J] (K = [0; A; Q1^1/2; 0],
/// J = [0; B; 0; R^1/2]): the lower-left 12 x 5 block of F(x) is [K | J] [Q; Y].
type Kj = [[f64; N + M]; 2 * N + M];

impl Block {
    fn geo(&self) -> Geo {
        Geo { dim: self.dim, e_lo: self.e_lo, e_hi: self.e_hi, has_f0: self.has_f0, vertex: self.vertex }
    }

    fn new(dim: usize, vertex: bool) -> Box<Block> {
        Box::new(Block {
            dim,
            vertex,
            e_lo: 0,
            e_hi: 0,
            c_lo: 0,
            c_hi: 0,
            nvec: 0,
            vecs: [[0.0; D]; MAXV],
            vnz: [[0; D]; MAXV],
            vnnz: [0; MAXV],
            pairs: [Pair { u: 0, v: 0, w: 0.0 }; 4 * NV],
            prange: [(0, 0); NV],
            vars: [0; NV],
            nvars: 0,
            f0: [0.0; DD],
            has_f0: false,
            kj: [[0.0; N + M]; 2 * N + M],
            rz0: [0.0; DD],
            rz0_iso: f64::NAN,
            rz0_n2: 0.0,
            s: [0.0; DD],
            z: [0.0; DD],
            s_best: [0.0; DD],
            z_best: [0.0; DD],
            us: [0.0; DD],
            uz: [0.0; DD],
            us_t: [0.0; DD],
            uz_t: [0.0; DD],
            uzinv: [0.0; DD],
            lzinv: [0.0; DD],
            zinv_valid: false,
            usinv: [0.0; DD],
            lsinv: [0.0; DD],
            sinv: [0.0; DD],
            wrz: [0.0; DD],
            wf0: [0.0; DD],
            r0: [0.0; DD],
            dsa: [0.0; DD],
            dza: [0.0; DD],
            ta: [0.0; DD],
            ds: [0.0; DD],
            dz: [0.0; DD],
            rzc: [0.0; DD],
            t1: [0.0; DD],
            t2: [0.0; DD],
            t3: [0.0; DD],
            zv: [[0.0; D]; MAXV],
            sv: [[0.0; D]; MAXV],
            gz: [[0.0; MAXV]; MAXV],
            gs: [[0.0; MAXV]; MAXV],
        })
    }

    fn set_vec(&mut self, k: usize, v: &[f64; D]) {
        self.vecs[k] = *v;
        let mut n = 0;
        for r in 0..self.dim {
            if v[r] != 0.0 {
                self.vnz[k][n] = r as u8;
                n += 1;
            }
        }
        self.vnnz[k] = n as u8;
    }

    /// Largest step in [0, cap] keeping S + a dS (or Z + a dZ) positive definite: one
    /// Cholesky factorisation at cap settles the common case that the matrix does not limit
    /// the step, else `exact_step`.
    #[inline(always)]
    fn max_step(&mut self, z_side: bool, affine: bool, cap: f64, rtol: f64) -> f64 {
        if !(cap > 0.0) {
            return cap.max(0.0);
        }
        let m = if z_side { &self.z } else { &self.s };
        let dm = match (z_side, affine) {
            (false, true) => &self.dsa,
            (true, true) => &self.dza,
            (false, false) => &self.ds,
            (true, false) => &self.dz,
        };
        if by_dim!(self.dim, chol_axpy(m, dm, cap, &mut self.t1)) {
            return cap;
        }
        self.exact_step(z_side, affine, cap, rtol)
    }

    /// The bound of `max_step` from the eigenvalues of L^-1 dM L^-T (the inverse factors of
    /// S are the iteration's, those of Z are formed once per iteration on demand).
    #[inline(always)]
    fn exact_step(&mut self, z_side: bool, affine: bool, cap: f64, rtol: f64) -> f64 {
        if z_side && !self.zinv_valid {
            by_dim!(self.dim, upper_inverse(&self.uz, &mut self.uzinv));
            by_dim!(self.dim, transpose(&self.uzinv, &mut self.lzinv));
            self.zinv_valid = true;
        }
        let (ui, li) = if z_side { (&self.uzinv, &self.lzinv) } else { (&self.usinv, &self.lsinv) };
        let dm = match (z_side, affine) {
            (false, true) => &self.dsa,
            (true, true) => &self.dza,
            (false, false) => &self.ds,
            (true, false) => &self.dz,
        };
        by_dim!(self.dim, exact_bound(li, dm, ui, cap, rtol, &mut self.t2, &mut self.t3))
    }
}

/// Structure-vector indices of the blocks (see `build_structure`).
mod vix {
    use super::{D, N};
    // Blocks 0 and 1: P (the Q rows) at 0..N, J (block 1 only) at N..N+M.
    pub const P: usize = 0;
    pub const J1: usize = N;
    // Vertex blocks: the unit vectors e_0..e_16 at 0..D (E0 = e_0..e_4, E1 = e_5..e_9, the
    // gamma diagonal DG = e_10..e_16), then K and J.
    pub const E0: usize = 0;
    pub const E1: usize = N;
    pub const DG: usize = 2 * N;
    pub const K: usize = D;
    pub const J: usize = D + N;
}

/// The structure-exploiting interior-point solver (see the module documentation).
pub struct IpmSolver {
    settings: IpmSettings,
    lmi: Option<BlockLmi>,
    blocks: Vec<Box<Block>>,
    /// Total dimension sum_b dim_b (the barrier parameter's degree, plus 1 for tau).
    degree: usize,
    c: [f64; NV],
    norm_f0: f64,
    x: [f64; NV],
    tau: f64,
    kappa: f64,
    /// Scale of the primal residual: S - F(x) - F0 tau = theta rz0.
    theta: f64,
    /// Schur complement (full symmetric), its upper Cholesky factor and that factor's
    /// transpose.
    h: [f64; NV * NV],
    uh: [f64; NV * NV],
    lh: [f64; NV * NV],
    /// 2 * block + (0 for S, 1 for Z) of the matrix that limited the last step.
    bind: usize,
    /// Best iterate meeting the reduced tolerances in this run (see `give_up`); the blocks
    /// hold its S and Z.
    best_valid: bool,
    best_score: f64,
    best_x: [f64; NV],
    best_tkt: (f64, f64, f64),
    best_info: IpmInfo,
    info: IpmInfo,
    /// Previous solution for warm starts: x̄ and the blocks' S̄, Z̄.
    warm_valid: bool,
    warm_x: [f64; NV],
    warm_s: Vec<Mat>,
    warm_z: Vec<Mat>,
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

    /// Allocates the workspaces for `data`'s vertex count.
    fn setup(&mut self, data: &ProblemData) {
        let lmi = BlockLmi::new(data);
        let nb = lmi.block_dims.len();
        self.blocks = (0..nb).map(|b| Block::new(lmi.block_dims[b], b >= 2)).collect();
        // Entry ranges: `emit` writes the blocks in order.
        for b in 0..nb {
            let blk = &mut self.blocks[b];
            blk.e_lo = lmi.entries.iter().position(|e| e.block as usize == b).unwrap_or(0);
            blk.e_hi = lmi.entries.iter().rposition(|e| e.block as usize == b).map_or(0, |p| p + 1);
            blk.c_lo = lmi.const_entries.iter().position(|e| e.block as usize == b).unwrap_or(0);
            blk.c_hi = lmi.const_entries.iter().rposition(|e| e.block as usize == b).map_or(blk.c_lo, |p| p + 1);
            debug_assert!(lmi.entries[blk.e_lo..blk.e_hi].iter().all(|e| e.block as usize == b));
            debug_assert!(!blk.vertex || (blk.dim == D && blk.c_hi == blk.c_lo));
        }
        self.degree = lmi.block_dims.iter().sum();
        self.c = lmi.c;
        self.lmi = Some(lmi);
        self.warm_valid = false;
        self.warm_s = vec![[0.0; DD]; nb];
        self.warm_z = vec![[0.0; DD]; nb];
        self.build_structure(data);
    }

    /// (Re)computes data-dependent structure: F0 dense, structure vectors and rank-2 terms.
    fn build_structure(&mut self, data: &ProblemData) {
        let lmi = self.lmi.as_ref().expect("set up");
        let mut nf0 = 0.0;
        for (b, blk) in self.blocks.iter_mut().enumerate() {
            blk.f0 = [0.0; DD];
            blk.has_f0 = blk.c_hi > blk.c_lo;
            for k in blk.c_lo..blk.c_hi {
                let e: ConstEntry = lmi.const_entries[k];
                let v = lmi.const_values[k];
                let (r, c) = (e.row as usize, e.col as usize);
                blk.f0[r * D + c] += v;
                if r != c {
                    blk.f0[c * D + r] += v;
                }
            }
            nf0 += by_dim!(blk.dim, mdot(&blk.f0, &blk.f0));
            let unit = |k: usize| {
                let mut v = [0.0; D];
                v[k] = 1.0;
                v
            };
            let mut np = 0usize;
            let mut pairs = [Pair { u: 0, v: 0, w: 0.0 }; 4 * NV];
            let mut prange = [(0u16, 0u16); NV];
            let mut push = |var: usize, list: &[(usize, usize, f64)], np: &mut usize| {
                prange[var].0 = *np as u16;
                for &(u, v, w) in list {
                    pairs[*np] = Pair { u: u as u8, v: v as u8, w };
                    *np += 1;
                }
                prange[var].1 = *np as u16;
            };
            if b < 2 {
                let off = if b == 0 { 1 } else { M };
                blk.nvec = if b == 0 { N } else { N + M };
                for a in 0..N {
                    let v = unit(off + a);
                    blk.set_vec(vix::P + a, &v);
                }
                if b == 1 {
                    for r in 0..M {
                        let v = unit(r);
                        blk.set_vec(vix::J1 + r, &v);
                    }
                }
                for j in 0..N {
                    for i in 0..=j {
                        let var = crate::lmi::q_index(i, j);
                        if i == j {
                            push(var, &[(vix::P + i, vix::P + i, 0.5)], &mut np);
                        } else {
                            push(var, &[(vix::P + i, vix::P + j, 1.0)], &mut np);
                        }
                    }
                }
                if b == 1 {
                    for c in 0..N {
                        for r in 0..M {
                            push(crate::lmi::y_index(r, c), &[(vix::J1 + r, vix::P + c, 1.0)], &mut np);
                        }
                    }
                }
            } else {
                let vx = &data.vertices[b - 2];
                blk.nvec = MAXV;
                for k in 0..D {
                    let v = unit(k);
                    blk.set_vec(k, &v);
                }
                for a in 0..N {
                    // K = E1 A + E2 Q1^1/2, column a.
                    let mut k = [0.0; D];
                    for r in 0..N {
                        k[N + r] = vx.a[(r, a)];
                        k[2 * N + r] = data.q1_sqrt[(r, a)];
                    }
                    blk.set_vec(vix::K + a, &k);
                }
                for rr in 0..M {
                    // J = E1 B + E3 R^1/2, column rr.
                    let mut j = [0.0; D];
                    for r in 0..N {
                        j[N + r] = vx.b[(r, rr)];
                    }
                    for r in 0..M {
                        j[3 * N + r] = data.r_sqrt[(r, rr)];
                    }
                    blk.set_vec(vix::J + rr, &j);
                }
                for r in 0..(2 * N + M) {
                    for a in 0..N {
                        blk.kj[r][a] = blk.vecs[vix::K + a][N + r];
                    }
                    for rr in 0..M {
                        blk.kj[r][N + rr] = blk.vecs[vix::J + rr][N + r];
                    }
                }
                // Q-terms: E0 Q E0' + E1 Q E1' + K Q E0' + E0 Q K'.
                for j in 0..N {
                    for i in 0..=j {
                        let var = crate::lmi::q_index(i, j);
                        if i == j {
                            push(
                                var,
                                &[(vix::E0 + i, vix::E0 + i, 0.5), (vix::E1 + i, vix::E1 + i, 0.5), (vix::K + i, vix::E0 + i, 1.0)],
                                &mut np,
                            );
                        } else {
                            push(
                                var,
                                &[
                                    (vix::E0 + i, vix::E0 + j, 1.0),
                                    (vix::E1 + i, vix::E1 + j, 1.0),
                                    (vix::K + i, vix::E0 + j, 1.0),
                                    (vix::K + j, vix::E0 + i, 1.0),
                                ],
                                &mut np,
                            );
                        }
                    }
                }
                // Y-terms: J Y E0' + E0 Y' J'.
                for c in 0..N {
                    for r in 0..M {
                        push(crate::lmi::y_index(r, c), &[(vix::J + r, vix::E0 + c, 1.0)], &mut np);
                    }
                }
                let mut g = [(0usize, 0usize, 0.0f64); N + M];
                for (m, gm) in g.iter_mut().enumerate() {
                    *gm = (vix::DG + m, vix::DG + m, 0.5);
                }
                push(GAMMA, &g, &mut np);
            }
            blk.pairs = pairs;
            blk.prange = prange;
            blk.nvars = 0;
            for var in 0..NV {
                if prange[var].1 > prange[var].0 {
                    blk.vars[blk.nvars] = var as u8;
                    blk.nvars += 1;
                }
            }
        }
        self.norm_f0 = nf0.sqrt();
    }

    /// out = sum_i x_i F_bi + f0_scale F_b0 (dense, full symmetric).
    #[inline(always)]
    fn forward(lmi: &BlockLmi, g: Geo, f0: &Mat, kj: &Kj, x: &[f64; NV], f0_scale: f64, out: &mut Mat) {
        if g.vertex {
            Self::forward_vertex(kj, x, out);
        } else {
            Self::forward_entries(lmi, g, f0, x, f0_scale, out);
        }
    }

    /// F(x) of a vertex block in closed form: [[Q, L'], [L, diag(Q, gamma I)]] with
    /// L = [K | J] [Q; Y] (12 x 5).
    #[inline(always)]
    fn forward_vertex(kj: &Kj, x: &[f64; NV], out: &mut Mat) {
        use crate::lmi::{q_index, y_index};
        // w = [Q; Y] (7 x 5); lt = L' (5 x 12) with L = [K | J] w, by rows:
        // lt[c][:] = sum_k w[k][c] kj[:][k].
        let mut w = [[0.0; N]; N + M];
        for i in 0..N {
            for j in 0..N {
                w[i][j] = x[q_index(i, j)];
            }
        }
        for r in 0..M {
            for c in 0..N {
                w[N + r][c] = x[y_index(r, c)];
            }
        }
        let mut kjt = [[0.0; 2 * N + M]; N + M];
        for r in 0..(2 * N + M) {
            for k in 0..(N + M) {
                kjt[k][r] = kj[r][k];
            }
        }
        let mut lt = [[0.0; 2 * N + M]; N];
        for k in 0..(N + M) {
            for c in 0..N {
                let f = w[k][c];
                for r in 0..(2 * N + M) {
                    lt[c][r] += f * kjt[k][r];
                }
            }
        }
        for c in 0..N {
            let o = row_mut(out, c);
            o[..N].copy_from_slice(&w[c]);
            o[N..].copy_from_slice(&lt[c]);
        }
        let g = x[GAMMA];
        for r in 0..(2 * N + M) {
            let mut o = [0.0; D];
            for c in 0..N {
                o[c] = lt[c][r];
            }
            if r < N {
                o[N..2 * N].copy_from_slice(&w[r]);
            } else {
                o[N + r] = g;
            }
            *row_mut(out, N + r) = o;
        }
    }

    /// out = sum_i x_i F_bi + f0_scale F_b0 from the entry lists.
    #[inline(always)]
    fn forward_entries(lmi: &BlockLmi, g: Geo, f0: &Mat, x: &[f64; NV], f0_scale: f64, out: &mut Mat) {
        let d = g.dim;
        if g.has_f0 && f0_scale != 0.0 {
            for r in 0..d {
                for c in 0..d {
                    out[r * D + c] = f0_scale * f0[r * D + c];
                }
            }
        } else {
            for r in 0..d {
                for c in 0..d {
                    out[r * D + c] = 0.0;
                }
            }
        }
        for k in g.e_lo..g.e_hi {
            let e: Entry = lmi.entries[k];
            let a = lmi.values[k] * x[e.var as usize];
            let (r, c) = (e.row as usize, e.col as usize);
            out[r * D + c] += a;
            if r != c {
                out[c * D + r] += a;
            }
        }
    }

    /// out -= scale * rz0 (rz0 = iso I when iso is finite).
    #[inline(always)]
    fn sub_rz0(d: usize, iso: f64, rz0: &Mat, scale: f64, out: &mut Mat) {
        if iso.is_finite() {
            let v = scale * iso;
            for r in 0..d {
                out[r * D + r] -= v;
            }
        } else {
            for r in 0..d {
                for c in 0..d {
                    out[r * D + c] -= scale * rz0[r * D + c];
                }
            }
        }
    }

    /// out += F_b*(X): out_i += <F_bi, X> (X symmetric).
    #[inline(always)]
    fn adjoint_add(lmi: &BlockLmi, blk: &Block, xm: &Mat, out: &mut [f64; NV]) {
        if blk.vertex {
            Self::adjoint_vertex(&blk.kj, xm, out);
        } else {
            Self::adjoint_entries(lmi, blk, xm, out);
        }
    }

    /// The adjoint of a vertex block in closed form: with G = [K | J]' X[5.., 0..5],
    /// <F_Qij, X> = 2 s_ij (X00 + X11 + G_Q + G_Q')_ij, <F_Yrc, X> = 2 G_Y[r][c],
    /// <F_gamma, X> = tr X[10.., 10..].
    #[inline(always)]
    fn adjoint_vertex(kj: &Kj, xm: &Mat, out: &mut [f64; NV]) {
        use crate::lmi::{q_index, y_index};
        let mut g = [[0.0; N]; N + M];
        for r in 0..(2 * N + M) {
            let xr = &xm[(N + r) * D..(N + r) * D + N];
            for k in 0..(N + M) {
                let f = kj[r][k];
                for c in 0..N {
                    g[k][c] += f * xr[c];
                }
            }
        }
        for j in 0..N {
            for i in 0..=j {
                let v = xm[i * D + j] + xm[(N + i) * D + N + j] + g[i][j] + g[j][i];
                out[q_index(i, j)] += if i == j { v } else { 2.0 * v };
            }
        }
        for r in 0..M {
            for c in 0..N {
                out[y_index(r, c)] += 2.0 * g[N + r][c];
            }
        }
        let mut t = 0.0;
        for m in 0..(N + M) {
            t += xm[(2 * N + m) * D + 2 * N + m];
        }
        out[GAMMA] += t;
    }

    /// out += F_b*(X) from the entry lists.
    #[inline(always)]
    fn adjoint_entries(lmi: &BlockLmi, blk: &Block, xm: &Mat, out: &mut [f64; NV]) {
        for k in blk.e_lo..blk.e_hi {
            let e: Entry = lmi.entries[k];
            let (r, c) = (e.row as usize, e.col as usize);
            let m = if r == c { 1.0 } else { 2.0 };
            out[e.var as usize] += m * lmi.values[k] * xm[r * D + c];
        }
    }

    /// <F_b0, X>.
    #[inline(always)]
    fn f0_dot(blk: &Block, xm: &Mat) -> f64 {
        if !blk.has_f0 {
            return 0.0;
        }
        by_dim!(blk.dim, mdot(&blk.f0, xm))
    }

    /// Adds block b's Schur complement contribution H_ij += tr(F_i Z F_j S^-1) (full
    /// symmetric), from the Gram matrices gz = V'ZV and gs = V'S^-1 V (any block structure;
    /// the reference for the closed forms `schur_small` and `schur_vertex`).
    #[cfg(test)]
    fn schur_block(blk: &mut Block, h: &mut [f64; NV * NV]) {
        let d = blk.dim;
        let nvec = blk.nvec;
        for p in 0..nvec {
            let nnz = blk.vnnz[p] as usize;
            let mut zv = [0.0; D];
            let mut sv = [0.0; D];
            for t in 0..nnz {
                let k = blk.vnz[p][t] as usize;
                let w = blk.vecs[p][k];
                for r in 0..d {
                    zv[r] += blk.z[k * D + r] * w;
                    sv[r] += blk.sinv[k * D + r] * w;
                }
            }
            blk.zv[p] = zv;
            blk.sv[p] = sv;
        }
        for p in 0..nvec {
            for q in p..nvec {
                let (mut a, mut b) = (0.0, 0.0);
                let nnz = blk.vnnz[p] as usize;
                for t in 0..nnz {
                    let k = blk.vnz[p][t] as usize;
                    let w = blk.vecs[p][k];
                    a += w * blk.zv[q][k];
                    b += w * blk.sv[q][k];
                }
                blk.gz[p][q] = a;
                blk.gz[q][p] = a;
                blk.gs[p][q] = b;
                blk.gs[q][p] = b;
            }
        }
        let gz = &blk.gz;
        let gs = &blk.gs;
        for ii in 0..blk.nvars {
            let i = blk.vars[ii] as usize;
            let (ilo, ihi) = blk.prange[i];
            for jj in ii..blk.nvars {
                let j = blk.vars[jj] as usize;
                let (jlo, jhi) = blk.prange[j];
                let mut acc = 0.0;
                for k in ilo..ihi {
                    let pk = blk.pairs[k as usize];
                    let (x, y) = (pk.u as usize, pk.v as usize);
                    let mut inner = 0.0;
                    for l in jlo..jhi {
                        let pl = blk.pairs[l as usize];
                        let (u, v) = (pl.u as usize, pl.v as usize);
                        inner += pl.w
                            * (gz[y][u] * gs[v][x] + gz[y][v] * gs[u][x] + gz[x][u] * gs[v][y] + gz[x][v] * gs[u][y]);
                    }
                    acc += pk.w * inner;
                }
                h[i * NV + j] += acc;
                if i != j {
                    h[j * NV + i] += acc;
                }
            }
        }
    }

    /// Adds the Schur complement contribution of block 0 ([[1, e'], [e, Q]]) or block 1
    /// ([[u~^2 I, Y], [Y', Q]]) in closed form: with Q at rows/columns off.. (P) and, in block
    /// 1, Y's rows J1 = 0..M, tr(F_Q(A) Z F_Q(B) S^-1) = tr(A Z_PP B Si_PP), and the Y terms as
    /// for a vertex block with (J, E0) replaced by (J1, P).
    #[inline(always)]
    fn schur_small(blk: &Block, h: &mut [f64; NV * NV]) {
        use crate::lmi::{q_index, y_index};
        let with_y = blk.dim == D1;
        let off = if with_y { M } else { 1 };
        let z = |r: usize, c: usize| blk.z[r * D + c];
        let si = |r: usize, c: usize| blk.sinv[r * D + c];
        let sw = |i: usize, j: usize| if i == j { 0.5 } else { 1.0 };
        // Q-Q.
        for j in 0..N {
            for i in 0..=j {
                let vij = q_index(i, j);
                let sij = sw(i, j);
                let (pi, pj) = (off + i, off + j);
                for l in 0..N {
                    for k in 0..=l {
                        let vkl = q_index(k, l);
                        if vkl < vij {
                            continue;
                        }
                        let (pk, pl) = (off + k, off + l);
                        let v = sij
                            * sw(k, l)
                            * (z(pj, pk) * si(pl, pi) + z(pj, pl) * si(pk, pi) + z(pi, pk) * si(pl, pj) + z(pi, pl) * si(pk, pj));
                        h[vij * NV + vkl] += v;
                        if vkl != vij {
                            h[vkl * NV + vij] += v;
                        }
                    }
                }
            }
        }
        if !with_y {
            return;
        }
        // Q-Y: X1 = P'ZJ1, Y1 = P'S^-1P, X2 = P'ZP, Y2 = J1'S^-1P.
        for j in 0..N {
            for i in 0..=j {
                let vij = q_index(i, j);
                let sij = sw(i, j);
                let (pi, pj) = (off + i, off + j);
                for c in 0..N {
                    let pc = off + c;
                    for r in 0..M {
                        let v = z(pj, r) * si(pc, pi) + z(pi, r) * si(pc, pj) + z(pj, pc) * si(r, pi) + z(pi, pc) * si(r, pj);
                        let vy = y_index(r, c);
                        h[vij * NV + vy] += sij * v;
                        h[vy * NV + vij] += sij * v;
                    }
                }
            }
        }
        // Y-Y.
        for c in 0..N {
            for r in 0..M {
                let va = y_index(r, c);
                let pc = off + c;
                for c2 in 0..N {
                    for r2 in 0..M {
                        let vb = y_index(r2, c2);
                        if vb < va {
                            continue;
                        }
                        let pc2 = off + c2;
                        let v = z(pc, r2) * si(pc2, r) + z(pc, pc2) * si(r2, r) + z(r, r2) * si(pc2, pc) + z(r, pc2) * si(r2, pc);
                        h[va * NV + vb] += v;
                        if vb != va {
                            h[vb * NV + va] += v;
                        }
                    }
                }
            }
        }
    }

    /// The Gram matrices gz = V'ZV, gs = V'S^-1V of a vertex block (the first 17 structure
    /// vectors are the unit vectors, so only the K and J rows and columns are computed).
    #[inline(always)]
    fn gram_vertex(blk: &mut Block) {
        for p in D..MAXV {
            let mut zv = [0.0; D];
            let mut sv = [0.0; D];
            for t in 0..blk.vnnz[p] as usize {
                let k = blk.vnz[p][t] as usize;
                let w = blk.vecs[p][k];
                let zr: &[f64; D] = blk.z[k * D..k * D + D].try_into().expect("row");
                let sr: &[f64; D] = blk.sinv[k * D..k * D + D].try_into().expect("row");
                for c in 0..D {
                    zv[c] += w * zr[c];
                    sv[c] += w * sr[c];
                }
            }
            blk.zv[p] = zv;
            blk.sv[p] = sv;
        }
        for p in 0..D {
            for q in 0..D {
                blk.gz[p][q] = blk.z[p * D + q];
                blk.gs[p][q] = blk.sinv[p * D + q];
            }
        }
        for q in D..MAXV {
            for p in 0..D {
                blk.gz[p][q] = blk.zv[q][p];
                blk.gz[q][p] = blk.zv[q][p];
                blk.gs[p][q] = blk.sv[q][p];
                blk.gs[q][p] = blk.sv[q][p];
            }
            for p in D..=q {
                let (mut a, mut b) = (0.0, 0.0);
                for t in 0..blk.vnnz[p] as usize {
                    let k = blk.vnz[p][t] as usize;
                    let w = blk.vecs[p][k];
                    a += w * blk.zv[q][k];
                    b += w * blk.sv[q][k];
                }
                blk.gz[p][q] = a;
                blk.gz[q][p] = a;
                blk.gs[p][q] = b;
                blk.gs[q][p] = b;
            }
        }
    }

    /// Adds a vertex block's Schur complement contribution in closed form (see the module
    /// docs) to h (full symmetric).
    #[inline(always)]
    fn schur_vertex(blk: &mut Block, h: &mut [f64; NV * NV]) {
        use crate::lmi::{q_index, y_index};
        // Q-structure groups E0, E1, K and, for group b, the groups a with (a, b) among the
        // terms P_a Q P_b' of F_Q: hat(E0) = {E0, K}, hat(E1) = {E1}, hat(K) = {E0}.
        const BASE: [usize; 3] = [vix::E0, vix::E1, vix::K];
        let gz = &blk.gz;
        let gs = &blk.gs;
        // gsh[b][row][i] = sum_{a in hat(b)} gs[row][BASE[a] + i].
        let mut gsh = [[[0.0; N]; MAXV]; 3];
        for row in 0..MAXV {
            for i in 0..N {
                gsh[0][row][i] = gs[row][vix::E0 + i] + gs[row][vix::K + i];
                gsh[1][row][i] = gs[row][vix::E1 + i];
                gsh[2][row][i] = gs[row][vix::E0 + i];
            }
        }
        let hat = |c: usize, row: usize| -> [usize; 2] {
            match c {
                0 => [BASE[0] + row, BASE[2] + row],
                1 => [BASE[1] + row, usize::MAX],
                _ => [BASE[0] + row, usize::MAX],
            }
        };
        // T[(j,k)][(l,i)] = sum_{b,c} X_bc[j][k] Yhat_bc[l][i], X_bc = gz block (b, c),
        // Yhat_bc[l][i] = sum_{d in hat(c)} gsh[b][BASE[d] + l][i].
        let mut t = [[0.0; N * N]; N * N];
        for b in 0..3 {
            for c in 0..3 {
                let mut y = [0.0; N * N];
                for l in 0..N {
                    let [r0, r1] = hat(c, l);
                    for i in 0..N {
                        let mut s = gsh[b][r0][i];
                        if r1 != usize::MAX {
                            s += gsh[b][r1][i];
                        }
                        y[l * N + i] = s;
                    }
                }
                for j in 0..N {
                    for k in 0..N {
                        let xv = gz[BASE[b] + j][BASE[c] + k];
                        let row = &mut t[j * N + k];
                        for q in 0..N * N {
                            row[q] += xv * y[q];
                        }
                    }
                }
            }
        }
        let hb = h;
        let sw = |i: usize, j: usize| if i == j { 0.5 } else { 1.0 };
        // Q-Q.
        for j in 0..N {
            for i in 0..=j {
                let vij = q_index(i, j);
                let sij = sw(i, j);
                for l in 0..N {
                    for k in 0..=l {
                        let vkl = q_index(k, l);
                        if vkl < vij {
                            continue;
                        }
                        let v = sij
                            * sw(k, l)
                            * (t[j * N + k][l * N + i] + t[j * N + l][k * N + i] + t[i * N + k][l * N + j] + t[i * N + l][k * N + j]);
                        hb[vij * NV + vkl] += v;
                        if vkl != vij {
                            hb[vkl * NV + vij] += v;
                        }
                    }
                }
            }
        }
        // Q-Y: sum_b X1_b[j][r] Y1_b[c][i] + X2_b[j][c] Y2_b[r][i] (+ i <-> j) with
        // X1_b = P_b'ZJ, Y1_b = gsh[b][E0 + c], X2_b = P_b'ZE0, Y2_b = gsh[b][J + r], from the
        // tables U1[(j,r)][(c,i)] = sum_b X1_b[j][r] Y1_b[c][i] and
        // U2[(j,c)][(r,i)] = sum_b X2_b[j][c] Y2_b[r][i].
        let mut u1 = [[0.0; N * N]; N * M];
        let mut u2 = [[0.0; M * N]; N * N];
        for b in 0..3 {
            let mut y1 = [0.0; N * N];
            let mut y2 = [0.0; M * N];
            for i in 0..N {
                for c in 0..N {
                    y1[c * N + i] = gsh[b][vix::E0 + c][i];
                }
                for r in 0..M {
                    y2[r * N + i] = gsh[b][vix::J + r][i];
                }
            }
            for j in 0..N {
                let gzj = &gz[BASE[b] + j];
                for r in 0..M {
                    let xv = gzj[vix::J + r];
                    let row = &mut u1[j * M + r];
                    for q in 0..N * N {
                        row[q] += xv * y1[q];
                    }
                }
                for c in 0..N {
                    let xv = gzj[vix::E0 + c];
                    let row = &mut u2[j * N + c];
                    for q in 0..M * N {
                        row[q] += xv * y2[q];
                    }
                }
            }
        }
        for j in 0..N {
            for i in 0..=j {
                let vij = q_index(i, j);
                let sij = sw(i, j);
                for c in 0..N {
                    for r in 0..M {
                        let v = u1[j * M + r][c * N + i]
                            + u1[i * M + r][c * N + j]
                            + u2[j * N + c][r * N + i]
                            + u2[i * N + c][r * N + j];
                        let vy = y_index(r, c);
                        hb[vij * NV + vy] += sij * v;
                        hb[vy * NV + vij] += sij * v;
                    }
                }
            }
        }
        // Q-gamma: Mg[j][i] = sum_b sum_m gz[BASE[b] + j][DG + m] gsh[b][DG + m][i].
        let mut mg = [[0.0; N]; N];
        for b in 0..3 {
            for j in 0..N {
                for m in 0..(N + M) {
                    let zjm = gz[BASE[b] + j][vix::DG + m];
                    for i in 0..N {
                        mg[j][i] += zjm * gsh[b][vix::DG + m][i];
                    }
                }
            }
        }
        for j in 0..N {
            for i in 0..=j {
                let vij = q_index(i, j);
                let v = sw(i, j) * (mg[j][i] + mg[i][j]);
                hb[vij * NV + GAMMA] += v;
                hb[GAMMA * NV + vij] += v;
            }
        }
        // Y-Y.
        let (e0, jj) = (vix::E0, vix::J);
        for c in 0..N {
            for r in 0..M {
                let va = y_index(r, c);
                for c2 in 0..N {
                    for r2 in 0..M {
                        let vb = y_index(r2, c2);
                        if vb < va {
                            continue;
                        }
                        let v = gz[e0 + c][jj + r2] * gs[e0 + c2][jj + r]
                            + gz[e0 + c][e0 + c2] * gs[jj + r2][jj + r]
                            + gz[jj + r][jj + r2] * gs[e0 + c2][e0 + c]
                            + gz[jj + r][e0 + c2] * gs[jj + r2][e0 + c];
                        hb[va * NV + vb] += v;
                        if vb != va {
                            hb[vb * NV + va] += v;
                        }
                    }
                }
            }
        }
        // Y-gamma: N1[c][r] + N2[r][c], N1 = (E0'Z DG)(DG'S^-1 J), N2 = (J'Z DG)(DG'S^-1 E0).
        for c in 0..N {
            for r in 0..M {
                let mut v = 0.0;
                for m in 0..(N + M) {
                    let g = vix::DG + m;
                    v += gz[e0 + c][g] * gs[g][jj + r] + gz[jj + r][g] * gs[g][e0 + c];
                }
                let vy = y_index(r, c);
                hb[vy * NV + GAMMA] += v;
                hb[GAMMA * NV + vy] += v;
            }
        }
        // gamma-gamma.
        let mut v = 0.0;
        for m in 0..(N + M) {
            for n in 0..(N + M) {
                v += gz[vix::DG + m][vix::DG + n] * gs[vix::DG + n][vix::DG + m];
            }
        }
        hb[GAMMA * NV + GAMMA] += v;
    }

    /// Cold start (x = 0, S = Z = I, tau = kappa = 1) or the warm start; factors S and Z.
    /// False when a starting matrix is not positive definite.
    fn set_start(&mut self) -> bool {
        let lmi = self.lmi.as_ref().expect("set up");
        self.theta = 1.0;
        if self.settings.warm_start && self.warm_valid {
            // Warm start (after Skajaa, Andersen and Ye, "Warmstarting the homogeneous and
            // self-dual interior point method", 2013): the previous solution mixed with the
            // cold start, x = w x̄, Z = w Z̄ + (1 - w) I; S = F(x) + F0 + shift I for the new
            // data with the smallest shift >= 1 - w (doubling) that makes it positive
            // definite, so the primal residual stays a multiple of the identity; tau = 1,
            // kappa = <S, Z> / n.
            let w = self.settings.warm_weight;
            for i in 0..NV {
                self.x[i] = w * self.warm_x[i];
            }
            let zero = [0.0; DD];
            let mut sz = 0.0;
            for (b, blk) in self.blocks.iter_mut().enumerate() {
                let d = blk.dim;
                Self::forward(lmi, blk.geo(), &blk.f0, &blk.kj, &self.x, 1.0, &mut blk.s);
                for r in 0..d {
                    for c in 0..d {
                        let k = r * D + c;
                        blk.z[k] = w * self.warm_z[b][k] + if r == c { 1.0 - w } else { 0.0 };
                    }
                }
                let mut shift = 1.0 - w;
                for _ in 0..64 {
                    blk.t1 = blk.s;
                    for r in 0..d {
                        blk.t1[r * D + r] += shift;
                    }
                    if by_dim!(d, chol_axpy(&blk.t1, &zero, 0.0, &mut blk.us)) {
                        break;
                    }
                    shift *= 2.0;
                }
                blk.s = blk.t1;
                blk.rz0 = [0.0; DD];
                for r in 0..d {
                    blk.rz0[r * D + r] = shift;
                }
                blk.rz0_iso = shift;
                blk.rz0_n2 = shift * shift * d as f64;
                sz += by_dim!(d, mdot(&blk.s, &blk.z));
            }
            self.tau = 1.0;
            self.kappa = sz / self.degree as f64;
        } else {
            // Cold start: x = 0, S = I, Z = zeta I (zeta = start_dual_scale), tau = 1,
            // kappa = sqrt(zeta).
            self.x = [0.0; NV];
            let zeta = self.settings.start_dual_scale;
            for blk in self.blocks.iter_mut() {
                let d = blk.dim;
                blk.s = [0.0; DD];
                blk.z = [0.0; DD];
                for r in 0..d {
                    blk.s[r * D + r] = 1.0;
                    blk.z[r * D + r] = zeta;
                }
                // rz0 = S - F0 tau = I - F0.
                for k in 0..DD {
                    blk.rz0[k] = blk.s[k] - blk.f0[k];
                }
                blk.rz0_iso = if blk.has_f0 { f64::NAN } else { 1.0 };
                blk.rz0_n2 = by_dim!(d, mdot(&blk.rz0, &blk.rz0));
            }
            self.tau = 1.0;
            self.kappa = zeta.sqrt();
        }
        for blk in self.blocks.iter_mut() {
            let zero = [0.0; DD];
            if !by_dim!(blk.dim, chol_axpy(&blk.s, &zero, 0.0, &mut blk.us))
                || !by_dim!(blk.dim, chol_axpy(&blk.z, &zero, 0.0, &mut blk.uz))
            {
                return false;
            }
        }
        true
    }

    /// Snapshot of the current iterate (it meets the reduced tolerances).
    fn save_best(&mut self, score: f64) {
        self.best_valid = true;
        self.best_score = score;
        self.best_x = self.x;
        self.best_tkt = (self.tau, self.kappa, self.theta);
        self.best_info = self.info;
        for blk in self.blocks.iter_mut() {
            blk.s_best = blk.s;
            blk.z_best = blk.z;
        }
    }

    /// Ends a run that cannot continue: the best iterate that met the reduced tolerances
    /// (AlmostSolved) if there is one, else the current iterate with its reduced status
    /// `current` or `otherwise`.
    fn give_up(&mut self, current: Option<RawStatus>, otherwise: RawStatus, iter: u32) -> RawSolve {
        if self.best_valid && current != Some(RawStatus::AlmostSolved) {
            self.x = self.best_x;
            (self.tau, self.kappa, self.theta) = self.best_tkt;
            self.info = self.best_info;
            for blk in self.blocks.iter_mut() {
                blk.s = blk.s_best;
                blk.z = blk.z_best;
            }
            return self.finish(RawStatus::AlmostSolved, iter);
        }
        self.finish(current.unwrap_or(otherwise), iter)
    }

    fn finish(&mut self, status: RawStatus, iterations: u32) -> RawSolve {
        let mut x = [0.0; NV];
        let tau = self.tau;
        if tau > 0.0 && tau.is_finite() {
            for i in 0..NV {
                x[i] = self.x[i] / tau;
            }
        }
        self.info.iterations = iterations;
        if matches!(status, RawStatus::Solved | RawStatus::AlmostSolved) {
            self.warm_valid = true;
            self.warm_x = x;
            for (b, blk) in self.blocks.iter().enumerate() {
                for k in 0..DD {
                    self.warm_s[b][k] = blk.s[k] / tau;
                    self.warm_z[b][k] = blk.z[k] / tau;
                }
            }
        } else {
            self.warm_valid = false;
        }
        RawSolve { status, x, iterations }
    }

    /// Solves the Schur system for rhs (in place): H sol = rhs, with the factor H = U'U in
    /// `uh` (and U' in `lh`).
    #[inline(always)]
    fn schur_solve(&self, x: &mut [f64; NV]) {
        let u = &self.uh;
        let l = &self.lh;
        // U' y = b.
        for k in 0..NV {
            let xk = x[k] / u[k * NV + k];
            x[k] = xk;
            for i in (k + 1)..NV {
                x[i] -= xk * u[k * NV + i];
            }
        }
        // U x = y.
        for k in (0..NV).rev() {
            let xk = x[k] / u[k * NV + k];
            x[k] = xk;
            for i in 0..k {
                x[i] -= xk * l[k * NV + i];
            }
        }
    }

    /// Solves H sol = rhs with one step of iterative refinement against the unregularised H.
    #[inline(always)]
    fn schur_solve_refined(&self, rhs: &[f64; NV], sol: &mut [f64; NV]) {
        *sol = *rhs;
        self.schur_solve(sol);
        let mut r = *rhs;
        for j in 0..NV {
            let sj = sol[j];
            for i in 0..NV {
                r[i] -= self.h[j * NV + i] * sj;
            }
        }
        self.schur_solve(&mut r);
        for i in 0..NV {
            sol[i] += r[i];
        }
    }

    /// The main loop, compiled with AVX2 when the processor has it.
    fn run(&mut self, start: Instant, time_limit: Option<Duration>) -> RawSolve {
        #[cfg(target_arch = "x86_64")]
        {
            if std::is_x86_feature_detected!("avx2") {
                // SAFETY: the processor supports AVX2 (checked just above).
                return unsafe { self.run_avx2(start, time_limit) };
            }
        }
        self.run_impl(start, time_limit)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn run_avx2(&mut self, start: Instant, time_limit: Option<Duration>) -> RawSolve {
        self.run_impl(start, time_limit)
    }

    #[inline(always)]
    fn run_impl(&mut self, start: Instant, time_limit: Option<Duration>) -> RawSolve {
        let set = self.settings;
        if !self.set_start() {
            return self.finish(RawStatus::NumericalError, 0);
        }
        let degree = (self.degree + 1) as f64;
        let c = self.c;
        let norm_c = norm2(&c);
        let mut stalls = 0u32;
        let mut iter = 0u32;
        let mut since_best = 0u32;
        self.best_valid = false;
        loop {
            let lmi = self.lmi.as_ref().expect("set up");
            let tau = self.tau;
            let kappa = self.kappa;
            let theta = self.theta;
            // S^-1 from the factor of S (computed by the last step's backtracking).
            for blk in self.blocks.iter_mut() {
                blk.zinv_valid = false;
                by_dim!(blk.dim, upper_inverse(&blk.us, &mut blk.usinv));
                by_dim!(blk.dim, transpose(&blk.usinv, &mut blk.lsinv));
                by_dim!(blk.dim, mul_upper_full(&blk.usinv, &blk.lsinv, &mut blk.sinv));
            }
            // Residuals.
            let mut fz = [0.0; NV];
            let mut f0z = 0.0;
            let mut sz = 0.0;
            let mut nrz = 0.0;
            let mut ns = 0.0;
            let mut nzz = 0.0;
            for blk in self.blocks.iter() {
                Self::adjoint_add(lmi, blk, &blk.z, &mut fz);
                f0z += Self::f0_dot(blk, &blk.z);
                sz += by_dim!(blk.dim, mdot(&blk.s, &blk.z));
                ns += by_dim!(blk.dim, mdot(&blk.s, &blk.s));
                nzz += by_dim!(blk.dim, mdot(&blk.z, &blk.z));
                nrz += blk.rz0_n2;
            }
            nrz *= theta * theta;
            let mut rx = [0.0; NV];
            let mut cx = 0.0;
            for i in 0..NV {
                rx[i] = fz[i] - c[i] * tau;
                cx += c[i] * self.x[i];
            }
            let rtau = kappa + cx + f0z;
            let mu = (sz + tau * kappa) / degree;
            let nrx = norm2(&rx);
            let nfz = norm2(&fz);
            let nx = norm2(&self.x);
            let nz = nzz.sqrt();
            let pobj = cx / tau;
            let dobj = -f0z / tau;
            // Residuals relative to the data and iterate norms (as clarabel does).
            let pres = nrz.sqrt() / tau / 1f64.max(self.norm_f0 + (nx + ns.sqrt()) / tau);
            let dres = nrx / tau / 1f64.max(norm_c + (nx + nz) / tau);
            let gap = (pobj - dobj).abs();
            let rgap = gap / 1f64.max(pobj.abs().min(dobj.abs()));
            // The complementarity gap <S̄, Z̄> = (p - d) + x̄'r̄x + <r̄z, Z̄> differs from the
            // objective gap by residual terms weighted by the iterate: with large iterates,
            // small relative residuals can hide objective errors of ~1e-6, so it is bounded
            // too (relative to max(1, |p|), by tol_compl).
            let rcompl = sz / (tau * tau) / 1f64.max(pobj.abs().min(dobj.abs()));
            let ktratio = kappa / tau;
            // Infeasibility certificate quality on the unnormalised iterate.
            let inf_ratio = if f0z < 0.0 { nfz / 1f64.max(nz) / (-f0z) } else { f64::INFINITY };
            let dinf_ratio = if cx < 0.0 {
                let mut n = 0.0;
                for blk in self.blocks.iter() {
                    // S - F_lin(x) = theta rz0 + F0 tau.
                    let d = blk.dim;
                    for r in 0..d {
                        for cc in 0..d {
                            let k = r * D + cc;
                            let v = theta * blk.rz0[k] + tau * blk.f0[k];
                            n += v * v;
                        }
                    }
                }
                n.sqrt() / 1f64.max(nx + ns.sqrt()) / (-cx)
            } else {
                f64::INFINITY
            };
            self.info = IpmInfo {
                iterations: iter,
                primal_objective: pobj,
                dual_objective: dobj,
                primal_residual: pres,
                dual_residual: dres,
                tau,
                kappa,
                infeasibility_ratio: inf_ratio,
            };
            if set.trace {
                eprintln!(
                    "it {iter:3} mu {mu:9.2e} tau {tau:9.2e} kappa {kappa:9.2e} p {pobj:12.5e} d {dobj:12.5e} pres {pres:8.1e} dres {dres:8.1e} gap {rgap:8.1e} inf {inf_ratio:8.1e}"
                );
            }
            if !(mu.is_finite() && pres.is_finite() && dres.is_finite() && rtau.is_finite()) {
                return self.finish(RawStatus::NumericalError, iter);
            }
            #[allow(clippy::too_many_arguments)]
            let classify = |tf: f64, tg: f64, tc: f64, ti_abs: f64, ti_rel: f64, kt: f64, almost: bool| -> Option<RawStatus> {
                if ktratio <= 1.0 && pres <= tf && dres <= tf && (gap <= tg || rgap <= tg) && rcompl <= tc {
                    Some(if almost { RawStatus::AlmostSolved } else { RawStatus::Solved })
                } else if ktratio > kt {
                    if f0z < -ti_abs && inf_ratio <= ti_rel {
                        Some(RawStatus::PrimalInfeasible)
                    } else if cx < -ti_abs && dinf_ratio <= ti_rel {
                        Some(RawStatus::DualInfeasible)
                    } else {
                        None
                    }
                } else {
                    None
                }
            };
            if let Some(st) = classify(set.tol_feas, set.tol_gap_abs.max(set.tol_gap_rel), set.tol_compl, set.tol_infeas, set.tol_infeas, 1e9, false) {
                return self.finish(st, iter);
            }
            let rt = set.reduced_tol;
            let last_reduced = classify(rt * 10.0, rt * 5.0, f64::INFINITY, 5e-12, rt * 5.0, 1e7, true);
            // Keep the best iterate that meets the reduced tolerances; near the end the
            // direction (above all dtau) can lose accuracy and the iterates get worse, so
            // after STALL_ITERATIONS without improvement the best one is returned.
            // Only iterates within 10 times the full tolerances qualify, so that the slow
            // approach to an infeasibility certificate is not cut short.
            if last_reduced == Some(RawStatus::AlmostSolved) {
                let score = (pres / set.tol_feas).max(dres / set.tol_feas).max(gap.min(rgap) / set.tol_gap_abs.max(set.tol_gap_rel));
                if score <= BEST_SCORE_MAX && (!self.best_valid || score < self.best_score) {
                    self.save_best(score);
                    since_best = 0;
                }
            }
            if self.best_valid {
                if since_best >= STALL_ITERATIONS {
                    return self.give_up(None, RawStatus::AlmostSolved, iter);
                }
                since_best += 1;
            }
            if iter >= set.max_iterations {
                return self.give_up(last_reduced, RawStatus::MaxIterations, iter);
            }
            if let Some(limit) = time_limit {
                if start.elapsed() >= limit {
                    return self.finish(RawStatus::MaxTime, iter);
                }
            }
            if stalls >= 2 {
                return self.give_up(last_reduced, RawStatus::NumericalError, iter);
            }
            let lmi = self.lmi.as_ref().expect("set up");

            // Schur complement, g = F*(W(F0)) and a1 = F*(W(rz)), W(rz) = theta W(rz0).
            self.h = [0.0; NV * NV];
            let mut g = [0.0; NV];
            let mut a1 = [0.0; NV];
            for blk in self.blocks.iter_mut() {
                let d = blk.dim;
                if blk.vertex {
                    Self::gram_vertex(blk);
                    Self::schur_vertex(blk, &mut self.h);
                } else {
                    Self::schur_small(blk, &mut self.h);
                    if blk.has_f0 {
                        by_dim!(d, hkm_w(&blk.z, &blk.f0, &blk.sinv, &mut blk.t1, &mut blk.t2, &mut blk.wf0));
                        Self::adjoint_add(lmi, blk, &blk.wf0, &mut g);
                    }
                }
                if blk.rz0_iso.is_finite() {
                    by_dim!(d, matmul(&blk.z, &blk.sinv, &mut blk.t1));
                    by_dim!(d, sym_scaled(&blk.t1, theta * blk.rz0_iso, &mut blk.wrz));
                } else {
                    by_dim!(d, hkm_w(&blk.z, &blk.rz0, &blk.sinv, &mut blk.t1, &mut blk.t2, &mut blk.wrz));
                    by_dim!(d, scale(&mut blk.wrz, theta));
                }
                Self::adjoint_add(lmi, blk, &blk.wrz, &mut a1);
            }
            // Factor H with a tiny diagonal regularisation on failure.
            let mut hmax = 0.0f64;
            for i in 0..NV {
                hmax = hmax.max(self.h[i * NV + i].abs());
            }
            if !hmax.is_finite() || hmax == 0.0 {
                return self.finish(RawStatus::NumericalError, iter);
            }
            let mut reg = 0.0;
            let mut factored = false;
            for _ in 0..6 {
                if chol_h(&self.h, reg, &mut self.uh, &mut self.lh) {
                    factored = true;
                    break;
                }
                reg = if reg == 0.0 { 1e-14 * hmax } else { reg * 100.0 };
            }
            if !factored {
                if set.trace {
                    eprintln!("schur factorisation failed");
                }
                return self.give_up(last_reduced, RawStatus::NumericalError, iter);
            }
            // den = (c - g)' H^-1 (c + g) + kappa / tau + h0
            //     = c'H^-1 c + (h0 - g'H^-1 g) + kappa / tau, where h0 - g'H^-1 g >= 0 is the
            // W-norm of F0's component outside the range of F, computed without cancellation
            // as sum_b <R0_b, W_b(R0_b)> = sum_b ||U_Z R0_b U_S^-1||_F^2, R0 = F0 - F(w2)
            // formed densely (the forward map's entries cancel far less than the adjoint's
            // products w2_i <F_i, .>, so every term involving w2 goes through R0).
            let mut w1 = [0.0; NV];
            let mut w2 = [0.0; NV];
            self.schur_solve_refined(&c, &mut w1);
            self.schur_solve_refined(&g, &mut w2);
            let mut u = [0.0; NV];
            let mut mw2 = [0.0; NV];
            for i in 0..NV {
                u[i] = w1[i] + w2[i];
                mw2[i] = -w2[i];
            }
            let mut q0 = 0.0;
            for blk in self.blocks.iter_mut() {
                let d = blk.dim;
                Self::forward(lmi, blk.geo(), &blk.f0, &blk.kj, &mw2, 1.0, &mut blk.r0);
                by_dim!(d, mul_upper_full(&blk.uz, &blk.r0, &mut blk.t1));
                by_dim!(d, mul_full_upper(&blk.t1, &blk.usinv, &mut blk.t2));
                q0 += by_dim!(d, mdot(&blk.t2, &blk.t2));
            }
            let den = dotv(&c, &w1) + q0.max(0.0) + kappa / tau;
            // Affine direction: R_Z = -Z, R_tau = -tau kappa, eta = 1.
            // b1 = F*(R_Z) + eta (a1 + rx), F*(-Z) = -fz.
            let mut b1 = [0.0; NV];
            for i in 0..NV {
                b1[i] = -fz[i] + a1[i] + rx[i];
            }
            let mut extra = rtau - kappa - dotv(&w2, &rx);
            for blk in self.blocks.iter() {
                extra += by_dim!(blk.dim, mdot_diff(&blk.r0, &blk.wrz, &blk.z));
            }
            let mut dxa = [0.0; NV];
            let dtau_a = self.direction2(&b1, extra, &w1, &u, den, &mut dxa);
            let dkappa_a = (-tau * kappa - kappa * dtau_a) / tau;
            // dS = F(dx) + F0 dtau - eta rz; dZ = R_Z - sym(Z dS S^-1), with
            // ta = dS S^-1 kept for the corrector.
            for blk in self.blocks.iter_mut() {
                let d = blk.dim;
                Self::forward(lmi, blk.geo(), &blk.f0, &blk.kj, &dxa, dtau_a, &mut blk.dsa);
                Self::sub_rz0(d, blk.rz0_iso, &blk.rz0, theta, &mut blk.dsa);
                if blk.vertex && blk.rz0_iso.is_finite() {
                    matmul_arrow(&blk.dsa, &blk.sinv, &mut blk.ta);
                } else {
                    by_dim!(d, matmul(&blk.dsa, &blk.sinv, &mut blk.ta));
                }
                by_dim!(d, matmul(&blk.z, &blk.ta, &mut blk.t1));
                by_dim!(d, neg_sub_sym(&blk.z, &blk.t1, &mut blk.dza));
            }
            // The affine step only sets sigma: it is taken from tau, kappa and the matrix that
            // limited the last step, without screening the others (an overestimate there
            // only makes sigma smaller; the combined step below is fully safeguarded).
            let alpha_a = {
                let mut a = 1.0f64;
                if dtau_a < 0.0 {
                    a = a.min(-tau / dtau_a);
                }
                if dkappa_a < 0.0 {
                    a = a.min(-kappa / dkappa_a);
                }
                let nmat = 2 * self.blocks.len();
                let b = if self.bind < nmat { self.bind } else { 0 };
                a.min(self.blocks[b / 2].max_step(b % 2 == 1, true, a, 1e-2))
            };
            // mu after the affine step.
            let mut mua = (tau + alpha_a * dtau_a) * (kappa + alpha_a * dkappa_a);
            for blk in self.blocks.iter() {
                mua += by_dim!(blk.dim, mdot_step(&blk.s, &blk.dsa, &blk.z, &blk.dza, alpha_a));
            }
            mua /= degree;
            let sigma = (mua / mu).clamp(0.0, 1.0).powi(3);
            let eta = 1.0 - sigma;

            // Combined direction: R_Z = sigma mu S^-1 - Z - sym(dZa dSa S^-1),
            // R_tau = sigma mu - tau kappa - dtau_a dkappa_a.
            let mut frz = [0.0; NV];
            let mut extra_r0 = 0.0;
            for blk in self.blocks.iter_mut() {
                let d = blk.dim;
                by_dim!(d, matmul(&blk.dza, &blk.ta, &mut blk.t1));
                by_dim!(d, combined_rhs(&blk.sinv, sigma * mu, &blk.z, &blk.t1, &mut blk.rzc));
                Self::adjoint_add(lmi, blk, &blk.rzc, &mut frz);
                extra_r0 += by_dim!(d, mdot_comb(&blk.r0, &blk.rzc, eta, &blk.wrz));
            }
            let rtau_c = sigma * mu - tau * kappa - dtau_a * dkappa_a;
            for i in 0..NV {
                b1[i] = frz[i] + eta * (a1[i] + rx[i]);
            }
            let extra = eta * rtau + rtau_c / tau - eta * dotv(&w2, &rx) + extra_r0;
            let mut dx = [0.0; NV];
            let mut dtau = self.direction2(&b1, extra, &w1, &u, den, &mut dx);
            let mut dkappa = 0.0;
            // One step of iterative refinement against the full (unreduced) Newton system:
            // the residuals of the dual row and the tau row at the computed direction are
            // fed back through the same factorisation.
            for pass in 0..2 {
                dkappa = (rtau_c - kappa * dtau) / tau;
                let mut rho1 = [0.0; NV];
                let mut f0dz = 0.0;
                for blk in self.blocks.iter_mut() {
                    let d = blk.dim;
                    Self::forward(lmi, blk.geo(), &blk.f0, &blk.kj, &dx, dtau, &mut blk.ds);
                    Self::sub_rz0(d, blk.rz0_iso, &blk.rz0, eta * theta, &mut blk.ds);
                    if blk.vertex && blk.rz0_iso.is_finite() {
                        matmul_arrow(&blk.ds, &blk.sinv, &mut blk.t1);
                    } else {
                        by_dim!(d, matmul(&blk.ds, &blk.sinv, &mut blk.t1));
                    }
                    by_dim!(d, matmul(&blk.z, &blk.t1, &mut blk.t2));
                    by_dim!(d, sub_sym(&blk.rzc, &blk.t2, &mut blk.dz));
                    if pass == 0 && set.refine {
                        Self::adjoint_add(lmi, blk, &blk.dz, &mut rho1);
                        f0dz += Self::f0_dot(blk, &blk.dz);
                    }
                }
                if pass == 1 || !set.refine {
                    break;
                }
                let mut cdx = 0.0;
                for i in 0..NV {
                    rho1[i] += -c[i] * dtau + eta * rx[i];
                    cdx += c[i] * dx[i];
                }
                let rho3 = dkappa + cdx + f0dz + eta * rtau;
                // Skip the correction (and the recomputation of dS, dZ) when the residuals
                // are negligible against the reduction the step aims for (early iterations:
                // rounding level).
                if norm2(&rho1) <= REFINE_SKIP * eta * nrx && rho3.abs() <= REFINE_SKIP * eta * rtau.abs() {
                    break;
                }
                let mut ddx = [0.0; NV];
                let ddtau = self.direction2(&rho1, rho3 - dotv(&w2, &rho1), &w1, &u, den, &mut ddx);
                for i in 0..NV {
                    dx[i] += ddx[i];
                }
                dtau += ddtau;
            }
            // Step: the exact bound of the matrix that limited the last step, then all blocks
            // factored at the fraction max_step_fraction of it; these factorisations screen
            // the other matrices and are the next iteration's factors. A matrix that fails
            // gets its exact bound and the step is repeated (or, when that bound says the
            // point is inside, which can happen when Z or S is very ill-conditioned, shrunk
            // by 0.7). The new S is formed as F(x) + F0 tau + theta rz0 from the new
            // (x, tau, theta), not as S + alpha dS, so that S - F(x) - F0 tau = theta rz0 holds
            // to rounding at the current scale (rounding drift from early, larger iterates
            // would otherwise dominate the residual once tau is small).
            let frac = set.max_step_fraction;
            let mut amax = 1.0 / frac;
            if dtau < 0.0 {
                amax = amax.min(-tau / dtau);
            }
            if dkappa < 0.0 {
                amax = amax.min(-kappa / dkappa);
            }
            let nmat = 2 * self.blocks.len();
            let mut bind = if self.bind < nmat { self.bind } else { 0 };
            amax = amax.min(self.blocks[bind / 2].max_step(bind % 2 == 1, false, amax, 1e-3));
            if !amax.is_finite() {
                return self.finish(RawStatus::NumericalError, iter);
            }
            let mut alpha = 0.0;
            let mut accepted = false;
            let mut xt = [0.0; NV];
            for _ in 0..30 {
                alpha = (frac * amax).min(1.0);
                let taut = self.tau + alpha * dtau;
                let thetat = theta * (1.0 - alpha * eta);
                for i in 0..NV {
                    xt[i] = self.x[i] + alpha * dx[i];
                }
                let mut failed = None;
                for (b, blk) in self.blocks.iter_mut().enumerate() {
                    let d = blk.dim;
                    Self::forward(lmi, blk.geo(), &blk.f0, &blk.kj, &xt, taut, &mut blk.t1);
                    Self::sub_rz0(d, blk.rz0_iso, &blk.rz0, -thetat, &mut blk.t1);
                    let (ok_s, ok_z) = by_dim!(d, chol_axpy2(&blk.t1, &blk.ds, 0.0, &mut blk.us_t, &blk.z, &blk.dz, alpha, &mut blk.uz_t));
                    if !ok_s {
                        failed = Some(2 * b);
                        break;
                    }
                    if !ok_z {
                        failed = Some(2 * b + 1);
                        break;
                    }
                }
                match failed {
                    None if taut > 0.0 && self.kappa + alpha * dkappa > 0.0 => {
                        accepted = true;
                        break;
                    }
                    None => amax = 0.7 * alpha / frac,
                    Some(m) => {
                        let ab = self.blocks[m / 2].exact_step(m % 2 == 1, false, amax, 1e-3);
                        if ab < alpha {
                            amax = ab;
                            bind = m;
                        } else {
                            amax = 0.7 * alpha / frac;
                        }
                    }
                }
            }
            self.bind = bind;
            if set.trace {
                eprintln!("        alpha_aff {alpha_a:8.2e} sigma {sigma:8.2e} alpha {alpha:8.2e} dtau {dtau:9.2e}");
            }
            if !accepted {
                return self.give_up(last_reduced, RawStatus::NumericalError, iter);
            }
            if alpha < 1e-4 {
                stalls += 1;
            } else {
                stalls = 0;
            }
            self.x = xt;
            self.tau += alpha * dtau;
            self.kappa += alpha * dkappa;
            self.theta *= 1.0 - alpha * eta;
            for blk in self.blocks.iter_mut() {
                blk.s = blk.t1;
                blk.us = blk.us_t;
                blk.uz = blk.uz_t;
                by_dim!(blk.dim, axpy(alpha, &blk.dz, &mut blk.z));
            }
            iter += 1;
        }
    }

    /// Solves the embedded Newton system for (dx, dtau) in the cancellation-free form
    /// dtau = (c'H^-1 b1 + extra) / den, dx = H^-1 b1 - u dtau, where `extra` collects the
    /// remaining terms of the tau row (computed through R0 = F0 - F(H^-1 g)).
    #[inline(always)]
    fn direction2(&self, b1: &[f64; NV], extra: f64, w1: &[f64; NV], u: &[f64; NV], den: f64, dx: &mut [f64; NV]) -> f64 {
        let mut hb = [0.0; NV];
        self.schur_solve_refined(b1, &mut hb);
        // c'H^-1 b1 = w1' b1 (H symmetric).
        let dtau = (dotv(w1, b1) + extra) / den;
        for i in 0..NV {
            dx[i] = hb[i] - u[i] * dtau;
        }
        dtau
    }
}

impl LmiSolver for IpmSolver {
    fn name(&self) -> &'static str {
        "ipm"
    }

    fn solve(&mut self, data: &ProblemData, time_limit: Option<Duration>) -> RawSolve {
        let start = Instant::now();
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
        let warm = self.settings.warm_start && self.warm_valid;
        let raw = self.run(start, time_limit);
        if warm && !matches!(raw.status, RawStatus::Solved | RawStatus::AlmostSolved | RawStatus::MaxTime) {
            // A warm start that did not end solved is repeated cold (`finish` cleared the
            // warm data): infeasibility certificates and hard instances fare better from
            // the well-centred cold point. The iterations of both runs are reported.
            let cold = self.run(start, time_limit);
            return RawSolve { iterations: raw.iterations + cold.iterations, ..cold };
        }
        raw
    }
}

// ---------------------------------------------------------------------------------------
// Dense kernels on K x K matrices stored row-major with stride D (K <= D), generic over K so
// that every loop has a fixed trip count; written as row updates (no floating-point
// reductions in inner loops) so that they vectorise.
// ---------------------------------------------------------------------------------------

#[inline(always)]
fn row(a: &Mat, r: usize) -> &[f64; D] {
    a[r * D..r * D + D].try_into().expect("row")
}

#[inline(always)]
fn row_mut(a: &mut Mat, r: usize) -> &mut [f64; D] {
    (&mut a[r * D..r * D + D]).try_into().expect("row")
}

/// <A, B> (Frobenius).
#[inline(always)]
fn mdot<const K: usize>(a: &Mat, b: &Mat) -> f64 {
    let mut acc = [0.0; D];
    for r in 0..K {
        let (ar, br) = (row(a, r), row(b, r));
        for c in 0..K {
            acc[c] += ar[c] * br[c];
        }
    }
    acc.iter().sum()
}

/// <R, X - Z>.
#[inline(always)]
fn mdot_diff<const K: usize>(r0: &Mat, x: &Mat, z: &Mat) -> f64 {
    let mut acc = [0.0; D];
    for r in 0..K {
        for c in 0..K {
            let k = r * D + c;
            acc[c] += r0[k] * (x[k] - z[k]);
        }
    }
    acc.iter().sum()
}

/// <R, X + eta W>.
#[inline(always)]
fn mdot_comb<const K: usize>(r0: &Mat, x: &Mat, eta: f64, w: &Mat) -> f64 {
    let mut acc = [0.0; D];
    for r in 0..K {
        for c in 0..K {
            let k = r * D + c;
            acc[c] += r0[k] * (x[k] + eta * w[k]);
        }
    }
    acc.iter().sum()
}

/// <S + a dS, Z + a dZ>.
#[inline(always)]
fn mdot_step<const K: usize>(s: &Mat, ds: &Mat, z: &Mat, dz: &Mat, a: f64) -> f64 {
    let mut acc = [0.0; D];
    for r in 0..K {
        for c in 0..K {
            let k = r * D + c;
            acc[c] += (s[k] + a * ds[k]) * (z[k] + a * dz[k]);
        }
    }
    acc.iter().sum()
}

#[inline(always)]
fn dotv(a: &[f64; NV], b: &[f64; NV]) -> f64 {
    let mut acc = [0.0; 2];
    for i in 0..NV / 2 {
        acc[0] += a[2 * i] * b[2 * i];
        acc[1] += a[2 * i + 1] * b[2 * i + 1];
    }
    acc[0] + acc[1]
}

#[inline(always)]
fn norm2(a: &[f64; NV]) -> f64 {
    dotv(a, a).sqrt()
}

/// y += a x.
#[inline(always)]
fn axpy<const K: usize>(a: f64, x: &Mat, y: &mut Mat) {
    for r in 0..K {
        for c in 0..K {
            y[r * D + c] += a * x[r * D + c];
        }
    }
}

#[inline(always)]
fn scale<const K: usize>(x: &mut Mat, a: f64) {
    for r in 0..K {
        for c in 0..K {
            x[r * D + c] *= a;
        }
    }
}

/// out = a sym(t) = a (t + t') / 2.
#[inline(always)]
fn sym_scaled<const K: usize>(t: &Mat, a: f64, out: &mut Mat) {
    let h = 0.5 * a;
    for r in 0..K {
        for c in 0..K {
            out[r * D + c] = h * (t[r * D + c] + t[c * D + r]);
        }
    }
}

/// out = -z - sym(t).
#[inline(always)]
fn neg_sub_sym<const K: usize>(z: &Mat, t: &Mat, out: &mut Mat) {
    for r in 0..K {
        for c in 0..K {
            out[r * D + c] = -z[r * D + c] - 0.5 * (t[r * D + c] + t[c * D + r]);
        }
    }
}

/// out = x - sym(t).
#[inline(always)]
fn sub_sym<const K: usize>(x: &Mat, t: &Mat, out: &mut Mat) {
    for r in 0..K {
        for c in 0..K {
            out[r * D + c] = x[r * D + c] - 0.5 * (t[r * D + c] + t[c * D + r]);
        }
    }
}

/// out = smu S^-1 - Z - sym(t).
#[inline(always)]
fn combined_rhs<const K: usize>(sinv: &Mat, smu: f64, z: &Mat, t: &Mat, out: &mut Mat) {
    for r in 0..K {
        for c in 0..K {
            let k = r * D + c;
            out[k] = smu * sinv[k] - z[k] - 0.5 * (t[k] + t[c * D + r]);
        }
    }
}

#[inline(always)]
fn transpose<const K: usize>(a: &Mat, out: &mut Mat) {
    for r in 0..K {
        for c in 0..K {
            out[c * D + r] = a[r * D + c];
        }
    }
}

/// out = a b.
#[inline(always)]
fn matmul<const K: usize>(a: &Mat, b: &Mat, out: &mut Mat) {
    for r in 0..K {
        let mut acc = [0.0; D];
        let ar = row(a, r);
        for k in 0..K {
            let ark = ar[k];
            let bk = row(b, k);
            for c in 0..K {
                acc[c] += ark * bk[c];
            }
        }
        *row_mut(out, r) = acc;
    }
}

/// out = a b for a vertex block's a with the sparsity of F (+ a multiple of I): rows 0..5
/// full, rows 5..10 in columns 0..10, rows 10..17 in columns 0..5 and the diagonal (177 of
/// 289 row updates; the skipped terms are exact zeros).
#[inline(always)]
fn matmul_arrow(a: &Mat, b: &Mat, out: &mut Mat) {
    for r in 0..D {
        let mut acc = [0.0; D];
        let ar = row(a, r);
        let kmax = if r < N { D } else if r < 2 * N { 2 * N } else { N };
        for k in 0..kmax {
            let ark = ar[k];
            let bk = row(b, k);
            for c in 0..D {
                acc[c] += ark * bk[c];
            }
        }
        if r >= 2 * N {
            let ark = ar[r];
            let bk = row(b, r);
            for c in 0..D {
                acc[c] += ark * bk[c];
            }
        }
        *row_mut(out, r) = acc;
    }
}

/// out = HKM operator sym(Z X S^-1); t1, t2 workspaces.
#[inline(always)]
fn hkm_w<const K: usize>(z: &Mat, x: &Mat, sinv: &Mat, t1: &mut Mat, t2: &mut Mat, out: &mut Mat) {
    matmul::<K>(x, sinv, t1);
    matmul::<K>(z, t1, t2);
    sym_scaled::<K>(t2, 1.0, out);
}

/// Upper Cholesky factor U (M + a dM = U'U, strictly lower part zero); false if not positive
/// definite or not finite. Right-looking with full-width row updates.
#[inline(always)]
fn chol_axpy<const K: usize>(m: &Mat, dm: &Mat, a: f64, u: &mut Mat) -> bool {
    for r in 0..K {
        let (mr, dr) = (row(m, r), row(dm, r));
        let ur = row_mut(u, r);
        for c in 0..K {
            ur[c] = mr[c] + a * dr[c];
        }
    }
    for j in 0..K {
        let rj = *row(u, j);
        let p = rj[j];
        if !(p > 0.0) || !p.is_finite() {
            return false;
        }
        let d = p.sqrt();
        let inv = 1.0 / d;
        let mut uj = [0.0; D];
        for c in 0..K {
            uj[c] = if c > j { rj[c] * inv } else { 0.0 };
        }
        for i in (j + 1)..K {
            let f = uj[i];
            let ui = row_mut(u, i);
            for c in 0..K {
                ui[c] -= f * uj[c];
            }
        }
        uj[j] = d;
        *row_mut(u, j) = uj;
    }
    true
}

/// X = U^-1 for upper-triangular U (X upper, strictly lower part zero).
#[inline(always)]
fn upper_inverse<const K: usize>(u: &Mat, x: &mut Mat) {
    for i in (0..K).rev() {
        let mut acc = [0.0; D];
        acc[i] = 1.0;
        let ui = row(u, i);
        for k in (i + 1)..K {
            let f = ui[k];
            let xk = row(x, k);
            for c in 0..K {
                acc[c] -= f * xk[c];
            }
        }
        let inv = 1.0 / ui[i];
        let xi = row_mut(x, i);
        for c in 0..K {
            xi[c] = acc[c] * inv;
        }
    }
}

/// out = X A for upper-triangular X (also X L for a lower L: with L = X' that is X X', i.e.
/// S^-1 from U^-1).
#[inline(always)]
fn mul_upper_full<const K: usize>(x: &Mat, a: &Mat, out: &mut Mat) {
    for r in 0..K {
        let mut acc = [0.0; D];
        let xr = row(x, r);
        for k in r..K {
            let f = xr[k];
            let ak = row(a, k);
            for c in 0..K {
                acc[c] += f * ak[c];
            }
        }
        *row_mut(out, r) = acc;
    }
}

/// out = L A for lower-triangular L.
#[inline(always)]
fn mul_lower_full<const K: usize>(l: &Mat, a: &Mat, out: &mut Mat) {
    for r in 0..K {
        let mut acc = [0.0; D];
        let lr = row(l, r);
        for k in 0..=r {
            let f = lr[k];
            let ak = row(a, k);
            for c in 0..K {
                acc[c] += f * ak[c];
            }
        }
        *row_mut(out, r) = acc;
    }
}

/// out = A X for upper-triangular X (strictly lower part zero): full-width rows.
#[inline(always)]
fn mul_full_upper<const K: usize>(a: &Mat, x: &Mat, out: &mut Mat) {
    matmul::<K>(a, x, out);
}

/// Cholesky H + reg I = U'U of the 26 x 26 Schur complement (upper triangle of h read),
/// U into u and U' into l.
#[inline(always)]
fn chol_h(h: &[f64; NV * NV], reg: f64, u: &mut [f64; NV * NV], l: &mut [f64; NV * NV]) -> bool {
    for r in 0..NV {
        for c in 0..NV {
            u[r * NV + c] = if c >= r { h[r * NV + c] } else { 0.0 };
        }
        u[r * NV + r] += reg;
    }
    for j in 0..NV {
        let p = u[j * NV + j];
        if !(p > 0.0) || !p.is_finite() {
            return false;
        }
        let rj = p.sqrt();
        let inv = 1.0 / rj;
        let mut uj = [0.0; NV];
        uj[j] = rj;
        for c in (j + 1)..NV {
            uj[c] = u[j * NV + c] * inv;
        }
        u[j * NV..j * NV + NV].copy_from_slice(&uj);
        for i in (j + 1)..NV {
            let f = uj[i];
            let ui = &mut u[i * NV..i * NV + NV];
            for c in i..NV {
                ui[c] -= f * uj[c];
            }
        }
    }
    for r in 0..NV {
        for c in 0..NV {
            l[c * NV + r] = u[r * NV + c];
        }
    }
    true
}

/// Largest alpha in [0, cap] with M + alpha dM PSD, given L^-1 (li) and L^-T (ui) for
/// M = L L': 1 / max(0, -lambda_min(L^-1 dM L^-T)), to relative accuracy rtol and never
/// above the true bound.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn exact_bound<const K: usize>(li: &Mat, dm: &Mat, ui: &Mat, cap: f64, rtol: f64, w1: &mut Mat, w2: &mut Mat) -> f64 {
    mul_lower_full::<K>(li, dm, w1);
    mul_full_upper::<K>(w1, ui, w2);
    let mut diag = [0.0; D];
    let mut off = [0.0; D];
    tridiagonalize::<K>(w2, &mut diag, &mut off);
    match lambda_min_below::<K>(&diag, &off, -1.0 / cap, rtol) {
        None => cap,
        Some(lo) if lo < 0.0 && lo.is_finite() => (-1.0 / lo).min(cap).max(0.0),
        Some(_) => 0.0,
    }
}

/// `Block::max_step` for a matrix with upper factor u (tests).
#[cfg(test)]
#[allow(clippy::too_many_arguments)]
fn max_step<const K: usize>(m: &Mat, dm: &Mat, u: &Mat, cap: f64, rtol: f64, w1: &mut Mat, w2: &mut Mat, w3: &mut Mat) -> f64 {
    if !(cap > 0.0) {
        return cap.max(0.0);
    }
    if chol_axpy::<K>(m, dm, cap, w1) {
        return cap;
    }
    let mut li = [0.0; DD];
    upper_inverse::<K>(u, w1);
    transpose::<K>(w1, &mut li);
    exact_bound::<K>(&li, dm, w1, cap, rtol, w2, w3)
}

/// For the symmetric tridiagonal (diag, off): None if it has no eigenvalue below thr,
/// otherwise a lower bound lo <= lambda_min with lambda_min - lo <= rtol |lo| (Sturm counts
/// at four points per pass).
#[inline(always)]
fn lambda_min_below<const K: usize>(diag: &[f64; D], off: &[f64; D], thr: f64, rtol: f64) -> Option<f64> {
    let mut e2 = [0.0; D];
    let mut emax = 0.0f64;
    for i in 0..K.saturating_sub(1) {
        e2[i] = off[i] * off[i];
        emax = emax.max(e2[i]);
    }
    let pivmin = f64::MIN_POSITIVE * emax.max(1.0);
    let count4 = |x: [f64; 4]| -> [u32; 4] {
        let mut q = [0.0; 4];
        let mut cnt = [0u32; 4];
        for j in 0..4 {
            q[j] = diag[0] - x[j];
        }
        for i in 0..K {
            if i > 0 {
                for j in 0..4 {
                    q[j] = diag[i] - x[j] - e2[i - 1] / q[j];
                }
            }
            for j in 0..4 {
                if q[j].abs() < pivmin {
                    q[j] = -pivmin;
                }
                cnt[j] += (q[j] < 0.0) as u32;
            }
        }
        cnt
    };
    if count4([thr; 4])[0] == 0 {
        return None;
    }
    // Gershgorin lower bound.
    let mut lo = f64::INFINITY;
    for i in 0..K {
        let mut r = 0.0;
        if i > 0 {
            r += off[i - 1].abs();
        }
        if i + 1 < K {
            r += off[i].abs();
        }
        lo = lo.min(diag[i] - r);
    }
    if !lo.is_finite() {
        return Some(lo);
    }
    let mut hi = thr;
    if !(lo < hi) {
        return Some(hi.min(lo));
    }
    for _ in 0..64 {
        if hi - lo <= rtol * lo.abs() {
            break;
        }
        let h = 0.2 * (hi - lo);
        let xs = [lo + h, lo + 2.0 * h, lo + 3.0 * h, lo + 4.0 * h];
        let cnt = count4(xs);
        let mut nlo = lo;
        let mut nhi = hi;
        for j in 0..4 {
            if cnt[j] == 0 {
                nlo = xs[j];
            } else {
                nhi = xs[j];
                break;
            }
        }
        if nlo == lo && nhi == hi {
            break;
        }
        lo = nlo;
        hi = nhi;
    }
    Some(lo)
}

/// Householder reduction of the symmetric matrix a (destroyed) to tridiagonal form, with
/// full-width row updates of the trailing block (the reflector and its image are zero in the
/// leading columns).
#[inline(always)]
fn tridiagonalize<const K: usize>(a: &mut Mat, diag: &mut [f64; D], off: &mut [f64; D]) {
    if K == 1 {
        diag[0] = a[0];
        return;
    }
    for k in 0..(K - 2) {
        let rk = *row(a, k);
        let mut sigma = 0.0;
        for i in (k + 2)..K {
            sigma += rk[i] * rk[i];
        }
        let x0 = rk[k + 1];
        diag[k] = rk[k];
        if sigma == 0.0 {
            off[k] = x0;
            continue;
        }
        let norm = (sigma + x0 * x0).sqrt();
        let alpha = if x0 > 0.0 { -norm } else { norm };
        let mut v = [0.0; D];
        for c in 0..K {
            v[c] = if c > k + 1 { rk[c] } else { 0.0 };
        }
        v[k + 1] = x0 - alpha;
        let beta = 2.0 / (sigma + v[k + 1] * v[k + 1]);
        // p = beta A v over the trailing block (A symmetric: A v = sum_j v_j A[j, :]).
        let mut p = [0.0; D];
        for j in (k + 1)..K {
            let vj = v[j];
            let aj = row(a, j);
            for c in 0..K {
                p[c] += vj * aj[c];
            }
        }
        let mut kk = 0.0;
        for c in 0..K {
            p[c] = if c > k { beta * p[c] } else { 0.0 };
            kk += v[c] * p[c];
        }
        kk *= 0.5 * beta;
        for c in 0..K {
            p[c] -= kk * v[c];
        }
        for i in (k + 1)..K {
            let (vi, pi) = (v[i], p[i]);
            let ai = row_mut(a, i);
            for c in 0..K {
                ai[c] -= vi * p[c] + pi * v[c];
            }
        }
        off[k] = alpha;
    }
    diag[K - 2] = a[(K - 2) * D + K - 2];
    diag[K - 1] = a[(K - 1) * D + K - 1];
    off[K - 2] = a[(K - 1) * D + K - 2];
}



/// Two Cholesky factorisations in lockstep (their latency chains overlap); results as
/// chol_axpy's for (m1 + a1 dm1, u1) and (m2 + a2 dm2, u2).
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn chol_axpy2<const K: usize>(m1: &Mat, dm1: &Mat, a1: f64, u1: &mut Mat, m2: &Mat, dm2: &Mat, a2: f64, u2: &mut Mat) -> (bool, bool) {
    for r in 0..K {
        let (mr, dr) = (row(m1, r), row(dm1, r));
        let ur = row_mut(u1, r);
        for c in 0..K {
            ur[c] = mr[c] + a1 * dr[c];
        }
        let (mr, dr) = (row(m2, r), row(dm2, r));
        let ur = row_mut(u2, r);
        for c in 0..K {
            ur[c] = mr[c] + a2 * dr[c];
        }
    }
    let (mut ok1, mut ok2) = (true, true);
    for j in 0..K {
        let r1 = *row(u1, j);
        let r2 = *row(u2, j);
        ok1 = ok1 && r1[j] > 0.0 && r1[j].is_finite();
        ok2 = ok2 && r2[j] > 0.0 && r2[j].is_finite();
        if !ok1 && !ok2 {
            return (false, false);
        }
        let d1 = if ok1 { r1[j].sqrt() } else { 1.0 };
        let d2 = if ok2 { r2[j].sqrt() } else { 1.0 };
        let (i1, i2) = (1.0 / d1, 1.0 / d2);
        let mut v1 = [0.0; D];
        let mut v2 = [0.0; D];
        for c in 0..K {
            v1[c] = if c > j { r1[c] * i1 } else { 0.0 };
            v2[c] = if c > j { r2[c] * i2 } else { 0.0 };
        }
        for i in (j + 1)..K {
            let f1 = v1[i];
            let ui = row_mut(u1, i);
            for c in 0..K {
                ui[c] -= f1 * v1[c];
            }
            let f2 = v2[i];
            let ui = row_mut(u2, i);
            for c in 0..K {
                ui[c] -= f2 * v2[c];
            }
        }
        v1[j] = d1;
        v2[j] = d2;
        *row_mut(u1, j) = v1;
        *row_mut(u2, j) = v2;
    }
    (ok1, ok2)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::lmi::{Vertex, MAX_VERTICES};
    use heapless::Vec as HVec;
    use nalgebra::{Matrix2, Matrix5, Matrix5x2, Vector5};

    fn data(nv: usize) -> ProblemData {
        let mut vertices: HVec<Vertex, MAX_VERTICES> = HVec::new();
        for j in 0..nv {
            let s = 1.0 + 0.1 * j as f64;
            let a = Matrix5::from_fn(|r, c| ((r * 5 + c) as f64 * 0.37 * s).sin() * 0.3 + if r == c { 0.8 } else { 0.0 });
            let b = Matrix5x2::from_fn(|r, c| ((r * 2 + c) as f64 * 0.91 + s).cos());
            vertices.push(Vertex { a, b }).unwrap();
        }
        ProblemData {
            e: Vector5::new(1.0, -2.0, 0.5, 0.25, -0.75),
            u_tilde_max: 3.0,
            vertices,
            q1_sqrt: Matrix5::from_fn(|r, c| if r == c { 1.0 + r as f64 } else { 0.1 }),
            r_sqrt: Matrix2::new(0.3, 0.05, 0.05, 0.2),
        }
    }

    fn pseudo_random_pd(d: usize, seed: u64) -> Mat {
        let mut st = seed;
        let mut rnd = || {
            st = st.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((st >> 11) as f64 / (1u64 << 53) as f64) - 0.5
        };
        let mut g = [0.0; DD];
        for k in 0..DD {
            g[k] = rnd();
        }
        let mut out = [0.0; DD];
        for r in 0..d {
            for c in 0..d {
                let mut s = 0.0;
                for k in 0..d {
                    s += g[r * D + k] * g[c * D + k];
                }
                out[r * D + c] = s + if r == c { 0.5 } else { 0.0 };
            }
        }
        out
    }

    fn inverse_of(m: &Mat, d: usize) -> Mat {
        let (mut u, mut ui, mut li, mut inv) = ([0.0; DD], [0.0; DD], [0.0; DD], [0.0; DD]);
        assert!(by_dim!(d, chol_axpy(m, &[0.0; DD], 0.0, &mut u)));
        by_dim!(d, upper_inverse(&u, &mut ui));
        by_dim!(d, transpose(&ui, &mut li));
        by_dim!(d, mul_upper_full(&ui, &li, &mut inv));
        inv
    }

    #[test]
    fn inverse_kernels() {
        for d in [D0, D1, D] {
            let m = pseudo_random_pd(d, 17 + d as u64);
            let inv = inverse_of(&m, d);
            let mut p = [0.0; DD];
            by_dim!(d, matmul(&m, &inv, &mut p));
            for r in 0..d {
                for c in 0..d {
                    let e = if r == c { 1.0 } else { 0.0 };
                    assert!((p[r * D + c] - e).abs() < 1e-9, "d {d} ({r},{c}) {}", p[r * D + c]);
                }
            }
        }
    }

    /// The rank-2 structure reproduces every F_i of the BlockLmi, and the structured Schur
    /// complement (generic and closed-form vertex versions) equals the brute-force
    /// tr(F_i Z F_j S^-1).
    #[test]
    fn structured_schur_matches_brute_force() {
        let d = data(2);
        let mut solver = IpmSolver::default();
        solver.setup(&d);
        let lmi = solver.lmi.clone().unwrap();
        for (b, blk) in solver.blocks.iter_mut().enumerate() {
            let dim = blk.dim;
            // F_i from the pairs.
            let mut fi = vec![[0.0; DD]; NV];
            for i in 0..NV {
                let (lo, hi) = blk.prange[i];
                for k in lo..hi {
                    let p = blk.pairs[k as usize];
                    for r in 0..dim {
                        for c in 0..dim {
                            fi[i][r * D + c] += p.w
                                * (blk.vecs[p.u as usize][r] * blk.vecs[p.v as usize][c]
                                    + blk.vecs[p.v as usize][r] * blk.vecs[p.u as usize][c]);
                        }
                    }
                }
                let mut e = [0.0; NV];
                e[i] = 1.0;
                let mut direct = [0.0; DD];
                IpmSolver::forward(&lmi, blk.geo(), &blk.f0, &blk.kj, &e, 0.0, &mut direct);
                for k in 0..DD {
                    assert!((direct[k] - fi[i][k]).abs() < 1e-12, "block {b} var {i}");
                }
            }
            blk.z = pseudo_random_pd(dim, 7 + b as u64);
            blk.s = pseudo_random_pd(dim, 99 + b as u64);
            blk.sinv = inverse_of(&blk.s, dim);
            let mut brute = [0.0; NV * NV];
            for i in 0..NV {
                let mut t1 = [0.0; DD];
                let mut t2 = [0.0; DD];
                by_dim!(dim, matmul(&fi[i], &blk.z, &mut t1));
                for j in 0..NV {
                    by_dim!(dim, matmul(&fi[j], &blk.sinv, &mut t2));
                    let mut tr = 0.0;
                    for r in 0..dim {
                        for c in 0..dim {
                            tr += t1[r * D + c] * t2[c * D + r];
                        }
                    }
                    brute[i * NV + j] += tr;
                }
            }
            let mut h = [0.0; NV * NV];
            IpmSolver::schur_block(blk, &mut h);
            let mut hv = [0.0; NV * NV];
            if blk.vertex {
                IpmSolver::gram_vertex(blk);
                IpmSolver::schur_vertex(blk, &mut hv);
            } else {
                IpmSolver::schur_small(blk, &mut hv);
            }
            for i in 0..NV {
                for j in 0..NV {
                    let (a, bb) = (h[i * NV + j], brute[i * NV + j]);
                    assert!((a - bb).abs() <= 1e-9 * (1.0 + bb.abs()), "block {b} H[{i},{j}] {a} vs {bb}");
                    let v = hv[i * NV + j];
                    assert!((v - bb).abs() <= 1e-9 * (1.0 + bb.abs()), "closed-form block {b} H[{i},{j}] {v} vs {bb}");
                }
            }
        }
    }

    /// The closed-form vertex forward map and adjoint equal the entry-list versions.
    #[test]
    fn vertex_forward_and_adjoint_match_entries() {
        let d = data(3);
        let mut solver = IpmSolver::default();
        solver.setup(&d);
        let lmi = solver.lmi.clone().unwrap();
        let mut x = [0.0; NV];
        for (i, v) in x.iter_mut().enumerate() {
            *v = ((i * 7 + 3) as f64 * 0.77).sin();
        }
        for blk in solver.blocks.iter().filter(|b| b.vertex) {
            let (mut a, mut b) = ([0.0; DD], [0.0; DD]);
            IpmSolver::forward_vertex(&blk.kj, &x, &mut a);
            IpmSolver::forward_entries(&lmi, blk.geo(), &blk.f0, &x, 1.0, &mut b);
            for k in 0..DD {
                assert!((a[k] - b[k]).abs() < 1e-12, "forward entry {k}: {} vs {}", a[k], b[k]);
            }
            let xm = pseudo_random_pd(D, 5);
            let (mut fa, mut fb) = ([0.0; NV], [0.0; NV]);
            IpmSolver::adjoint_vertex(&blk.kj, &xm, &mut fa);
            IpmSolver::adjoint_entries(&lmi, blk, &xm, &mut fb);
            for i in 0..NV {
                assert!((fa[i] - fb[i]).abs() < 1e-10 * (1.0 + fb[i].abs()), "adjoint {i}: {} vs {}", fa[i], fb[i]);
            }
        }
    }

    /// The arrow product skips only exact zeros of F(x) + c I.
    #[test]
    fn arrow_product_matches_full() {
        let d = data(1);
        let mut solver = IpmSolver::default();
        solver.setup(&d);
        let blk = &solver.blocks[2];
        let mut x = [0.0; NV];
        for (i, v) in x.iter_mut().enumerate() {
            *v = ((i * 5 + 1) as f64 * 0.61).cos();
        }
        let mut a = [0.0; DD];
        IpmSolver::forward_vertex(&blk.kj, &x, &mut a);
        for r in 0..D {
            a[r * D + r] -= 0.3;
        }
        let b = pseudo_random_pd(D, 9);
        let (mut full, mut arrow) = ([0.0; DD], [0.0; DD]);
        matmul::<D>(&a, &b, &mut full);
        matmul_arrow(&a, &b, &mut arrow);
        assert_eq!(full, arrow);
    }

    #[test]
    fn max_step_matches_definition() {
        let d = 17;
        let s = pseudo_random_pd(d, 3);
        let mut dm = pseudo_random_pd(d, 4);
        for k in 0..DD {
            dm[k] = -dm[k] + 0.3 * s[k];
        }
        let (mut u, mut l, mut t1, mut t2, mut t3) = ([0.0; DD], [0.0; DD], [0.0; DD], [0.0; DD], [0.0; DD]);
        assert!(chol_axpy::<17>(&s, &dm, 0.0, &mut u));
        let a = max_step::<17>(&s, &dm, &u, 1e6, 1e-9, &mut t1, &mut t2, &mut t3);
        assert!(a > 0.0 && a < 1e6);
        assert!(chol_axpy::<17>(&s, &dm, a * (1.0 - 1e-9), &mut l), "inside at {a}");
        assert!(!chol_axpy::<17>(&s, &dm, a * (1.0 + 1e-6), &mut l), "outside beyond {a}");
        // Coarse accuracy stays below the bound, within rtol.
        let coarse = max_step::<17>(&s, &dm, &u, 1e6, 1e-2, &mut t1, &mut t2, &mut t3);
        assert!(coarse <= a * (1.0 + 1e-9) && coarse >= a * (1.0 - 1.1e-2), "{coarse} vs {a}");
        assert_eq!(max_step::<17>(&s, &s, &u, 5.0, 1e-3, &mut t1, &mut t2, &mut t3), 5.0);
        // A cap below the bound is returned as is.
        assert_eq!(max_step::<17>(&s, &dm, &u, 0.5 * a, 1e-3, &mut t1, &mut t2, &mut t3), 0.5 * a);
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn kernel_bench_avx2() {
        use std::hint::black_box;
        let s = pseudo_random_pd(D, 3);
        let z = pseudo_random_pd(D, 4);
        let zero = [0.0; DD];
        let mut u = [0.0; DD];
        let mut u2 = [0.0; DD];
        let n = 200_000;
        let time = |name: &str, f: &mut dyn FnMut()| {
            for _ in 0..1000 {
                f();
            }
            let t0 = Instant::now();
            for _ in 0..n {
                f();
            }
            eprintln!("{name:28} {:8.1} ns", t0.elapsed().as_secs_f64() * 1e9 / n as f64);
        };
        time("chol_axpy", &mut || {
            black_box(chol_axpy::<D>(black_box(&s), &zero, 0.0, &mut u));
        });
        time("chol_axpy2 (S, Z)", &mut || {
            black_box(chol_axpy2::<D>(black_box(&s), &zero, 0.0, &mut u, black_box(&z), &zero, 0.0, &mut u2));
        });
        time("chol_axpy x2 (S, Z)", &mut || {
            black_box(chol_axpy::<D>(black_box(&s), &zero, 0.0, &mut u));
            black_box(chol_axpy::<D>(black_box(&z), &zero, 0.0, &mut u2));
        });
        let mut x = [0.0; DD];
        let mut l = [0.0; DD];
        let mut o = [0.0; DD];
        chol_axpy::<D>(&s, &zero, 0.0, &mut u);
        time("upper_inverse", &mut || {
            upper_inverse::<D>(black_box(&u), &mut x);
            black_box(&x);
        });
        transpose::<D>(&x, &mut l);
        time("mul_upper_full (X L)", &mut || {
            mul_upper_full::<D>(black_box(&x), &l, &mut o);
            black_box(&o);
        });
        time("mul_full_upper", &mut || {
            mul_full_upper::<D>(black_box(&s), &x, &mut o);
            black_box(&o);
        });
        time("matmul", &mut || {
            matmul::<D>(black_box(&s), &z, &mut o);
            black_box(&o);
        });
        let mut t = s;
        let mut diag = [0.0; D];
        let mut off = [0.0; D];
        time("tridiagonalize", &mut || {
            t = s;
            tridiagonalize::<D>(black_box(&mut t), &mut diag, &mut off);
            black_box(&diag);
        });
        let mut dm = pseudo_random_pd(D, 4);
        for k in 0..DD {
            dm[k] = -dm[k] + 0.3 * s[k];
        }
        let (mut w1, mut w2, mut w3) = ([0.0; DD], [0.0; DD], [0.0; DD]);
        time("max_step (binding)", &mut || {
            black_box(max_step::<D>(black_box(&s), &dm, &u, 1e6, 1e-3, &mut w1, &mut w2, &mut w3));
        });
    }

    /// Kernel timings: cargo test --release -p controller --lib kernel_bench -- --ignored --nocapture
    #[test]
    #[ignore]
    fn kernel_bench() {
        #[cfg(target_arch = "x86_64")]
        if std::is_x86_feature_detected!("avx2") {
            unsafe { kernel_bench_avx2() };
        }
    }
}
