//! The Schur complement H_ij = sum_b tr(F_bi Z_b F_bj S_b^-1): its assembly from the blocks'
//! Gram matrices in closed form, its Cholesky factorisation and solves.

use super::blocks::{vix, Block};
use super::termination::Exit;
use super::kernels::{hkm_w, matmul, scale, sym_scaled};
use super::{IpmSolver, D, D0, D1, MAXV, NV};
use crate::problem::{q_index, y_index, GAMMA, M, N};

impl Block {
    /// zv[p] = Z v_p and sv[p] = S^-1 v_p for structure vector p (over its non-zero rows).
    #[inline(always)]
    fn project(&mut self, p: usize) {
        let mut zv = [0.0; D];
        let mut sv = [0.0; D];
        for t in 0..self.vnnz[p] as usize {
            let k = self.vnz[p][t] as usize;
            let w = self.vecs[p][k];
            let zr: &[f64; D] = self.z[k * D..k * D + D].try_into().expect("row");
            let sr: &[f64; D] = self.sinv[k * D..k * D + D].try_into().expect("row");
            for c in 0..D {
                zv[c] += w * zr[c];
                sv[c] += w * sr[c];
            }
        }
        self.zv[p] = zv;
        self.sv[p] = sv;
    }

    /// The Gram entries (p, q) and (q, p): gz = v_p' Z v_q, gs = v_p' S^-1 v_q (after
    /// `project(q)`).
    #[inline(always)]
    fn set_gram(&mut self, p: usize, q: usize) {
        let (mut a, mut b) = (0.0, 0.0);
        for t in 0..self.vnnz[p] as usize {
            let k = self.vnz[p][t] as usize;
            let w = self.vecs[p][k];
            a += w * self.zv[q][k];
            b += w * self.sv[q][k];
        }
        self.gz[p][q] = a;
        self.gz[q][p] = a;
        self.gs[p][q] = b;
        self.gs[q][p] = b;
    }
}

/// The right-hand sides the assembly forms with H: g = F*(W(F0)) and a1 = F*(W(rz)), with
/// the HKM operator W(X) = sym(Z X S^-1) and W(rz) = theta W(rz0).
pub(super) struct SchurRhs {
    pub(super) g: [f64; NV],
    pub(super) a1: [f64; NV],
}

impl IpmSolver {
    /// The Schur complement H of this iteration's HKM scaling, block by block, with g and a1.
    #[inline(always)]
    pub(super) fn assemble_schur(&mut self) -> SchurRhs {
        let lmi = self.lmi.as_ref().expect("set up");
        let theta = self.theta;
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
        SchurRhs { g, a1 }
    }

    /// Cholesky H = U'U into `uh` (U' into `lh`), with a tiny diagonal regularisation on
    /// failure.
    #[inline(always)]
    pub(super) fn factor_schur(&mut self) -> Result<(), Exit> {
        let mut hmax = 0.0f64;
        for i in 0..NV {
            hmax = hmax.max(self.h[i * NV + i].abs());
        }
        if !hmax.is_finite() || hmax == 0.0 {
            return Err(Exit::NonFinite);
        }
        let mut reg = 0.0;
        for _ in 0..6 {
            if chol_h(&self.h, reg, &mut self.uh, &mut self.lh) {
                return Ok(());
            }
            reg = if reg == 0.0 { 1e-14 * hmax } else { reg * 100.0 };
        }
        if self.settings.trace {
            eprintln!("schur factorisation failed");
        }
        Err(Exit::SchurNotDefinite)
    }

    /// Adds block b's Schur complement contribution H_ij += tr(F_i Z F_j S^-1) (full
    /// symmetric), from the Gram matrices gz = V'ZV and gs = V'S^-1 V (any block structure;
    /// the reference for the closed forms `schur_small` and `schur_vertex`).
    #[cfg(test)]
    pub(super) fn schur_block(blk: &mut Block, h: &mut [f64; NV * NV]) {
        let nvec = blk.nvec;
        for p in 0..nvec {
            blk.project(p);
        }
        for p in 0..nvec {
            for q in p..nvec {
                blk.set_gram(p, q);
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
    pub(super) fn schur_small(blk: &Block, h: &mut [f64; NV * NV]) {
        let with_y = blk.dim == D1;
        let off = if with_y { M } else { 1 };
        let z = |r: usize, c: usize| blk.z[r * D + c];
        let si = |r: usize, c: usize| blk.sinv[r * D + c];
        add_q_q(h, #[inline(always)] |i, j, k, l| {
            let (pi, pj, pk, pl) = (off + i, off + j, off + k, off + l);
            z(pj, pk) * si(pl, pi) + z(pj, pl) * si(pk, pi) + z(pi, pk) * si(pl, pj) + z(pi, pl) * si(pk, pj)
        });
        if !with_y {
            return;
        }
        // Q-Y: X1 = P'ZJ1, Y1 = P'S^-1P, X2 = P'ZP, Y2 = J1'S^-1P.
        add_q_y(h, #[inline(always)] |i, j, r, c| {
            let (pi, pj, pc) = (off + i, off + j, off + c);
            z(pj, r) * si(pc, pi) + z(pi, r) * si(pc, pj) + z(pj, pc) * si(r, pi) + z(pi, pc) * si(r, pj)
        });
        add_y_y(h, #[inline(always)] |r, c, r2, c2| {
            let (pc, pc2) = (off + c, off + c2);
            z(pc, r2) * si(pc2, r) + z(pc, pc2) * si(r2, r) + z(r, r2) * si(pc2, pc) + z(r, pc2) * si(r2, pc)
        });
    }

    /// The Gram matrices gz = V'ZV, gs = V'S^-1V of a vertex block (the first 17 structure
    /// vectors are the unit vectors, so only the K and J rows and columns are computed).
    #[inline(always)]
    pub(super) fn gram_vertex(blk: &mut Block) {
        for p in D..MAXV {
            blk.project(p);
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
                blk.set_gram(p, q);
            }
        }
    }

    /// Adds a vertex block's Schur complement contribution in closed form (see the module
    /// docs) to h (full symmetric), from the Gram matrices of `gram_vertex`.
    #[inline(always)]
    pub(super) fn schur_vertex(blk: &Block, h: &mut [f64; NV * NV]) {
        let gz = &blk.gz;
        let gs = &blk.gs;
        let mut gsh = [[[0.0; N]; MAXV]; 3];
        hat_sums(gs, &mut gsh);
        let mut t = [[0.0; N * N]; N * N];
        qq_table(gz, &gsh, &mut t);
        add_q_q(h, #[inline(always)] |i, j, k, l| t[j * N + k][l * N + i] + t[j * N + l][k * N + i] + t[i * N + k][l * N + j] + t[i * N + l][k * N + j]);
        let mut u1 = [[0.0; N * N]; N * M];
        let mut u2 = [[0.0; M * N]; N * N];
        qy_tables(gz, &gsh, &mut u1, &mut u2);
        add_q_y(h, #[inline(always)] |i, j, r, c| u1[j * M + r][c * N + i] + u1[i * M + r][c * N + j] + u2[j * N + c][r * N + i] + u2[i * N + c][r * N + j]);
        add_q_gamma(gz, &gsh, h);
        let (e0, jj) = (vix::E0, vix::J);
        add_y_y(h, #[inline(always)] |r, c, r2, c2| {
            gz[e0 + c][jj + r2] * gs[e0 + c2][jj + r]
                + gz[e0 + c][e0 + c2] * gs[jj + r2][jj + r]
                + gz[jj + r][jj + r2] * gs[e0 + c2][e0 + c]
                + gz[jj + r][e0 + c2] * gs[jj + r2][e0 + c]
        });
        add_y_gamma_and_gamma_gamma(gz, gs, h);
    }

    /// Solves the Schur system for rhs (in place): H sol = rhs, with the factor H = U'U in
    /// `uh` (and U' in `lh`).
    #[inline(always)]
    pub(super) fn schur_solve(&self, x: &mut [f64; NV]) {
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
    pub(super) fn schur_solve_refined(&self, rhs: &[f64; NV], sol: &mut [f64; NV]) {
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
}


/// Gram matrices of one block's structure vectors (see `Block::gz`).
type Gram = [[f64; MAXV]; MAXV];

/// gsh[b][row][i] = sum_{a in hat(b)} gs[row][BASE[a] + i] (see `hat_sums`).
type HatSums = [[[f64; N]; MAXV]; 3];

/// Q-structure groups E0, E1, K of a vertex block: for group b, the groups a with (a, b)
/// among the terms P_a Q P_b' of F_Q are hat(E0) = {E0, K}, hat(E1) = {E1}, hat(K) = {E0}.
const BASE: [usize; 3] = [vix::E0, vix::E1, vix::K];

/// The weight of Q_ij in its coefficient matrix's rank-2 terms (1/2 on the diagonal).
#[inline(always)]
fn sw(i: usize, j: usize) -> f64 {
    if i == j {
        0.5
    } else {
        1.0
    }
}

/// Calls f(i, j, the index of Q_ij, sw(i, j)) over the upper triangle of Q in the order of
/// the variables.
#[inline(always)]
fn each_q(mut f: impl FnMut(usize, usize, usize, f64)) {
    for j in 0..N {
        for i in 0..=j {
            f(i, j, q_index(i, j), sw(i, j));
        }
    }
}

/// h[Q_ij, Q_kl] += sw(i, j) sw(k, l) term(i, j, k, l) over the pairs with Q_kl at or after
/// Q_ij, and the mirrored entry.
#[inline(always)]
fn add_q_q(h: &mut [f64; NV * NV], term: impl Fn(usize, usize, usize, usize) -> f64) {
    each_q(
        #[inline(always)]
        |i, j, vij, sij| {
            each_q(
                #[inline(always)]
                |k, l, vkl, skl| {
                    if vkl < vij {
                        return;
                    }
                    let v = sij * skl * term(i, j, k, l);
                    h[vij * NV + vkl] += v;
                    if vkl != vij {
                        h[vkl * NV + vij] += v;
                    }
                },
            )
        },
    );
}

/// h[Q_ij, Y_rc] and h[Y_rc, Q_ij] += sw(i, j) term(i, j, r, c).
#[inline(always)]
fn add_q_y(h: &mut [f64; NV * NV], term: impl Fn(usize, usize, usize, usize) -> f64) {
    each_q(
        #[inline(always)]
        |i, j, vij, sij| {
            for c in 0..N {
                for r in 0..M {
                    let v = term(i, j, r, c);
                    let vy = y_index(r, c);
                    h[vij * NV + vy] += sij * v;
                    h[vy * NV + vij] += sij * v;
                }
            }
        },
    );
}

/// h[Y_rc, Y_r2c2] += term(r, c, r2, c2) over the pairs with Y_r2c2 at or after Y_rc, and
/// the mirrored entry.
#[inline(always)]
fn add_y_y(h: &mut [f64; NV * NV], term: impl Fn(usize, usize, usize, usize) -> f64) {
    for c in 0..N {
        for r in 0..M {
            let va = y_index(r, c);
            for c2 in 0..N {
                for r2 in 0..M {
                    let vb = y_index(r2, c2);
                    if vb < va {
                        continue;
                    }
                    let v = term(r, c, r2, c2);
                    h[va * NV + vb] += v;
                    if vb != va {
                        h[vb * NV + va] += v;
                    }
                }
            }
        }
    }
}

/// One row of a rank-1 table update: row += xv y.
#[inline(always)]
fn add_scaled<const L: usize>(row: &mut [f64; L], xv: f64, y: &[f64; L]) {
    for q in 0..L {
        row[q] += xv * y[q];
    }
}

/// The hat sums of gs (see `HatSums`).
#[inline(always)]
fn hat_sums(gs: &Gram, gsh: &mut HatSums) {
    for row in 0..MAXV {
        for i in 0..N {
            gsh[0][row][i] = gs[row][vix::E0 + i] + gs[row][vix::K + i];
            gsh[1][row][i] = gs[row][vix::E1 + i];
            gsh[2][row][i] = gs[row][vix::E0 + i];
        }
    }
}

/// Adds to t (zero on entry) the Q-Q table T[(j,k)][(l,i)] = sum_{b,c} X_bc[j][k] Yhat_bc[l][i], X_bc = gz block (b, c),
/// Yhat_bc[l][i] = sum_{d in hat(c)} gsh[b][BASE[d] + l][i] (one rank-9 update of a
/// 25 x 25 table).
#[inline(always)]
fn qq_table(gz: &Gram, gsh: &HatSums, t: &mut [[f64; N * N]; N * N]) {
    let hat = |c: usize, row: usize| -> [usize; 2] {
        match c {
            0 => [BASE[0] + row, BASE[2] + row],
            1 => [BASE[1] + row, usize::MAX],
            _ => [BASE[0] + row, usize::MAX],
        }
    };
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
                    add_scaled(&mut t[j * N + k], xv, &y);
                }
            }
        }
    }
}

/// Adds to u1, u2 (zero on entry) the Q-Y tables: the contribution is
/// sum_b X1_b[j][r] Y1_b[c][i] + X2_b[j][c] Y2_b[r][i] (+ i <-> j) with X1_b = P_b'ZJ,
/// Y1_b = gsh[b][E0 + c], X2_b = P_b'ZE0, Y2_b = gsh[b][J + r], from
/// U1[(j,r)][(c,i)] = sum_b X1_b[j][r] Y1_b[c][i] and U2[(j,c)][(r,i)] = sum_b X2_b[j][c] Y2_b[r][i].
#[inline(always)]
fn qy_tables(gz: &Gram, gsh: &HatSums, u1: &mut [[f64; N * N]; N * M], u2: &mut [[f64; M * N]; N * N]) {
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
                add_scaled(&mut u1[j * M + r], xv, &y1);
            }
            for c in 0..N {
                let xv = gzj[vix::E0 + c];
                add_scaled(&mut u2[j * N + c], xv, &y2);
            }
        }
    }
}

/// Q-gamma: Mg[j][i] = sum_b sum_m gz[BASE[b] + j][DG + m] gsh[b][DG + m][i].
#[inline(always)]
fn add_q_gamma(gz: &Gram, gsh: &HatSums, h: &mut [f64; NV * NV]) {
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
    each_q(
        #[inline(always)]
        |i, j, vij, sij| {
            let v = sij * (mg[j][i] + mg[i][j]);
            h[vij * NV + GAMMA] += v;
            h[GAMMA * NV + vij] += v;
        },
    );
}

/// Y-gamma, N1[c][r] + N2[r][c] with N1 = (E0'Z DG)(DG'S^-1 J), N2 = (J'Z DG)(DG'S^-1 E0),
/// and gamma-gamma, tr(Z_DG S^-1_DG).
#[inline(always)]
fn add_y_gamma_and_gamma_gamma(gz: &Gram, gs: &Gram, h: &mut [f64; NV * NV]) {
    let (e0, jj) = (vix::E0, vix::J);
    for c in 0..N {
        for r in 0..M {
            let mut v = 0.0;
            for m in 0..(N + M) {
                let g = vix::DG + m;
                v += gz[e0 + c][g] * gs[g][jj + r] + gz[jj + r][g] * gs[g][e0 + c];
            }
            let vy = y_index(r, c);
            h[vy * NV + GAMMA] += v;
            h[GAMMA * NV + vy] += v;
        }
    }
    let mut v = 0.0;
    for m in 0..(N + M) {
        for n in 0..(N + M) {
            v += gz[vix::DG + m][vix::DG + n] * gs[vix::DG + n][vix::DG + m];
        }
    }
    h[GAMMA * NV + GAMMA] += v;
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
