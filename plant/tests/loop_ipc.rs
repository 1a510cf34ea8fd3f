//! The plant loop over real iceoryx2 endpoints, against a scripted controller thread.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use plant::log::{RowSink, StepRow, TorqueStatus};
use plant::model::Plant;
use plant::run::{run, End, LoopOptions, Mode, WatchdogOptions, WARMUP_STEPS};
use plant::torque::{HoldPolicy, SafeInput};
use shared::checks::Rejection;
use shared::config::Config;
use runtime::faults::{FaultArgs, FaultKind};
use shared::contract::{new_run_id, state_flags, verdict, StateSample, TorqueSample};
use runtime::ipc::{ControllerEndpoint, IpcConfig, PlantEndpoint, ScratchDomain, WaitResult};
use shared::model::{integrate_zoh, Input};

#[global_allocator]
static ALLOC: runtime::alloc_count::CountingAllocator = runtime::alloc_count::CountingAllocator;

/// A one-off prefix (the kit's); leftovers removed on drop.
fn domain(tag: &str) -> ScratchDomain {
    ScratchDomain::new(&testkit::unique_prefix(tag))
}

/// The input the scripted controller answers sample k with.
fn script(k: u64) -> [f64; 2] {
    [2.0 * (k as f64 * 0.37).sin(), 1.5 * (k as f64 * 0.11).cos()]
}

/// What the scripted controller does with sample k.
#[derive(Clone, Copy)]
enum Act {
    Answer,
    /// Answer with this u (e.g. NaN, out of bound).
    AnswerWith([f64; 2]),
    /// Send a stale answer (wrong seq, and another run id) first, then the right one.
    StaleThenAnswer,
    Ignore,
    /// Answer after sleeping this long (a late answer in realtime).
    Late(Duration),
}

/// Runs a controller in a thread: answers every state per `act`, stops after FINAL (or when
/// the plant goes away). Returns the states it saw.
fn controller(cfg: IpcConfig, act: fn(u64) -> Act, ready: Arc<AtomicBool>) -> std::thread::JoinHandle<Vec<StateSample>> {
    std::thread::spawn(move || {
        let mut ep = ControllerEndpoint::new(&cfg).unwrap();
        ready.store(true, Ordering::SeqCst);
        let mut seen = Vec::new();
        loop {
            match ep.wait_state(Duration::from_secs(20)).unwrap() {
                WaitResult::Received(s) => {
                    seen.push(s);
                    let mut t = TorqueSample::answering(&s, 42, script(s.seq), verdict::ON_TIME);
                    let a = if s.has(state_flags::FINAL) { Act::Answer } else { act(s.seq) };
                    match a {
                        Act::Answer => {}
                        Act::AnswerWith(u) => t.u = u,
                        Act::StaleThenAnswer => {
                            let mut stale = t;
                            stale.answers_seq = s.seq.wrapping_sub(1);
                            ep.publish_torque(&stale).unwrap();
                            // let the plant take each before the next (newest-wins buffer)
                            std::thread::sleep(Duration::from_millis(5));
                            let mut other_run = t;
                            other_run.plant_run_id ^= 1;
                            ep.publish_torque(&other_run).unwrap();
                            std::thread::sleep(Duration::from_millis(5));
                        }
                        Act::Ignore => continue,
                        Act::Late(d) => std::thread::sleep(d),
                    }
                    ep.publish_torque(&t).unwrap();
                    if s.has(state_flags::FINAL) {
                        hold_until_the_plant_is_gone(&mut ep);
                        return seen;
                    }
                }
                WaitResult::Timeout => {}
                WaitResult::PeerGone | WaitResult::Interrupted => return seen,
            }
        }
    })
}

/// Keeps a controller's ports until the plant's endpoint is gone: iceoryx2 discards a sample
/// its reader has not taken when the publisher goes, so the final answer must outlive the
/// plant's read of it (the test drops the plant's endpoint once `run` returned).
fn hold_until_the_plant_is_gone(ep: &mut ControllerEndpoint) {
    let limit = Instant::now() + Duration::from_secs(60);
    while Instant::now() < limit {
        if let WaitResult::PeerGone | WaitResult::Interrupted = ep.wait_state(Duration::from_millis(200)).unwrap() {
            return;
        }
    }
    panic!("the plant's endpoint was kept after its run (drop it before joining the controller)");
}

/// Options for `plant` (its true gains set the brake): the default configuration's watchdog
/// (W = 3, brake), 2 ms wall-clock periods.
fn options_for(mode: Mode, steps: u64, plant: &Plant) -> LoopOptions {
    let config = Config::default();
    LoopOptions {
        mode,
        time_scale: 50.0,
        hold: HoldPolicy::HoldLast,
        steps,
        first_seq: 0,
        u_max: config.limits.u_max,
        controller_timeout: Duration::from_secs(10),
        margin_ns: None,
        watchdog: WatchdogOptions::from_config(&config, SafeInput::from_config(&config, plant.gains())),
        faults: FaultArgs::default(),
        allocations: runtime::alloc_count::thread_allocations,
        alive: || {},
        alive_every: None,
    }
}

/// [`options_for`] with a watchdog that never trips in these runs (tests of the hold policy).
fn options(mode: Mode, steps: u64) -> LoopOptions {
    let config = Config::default();
    let mut o = options_for(mode, steps, &Plant::new(&config, 1.0, 1.0, 1));
    o.watchdog.periods = 1_000_000;
    o
}

fn start(dom: &ScratchDomain, act: fn(u64) -> Act) -> (PlantEndpoint, std::thread::JoinHandle<Vec<StateSample>>) {
    let ready = Arc::new(AtomicBool::new(false));
    let ctl = controller(dom.0.clone(), act, ready.clone());
    let mut ep = PlantEndpoint::new(&dom.0).unwrap();
    assert!(ep.wait_for_controller(Duration::from_secs(10)).unwrap());
    (ep, ctl)
}

#[test]
fn lockstep_integrates_the_answers_and_rejects_bad_ones() {
    let dom = domain("ls");
    fn act(k: u64) -> Act {
        match k {
            3 => Act::AnswerWith([f64::NAN, 0.0]),
            5 => Act::AnswerWith([4.0, 0.1]), // ||u|| > u_max = 4
            7 => Act::StaleThenAnswer,
            _ => Act::Answer,
        }
    }
    let (mut ep, ctl) = start(&dom, act);
    let config = Config::default();
    let mut plant = Plant::new(&config, 1.25, 1.25, new_run_id());
    let steps = 40;
    let mut rows: Vec<StepRow> = Vec::with_capacity(steps as usize + 1); // no growth in the window
    let o = run(&mut ep, &mut plant, &options(Mode::Lockstep, steps), &mut rows, &|| false).unwrap();
    drop(ep);
    let seen = ctl.join().unwrap();

    assert_eq!(o.end, End::Completed);
    let c = o.counters;
    assert_eq!(c.published, steps + 1);
    assert_eq!(c.answered, steps - 2);
    assert_eq!((c.rejected_torques, c.rejected_by_cause.nan, c.rejected_by_cause.out_of_range), (2, 1, 1));
    assert_eq!(o.faults.torques_above_umax, 1);
    assert_eq!(o.faults.watchdog_trips, 0, "single rejections are held, not a trip");
    assert_eq!(c.hold_steps, 2);
    assert_eq!(c.late_torques, 0);
    // both are discarded; on a busy machine the plant may take only the newer of the two
    // (the older then counts as superseded by the endpoint, not as stale)
    assert!((1..=2).contains(&c.stale_torques), "{}", c.stale_torques);
    assert_eq!(c.rejected_by_cause.stale, c.stale_torques);
    assert!(c.final_answered);
    assert_eq!(o.round_trip.len(), steps - 2);

    // the controller saw every sample once, in order, the last one FINAL
    assert_eq!(seen.len() as u64, steps + 1);
    for (k, s) in seen.iter().enumerate() {
        assert_eq!(s.seq, k as u64);
        assert!(s.has(state_flags::LOCKSTEP));
        assert_eq!(s.has(state_flags::FINAL), k as u64 == steps);
        // the period after a held one is flagged
        assert_eq!(s.has(state_flags::HOLD_APPLIED), k == 4 || k == 6, "seq {k}");
    }

    // the trajectory is integrate_zoh of what was applied: the script, held at 3 and 5
    let truth = config.nominal().with_scales(1.25, 1.25).gains();
    let mut z = config.simulation.initial_state();
    let mut last = Input::zeros();
    for k in 0..steps {
        let r = &rows[k as usize];
        assert_eq!(r.seq, k);
        assert_eq!(r.z.map(f64::to_bits), [z[0], z[1], z[2], z[3], z[4]].map(f64::to_bits), "seq {k}");
        assert_eq!(seen[k as usize].z.map(f64::to_bits), r.z.map(f64::to_bits));
        let u = if k == 3 || k == 5 { last } else { Input::from(script(k)) };
        assert_eq!(r.held, k == 3 || k == 5);
        assert_eq!(r.u, [u[0], u[1]]);
        z = integrate_zoh(&truth, &z, &u, 0.1, config.simulation.rk4_substeps);
        last = u;
    }
    assert_eq!(rows[3].torque, TorqueStatus::Rejected(Rejection::Nan));
    assert_eq!(rows[5].torque, TorqueStatus::Rejected(Rejection::OutOfRange));
    let fin = rows.last().unwrap();
    assert_eq!((fin.seq, fin.torque), (steps, TorqueStatus::Final));
    assert_eq!(fin.z.map(f64::to_bits), [z[0], z[1], z[2], z[3], z[4]].map(f64::to_bits));
    assert_eq!(plant.state(), &z);

    // after warm-up: iceoryx2's one allocation per publish, nothing else
    let h = o.hot_path;
    assert_eq!(h.from_step, WARMUP_STEPS);
    assert_eq!(h.publishes, steps - WARMUP_STEPS);
    assert_eq!(h.allocations, h.publishes, "{h:?}");
}

#[test]
fn realtime_holds_when_the_answer_misses_the_deadline() {
    let dom = domain("rt");
    fn act(k: u64) -> Act {
        match k % 5 {
            1 => Act::Ignore,
            3 => Act::Late(Duration::from_millis(6)), // 2 ms periods: misses its deadline
            _ => Act::Answer,
        }
    }
    let (mut ep, ctl) = start(&dom, act);
    let config = Config::default();
    let mut plant = Plant::new(&config, 1.0, 1.0, new_run_id());
    let mut rows: Vec<StepRow> = Vec::new();
    let steps = 60;
    let o = run(&mut ep, &mut plant, &options(Mode::Realtime, steps), &mut rows, &|| false).unwrap();
    drop(ep);
    let seen = ctl.join().unwrap();
    assert_eq!(o.end, End::Completed);
    let c = o.counters;

    // every period is accounted for, published or skipped, in order
    let periods: Vec<&StepRow> = rows.iter().filter(|r| r.seq < steps).collect();
    assert_eq!(periods.len() as u64, steps);
    assert!(periods.iter().enumerate().all(|(k, r)| r.seq == k as u64));
    assert_eq!(c.periods_integrated, steps);
    assert_eq!(c.published, steps - c.skipped_periods + 1);
    // ignored and late samples were held; answered ones were applied exactly
    let mut late = 0;
    for r in &periods {
        match r.torque {
            TorqueStatus::Skipped => assert!(r.held),
            TorqueStatus::Ok => {
                assert!(!r.held && r.seq % 5 != 1);
                assert_eq!(r.u, script(r.seq));
                assert!(r.round_trip_ns.is_some());
            }
            TorqueStatus::Late => {
                late += 1;
                assert!(r.held);
            }
            other => panic!("unexpected {other:?} at {}", r.seq),
        }
        if r.seq % 5 == 1 && r.torque != TorqueStatus::Skipped {
            assert_eq!(r.torque, TorqueStatus::Late, "ignored sample {} must be held", r.seq);
        }
        assert!(r.wakeup_jitter_ns.is_some() || r.torque == TorqueStatus::Skipped);
    }
    assert_eq!(c.late_torques, late);
    assert!(late >= 1);
    assert_eq!(c.hold_steps, late);
    assert_eq!(c.answered + c.hold_steps + c.skipped_periods, steps);
    // hold-last: a held period repeats the previous period's input
    for w in periods.windows(2) {
        if w[1].held {
            assert_eq!(w[1].u, w[0].u);
        }
    }
    // the next published sample after a hold carries HOLD_APPLIED; none without a hold before
    for s in seen.iter().filter(|s| s.seq > 0 && s.seq < steps) {
        let prev = &rows[s.seq as usize - 1];
        assert_eq!(s.has(state_flags::HOLD_APPLIED), prev.held, "seq {}: prev {prev:?}, this {:?}", s.seq, rows[s.seq as usize]);
        assert!(!s.has(state_flags::LOCKSTEP));
    }
    // timing: one wake-up per published period, and one more when an overrun skipped the
    // run's last periods (that wake-up was measured, then served none); positive round trips
    let wakeups = steps - c.skipped_periods + u64::from(periods.last().unwrap().torque == TorqueStatus::Skipped);
    assert_eq!(o.wakeup_jitter.len(), wakeups);
    assert_eq!(o.period.len(), wakeups - 1);
    assert_eq!(o.round_trip.len(), c.answered);
    let rt = o.round_trip.stats();
    assert!(rt.min > 0.0 && rt.min <= rt.p50 && rt.p50 <= rt.p99 && rt.p99 <= rt.max);
    assert!(c.final_answered);
}

#[test]
fn lockstep_enters_the_safe_state_when_the_controller_goes_away_and_ends_after_the_timeout() {
    let dom = domain("gone");
    let cfg = dom.0.clone();
    let ready = Arc::new(AtomicBool::new(false));
    let ready2 = ready.clone();
    // answers 0..5, then drops its endpoint (a clean exit: the plant sees it left at once)
    let ctl = std::thread::spawn(move || {
        let mut ep = ControllerEndpoint::new(&cfg).unwrap();
        ready2.store(true, Ordering::SeqCst);
        loop {
            if let WaitResult::Received(s) = ep.wait_state(Duration::from_secs(20)).unwrap() {
                if s.seq >= 5 {
                    return;
                }
                ep.publish_torque(&TorqueSample::answering(&s, 1, [0.0, 0.0], verdict::ON_TIME)).unwrap();
            }
        }
    });
    let mut ep = PlantEndpoint::new(&dom.0).unwrap();
    assert!(ep.wait_for_controller(Duration::from_secs(10)).unwrap());
    let mut plant = Plant::new(&Config::default(), 1.0, 1.0, new_run_id());
    let mut opts = options_for(Mode::Lockstep, 500, &plant);
    opts.controller_timeout = Duration::from_millis(300);
    let mut rows = Vec::new();
    let o = run(&mut ep, &mut plant, &opts, &mut rows, &|| false).unwrap();
    ctl.join().unwrap();
    assert!(matches!(o.end, End::ControllerLost { .. }), "{:?}", o.end);
    assert_eq!(o.counters.answered, 5);
    let f = &o.faults;
    assert_eq!((f.watchdog_trips, f.controller_lost, f.safe_state_exits), (1, 1, 0), "{f:?}");
    assert_eq!(f.events[0].kind, "controller_gone");
    assert_eq!((f.events[1].kind, f.events[1].cause, f.events[1].seq), ("safe_state_entry", "controller_gone", 5));
    assert!(f.in_safe_state_at_end);
    // lockstep kept integrating on wall-clock periods (2 ms) in the safe state until the
    // 300 ms controller timeout: the robot was not frozen
    let safe: Vec<&StepRow> = rows.iter().filter(|r| r.safe_state).collect();
    assert_eq!(safe.len() as u64, f.safe_state_steps);
    assert!((50..=160).contains(&safe.len()), "{} safe periods", safe.len());
    assert!(safe.iter().all(|r| r.held && r.torque == TorqueStatus::ControllerGone));
    assert_eq!(safe[0].seq, 5);
}

#[test]
fn a_stop_request_ends_the_run_with_a_final_sample() {
    let dom = domain("stop");
    let (mut ep, ctl) = start(&dom, |_| Act::Answer);
    let mut plant = Plant::new(&Config::default(), 1.0, 1.0, new_run_id());
    let mut rows = Vec::new();
    let published = std::cell::Cell::new(0u32);
    // stop after 7 checks of the flag (lockstep checks once per step)
    let stop = || {
        published.set(published.get() + 1);
        published.get() > 7
    };
    let o = run(&mut ep, &mut plant, &options(Mode::Lockstep, 100), &mut rows, &stop).unwrap();
    drop(ep);
    let seen = ctl.join().unwrap();
    assert_eq!(o.end, End::Interrupted);
    assert_eq!(o.counters.answered, 7);
    assert_eq!(o.last_seq, 7);
    let last = seen.last().unwrap();
    assert_eq!(last.seq, 7);
    assert!(last.has(state_flags::FINAL));
    assert!(o.counters.final_answered);
}

/// A sink that stalls once (as a slow disk or a preempted plant would).
struct StallingSink {
    rows: Vec<StepRow>,
    stall_at: u64,
    /// The period after whose row it stalled (the first published one from `stall_at` on: on
    /// a loaded machine `stall_at` itself may have been skipped already).
    stalled_after: Option<u64>,
    stall: Duration,
}

impl plant::log::RowSink for StallingSink {
    fn row(&mut self, row: &StepRow) -> std::io::Result<()> {
        self.rows.push(*row);
        if self.stalled_after.is_none() && row.seq >= self.stall_at && row.torque != TorqueStatus::Skipped {
            self.stalled_after = Some(row.seq);
            std::thread::sleep(self.stall);
        }
        Ok(())
    }
}

#[test]
fn realtime_overrun_skips_the_missed_periods_without_bursting() {
    let dom = domain("ovr");
    let (mut ep, ctl) = start(&dom, |_| Act::Answer);
    let config = Config::default();
    let mut plant = Plant::new(&config, 1.0, 1.0, new_run_id());
    // 2 ms periods; a 25 ms stall after period 10 loses at least the 11 periods after it
    let mut sink = StallingSink { rows: Vec::new(), stall_at: 10, stalled_after: None, stall: Duration::from_millis(25) };
    let steps = 60;
    // the default watchdog (W = 3, brake): skipped periods count towards it
    let opts = options_for(Mode::Realtime, steps, &plant);
    let o = run(&mut ep, &mut plant, &opts, &mut sink, &|| false).unwrap();
    drop(ep);
    let seen = ctl.join().unwrap();
    let c = o.counters;
    assert_eq!(o.end, End::Completed);
    assert!(c.overruns >= 1);
    assert!(c.skipped_periods >= 11, "{c:?}");
    assert_eq!(c.periods_integrated, steps);
    let rows = &sink.rows;
    // periods 11.. were skipped (integrated, not published), in order; a loaded machine may
    // add short overruns of its own elsewhere, which the checks below cover as well
    let stalled = sink.stalled_after.expect("the sink stalled");
    let first_skip = stalled as usize + 1;
    assert_eq!(rows[first_skip].seq, stalled + 1);
    assert_eq!(rows[first_skip].torque, TorqueStatus::Skipped, "the period after the stall");
    let mut k = first_skip;
    while rows[k].torque == TorqueStatus::Skipped {
        assert_eq!(rows[k].seq, k as u64);
        k += 1;
    }
    assert!(k - first_skip >= 11);
    // A skipped period has no valid torque either. Replaying the watchdog over the rows: W in
    // a row without a valid torque enter the safe state, the first valid answer leaves it;
    // outside it a held period applies the input before it (hold-last), inside it the
    // safe-state input of the period's own state (a stalled plant must not integrate a held
    // torque for ever).
    let w = config.safety.watchdog_periods;
    let safe = SafeInput::from_config(&config, plant.gains());
    let (mut missing, mut in_safe, mut trips) = (0u32, false, 0u64);
    for (i, r) in rows.iter().enumerate().filter(|(_, r)| r.seq < steps) {
        if r.torque == TorqueStatus::Ok {
            (missing, in_safe) = (0, false);
            assert!(!r.held && !r.safe_state, "period {}", r.seq);
            continue;
        }
        missing += 1;
        if missing >= w && !in_safe {
            (in_safe, trips) = (true, trips + 1);
        }
        assert!(r.held && r.safe_state == in_safe, "period {}: held {} safe {} (expected safe {in_safe})", r.seq, r.held, r.safe_state);
        if in_safe {
            let u = safe.input(&shared::model::State::from_column_slice(&r.z));
            assert_eq!(r.u, [u[0], u[1]], "the safe-state input at period {}", r.seq);
        } else {
            // hold-last holds the input before this period: the plant starts at zero torque
            // (period 0 itself may be late on a loaded machine)
            let before = if i == 0 { [0.0, 0.0] } else { rows[i - 1].u };
            assert_eq!(r.u, before, "hold-last at period {}", r.seq);
        }
    }
    let stall_block: Vec<&StepRow> = rows[first_skip..k].iter().collect();
    assert!(stall_block[w as usize - 1..].iter().all(|r| r.safe_state), "the stall's skipped periods from the W-th on are safe");
    assert_eq!((o.faults.watchdog_trips, o.faults.safe_state_exits), (trips, trips), "{:?}", o.faults);
    assert!(o.faults.events.iter().any(|e| e.kind == "safe_state_entry" && e.cause == "skipped_periods"));
    // the next published sample carries OVERRUN and HOLD_APPLIED, and seq jumped: no burst of
    // the missed samples was ever published. What was published is taken from the plant's own
    // rows and counters: the test's controller thread, descheduled for 8 ms on a loaded
    // machine, may lose a sample from its 4-sample buffer, which proves nothing either way.
    let resumed = rows[k].seq;
    assert!(rows[k].flags & state_flags::OVERRUN != 0 && rows[k].flags & state_flags::HOLD_APPLIED != 0, "{:#x}", rows[k].flags);
    assert_eq!(c.published, rows.iter().filter(|r| r.torque != TorqueStatus::Skipped).count() as u64, "only the periods served were published");
    if let Some(s) = seen.iter().find(|s| s.seq == resumed) {
        assert_eq!(s.flags, rows[k].flags, "the sample as published");
    }
    let seqs: Vec<u64> = seen.iter().map(|s| s.seq).collect();
    assert!(seqs.windows(2).all(|w| w[1] > w[0]), "published in order, once each");
    assert!(!seqs.iter().any(|q| (first_skip as u64..resumed).contains(q)), "a skipped period was published");
    // the state stays continuous: integrating the logged inputs reproduces every logged state
    let truth = config.nominal().gains();
    let mut z = config.simulation.initial_state();
    for r in rows.iter().filter(|r| r.seq < steps) {
        assert_eq!(r.z.map(f64::to_bits), [z[0], z[1], z[2], z[3], z[4]].map(f64::to_bits), "seq {}", r.seq);
        z = integrate_zoh(&truth, &z, &Input::from(r.u), 0.1, config.simulation.rk4_substeps);
    }
    assert_eq!(plant.state(), &z);
}

/// Checks the safe-state rows of a run: the brake input of the row's own state, SAFE_STATE on
/// every sample published while in it.
fn check_safe_rows(rows: &[StepRow], safe: &SafeInput, seen: &[StateSample]) {
    for (i, r) in rows.iter().enumerate() {
        if r.safe_state {
            let u = safe.input(&shared::model::State::from_column_slice(&r.z));
            assert_eq!(r.u, [u[0], u[1]], "seq {}", r.seq);
            assert!(r.held);
            assert!(u.norm() <= 4.0 + 1e-9);
        }
        // a sample published after a safe period carries the flag, one after a normal one not
        if i > 0 && r.torque != TorqueStatus::Skipped {
            if let Some(s) = seen.iter().find(|s| s.seq == r.seq) {
                assert_eq!(s.has(state_flags::SAFE_STATE), rows[i - 1].safe_state, "seq {}", r.seq);
            }
        }
    }
}

#[test]
fn realtime_watchdog_enters_the_safe_state_after_w_periods_and_leaves_it_on_fresh_torque() {
    let dom = domain("wd");
    // samples 20..30 are not answered: ten periods without torque
    let (mut ep, ctl) = start(&dom, |k| if (20..30).contains(&k) { Act::Ignore } else { Act::Answer });
    let config = Config::default();
    let mut plant = Plant::new(&config, 1.25, 1.25, new_run_id());
    let mut opts = options_for(Mode::Realtime, 60, &plant);
    opts.time_scale = 20.0; // 5 ms periods
    let safe = opts.watchdog.safe;
    let mut rows: Vec<StepRow> = Vec::new();
    let o = run(&mut ep, &mut plant, &opts, &mut rows, &|| false).unwrap();
    drop(ep);
    let seen = ctl.join().unwrap();
    assert_eq!(o.end, End::Completed);
    let f = &o.faults;
    assert!(f.watchdog_trips >= 1 && f.safe_state_exits == f.watchdog_trips, "{f:?}");
    assert!(!f.in_safe_state_at_end);
    // W = 3: periods 20 and 21 are held (hold-last), 22..29 in the safe state, 30 answered
    let by_seq = |k: u64| rows.iter().find(|r| r.seq == k).unwrap();
    for k in 22..30 {
        assert!(by_seq(k).safe_state || by_seq(k).torque == TorqueStatus::Skipped, "seq {k}: {:?}", by_seq(k));
    }
    // entered by period 22 at the latest (a loaded machine may have made answers before 20
    // late and entered it earlier, for another cause)
    let entry = f.events.iter().rfind(|e| e.kind == "safe_state_entry" && e.seq <= 22).expect("an entry by period 22");
    assert!(entry.seq < 19 || entry.cause == "missing_periods", "{entry:?}");
    // left at the first fresh answer: 30's, unless the machine made that one late too
    let first_ok = rows.iter().find(|r| r.seq >= 30 && r.torque == TorqueStatus::Ok).expect("an answer after the gap");
    let exit = f.events.iter().find(|e| e.kind == "safe_state_exit" && e.seq >= 30).unwrap();
    assert_eq!(exit.seq, first_ok.seq, "left at the first fresh answer");
    check_safe_rows(&rows, &safe, &seen);
    // every safe period is a held one; the counts add up
    let c = o.counters;
    assert_eq!(rows.iter().filter(|r| r.safe_state && r.torque != TorqueStatus::Skipped).count() as u64, f.safe_state_steps);
    assert_eq!(c.answered + c.hold_steps + c.skipped_periods, 60);
    // detection: last valid torque (answer to 19) to the trip at the deadline of 22. Not
    // before W periods (the schedule is absolute); how much later is the machine's scheduling:
    // the bound that holds by design is in periods (the entry at seq <= 22 above), the wall
    // clock one only catches a watchdog that waits for something else (seconds)
    assert!(f.max_detect_ms > 10.0 && f.max_detect_ms < 2000.0, "{} ms", f.max_detect_ms);
    // the brake took speed out while it was on
    let (v_in, v_out) = (by_seq(22).z[3].abs(), by_seq(first_ok.seq).z[3].abs());
    assert!(v_out <= v_in, "{v_in} -> {v_out}");
}

#[test]
fn lockstep_watchdog_trips_on_a_missing_answer_and_lockstep_resumes() {
    let dom = domain("lswd");
    let (mut ep, ctl) = start(&dom, |k| if k == 5 || k == 12 { Act::Ignore } else { Act::Answer });
    let config = Config::default();
    let mut plant = Plant::new(&config, 1.0, 1.0, new_run_id());
    let mut opts = options_for(Mode::Lockstep, 30, &plant);
    opts.watchdog.lockstep_timeout = Duration::from_millis(80);
    let mut rows: Vec<StepRow> = Vec::new();
    let o = run(&mut ep, &mut plant, &opts, &mut rows, &|| false).unwrap();
    drop(ep);
    let seen = ctl.join().unwrap();
    assert_eq!(o.end, End::Completed);
    let f = &o.faults;
    // each missing answer: one trip after the 80 ms watchdog, out at the next fresh answer (in
    // the safe state lockstep integrates on wall-clock periods, so an answer slower than one
    // 2 ms period on a loaded machine adds a safe period: at least one per trip)
    assert_eq!((f.watchdog_trips, f.safe_state_exits), (2, 2), "{f:?}");
    assert!(f.safe_state_steps >= 2, "{f:?}");
    let entries: Vec<_> = f.events.iter().filter(|e| e.kind == "safe_state_entry").map(|e| (e.seq, e.cause)).collect();
    assert_eq!(entries, vec![(5, "lockstep_timeout"), (12, "lockstep_timeout")]);
    // not before the 80 ms watchdog; later by the machine's scheduling only (a watchdog that
    // waited for the controller timeout, 10 s, would fail)
    assert!(f.max_detect_ms >= 80.0 && f.max_detect_ms < 2000.0, "{} ms", f.max_detect_ms);
    // the safe periods are two runs, starting at the two ignored samples
    let exits: Vec<u64> = f.events.iter().filter(|e| e.kind == "safe_state_exit").map(|e| e.seq).collect();
    for r in &rows[..30] {
        let in_run = (5..exits[0]).contains(&r.seq) || (12..exits[1]).contains(&r.seq);
        assert_eq!(r.safe_state, in_run, "seq {} (exits at {exits:?})", r.seq);
        assert_eq!(r.torque == TorqueStatus::Ok, !r.safe_state, "seq {}", r.seq);
    }
    assert!(exits[0] > 5 && exits[0] <= 12 && exits[1] > 12, "{exits:?}");
    check_safe_rows(&rows, &opts.watchdog.safe, &seen);
    assert_eq!(o.counters.answered + f.safe_state_steps, 30);
    assert!(o.counters.final_answered);
}

#[test]
fn a_restarted_controller_is_a_reconnect_and_the_plant_leaves_the_safe_state() {
    let dom = domain("recon");
    let config = Config::default();
    // controller #1 answers 0..15 and vanishes; #2 (another run id) appears 100 ms after #1's
    // endpoint is gone (a channel orders them, whatever the scheduling)
    fn ctl(
        cfg: IpcConfig,
        id: u64,
        until: u64,
        after: Option<std::sync::mpsc::Receiver<()>>,
        gone: Option<std::sync::mpsc::Sender<()>>,
    ) -> std::thread::JoinHandle<u64> {
        std::thread::spawn(move || {
            if let Some(first_gone) = after {
                first_gone.recv().expect("controller #1 ended");
                std::thread::sleep(Duration::from_millis(100));
            }
            let mut ep = ControllerEndpoint::new(&cfg).unwrap();
            let mut answered = 0;
            loop {
                match ep.wait_state(Duration::from_secs(20)).unwrap() {
                    WaitResult::Received(s) => {
                        if s.seq >= until {
                            break;
                        }
                        ep.publish_torque(&TorqueSample::answering(&s, id, script(s.seq), verdict::ON_TIME)).unwrap();
                        answered += 1;
                        if s.has(state_flags::FINAL) {
                            hold_until_the_plant_is_gone(&mut ep);
                            break;
                        }
                    }
                    WaitResult::Timeout => {}
                    WaitResult::PeerGone | WaitResult::Interrupted => break,
                }
            }
            drop(ep);
            if let Some(tx) = gone {
                let _ = tx.send(());
            }
            answered
        })
    }
    let (first_gone, after_first) = std::sync::mpsc::channel();
    let first = ctl(dom.0.clone(), 101, 15, None, Some(first_gone));
    let mut ep = PlantEndpoint::new(&dom.0).unwrap();
    assert!(ep.wait_for_controller(Duration::from_secs(10)).unwrap());
    let second = ctl(dom.0.clone(), 202, u64::MAX, Some(after_first), None);
    let mut plant = Plant::new(&config, 1.0, 1.0, new_run_id());
    let mut opts = options_for(Mode::Realtime, 120, &plant);
    opts.time_scale = 20.0;
    let mut rows: Vec<StepRow> = Vec::new();
    let o = run(&mut ep, &mut plant, &opts, &mut rows, &|| false).unwrap();
    drop(ep);
    let (a1, a2) = (first.join().unwrap(), second.join().unwrap());
    assert_eq!(o.end, End::Completed);
    let f = &o.faults;
    assert_eq!((f.controller_lost, f.reconnects), (1, 1), "{f:?}");
    assert!(f.watchdog_trips >= 1 && f.safe_state_exits >= 1 && !f.in_safe_state_at_end, "{f:?}");
    assert_eq!(f.controller_runs.len(), 2);
    assert_eq!((f.controller_runs[0].controller_run_id, f.controller_runs[1].controller_run_id), (101, 202));
    // the plant's count of applied answers per run is at most what each controller sent
    assert!(f.controller_runs[0].answered <= a1 && f.controller_runs[1].answered <= a2, "{f:?} {a1} {a2}");
    assert_eq!(f.controller_runs.iter().map(|r| r.answered).sum::<u64>(), o.counters.answered);
    // rows say which controller answered
    assert!(rows.iter().any(|r| r.controller_run == Some(202) && r.torque == TorqueStatus::Ok));
    let gone = rows.iter().filter(|r| r.torque == TorqueStatus::ControllerGone).count();
    assert!(gone >= 1, "no period saw the controller gone");
}

#[test]
fn plant_side_faults_corrupt_and_drop_its_state_samples() {
    let dom = domain("pf");
    let (mut ep, ctl) = start(&dom, |_| Act::Answer);
    let config = Config::default();
    let mut plant = Plant::new(&config, 1.0, 1.0, new_run_id());
    let mut opts = options_for(Mode::Lockstep, 20, &plant);
    opts.watchdog.lockstep_timeout = Duration::from_millis(50);
    opts.faults = FaultArgs { fault: Some(FaultKind::Nan), fault_step: 3, fault_every: 5, fault_ms: 0.0 };
    let mut rows: Vec<StepRow> = Vec::new();
    let o = run(&mut ep, &mut plant, &opts, &mut rows, &|| false).unwrap();
    drop(ep);
    let seen = ctl.join().unwrap();
    assert_eq!(o.faults.injected, 4); // 3, 8, 13, 18
    for s in &seen {
        assert_eq!(s.z[0].is_nan(), [3, 8, 13, 18].contains(&s.seq), "seq {}", s.seq);
    }
    // the log keeps the true state, and says what was injected
    assert!(rows.iter().all(|r| r.z[0].is_finite()));
    assert_eq!(rows.iter().filter(|r| r.fault == Some(FaultKind::Nan)).count(), 4);

    let dom = domain("pd");
    let (mut ep, ctl) = start(&dom, |_| Act::Answer);
    let mut plant = Plant::new(&config, 1.0, 1.0, new_run_id());
    opts.faults = FaultArgs { fault: Some(FaultKind::Drop), fault_step: 6, fault_every: 0, fault_ms: 0.0 };
    let mut rows: Vec<StepRow> = Vec::new();
    let o = run(&mut ep, &mut plant, &opts, &mut rows, &|| false).unwrap();
    drop(ep);
    let seen = ctl.join().unwrap();
    assert!(!seen.iter().any(|s| s.seq == 6), "a dropped sample was published");
    assert_eq!(o.counters.published, 20); // 19 periods + the final sample
    // a lockstep plant that lost its own sample waits for an answer that cannot come
    // (one safe period at least: a loaded machine's answer slower than a 2 ms wall-clock
    // period in the safe state adds one)
    assert_eq!(o.faults.watchdog_trips, 1, "{:?}", o.faults);
    assert!(o.faults.safe_state_steps >= 1, "{:?}", o.faults);
    assert_eq!(rows[6].fault, Some(FaultKind::Drop));
    assert!(rows[6].safe_state);
}

/// A loop that fails mid-run (here plant.csv refuses its 11th row, as on a full disk) hands
/// back what it counted until then, so the final summary does not read as a run that never
/// began.
#[test]
fn a_loop_that_fails_mid_run_returns_its_counts_with_the_error() {
    struct FailsAfter(u64);
    impl RowSink for FailsAfter {
        fn row(&mut self, _: &StepRow) -> std::io::Result<()> {
            if self.0 == 0 {
                return Err(std::io::Error::other("no space left (test)"));
            }
            self.0 -= 1;
            Ok(())
        }
    }
    let dom = domain("fails");
    let (mut ep, ctl) = start(&dom, |_| Act::Answer);
    let config = Config::default();
    let mut plant = Plant::new(&config, 1.0, 1.0, new_run_id());
    let Err(failure) = run(&mut ep, &mut plant, &options(Mode::Lockstep, 40), &mut FailsAfter(10), &|| false) else {
        panic!("the loop went on past a failed row");
    };
    assert!(matches!(failure.error, plant::run::LoopError::Log(_)), "{:?}", failure.error);
    assert_eq!(failure.outcome.counters.published, 11, "{:?}", failure.outcome.counters);
    assert_eq!(failure.outcome.counters.answered, 11, "{:?}", failure.outcome.counters);
    assert_eq!(failure.outcome.counters.periods_integrated, 10, "{:?}", failure.outcome.counters);
    assert_eq!(failure.outcome.round_trip.stats().n, 11);
    // the controller thread ends when the plant's ports go; its node must be gone before the
    // domain's leftovers are removed
    drop(ep);
    assert_eq!(ctl.join().unwrap().len(), 11);
}

/// The integrator's own defence: a state that overflows in one period ends the loop with
/// `Diverged` (exit 1 in the binary). No valid input reaches it (a state to resume from must lie
/// inside the safety envelope), so the state is set here.
#[test]
fn a_diverging_integrator_ends_the_loop_with_its_error() {
    let dom = domain("diverge");
    let (mut ep, ctl) = start(&dom, |_| Act::Answer);
    let config = Config::default();
    let mut plant = Plant::new(&config, 1.0, 1.0, new_run_id());
    plant.set_state(shared::model::State::from_column_slice(&[1.0, 2.0, 0.0, 1.7e308, 0.0]));
    let Err(failure) = run(&mut ep, &mut plant, &options(Mode::Lockstep, 40), &mut Vec::new(), &|| false) else {
        panic!("the loop went on past a state that is not finite");
    };
    assert!(matches!(failure.error, plant::run::LoopError::Diverged { seq: 0, .. }), "{:?}", failure.error);
    assert_eq!(failure.outcome.counters.periods_integrated, 1, "{:?}", failure.outcome.counters);
    drop(ep);
    ctl.join().unwrap();
}
