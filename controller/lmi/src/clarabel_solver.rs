//! The LMI problem in clarabel's conic form, with PSD cones and no modelling layer.
//!
//! clarabel solves min 1/2 x'Px + q'x s.t. A x + s = b, s in K. Each LMI block M_b(x) PSD
//! becomes s_b = svec(M_b(x)) in PSDTriangleConeT(dim_b), where svec takes the upper triangle
//! column by column and multiplies off-diagonal entries by sqrt(2) (so <svec X, svec Y> =
//! tr(XY)). With M_b(x) = M_b0 + sum_i x_i M_bi this is b = svec(M_b0), A[:, i] = -svec(M_bi).
//!
//! Presolve, chordal decomposition and zero-dropping are off so the structure stays fixed:
//! with `reuse` the solver is set up once and only A and b are overwritten each step.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::time::Duration;

use clarabel::algebra::CscMatrix;
use clarabel::solver::{
    DefaultSettings, DefaultSettingsBuilder, DefaultSolver, IPSolver, SolverStatus, SupportedConeT,
};

use crate::problem::{BlockLmi, ProblemData, N_VARS};
use crate::solver::{LmiSolver, RawSolve, RawStatus};

/// Index of (row, col), row <= col, in the svec of a symmetric matrix.
#[inline]
pub const fn svec_index(row: usize, col: usize) -> usize {
    col * (col + 1) / 2 + row
}

/// svec of a dense symmetric matrix (upper triangle, column-major, off-diagonals * sqrt 2).
pub fn svec(m: &nalgebra::DMatrix<f64>) -> Vec<f64> {
    let n = m.nrows();
    let mut out = vec![0.0; n * (n + 1) / 2];
    for col in 0..n {
        for row in 0..=col {
            let scale = if row == col { 1.0 } else { std::f64::consts::SQRT_2 };
            out[svec_index(row, col)] = m[(row, col)] * scale;
        }
    }
    out
}

/// Inverse of [`svec`].
pub fn smat(v: &[f64], n: usize) -> nalgebra::DMatrix<f64> {
    let mut m = nalgebra::DMatrix::zeros(n, n);
    for col in 0..n {
        for row in 0..=col {
            let x = v[svec_index(row, col)];
            if row == col {
                m[(row, col)] = x;
            } else {
                m[(row, col)] = x / std::f64::consts::SQRT_2;
                m[(col, row)] = x / std::f64::consts::SQRT_2;
            }
        }
    }
    m
}

/// Conic data derived from a [`BlockLmi`], with the map from LMI entries to CSC positions.
struct ConicData {
    a: CscMatrix<f64>,
    b: Vec<f64>,
    cones: Vec<SupportedConeT<f64>>,
    /// CSC position of the k-th LMI coefficient entry, and its svec scale.
    nz_position: Vec<usize>,
    nz_scale: Vec<f64>,
    /// Row of b of the k-th constant entry, and its svec scale.
    b_position: Vec<usize>,
    b_scale: Vec<f64>,
}

impl ConicData {
    fn new(lmi: &BlockLmi) -> ConicData {
        let mut offsets = Vec::with_capacity(lmi.block_dims.len());
        let mut m = 0;
        for &d in &lmi.block_dims {
            offsets.push(m);
            m += d * (d + 1) / 2;
        }
        let scale = |row: u8, col: u8| if row == col { 1.0 } else { std::f64::consts::SQRT_2 };
        // Triplets (col = variable, row = cone row), sorted into CSC order once.
        let mut order: Vec<(usize, usize, usize)> = lmi
            .entries
            .iter()
            .enumerate()
            .map(|(k, e)| (e.var as usize, offsets[e.block as usize] + svec_index(e.row as usize, e.col as usize), k))
            .collect();
        order.sort_unstable();
        let mut colptr = vec![0usize; N_VARS + 1];
        let mut rowval = Vec::with_capacity(order.len());
        let mut nz_position = vec![0usize; order.len()];
        for (pos, &(var, row, k)) in order.iter().enumerate() {
            colptr[var + 1] += 1;
            rowval.push(row);
            nz_position[k] = pos;
        }
        for v in 0..N_VARS {
            colptr[v + 1] += colptr[v];
        }
        let nz_scale = lmi.entries.iter().map(|e| scale(e.row, e.col)).collect();
        let b_position = lmi
            .const_entries
            .iter()
            .map(|e| offsets[e.block as usize] + svec_index(e.row as usize, e.col as usize))
            .collect();
        let b_scale = lmi.const_entries.iter().map(|e| scale(e.row, e.col)).collect();
        let a = CscMatrix::new(m, N_VARS, colptr, rowval, vec![0.0; order.len()]);
        let cones = lmi.block_dims.iter().map(|&d| SupportedConeT::PSDTriangleConeT(d)).collect();
        let mut data = ConicData { a, b: vec![0.0; m], cones, nz_position, nz_scale, b_position, b_scale };
        data.refill(lmi);
        data
    }

    /// Overwrites A's non-zeros and b from the LMI values. Allocation-free.
    fn refill(&mut self, lmi: &BlockLmi) {
        for (k, v) in lmi.values.iter().enumerate() {
            self.a.nzval[self.nz_position[k]] = -v * self.nz_scale[k];
        }
        self.b.iter_mut().for_each(|x| *x = 0.0);
        for (k, v) in lmi.const_values.iter().enumerate() {
            self.b[self.b_position[k]] += v * self.b_scale[k];
        }
    }
}

/// clarabel on the LMI problem.
pub struct ClarabelSolver {
    /// Keep one solver object and update its data (true), or set up a new one each step.
    reuse: bool,
    lmi: Option<BlockLmi>,
    conic: Option<ConicData>,
    solver: Option<DefaultSolver<f64>>,
    solver_time_limit: Option<Duration>,
    /// The longest mean iteration of the solves so far: clarabel looks at its time limit
    /// after each iteration, so a limit is passed on shortened by two of them.
    longest_iteration: Duration,
}

impl ClarabelSolver {
    pub fn new(reuse: bool) -> ClarabelSolver {
        ClarabelSolver { reuse, lmi: None, conic: None, solver: None, solver_time_limit: None, longest_iteration: Duration::ZERO }
    }

    fn settings(time_limit: Option<Duration>) -> DefaultSettings<f64> {
        DefaultSettingsBuilder::default()
            .verbose(false)
            .presolve_enable(false)
            .chordal_decomposition_enable(false)
            .input_sparse_dropzeros(false)
            .time_limit(time_limit.map_or(f64::INFINITY, |d| d.as_secs_f64()))
            .max_iter(200)
            .build()
            .expect("static clarabel settings are valid")
    }

    /// Brings the LMI structure and conic data up to date for `data`.
    fn prepare(&mut self, data: &ProblemData) -> bool {
        let fits = matches!(&self.lmi, Some(l) if l.vertex_count() == data.vertices.len());
        if fits {
            let lmi = self.lmi.as_mut().unwrap();
            lmi.update(data).expect("vertex count checked");
            self.conic.as_mut().unwrap().refill(lmi);
            false
        } else {
            let lmi = BlockLmi::new(data);
            self.conic = Some(ConicData::new(&lmi));
            self.lmi = Some(lmi);
            true
        }
    }

    fn run(&mut self, data: &ProblemData, time_limit: Option<Duration>) -> Result<RawSolve, RawStatus> {
        // so that the iteration running when the limit passes ends within it
        let time_limit = time_limit.map(|l| l.saturating_sub(2 * self.longest_iteration));
        let rebuilt = self.prepare(data);
        let conic = self.conic.as_ref().unwrap();
        let q: Vec<f64> = self.lmi.as_ref().unwrap().c.to_vec();
        let mut must_setup = !self.reuse || rebuilt || self.solver.is_none();
        if !must_setup && self.solver_time_limit != time_limit {
            // a realtime loop's limit changes every step (the plant's answer window): the
            // settings are updated in place, not set up anew
            let solver = self.solver.as_mut().unwrap();
            must_setup = solver.update_settings(Self::settings(time_limit)).is_err();
            self.solver_time_limit = time_limit;
        }
        if must_setup {
            let p = CscMatrix::zeros((N_VARS, N_VARS));
            let solver = DefaultSolver::new(&p, &q, &conic.a, &conic.b, &conic.cones, Self::settings(time_limit))
                .map_err(|_| RawStatus::SetupFailed)?;
            self.solver = Some(solver);
            self.solver_time_limit = time_limit;
        } else {
            let solver = self.solver.as_mut().unwrap();
            solver.update_A(&conic.a.nzval).map_err(|_| RawStatus::SetupFailed)?;
            solver.update_b(&conic.b).map_err(|_| RawStatus::SetupFailed)?;
        }
        let solver = self.solver.as_mut().unwrap();
        let started = std::time::Instant::now();
        solver.solve();
        let sol = &solver.solution;
        if sol.iterations > 0 {
            self.longest_iteration = self.longest_iteration.max(started.elapsed() / sol.iterations);
        }
        let status = match sol.status {
            SolverStatus::Solved => RawStatus::Solved,
            SolverStatus::AlmostSolved => RawStatus::AlmostSolved,
            SolverStatus::PrimalInfeasible | SolverStatus::AlmostPrimalInfeasible => RawStatus::PrimalInfeasible,
            SolverStatus::DualInfeasible | SolverStatus::AlmostDualInfeasible => RawStatus::DualInfeasible,
            SolverStatus::MaxIterations => RawStatus::MaxIterations,
            SolverStatus::MaxTime => RawStatus::MaxTime,
            _ => RawStatus::NumericalError,
        };
        let mut x = [f64::NAN; N_VARS];
        if sol.x.len() == N_VARS {
            x.copy_from_slice(&sol.x);
        }
        Ok(RawSolve { status, x, iterations: sol.iterations })
    }
}

impl LmiSolver for ClarabelSolver {
    fn name(&self) -> &'static str {
        "clarabel"
    }

    fn solve(&mut self, data: &ProblemData, time_limit: Option<Duration>) -> RawSolve {
        // A LAPACK failure inside clarabel's PSD cone panics rather than returning an error:
        // contain it, drop the possibly inconsistent solver and report a solver failure.
        match catch_unwind(AssertUnwindSafe(|| self.run(data, time_limit))) {
            Ok(Ok(raw)) => raw,
            Ok(Err(status)) => {
                self.solver = None;
                RawSolve { status, x: [f64::NAN; N_VARS], iterations: 0 }
            }
            Err(_) => {
                self.solver = None;
                RawSolve { status: RawStatus::Panicked, x: [f64::NAN; N_VARS], iterations: 0 }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::DMatrix;

    #[test]
    fn svec_matches_hand_computed_3x3() {
        // [[1, 2, 4], [2, 3, 5], [4, 5, 6]] -> upper triangle column-major, off-diagonals * sqrt 2.
        let m = DMatrix::from_row_slice(3, 3, &[1.0, 2.0, 4.0, 2.0, 3.0, 5.0, 4.0, 5.0, 6.0]);
        let r2 = std::f64::consts::SQRT_2;
        assert_eq!(svec(&m), vec![1.0, 2.0 * r2, 3.0, 4.0 * r2, 5.0 * r2, 6.0]);
        assert_eq!(smat(&svec(&m), 3), m);
    }

    #[test]
    fn svec_preserves_inner_product_and_round_trips() {
        let a = DMatrix::from_fn(6, 6, |r, c| ((r + 1) * (c + 1)) as f64 + (r as f64 - c as f64).abs());
        let b = DMatrix::from_fn(6, 6, |r, c| 1.0 / (1.0 + r as f64 + c as f64));
        let dot: f64 = svec(&a).iter().zip(svec(&b)).map(|(x, y)| x * y).sum();
        assert!((dot - (&a * &b).trace()).abs() < 1e-10);
        let back = smat(&svec(&a), 6);
        assert!((back - a).abs().max() < 1e-12);
    }
}
