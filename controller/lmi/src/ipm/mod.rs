//! A structure-exploiting primal-dual interior-point solver for the LMI family of
//! [`crate::problem`].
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
//! - `MaxIterations`, `MaxTime`, `NumericalError` (Cholesky failure, NaN or infinity
//!   anywhere). The time limit bounds the solve: before each iteration the run stops if the
//!   time used plus its longest iteration so far would reach the limit (an iteration is
//!   about a tenth of a solve, so stopping after the limit would overrun it by that much).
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
//!
//! # Reading order
//! - `solver.rs`: [`IpmSolver`], its state and `solve` (set-up, run, the cold repeat);
//!   `settings.rs`, `info.rs`: [`IpmSettings`], [`IpmInfo`] with [`IpmPhaseTimes`].
//! - `iterate.rs`: the loop, one iteration as named phases; `termination.rs`: the residuals,
//!   the tolerances they are held against and every exit, a named `Exit`.
//! - The phases: `start.rs` (cold and warm start), `schur.rs` (the Schur complement's
//!   assembly, factorisation and solves), `direction.rs` (tau-row elimination, affine and
//!   combined directions, centring), `step.rs` (step lengths and the exact bound).
//! - What they stand on: `structure.rs` (the problem's structure vectors and rank-2 terms),
//!   `blocks.rs` (the per-block workspace), `maps.rs` (F, F* and F0 per block),
//!   `kernels.rs` (the dense kernels); `bench.rs` times the kernels for `controller bench`.

use crate::problem::{M, N, N_VARS, VERTEX_BLOCK_DIM};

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

mod bench;
pub use bench::kernel_timings;
mod blocks;
mod direction;
mod info;
mod iterate;
mod kernels;
mod maps;
mod schur;
mod settings;
mod solver;
mod start;
mod step;
mod structure;
mod termination;
#[cfg(test)]
mod tests;

pub use info::{IpmInfo, IpmPhaseTimes};
pub use settings::IpmSettings;
pub use solver::IpmSolver;
