//! The starting point of a run: cold, or warm from the previous solution.

use super::kernels::{chol_axpy, mdot};
use super::{IpmSolver, D, D0, D1, DD, NV};

impl IpmSolver {
    /// The cold start or, after a solved run with the same vertex count, the warm start;
    /// factors S and Z. False when a starting matrix is not positive definite. (Inlined, like
    /// everything the loop calls, so that `run_avx2` compiles it with AVX2.)
    #[inline(always)]
    pub(super) fn set_start(&mut self) -> bool {
        self.theta = 1.0;
        if self.settings.warm_start && self.warm_valid {
            self.warm_start();
        } else {
            self.cold_start();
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

    /// Warm start (after Skajaa, Andersen and Ye, "Warmstarting the homogeneous and self-dual
    /// interior point method", 2013): the previous solution mixed with the cold start,
    /// x = w x̄, Z = w Z̄ + (1 - w) I; S = F(x) + F0 + shift I for the new data with the
    /// smallest shift >= 1 - w (doubling) that makes it positive definite, so the primal
    /// residual stays a multiple of the identity; tau = 1, kappa = <S, Z> / n.
    #[inline(always)]
    fn warm_start(&mut self) {
        let lmi = self.lmi.as_ref().expect("set up");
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
    }

    /// Cold start: x = 0, S = I, Z = zeta I (zeta = start_dual_scale), tau = 1,
    /// kappa = sqrt(zeta).
    #[inline(always)]
    fn cold_start(&mut self) {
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
}
