//! `controller run`: the controller process of the two-process loop.
//!
//! Thin loop around the control law: wait for a state sample (event-driven), check it,
//! `update`, publish the torque, record. The solve has an explicit budget (the solver's time
//! limit, default `controller.solve_budget_fraction` x T; none in lockstep unless given): a
//! step that misses it, fails, or is infeasible still answers on time with the last accepted
//! gain, and the monitor counts it by cause.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use serde::Serialize;
use runtime::background::FileWriter;
use shared::config::Config;
use shared::checks::{check_state, Rejection, RejectionCounts};
use shared::contract::{mono_now_ns, new_run_id, state_flags, torque_flags, verdict, StateSample, TorqueSample};
use runtime::faults::{FaultArgs, FaultKind, FaultSchedule};
use runtime::ipc::{ControllerEndpoint, IpcConfig, WaitMode, WaitResult};
use shared::model::State;
use runtime::files::{write_atomic, OutDir, OutputError, Role, RowFile, RowWriteError};
use runtime::ipc::IpcError;
use runtime::rt::{RtArgs, RtReport};
use runtime::log_limit::{held_back_note, LogLimiter};
use shared::safe_state::SafeInput;
use runtime::{notify, signals};
use shared::timing::{LatencyRecorder, LatencyStats};

use controller::deadline::{verdict_of, DeadlineMisses, DeadlineMonitor};
use controller::law::{ControlLaw, ControlOutput};
use controller::offline::{build_law, LawChoice};
use controller::assurance::{observation, AssuranceMonitor, AssuranceStep, OutsideDesignAction, VerdictEvent, OUTSIDE_DESIGN_EXIT_CODE};
use controller::schedule::PlantSchedule;
use controller::records::{write_row, RunLabels, StepRecord, TrackingAccumulator, TrackingSummary, CSV_HEADER};

pub struct RunOptions {
    pub prefix: String,
    /// iceoryx2's root (`--iceoryx2-root`, else `ipc.root_dir`); None: the default.
    pub iceoryx2_root: Option<PathBuf>,
    pub wait: WaitMode,
    /// How long to wait for a plant to appear (at start and after losing it).
    pub plant_timeout: Duration,
    /// No state for this long while a plant is connected: the plant is reported lost.
    pub state_timeout: Duration,
    pub out: PathBuf,
    /// `--out-root`/`--keep-runs`: a new folder per run instead of `out`.
    pub runs: runtime::runs::RunsArgs,
    /// Explicit solve budget; None: fraction of T in realtime, unlimited in lockstep.
    pub solve_budget: Option<Duration>,
    /// The realtime plant's time scale (`--time-scale`): its wall-clock period is T / this.
    pub time_scale: f64,
    pub law: LawChoice,
    pub rt: RtArgs,
    /// Solve once at start for the configured z(0), without a budget, so every later fallback
    /// has a gain (see `ControlLaw::seed`).
    pub seed: bool,
    /// Exit (code 4) as soon as the plant is lost instead of waiting for it to reappear.
    pub exit_on_plant_lost: bool,
    pub faults: FaultArgs,
    /// What `outside_design` does besides being recorded.
    pub on_outside_design: OutsideDesignAction,
}

/// A change of the plant's period in use, relative, that the default budget follows.
const PERIOD_CHANGE: f64 = 0.05;

/// Of a period, what an answer needs after its solve ends (the check of a solution made
/// ahead, publishing, the transport, a solver's last iteration past its limit): a solve is
/// bounded to end this much before the plant's deadline.
const ANSWER_GUARD_PERIODS: f64 = 0.1;

/// The `Instant` of a CLOCK_MONOTONIC time in ns (both read the same clock on Linux).
fn instant_at_mono_ns(ns: u64) -> Instant {
    let (now, now_ns) = (Instant::now(), mono_now_ns());
    if ns >= now_ns {
        now + Duration::from_nanos(ns - now_ns)
    } else {
        now.checked_sub(Duration::from_nanos(now_ns - ns)).unwrap_or(now)
    }
}

/// Flags a torque as the safe-state command, SATURATED when that command was scaled down to
/// the input bound (and not because of a law's command it replaced).
fn mark_safe_command(torque: &mut TorqueSample, clipped: bool) {
    torque.flags = (torque.flags & !torque_flags::SATURATED) | torque_flags::SAFE_COMMAND | if clipped { torque_flags::SATURATED } else { 0 };
}

/// The shortest wall-clock time between two periodic summaries (they come every
/// `CHECKPOINT_PERIODS` answers otherwise).
const CHECKPOINT_MIN_INTERVAL: Duration = Duration::from_secs(1);

/// How the run ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum RunEnd {
    /// The plant's FINAL sample was answered.
    Completed,
    /// SIGINT / SIGTERM / SIGHUP (also when the stop came before it took the plant's ABORTED
    /// final, which the same stop, forwarded by rehearse, makes the plant send).
    Interrupted,
    /// The plant vanished and did not come back within the timeout.
    PlantLost,
    /// No plant appeared at start.
    NoPlant,
    /// The plant's final sample said its run ended early (`ABORTED`: stopped by a signal or
    /// an error), so this run did not complete either.
    PlantAborted,
    /// The controller itself failed (an I/O or IPC error; the message says which).
    Failed,
    /// `--on-outside-design exit`: the rig left the design polytope (docs/assurance.md).
    OutsideDesign,
}

impl RunEnd {
    /// Process exit code: 0 completed, 128 + the signal's number when interrupted (130 for
    /// SIGINT, 143 for SIGTERM, 129 for SIGHUP), 3 no plant, 4 plant lost or ended its run early, 1 failed.
    pub fn exit_code(&self) -> u8 {
        match self {
            RunEnd::Completed => 0,
            RunEnd::Interrupted => signals::exit_code(),
            RunEnd::NoPlant => 3,
            RunEnd::PlantLost | RunEnd::PlantAborted => 4,
            RunEnd::Failed => 1,
            RunEnd::OutsideDesign => OUTSIDE_DESIGN_EXIT_CODE,
        }
    }
}

/// Most fault events kept in the summary (the counters count them all).
pub const MAX_EVENTS: usize = 64;

/// One fault-related event on the host's `CLOCK_MONOTONIC` (the launcher times a kill of the
/// plant against these).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ControllerEvent {
    /// `plant_lost`, `plant_back` (states again after a loss), `new_plant_run`, `state_rejected`,
    /// `safe_command_start` (W rejected states in a row: safe-state commands from here; cause:
    /// the rejection's), `safe_command_end` (a state accepted again).
    pub kind: &'static str,
    /// `state_rejected`: the rejection cause; otherwise empty.
    pub cause: &'static str,
    /// The state's sequence number (`plant_lost`: the last one received).
    pub seq: u64,
    pub mono_ns: u64,
    /// Time since the last accepted state, ms.
    pub since_last_state_ms: f64,
}

/// Controller-side fault figures (the launcher merges them with the plant's).
#[derive(Debug, Clone, Default, Serialize, PartialEq)]
pub struct ControllerFaults {
    /// State samples rejected before the solver, by cause.
    pub rejected_samples: RejectionCounts,
    /// Sequence numbers skipped by the plant (samples lost or periods overrun).
    pub sequence_gaps: u64,
    /// Times the plant was declared lost (no state within --state-timeout-s, or its node died).
    pub plant_lost: u64,
    /// Plant runs after the first one (restarts the controller resynchronised on).
    pub reconnects: u64,
    /// Longest time from the last state received to declaring the plant lost (ms).
    pub max_detect_ms: f64,
    /// Faults this process injected into its own torques (test scenarios).
    pub injected: u64,
    /// The first [`MAX_EVENTS`] events (preallocated: recording one allocates nothing).
    pub events: Vec<ControllerEvent>,
    /// Events not kept.
    pub events_dropped: u64,
}

#[derive(Serialize)]
pub struct RunSummary {
    /// The key is `outcome`: `end` is a jq keyword.
    #[serde(rename = "outcome")]
    pub end: Option<RunEnd>,
    pub mode: &'static str,
    pub law: String,
    pub gain_update: &'static str,
    pub prefix: String,
    pub solve_budget_ms: Option<f64>,
    /// Realtime: the plant's wall-clock period the answer windows were placed with (T over
    /// `--time-scale`, or the measured one if the plant ran at another rate); null in lockstep.
    pub plant_period_ms: Option<f64>,
    pub answered: u64,
    pub tracking: Option<TrackingSummary>,
    pub deadline_misses: DeadlineMisses,
    pub longest_miss_streak: u64,
    pub worst_solve_us: f64,
    pub worst_solve_step: u64,
    pub solved_over_budget: u64,
    pub clamped_steps: u64,
    /// Published torques with ||u|| > u_max (must stay 0).
    pub torques_above_umax: u64,
    /// Answers to rejected states (verdict `BAD_STATE`): not computed from the state they
    /// answer, so open loop. The plant counts each as a period without a valid torque.
    pub open_loop_answers: u64,
    /// Safe-state commands sent (flag `SAFE_COMMAND`): answers to rejected states once
    /// `safety.watchdog_periods` in a row were rejected, until a state is accepted (a part of
    /// `open_loop_answers`), and with `--on-outside-design safe-state` every answer from the
    /// detection on (applied by the plant, not open loop).
    pub safe_state_commands: u64,
    pub plant_runs_seen: u64,
    pub duplicate_samples: u64,
    pub faults: ControllerFaults,
    /// Whether the start-up solve for the configured z(0) gave a gain (null: not attempted).
    pub initial_gain: Option<bool>,
    pub solve_us: LatencyStats,
    pub step_us: LatencyStats,
    pub rt: RtReport,
}


/// Everything a run accumulates; the summary can be written from it at any time.
struct Session<'a> {
    config: &'a Config,
    opts: &'a RunOptions,
    /// The claimed output directory (held for the run: a second controller cannot use it).
    out: OutDir,
    csv: RowFile,
    /// One row of trajectory.csv, formatted here before it is written whole.
    line: Vec<u8>,
    /// Periodic summaries, written off this thread (a file replacement can block).
    checkpoints: FileWriter,
    /// When the last periodic summary was built (see [`CHECKPOINT_MIN_INTERVAL`]).
    last_checkpoint: Option<Instant>,
    run_id: u64,
    solve_rec: LatencyRecorder,
    step_rec: LatencyRecorder,
    /// When each step of `step_rec`'s series received its state (CLOCK_MONOTONIC ns), for
    /// series.csv; the same capacity, so no allocation on the loop.
    step_stamps_ns: Vec<u64>,
    monitor: DeadlineMonitor,
    /// Tracking figures so far, in bounded memory (the rows themselves are in trajectory.csv).
    tracking: TrackingAccumulator,
    law: Option<Box<dyn ControlLaw>>,
    budget: Option<Duration>,
    mode: &'static str,
    plant_run: Option<u64>,
    plant_runs_seen: u64,
    last_seq: Option<u64>,
    fault_schedule: FaultSchedule,
    last_state_ns: u64,
    last_u: [f64; 2],
    answered: u64,
    duplicates: u64,
    clamped: u64,
    above_umax: u64,
    faults: ControllerFaults,
    rt: RtReport,
    seeded: Option<bool>,
    /// The plant is currently declared lost (reset by the next valid state).
    lost: bool,
    /// States rejected in a row (answered ones; repeats are not answered).
    rejected_streak: u32,
    open_loop_answers: u64,
    safe_commands: u64,
    /// What to send after `safety.watchdog_periods` rejected states in a row.
    safe_input: SafeInput,
    /// iceoryx2 id of the current plant run's publisher.
    plant_origin: u128,
    log_new_run: LogLimiter,
    log_foreign: LogLimiter,
    log_behind: LogLimiter,
    log_rejected: LogLimiter,
    /// The run-time assurance: certificate margins, estimates, `outside_design`.
    assurance: AssuranceMonitor,
    /// `--on-outside-design safe-state` after an event: safe-state commands from then on.
    outside_safe: bool,
    /// Realtime: where the plant's answer windows fall (they bound the law's solves).
    schedule: Option<PlantSchedule>,
    /// The plant period the default budget was taken from.
    budget_period_ns: f64,
    /// The answer to the previous accepted sample was the law's (not a safe command).
    last_answer_from_law: bool,
}

/// Outcome of handling one received state sample.
enum Handled {
    Continue,
    /// The plant's last sample was answered; `aborted`: it said its run ended early.
    Final { aborted: bool },
    /// `--on-outside-design exit`: the sample was answered, the run ends.
    OutsideDesign,
}

impl<'a> Session<'a> {
    /// Opens the records in the claimed `out` (trajectory.csv is created here, not before).
    fn new(config: &'a Config, opts: &'a RunOptions, rt: RtReport, out: OutDir, law: Box<dyn ControlLaw>, seeded: Option<bool>) -> Result<Session<'a>, RunError> {
        let csv = RowFile::create(&out.join("trajectory.csv"), CSV_HEADER)?;
        let capacity = config.simulation.steps() + 16;
        let checkpoints = FileWriter::spawn("checkpoints").map_err(|e| RunError::Io(format!("starting the checkpoint writer: {e}")))?;
        Ok(Session {
            config,
            opts,
            out,
            csv,
            // 36 numbers of at most 24 characters (`shared::records::Float`) and the rest:
            // room enough that the row never reallocates
            line: Vec::with_capacity(4096),
            checkpoints,
            run_id: new_run_id(),
            solve_rec: LatencyRecorder::new(capacity),
            step_rec: LatencyRecorder::new(capacity),
            step_stamps_ns: Vec::with_capacity(capacity),
            monitor: DeadlineMonitor::default(),
            tracking: TrackingAccumulator::new(config.simulation.period_s),
            law: Some(law),
            budget: opts.solve_budget,
            mode: "unknown",
            plant_run: None,
            plant_runs_seen: 0,
            last_seq: None,
            fault_schedule: FaultSchedule::new(opts.faults.clone(), 0),
            last_state_ns: 0,
            last_u: [0.0, 0.0],
            last_checkpoint: None,
            answered: 0,
            duplicates: 0,
            clamped: 0,
            above_umax: 0,
            faults: ControllerFaults { events: Vec::with_capacity(MAX_EVENTS), ..ControllerFaults::default() },
            rt,
            seeded,
            lost: false,
            rejected_streak: 0,
            open_loop_answers: 0,
            safe_commands: 0,
            safe_input: SafeInput::from_config(config, config.nominal().gains()),
            plant_origin: 0,
            log_new_run: LogLimiter::new(1000),
            log_foreign: LogLimiter::new(1000),
            log_behind: LogLimiter::new(1000),
            log_rejected: LogLimiter::new(1000),
            assurance: AssuranceMonitor::new(config),
            outside_safe: false,
            schedule: None,
            budget_period_ns: f64::NAN,
            last_answer_from_law: false,
        })
    }

    /// The realtime solve budget when none is given: the gain update's fraction of the
    /// plant's wall-clock period.
    fn default_budget(&self, period_ns: f64) -> Duration {
        Duration::from_secs_f64(self.config.controller.budget_fraction(self.opts.law.gain_update) * period_ns / 1e9)
    }

    /// On the first sample: its LOCKSTEP flag decides the default budget.
    fn connect(&mut self, sample: &StateSample) {
        if self.mode != "unknown" {
            return;
        }
        let lockstep = sample.has(state_flags::LOCKSTEP);
        self.mode = if lockstep { "lockstep" } else { "realtime" };
        let wall_period_ns = self.config.simulation.period_s / self.opts.time_scale * 1e9;
        if self.budget.is_none() && !lockstep {
            self.budget = Some(self.default_budget(wall_period_ns));
        }
        if !lockstep {
            self.schedule = Some(PlantSchedule::new(wall_period_ns));
            self.budget_period_ns = wall_period_ns;
        }
        if let Some(law) = self.law.as_mut() {
            law.set_budget(self.budget);
        }
        eprintln!(
            "controller: plant connected ({}); law {}, solve budget {}",
            self.mode,
            self.opts.law.label(),
            self.budget.map_or("none".into(), |b| format!("{:.1} ms", b.as_secs_f64() * 1e3))
        );
    }

    /// Publishes a torque, applying any injected fault. Returns the send stamp if sent.
    fn publish(&mut self, endpoint: &mut ControllerEndpoint, mut torque: TorqueSample, step: u64, fault: Option<FaultKind>) -> Result<Option<u64>, RunError> {
        match fault {
            Some(FaultKind::Drop) => {
                self.faults.injected += 1;
                return Ok(None);
            }
            Some(FaultKind::Delay) => {
                self.faults.injected += 1;
                std::thread::sleep(self.opts.faults.duration());
            }
            Some(FaultKind::Nan) => {
                self.faults.injected += 1;
                torque.u[0] = f64::NAN;
            }
            Some(FaultKind::Exit) => {
                eprintln!("controller: injected fault: exiting abruptly at step {step}");
                // SAFETY: _exit ends the process at once, as a crash would (no clean-up).
                unsafe { libc::_exit(9) }
            }
            Some(FaultKind::Stall) | None => {}
        }
        let norm = (torque.u[0] * torque.u[0] + torque.u[1] * torque.u[1]).sqrt();
        if norm > self.config.limits.u_max * (1.0 + 1e-9) {
            self.above_umax += 1;
        }
        endpoint.publish_torque(&torque).map(Some).map_err(RunError::Ipc)
    }

    /// One state sample: accept or refuse it, update the law, publish the answer, record.
    /// One piece: the order (check before solve, publish before recording, the assurance's
    /// action on the answer itself) is what the timing and safety claims rest on.
    fn handle(&mut self, endpoint: &mut ControllerEndpoint, sample: StateSample, received_ns: u64) -> Result<Handled, RunError> {
        let origin = endpoint.last_origin();
        let in_contract = sample.check_contract().is_ok();
        // A new publisher whose sequence starts again is a new plant even under the same run id
        // (a rig restarted with a fixed id): the old one's last seq must not refuse it. (A new
        // publisher that goes on with the sequence, a restarted bridge, is the same run.)
        let restarted_same_id = self.plant_run == Some(sample.plant_run_id) && origin != self.plant_origin && self.last_seq.is_some_and(|l| sample.seq <= l);
        if (self.plant_run != Some(sample.plant_run_id) || restarted_same_id) && in_contract {
            // A new plant run is accepted only when the previous plant is gone: declared lost,
            // or replaced (the state service allows one publisher, so another publisher id
            // means the previous plant's endpoint no longer exists). Another run id from the
            // live plant's publisher is not this loop's plant: not solved, not answered.
            let previous_gone = self.plant_run.is_none() || self.lost || origin != self.plant_origin;
            if !previous_gone {
                self.faults.rejected_samples.add(Rejection::ForeignRun);
                self.event("state_rejected", Rejection::ForeignRun.name(), sample.seq, received_ns);
                if let Some(n) = self.log_foreign.allow(received_ns) {
                    eprintln!(
                        "controller: ignoring a state of plant run {:#x} from the live plant's publisher (current run {:#x}){}",
                        sample.plant_run_id,
                        self.plant_run.unwrap_or(0),
                        held_back_note(n)
                    );
                }
                return Ok(Handled::Continue);
            }
            // A new plant run: resynchronise on its sequence numbers.
            if self.plant_run.is_some() {
                if let Some(n) = self.log_new_run.allow(received_ns) {
                    eprintln!("controller: new plant run {:#x}; resynchronising{}", sample.plant_run_id, held_back_note(n));
                }
                self.faults.reconnects += 1;
            }
            self.event("new_plant_run", "", sample.seq, received_ns);
            self.plant_run = Some(sample.plant_run_id);
            self.plant_runs_seen += 1;
            self.assurance.restart();
            self.last_seq = None;
            self.rejected_streak = 0;
        }
        // A sample outside the contract says nothing about who publishes this run: taking its
        // publisher as the plant's would make a restarted rig whose first sample is refused
        // look like the old one, whose last seq then refuses the new one's for good.
        if in_contract {
            self.plant_origin = origin;
        }
        if sample.has(state_flags::FINAL) && in_contract && self.plant_run == Some(sample.plant_run_id) {
            // The plant's last sample ends the run whatever its values: a plant that ends in
            // its safe state (a state out of range) must not leave the controller waiting.
            // Answered so the plant can finish; not a control step.
            let mut torque = TorqueSample::answering(&sample, self.run_id, [0.0, 0.0], verdict::NO_GAIN);
            torque.flags = torque_flags::FINAL;
            torque.recv_mono_ns = received_ns;
            let _ = endpoint.publish_torque(&torque);
            return Ok(Handled::Final { aborted: sample.has(state_flags::ABORTED) });
        }
        if let Err(why) = check_state(&sample, &self.config.safety, self.config.simulation.period_s, self.last_seq, received_ns) {
            self.faults.rejected_samples.add(why);
            self.event("state_rejected", why.name(), sample.seq, received_ns);
            if why == Rejection::Sequence {
                // Already answered: a repeat needs no second answer.
                self.duplicates += 1;
                let last = self.last_seq.unwrap_or(0);
                if sample.seq < last {
                    // not a repeat: the live plant's seq went back (a rig fault). Not answered,
                    // so its own watchdog acts; said here, so the silence has a reason.
                    if let Some(n) = self.log_behind.allow(received_ns) {
                        eprintln!(
                            "controller: not answering state {} of plant run {:#x}: behind the last answered seq {last} (the plant's sequence went back; restart it with a new run id){}",
                            sample.seq,
                            sample.plant_run_id,
                            held_back_note(n)
                        );
                    }
                }
                return Ok(Handled::Continue);
            }
            if let Some(n) = self.log_rejected.allow(received_ns) {
                // the fields the checks of docs/contract.md section 4.5 read, so the rig's
                // engineer sees which one is wrong
                eprintln!(
                    "controller: state {} of plant run {:#x} rejected ({}), answered open loop: plant_time_s {} (seq x T = {}), z {:?}, send_mono_ns {} (arrived {received_ns}){}",
                    sample.seq,
                    sample.plant_run_id,
                    why.name(),
                    sample.plant_time_s,
                    shared::contract::plant_time_of(sample.seq, self.config.simulation.period_s),
                    sample.z,
                    sample.send_mono_ns,
                    held_back_note(n)
                );
            }
            // Not for the solver, but answered, so a lockstep plant is not left waiting; the
            // verdict says the answer is open loop. A few in a row repeat the previous command;
            // from W in a row on the answer is the safe-state command, so a rig that applies
            // whatever it receives still comes to rest.
            self.rejected_streak = self.rejected_streak.saturating_add(1);
            self.open_loop_answers += 1;
            let mut torque = if self.rejected_streak >= self.config.safety.watchdog_periods {
                if self.rejected_streak == self.config.safety.watchdog_periods {
                    self.event("safe_command_start", why.name(), sample.seq, received_ns);
                }
                self.safe_commands += 1;
                let (u, clipped) = self.safe_input.command(&State::from_column_slice(&sample.z));
                let mut t = TorqueSample::answering(&sample, self.run_id, [u[0], u[1]], verdict::BAD_STATE);
                mark_safe_command(&mut t, clipped);
                t
            } else {
                TorqueSample::answering(&sample, self.run_id, self.last_u, verdict::BAD_STATE | verdict::FALLBACK)
            };
            torque.recv_mono_ns = received_ns;
            let fault = self.fault_schedule.fire(sample.seq);
            self.publish(endpoint, torque, sample.seq, fault)?;
            return Ok(Handled::Continue);
        }
        if self.rejected_streak >= self.config.safety.watchdog_periods {
            self.event("safe_command_end", "", sample.seq, received_ns);
        }
        self.rejected_streak = 0;
        if let Some(last) = self.last_seq {
            self.faults.sequence_gaps += sample.seq - last - 1;
        }
        self.last_seq = Some(sample.seq);
        if self.lost {
            self.event("plant_back", "", sample.seq, received_ns);
        }
        self.last_state_ns = received_ns;
        self.lost = false;
        // due at this sample, or scheduled in periods the plant skipped (not lost to them)
        let fault = self.fault_schedule.fire(sample.seq);
        if fault == Some(FaultKind::Stall) {
            self.faults.injected += 1;
            std::thread::sleep(self.opts.faults.duration());
        }
        self.connect(&sample);
        let answer_by = self.place_answer_window(&sample, received_ns);
        let z = State::from_column_slice(&sample.z);
        if self.outside_safe {
            return self.answer_safe_state(endpoint, &sample, &z, received_ns, fault);
        }
        let law = self.law.as_mut().expect("built at start");
        if !sample.previous_answer_applied() {
            law.command_not_applied();
        }
        law.set_deadline(answer_by.map(instant_at_mono_ns));
        let output = law.update(sample.plant_time_s, &z);
        let mut torque = TorqueSample::answering(&sample, self.run_id, [output.u[0], output.u[1]], verdict_of(&output));
        torque.gamma = output.gamma.unwrap_or(f64::NAN);
        torque.solve_ns = output.solve_time.as_nanos() as u64;
        torque.recv_mono_ns = received_ns;
        if output.input_clamped {
            torque.flags |= torque_flags::SATURATED;
        }
        let z_d = law.reference_at(sample.plant_time_s).z;
        // The transition to this sample is the law's input over one whole period unless the
        // plant held, was in its safe state, or the previous answer was not the law's.
        let applied = self.last_answer_from_law && sample.previous_answer_applied();
        let obs = observation(self.opts.law.formulation, sample.seq, &z, &z_d, &output, law.certificate(), applied);
        let assurance = self.assurance.observe(sample.plant_time_s, &obs);
        let gain_age_steps = law.gain_age_steps();
        let mut outcome = Handled::Continue;
        match assurance.event {
            Some(VerdictEvent::Raised(cause)) => {
                self.event("outside_design", cause.name(), sample.seq, received_ns);
                eprintln!("controller: outside_design at step {} (t = {:.3} s, cause {}); --on-outside-design {:?}", sample.seq, sample.plant_time_s, cause.name(), self.opts.on_outside_design);
                match self.opts.on_outside_design {
                    OutsideDesignAction::Report => {}
                    OutsideDesignAction::SafeState => self.outside_safe = true,
                    OutsideDesignAction::Exit => outcome = Handled::OutsideDesign,
                }
            }
            Some(VerdictEvent::Cleared) => self.event("outside_design_cleared", "", sample.seq, received_ns),
            None => {}
        }
        if assurance.unchecked {
            self.event("assurance_unchecked", "no transition to check", sample.seq, received_ns);
            eprintln!("controller: run-time assurance: {} samples up to step {} without a transition to check (consecutive sequence numbers, answer applied)", self.config.assurance.window, sample.seq);
        }
        self.last_answer_from_law = !self.outside_safe;
        // the record shows the command sent
        let sent = if self.outside_safe {
            let (u, clipped) = self.safe_input.command(&z);
            let safe = output.with_safe_command(u, clipped);
            torque.u = [safe.u[0], safe.u[1]];
            torque.verdict = verdict_of(&safe);
            mark_safe_command(&mut torque, clipped);
            self.safe_commands += 1;
            safe
        } else {
            output
        };
        let record = StepRecord { t: sample.plant_time_s, z, z_d, output: sent, gain_age_steps, assurance, state_recv_mono_ns: Some(received_ns) };
        self.send_and_record(endpoint, torque, &record, sample.seq, fault)?;
        if matches!(outcome, Handled::Continue) && !self.outside_safe {
            // gain update ahead solves the next step's problem here, with this answer out,
            // within the next answer's window
            let sent = shared::model::Input::new(self.last_u[0], self.last_u[1]);
            let next_by = answer_by.and(self.schedule.as_ref()).and_then(|s| s.answer_by_ns(sample.seq + 1, ANSWER_GUARD_PERIODS));
            let law = self.law.as_mut().expect("built at start");
            law.set_deadline(next_by.map(instant_at_mono_ns));
            law.after_answer(sample.plant_time_s, &z, &sent);
        }
        Ok(outcome)
    }

    /// Realtime: places the plant's schedule with this accepted sample; returns the latest
    /// time (CLOCK_MONOTONIC, ns) its answer is still useful. None for a lockstep sample (a
    /// lockstep plant after a realtime one waits for its answer).
    fn place_answer_window(&mut self, sample: &StateSample, received_ns: u64) -> Option<u64> {
        if sample.has(state_flags::LOCKSTEP) {
            return None;
        }
        let schedule = self.schedule.as_mut()?;
        if let Some(m) = schedule.observe(sample.plant_run_id, sample.seq, sample.send_mono_ns, received_ns) {
            eprintln!(
                "controller: the plant's period is {:.3} ms, not the {:.3} ms of --time-scale {}; its answer windows are placed with the measured one",
                m.measured_ms, m.assumed_ms, self.opts.time_scale
            );
            self.event("plant_period_mismatch", "", sample.seq, received_ns);
        }
        let period_ns = self.schedule.as_ref()?.period_ns();
        if self.opts.solve_budget.is_none() && (period_ns / self.budget_period_ns - 1.0).abs() > PERIOD_CHANGE {
            // the default budget is a fraction of the plant's period, as measured
            let budget = self.default_budget(period_ns);
            self.budget = Some(budget);
            self.budget_period_ns = period_ns;
            if let Some(law) = self.law.as_mut() {
                law.set_budget(self.budget);
            }
            eprintln!("controller: default solve budget now {:.3} ms (plant period {:.3} ms)", budget.as_secs_f64() * 1e3, period_ns / 1e6);
        }
        self.schedule.as_ref()?.answer_by_ns(sample.seq, ANSWER_GUARD_PERIODS)
    }

    /// Latched in the safe state (`--on-outside-design safe-state`): the safe-state command at
    /// once, without running the law, whose gain would not be used (a solve here only made
    /// the safe command late). Recorded as a step without a solve.
    fn answer_safe_state(&mut self, endpoint: &mut ControllerEndpoint, sample: &StateSample, z: &State, received_ns: u64, fault: Option<FaultKind>) -> Result<Handled, RunError> {
        let law = self.law.as_ref().expect("built at start");
        let reference = law.reference_at(sample.plant_time_s);
        let u_d = reference.feed_forward(&self.config.nominal().gains());
        let output = ControlOutput::not_solved(z, &reference, u_d, self.safe_input.command(z));
        let mut torque = TorqueSample::answering(sample, self.run_id, [output.u[0], output.u[1]], verdict_of(&output));
        mark_safe_command(&mut torque, output.input_clamped);
        torque.recv_mono_ns = received_ns;
        self.safe_commands += 1;
        let record = StepRecord { t: sample.plant_time_s, z: *z, z_d: reference.z, output, gain_age_steps: 0, assurance: AssuranceStep::default(), state_recv_mono_ns: Some(received_ns) };
        self.send_and_record(endpoint, torque, &record, sample.seq, fault)?;
        Ok(Handled::Continue)
    }

    /// The end of every answered step: publish, then time, count, and write the row (the
    /// record's output is what was sent).
    fn send_and_record(&mut self, endpoint: &mut ControllerEndpoint, mut torque: TorqueSample, record: &StepRecord, seq: u64, fault: Option<FaultKind>) -> Result<(), RunError> {
        let output = &record.output;
        let received_ns = torque.recv_mono_ns;
        torque.step_ns = mono_now_ns().saturating_sub(received_ns);
        self.last_u = torque.u;
        if let Some(sent_ns) = self.publish(endpoint, torque, seq, fault)? {
            self.step_rec.record_ns(sent_ns.saturating_sub(received_ns));
            if self.step_stamps_ns.len() < self.step_stamps_ns.capacity() {
                self.step_stamps_ns.push(received_ns);
            }
        }
        // An async step without a completed solve reports zero: no solve to time.
        if !output.solve_time.is_zero() {
            self.solve_rec.record_ns(output.solve_time.as_nanos() as u64);
        }
        self.monitor.observe(seq, output, self.budget);
        self.answered += 1;
        self.clamped += u64::from(output.input_clamped);
        // Flushed per row: after any fault what was written is complete.
        // Whole rows only: a failed write (full disk) leaves the file at its last whole row.
        self.line.clear();
        write_row(&mut self.line, record).map_err(|e| RunError::Io(e.to_string()))?;
        self.csv.write_row(&self.line)?;
        self.tracking.push(record);
        // Periodic summary, so a run killed later still leaves a recent one. Building it
        // takes about 0.2 ms of this thread: at 1 kHz not every 50 periods.
        if self.answered.is_multiple_of(shared::records::CHECKPOINT_PERIODS) && self.last_checkpoint.is_none_or(|at| at.elapsed() >= CHECKPOINT_MIN_INTERVAL) {
            self.last_checkpoint = Some(Instant::now());
            self.write(None)?;
        }
        Ok(())
    }

    fn event(&mut self, kind: &'static str, cause: &'static str, seq: u64, now: u64) {
        if self.faults.events.len() < MAX_EVENTS {
            let since_last_state_ms = if self.last_state_ns > 0 { now.saturating_sub(self.last_state_ns) as f64 / 1e6 } else { 0.0 };
            self.faults.events.push(ControllerEvent { kind, cause, seq, mono_ns: now, since_last_state_ms });
        } else {
            self.faults.events_dropped += 1;
        }
    }

    /// Counts one loss per absence: a stalled plant that stays away across several timeouts
    /// is one event, timed from its last state.
    fn plant_lost(&mut self) {
        if self.lost {
            return;
        }
        self.lost = true;
        self.faults.plant_lost += 1;
        self.event("plant_lost", "", self.last_seq.unwrap_or(0), mono_now_ns());
        if self.last_state_ns > 0 {
            let ms = mono_now_ns().saturating_sub(self.last_state_ns) as f64 / 1e6;
            self.faults.max_detect_ms = self.faults.max_detect_ms.max(ms);
        }
    }

    fn summary(&self, end: Option<RunEnd>) -> RunSummary {
        let opts = self.opts;
        let tracking = self.law.as_ref().map(|l| {
            self.tracking.summary(
                RunLabels {
                    law: opts.law.law.name(),
                    formulation: opts.law.formulation.name(),
                    vertices: opts.law.vertices.name(),
                    solver: opts.law.solver.name(),
                    reference: self.config.reference.kind.name(),
                    mass_scale: f64::NAN,
                    inertia_scale: f64::NAN,
                    infeasibility_reason: l.structural_infeasibility(),
                },
                None,
            )
        });
        let tracking = tracking.map(|t| controller::records::TrackingSummary { assurance: Some(self.assurance.summary()), ..t });
        RunSummary {
            end,
            mode: self.mode,
            law: self.law.as_ref().map_or("none".into(), |l| l.name().to_string()),
            gain_update: opts.law.gain_update.name(),
            prefix: opts.prefix.clone(),
            solve_budget_ms: self.budget.map(|b| b.as_secs_f64() * 1e3),
            plant_period_ms: self.schedule.as_ref().map(|s| s.period_ns() / 1e6),
            answered: self.answered,
            tracking,
            deadline_misses: self.monitor.misses,
            longest_miss_streak: self.monitor.longest_miss_streak,
            worst_solve_us: self.monitor.worst_solve_us,
            worst_solve_step: self.monitor.worst_solve_step,
            solved_over_budget: self.monitor.solved_over_budget,
            clamped_steps: self.clamped,
            torques_above_umax: self.above_umax,
            open_loop_answers: self.open_loop_answers,
            safe_state_commands: self.safe_commands,
            plant_runs_seen: self.plant_runs_seen,
            duplicate_samples: self.duplicates,
            faults: self.faults.clone(),
            initial_gain: self.seeded,
            solve_us: self.solve_rec.stats(),
            step_us: self.step_rec.stats(),
            rt: self.rt.clone(),
        }
    }

    /// A checkpoint (`outcome` None) goes to the writer thread; the final summary is written here,
    /// after the writer has finished (so no late checkpoint replaces it).
    fn write(&mut self, end: Option<RunEnd>) -> Result<(), RunError> {
        let summary = self.summary(end);
        let text = shared::records::json_text(&summary).map_err(|e| RunError::Io(e.to_string()))?;
        let path = self.out.join("summary.json");
        let io = |p: &std::path::Path, e: std::io::Error| RunError::Io(format!("{}: {e}", p.display()));
        if end.is_none() {
            return self.checkpoints.offer(path, text).map_err(|e| RunError::Io(format!("summary.json checkpoint: {e}")));
        }
        let flushed = self.checkpoints.finish();
        write_atomic(&path, &text).map_err(|e| io(&path, e))?;
        flushed.map_err(|e| RunError::Io(format!("summary.json checkpoint: {e}")))?;
        // One row per answered step; with the async law solve_us holds the k-th completed
        // solve (fewer than the steps; empty beyond them) instead of cutting step_us short.
        let mut series = String::from("step,solve_us,step_us,state_recv_mono_ns\n");
        let (solves, steps) = (self.solve_rec.series_ns(), self.step_rec.series_ns());
        let cell = |v: Option<&u64>| v.map_or(String::new(), |ns| format!("{:.3}", *ns as f64 / 1e3));
        for k in 0..solves.len().max(steps.len()) {
            let stamp = self.step_stamps_ns.get(k).map_or(String::new(), u64::to_string);
            series.push_str(&format!("{k},{},{},{stamp}\n", cell(solves.get(k)), cell(steps.get(k))));
        }
        for (name, text) in [
            ("solve_us.hist.txt", self.solve_rec.histogram_text("solve_us")),
            ("step_us.hist.txt", self.step_rec.histogram_text("step_us")),
            ("solve_us.hgrm", self.solve_rec.hgrm_text()),
            ("step_us.hgrm", self.step_rec.hgrm_text()),
            ("series.csv", series),
        ] {
            let p = self.out.join(name);
            write_atomic(&p, &text).map_err(|e| io(&p, e))?;
        }
        Ok(())
    }
}

/// Why `controller run` failed; [`RunError::exit_code`] is the one mapping to exit codes.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    /// Creating the endpoint failed (a refused role or prefix is bad input).
    #[error("{}", endpoint_message(.0))]
    Endpoint(IpcError),
    /// `--out` (or `--out-root`) could not be claimed as the run's folder: bad input.
    #[error(transparent)]
    OutDir(OutputError),
    /// A file in the claimed folder could not be created.
    #[error(transparent)]
    Output(#[from] OutputError),
    /// A row of trajectory.csv could not be written (the file keeps its whole rows).
    #[error(transparent)]
    Record(#[from] RowWriteError),
    /// The law's options (e.g. `--table`) are unusable.
    #[error(transparent)]
    Law(#[from] controller::offline::LawError),
    /// A real-time request was refused with `--strict-rt`.
    #[error(transparent)]
    Rt(runtime::rt::RtError),
    /// The endpoint failed during the run.
    #[error("iceoryx2: {0}")]
    Ipc(IpcError),
    /// Writing the summary or the timing files failed.
    #[error("{0}")]
    Io(String),
}

/// Domain errors name their option (`--iceoryx2-root` or `--prefix`) themselves.
fn endpoint_message(e: &IpcError) -> String {
    match e {
        IpcError::Domain(d) => d.to_string(),
        // bad input (exit 2) names the option; a failure (exit 1) is not the option's fault
        e if e.is_refused_prefix() => format!("--prefix: {e}"),
        other => other.to_string(),
    }
}

impl RunError {
    /// 2 for bad input (a refused prefix or `--out`, unusable options), 1 for failures.
    pub fn exit_code(&self) -> u8 {
        match self {
            RunError::Endpoint(e) if e.is_refused_prefix() || matches!(e, IpcError::Domain(_)) => 2,
            RunError::OutDir(_) => 2,
            RunError::Output(e) if e.is_refusal() => 2,
            RunError::Law(_) => 2,
            // a signal while the endpoint was being set up
            RunError::Endpoint(IpcError::Interrupted) => signals::exit_code(),
            _ => 1,
        }
    }
}

/// The longest single wait while systemd's watchdog is on: its pet interval, so the loop pets
/// while it waits (None: waits are not cut).
fn alive_slice() -> Option<Duration> {
    notify::pet_interval()
}

/// [`ControllerEndpoint::wait_for_plant`] cut into [`alive_slice`]s, petting the watchdog
/// between them.
fn wait_for_plant(endpoint: &mut ControllerEndpoint, timeout: Duration) -> Result<bool, IpcError> {
    let give_up = Instant::now() + timeout;
    loop {
        notify::pet();
        // a signal that came before the wait began does not wake it: look first
        if signals::stop_requested() {
            return Ok(false);
        }
        let left = give_up.saturating_duration_since(Instant::now());
        let slice = alive_slice().map_or(left, |s| left.min(s));
        match endpoint.wait_for_plant(slice)? {
            false if !left.is_zero() && !signals::stop_requested() => continue,
            found => return Ok(found),
        }
    }
}

/// [`ControllerEndpoint::wait_state`] up to `timeout`, cut into [`alive_slice`]s petting the
/// watchdog between them (a `Timeout` means none came within the whole `timeout`). Cut, a
/// wait also ends with `PeerGone` at the first slice end after the background scan found the
/// plant dead, instead of at `timeout`.
fn wait_state(endpoint: &mut ControllerEndpoint, timeout: Duration) -> Result<WaitResult<StateSample>, IpcError> {
    let give_up = Instant::now() + timeout;
    loop {
        let left = give_up.saturating_duration_since(Instant::now());
        let slice = alive_slice().map_or(left, |s| left.min(s));
        match endpoint.wait_state(slice)? {
            WaitResult::Timeout if left > slice => notify::pet(),
            other => return Ok(other),
        }
    }
}

/// Runs the controller process until the plant's FINAL sample, a signal, or loss of the plant.
pub fn run(config: &Config, opts: &RunOptions) -> Result<RunEnd, RunError> {
    signals::install();
    let rt = opts.rt.apply("controller").map_err(RunError::Rt)?;
    let ipc = IpcConfig::new(&opts.prefix)
        .and_then(|c| c.with_root(opts.iceoryx2_root.as_deref()))
        .map_err(RunError::Endpoint)?
        .with_wait(opts.wait);
    let (law, seeded) = build_law(config, &opts.law, opts.seed).map_err(RunError::Law)?;
    // dropped after the endpoint: every way out removes the prefix's iceoryx2 leftovers when
    // no process of it is left
    let _leftovers = runtime::ipc::LeftoversAtExit(&ipc);
    // The role first, then the output directory, then its files: a refused second controller
    // (same prefix, or same --out) leaves every byte of the live run as it was.
    let mut endpoint = ControllerEndpoint::new(&ipc).map_err(RunError::Endpoint)?;
    // every wait below leads out of the loop on Interrupted, so a SIGTERM that lands just
    // before a wait for a state ends it too (not up to --state-timeout later)
    endpoint.end_waits_on_stop(true);
    let out = opts.runs.claim(&opts.out, Role::Controller).map_err(RunError::OutDir)?;
    eprintln!("controller: writing to {}", out.path().display());
    let mut session = Session::new(config, opts, rt, out, law, seeded)?;
    // endpoint up, outputs claimed: systemd may start what is ordered after this unit
    notify::ready();
    notify::status("waiting for a plant");
    eprintln!("controller: prefix {:?}, waiting up to {:?} for a plant", opts.prefix, opts.plant_timeout);
    let result = (|| -> Result<RunEnd, RunError> {
        loop {
            match wait_for_plant(&mut endpoint, opts.plant_timeout) {
                Ok(true) => notify::status("running"),
                Ok(false) if signals::stop_requested() => return Ok(RunEnd::Interrupted),
                Ok(false) => return Ok(if session.plant_runs_seen == 0 { RunEnd::NoPlant } else { RunEnd::PlantLost }),
                Err(_) if signals::stop_requested() => return Ok(RunEnd::Interrupted),
                Err(e) => return Err(RunError::Ipc(e)),
            }
            loop {
                notify::pet();
                if signals::stop_requested() {
                    return Ok(RunEnd::Interrupted);
                }
                let sample = match wait_state(&mut endpoint, opts.state_timeout) {
                    Ok(WaitResult::Received(s)) => s,
                    Ok(WaitResult::Interrupted) | Err(runtime::ipc::IpcError::Interrupted) => continue,
                    Ok(WaitResult::Timeout) | Ok(WaitResult::PeerGone) => {
                        session.plant_lost();
                        notify::status("plant lost");
                        if opts.exit_on_plant_lost {
                            eprintln!("controller: plant lost (no state for {:?}); exiting (--on-plant-lost exit)", opts.state_timeout);
                            return Ok(RunEnd::PlantLost);
                        }
                        eprintln!("controller: plant lost (no state for {:?}); waiting for it to reappear", opts.state_timeout);
                        break;
                    }
                    Err(e) => return Err(RunError::Ipc(e)),
                };
                match session.handle(&mut endpoint, sample, mono_now_ns())? {
                    Handled::Final { aborted: false } => return Ok(RunEnd::Completed),
                    // stopped itself too (rehearse forwards one stop to both): the operator's
                    // stop ended the run, the plant's ABORTED is its echo
                    Handled::Final { aborted: true } if signals::stop_requested() => return Ok(RunEnd::Interrupted),
                    Handled::Final { aborted: true } => return Ok(RunEnd::PlantAborted),
                    Handled::OutsideDesign => return Ok(RunEnd::OutsideDesign),
                    Handled::Continue => {}
                }
            }
        }
    })();
    notify::stopping();
    let end = match &result {
        Ok(end) => *end,
        Err(_) => RunEnd::Failed,
    };
    // Outputs are written whatever happened, so an error still leaves a valid summary.
    let written = session.write(Some(end));
    let s = session.summary(Some(end));
    eprintln!(
        "controller: {:?} after {} steps; misses: budget {} failure {} infeasible {} verification {} no-gain {}; rejected {}; solve p50 {:.0} us p99 {:.0} us max {:.0} us",
        end,
        s.answered,
        s.deadline_misses.budget_exceeded,
        s.deadline_misses.solver_failure,
        s.deadline_misses.infeasible,
        s.deadline_misses.verification_failed,
        s.deadline_misses.no_gain,
        s.faults.rejected_samples.total(),
        s.solve_us.p50,
        s.solve_us.p99,
        s.solve_us.max
    );
    drop(endpoint);
    match (result, written) {
        // the first failure is the one reported; a summary that could not be written either
        // is said as well
        (Err(e), Err(w)) => {
            eprintln!("controller: also: {w}");
            Err(e)
        }
        (Err(e), Ok(())) => Err(e),
        (Ok(_), Err(w)) => Err(w),
        (Ok(end), Ok(())) => Ok(end),
    }
}
