//! Asynchronous gain update: the control step never waits for the solver.
//!
//! The step applies u = u_d + F e(k) at once with the latest accepted gain, and hands the
//! newest problem to a worker thread that solves it (latest wins: a problem not yet picked up
//! is overwritten). The gain's age — steps between the state it was solved for and the state
//! it is applied to — is reported. The step itself takes two uncontended mutex locks and no
//! allocation; the solver's cost moves off the loop's critical path.

use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use nalgebra::Matrix2x5;
use shared::config::Config;
use shared::model::{InputGains, State};
use shared::reference::{Reference, ReferencePoint};

use lmi::formulation::{empty_problem, fill_problem, model_error, structural_infeasibility, world_error, ModelSpec};
use crate::law::{bound_input, ControlLaw, ControlOutput, GainSource};
use lmi::problem::ProblemData;
use lmi::solver::{solve_and_verify, LmiSolver, SolveOutcome, SolveStatus};

struct Request {
    step: u64,
    data: ProblemData,
}

struct Completed {
    step: u64,
    outcome: SolveOutcome,
}

#[derive(Default)]
struct Slots {
    request: Option<Request>,
    completed: Option<Completed>,
    /// Time limit of the next solves (changed by `set_budget`).
    budget: Option<Duration>,
    stop: bool,
}

struct Shared {
    slots: Mutex<Slots>,
    wake: Condvar,
}

pub struct AsyncRhc {
    spec: ModelSpec,
    reference: Reference,
    nominal: InputGains,
    data: ProblemData,
    shared: Arc<Shared>,
    worker: Option<JoinHandle<()>>,
    /// Gain in use, the step of the state it was solved for, and its gamma.
    gain: Option<(Matrix2x5<f64>, u64, f64)>,
    /// Q and gamma of the solve that produced `gain` (None for the initial gain).
    certificate: Option<crate::law::Certificate>,
    last_status: SolveStatus,
    step: u64,
    structural: Option<String>,
}

impl AsyncRhc {
    pub fn new(config: &Config, spec: ModelSpec, mut solver: Box<dyn LmiSolver>, budget: Option<Duration>) -> AsyncRhc {
        let shared = Arc::new(Shared { slots: Mutex::new(Slots { budget, ..Slots::default() }), wake: Condvar::new() });
        let tolerance = config.controller.verify_tolerance;
        let worker_shared = Arc::clone(&shared);
        let worker = std::thread::Builder::new()
            .name("lmi-solver".into())
            .spawn(move || {
                // the loop answers every state with the newest gain: the solve must not hold it
                let _ = runtime::rt::demote_current_thread();
                loop {
                    let (request, budget) = {
                        let mut slots = worker_shared.slots.lock().unwrap_or_else(|p| p.into_inner());
                        loop {
                            if slots.stop {
                                return;
                            }
                            if let Some(r) = slots.request.take() {
                                break (r, slots.budget);
                            }
                            slots = worker_shared.wake.wait(slots).unwrap_or_else(|p| p.into_inner());
                        }
                    };
                    let outcome = solve_and_verify(solver.as_mut(), &request.data, budget, tolerance);
                    let mut slots = worker_shared.slots.lock().unwrap_or_else(|p| p.into_inner());
                    slots.completed = Some(Completed { step: request.step, outcome });
                }
            })
            .expect("spawn the solver thread");
        AsyncRhc {
            data: empty_problem(&spec),
            spec,
            reference: config.reference.reference(),
            nominal: config.nominal().gains(),
            shared,
            worker: Some(worker),
            gain: None,
            last_status: SolveStatus::Solved,
            step: 0,
            structural: None,
            certificate: None,
        }
    }

    /// Blocks until the worker has finished every posted problem or `timeout` passes; for
    /// tests and orderly shutdown, never called by the loop.
    pub fn wait_idle(&self, timeout: Duration) -> bool {
        let start = Instant::now();
        while start.elapsed() < timeout {
            {
                let slots = self.shared.slots.lock().unwrap_or_else(|p| p.into_inner());
                if slots.request.is_none() && slots.completed.is_some() {
                    return true;
                }
            }
            std::thread::sleep(Duration::from_millis(1));
        }
        false
    }
}

impl ControlLaw for AsyncRhc {
    fn name(&self) -> &'static str {
        "online-async"
    }

    fn update(&mut self, t: f64, z: &State) -> ControlOutput {
        let reference = self.reference.at(t);
        let u_d = reference.feed_forward(&self.nominal);
        let u_d_norm = u_d.norm();
        fill_problem(&self.spec, z, &reference, u_d_norm, &mut self.data);
        if self.step == 0 {
            self.structural = structural_infeasibility(&self.data);
        }
        let mut fresh = None;
        {
            let mut slots = self.shared.slots.lock().unwrap_or_else(|p| p.into_inner());
            if let Some(done) = slots.completed.take() {
                fresh = Some(done);
            }
            slots.request = Some(Request { step: self.step, data: self.data.clone() });
        }
        self.shared.wake.notify_one();
        let (mut solve_time, mut iterations) = (Duration::ZERO, 0);
        let mut source = GainSource::Fallback;
        if let Some(done) = fresh {
            self.last_status = done.outcome.status;
            solve_time = done.outcome.solve_time;
            iterations = done.outcome.iterations;
            if let Some((solution, f)) = done.outcome.accepted {
                self.gain = Some((f, done.step, solution.gamma));
                self.certificate = Some(crate::law::Certificate { q: solution.q, gamma: solution.gamma });
                source = GainSource::Fresh;
            }
        }
        let e_world = world_error(z, &reference.z);
        let e_model = model_error(self.spec.formulation, &e_world, reference.z[2]);
        let (u_e, input_clamped, gamma) = match self.gain {
            Some((f, _, gamma)) => {
                let (u_e, clamped) = bound_input(f * e_model, u_d_norm, self.spec.u_max);
                (u_e, clamped, (source == GainSource::Fresh).then_some(gamma))
            }
            None => {
                source = GainSource::None;
                (shared::model::Input::zeros(), false, None)
            }
        };
        self.step += 1;
        ControlOutput {
            u: u_d + u_e,
            u_e,
            u_d,
            e_world,
            gamma,
            status: self.last_status,
            gain_source: source,
            solve_time,
            iterations,
            input_clamped,
        }
    }

    fn set_initial_gain(&mut self, gain: Matrix2x5<f64>) {
        // Counts as solved for step 0; gamma is not reported for it.
        self.gain = Some((gain, 0, f64::NAN));
    }

    fn set_budget(&mut self, budget: Option<Duration>) {
        self.shared.slots.lock().unwrap_or_else(|p| p.into_inner()).budget = budget;
    }

    fn certificate(&self) -> Option<crate::law::Certificate> {
        self.certificate
    }

    fn gain_age_steps(&self) -> u64 {
        // update() has already advanced `step` past the state it just used.
        self.gain.map_or(0, |(_, solved_for, _)| self.step.saturating_sub(1).saturating_sub(solved_for))
    }

    fn reference_at(&self, t: f64) -> ReferencePoint {
        self.reference.at(t)
    }

    fn structural_infeasibility(&self) -> Option<String> {
        self.structural.clone()
    }
}

impl Drop for AsyncRhc {
    fn drop(&mut self) {
        if let Ok(mut slots) = self.shared.slots.lock() {
            slots.stop = true;
        }
        self.shared.wake.notify_all();
        if let Some(worker) = self.worker.take() {
            let _ = worker.join();
        }
    }
}
