//! The deadline monitor of the online law: every step's output classified by cause (budget
//! exceeded, solver failure, infeasible, verification failed, no gain), the longest streak of
//! misses, and the verdict word a torque sample carries (`shared::contract::verdict`).

use std::time::Duration;

use lmi::solver::SolveStatus;
use serde::Serialize;
use shared::contract::verdict;

use crate::law::{ControlOutput, GainSource};

/// Steps that missed, by cause.
#[derive(Debug, Clone, Copy, Default, Serialize, PartialEq)]
pub struct DeadlineMisses {
    pub budget_exceeded: u64,
    pub solver_failure: u64,
    pub infeasible: u64,
    pub verification_failed: u64,
    /// Steps answered without any gain (u = u_d).
    pub no_gain: u64,
}

/// The deadline monitor: classifies every step and keeps the streaks.
#[derive(Debug, Clone, Default, Serialize, PartialEq)]
pub struct DeadlineMonitor {
    pub misses: DeadlineMisses,
    pub longest_miss_streak: u64,
    current_streak: u64,
    pub worst_solve_us: f64,
    pub worst_solve_step: u64,
    /// Solves that returned a solution but took longer than the budget.
    pub solved_over_budget: u64,
}

impl DeadlineMonitor {
    pub fn observe(&mut self, step: u64, out: &ControlOutput, budget: Option<Duration>) {
        if out.status == SolveStatus::NotSolved {
            return; // no solve, no deadline
        }
        let missed = out.status != SolveStatus::Solved;
        match out.status {
            SolveStatus::Solved => {}
            SolveStatus::BudgetExceeded => self.misses.budget_exceeded += 1,
            SolveStatus::SolverFailure => self.misses.solver_failure += 1,
            SolveStatus::Infeasible => self.misses.infeasible += 1,
            SolveStatus::VerificationFailed => self.misses.verification_failed += 1,
            SolveStatus::NotSolved => {}
        }
        if out.gain_source == GainSource::None {
            self.misses.no_gain += 1;
        }
        if missed {
            self.current_streak += 1;
            self.longest_miss_streak = self.longest_miss_streak.max(self.current_streak);
        } else {
            self.current_streak = 0;
        }
        if let Some(b) = budget {
            if !missed && out.solve_time > b {
                self.solved_over_budget += 1;
            }
        }
        let us = out.solve_time.as_secs_f64() * 1e6;
        if us > self.worst_solve_us {
            self.worst_solve_us = us;
            self.worst_solve_step = step;
        }
    }
}

/// The verdict word of the contract for a step's output.
pub fn verdict_of(out: &ControlOutput) -> u32 {
    let cause = match (out.gain_source, out.status) {
        (GainSource::None | GainSource::SafeState, _) | (_, SolveStatus::NotSolved) => verdict::NO_GAIN,
        (_, SolveStatus::Solved) => verdict::ON_TIME,
        (_, SolveStatus::BudgetExceeded) => verdict::BUDGET_EXCEEDED,
        (_, SolveStatus::SolverFailure) => verdict::SOLVER_FAILURE,
        (_, SolveStatus::Infeasible) => verdict::INFEASIBLE,
        (_, SolveStatus::VerificationFailed) => verdict::VERIFICATION_FAILED,
    };
    if out.gain_source == GainSource::Fallback {
        cause | verdict::FALLBACK
    } else {
        cause
    }
}
