//! Gain update `ahead` off line: the gain it applies, when it solves at the step instead, and
//! what its margin changes. The paper's scenario with the IPM, 200 steps per run.

use controller::law::{model_spec, ControlLaw, GainSource, RhcController};
use controller::offline::{make_solver, simulate_case, SolverKind};
use controller::records::StepRecord;
use lmi::solver::SolveStatus;
use shared::config::{Config, PlantCase};
use shared::model::Input;

fn law(config: &Config, ahead: bool) -> RhcController {
    let spec = model_spec(config, config.controller.formulation, config.controller.vertices);
    let law = RhcController::new(config, spec, make_solver(SolverKind::Ipm), None);
    if ahead {
        law.solving_ahead(config)
    } else {
        law
    }
}

fn run(config: &Config, ahead: bool, mass_scale: f64) -> Vec<StepRecord> {
    let mut law = law(config, ahead);
    let case = PlantCase { mass_scale, inertia_scale: mass_scale };
    simulate_case(config, &mut law, &case, |_| Ok(()), |_, _| {}, None).expect("no sink to fail")
}

fn count(records: &[StepRecord], source: GainSource) -> usize {
    records.iter().filter(|r| r.output.gain_source == source).count()
}

#[test]
fn on_the_nominal_plant_ahead_applies_the_synchronous_laws_commands_bit_for_bit() {
    // The nominal model predicts the nominal plant exactly (the same integrator), so every
    // problem solved ahead is the measured step's, solved from the same warm start.
    let config = Config::default();
    let sync = run(&config, false, 1.0);
    let ahead = run(&config, true, 1.0);
    assert_eq!(sync.len(), ahead.len());
    assert_eq!(count(&ahead, GainSource::Ahead), ahead.len(), "the first step's problem too is solved before the run");
    for (s, a) in sync.iter().zip(&ahead) {
        let bits = |r: &StepRecord| (r.output.u[0].to_bits(), r.output.u[1].to_bits(), r.output.gamma.map(f64::to_bits), r.output.iterations);
        assert_eq!(bits(s), bits(a), "step at t = {}", s.t);
        assert_eq!(s.output.gain_source, GainSource::Fresh);
    }
}

#[test]
fn a_prediction_the_measured_state_refutes_is_solved_again_at_the_step() {
    // 1.5 x mass and inertia: the nominal model mispredicts every step; where the measured
    // error leaves the solution's ellipsoid the step solves its own problem.
    let config = Config::default();
    let records = run(&config, true, 1.5);
    let (ahead, fresh) = (count(&records, GainSource::Ahead), count(&records, GainSource::Fresh));
    assert_eq!(ahead + fresh, records.len(), "every step solved: no fallback, no step without a gain");
    assert!(ahead > records.len() / 2 && fresh > 0, "ahead {ahead}, fresh {fresh}");
    for r in &records {
        assert_eq!(r.output.status, SolveStatus::Solved, "t = {}", r.t);
        // the certificate behind every applied gain holds for the measured error: e' Q^-1 e
        // <= 1, resolved while gamma is not at the solver's absolute accuracy (it falls to
        // about 1e-9 in the last seconds)
        let ellipsoid = r.assurance.ellipsoid.expect("a certificate at every step");
        if r.output.gamma.expect("solved") >= 1e-3 {
            assert!(ellipsoid <= 1.0 + 1e-3, "t = {}: e' Q^-1 e = {ellipsoid} ({:?})", r.t, r.output.gain_source);
        }
    }
    // the same plant under the synchronous law tracks as well, to the centimetre
    let sync = run(&config, false, 1.5);
    let final_error = |rs: &[StepRecord]| rs.last().unwrap().position_error();
    assert!((final_error(&records) - final_error(&sync)).abs() < 1e-2, "ahead {} sync {}", final_error(&records), final_error(&sync));
}

#[test]
fn a_margin_keeps_mispredicted_steps_on_the_gain_solved_ahead() {
    let mut config = Config::default();
    let without = count(&run(&config, true, 1.5), GainSource::Fresh);
    config.controller.ahead_margin = 0.05;
    let records = run(&config, true, 1.5);
    let with = count(&records, GainSource::Fresh);
    assert!(with < without, "solved at the step: {with} with a 5 % margin, {without} without");
    // the margin shrinks the solution's ellipsoid around the predicted error
    let mut values: Vec<f64> = records.iter().filter_map(|r| r.assurance.ellipsoid).collect();
    values.sort_by(f64::total_cmp);
    let median = values[values.len() / 2];
    assert!(median < 0.95, "median e' Q^-1 e {median} with margin 0.05 (about 1/1.05^2 expected)");
}

#[test]
fn after_a_command_the_plant_did_not_apply_a_refuted_step_answers_with_the_last_gain() {
    // The loop says so when the plant held an earlier command: solving then would make a late
    // loop later still. Here it says so at every step, on the 1.5 x plant.
    let config = Config::default();
    let mut law = law(&config, true);
    let sim = &config.simulation;
    let truth = config.nominal().with_scales(1.5, 1.5).gains();
    let mut z = sim.initial_state();
    law.before_first_step(0.0, &z);
    let (mut ahead, mut fallback) = (0, 0);
    let mut last_gamma = None;
    for k in 0..60 {
        let t = k as f64 * sim.period_s;
        if k > 0 {
            law.command_not_applied();
        }
        let out = law.update(t, &z);
        match out.gain_source {
            GainSource::Ahead => {
                ahead += 1;
                last_gamma = out.gamma;
            }
            GainSource::Fallback => {
                fallback += 1;
                assert_eq!(out.status, SolveStatus::VerificationFailed, "t = {t}");
                // the certificate is still the last accepted solve's
                assert_eq!(law.certificate().map(|c| c.gamma), last_gamma, "t = {t}");
            }
            other => panic!("t = {t}: {other:?}, no solve at the step"),
        }
        law.after_answer(t, &z, &out.u);
        z = shared::model::integrate_zoh(&truth, &z, &out.u, sim.period_s, sim.rk4_substeps);
    }
    assert!(ahead > 0 && fallback > 0, "ahead {ahead}, fallback {fallback}");
}

#[test]
fn a_step_after_a_skipped_state_judges_the_solution_made_for_the_skipped_one() {
    // The loop skipped the state of step 20 (it was late) and the plant held u(19) over it;
    // at step 21 the solution made for step 20 is judged on step 21's problem, and with the
    // hold said, the step answers at once either way: no solve at the step.
    let config = Config::default();
    let mut law = law(&config, true);
    let sim = &config.simulation;
    let truth = config.nominal().gains();
    let mut z = sim.initial_state();
    law.before_first_step(0.0, &z);
    let step = |k: u64| k as f64 * sim.period_s;
    let mut u = shared::model::Input::zeros();
    for k in 0..20 {
        let out = law.update(step(k), &z);
        assert_eq!(out.gain_source, GainSource::Ahead, "step {k}");
        law.after_answer(step(k), &z, &out.u);
        u = out.u;
        z = shared::model::integrate_zoh(&truth, &z, &u, sim.period_s, sim.rk4_substeps);
    }
    // step 20 never reaches the law; the plant holds u(19) for two periods
    z = shared::model::integrate_zoh(&truth, &z, &u, sim.period_s, sim.rk4_substeps);
    law.command_not_applied();
    let out = law.update(step(21), &z);
    assert_ne!(out.gain_source, GainSource::Fresh, "{:?} {:?}", out.gain_source, out.status);
    assert!(matches!(out.status, SolveStatus::Solved | SolveStatus::VerificationFailed), "{:?}", out.status);
    // without the hold said, a refuted solution is solved again at the step
    law.after_answer(step(21), &z, &out.u);
    z = shared::model::integrate_zoh(&truth, &z, &out.u, sim.period_s, sim.rk4_substeps);
    let next = law.update(step(22), &z);
    assert_eq!(next.gain_source, GainSource::Ahead, "the loop is back on its predictions");
}

#[test]
fn a_solve_ahead_cut_by_its_budget_answers_with_the_last_gain_as_a_synchronous_miss() {
    let config = Config::default();
    let mut law = law(&config, true);
    let sim = &config.simulation;
    let mut z = sim.initial_state();
    law.before_first_step(0.0, &z);
    // no solve ends within a microsecond: every solve made after an answer is cut
    law.set_budget(Some(std::time::Duration::from_micros(1)));
    for k in 0..10u64 {
        let t = k as f64 * sim.period_s;
        let out = law.update(t, &z);
        let expected = if k == 0 { (GainSource::Ahead, SolveStatus::Solved) } else { (GainSource::Fallback, SolveStatus::BudgetExceeded) };
        assert_eq!((out.gain_source, out.status), expected, "step {k}");
        law.after_answer(t, &z, &out.u);
        z = shared::model::integrate_zoh(&config.nominal().gains(), &z, &out.u, sim.period_s, sim.rk4_substeps);
    }
}

#[test]
fn a_controller_joining_a_held_plant_solves_its_first_step_instead_of_using_the_start_up_gain() {
    // A restarted controller's law has only the start-up gain (made for z(0)) and the problem
    // solved ahead for z(0); the plant, in its safe state since the crash, flags the sample.
    let config = Config::default();
    let sim = &config.simulation;
    let mut z = sim.initial_state();
    let truth = config.nominal().gains();
    let mut first = law(&config, true);
    first.before_first_step(0.0, &z);
    let mut t = 0.0;
    for k in 0..50u64 {
        t = k as f64 * sim.period_s;
        let out = first.update(t, &z);
        first.after_answer(t, &z, &out.u);
        z = shared::model::integrate_zoh(&truth, &z, &out.u, sim.period_s, sim.rk4_substeps);
    }
    let mut restarted = law(&config, true);
    restarted.before_first_step(0.0, &sim.initial_state());
    restarted.command_not_applied();
    let out = restarted.update(t + sim.period_s, &z);
    assert_eq!((out.gain_source, out.status), (GainSource::Fresh, SolveStatus::Solved));
}

#[test]
fn a_late_step_with_no_solution_to_check_answers_at_once_when_the_law_has_a_gain() {
    let config = Config::default();
    let sim = &config.simulation;
    let truth = config.nominal().gains();
    let run_to = |law: &mut RhcController, steps: u64| {
        let mut z = sim.initial_state();
        law.before_first_step(0.0, &z);
        for k in 0..steps {
            let t = k as f64 * sim.period_s;
            if k + 1 == steps {
                // the solve ahead for the next step is cut: it leaves no solution
                law.set_budget(Some(std::time::Duration::from_micros(1)));
            }
            let out = law.update(t, &z);
            law.after_answer(t, &z, &out.u);
            z = shared::model::integrate_zoh(&truth, &z, &out.u, sim.period_s, sim.rk4_substeps);
        }
        law.set_budget(None);
        // the loop skipped state `steps`: the next it sees is steps + 1
        shared::model::integrate_zoh(&truth, &z, &Input::zeros(), sim.period_s, sim.rk4_substeps)
    };
    let t = 21.0 * sim.period_s;
    let mut held = law(&config, true);
    let z = run_to(&mut held, 20);
    held.command_not_applied();
    let out = held.update(t, &z);
    assert_eq!((out.gain_source, out.status, out.solve_time), (GainSource::Fallback, SolveStatus::BudgetExceeded, std::time::Duration::ZERO));
    // the same step without the hold said solves at once
    let mut not_held = law(&config, true);
    let z = run_to(&mut not_held, 20);
    let out = not_held.update(t, &z);
    assert_eq!((out.gain_source, out.status), (GainSource::Fresh, SolveStatus::Solved));
}

#[test]
fn a_deadline_already_past_starts_no_solve_and_answers_with_the_last_gain() {
    // Realtime loops bound every solve by the plant's answer window: one already closed
    // starts none, in the synchronous law and in the solve ahead, however large the budget.
    let config = Config::default();
    let sim = &config.simulation;
    let past = || Some(std::time::Instant::now() - std::time::Duration::from_millis(1));
    let later = || Some(std::time::Instant::now() + std::time::Duration::from_secs(60));
    for ahead in [false, true] {
        let mut law = law(&config, ahead);
        law.set_budget(Some(std::time::Duration::from_secs(10)));
        let mut z = sim.initial_state();
        law.before_first_step(0.0, &z);
        for k in 0..6u64 {
            let t = k as f64 * sim.period_s;
            // steps 0 and 1 inside their windows; from step 2 on every window is closed
            law.set_deadline(if k < 2 { later() } else { past() });
            let out = law.update(t, &z);
            // ahead, step 2 applies the solution made in step 1's window (checked, not solved)
            let solved = if ahead { k < 3 } else { k < 2 };
            let expected = if solved { SolveStatus::Solved } else { SolveStatus::BudgetExceeded };
            assert_eq!(out.status, expected, "ahead {ahead}, step {k}: {out:?}");
            if !solved {
                assert_eq!((out.gain_source, out.iterations), (GainSource::Fallback, 0), "ahead {ahead}, step {k}");
                assert!(out.solve_time < std::time::Duration::from_micros(50), "no solve ran: {:?}", out.solve_time);
            }
            // the next step's window: open after steps 0 and 1 (the solve ahead for step 2 is
            // made in it), closed from step 2 on
            law.set_deadline(if k < 2 { later() } else { past() });
            law.after_answer(t, &z, &out.u);
            z = shared::model::integrate_zoh(&config.nominal().gains(), &z, &out.u, sim.period_s, sim.rk4_substeps);
        }
    }
}
