//! The problem's structure: workspaces for a vertex count, and per data the dense F0, the
//! structure vectors and the rank-2 terms of every coefficient matrix.

use super::blocks::{vix, Block, Pair};
use super::kernels::mdot;
use super::{IpmSolver, D, D0, D1, DD, MAXV, NV};
use crate::problem::{BlockLmi, ConstEntry, ProblemData, Vertex, GAMMA, M, N};

impl IpmSolver {
    /// Allocates the workspaces for `data`'s vertex count.
    pub(super) fn setup(&mut self, data: &ProblemData) {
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
    pub(super) fn build_structure(&mut self, data: &ProblemData) {
        let lmi = self.lmi.as_ref().expect("set up");
        let mut nf0 = 0.0;
        for (b, blk) in self.blocks.iter_mut().enumerate() {
            blk.set_f0(lmi);
            nf0 += by_dim!(blk.dim, mdot(&blk.f0, &blk.f0));
            let mut terms = Terms { pairs: [Pair { u: 0, v: 0, w: 0.0 }; 4 * NV], prange: [(0, 0); NV], np: 0 };
            if b < 2 {
                blk.small_structure(b, &mut terms);
            } else {
                blk.vertex_structure(data, &data.vertices[b - 2], &mut terms);
            }
            blk.set_terms(&terms);
        }
        self.norm_f0 = nf0.sqrt();
    }
}

/// The rank-2 terms of every coefficient matrix of a block, as they are listed.
struct Terms {
    pairs: [Pair; 4 * NV],
    prange: [(u16, u16); NV],
    np: usize,
}

impl Terms {
    /// F_var = sum over `list` of w (u v' + v u') (structure-vector indices u, v).
    fn push(&mut self, var: usize, list: &[(usize, usize, f64)]) {
        self.prange[var].0 = self.np as u16;
        for &(u, v, w) in list {
            self.pairs[self.np] = Pair { u: u as u8, v: v as u8, w };
            self.np += 1;
        }
        self.prange[var].1 = self.np as u16;
    }
}

fn unit(k: usize) -> [f64; D] {
    let mut v = [0.0; D];
    v[k] = 1.0;
    v
}

impl Block {
    /// The dense F0 from the constant entries.
    fn set_f0(&mut self, lmi: &BlockLmi) {
        self.f0 = [0.0; DD];
        self.has_f0 = self.c_hi > self.c_lo;
        for k in self.c_lo..self.c_hi {
            let e: ConstEntry = lmi.const_entries[k];
            let v = lmi.const_values[k];
            let (r, c) = (e.row as usize, e.col as usize);
            self.f0[r * D + c] += v;
            if r != c {
                self.f0[c * D + r] += v;
            }
        }
    }

    /// Block 0 ([[1, e'], [e, Q]]) or 1 ([[u~^2 I, Y], [Y', Q]]): the Q rows P and, in block
    /// 1, Y's rows J1 as unit vectors; F_Qij = s_ij (P_i P_j' + P_j P_i') (s_ii = 1/2, else 1)
    /// and F_Yrc = J1_r P_c' + P_c J1_r'.
    fn small_structure(&mut self, b: usize, terms: &mut Terms) {
        let off = if b == 0 { 1 } else { M };
        self.nvec = if b == 0 { N } else { N + M };
        for a in 0..N {
            let v = unit(off + a);
            self.set_vec(vix::P + a, &v);
        }
        if b == 1 {
            for r in 0..M {
                let v = unit(r);
                self.set_vec(vix::J1 + r, &v);
            }
        }
        for j in 0..N {
            for i in 0..=j {
                let var = crate::problem::q_index(i, j);
                if i == j {
                    terms.push(var, &[(vix::P + i, vix::P + i, 0.5)]);
                } else {
                    terms.push(var, &[(vix::P + i, vix::P + j, 1.0)]);
                }
            }
        }
        if b == 1 {
            for c in 0..N {
                for r in 0..M {
                    terms.push(crate::problem::y_index(r, c), &[(vix::J1 + r, vix::P + c, 1.0)]);
                }
            }
        }
    }

    /// A vertex block: the 17 unit vectors, K = [0; A; Q1^1/2; 0] and J = [0; B; 0; R^1/2]
    /// (and [K | J] below the first five rows), and the terms of F_Q, F_Y and F_gamma.
    fn vertex_structure(&mut self, data: &ProblemData, vx: &Vertex, terms: &mut Terms) {
        self.nvec = MAXV;
        for k in 0..D {
            let v = unit(k);
            self.set_vec(k, &v);
        }
        for a in 0..N {
            // K = E1 A + E2 Q1^1/2, column a.
            let mut k = [0.0; D];
            for r in 0..N {
                k[N + r] = vx.a[(r, a)];
                k[2 * N + r] = data.q1_sqrt[(r, a)];
            }
            self.set_vec(vix::K + a, &k);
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
            self.set_vec(vix::J + rr, &j);
        }
        for r in 0..(2 * N + M) {
            for a in 0..N {
                self.kj[r][a] = self.vecs[vix::K + a][N + r];
            }
            for rr in 0..M {
                self.kj[r][N + rr] = self.vecs[vix::J + rr][N + r];
            }
        }
        // Q-terms: E0 Q E0' + E1 Q E1' + K Q E0' + E0 Q K'.
        for j in 0..N {
            for i in 0..=j {
                let var = crate::problem::q_index(i, j);
                if i == j {
                    terms.push(var, &[(vix::E0 + i, vix::E0 + i, 0.5), (vix::E1 + i, vix::E1 + i, 0.5), (vix::K + i, vix::E0 + i, 1.0)]);
                } else {
                    terms.push(
                        var,
                        &[
                            (vix::E0 + i, vix::E0 + j, 1.0),
                            (vix::E1 + i, vix::E1 + j, 1.0),
                            (vix::K + i, vix::E0 + j, 1.0),
                            (vix::K + j, vix::E0 + i, 1.0),
                        ],
                    );
                }
            }
        }
        // Y-terms: J Y E0' + E0 Y' J'.
        for c in 0..N {
            for r in 0..M {
                terms.push(crate::problem::y_index(r, c), &[(vix::J + r, vix::E0 + c, 1.0)]);
            }
        }
        let mut g = [(0usize, 0usize, 0.0f64); N + M];
        for (m, gm) in g.iter_mut().enumerate() {
            *gm = (vix::DG + m, vix::DG + m, 0.5);
        }
        terms.push(GAMMA, &g);
    }

    /// Installs the terms and the list of variables that have any in this block.
    fn set_terms(&mut self, terms: &Terms) {
        self.pairs = terms.pairs;
        self.prange = terms.prange;
        self.nvars = 0;
        for var in 0..NV {
            if terms.prange[var].1 > terms.prange[var].0 {
                self.vars[self.nvars] = var as u8;
                self.nvars += 1;
            }
        }
    }
}
