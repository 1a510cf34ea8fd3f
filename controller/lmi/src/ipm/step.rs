//! Step lengths: the affine step (it only sets the centring) and the combined step with its
//! screening factorisations; a matrix's exact bound from the smallest eigenvalue of
//! L^-1 dM L^-T (Householder tridiagonalisation and Sturm multisection).

use super::blocks::Block;
use super::direction::{Affine, Direction};
use super::termination::Exit;
use super::kernels::*;
use super::{IpmSolver, Mat, D, D0, D1, DD, NV};

/// The combined step: its length, whether a trial point was accepted, and the trial x (the
/// blocks hold the trial S in `t1` and the factors of S and Z in `us_t`, `uz_t`).
pub(super) struct Step {
    pub(super) alpha: f64,
    pub(super) accepted: bool,
    pub(super) x: [f64; NV],
}

impl IpmSolver {
    /// The affine step only sets sigma: it is taken from tau, kappa and the matrix that
    /// limited the last step, without screening the others (an overestimate there only makes
    /// sigma smaller; the combined step is fully safeguarded).
    #[inline(always)]
    pub(super) fn affine_step_length(&mut self, a: &Affine) -> f64 {
        let alpha = self.tau_kappa_bound(1.0, a.dtau, a.dkappa);
        let b = self.last_binding();
        alpha.min(self.blocks[b / 2].max_step(b % 2 == 1, true, alpha, 1e-2))
    }

    /// The combined step: the exact bound of the matrix that limited the last step, then all
    /// blocks factored at the fraction max_step_fraction of it; these factorisations screen
    /// the other matrices and are the next iteration's factors. A matrix that fails gets its
    /// exact bound and the step is repeated (or, when that bound says the point is inside,
    /// which can happen when Z or S is very ill-conditioned, shrunk by 0.7).
    #[inline(always)]
    pub(super) fn step_length(&mut self, dir: &Direction) -> Result<Step, Exit> {
        let frac = self.settings.max_step_fraction;
        let mut amax = self.tau_kappa_bound(1.0 / frac, dir.dtau, dir.dkappa);
        let mut bind = self.last_binding();
        amax = amax.min(self.blocks[bind / 2].max_step(bind % 2 == 1, false, amax, 1e-3));
        if !amax.is_finite() {
            return Err(Exit::NonFinite);
        }
        let mut alpha = 0.0;
        let mut accepted = false;
        let mut xt = [0.0; NV];
        for _ in 0..30 {
            alpha = (frac * amax).min(1.0);
            let taut = self.tau + alpha * dir.dtau;
            match self.factor_trial_point(alpha, taut, dir, &mut xt) {
                None if taut > 0.0 && self.kappa + alpha * dir.dkappa > 0.0 => {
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
        Ok(Step { alpha, accepted, x: xt })
    }

    /// The largest step up to `cap` keeping tau and kappa positive.
    #[inline(always)]
    fn tau_kappa_bound(&self, cap: f64, dtau: f64, dkappa: f64) -> f64 {
        let mut alpha = cap;
        if dtau < 0.0 {
            alpha = alpha.min(-self.tau / dtau);
        }
        if dkappa < 0.0 {
            alpha = alpha.min(-self.kappa / dkappa);
        }
        alpha
    }

    /// The matrix that limited the last step (2 * block + 1 for Z), the first S after a
    /// re-set-up.
    #[inline(always)]
    fn last_binding(&self) -> usize {
        let nmat = 2 * self.blocks.len();
        if self.bind < nmat {
            self.bind
        } else {
            0
        }
    }

    /// Forms the trial point of step alpha (x into `xt`, S into each block's `t1`) and factors
    /// S and Z block by block; the first matrix that is not positive definite, as
    /// 2 * block + (0 for S, 1 for Z). The new S is formed as F(x) + F0 tau + theta rz0 from
    /// the new (x, tau, theta), not as S + alpha dS, so that S - F(x) - F0 tau = theta rz0
    /// holds to rounding at the current scale (rounding drift from early, larger iterates
    /// would otherwise dominate the residual once tau is small).
    #[inline(always)]
    fn factor_trial_point(&mut self, alpha: f64, taut: f64, dir: &Direction, xt: &mut [f64; NV]) -> Option<usize> {
        let thetat = self.theta * (1.0 - alpha * dir.eta);
        for i in 0..NV {
            xt[i] = self.x[i] + alpha * dir.dx[i];
        }
        let lmi = self.lmi.as_ref().expect("set up");
        for (b, blk) in self.blocks.iter_mut().enumerate() {
            let d = blk.dim;
            Self::forward(lmi, blk.geo(), &blk.f0, &blk.kj, xt, taut, &mut blk.t1);
            Self::sub_rz0(d, blk.rz0_iso, &blk.rz0, -thetat, &mut blk.t1);
            let (ok_s, ok_z) = by_dim!(d, chol_axpy2(&blk.t1, &blk.ds, 0.0, &mut blk.us_t, &blk.z, &blk.dz, alpha, &mut blk.uz_t));
            if !ok_s {
                return Some(2 * b);
            }
            if !ok_z {
                return Some(2 * b + 1);
            }
        }
        None
    }
}

impl Block {
    /// Largest step in [0, cap] keeping S + a dS (or Z + a dZ) positive definite: one
    /// Cholesky factorisation at cap settles the common case that the matrix does not limit
    /// the step, else `exact_step`.
    #[inline(always)]
    pub(super) fn max_step(&mut self, z_side: bool, affine: bool, cap: f64, rtol: f64) -> f64 {
        if !(cap > 0.0) {
            return cap.max(0.0);
        }
        let m = if z_side { &self.z } else { &self.s };
        let dm = direction_of(&self.dsa, &self.dza, &self.ds, &self.dz, z_side, affine);
        if by_dim!(self.dim, chol_axpy(m, dm, cap, &mut self.t1)) {
            return cap;
        }
        self.exact_step(z_side, affine, cap, rtol)
    }

    /// The bound of `max_step` from the eigenvalues of L^-1 dM L^-T (the inverse factors of
    /// S are the iteration's, those of Z are formed once per iteration on demand).
    #[inline(always)]
    pub(super) fn exact_step(&mut self, z_side: bool, affine: bool, cap: f64, rtol: f64) -> f64 {
        if z_side && !self.zinv_valid {
            by_dim!(self.dim, upper_inverse(&self.uz, &mut self.uzinv));
            by_dim!(self.dim, transpose(&self.uzinv, &mut self.lzinv));
            self.zinv_valid = true;
        }
        let (ui, li) = if z_side { (&self.uzinv, &self.lzinv) } else { (&self.usinv, &self.lsinv) };
        let dm = direction_of(&self.dsa, &self.dza, &self.ds, &self.dz, z_side, affine);
        by_dim!(self.dim, exact_bound(li, dm, ui, cap, rtol, &mut self.t2, &mut self.t3))
    }
}

/// The direction of S (or, `z_side`, of Z) of the affine or the combined step.
#[inline(always)]
fn direction_of<'a>(dsa: &'a Mat, dza: &'a Mat, ds: &'a Mat, dz: &'a Mat, z_side: bool, affine: bool) -> &'a Mat {
    match (z_side, affine) {
        (false, true) => dsa,
        (true, true) => dza,
        (false, false) => ds,
        (true, false) => dz,
    }
}

/// Largest alpha in [0, cap] with M + alpha dM PSD, given L^-1 (li) and L^-T (ui) for
/// M = L L': 1 / max(0, -lambda_min(L^-1 dM L^-T)), to relative accuracy rtol and never
/// above the true bound.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn exact_bound<const K: usize>(li: &Mat, dm: &Mat, ui: &Mat, cap: f64, rtol: f64, w1: &mut Mat, w2: &mut Mat) -> f64 {
    mul_lower_full::<K>(li, dm, w1);
    matmul::<K>(w1, ui, w2);
    let mut diag = [0.0; D];
    let mut off = [0.0; D];
    tridiagonalize::<K>(w2, &mut diag, &mut off);
    match lambda_min_below::<K>(&diag, &off, -1.0 / cap, rtol) {
        None => cap,
        Some(lo) if lo < 0.0 && lo.is_finite() => (-1.0 / lo).min(cap).max(0.0),
        Some(_) => 0.0,
    }
}

/// `Block::max_step` for a matrix with upper factor u (tests and the kernel timings).
#[allow(clippy::too_many_arguments)]
pub(super) fn max_step<const K: usize>(m: &Mat, dm: &Mat, u: &Mat, cap: f64, rtol: f64, w1: &mut Mat, w2: &mut Mat, w3: &mut Mat) -> f64 {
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
pub(super) fn tridiagonalize<const K: usize>(a: &mut Mat, diag: &mut [f64; D], off: &mut [f64; D]) {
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
            add_row::<K>(&mut p, v[j], row(a, j));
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
