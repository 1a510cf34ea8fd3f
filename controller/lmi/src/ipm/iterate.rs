//! The interior-point iteration, as named phases (after clarabel's `solve()`): S^-1,
//! residuals, termination check, Schur complement assembly and factorisation (the HKM
//! scaling enters through it), the tau-row elimination, the affine (predictor) direction and
//! its step length, centring, the combined (corrector) direction, the step length and the
//! update. Every way out of the loop is a named [`Exit`]; [`IpmSolver::conclude`] turns it
//! into the status of the run.

use std::time::{Duration, Instant};

use super::info::Phase;
use super::kernels::*;
use super::step::Step;
use super::termination::{Exit, Residuals, Tolerances};
use super::{IpmInfo, IpmSolver, D, D0, D1, DD, NV};
use crate::solver::{RawSolve, RawStatus};

/// Iterations without improvement of the best AlmostSolved iterate before it is returned.
const STALL_ITERATIONS: u32 = 3;
/// Largest max(pres / tol_feas, dres / tol_feas, gap / tol_gap) of a kept best iterate.
const BEST_SCORE_MAX: f64 = 10.0;

/// The run's counters and constants.
pub(super) struct Progress {
    pub(super) iter: u32,
    /// Consecutive steps below 1e-4.
    stalls: u32,
    /// Iterations since the best iterate was last improved.
    since_best: u32,
    /// This iteration's status under the reduced tolerances (see `check_termination`).
    last_reduced: Option<RawStatus>,
    /// The barrier parameter's degree: sum_b dim_b + 1 (tau).
    pub(super) degree: f64,
    norm_c: f64,
    /// When the time limit was last checked (once per iteration), and the longest time
    /// between two checks so far (at the first check: the warm run's, for its cold repeat).
    last_check: Option<Instant>,
    longest_iteration: Duration,
}

/// Whether one more iteration, expected to take as long as the longest one so far, ends
/// within the limit. A limit bounds the solve: the run stops before an iteration that would
/// cross it, not after it (an iteration is about a tenth of a solve).
pub(super) fn another_iteration_fits(elapsed: Duration, longest_iteration: Duration, limit: Duration) -> bool {
    elapsed.saturating_add(longest_iteration) < limit
}

impl IpmSolver {
    /// The main loop, compiled with AVX2 when the processor has it.
    pub(super) fn run(&mut self, start: Instant, time_limit: Option<Duration>) -> RawSolve {
        #[cfg(target_arch = "x86_64")]
        {
            if std::is_x86_feature_detected!("avx2") {
                // SAFETY: the processor supports AVX2 (checked just above).
                return unsafe { self.run_avx2(start, time_limit) };
            }
        }
        self.run_impl(start, time_limit)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn run_avx2(&mut self, start: Instant, time_limit: Option<Duration>) -> RawSolve {
        self.run_impl(start, time_limit)
    }

    // Everything the loop calls is `#[inline(always)]`, so that `run_avx2` compiles all of it
    // with AVX2.
    #[inline(always)]
    fn run_impl(&mut self, start: Instant, time_limit: Option<Duration>) -> RawSolve {
        let started = self.set_start();
        self.clock.lap(Phase::Start);
        let mut p = Progress {
            iter: 0,
            stalls: 0,
            since_best: 0,
            last_reduced: None,
            degree: (self.degree + 1) as f64,
            norm_c: norm2(&self.c),
            last_check: None,
            longest_iteration: self.iteration_estimate,
        };
        if !started {
            let raw = self.conclude(Exit::StartNotDefinite, &p);
            self.clock.lap(Phase::Update);
            return raw;
        }
        self.best_valid = false;
        let exit = loop {
            if let Err(exit) = self.iteration(&mut p, start, time_limit) {
                break exit;
            }
        };
        self.iteration_estimate = p.longest_iteration;
        let raw = self.conclude(exit, &p);
        self.clock.lap(Phase::Update);
        raw
    }

    /// One iteration, phase by phase; `Err` ends the run.
    #[inline(always)]
    fn iteration(&mut self, p: &mut Progress, start: Instant, time_limit: Option<Duration>) -> Result<(), Exit> {
        self.invert_s();
        let r = self.residuals(p);
        let go_on = self.check_termination(&r, p, start, time_limit);
        self.clock.lap(Phase::Residuals);
        go_on?;
        let rhs = self.assemble_schur();
        self.clock.lap(Phase::SchurAssembly);
        let factored = self.factor_schur();
        self.clock.lap(Phase::Factorisation);
        factored?;
        let tau_row = self.eliminate_tau_row(&rhs);
        let affine = self.affine_direction(&r, &rhs, &tau_row);
        self.clock.lap(Phase::Directions);
        let alpha_affine = self.affine_step_length(&affine);
        self.clock.lap(Phase::StepLength);
        let centring = self.centring(&r, &affine, alpha_affine, p.degree);
        let dir = self.combined_direction(&r, &rhs, &tau_row, &affine, &centring);
        self.clock.lap(Phase::Directions);
        let step = self.step_length(&dir);
        self.clock.lap(Phase::StepLength);
        let step = step?;
        if self.settings.trace {
            eprintln!(
                "        alpha_aff {alpha_affine:8.2e} sigma {:8.2e} alpha {:8.2e} dtau {:9.2e}",
                centring.sigma, step.alpha, dir.dtau
            );
        }
        if !step.accepted {
            return Err(Exit::StepRejected);
        }
        self.update(&step, &dir, p);
        self.clock.lap(Phase::Update);
        Ok(())
    }

    /// S^-1 from the factor of S (computed by the last step's backtracking).
    #[inline(always)]
    fn invert_s(&mut self) {
        for blk in self.blocks.iter_mut() {
            blk.zinv_valid = false;
            by_dim!(blk.dim, upper_inverse(&blk.us, &mut blk.usinv));
            by_dim!(blk.dim, transpose(&blk.usinv, &mut blk.lsinv));
            by_dim!(blk.dim, mul_upper_full(&blk.usinv, &blk.lsinv, &mut blk.sinv));
        }
    }

    /// The residuals, objectives and certificate measures of the current iterate (also
    /// recorded in `self.info`).
    #[inline(always)]
    fn residuals(&mut self, p: &Progress) -> Residuals {
        let lmi = self.lmi.as_ref().expect("set up");
        let (tau, kappa, theta) = (self.tau, self.kappa, self.theta);
        let mut fz = [0.0; NV];
        let mut f0z = 0.0;
        let mut sz = 0.0;
        let mut nrz = 0.0;
        let mut ns = 0.0;
        let mut nzz = 0.0;
        for blk in self.blocks.iter() {
            Self::adjoint_add(lmi, blk, &blk.z, &mut fz);
            f0z += Self::f0_dot(blk, &blk.z);
            sz += by_dim!(blk.dim, mdot(&blk.s, &blk.z));
            ns += by_dim!(blk.dim, mdot(&blk.s, &blk.s));
            nzz += by_dim!(blk.dim, mdot(&blk.z, &blk.z));
            nrz += blk.rz0_n2;
        }
        nrz *= theta * theta;
        let mut rx = [0.0; NV];
        let mut cx = 0.0;
        for i in 0..NV {
            rx[i] = fz[i] - self.c[i] * tau;
            cx += self.c[i] * self.x[i];
        }
        let rtau = kappa + cx + f0z;
        let mu = (sz + tau * kappa) / p.degree;
        let nrx = norm2(&rx);
        let nfz = norm2(&fz);
        let nx = norm2(&self.x);
        let nz = nzz.sqrt();
        let pobj = cx / tau;
        let dobj = -f0z / tau;
        // Residuals relative to the data and iterate norms (as clarabel does).
        let pres = nrz.sqrt() / tau / 1f64.max(self.norm_f0 + (nx + ns.sqrt()) / tau);
        let dres = nrx / tau / 1f64.max(p.norm_c + (nx + nz) / tau);
        let gap = (pobj - dobj).abs();
        let rgap = gap / 1f64.max(pobj.abs().min(dobj.abs()));
        // The complementarity gap <S̄, Z̄> = (p - d) + x̄'r̄x + <r̄z, Z̄> differs from the
        // objective gap by residual terms weighted by the iterate: with large iterates,
        // small relative residuals can hide objective errors of ~1e-6, so it is bounded
        // too (relative to max(1, |p|), by tol_compl).
        let rcompl = sz / (tau * tau) / 1f64.max(pobj.abs().min(dobj.abs()));
        let ktratio = kappa / tau;
        // Infeasibility certificate quality on the unnormalised iterate.
        let inf_ratio = if f0z < 0.0 { nfz / 1f64.max(nz) / (-f0z) } else { f64::INFINITY };
        let dinf_ratio = if cx < 0.0 { self.unboundedness_residual() / 1f64.max(nx + ns.sqrt()) / (-cx) } else { f64::INFINITY };
        self.info = IpmInfo {
            iterations: p.iter,
            primal_objective: pobj,
            dual_objective: dobj,
            primal_residual: pres,
            dual_residual: dres,
            tau,
            kappa,
            infeasibility_ratio: inf_ratio,
            phase_times: None,
        };
        Residuals { fz, rx, nrx, rtau, mu, f0z, cx, pres, dres, gap, rgap, rcompl, ktratio, inf_ratio, dinf_ratio }
    }

    /// ||S - F_lin(x)||_F = ||theta rz0 + F0 tau||_F, the residual of an unboundedness
    /// certificate.
    #[inline(always)]
    fn unboundedness_residual(&self) -> f64 {
        let mut n = 0.0;
        for blk in self.blocks.iter() {
            let d = blk.dim;
            for r in 0..d {
                for cc in 0..d {
                    let k = r * D + cc;
                    let v = self.theta * blk.rz0[k] + self.tau * blk.f0[k];
                    n += v * v;
                }
            }
        }
        n.sqrt()
    }

    /// The stopping rules of the module documentation, in order: non-finite residuals, the
    /// full tolerances, the best iterate under the reduced tolerances, the iteration and time
    /// limits, stalled steps.
    #[inline(always)]
    fn check_termination(&mut self, r: &Residuals, p: &mut Progress, start: Instant, time_limit: Option<Duration>) -> Result<(), Exit> {
        let set = self.settings;
        if set.trace {
            let (iter, tau, kappa, info) = (p.iter, self.tau, self.kappa, self.info);
            eprintln!(
                "it {iter:3} mu {:9.2e} tau {tau:9.2e} kappa {kappa:9.2e} p {:12.5e} d {:12.5e} pres {:8.1e} dres {:8.1e} gap {:8.1e} inf {:8.1e}",
                r.mu, info.primal_objective, info.dual_objective, r.pres, r.dres, r.rgap, r.inf_ratio
            );
        }
        if !(r.mu.is_finite() && r.pres.is_finite() && r.dres.is_finite() && r.rtau.is_finite()) {
            return Err(Exit::NonFinite);
        }
        let full = Tolerances {
            feas: set.tol_feas,
            gap: set.tol_gap_abs.max(set.tol_gap_rel),
            compl: set.tol_compl,
            infeas_abs: set.tol_infeas,
            infeas_rel: set.tol_infeas,
            kappa_tau: 1e9,
            almost: false,
        };
        if let Some(st) = r.classify(&full) {
            return Err(Exit::Converged(st));
        }
        let rt = set.reduced_tol;
        let reduced = Tolerances {
            feas: rt * 10.0,
            gap: rt * 5.0,
            compl: f64::INFINITY,
            infeas_abs: 5e-12,
            infeas_rel: rt * 5.0,
            kappa_tau: 1e7,
            almost: true,
        };
        p.last_reduced = r.classify(&reduced);
        // Keep the best iterate that meets the reduced tolerances; near the end the
        // direction (above all dtau) can lose accuracy and the iterates get worse, so
        // after STALL_ITERATIONS without improvement the best one is returned.
        // Only iterates within 10 times the full tolerances qualify, so that the slow
        // approach to an infeasibility certificate is not cut short.
        if p.last_reduced == Some(RawStatus::AlmostSolved) {
            let score = (r.pres / set.tol_feas).max(r.dres / set.tol_feas).max(r.gap.min(r.rgap) / set.tol_gap_abs.max(set.tol_gap_rel));
            if score <= BEST_SCORE_MAX && (!self.best_valid || score < self.best_score) {
                self.save_best(score);
                p.since_best = 0;
            }
        }
        if self.best_valid {
            if p.since_best >= STALL_ITERATIONS {
                return Err(Exit::NoImprovement);
            }
            p.since_best += 1;
        }
        if p.iter >= set.max_iterations {
            return Err(Exit::IterationLimit);
        }
        if let Some(limit) = time_limit {
            let now = Instant::now();
            if let Some(last) = p.last_check {
                p.longest_iteration = p.longest_iteration.max(now.saturating_duration_since(last));
            }
            p.last_check = Some(now);
            if !another_iteration_fits(now.saturating_duration_since(start), p.longest_iteration, limit) {
                return Err(Exit::TimeLimit);
            }
        }
        if p.stalls >= 2 {
            return Err(Exit::SmallSteps);
        }
        Ok(())
    }

    /// Takes the accepted step: x, tau, kappa, theta and Z by alpha times the direction, S
    /// and the factors from the accepted trial point.
    #[inline(always)]
    fn update(&mut self, step: &Step, dir: &super::direction::Direction, p: &mut Progress) {
        let alpha = step.alpha;
        if alpha < 1e-4 {
            p.stalls += 1;
        } else {
            p.stalls = 0;
        }
        self.x = step.x;
        self.tau += alpha * dir.dtau;
        self.kappa += alpha * dir.dkappa;
        self.theta *= 1.0 - alpha * dir.eta;
        for blk in self.blocks.iter_mut() {
            blk.s = blk.t1;
            blk.us = blk.us_t;
            blk.uz = blk.uz_t;
            by_dim!(blk.dim, axpy(alpha, &blk.dz, &mut blk.z));
        }
        p.iter += 1;
    }

    /// The status of a run that ended with `exit`.
    fn conclude(&mut self, exit: Exit, p: &Progress) -> RawSolve {
        let iter = p.iter;
        match exit {
            Exit::Converged(status) => self.finish(status, iter),
            Exit::StartNotDefinite | Exit::NonFinite => self.finish(RawStatus::NumericalError, iter),
            Exit::TimeLimit => self.finish(RawStatus::MaxTime, iter),
            Exit::NoImprovement => self.give_up(None, RawStatus::AlmostSolved, iter),
            Exit::IterationLimit => self.give_up(p.last_reduced, RawStatus::MaxIterations, iter),
            Exit::SmallSteps | Exit::SchurNotDefinite | Exit::StepRejected => {
                self.give_up(p.last_reduced, RawStatus::NumericalError, iter)
            }
        }
    }

    /// Snapshot of the current iterate (it meets the reduced tolerances).
    fn save_best(&mut self, score: f64) {
        self.best_valid = true;
        self.best_score = score;
        self.best_x = self.x;
        self.best_tkt = (self.tau, self.kappa, self.theta);
        self.best_info = self.info;
        for blk in self.blocks.iter_mut() {
            blk.s_best = blk.s;
            blk.z_best = blk.z;
        }
    }

    /// Ends a run that cannot continue: the best iterate that met the reduced tolerances
    /// (AlmostSolved) if there is one, else the current iterate with its reduced status
    /// `current` or `otherwise`.
    fn give_up(&mut self, current: Option<RawStatus>, otherwise: RawStatus, iter: u32) -> RawSolve {
        if self.best_valid && current != Some(RawStatus::AlmostSolved) {
            self.x = self.best_x;
            (self.tau, self.kappa, self.theta) = self.best_tkt;
            self.info = self.best_info;
            for blk in self.blocks.iter_mut() {
                blk.s = blk.s_best;
                blk.z = blk.z_best;
            }
            return self.finish(RawStatus::AlmostSolved, iter);
        }
        self.finish(current.unwrap_or(otherwise), iter)
    }

    /// The returned point x / tau; a solved run's point is kept for the next warm start.
    fn finish(&mut self, status: RawStatus, iterations: u32) -> RawSolve {
        let mut x = [0.0; NV];
        let tau = self.tau;
        if tau > 0.0 && tau.is_finite() {
            for i in 0..NV {
                x[i] = self.x[i] / tau;
            }
        }
        self.info.iterations = iterations;
        if matches!(status, RawStatus::Solved | RawStatus::AlmostSolved) {
            self.warm_valid = true;
            self.warm_x = x;
            for (b, blk) in self.blocks.iter().enumerate() {
                for k in 0..DD {
                    self.warm_s[b][k] = blk.s[k] / tau;
                    self.warm_z[b][k] = blk.z[k] / tau;
                }
            }
        } else if status != RawStatus::MaxTime {
            // A run cut short by its time limit says nothing against the last solution, which
            // stays the next warm start: a cold start takes about half as many iterations
            // again, so under a tight budget one miss would make every later solve miss.
            self.warm_valid = false;
        }
        RawSolve { status, x, iterations }
    }
}
