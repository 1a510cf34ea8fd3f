//! The solver interface and the one place where a solve is classified and verified.
//!
//! Every solver (clarabel, the structure-exploiting IPM) returns a [`RawSolve`]; [`solve_and_verify`]
//! turns it into a [`SolveOutcome`], accepting a solution only after [`crate::problem::verify`]
//! confirms every LMI block at the returned point, whatever the solver claimed.

use std::time::{Duration, Instant};

use crate::problem::{accepts, structural_infeasibility, verify, LmiSolution, ProblemData, Verification, N_VARS};

/// What a solver said about its run, before verification.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RawStatus {
    Solved,
    /// Solved to reduced accuracy: accepted only if verification passes.
    AlmostSolved,
    PrimalInfeasible,
    DualInfeasible,
    MaxIterations,
    MaxTime,
    NumericalError,
    /// The solver panicked (e.g. a LAPACK eigenvalue failure inside clarabel) and was contained.
    Panicked,
    /// The problem could not be set up or updated.
    SetupFailed,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RawSolve {
    pub status: RawStatus,
    pub x: [f64; N_VARS],
    pub iterations: u32,
}

/// A solver for the LMI family of [`crate::problem`].
pub trait LmiSolver: Send {
    fn name(&self) -> &'static str;
    /// Solves one step's problem within `time_limit` (None: no limit).
    fn solve(&mut self, data: &ProblemData, time_limit: Option<Duration>) -> RawSolve;
}

/// How one step's solve ended, after verification.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SolveStatus {
    /// Solved and verified.
    Solved,
    /// The solver reported the problem infeasible, or the data prove it infeasible (see
    /// [`crate::problem::structural_infeasibility`]) whatever the solver claimed.
    Infeasible,
    /// The solver hit its time limit (the solve budget).
    BudgetExceeded,
    /// Iteration limit, numerical error, panic or set-up failure.
    SolverFailure,
    /// The solver claimed success but the point fails the LMI verification or Q is singular.
    VerificationFailed,
    /// No solve at this step: the controller answered with its safe-state command instead of
    /// running the law (`--on-outside-design safe-state`). No solver returns it.
    NotSolved,
}

impl SolveStatus {
    /// Every status, in declaration order.
    pub const ALL: [SolveStatus; 6] = [
        SolveStatus::Solved,
        SolveStatus::Infeasible,
        SolveStatus::BudgetExceeded,
        SolveStatus::SolverFailure,
        SolveStatus::VerificationFailed,
        SolveStatus::NotSolved,
    ];

    /// Its value in the records (`shared::records::SOLVE_STATUSES`, one list for the
    /// controller's rows and the launcher's merge).
    pub fn name(&self) -> &'static str {
        shared::records::SOLVE_STATUSES[*self as usize]
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SolveOutcome {
    pub status: SolveStatus,
    pub raw: RawStatus,
    /// The verified solution and its gain F = Y Q^-1 (only when `status == Solved`).
    pub accepted: Option<(LmiSolution, nalgebra::Matrix2x5<f64>)>,
    /// The figures of the check that rejected a claimed solution (`VerificationFailed`, or a
    /// structurally infeasible problem's claim); `None` when the solution was accepted or
    /// none was claimed.
    pub verification: Option<Verification>,
    pub iterations: u32,
    /// Wall time of the solver call plus verification.
    pub solve_time: Duration,
}

/// Runs the solver, classifies the result and verifies any claimed solution.
pub fn solve_and_verify(
    solver: &mut dyn LmiSolver,
    data: &ProblemData,
    time_limit: Option<Duration>,
    tolerance: f64,
) -> SolveOutcome {
    let start = Instant::now();
    let raw = solver.solve(data, time_limit);
    let (status, accepted, verification) = match raw.status {
        RawStatus::Solved | RawStatus::AlmostSolved => {
            let s = LmiSolution::from_x(&raw.x);
            // A structurally infeasible problem is only weakly infeasible: a "solution" that
            // passes the tolerance check is a numerical artefact, never a gain to apply.
            if structural_infeasibility(data).is_some() {
                (SolveStatus::Infeasible, None, Some(verify(data, &s, tolerance)))
            } else {
                // the decision by Cholesky factorisations; the eigenvalues only to explain a
                // rejection
                match (accepts(data, &s, tolerance), s.gain()) {
                    (true, Some(f)) => (SolveStatus::Solved, Some((s, f)), None),
                    _ => (SolveStatus::VerificationFailed, None, Some(verify(data, &s, tolerance))),
                }
            }
        }
        RawStatus::PrimalInfeasible | RawStatus::DualInfeasible => (SolveStatus::Infeasible, None, None),
        RawStatus::MaxTime => (SolveStatus::BudgetExceeded, None, None),
        RawStatus::MaxIterations | RawStatus::NumericalError | RawStatus::Panicked | RawStatus::SetupFailed => {
            (SolveStatus::SolverFailure, None, None)
        }
    };
    SolveOutcome { status, raw: raw.status, accepted, verification, iterations: raw.iterations, solve_time: start.elapsed() }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::problem::{ProblemData, Vertex};

    #[test]
    fn every_status_has_its_own_record_name() {
        let names: Vec<&str> = SolveStatus::ALL.iter().map(SolveStatus::name).collect();
        assert_eq!(names, shared::records::SOLVE_STATUSES);
        assert_eq!(SolveStatus::NotSolved.name(), shared::records::NOT_SOLVED);
    }
    use nalgebra::{Matrix2, Matrix5, Matrix5x2, Vector5};

    /// A solver that claims a fixed point, to exercise the classification.
    struct Claims(RawStatus, [f64; N_VARS]);

    impl LmiSolver for Claims {
        fn name(&self) -> &'static str {
            "claims"
        }
        fn solve(&mut self, _: &ProblemData, _: Option<Duration>) -> RawSolve {
            RawSolve { status: self.0, x: self.1, iterations: 1 }
        }
    }

    fn data(b_zero: bool) -> ProblemData {
        let mut vertices = heapless::Vec::new();
        let mut b = Matrix5x2::zeros();
        if !b_zero {
            b[(3, 0)] = 0.1;
            b[(4, 1)] = 0.1;
        }
        vertices.push(Vertex { a: Matrix5::identity() * 0.5, b }).unwrap();
        ProblemData { e: Vector5::zeros(), u_tilde_max: 1.0, vertices, q1_sqrt: Matrix5::identity(), r_sqrt: Matrix2::identity() }
    }

    /// Q = I, Y = 0, large gamma: feasible for A = I/2, whatever B.
    fn point() -> [f64; N_VARS] {
        let s = LmiSolution { q: Matrix5::identity(), y: nalgebra::Matrix2x5::zeros(), gamma: 100.0 };
        s.to_x()
    }

    #[test]
    fn claimed_solutions_are_verified_before_acceptance() {
        let ok = solve_and_verify(&mut Claims(RawStatus::AlmostSolved, point()), &data(false), None, 1e-7);
        assert_eq!(ok.status, SolveStatus::Solved);
        assert!(ok.accepted.is_some());
        let mut bad = point();
        bad[crate::problem::GAMMA] = -1.0;
        let rejected = solve_and_verify(&mut Claims(RawStatus::Solved, bad), &data(false), None, 1e-7);
        assert_eq!(rejected.status, SolveStatus::VerificationFailed);
        assert!(rejected.accepted.is_none());
    }

    #[test]
    fn a_structurally_infeasible_problem_never_yields_a_gain() {
        // B = 0 at a vertex with A = I (eigenvalues 1): feasible-looking points are artefacts.
        let mut d = data(true);
        d.vertices[0].a = Matrix5::identity();
        let out = solve_and_verify(&mut Claims(RawStatus::Solved, point()), &d, None, 1e-2);
        assert_eq!(out.status, SolveStatus::Infeasible, "the data prove it infeasible");
        assert!(out.accepted.is_none());
        let out = solve_and_verify(&mut Claims(RawStatus::PrimalInfeasible, point()), &d, None, 1e-7);
        assert_eq!(out.status, SolveStatus::Infeasible);
        let out = solve_and_verify(&mut Claims(RawStatus::MaxTime, point()), &d, None, 1e-7);
        assert_eq!(out.status, SolveStatus::BudgetExceeded);
    }
}
