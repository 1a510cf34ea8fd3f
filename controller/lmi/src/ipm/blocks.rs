//! Per-block structure and workspace.

use super::{D, DD, M, MAXV, Mat, N, NV};

/// One symmetric rank-2 term w (u v' + v u') of a coefficient matrix, u, v block vectors
/// (the generic structure; the solver uses the closed forms derived from it, the tests check
/// them against it).
#[derive(Debug, Clone, Copy)]
#[cfg_attr(not(test), allow(dead_code))]
pub(super) struct Pair {
    pub(super) u: u8,
    pub(super) v: u8,
    pub(super) w: f64,
}

/// Per-block structure and workspace.
#[derive(Clone)]
pub(super) struct Block {
    pub(super) dim: usize,
    /// A vertex block (structure vectors as in [`vix`], no constant term).
    pub(super) vertex: bool,
    /// Ranges of this block's coefficient and constant entries in the BlockLmi lists.
    pub(super) e_lo: usize,
    pub(super) e_hi: usize,
    pub(super) c_lo: usize,
    pub(super) c_hi: usize,
    /// Structure vectors (dense, length dim) and their non-zero rows.
    pub(super) nvec: usize,
    pub(super) vecs: [[f64; D]; MAXV],
    pub(super) vnz: [[u8; D]; MAXV],
    pub(super) vnnz: [u8; MAXV],
    /// Rank-2 terms of F_i: pairs[prange[i].0 .. prange[i].1].
    pub(super) pairs: [Pair; 4 * NV],
    pub(super) prange: [(u16, u16); NV],
    /// Variables with at least one term in this block.
    pub(super) vars: [u8; NV],
    pub(super) nvars: usize,
    /// Dense constant F0.
    pub(super) f0: Mat,
    pub(super) has_f0: bool,
    /// Vertex blocks: [K | J] below the first five rows.
    pub(super) kj: Kj,
    /// Primal residual of the starting point (the residual is theta * rz0), a multiple
    /// `rz0_iso` of the identity when that is finite, and ||rz0||_F^2.
    pub(super) rz0: Mat,
    pub(super) rz0_iso: f64,
    pub(super) rz0_n2: f64,
    // Iterates, upper Cholesky factors (S = us' us), S^-1 and its factors.
    pub(super) s: Mat,
    pub(super) z: Mat,
    pub(super) s_best: Mat,
    pub(super) z_best: Mat,
    pub(super) us: Mat,
    pub(super) uz: Mat,
    /// Factors of the trial point of the step (become us, uz when it is accepted).
    pub(super) us_t: Mat,
    pub(super) uz_t: Mat,
    /// U_Z^-1 and its transpose, valid for this iteration when zinv_valid.
    pub(super) uzinv: Mat,
    pub(super) lzinv: Mat,
    pub(super) zinv_valid: bool,
    pub(super) usinv: Mat,
    pub(super) lsinv: Mat,
    pub(super) sinv: Mat,
    // Per-iteration matrices.
    pub(super) wrz: Mat,
    pub(super) wf0: Mat,
    pub(super) r0: Mat,
    pub(super) dsa: Mat,
    pub(super) dza: Mat,
    pub(super) ta: Mat,
    pub(super) ds: Mat,
    pub(super) dz: Mat,
    pub(super) rzc: Mat,
    pub(super) t1: Mat,
    pub(super) t2: Mat,
    pub(super) t3: Mat,
    pub(super) zv: [[f64; D]; MAXV],
    pub(super) sv: [[f64; D]; MAXV],
    pub(super) gz: [[f64; MAXV]; MAXV],
    pub(super) gs: [[f64; MAXV]; MAXV],
}

/// What `forward` needs of a block.
#[derive(Debug, Clone, Copy)]
pub(super) struct Geo {
    pub(super) dim: usize,
    pub(super) e_lo: usize,
    pub(super) e_hi: usize,
    pub(super) has_f0: bool,
    pub(super) vertex: bool,
}

/// Rows 5..17 of a vertex block's injections [K | J] (K = [0; A; Q1^1/2; 0],
/// J = [0; B; 0; R^1/2]): the lower-left 12 x 5 block of F(x) is [K | J] [Q; Y].
pub(super) type Kj = [[f64; N + M]; 2 * N + M];

impl Block {
    pub(super) fn geo(&self) -> Geo {
        Geo { dim: self.dim, e_lo: self.e_lo, e_hi: self.e_hi, has_f0: self.has_f0, vertex: self.vertex }
    }

    pub(super) fn new(dim: usize, vertex: bool) -> Box<Block> {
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

    pub(super) fn set_vec(&mut self, k: usize, v: &[f64; D]) {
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
}

/// Structure-vector indices of the blocks (see `build_structure`).
pub(super) mod vix {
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

