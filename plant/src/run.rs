//! The plant loop: thin, around [`Plant`]'s read / write / advance.
//!
//! * **lockstep**: at each k publish the state, wait (event-driven) for the torque with
//!   `answers_seq == k` and our `plant_run_id` (stale answers are discarded), integrate. No
//!   wall clock: the run is as fast as the controller and deterministic. The wait is bounded
//!   by the lockstep watchdog ([`WatchdogOptions::lockstep_timeout`]).
//! * **realtime**: period k starts at t0 + k T / time_scale (absolute `clock_nanosleep`). The
//!   plant publishes at the wake-up, waits for the answer until the period's deadline (the next
//!   start minus a margin), and otherwise applies its hold policy for the period. A wake-up
//!   after the next period already began skips the missed periods (integrated under the hold
//!   policy, not published, flagged `OVERRUN` on the next sample): late periods are never
//!   bursted.
//!
//! # Watchdog and safe state
//!
//! A period "without a valid torque" is one whose answer did not arrive by the deadline, was
//! rejected ([`crate::torque::validate`]: NaN, `||u|| > u_max`, contract), was open loop (its
//! verdict `BAD_STATE` says the controller rejected the state, so the answer was not computed
//! from it), could not come (no live controller), or was skipped (realtime: the plant itself
//! woke up too late, e.g. stopped or starved). Answers to an older sample or to another plant run are stale: ignored
//! (counted) while the plant keeps waiting. The plant enters its **safe state** when
//!
//! * `safety.watchdog_periods` (W) consecutive periods had no valid torque (realtime: W
//!   wall-clock periods), or
//! * lockstep: one answer did not come within the lockstep watchdog (wall clock), or
//! * the controller is gone (the endpoint's `PeerGone`: its node left, or was found dead by the
//!   dead-node scan).
//!
//! In the safe state every period applies [`SafeInput`] (zero torque, or the brake), every
//! sample published carries `SAFE_STATE`, and both modes run on wall-clock periods of
//! T / time_scale (lockstep too, so the robot is not frozen while no controller answers; a
//! lockstep run is deterministic only while no fault occurs). The first valid torque leaves the
//! safe state (lockstep resumes waiting for each answer); an open-loop answer does not.
//! After each period the plant checks its own state: a non-finite state ends the run with an
//! error. Detection time = entry into the safe
//! state minus the reception of the last valid torque. The run ends early (`ControllerLost`)
//! only when no live controller existed for longer than the controller timeout.
//!
//! After the last step a `FINAL` sample (seq = steps) is published so the controller can
//! finish; its answer is logged, not applied.
//!
//! Per step after warm-up the loop makes no heap allocation except iceoryx2's one per
//! publish (see `runtime::ipc`); periods without an answer additionally pay the endpoint's
//! rate-limited dead-node scan, and the checkpoints (summary rewrites by the sink) are
//! excluded from the count.

use std::ops::ControlFlow;
use std::time::Duration;

use serde::Serialize;
use shared::checks::Rejection;
use shared::contract::{mono_now_ns, state_flags, verdict, TorqueSample};
use runtime::faults::{FaultArgs, FaultKind, FaultSchedule};
use runtime::ipc::{IpcError, PlantEndpoint, WaitResult};
use shared::model::Input;
use shared::timing::LatencyRecorder;

use crate::counts::{ControllerRun, Counters, FaultEvent, PlantFaults};
use crate::log::{Checkpoint, RowSink, StepRow, TorqueStatus, CHECKPOINT_PERIODS};
use crate::model::Plant;
use crate::schedule::{default_margin_ns, sleep_until, Schedule};
use crate::torque::{validate, HoldPolicy, SafeInput};

/// Timing mode of the plant.
pub use shared::choice::LoopMode as Mode;

/// Steps before the hot-path allocation count starts (connection set-up, first loans).
pub const WARMUP_STEPS: u64 = 10;

/// How long the plant waits for the answer to an interrupted run's final sample: a live
/// controller acknowledges it without a solve, and a signal must end the plant within a second
/// even when its controller hangs (the row is `final_missing` then).
const FINAL_WAIT_ON_STOP: Duration = Duration::from_millis(500);

/// The least time from the controller's appearance to the first realtime period. A controller
/// is present as soon as its ports exist, before it has claimed its outputs and set up its
/// loop (milliseconds): with a 1 ms period its first state was superseded by the second before
/// it looked, and the first answer came late.
const FIRST_PERIOD_AFTER_NS: u64 = 50_000_000;

/// Default lockstep watchdog floor: a healthy but slow solve (clarabel p99 ~0.2 s, more on a
/// loaded machine) must not be mistaken for a fault.
pub const LOCKSTEP_WATCHDOG_FLOOR: Duration = Duration::from_secs(2);

/// Most fault events kept in the summary (the counters count them all).
pub const MAX_EVENTS: usize = 256;
/// Most controller runs kept in the summary.
pub const MAX_CONTROLLER_RUNS: usize = 16;

/// The watchdog's settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WatchdogOptions {
    /// Consecutive periods without a valid torque that trip it (`safety.watchdog_periods`).
    pub periods: u32,
    /// Lockstep: longest wall-clock wait for one answer before it trips (default
    /// max(W T, [`LOCKSTEP_WATCHDOG_FLOOR`])).
    pub lockstep_timeout: Duration,
    /// The safe-state input.
    pub safe: SafeInput,
}

impl WatchdogOptions {
    /// The configuration's watchdog, with the default lockstep timeout.
    pub fn from_config(config: &shared::config::Config, safe: SafeInput) -> WatchdogOptions {
        let periods = config.safety.watchdog_periods;
        WatchdogOptions { periods, lockstep_timeout: default_lockstep_timeout(periods, config.simulation.period_s), safe }
    }
}

/// max(W T, [`LOCKSTEP_WATCHDOG_FLOOR`]).
pub fn default_lockstep_timeout(periods: u32, period_s: f64) -> Duration {
    Duration::from_secs_f64(periods as f64 * period_s).max(LOCKSTEP_WATCHDOG_FLOOR)
}

/// Settings of one loop run.
#[derive(Debug, Clone)]
pub struct LoopOptions {
    pub mode: Mode,
    /// Wall-clock speed-up (period T / time_scale): the realtime period, and the period of a
    /// lockstep plant in its safe state.
    pub time_scale: f64,
    pub hold: HoldPolicy,
    /// Number of periods (samples 0..steps), then the final sample `steps`.
    pub steps: u64,
    /// First sample served (0; a resumed plant continues its predecessor's numbering).
    pub first_seq: u64,
    /// Input bound the torque is validated against.
    pub u_max: f64,
    /// Longest controller absence (no live controller) before the run ends, and the wait for
    /// the final answer.
    pub controller_timeout: Duration,
    /// Realtime: time kept between the answer deadline and the next period (default
    /// [`default_margin_ns`]).
    pub margin_ns: Option<u64>,
    pub watchdog: WatchdogOptions,
    /// Faults injected into the state samples this plant sends.
    pub faults: FaultArgs,
    /// Allocation counter of the calling thread (`runtime::alloc_count::thread_allocations`
    /// when the binary counts; tests may pass a constant).
    pub allocations: fn() -> u64,
    /// Called at every period and, with `alive_every`, between the slices of a longer wait,
    /// from the loop thread (`runtime::notify::pet`: systemd's watchdog; tests may pass a no-op).
    pub alive: fn(),
    /// Longest wait between two calls of `alive` while the loop waits for an answer (a lockstep
    /// answer may take L, the final one up to the controller timeout). None: waits are not cut.
    pub alive_every: Option<Duration>,
}

/// How the run ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum End {
    /// All steps ran and the final sample went out.
    Completed,
    /// A stop was requested (SIGINT/SIGTERM); the final sample went out.
    Interrupted,
    /// No live controller existed for longer than the controller timeout. `seq`: the sample
    /// being served.
    ControllerLost { seq: u64 },
}

impl End {
    pub fn name(&self) -> &'static str {
        match self {
            End::Completed => "completed",
            End::Interrupted => "interrupted",
            End::ControllerLost { .. } => "controller_lost",
        }
    }
}

/// Heap allocations of the loop thread after [`WARMUP_STEPS`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct HotPath {
    pub from_step: u64,
    pub steps: u64,
    /// Allocations of the loop thread, checkpoints excluded.
    pub allocations: u64,
    /// Publishes in the same window (iceoryx2 allocates once per publish).
    pub publishes: u64,
}

/// Result of a run.
pub struct Outcome {
    pub end: End,
    pub counters: Counters,
    pub faults: PlantFaults,
    /// Publish stamp -> torque received, per answered period.
    pub round_trip: LatencyRecorder,
    /// Realtime: wake-up minus scheduled start, per wake-up.
    pub wakeup_jitter: LatencyRecorder,
    /// Realtime: wake-up to wake-up.
    pub period: LatencyRecorder,
    pub hot_path: HotPath,
    /// Realtime: the deadline margin used, ns.
    pub margin_ns: Option<u64>,
    /// Seq and time of the last sample published (the final one when it went out).
    pub last_seq: u64,
}

/// A torque answer to the sample being served.
enum Answer {
    Valid { torque: TorqueSample, u: Input, recv_ns: u64 },
    Rejected { torque: TorqueSample, why: Rejection },
    Missing,
    PeerGone,
    Interrupted,
}

/// Waits until `deadline_ns` for the answer to (`run_id`, `seq`), discarding stale answers.
fn await_answer(
    ep: &mut PlantEndpoint,
    run_id: u64,
    seq: u64,
    deadline_ns: u64,
    u_max: f64,
    counters: &mut Counters,
    stop: &dyn Fn() -> bool,
    (alive, alive_every): (fn(), Option<Duration>),
) -> Result<Answer, IpcError> {
    loop {
        let remaining = Duration::from_nanos(deadline_ns.saturating_sub(mono_now_ns()));
        let slice = alive_every.map_or(remaining, |every| remaining.min(every));
        match ep.wait_torque(slice)? {
            WaitResult::Received(t) => {
                let recv_ns = mono_now_ns();
                if t.plant_run_id != run_id || t.answers_seq < seq {
                    counters.stale_torques += 1;
                    counters.rejected_by_cause.add(Rejection::Stale);
                    continue;
                }
                if t.answers_seq > seq {
                    // answers a sample not published yet: not ours to apply
                    counters.rejected_by_cause.add(Rejection::Sequence);
                    continue;
                }
                return Ok(match validate(&t, u_max) {
                    Ok(u) => Answer::Valid { torque: t, u, recv_ns },
                    Err(why) => Answer::Rejected { torque: t, why },
                });
            }
            // a slice of a longer wait ended: the loop is alive, keep waiting
            WaitResult::Timeout if remaining > slice => alive(),
            WaitResult::Timeout => return Ok(Answer::Missing),
            WaitResult::PeerGone => return Ok(Answer::PeerGone),
            WaitResult::Interrupted => {
                if stop() {
                    return Ok(Answer::Interrupted);
                }
            }
        }
    }
}

/// Per-run loop state shared by both modes.
struct Loop<'a, S: RowSink> {
    ep: &'a mut PlantEndpoint,
    plant: &'a mut Plant,
    sink: &'a mut S,
    opts: &'a LoopOptions,
    stop: &'a dyn Fn() -> bool,
    counters: Counters,
    faults: PlantFaults,
    round_trip: LatencyRecorder,
    /// Flags owed to the next published sample (HOLD_APPLIED, OVERRUN).
    pending_flags: u32,
    base_flags: u32,
    /// (step, allocations, publishes, excluded allocations) at the end of warm-up.
    hot_start: Option<(u64, u64, u64, u64)>,
    /// Allocations made by checkpoints (not the loop's own).
    excluded_allocs: u64,
    /// Consecutive periods without a valid torque.
    missing: u32,
    safe: bool,
    /// Reception of the last valid torque (run start before the first).
    last_valid_ns: u64,
    /// Since when no live controller exists (None: one does).
    absent_since: Option<u64>,
    current_controller: Option<u64>,
    /// Wall-clock period T / time_scale, ns.
    period_wall_ns: u64,
    /// The next step an injected fault is due.
    fault_schedule: FaultSchedule,
}

/// What serving one published period led to.
enum Served {
    Next,
    Stop,
    Lost,
}

fn ms(ns: u64) -> f64 {
    ns as f64 / 1e6
}

impl<S: RowSink> Loop<'_, S> {
    fn mark_warmup(&mut self, k: u64) {
        if k == self.opts.first_seq + WARMUP_STEPS && self.hot_start.is_none() {
            self.hot_start = Some((k, (self.opts.allocations)(), self.ep.stats().published, self.excluded_allocs));
        }
    }

    fn hot_path(&self, end_k: u64) -> HotPath {
        match self.hot_start {
            Some((k0, a0, p0, x0)) => HotPath {
                from_step: k0,
                steps: end_k.saturating_sub(k0),
                allocations: ((self.opts.allocations)() - a0).saturating_sub(self.excluded_allocs - x0),
                publishes: self.ep.stats().published - p0,
            },
            None => HotPath { from_step: self.opts.first_seq + WARMUP_STEPS, ..HotPath::default() },
        }
    }

    fn event(&mut self, kind: &'static str, cause: &'static str, seq: u64, now: u64) {
        if self.faults.events.len() < MAX_EVENTS {
            let since_last_valid_ms = ms(now.saturating_sub(self.last_valid_ns));
            self.faults.events.push(FaultEvent { kind, cause, seq, mono_ns: now, since_last_valid_ms });
        } else {
            self.faults.events_dropped += 1;
        }
    }

    /// Enters the safe state.
    fn trip(&mut self, cause: &'static str, seq: u64, now: u64) {
        self.safe = true;
        self.faults.watchdog_trips += 1;
        self.faults.max_detect_ms = self.faults.max_detect_ms.max(ms(now.saturating_sub(self.last_valid_ns)));
        self.event("safe_state_entry", cause, seq, now);
    }

    /// A valid answer from `id`: tracks controller runs (a new id is a restarted controller).
    fn note_controller(&mut self, id: u64, seq: u64, now: u64) {
        if self.current_controller != Some(id) {
            if self.current_controller.is_some() {
                self.faults.reconnects += 1;
                self.event("new_controller", "", seq, now);
            }
            self.current_controller = Some(id);
            if !self.faults.controller_runs.iter().any(|r| r.controller_run_id == id) && self.faults.controller_runs.len() < MAX_CONTROLLER_RUNS {
                self.faults.controller_runs.push(ControllerRun { controller_run_id: id, first_seq: seq, answered: 0 });
            }
        }
        if let Some(r) = self.faults.controller_runs.iter_mut().rev().find(|r| r.controller_run_id == id) {
            r.answered += 1;
        }
    }

    /// Integrates period k with `u`, logs it; offers a checkpoint every
    /// [`CHECKPOINT_PERIODS`] periods.
    fn finish_period(&mut self, row: StepRow, u: Input) -> Result<(), LoopError> {
        (self.opts.alive)();
        self.sink.row(&row).map_err(LoopError::Log)?;
        self.plant.write(u);
        self.plant.advance();
        self.counters.periods_integrated += 1;
        if !self.plant.state().iter().all(|v| v.is_finite()) {
            // the integrator itself diverged (e.g. an implausible model); nothing after this
            // period would mean anything
            let z = self.plant.state();
            return Err(LoopError::Diverged { seq: row.seq, state: [z[0], z[1], z[2], z[3], z[4]] });
        }
        if self.counters.periods_integrated.is_multiple_of(CHECKPOINT_PERIODS) {
            let a0 = (self.opts.allocations)();
            self.faults.rejected_samples = self.counters.rejected_by_cause;
            self.faults.superseded_torques = self.ep.stats().superseded;
            self.faults.in_safe_state_at_end = self.safe;
            let z = self.plant.state();
            let c = Checkpoint { counters: &self.counters, faults: &self.faults, next_seq: row.seq + 1, z: [z[0], z[1], z[2], z[3], z[4]] };
            let r = self.sink.checkpoint(&c).map_err(LoopError::Checkpoint);
            self.excluded_allocs += (self.opts.allocations)() - a0;
            r?;
        }
        Ok(())
    }

    /// The input for a period without a valid torque: the safe state's, or the hold policy's.
    fn fallback_input(&self) -> Input {
        if self.safe {
            self.opts.watchdog.safe.input(self.plant.state())
        } else {
            self.opts.hold.input(self.plant.input())
        }
    }

    /// Publishes sample k (applying an injected fault), waits until `rt_deadline` (realtime)
    /// or the lockstep watchdog (lockstep; one wall-clock period in the safe state), applies
    /// the answer, the hold policy or the safe state, integrates.
    ///
    /// One piece: it is one period of the loop, read top to bottom in the order the period
    /// happens (publish, wait, judge the answer, apply, integrate, log); that order is the
    /// safety argument.
    fn serve(&mut self, k: u64, rt_deadline: Option<u64>, jitter_ns: Option<u64>) -> Result<Served, LoopError> {
        // due at k, or scheduled in periods an overrun skipped (not lost to the overrun)
        let fault = self.fault_schedule.fire(k);
        let mut flags = self.base_flags | self.pending_flags;
        if self.safe {
            flags |= state_flags::SAFE_STATE;
        }
        let sample = self.plant.read(k, flags);
        let mut out = sample;
        match fault {
            Some(FaultKind::Exit) => {
                eprintln!("plant: injected fault: exiting abruptly at step {k}");
                // SAFETY: _exit ends the process at once, as a crash would (no clean-up).
                unsafe { libc::_exit(9) }
            }
            Some(FaultKind::Stall | FaultKind::Delay) => {
                self.faults.injected += 1;
                std::thread::sleep(self.opts.faults.duration());
            }
            Some(FaultKind::Nan) => {
                self.faults.injected += 1;
                out.z[0] = f64::NAN;
            }
            Some(FaultKind::Drop) => self.faults.injected += 1,
            None => {}
        }
        let sent = if fault == Some(FaultKind::Drop) {
            mono_now_ns()
        } else {
            let sent = self.ep.publish_state(&out).map_err(|source| LoopError::Ipc { what: format!("publishing state {k}"), source })?;
            self.counters.published += 1;
            sent
        };
        let lockstep = rt_deadline.is_none();
        let deadline = match rt_deadline {
            Some(d) => d,
            None if self.safe => sent.saturating_add(self.period_wall_ns),
            None => sent.saturating_add(self.opts.watchdog.lockstep_timeout.as_nanos() as u64),
        };
        let answer = await_answer(self.ep, self.plant.run_id(), k, deadline, self.opts.u_max, &mut self.counters, self.stop, (self.opts.alive, self.opts.alive_every))
            .map_err(|source| LoopError::Ipc { what: format!("waiting for torque {k}"), source })?;
        let now = mono_now_ns();
        let mut row = StepRow {
            seq: k,
            t: sample.plant_time_s,
            // the true state: published samples may carry --state-noise
            z: self.plant.state_array(),
            u: [0.0, 0.0],
            held: true,
            torque: TorqueStatus::Late,
            round_trip_ns: None,
            wakeup_jitter_ns: jitter_ns,
            flags,
            verdict: None,
            safe_state: false,
            fault: fault.filter(|f| *f != FaultKind::Exit),
            controller_run: None,
            state_mono_ns: Some(sent),
        };
        let mut outcome = Served::Next;
        let mut trip: Option<&'static str> = None;
        let valid = match answer {
            Answer::Valid { torque, recv_ns, .. } if !verdict::is_closed_loop(torque.verdict) => {
                // Not computed from the state it answers (the controller rejected that state):
                // applying it would be open loop, so it is a period without a valid torque.
                self.absent_since = None;
                self.counters.open_loop_answers += 1;
                self.faults.bad_state_answers += 1;
                row.torque = TorqueStatus::OpenLoop;
                row.round_trip_ns = Some(recv_ns.saturating_sub(sent));
                row.verdict = Some(torque.verdict);
                row.controller_run = Some(torque.controller_run_id);
                trip = Some("open_loop_answers");
                None
            }
            Answer::Valid { torque, u, recv_ns } => {
                self.absent_since = None;
                let rt = recv_ns.saturating_sub(sent);
                self.round_trip.record_ns(rt);
                self.counters.answered += 1;
                row.u = torque.u;
                row.held = false;
                row.torque = TorqueStatus::Ok;
                row.round_trip_ns = Some(rt);
                row.verdict = Some(torque.verdict);
                row.controller_run = Some(torque.controller_run_id);
                self.note_controller(torque.controller_run_id, k, recv_ns);
                self.last_valid_ns = recv_ns;
                Some(u)
            }
            Answer::Rejected { torque, why } => {
                self.absent_since = None;
                self.counters.rejected_by_cause.add(why);
                self.counters.rejected_torques += 1;
                if why == Rejection::OutOfRange {
                    self.faults.torques_above_umax += 1;
                }
                row.torque = TorqueStatus::Rejected(why);
                row.verdict = Some(torque.verdict);
                row.controller_run = Some(torque.controller_run_id);
                None
            }
            Answer::Missing => {
                self.counters.late_torques += 1;
                if lockstep && !self.safe {
                    // the lockstep watchdog expired: no valid torque for that long
                    trip = Some("lockstep_timeout");
                }
                None
            }
            Answer::PeerGone => {
                self.counters.late_torques += 1;
                row.torque = TorqueStatus::ControllerGone;
                let since = *self.absent_since.get_or_insert(now);
                if since == now {
                    self.faults.controller_lost += 1;
                    self.faults.max_peer_gone_ms = self.faults.max_peer_gone_ms.max(ms(now.saturating_sub(self.last_valid_ns)));
                    self.event("controller_gone", "", k, now);
                }
                if now.saturating_sub(since) >= self.opts.controller_timeout.as_nanos() as u64 {
                    return Ok(Served::Lost);
                }
                trip = Some("controller_gone");
                None
            }
            Answer::Interrupted => {
                self.counters.late_torques += 1;
                row.torque = TorqueStatus::Interrupted;
                outcome = Served::Stop;
                None
            }
        };
        let u = match valid {
            Some(u) => {
                self.missing = 0;
                if self.safe {
                    self.safe = false;
                    self.faults.safe_state_exits += 1;
                    self.event("safe_state_exit", "", k, now);
                }
                u
            }
            None => {
                if !matches!(outcome, Served::Stop) {
                    self.missing = self.missing.saturating_add(1);
                    let cause = match (trip, self.missing >= self.opts.watchdog.periods) {
                        // these trip only once W periods in a row had no valid torque
                        (Some("open_loop_answers"), false) => None,
                        (Some(c), _) => Some(c),
                        (None, true) => Some("missing_periods"),
                        (None, false) => None,
                    };
                    if let (Some(cause), false) = (cause, self.safe) {
                        self.trip(cause, k, now);
                    }
                }
                if self.safe {
                    row.safe_state = true;
                    self.faults.safe_state_steps += 1;
                }
                let u = self.fallback_input();
                row.u = [u[0], u[1]];
                u
            }
        };
        self.pending_flags = 0;
        if row.held {
            self.counters.hold_steps += 1;
            self.pending_flags |= state_flags::HOLD_APPLIED;
        }
        let safe_period = row.safe_state;
        self.finish_period(row, u)?;
        if lockstep && safe_period && matches!(outcome, Served::Next) {
            // in the safe state lockstep runs on wall-clock periods (an early "gone" must not
            // make it spin)
            sleep_until(sent.saturating_add(self.period_wall_ns), self.stop);
        }
        Ok(outcome)
    }

    /// Publishes the final sample `seq` and waits up to `wait` for its answer (logged only).
    /// `aborted`: the run ends before its configured last sample (flag `ABORTED`).
    fn final_sample(&mut self, seq: u64, wait: Duration, aborted: bool) -> Result<(), LoopError> {
        let mut flags = self.base_flags | self.pending_flags | state_flags::FINAL;
        if aborted {
            flags |= state_flags::ABORTED;
        }
        if self.safe {
            flags |= state_flags::SAFE_STATE;
        }
        let sample = self.plant.read(seq, flags);
        let sent = self.ep.publish_state(&sample).map_err(|source| LoopError::Ipc { what: format!("publishing the final state {seq}"), source })?;
        self.counters.published += 1;
        let deadline = sent.saturating_add(wait.as_nanos() as u64);
        // the final answer is awaited after a stop too (up to `wait`)
        self.ep.end_waits_on_stop(false);
        let answer = await_answer(self.ep, self.plant.run_id(), seq, deadline, self.opts.u_max, &mut self.counters, &|| true, (self.opts.alive, self.opts.alive_every))
            .map_err(|source| LoopError::Ipc { what: "waiting for the final torque".into(), source })?;
        let mut row = StepRow {
            seq,
            t: sample.plant_time_s,
            // the true state: published samples may carry --state-noise
            z: self.plant.state_array(),
            u: [f64::NAN, f64::NAN],
            held: false,
            torque: TorqueStatus::FinalMissing,
            round_trip_ns: None,
            wakeup_jitter_ns: None,
            flags,
            verdict: None,
            safe_state: false,
            fault: None,
            controller_run: None,
            state_mono_ns: Some(sent),
        };
        match answer {
            Answer::Valid { torque, .. } => {
                // no round trip: the controller acknowledges the final sample without a
                // control step (no solve), so its answer time is not one of the loop's round
                // trips (the histogram leaves it out too; in the series it read as a drop to 0)
                row.u = torque.u;
                row.torque = TorqueStatus::Final;
                row.verdict = Some(torque.verdict);
                row.controller_run = Some(torque.controller_run_id);
                self.counters.final_answered = true;
            }
            Answer::Rejected { torque, .. } => {
                row.u = torque.u;
                row.verdict = Some(torque.verdict);
                row.controller_run = Some(torque.controller_run_id);
                self.counters.final_answered = true;
            }
            _ => {}
        }
        self.sink.row(&row).map_err(LoopError::Log)
    }
}

/// Why the plant's loop stopped with a failure (exit 1).
#[derive(Debug, thiserror::Error)]
pub enum LoopError {
    /// plant.csv could not take a row.
    #[error("plant.csv: {0}")]
    Log(std::io::Error),
    /// The integrator diverged: nothing after this period would mean anything.
    #[error("the plant's state is not finite after period {seq}: {state:?}")]
    Diverged { seq: u64, state: [f64; 5] },
    /// A summary.json checkpoint could not be handed over or written.
    #[error("summary.json: {0}")]
    Checkpoint(std::io::Error),
    /// The endpoint failed: what the loop was doing, and why.
    #[error("{what}: {source}")]
    Ipc { what: String, source: IpcError },
}

/// A loop that failed: why, and what it had counted until then.
pub struct LoopFailure {
    pub error: LoopError,
    pub outcome: Outcome,
}

impl std::fmt::Debug for LoopFailure {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "LoopFailure({:?})", self.error)
    }
}

/// The seq after a served period, or how the loop ended and the seq it ended at (a stop
/// still counts the period it answered; a lost controller does not).
fn next_seq(served: Served, k: u64) -> ControlFlow<(End, u64), u64> {
    match served {
        Served::Next => ControlFlow::Continue(k + 1),
        Served::Stop => ControlFlow::Break((End::Interrupted, k + 1)),
        Served::Lost => ControlFlow::Break((End::ControllerLost { seq: k }, k)),
    }
}

/// Runs the loop until all steps ran, a stop is requested, or the controller is lost.
/// The controller must already be present (see `PlantEndpoint::wait_for_controller`).
/// `Err`: an IPC or I/O failure, or a diverged integrator.
///
/// One piece: the schedule (absolute deadlines, skipped periods integrated under hold, the
/// final sample) is one loop whose per-period decisions depend on the previous period's.
pub fn run(
    ep: &mut PlantEndpoint,
    plant: &mut Plant,
    opts: &LoopOptions,
    sink: &mut impl RowSink,
    stop: &dyn Fn() -> bool,
) -> Result<Outcome, Box<LoopFailure>> {
    let cap = opts.steps.saturating_sub(opts.first_seq) as usize + 1;
    let period_wall_ns = (plant.period_s() / opts.time_scale * 1e9).round() as u64;
    let mut lp = Loop {
        ep,
        plant,
        sink,
        opts,
        stop,
        counters: Counters::default(),
        faults: PlantFaults {
            controller_runs: Vec::with_capacity(MAX_CONTROLLER_RUNS),
            events: Vec::with_capacity(MAX_EVENTS),
            ..PlantFaults::default()
        },
        round_trip: LatencyRecorder::new(cap),
        pending_flags: 0,
        base_flags: if opts.mode == Mode::Lockstep { state_flags::LOCKSTEP } else { 0 },
        hot_start: None,
        excluded_allocs: 0,
        missing: 0,
        safe: false,
        last_valid_ns: mono_now_ns(),
        absent_since: None,
        current_controller: None,
        period_wall_ns,
        fault_schedule: FaultSchedule::new(opts.faults.clone(), opts.first_seq),
    };
    let mut wakeup_jitter = LatencyRecorder::new(cap);
    let mut period = LatencyRecorder::new(cap);
    let mut end = End::Completed;
    let mut margin = None;
    let k0 = opts.first_seq;
    let mut k = k0;
    let mut hot_path = None;
    let mut last_seq = k0.saturating_sub(1);
    // Every way out of the loop, a failure too, ends in an Outcome: the final summary of a
    // failed run keeps what was counted (it replaces the last checkpoint).
    let mut drive = || -> Result<(), LoopError> {
        match opts.mode {
            Mode::Lockstep => {
                while k < opts.steps {
                    lp.mark_warmup(k);
                    if stop() {
                        end = End::Interrupted;
                        break;
                    }
                    match next_seq(lp.serve(k, None, None)?, k) {
                        ControlFlow::Continue(next) => k = next,
                        ControlFlow::Break((stopped, next)) => {
                            (end, k) = (stopped, next);
                            break;
                        }
                    }
                }
            }
            Mode::Realtime => {
                // first period one period from now (at least FIRST_PERIOD_AFTER_NS), so set-up
                // costs do not count as jitter; the schedule counts periods from the first
                // sample served
                let sched = Schedule::new(mono_now_ns() + period_wall_ns.max(FIRST_PERIOD_AFTER_NS), lp.plant.period_s(), opts.time_scale);
                // detection times before the first valid torque count from one period before
                // the first state, not from the start-up allowance
                lp.last_valid_ns = sched.start(0).saturating_sub(period_wall_ns);
                let m = opts.margin_ns.unwrap_or_else(|| default_margin_ns(sched.period_ns()));
                margin = Some(m);
                let mut prev_wake: Option<u64> = None;
                while k < opts.steps {
                    lp.mark_warmup(k);
                    let i = k - k0;
                    if stop() || !sleep_until(sched.start(i), stop) {
                        end = End::Interrupted;
                        break;
                    }
                    let wake = mono_now_ns();
                    let jitter = wake.saturating_sub(sched.start(i));
                    wakeup_jitter.record_ns(jitter);
                    if let Some(p) = prev_wake {
                        period.record_ns(wake - p);
                    }
                    prev_wake = Some(wake);
                    let (served, skipped) = sched.after_wake(i, wake);
                    if skipped > 0 {
                        lp.counters.overruns += 1;
                        while k < (k0 + served).min(opts.steps) {
                            // a skipped period had no valid torque either: W in a row trip the
                            // watchdog (a stalled plant must not integrate a held torque for ever)
                            lp.missing = lp.missing.saturating_add(1);
                            if lp.missing >= opts.watchdog.periods && !lp.safe {
                                lp.trip("skipped_periods", k, mono_now_ns());
                            }
                            let z = *lp.plant.state();
                            let u = lp.fallback_input();
                            let row = StepRow {
                                seq: k,
                                t: lp.plant.time_of(k),
                                z: [z[0], z[1], z[2], z[3], z[4]],
                                u: [u[0], u[1]],
                                held: true,
                                torque: TorqueStatus::Skipped,
                                round_trip_ns: None,
                                wakeup_jitter_ns: None,
                                flags: 0,
                                verdict: None,
                                safe_state: lp.safe,
                                fault: None,
                                controller_run: None,
                                state_mono_ns: None,
                            };
                            lp.finish_period(row, u)?;
                            lp.counters.skipped_periods += 1;
                            k += 1;
                        }
                        lp.pending_flags |= state_flags::OVERRUN | state_flags::HOLD_APPLIED;
                        if k >= opts.steps {
                            break;
                        }
                    }
                    let i = k - k0;
                    match next_seq(lp.serve(k, Some(sched.deadline(i, m)), Some(jitter))?, k) {
                        ControlFlow::Continue(next) => k = next,
                        ControlFlow::Break((stopped, next)) => {
                            (end, k) = (stopped, next);
                            break;
                        }
                    }
                }
                if end == End::Completed {
                    sleep_until(sched.start(k - k0), stop);
                }
            }
        }
        hot_path = Some(lp.hot_path(k));
        last_seq = k.saturating_sub(1);
        match end {
            End::Completed => {
                lp.final_sample(k, opts.controller_timeout, false)?;
                last_seq = k;
            }
            End::Interrupted => {
                lp.final_sample(k, FINAL_WAIT_ON_STOP.min(opts.controller_timeout), true)?;
                last_seq = k;
            }
            End::ControllerLost { .. } => {}
        }
        Ok(())
    };
    let driven = drive();
    let hot_path = hot_path.unwrap_or_else(|| lp.hot_path(k));
    lp.faults.in_safe_state_at_end = lp.safe;
    lp.faults.superseded_torques = lp.ep.stats().superseded;
    lp.faults.rejected_samples = lp.counters.rejected_by_cause;
    let outcome = Outcome {
        end,
        counters: lp.counters,
        faults: lp.faults,
        round_trip: lp.round_trip,
        wakeup_jitter,
        period,
        hot_path,
        margin_ns: margin,
        last_seq,
    };
    match driven {
        Ok(()) => Ok(outcome),
        Err(error) => Err(Box::new(LoopFailure { error, outcome })),
    }
}
