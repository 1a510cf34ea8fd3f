//! The LMI problem of Theorem 1 as plain data.
//!
//! Decision vector x (26 entries):
//! - x[0..15]  : Q, upper triangle column-major: Q[i][j] (i <= j) at j (j + 1) / 2 + i;
//! - x[15..25] : Y (2 x 5), column-major: Y[r][c] at 15 + 2 c + r;
//! - x[25]     : gamma.
//!
//! Blocks, each an affine symmetric matrix M_b(x) = M_b0 + sum_i x_i M_bi that must be PSD:
//! - block 0, size 6, LMI (16): [[1, e'], [e, Q]];
//! - block 1, size 7, LMI (13): [[u~^2 I, Y], [Y', Q]];
//! - block 2 + j, size 17, LMI (12) for vertex j:
//!   [[Q, (A Q + B Y)', Q Q1^1/2, Y' R^1/2], [A Q + B Y, Q, 0, 0],
//!    [Q1^1/2 Q, 0, gamma I, 0], [R^1/2 Y, 0, 0, gamma I]].
//!
//! Objective: minimise gamma.
//!
//! The structure (which (block, variable, row, col) entries exist) depends only on the number
//! of vertices, never on the data: every entry that *can* be non-zero for some A, B, e is
//! stored, explicit zeros included, so a solver set up once can take new values each step.

use heapless::Vec as HVec;
use nalgebra::{DMatrix, Matrix2, Matrix2x5, Matrix5, Matrix5x2, SMatrix, SymmetricEigen, Vector5};

pub const N: usize = 5;
pub const M: usize = 2;
pub const N_Q: usize = N * (N + 1) / 2;
pub const N_Y: usize = M * N;
pub const N_VARS: usize = N_Q + N_Y + 1;
pub const GAMMA: usize = N_Q + N_Y;
pub const MAX_VERTICES: usize = 8;
pub const MAX_BLOCKS: usize = 2 + MAX_VERTICES;
pub const VERTEX_BLOCK_DIM: usize = 2 * N + N + M;

/// Index of Q[i][j] in x (any order of i, j).
#[inline]
pub const fn q_index(i: usize, j: usize) -> usize {
    let (i, j) = if i <= j { (i, j) } else { (j, i) };
    j * (j + 1) / 2 + i
}

/// Index of Y[r][c] in x.
#[inline]
pub const fn y_index(r: usize, c: usize) -> usize {
    N_Q + c * M + r
}

/// One vertex [A_j B_j] of the polytope.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Vertex {
    pub a: Matrix5<f64>,
    pub b: Matrix5x2<f64>,
}

/// Everything one step's SDP depends on.
#[derive(Debug, Clone, PartialEq)]
pub struct ProblemData {
    /// e(k|k) in the formulation's coordinates.
    pub e: Vector5<f64>,
    /// u~max = u_max - ||u_d||.
    pub u_tilde_max: f64,
    pub vertices: HVec<Vertex, MAX_VERTICES>,
    /// Symmetric square roots of Q1 and R.
    pub q1_sqrt: Matrix5<f64>,
    pub r_sqrt: Matrix2<f64>,
}

/// The solution variables.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LmiSolution {
    pub q: Matrix5<f64>,
    pub y: Matrix2x5<f64>,
    pub gamma: f64,
}

impl LmiSolution {
    pub fn from_x(x: &[f64]) -> LmiSolution {
        let q = Matrix5::from_fn(|i, j| x[q_index(i, j)]);
        let y = Matrix2x5::from_fn(|r, c| x[y_index(r, c)]);
        LmiSolution { q, y, gamma: x[GAMMA] }
    }

    pub fn to_x(&self) -> [f64; N_VARS] {
        let mut x = [0.0; N_VARS];
        for j in 0..N {
            for i in 0..=j {
                x[q_index(i, j)] = self.q[(i, j)];
            }
        }
        for c in 0..N {
            for r in 0..M {
                x[y_index(r, c)] = self.y[(r, c)];
            }
        }
        x[GAMMA] = self.gamma;
        x
    }

    /// F = Y Q^-1, or None when Q is not positive definite.
    pub fn gain(&self) -> Option<Matrix2x5<f64>> {
        let chol = self.q.cholesky()?;
        // F Q = Y  <=>  Q F' = Y'.
        let ft = chol.solve(&self.y.transpose());
        let f = ft.transpose();
        f.iter().all(|v| v.is_finite()).then_some(f)
    }
}

/// An entry of a coefficient matrix M_bi: upper triangle (row <= col) of block `block`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Entry {
    pub block: u8,
    pub var: u8,
    pub row: u8,
    pub col: u8,
}

/// An entry of a constant matrix M_b0 (row <= col).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ConstEntry {
    pub block: u8,
    pub row: u8,
    pub col: u8,
}

/// min c'x s.t. M_b(x) PSD for every block, with a fixed structure and updatable values.
#[derive(Debug, Clone)]
pub struct BlockLmi {
    pub block_dims: HVec<usize, MAX_BLOCKS>,
    /// Objective c (only gamma is weighted).
    pub c: [f64; N_VARS],
    pub entries: Vec<Entry>,
    pub values: Vec<f64>,
    pub const_entries: Vec<ConstEntry>,
    pub const_values: Vec<f64>,
}

/// Error when new data does not fit an existing structure.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StructureMismatch {
    pub expected_vertices: usize,
    pub got_vertices: usize,
}

impl BlockLmi {
    /// Builds structure and values for `data`.
    pub fn new(data: &ProblemData) -> BlockLmi {
        let nv = data.vertices.len();
        let mut block_dims = HVec::new();
        block_dims.push(1 + N).unwrap();
        block_dims.push(M + N).unwrap();
        for _ in 0..nv {
            block_dims.push(VERTEX_BLOCK_DIM).unwrap();
        }
        let mut c = [0.0; N_VARS];
        c[GAMMA] = 1.0;
        let mut lmi = BlockLmi {
            block_dims,
            c,
            entries: Vec::new(),
            values: Vec::new(),
            const_entries: Vec::new(),
            const_values: Vec::new(),
        };
        emit(data, &mut |e, v| {
            lmi.entries.push(e);
            lmi.values.push(v);
        }, &mut |e, v| {
            lmi.const_entries.push(e);
            lmi.const_values.push(v);
        });
        lmi
    }

    pub fn vertex_count(&self) -> usize {
        self.block_dims.len() - 2
    }

    /// Overwrites the values for new data with the same vertex count. Allocation-free.
    pub fn update(&mut self, data: &ProblemData) -> Result<(), StructureMismatch> {
        if data.vertices.len() != self.vertex_count() {
            return Err(StructureMismatch { expected_vertices: self.vertex_count(), got_vertices: data.vertices.len() });
        }
        let (mut k, mut kc) = (0usize, 0usize);
        let values = &mut self.values;
        let const_values = &mut self.const_values;
        emit(data, &mut |_, v| {
            values[k] = v;
            k += 1;
        }, &mut |_, v| {
            const_values[kc] = v;
            kc += 1;
        });
        debug_assert_eq!(k, self.values.len());
        debug_assert_eq!(kc, self.const_values.len());
        Ok(())
    }

    /// The dense symmetric matrix M_b(x).
    pub fn block_matrix(&self, block: usize, x: &[f64]) -> DMatrix<f64> {
        let d = self.block_dims[block];
        let mut m = DMatrix::zeros(d, d);
        for (e, v) in self.const_entries.iter().zip(&self.const_values) {
            if e.block as usize == block {
                m[(e.row as usize, e.col as usize)] += v;
                if e.row != e.col {
                    m[(e.col as usize, e.row as usize)] += v;
                }
            }
        }
        for (e, v) in self.entries.iter().zip(&self.values) {
            if e.block as usize == block {
                let a = v * x[e.var as usize];
                m[(e.row as usize, e.col as usize)] += a;
                if e.row != e.col {
                    m[(e.col as usize, e.row as usize)] += a;
                }
            }
        }
        m
    }
}

/// Emits every coefficient entry and constant entry in a fixed order that depends only on
/// the vertex count (so `update` can overwrite values positionally).
fn emit(data: &ProblemData, coef: &mut dyn FnMut(Entry, f64), constant: &mut dyn FnMut(ConstEntry, f64)) {
    let en = |block: usize, var: usize, row: usize, col: usize| {
        let (row, col) = if row <= col { (row, col) } else { (col, row) };
        Entry { block: block as u8, var: var as u8, row: row as u8, col: col as u8 }
    };
    let ce = |block: usize, row: usize, col: usize| ConstEntry { block: block as u8, row: row as u8, col: col as u8 };

    // Block 0: [[1, e'], [e, Q]].
    constant(ce(0, 0, 0), 1.0);
    for i in 0..N {
        constant(ce(0, 0, 1 + i), data.e[i]);
    }
    emit_q_diagonal(0, 1, &mut |e, v| coef(e, v), &en);

    // Block 1: [[u~^2 I, Y], [Y', Q]].
    let u2 = data.u_tilde_max * data.u_tilde_max;
    for r in 0..M {
        constant(ce(1, r, r), u2);
    }
    for c in 0..N {
        for r in 0..M {
            coef(en(1, y_index(r, c), r, M + c), 1.0);
        }
    }
    emit_q_diagonal(1, M, &mut |e, v| coef(e, v), &en);

    // Vertex blocks. Row groups: 0..5 Q, 5..10 AQ+BY, 10..15 Q1h Q, 15..17 Rh Y.
    let (g1, g2, g3) = (N, 2 * N, 3 * N);
    for (j, vx) in data.vertices.iter().enumerate() {
        let b = 2 + j;
        emit_q_diagonal(b, 0, &mut |e, v| coef(e, v), &en);
        emit_q_diagonal(b, g1, &mut |e, v| coef(e, v), &en);
        // Lower-left blocks, stored at (col, row) in the upper triangle; every (row, col) of
        // a lower-left block is a distinct upper entry.
        for jj in 0..N {
            for ii in jj..N {
                let var = q_index(ii, jj);
                // (A E)_{r c}: E = e_ii e_jj' + e_jj e_ii' (or e_ii e_ii' on the diagonal).
                for r in 0..N {
                    coef(en(b, var, g1 + r, jj), vx.a[(r, ii)]);
                    if ii != jj {
                        coef(en(b, var, g1 + r, ii), vx.a[(r, jj)]);
                    }
                }
                for r in 0..N {
                    coef(en(b, var, g2 + r, jj), data.q1_sqrt[(r, ii)]);
                    if ii != jj {
                        coef(en(b, var, g2 + r, ii), data.q1_sqrt[(r, jj)]);
                    }
                }
            }
        }
        for c in 0..N {
            for rr in 0..M {
                let var = y_index(rr, c);
                for r in 0..N {
                    coef(en(b, var, g1 + r, c), vx.b[(r, rr)]);
                }
                for r in 0..M {
                    coef(en(b, var, g3 + r, c), data.r_sqrt[(r, rr)]);
                }
            }
        }
        for i in 0..(N + M) {
            coef(en(b, GAMMA, g2 + i, g2 + i), 1.0);
        }
    }
}

/// Q placed as a diagonal sub-block starting at `offset`.
fn emit_q_diagonal(
    block: usize,
    offset: usize,
    coef: &mut dyn FnMut(Entry, f64),
    en: &dyn Fn(usize, usize, usize, usize) -> Entry,
) {
    for j in 0..N {
        for i in 0..=j {
            coef(en(block, q_index(i, j), offset + i, offset + j), 1.0);
        }
    }
}

/// Block 0, LMI (16), from (Q, Y, gamma) by matrix algebra.
pub type Block16 = SMatrix<f64, { 1 + N }, { 1 + N }>;
/// Block 1, LMI (13).
pub type Block13 = SMatrix<f64, { M + N }, { M + N }>;
/// Block 2 + j, LMI (12) at vertex j.
pub type Block12 = SMatrix<f64, VERTEX_BLOCK_DIM, VERTEX_BLOCK_DIM>;

pub fn lmi16_block(data: &ProblemData, s: &LmiSolution) -> Block16 {
    let mut b = Block16::zeros();
    b[(0, 0)] = 1.0;
    for i in 0..N {
        b[(0, 1 + i)] = data.e[i];
        b[(1 + i, 0)] = data.e[i];
    }
    b.fixed_view_mut::<N, N>(1, 1).copy_from(&s.q);
    b
}

pub fn lmi13_block(data: &ProblemData, s: &LmiSolution) -> Block13 {
    let mut b = Block13::zeros();
    let u2 = data.u_tilde_max * data.u_tilde_max;
    for i in 0..M {
        b[(i, i)] = u2;
    }
    b.fixed_view_mut::<M, N>(0, M).copy_from(&s.y);
    b.fixed_view_mut::<N, M>(M, 0).copy_from(&s.y.transpose());
    b.fixed_view_mut::<N, N>(M, M).copy_from(&s.q);
    b
}

pub fn lmi12_block(data: &ProblemData, vx: &Vertex, s: &LmiSolution) -> Block12 {
    let mut m = Block12::zeros();
    let aqby = vx.a * s.q + vx.b * s.y;
    let q1q = data.q1_sqrt * s.q;
    let ry = data.r_sqrt * s.y;
    m.fixed_view_mut::<N, N>(0, 0).copy_from(&s.q);
    m.fixed_view_mut::<N, N>(N, 0).copy_from(&aqby);
    m.fixed_view_mut::<N, N>(0, N).copy_from(&aqby.transpose());
    m.fixed_view_mut::<N, N>(N, N).copy_from(&s.q);
    m.fixed_view_mut::<N, N>(2 * N, 0).copy_from(&q1q);
    m.fixed_view_mut::<N, N>(0, 2 * N).copy_from(&q1q.transpose());
    m.fixed_view_mut::<M, N>(3 * N, 0).copy_from(&ry);
    m.fixed_view_mut::<N, M>(0, 3 * N).copy_from(&ry.transpose());
    for i in 0..(N + M) {
        m[(2 * N + i, 2 * N + i)] = s.gamma;
    }
    m
}

/// Assembles the blocks directly from (Q, Y, gamma) with matrix algebra, independently of the
/// entry lists: used to test the assembly (verification uses the static-size blocks above
/// directly, so it allocates nothing).
pub fn blocks_from_solution(data: &ProblemData, s: &LmiSolution) -> Vec<DMatrix<f64>> {
    let dynamic = |rows: usize, slice: &[f64]| DMatrix::from_column_slice(rows, rows, slice);
    let mut out = Vec::with_capacity(2 + data.vertices.len());
    out.push(dynamic(1 + N, lmi16_block(data, s).as_slice()));
    out.push(dynamic(M + N, lmi13_block(data, s).as_slice()));
    for vx in &data.vertices {
        out.push(dynamic(VERTEX_BLOCK_DIM, lmi12_block(data, vx, s).as_slice()));
    }
    out
}

/// lambda_min(m) / max(1, max |m entry|), for a block of any static size.
macro_rules! scaled_min_eigenvalue {
    ($m:expr) => {{
        let m = $m;
        let scale = m.iter().fold(1.0f64, |a, v| a.max(v.abs()));
        SymmetricEigen::new(m).eigenvalues.min() / scale
    }};
}

/// Result of checking a candidate solution against every LMI block.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Verification {
    /// min over blocks of lambda_min(M_b) / max(1, max |M_b entry|).
    pub min_scaled_eigenvalue: f64,
    /// Which block attains it (0: LMI 16, 1: LMI 13, 2 + j: LMI 12 at vertex j).
    pub worst_block: usize,
    /// lambda_min(Q) (Q must be positive definite for F = Y Q^-1).
    pub q_min_eigenvalue: f64,
    pub accepted: bool,
}

/// Verifies (Q, Y, gamma): every block's scaled smallest eigenvalue >= -tolerance, Q > 0,
/// gamma and all entries finite.
pub fn verify(data: &ProblemData, s: &LmiSolution, tolerance: f64) -> Verification {
    let finite = s.q.iter().chain(s.y.iter()).all(|v| v.is_finite()) && s.gamma.is_finite();
    let mut worst = (f64::INFINITY, 0usize);
    if finite {
        // static sizes: no allocation on the control path
        // a NaN eigenvalue (non-finite data) is the worst and stays so: never skipped
        let mut consider = |b: usize, lambda: f64| {
            if !worst.0.is_nan() && (lambda.is_nan() || lambda < worst.0) {
                worst = (lambda, b);
            }
        };
        consider(0, scaled_min_eigenvalue!(lmi16_block(data, s)));
        consider(1, scaled_min_eigenvalue!(lmi13_block(data, s)));
        for (j, vx) in data.vertices.iter().enumerate() {
            consider(2 + j, scaled_min_eigenvalue!(lmi12_block(data, vx, s)));
        }
    }
    let q_min = if finite { s.q.symmetric_eigenvalues().min() } else { f64::NAN };
    let accepted = finite && worst.0 >= -tolerance && q_min > 0.0;
    Verification { min_scaled_eigenvalue: if finite { worst.0 } else { f64::NAN }, worst_block: worst.1, q_min_eigenvalue: q_min, accepted }
}

/// M / max(1, max |M entry|) + tolerance I is positive definite, i.e. lambda_min(M) / scale >
/// -tolerance, decided by a Cholesky factorisation of a block of any static size.
macro_rules! holds_within {
    ($m:expr, $tolerance:expr) => {{
        let mut m = $m;
        let scale = m.iter().fold(1.0f64, |a, v| a.max(v.abs()));
        m /= scale;
        for i in 0..m.nrows() {
            m[(i, i)] += $tolerance;
        }
        m.cholesky().is_some()
    }};
}

/// The decision of [`verify`] (`accepted`) without its figures: every block's scaled smallest
/// eigenvalue above -tolerance and Q > 0, each decided by a Cholesky factorisation instead of
/// an eigen-decomposition (several times cheaper, and what the control path needs). The two
/// can differ only where a block's scaled smallest eigenvalue is within rounding (~1e-14) of
/// -tolerance, or Q's of 0. [`verify`] gives the figures that explain a rejection.
pub fn accepts(data: &ProblemData, s: &LmiSolution, tolerance: f64) -> bool {
    let finite = s.q.iter().chain(s.y.iter()).all(|v| v.is_finite()) && s.gamma.is_finite();
    finite
        && holds_within!(lmi16_block(data, s), tolerance)
        && holds_within!(lmi13_block(data, s), tolerance)
        && data.vertices.iter().all(|vx| holds_within!(lmi12_block(data, vx, s), tolerance))
        && s.q.cholesky().is_some()
}

/// A proof of infeasibility read off the data, if there is one: a vertex with B = 0 whose A
/// has an eigenvalue of modulus >= 1 cannot satisfy LMI (12) for any gamma (the printed
/// polytope's vertices 3 and 4). Such problems are only *weakly* infeasible — points that
/// violate the LMIs by less than any tolerance exist as gamma grows — so no tolerance-based
/// check of a claimed solution can refute them; this check can.
pub fn structural_infeasibility(data: &ProblemData) -> Option<String> {
    for (j, v) in data.vertices.iter().enumerate() {
        if v.b.iter().all(|x| *x == 0.0) {
            let rho = v.a.complex_eigenvalues().iter().map(|c| c.norm()).fold(0.0, f64::max);
            if rho >= 1.0 - 1e-12 {
                return Some(format!(
                    "vertex {} has B = 0 and spectral radius {:.6} >= 1: no P > 0 gives V(e(k+1)) - V(e(k)) <= -e'Q1 e, so LMI (12) is infeasible for every gamma",
                    j + 1,
                    rho
                ));
            }
        }
    }
    None
}

/// Symmetric positive semidefinite square root by eigen-decomposition.
pub fn sym_sqrt<const D: usize>(m: &nalgebra::SMatrix<f64, D, D>) -> nalgebra::SMatrix<f64, D, D> {
    let eig = SymmetricEigen::new(DMatrix::from_fn(D, D, |r, c| m[(r, c)]));
    let mut out = nalgebra::SMatrix::<f64, D, D>::zeros();
    for k in 0..D {
        let v = eig.eigenvectors.column(k);
        let w = eig.eigenvalues[k].max(0.0).sqrt();
        for r in 0..D {
            for c in 0..D {
                out[(r, c)] += v[r] * v[c] * w;
            }
        }
    }
    out
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A deterministic problem with `nv` vertices (not a robot's: any A and B).
    pub(crate) fn sample_data(nv: usize) -> ProblemData {
        let mut vertices = HVec::new();
        for j in 0..nv {
            let s = 1.0 + 0.1 * j as f64;
            let a = Matrix5::from_fn(|r, c| ((r * 5 + c) as f64 * 0.37 * s).sin());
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

    fn sample_solution() -> LmiSolution {
        let l = Matrix5::from_fn(|r, c| if r >= c { 1.0 + (r + 2 * c) as f64 * 0.1 } else { 0.0 });
        LmiSolution { q: l * l.transpose(), y: Matrix2x5::from_fn(|r, c| (r as f64) - 0.3 * c as f64), gamma: 7.5 }
    }

    #[test]
    fn entry_assembly_matches_matrix_algebra() {
        let data = sample_data(3);
        let lmi = BlockLmi::new(&data);
        let s = sample_solution();
        let x = s.to_x();
        let direct = blocks_from_solution(&data, &s);
        assert_eq!(direct.len(), lmi.block_dims.len());
        for (b, m) in direct.iter().enumerate() {
            let diff = (lmi.block_matrix(b, &x) - m).abs().max();
            assert!(diff < 1e-12, "block {b}: {diff}");
        }
    }

    #[test]
    fn update_overwrites_values_positionally() {
        let mut lmi = BlockLmi::new(&sample_data(4));
        let mut other = sample_data(4);
        other.e = Vector5::new(0.0, 0.0, 0.0, 3.0, 1.0);
        other.u_tilde_max = 1.5;
        other.vertices[2].a[(0, 3)] = 42.0;
        lmi.update(&other).unwrap();
        let fresh = BlockLmi::new(&other);
        assert_eq!(lmi.values, fresh.values);
        assert_eq!(lmi.const_values, fresh.const_values);
        assert_eq!(lmi.entries, fresh.entries);
        assert!(lmi.update(&sample_data(2)).is_err());
    }

    #[test]
    fn no_duplicate_entries() {
        let lmi = BlockLmi::new(&sample_data(2));
        let mut seen = std::collections::HashSet::new();
        for e in &lmi.entries {
            assert!(e.row <= e.col);
            assert!(seen.insert(*e), "duplicate {e:?}");
        }
    }

    #[test]
    fn x_round_trip_and_gain() {
        let s = sample_solution();
        assert_eq!(LmiSolution::from_x(&s.to_x()), s);
        let f = s.gain().unwrap();
        assert!((f * s.q - s.y).abs().max() < 1e-12);
        let mut singular = s;
        singular.q = Matrix5::zeros();
        assert!(singular.gain().is_none());
    }

    /// Data that is not finite (a NaN or infinite error, bound or model) never yields an
    /// accepted solution, by either check: a NaN eigenvalue is the worst, not ignored.
    #[test]
    fn non_finite_data_is_never_accepted() {
        use crate::solver::LmiSolver;
        let mut ipm = crate::ipm::IpmSolver::new(crate::ipm::IpmSettings::default());
        let raw = ipm.solve(&sample_data(2), None);
        let s = LmiSolution::from_x(&raw.x);
        assert!(verify(&sample_data(2), &s, 1e-7).accepted && accepts(&sample_data(2), &s, 1e-7), "{raw:?}");
        for bad in [f64::NAN, f64::INFINITY] {
            let mut cases = [sample_data(2), sample_data(2), sample_data(2), sample_data(2)];
            cases[0].e[1] = bad;
            cases[1].u_tilde_max = bad;
            cases[2].vertices[1].a[(2, 3)] = bad;
            cases[3].r_sqrt[(0, 0)] = bad;
            for (i, d) in cases.iter().enumerate() {
                let v = verify(d, &s, 1e-7);
                assert!(!v.accepted, "case {i} with {bad}: verify accepted {v:?}");
                assert!(!accepts(d, &s, 1e-7), "case {i} with {bad}: accepts accepted");
            }
        }
    }

    #[test]
    fn verification_rejects_violations() {
        let data = sample_data(1);
        // gamma = -1 makes the gamma I block negative: must be rejected.
        let mut s = sample_solution();
        s.gamma = -1.0;
        let v = verify(&data, &s, 1e-7);
        assert!(!v.accepted && v.worst_block == 2, "{v:?}");
        s.gamma = f64::NAN;
        assert!(!verify(&data, &s, 1e-7).accepted);
    }

    #[test]
    fn sym_sqrt_squares_back() {
        let m = Matrix5::from_fn(|r, c| if r == c { 2.0 + r as f64 } else { 0.3 });
        let s = sym_sqrt(&m);
        assert!((s * s - m).abs().max() < 1e-12);
        assert!((s - s.transpose()).abs().max() < 1e-14);
    }
}
