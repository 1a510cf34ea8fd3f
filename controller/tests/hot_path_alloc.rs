//! After warm-up the hot-path pieces allocate nothing: plant step, deadline monitor, timing
//! recorders, CSV record, the offline-table law; receiving samples allocates nothing and
//! publishing exactly once (inside iceoryx2 0.10's loan, documented in runtime::ipc).

use std::time::Duration;

use controller::law::{model_spec, ControlLaw, GainSource, RhcController};
use controller::offline::{make_solver, SolverKind};
use controller::records::{write_row, StepRecord, TrackingAccumulator};
use controller::deadline::DeadlineMonitor;
use runtime::alloc_count::{count_allocations, CountingAllocator};
use shared::config::{Config, Formulation, VertexSet};
use shared::contract::{new_run_id, StateSample, TorqueSample};
use runtime::ipc::{ControllerEndpoint, IpcConfig, PlantEndpoint};
use shared::model::{integrate_zoh, Input};
use shared::timing::LatencyRecorder;

#[global_allocator]
static ALLOCATOR: CountingAllocator = CountingAllocator;

fn allocations(warmup: usize, n: usize, mut f: impl FnMut()) -> u64 {
    for _ in 0..warmup {
        f();
    }
    count_allocations(|| (0..n).for_each(|_| f())).1
}

#[test]
fn hot_path_pieces_allocate_nothing_after_warm_up() {
    lmi::blas::single_threaded();
    let config = Config::default();
    let gains = config.nominal().with_scales(1.25, 1.25).gains();
    let mut z = config.simulation.initial_state();
    let u = Input::new(1.0, -0.5);
    assert_eq!(allocations(5, 1000, || z = integrate_zoh(&gains, &z, &u, 0.1, 10)), 0, "plant step");

    let spec = model_spec(&config, Formulation::ReferenceFrame, VertexSet::Independent);
    let mut online = RhcController::new(&config, spec, make_solver(SolverKind::Ipm), None);
    let output = online.update(0.0, &z);
    let mut monitor = DeadlineMonitor::default();
    let mut k = 0;
    assert_eq!(
        allocations(5, 1000, || {
            k += 1;
            monitor.observe(k, &output, Some(Duration::from_millis(90)));
        }),
        0,
        "deadline monitor"
    );
    let mut rec = LatencyRecorder::new(2000);
    assert_eq!(allocations(5, 1000, || rec.record_ns(1 + k * 977 % 100_000_000)), 0, "timing recorder");
    let record = StepRecord { t: 0.0, z, z_d: z, output, gain_age_steps: 0, assurance: Default::default(), state_recv_mono_ns: Some(1) };
    // the running tracking summary, over 10,000 steps (its last-5-s window wraps many times)
    let mut tracking = TrackingAccumulator::new(config.simulation.period_s);
    let mut step = record;
    assert_eq!(
        allocations(5, 10_000, || {
            step.t += config.simulation.period_s;
            tracking.push(&step);
        }),
        0,
        "tracking accumulator"
    );
    let mut buf = Vec::with_capacity(1 << 20);
    assert_eq!(
        allocations(5, 1000, || {
            buf.clear();
            write_row(&mut buf, &record).unwrap();
        }),
        0,
        "CSV record"
    );

    let table = controller::table::EllipsoidTable::build_for_config(&config, &spec).unwrap();
    let mut law = controller::table::TableController::new(&config, spec, table, true).unwrap();
    let mut t = 0.0;
    assert_eq!(
        allocations(5, 1000, || {
            t += 0.1;
            std::hint::black_box(ControlLaw::update(&mut law, t, &z));
        }),
        0,
        "offline-table law"
    );
}

/// Allocations over 60 closed-loop steps of the paper's scenario (after 5 of warm-up) with
/// the IPM, and how many of the 65 steps applied a gain solved for them (a fresh solve, or
/// with `ahead` the solution made ahead).
fn closed_loop_allocations(ahead: bool) -> (u64, usize) {
    lmi::blas::single_threaded();
    let config = Config::default();
    let gains = config.nominal().gains();
    let spec = model_spec(&config, Formulation::ReferenceFrame, VertexSet::Independent);
    let law = RhcController::new(&config, spec, make_solver(SolverKind::Ipm), None);
    let mut law = if ahead { law.solving_ahead(&config) } else { law };
    let mut z = config.simulation.initial_state();
    law.before_first_step(0.0, &z);
    let expected = if ahead { GainSource::Ahead } else { GainSource::Fresh };
    let (mut k, mut solved) = (0usize, 0usize);
    let mut step = || {
        let t = k as f64 * config.simulation.period_s;
        let out = law.update(t, &z);
        solved += usize::from(out.gain_source == expected && out.gamma.is_some());
        law.after_answer(t, &z, &out.u);
        z = integrate_zoh(&gains, &z, &out.u, config.simulation.period_s, config.simulation.rk4_substeps);
        k += 1;
    };
    (allocations(5, 60, &mut step), solved)
}

/// The online law with the structure-exploiting IPM: solve, verification (static-size blocks)
/// and the output stage allocate nothing per step, on the closed loop of the paper's scenario.
#[test]
fn the_online_ipm_law_allocates_nothing_per_step() {
    let (allocated, fresh) = closed_loop_allocations(false);
    assert_eq!(allocated, 0, "online law, ipm");
    // the steps counted were real solves, not fallbacks
    assert_eq!(fresh, 65);
}

/// The same with the solve made after each answer (`--gain-update ahead`): the prediction,
/// the solve ahead and the check at the step allocate nothing either.
#[test]
fn the_ahead_ipm_law_allocates_nothing_per_step() {
    let (allocated, ahead) = closed_loop_allocations(true);
    assert_eq!(allocated, 0, "ahead law, ipm");
    // every step applied the solution made ahead (the nominal model predicts exactly)
    assert_eq!(ahead, 65);
}

#[test]
fn receiving_allocates_nothing_and_publishing_once() {
    let prefix = format!("alloc{}x{}", std::process::id(), shared::contract::mono_now_ns() % 1_000_000_000);
    let ipc = IpcConfig::new(&prefix).unwrap();
    let mut plant = PlantEndpoint::new(&ipc).unwrap();
    let mut ctrl = ControllerEndpoint::new(&ipc).unwrap();
    let run = new_run_id();
    let mut state = StateSample::new(run, 0, 0.0, [0.0; 5], 0);
    let mut torque = TorqueSample::answering(&state, run, [0.0, 0.0], 0);
    for _ in 0..20 {
        plant.publish_state(&state).unwrap();
        ctrl.try_state().unwrap();
        ctrl.publish_torque(&torque).unwrap();
        plant.try_torque().unwrap();
    }
    let n = 200u64;
    let (mut publish, mut receive) = (0, 0);
    for seq in 1..=n {
        state.seq = seq;
        publish += count_allocations(|| plant.publish_state(&state).unwrap()).1;
        let (got, a) = count_allocations(|| ctrl.try_state().unwrap());
        receive += a;
        assert_eq!(got.map(|s| s.seq), Some(seq));
        torque.answers_seq = seq;
        publish += count_allocations(|| ctrl.publish_torque(&torque).unwrap()).1;
        let (got, a) = count_allocations(|| plant.try_torque().unwrap());
        receive += a;
        assert_eq!(got.map(|t| t.answers_seq), Some(seq));
    }
    assert_eq!(receive, 0, "receiving allocates nothing");
    assert_eq!(publish, 2 * n, "one allocation per publish, inside iceoryx2's loan");
    drop(ctrl);
    drop(plant);
    let _ = ipc.remove_leftovers();
}
