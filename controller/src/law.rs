//! The receding-horizon control law: one `update` per sample, u = u_d + F e.
//!
//! Like a ros2_control controller, [`RhcController::update`] only maps a measurement to a
//! command; reading and writing the plant is the caller's business. The solve has an
//! explicit budget (the solver's time limit); when the step's problem is infeasible, the
//! solver fails, the solution does not verify, or the budget runs out, the last accepted
//! gain is used (in Kothare's method the previous gain remains stabilising); with no gain
//! yet, u = u_d. Whatever the gain, the output stage keeps ||u|| <= u_max.

use std::time::{Duration, Instant};

use nalgebra::{Matrix2, Matrix2x5, Matrix5, Vector5};
use shared::choice::GainUpdate;
use shared::config::{Config, Formulation, VertexSet};
use shared::model::{integrate_zoh, Input, State};
use shared::reference::{Reference, ReferencePoint};

use lmi::formulation::{empty_problem, fill_problem, model_error, structural_infeasibility, world_error, ModelSpec};
use lmi::problem::{accepts, sym_sqrt, ProblemData};
use lmi::solver::{solve_and_verify, LmiSolver, RawStatus, SolveOutcome, SolveStatus};

/// What a step's accepted solve certifies: the ellipsoid e' Q^-1 e <= 1 and V = gamma e' Q^-1 e
/// (checked on line by [`crate::assurance`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Certificate {
    pub q: Matrix5<f64>,
    pub gamma: f64,
}

/// Where this step's gain came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GainSource {
    /// Solved and verified at this step.
    Fresh,
    /// Solved in the previous period for the state the nominal model predicted for this step,
    /// and verified at this step on the problem of the measured state (gain update `ahead`).
    Ahead,
    /// The last accepted gain (this step's solve did not produce one).
    Fallback,
    /// No gain accepted yet: u = u_d.
    None,
    /// The command sent was the safe-state command, not the law's (`--on-outside-design
    /// safe-state` after `outside_design`).
    SafeState,
}

impl GainSource {
    pub fn name(&self) -> &'static str {
        match self {
            GainSource::Fresh => "fresh",
            GainSource::Ahead => "ahead",
            GainSource::Fallback => "fallback",
            GainSource::None => "none",
            GainSource::SafeState => "safe_state",
        }
    }
}

/// Everything one control step produced.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ControlOutput {
    pub u: Input,
    pub u_e: Input,
    pub u_d: Input,
    /// e = z - z_d in the world frame (the paper's e1..e5).
    pub e_world: Vector5<f64>,
    /// gamma of this step's accepted solution.
    pub gamma: Option<f64>,
    pub status: SolveStatus,
    pub gain_source: GainSource,
    pub solve_time: Duration,
    pub iterations: u32,
    /// The output stage had to scale u_e down to keep ||u|| <= u_max.
    pub input_clamped: bool,
}

impl ControlOutput {
    /// A step answered with the safe-state command `u` without running the law: no solve,
    /// no gain (`u_d` the reference's feed-forward at the step).
    pub fn not_solved(z: &State, reference: &ReferencePoint, u_d: Input, (u, clipped): (Input, bool)) -> ControlOutput {
        ControlOutput {
            u,
            u_e: u - u_d,
            u_d,
            e_world: world_error(z, &reference.z),
            gamma: None,
            status: SolveStatus::NotSolved,
            gain_source: GainSource::SafeState,
            solve_time: Duration::ZERO,
            iterations: 0,
            input_clamped: clipped,
        }
    }

    /// This step as sent when the safe-state command `u` (`clipped` to the input bound, or
    /// not) replaced the law's: the record shows the command sent; the solve's fields stay.
    pub fn with_safe_command(self, u: Input, clipped: bool) -> ControlOutput {
        ControlOutput { u, u_e: u - self.u_d, gain_source: GainSource::SafeState, input_clamped: clipped, ..self }
    }
}

/// A step with no time left for a solve: as a solve the budget cut, before it began.
const NO_TIME: SolveOutcome = SolveOutcome { status: SolveStatus::BudgetExceeded, raw: RawStatus::MaxTime, accepted: None, verification: None, iterations: 0, solve_time: Duration::ZERO };

/// The solver's time limit: the budget, cut to what is left before the deadline if one is
/// set. None: nothing is left, the solve is not started.
fn time_left(budget: Option<Duration>, deadline: Option<Instant>) -> Option<Option<Duration>> {
    let Some(deadline) = deadline else {
        return Some(budget);
    };
    let left = deadline.saturating_duration_since(Instant::now());
    (!left.is_zero()).then(|| Some(budget.map_or(left, |b| b.min(left))))
}

/// A control law as the loops see it: a measurement in, a command out.
pub trait ControlLaw: Send {
    fn name(&self) -> &'static str;
    /// One control step for the state z measured at time t.
    fn update(&mut self, t: f64, z: &State) -> ControlOutput;
    /// Steps between the state the applied gain was computed for and the current one
    /// (0 for a synchronous law).
    fn gain_age_steps(&self) -> u64 {
        0
    }
    /// The reference the law tracks.
    fn reference_at(&self, t: f64) -> ReferencePoint;
    /// Installs a gain to fall back on before any step's own solve succeeds (see
    /// [`initial_gain`]). Laws without an online solve ignore it.
    fn set_initial_gain(&mut self, _gain: Matrix2x5<f64>) {}
    /// Changes the solve budget of later steps.
    fn set_budget(&mut self, _budget: Option<Duration>) {}
    /// The latest time the answer of the coming call is still useful (`update`: this step's;
    /// `after_answer`: the next step's, whose solution is prepared there): a law bounds its
    /// solves by it as well as by its budget. Set by realtime loops; None: the budget alone.
    fn set_deadline(&mut self, _deadline: Option<Instant>) {}
    /// Called once the command `u` for the state z at time t has been sent: a law that solves
    /// ahead (gain update `ahead`) solves the next step's problem here, off the answer's path.
    fn after_answer(&mut self, _t: f64, _z: &State, _u: &Input) {}
    /// Called before any step with the state and time the run is configured to start from: a
    /// law that solves ahead solves the first step's problem here, so that the first answer
    /// does not wait for a solve either.
    fn before_first_step(&mut self, _t: f64, _z: &State) {}
    /// Called before a step whose state says the plant did not apply the previous command
    /// over the last period (it held an earlier one, or was in its safe state): a law that
    /// solves ahead then answers a step its prediction misses with the last accepted gain at
    /// once, rather than solving on a loop that is late already.
    fn command_not_applied(&mut self) {}
    /// Why the problem is infeasible by construction, if it is.
    fn structural_infeasibility(&self) -> Option<String> {
        None
    }
    /// Q and gamma behind the gain the last step applied (see `assurance`); None when the
    /// gain has none (no gain yet, or the initial gain installed before the first solve).
    fn certificate(&self) -> Option<Certificate> {
        None
    }
}

/// The output stage: u = u_d + u_e with ||u_e|| <= u~max = u_max - ||u_d||, hence
/// ||u|| <= u_max. Returns the (possibly scaled) u_e and whether it was scaled.
#[inline]
pub fn bound_input(u_e: Input, u_d_norm: f64, u_max: f64) -> (Input, bool) {
    // The LMI guarantees the bound for a fresh gain up to solver accuracy, a fallback gain
    // only while e stays in its ellipsoid: this is the last line of defence.
    let u_tilde = (u_max - u_d_norm).max(0.0);
    let norm = u_e.norm();
    if norm <= u_tilde {
        (u_e, false)
    } else if norm.is_finite() && norm > 0.0 {
        (u_e * (u_tilde / norm), true)
    } else {
        (Input::zeros(), true)
    }
}

/// Solves, without a budget and with its own solver instance, the problem for the state z at
/// time t: the gain a loop can install before it starts, so that every fallback has one.
/// A separate solver keeps the law's own solver history (and so its results) untouched.
pub fn initial_gain(config: &Config, spec: &ModelSpec, solver: &mut dyn LmiSolver, t: f64, z: &State) -> Option<Matrix2x5<f64>> {
    let reference = config.reference.reference().at(t);
    let u_d_norm = reference.feed_forward(&config.nominal().gains()).norm();
    let mut data = empty_problem(spec);
    fill_problem(spec, z, &reference, u_d_norm, &mut data);
    solve_and_verify(solver, &data, None, config.controller.verify_tolerance).accepted.map(|(_, f)| f)
}

/// Builds the model spec of a configuration.
pub fn model_spec(config: &Config, formulation: Formulation, vertices: VertexSet) -> ModelSpec {
    let nominal = config.nominal();
    let q1 = Matrix5::from_fn(|i, j| config.weights.q1[i][j]);
    let r = Matrix2::from_fn(|i, j| config.weights.r[i][j]);
    ModelSpec {
        formulation,
        vertices,
        period_s: config.simulation.period_s,
        beta: config.uncertainty.beta_interval(&nominal),
        alpha: config.uncertainty.alpha_interval(&nominal),
        q1_sqrt: sym_sqrt(&q1),
        r_sqrt: sym_sqrt(&r),
        u_max: config.limits.u_max,
    }
}

pub struct RhcController {
    spec: ModelSpec,
    reference: Reference,
    nominal: shared::model::InputGains,
    solver: Box<dyn LmiSolver>,
    budget: Option<Duration>,
    /// The latest time the coming call's answer is useful ([`ControlLaw::set_deadline`]).
    deadline: Option<Instant>,
    verify_tolerance: f64,
    data: ProblemData,
    last_gain: Option<Matrix2x5<f64>>,
    /// Q and gamma of the last accepted solve (that of `last_gain` once a step has solved).
    certificate: Option<Certificate>,
    /// Gain update `ahead`: the next step's problem, solved after each answer.
    ahead: Option<Ahead>,
}

/// The state of gain update `ahead` (see [`RhcController::solving_ahead`]).
struct Ahead {
    /// The predicted state's error is scaled by 1 + margin in the problem solved ahead, so
    /// that a measured error up to that factor larger still lies in the solution's ellipsoid.
    margin: f64,
    /// The part of the budget a solve at the step may take: the synchronous law's budget over
    /// the solve ahead's (0.9 T of 1.6 T by default).
    at_step_share: f64,
    rk4_substeps: u32,
    /// The predicted problem (kept to stay allocation-free).
    data: ProblemData,
    /// The solve for the step at time `.0`.
    prepared: Option<(f64, SolveOutcome)>,
    /// The loop said the command the prediction assumed was not applied.
    void: bool,
}

impl RhcController {
    pub fn new(
        config: &Config,
        spec: ModelSpec,
        solver: Box<dyn LmiSolver>,
        budget: Option<Duration>,
    ) -> RhcController {
        RhcController {
            data: empty_problem(&spec),
            spec,
            reference: config.reference.reference(),
            nominal: config.nominal().gains(),
            solver,
            budget,
            deadline: None,
            verify_tolerance: config.controller.verify_tolerance,
            last_gain: None,
            certificate: None,
            ahead: None,
        }
    }

    /// Gain update `ahead`: after each answer (see [`ControlLaw::after_answer`]) the law
    /// predicts the next sample's state with the nominal model under the command it sent,
    /// solves that step's problem (its error scaled by 1 + `config.controller.ahead_margin`)
    /// within the budget, and at the next step applies that solution's gain if the solution
    /// passes the verification on the problem of the measured state: a gain certified for the
    /// step, with the solve off the answer's critical path (a solution made for an earlier
    /// step whose state the loop skipped is judged the same way). A step without one (after a
    /// rejected sample, or the first of a controller joining a running plant) and one whose
    /// solution fails on the measured state solves at once, as the synchronous law, within
    /// the synchronous law's share of the budget, unless the plant did not apply the command
    /// the prediction assumed ([`ControlLaw::command_not_applied`]) and the law has a gain of
    /// its own: the step then answers with it; a step whose solve ahead ran out of budget or
    /// failed answers with the last accepted gain, as a synchronous miss does.
    /// The first step's problem is solved before the run for the configured initial state
    /// ([`ControlLaw::before_first_step`]).
    pub fn solving_ahead(mut self, config: &Config) -> RhcController {
        self.ahead = Some(Ahead {
            margin: config.controller.ahead_margin,
            at_step_share: config.controller.budget_fraction(GainUpdate::Sync) / config.controller.budget_fraction(GainUpdate::Ahead),
            rk4_substeps: config.simulation.rk4_substeps,
            data: empty_problem(&self.spec),
            prepared: None,
            void: false,
        });
        self
    }

    pub fn spec(&self) -> &ModelSpec {
        &self.spec
    }

    pub fn solver_name(&self) -> &'static str {
        self.solver.name()
    }

    pub fn last_gain(&self) -> Option<Matrix2x5<f64>> {
        self.last_gain
    }

    /// The problem data of the most recent step (for diagnostics and benchmarks).
    pub fn problem(&self) -> &ProblemData {
        &self.data
    }

    pub fn reference_at(&self, t: f64) -> ReferencePoint {
        self.reference.at(t)
    }

    /// Why this step's problem is infeasible by construction, if it is.
    pub fn structural_infeasibility(&self) -> Option<String> {
        structural_infeasibility(&self.data)
    }

    /// One control step for the state z measured at time t.
    pub fn update(&mut self, t: f64, z: &State) -> ControlOutput {
        let reference = self.reference.at(t);
        let u_d = reference.feed_forward(&self.nominal);
        let u_d_norm = u_d.norm();
        fill_problem(&self.spec, z, &reference, u_d_norm, &mut self.data);
        // The plant held an earlier command: the loop is late already, and a solve now would
        // make this answer late too. Once this law has a gain of its own (not the start-up
        // gain, made for z(0)), such a step answers with it at once and the next one is solved
        // ahead again.
        let void = self.ahead.as_mut().is_some_and(|a| std::mem::take(&mut a.void));
        let late = void && self.certificate.is_some();
        // the gain's source if the outcome carries a solution (without one: fallback or none)
        let (outcome, solved_as) = match self.take_prepared(t) {
            Some(prepared) => match self.checked_on_this_step(prepared) {
                Ok(checked) => (checked, GainSource::Ahead),
                Err(refuted) if late => (refuted, GainSource::Fallback),
                Err(_) => (self.solve_now(), GainSource::Fresh),
            },
            // no solution to check and no time to solve: as a solve the budget cut
            None if late => (NO_TIME, GainSource::Fallback),
            None => (self.solve_now(), GainSource::Fresh),
        };
        let (gain, source, gamma) = match outcome.accepted {
            Some((solution, f)) => {
                self.last_gain = Some(f);
                self.certificate = Some(Certificate { q: solution.q, gamma: solution.gamma });
                (Some(f), solved_as, Some(solution.gamma))
            }
            None => match self.last_gain {
                Some(f) => (Some(f), GainSource::Fallback, None),
                None => (None, GainSource::None, None),
            },
        };
        let e_world = world_error(z, &reference.z);
        let e_model = model_error(self.spec.formulation, &e_world, reference.z[2]);
        let (u_e, input_clamped) = bound_input(gain.map_or(Input::zeros(), |f| f * e_model), u_d_norm, self.spec.u_max);
        ControlOutput {
            u: u_d + u_e,
            u_e,
            u_d,
            e_world,
            gamma,
            status: outcome.status,
            gain_source: source,
            solve_time: outcome.solve_time,
            iterations: outcome.iterations,
            input_clamped,
        }
    }

    fn solve_now(&mut self) -> SolveOutcome {
        // solving ahead, a solve at the step is on the answer's path: the synchronous law's
        // share of the budget
        let budget = match &self.ahead {
            Some(a) => self.budget.map(|b| b.mul_f64(a.at_step_share)),
            None => self.budget,
        };
        match time_left(budget, self.deadline) {
            Some(budget) => solve_and_verify(self.solver.as_mut(), &self.data, budget, self.verify_tolerance),
            None => NO_TIME,
        }
    }

    /// The solve made ahead for the step at time t (taken: used once), or the one made for the
    /// step before if it produced a solution: when the loop skipped that step's state, its
    /// solution may still pass on this step's problem, which alone decides. Anything older
    /// (the first step's problem, for a controller that joins a running plant) is not used.
    fn take_prepared(&mut self, t: f64) -> Option<SolveOutcome> {
        let (at, outcome) = self.ahead.as_mut()?.prepared.take()?;
        let period = self.spec.period_s;
        let step_before = outcome.accepted.is_some() && (t - period - at).abs() < 0.5 * period;
        (at == t || step_before).then_some(outcome)
    }

    /// A solve made ahead, judged on this step's problem (in `self.data`): Ok with its
    /// solution if that passes the verification there, or with its own outcome if it produced
    /// none (a budget or solver miss answers with the fallback gain, as in the synchronous
    /// law); Err with a `verification_failed` outcome when its solution fails on the measured
    /// state.
    fn checked_on_this_step(&self, mut prepared: SolveOutcome) -> Result<SolveOutcome, SolveOutcome> {
        let Some((solution, _)) = prepared.accepted else {
            return Ok(prepared);
        };
        let start = std::time::Instant::now();
        let holds = accepts(&self.data, &solution, self.verify_tolerance);
        prepared.solve_time += start.elapsed();
        if holds {
            Ok(prepared)
        } else {
            Err(SolveOutcome { status: SolveStatus::VerificationFailed, accepted: None, ..prepared })
        }
    }

    /// Gain update `ahead`: solves the next step's problem for the state the nominal model
    /// predicts from z under the sent command u (see [`RhcController::solving_ahead`]).
    fn solve_ahead(&mut self, t: f64, z: &State, u: &Input) {
        let Some(ahead) = self.ahead.as_ref() else {
            return;
        };
        let period = self.spec.period_s;
        // the next sample's time as the loops compute it (k T), to the bit: the problem solved
        // ahead is then that of the measured step whenever the prediction is exact
        let t_next = ((t / period).round() + 1.0) * period;
        let z_next = integrate_zoh(&self.nominal, z, u, period, ahead.rk4_substeps);
        self.solve_for(t_next, &z_next);
    }

    /// Gain update `ahead`: solves, for the step at time t, the problem of the expected state z.
    fn solve_for(&mut self, t: f64, z: &State) {
        let Some(ahead) = self.ahead.as_mut() else {
            return;
        };
        let reference = self.reference.at(t);
        let u_d_norm = reference.feed_forward(&self.nominal).norm();
        fill_problem(&self.spec, z, &reference, u_d_norm, &mut ahead.data);
        ahead.data.e *= 1.0 + ahead.margin;
        let outcome = match time_left(self.budget, self.deadline) {
            Some(budget) => solve_and_verify(self.solver.as_mut(), &ahead.data, budget, self.verify_tolerance),
            // judged at its step as a solve the budget cut: the fallback gain at once
            None => NO_TIME,
        };
        ahead.prepared = Some((t, outcome));
    }
}

impl ControlLaw for RhcController {
    fn name(&self) -> &'static str {
        "online"
    }

    fn set_initial_gain(&mut self, gain: Matrix2x5<f64>) {
        self.last_gain = Some(gain);
        self.certificate = None;
    }

    fn certificate(&self) -> Option<Certificate> {
        self.certificate
    }

    fn set_budget(&mut self, budget: Option<Duration>) {
        self.budget = budget;
    }

    fn set_deadline(&mut self, deadline: Option<Instant>) {
        self.deadline = deadline;
    }

    fn update(&mut self, t: f64, z: &State) -> ControlOutput {
        RhcController::update(self, t, z)
    }

    fn after_answer(&mut self, t: f64, z: &State, u: &Input) {
        self.solve_ahead(t, z, u);
    }

    fn before_first_step(&mut self, t: f64, z: &State) {
        self.solve_for(t, z);
    }

    fn command_not_applied(&mut self) {
        if let Some(ahead) = self.ahead.as_mut() {
            ahead.void = true;
        }
    }

    fn reference_at(&self, t: f64) -> ReferencePoint {
        self.reference.at(t)
    }

    fn structural_infeasibility(&self) -> Option<String> {
        structural_infeasibility(&self.data)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn output_stage_keeps_the_bound() {
        let (u, clamped) = bound_input(Input::new(3.0, 4.0), 0.0, 4.0);
        assert!(clamped && (u.norm() - 4.0).abs() < 1e-12 && (u[0] / u[1] - 0.75).abs() < 1e-12);
        let (u, clamped) = bound_input(Input::new(1.0, 1.0), 1.0, 4.0);
        assert!(!clamped && u == Input::new(1.0, 1.0));
        let (u, clamped) = bound_input(Input::new(f64::NAN, 1.0), 0.0, 4.0);
        assert!(clamped && u == Input::zeros());
        let (u, _) = bound_input(Input::new(1.0, 0.0), 5.0, 4.0);
        assert_eq!(u, Input::zeros());
    }
}
