//! The Newton directions of the embedding: the tau row eliminated through two Schur solves,
//! the affine (predictor) direction, Mehrotra's centring, and the combined (corrector)
//! direction with its refinement against the full Newton system.

use super::blocks::Block;
use super::termination::Residuals;
use super::kernels::*;
use super::schur::SchurRhs;
use super::{IpmSolver, D, D0, D1, Mat, NV};
use crate::problem::BlockLmi;

/// The refinement of the combined direction is skipped when its Newton residuals are below
/// this fraction of the residual reduction eta * |r| the step aims for.
const REFINE_SKIP: f64 = 1e-6;

/// The tau row of the Newton system, eliminated: w1 = H^-1 c, w2 = H^-1 g, u = w1 + w2 and
/// the denominator of dtau.
pub(super) struct TauRow {
    w1: [f64; NV],
    w2: [f64; NV],
    u: [f64; NV],
    den: f64,
}

/// The affine direction's tau and kappa components (its dS, dZ and dS S^-1 are in the
/// blocks: `dsa`, `dza`, `ta`).
pub(super) struct Affine {
    pub(super) dtau: f64,
    pub(super) dkappa: f64,
}

/// Mehrotra's centring sigma = (mu_aff / mu)^3 and eta = 1 - sigma.
pub(super) struct Centring {
    pub(super) sigma: f64,
    pub(super) eta: f64,
}

/// The combined direction (its dS and dZ are in the blocks: `ds`, `dz`).
pub(super) struct Direction {
    pub(super) dx: [f64; NV],
    pub(super) dtau: f64,
    pub(super) dkappa: f64,
    /// The fraction 1 - sigma of the residuals the step aims to remove.
    pub(super) eta: f64,
}

impl Block {
    /// dS = F(dx) + F0 dtau - rz_scale rz0 into `dsa` (affine) or `ds`, and dS S^-1 into `ta`
    /// (affine) or `t1` (with the arrow product where dS has F's sparsity).
    #[inline(always)]
    fn primal_direction(&mut self, lmi: &BlockLmi, dx: &[f64; NV], dtau: f64, rz_scale: f64, affine: bool) {
        let (d, g, arrow) = (self.dim, self.geo(), self.vertex && self.rz0_iso.is_finite());
        let (ds, dss): (&mut Mat, &mut Mat) = if affine { (&mut self.dsa, &mut self.ta) } else { (&mut self.ds, &mut self.t1) };
        IpmSolver::forward(lmi, g, &self.f0, &self.kj, dx, dtau, ds);
        IpmSolver::sub_rz0(d, self.rz0_iso, &self.rz0, rz_scale, ds);
        if arrow {
            matmul_arrow(ds, &self.sinv, dss);
        } else {
            by_dim!(d, matmul(ds, &self.sinv, dss));
        }
    }
}

impl IpmSolver {
    /// Eliminates the tau row: w1, w2 by two refined Schur solves and
    /// den = (c - g)' H^-1 (c + g) + kappa / tau + h0
    ///     = c'H^-1 c + (h0 - g'H^-1 g) + kappa / tau, where h0 - g'H^-1 g >= 0 is the
    /// W-norm of F0's component outside the range of F, computed without cancellation
    /// as sum_b <R0_b, W_b(R0_b)> = sum_b ||U_Z R0_b U_S^-1||_F^2, R0 = F0 - F(w2)
    /// formed densely (the forward map's entries cancel far less than the adjoint's
    /// products w2_i <F_i, .>, so every term involving w2 goes through R0).
    #[inline(always)]
    pub(super) fn eliminate_tau_row(&mut self, rhs: &SchurRhs) -> TauRow {
        let mut w1 = [0.0; NV];
        let mut w2 = [0.0; NV];
        self.schur_solve_refined(&self.c, &mut w1);
        self.schur_solve_refined(&rhs.g, &mut w2);
        let mut u = [0.0; NV];
        let mut mw2 = [0.0; NV];
        for i in 0..NV {
            u[i] = w1[i] + w2[i];
            mw2[i] = -w2[i];
        }
        let lmi = self.lmi.as_ref().expect("set up");
        let mut q0 = 0.0;
        for blk in self.blocks.iter_mut() {
            let d = blk.dim;
            Self::forward(lmi, blk.geo(), &blk.f0, &blk.kj, &mw2, 1.0, &mut blk.r0);
            by_dim!(d, mul_upper_full(&blk.uz, &blk.r0, &mut blk.t1));
            by_dim!(d, matmul(&blk.t1, &blk.usinv, &mut blk.t2));
            q0 += by_dim!(d, mdot(&blk.t2, &blk.t2));
        }
        let den = dotv(&self.c, &w1) + q0.max(0.0) + self.kappa / self.tau;
        TauRow { w1, w2, u, den }
    }

    /// The affine direction: R_Z = -Z, R_tau = -tau kappa, eta = 1, so
    /// b1 = F*(R_Z) + eta (a1 + rx) with F*(-Z) = -fz; then dS = F(dx) + F0 dtau - eta rz and
    /// dZ = R_Z - sym(Z dS S^-1), with ta = dS S^-1 kept for the corrector.
    #[inline(always)]
    pub(super) fn affine_direction(&mut self, r: &Residuals, rhs: &SchurRhs, t: &TauRow) -> Affine {
        let (tau, kappa, theta) = (self.tau, self.kappa, self.theta);
        let mut b1 = [0.0; NV];
        for i in 0..NV {
            b1[i] = -r.fz[i] + rhs.a1[i] + r.rx[i];
        }
        let mut extra = r.rtau - kappa - dotv(&t.w2, &r.rx);
        for blk in self.blocks.iter() {
            extra += by_dim!(blk.dim, mdot_diff(&blk.r0, &blk.wrz, &blk.z));
        }
        let mut dxa = [0.0; NV];
        let dtau_a = self.direction2(&b1, extra, t, &mut dxa);
        let dkappa_a = (-tau * kappa - kappa * dtau_a) / tau;
        let lmi = self.lmi.as_ref().expect("set up");
        for blk in self.blocks.iter_mut() {
            let d = blk.dim;
            blk.primal_direction(lmi, &dxa, dtau_a, theta, true);
            by_dim!(d, matmul(&blk.z, &blk.ta, &mut blk.t1));
            by_dim!(d, neg_sub_sym(&blk.z, &blk.t1, &mut blk.dza));
        }
        Affine { dtau: dtau_a, dkappa: dkappa_a }
    }

    /// sigma from mu after the affine step of length `alpha`.
    #[inline(always)]
    pub(super) fn centring(&self, r: &Residuals, a: &Affine, alpha: f64, degree: f64) -> Centring {
        let mut mua = (self.tau + alpha * a.dtau) * (self.kappa + alpha * a.dkappa);
        for blk in self.blocks.iter() {
            mua += by_dim!(blk.dim, mdot_step(&blk.s, &blk.dsa, &blk.z, &blk.dza, alpha));
        }
        mua /= degree;
        let sigma = (mua / r.mu).clamp(0.0, 1.0).powi(3);
        Centring { sigma, eta: 1.0 - sigma }
    }

    /// The combined direction: R_Z = sigma mu S^-1 - Z - sym(dZa dSa S^-1),
    /// R_tau = sigma mu - tau kappa - dtau_a dkappa_a; then one step of iterative refinement
    /// against the full (unreduced) Newton system: the residuals of the dual row and the tau
    /// row at the computed direction are fed back through the same factorisation.
    #[inline(always)]
    pub(super) fn combined_direction(&mut self, r: &Residuals, rhs: &SchurRhs, t: &TauRow, a: &Affine, c: &Centring) -> Direction {
        let (tau, kappa, theta) = (self.tau, self.kappa, self.theta);
        let (sigma, eta) = (c.sigma, c.eta);
        let lmi = self.lmi.as_ref().expect("set up");
        let mut frz = [0.0; NV];
        let mut extra_r0 = 0.0;
        for blk in self.blocks.iter_mut() {
            let d = blk.dim;
            by_dim!(d, matmul(&blk.dza, &blk.ta, &mut blk.t1));
            by_dim!(d, combined_rhs(&blk.sinv, sigma * r.mu, &blk.z, &blk.t1, &mut blk.rzc));
            Self::adjoint_add(lmi, blk, &blk.rzc, &mut frz);
            extra_r0 += by_dim!(d, mdot_comb(&blk.r0, &blk.rzc, eta, &blk.wrz));
        }
        let rtau_c = sigma * r.mu - tau * kappa - a.dtau * a.dkappa;
        let mut b1 = [0.0; NV];
        for i in 0..NV {
            b1[i] = frz[i] + eta * (rhs.a1[i] + r.rx[i]);
        }
        let extra = eta * r.rtau + rtau_c / tau - eta * dotv(&t.w2, &r.rx) + extra_r0;
        let mut dx = [0.0; NV];
        let mut dtau = self.direction2(&b1, extra, t, &mut dx);
        let mut dkappa = 0.0;
        let refine = self.settings.refine;
        for pass in 0..2 {
            dkappa = (rtau_c - kappa * dtau) / tau;
            let with_residual = pass == 0 && refine;
            let (mut rho1, f0dz) = self.dual_direction(&dx, dtau, eta * theta, with_residual);
            if !with_residual {
                break;
            }
            let mut cdx = 0.0;
            for i in 0..NV {
                rho1[i] += -self.c[i] * dtau + eta * r.rx[i];
                cdx += self.c[i] * dx[i];
            }
            let rho3 = dkappa + cdx + f0dz + eta * r.rtau;
            // Skip the correction (and the recomputation of dS, dZ) when the residuals
            // are negligible against the reduction the step aims for (early iterations:
            // rounding level).
            if norm2(&rho1) <= REFINE_SKIP * eta * r.nrx && rho3.abs() <= REFINE_SKIP * eta * r.rtau.abs() {
                break;
            }
            let mut ddx = [0.0; NV];
            let ddtau = self.direction2(&rho1, rho3 - dotv(&t.w2, &rho1), t, &mut ddx);
            for i in 0..NV {
                dx[i] += ddx[i];
            }
            dtau += ddtau;
        }
        Direction { dx, dtau, dkappa, eta }
    }

    /// dS (into `ds`) and dZ = R_Z - sym(Z dS S^-1) (into `dz`) of the combined direction
    /// (dx, dtau); with `with_residual`, F*(dZ) and <F0, dZ> for the refinement (else zeros).
    #[inline(always)]
    fn dual_direction(&mut self, dx: &[f64; NV], dtau: f64, rz_scale: f64, with_residual: bool) -> ([f64; NV], f64) {
        let lmi = self.lmi.as_ref().expect("set up");
        let mut rho1 = [0.0; NV];
        let mut f0dz = 0.0;
        for blk in self.blocks.iter_mut() {
            let d = blk.dim;
            blk.primal_direction(lmi, dx, dtau, rz_scale, false);
            by_dim!(d, matmul(&blk.z, &blk.t1, &mut blk.t2));
            by_dim!(d, sub_sym(&blk.rzc, &blk.t2, &mut blk.dz));
            if with_residual {
                Self::adjoint_add(lmi, blk, &blk.dz, &mut rho1);
                f0dz += Self::f0_dot(blk, &blk.dz);
            }
        }
        (rho1, f0dz)
    }

    /// Solves the embedded Newton system for (dx, dtau) in the cancellation-free form
    /// dtau = (c'H^-1 b1 + extra) / den, dx = H^-1 b1 - u dtau, where `extra` collects the
    /// remaining terms of the tau row (computed through R0 = F0 - F(H^-1 g)).
    #[inline(always)]
    fn direction2(&self, b1: &[f64; NV], extra: f64, t: &TauRow, dx: &mut [f64; NV]) -> f64 {
        let mut hb = [0.0; NV];
        self.schur_solve_refined(b1, &mut hb);
        // c'H^-1 b1 = w1' b1 (H symmetric).
        let dtau = (dotv(&t.w1, b1) + extra) / t.den;
        for i in 0..NV {
            dx[i] = hb[i] - t.u[i] * dtau;
        }
        dtau
    }
}
