//! `controller run`: the controller process of the two-process loop.
//!
//! Thin loop around the control law: wait for a state sample (event-driven), check it,
//! `update`, publish the torque, record. The solve has an explicit budget (the solver's time
//! limit, default `controller.solve_budget_fraction` x T; none in lockstep unless given): a
//! step that misses it, fails, or is infeasible still answers on time with the last accepted
//! gain, and the monitor counts it by cause.

use std::fs;
use std::io::{BufWriter, Write};
use std::path::PathBuf;
use std::time::Duration;

use serde::Serialize;
use shared::background::{write_atomic, FileWriter};
use shared::config::Config;
use shared::checks::{check_state, Rejection, RejectionCounts};
use shared::contract::{mono_now_ns, new_run_id, state_flags, torque_flags, verdict, StateSample, TorqueSample};
use shared::faults::{FaultArgs, FaultKind};
use shared::ipc::{ControllerEndpoint, IpcConfig, WaitMode, WaitResult};
use shared::model::State;
use shared::rt::{RtArgs, RtReport};
use shared::signals;
use shared::timing::{LatencyRecorder, LatencyStats};

use crate::law::{ControlLaw, ControlOutput, GainSource};
use crate::offline::LawChoice;
use crate::records::{write_row, RunLabels, StepRecord, TrackingAccumulator, TrackingSummary, CSV_HEADER};
use crate::solver::SolveStatus;

pub struct RunOptions {
    pub prefix: String,
    pub wait: WaitMode,
    /// How long to wait for a plant to appear (at start and after losing it).
    pub plant_timeout: Duration,
    /// No state for this long while a plant is connected: the plant is reported lost.
    pub state_timeout: Duration,
    pub out: PathBuf,
    /// Explicit solve budget; None: fraction of T in realtime, unlimited in lockstep.
    pub solve_budget: Option<Duration>,
    pub law: LawChoice,
    pub rt: RtArgs,
    /// Solve once at start for the configured z(0), without a budget, so every later fallback
    /// has a gain (see `ControlLaw::seed`).
    pub seed: bool,
    /// Exit (code 4) as soon as the plant is lost instead of waiting for it to reappear.
    pub exit_on_plant_lost: bool,
    pub faults: FaultArgs,
}

/// How the run ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum RunEnd {
    /// The plant's FINAL sample was answered.
    Completed,
    /// SIGINT / SIGTERM.
    Interrupted,
    /// The plant vanished and did not come back within the timeout.
    PlantLost,
    /// No plant appeared at start.
    NoPlant,
}

impl RunEnd {
    /// Process exit code: 0 completed, 130 interrupted, 3 no plant, 4 plant lost.
    pub fn exit_code(&self) -> u8 {
        match self {
            RunEnd::Completed => 0,
            RunEnd::Interrupted => 130,
            RunEnd::NoPlant => 3,
            RunEnd::PlantLost => 4,
        }
    }
}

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
        let missed = out.status != SolveStatus::Solved;
        match out.status {
            SolveStatus::Solved => {}
            SolveStatus::BudgetExceeded => self.misses.budget_exceeded += 1,
            SolveStatus::SolverFailure => self.misses.solver_failure += 1,
            SolveStatus::Infeasible => self.misses.infeasible += 1,
            SolveStatus::VerificationFailed => self.misses.verification_failed += 1,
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
        (GainSource::None, _) => verdict::NO_GAIN,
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

/// Most fault events kept in the summary (the counters count them all).
pub const MAX_EVENTS: usize = 64;

/// One fault-related event on the host's `CLOCK_MONOTONIC` (the launcher times a kill of the
/// plant against these).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ControllerEvent {
    /// `plant_lost`, `plant_back` (states again after a loss), `new_plant_run`, `state_rejected`.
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
    pub end: Option<RunEnd>,
    pub mode: &'static str,
    pub law: String,
    pub gain_update: &'static str,
    pub prefix: String,
    pub solve_budget_ms: Option<f64>,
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
    dir: PathBuf,
    csv: BufWriter<fs::File>,
    /// Periodic summaries, written off this thread (a file replacement can block).
    checkpoints: FileWriter,
    run_id: u64,
    solve_rec: LatencyRecorder,
    step_rec: LatencyRecorder,
    monitor: DeadlineMonitor,
    /// Tracking figures so far, in bounded memory (the rows themselves are in trajectory.csv).
    tracking: TrackingAccumulator,
    law: Option<Box<dyn ControlLaw>>,
    budget: Option<Duration>,
    mode: &'static str,
    plant_run: Option<u64>,
    plant_runs_seen: u64,
    last_seq: Option<u64>,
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
}

/// Outcome of handling one received state sample.
enum Handled {
    Continue,
    Final,
}

impl<'a> Session<'a> {
    fn new(config: &'a Config, opts: &'a RunOptions, rt: RtReport) -> Result<Session<'a>, String> {
        let dir = opts.out.clone();
        fs::create_dir_all(&dir).map_err(|e| format!("--out {}: {e}", dir.display()))?;
        let path = dir.join("trajectory.csv");
        let file = fs::File::create(&path).map_err(|e| format!("{}: {e}", path.display()))?;
        let mut csv = BufWriter::new(file);
        writeln!(csv, "{CSV_HEADER}").and_then(|_| csv.flush()).map_err(|e| format!("{}: {e}", path.display()))?;
        let capacity = config.simulation.steps() + 16;
        let checkpoints = FileWriter::spawn("checkpoints").map_err(|e| format!("controller: starting the checkpoint writer: {e}"))?;
        Ok(Session {
            config,
            opts,
            dir,
            csv,
            checkpoints,
            run_id: new_run_id(),
            solve_rec: LatencyRecorder::new(capacity),
            step_rec: LatencyRecorder::new(capacity),
            monitor: DeadlineMonitor::default(),
            tracking: TrackingAccumulator::new(config.simulation.period_s),
            law: None,
            budget: opts.solve_budget,
            mode: "unknown",
            plant_run: None,
            plant_runs_seen: 0,
            last_seq: None,
            last_state_ns: 0,
            last_u: [0.0, 0.0],
            answered: 0,
            duplicates: 0,
            clamped: 0,
            above_umax: 0,
            faults: ControllerFaults { events: Vec::with_capacity(MAX_EVENTS), ..ControllerFaults::default() },
            rt,
            seeded: None,
            lost: false,
        })
    }

    /// Builds the law before any plant connects, seeding its gain if asked.
    fn build_law(&mut self) -> Result<(), String> {
        let mut law = self.opts.law.make(self.config, None)?;
        if self.opts.seed && self.opts.law.law == crate::offline::LawKind::Online {
            let z0 = self.config.simulation.initial_state();
            let start = std::time::Instant::now();
            let spec = crate::law::model_spec(self.config, self.opts.law.formulation, self.opts.law.vertices);
            let gain = crate::law::initial_gain(self.config, &spec, self.opts.law.solver.make().as_mut(), 0.0, &z0);
            let seeded = gain.is_some();
            if let Some(f) = gain {
                law.set_initial_gain(f);
            }
            self.seeded = Some(seeded);
            if seeded {
                eprintln!("controller: initial gain solved for the configured z(0) in {:.1} ms", start.elapsed().as_secs_f64() * 1e3);
            } else {
                eprintln!("controller: no initial gain for the configured z(0) (problem not solved); steps fall back to u = u_d until one is");
            }
        }
        self.law = Some(law);
        Ok(())
    }

    /// On the first sample: its LOCKSTEP flag decides the default budget.
    fn connect(&mut self, sample: &StateSample) {
        if self.mode != "unknown" {
            return;
        }
        let lockstep = sample.has(state_flags::LOCKSTEP);
        self.mode = if lockstep { "lockstep" } else { "realtime" };
        if self.budget.is_none() && !lockstep {
            self.budget = Some(Duration::from_secs_f64(self.config.controller.solve_budget_fraction * self.config.simulation.period_s));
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
    fn publish(&mut self, endpoint: &mut ControllerEndpoint, mut torque: TorqueSample, step: u64) -> Result<Option<u64>, String> {
        match self.opts.faults.at(step) {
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
        endpoint.publish_torque(&torque).map(Some).map_err(|e| format!("controller: publish torque: {e}"))
    }

    fn handle(&mut self, endpoint: &mut ControllerEndpoint, sample: StateSample, received_ns: u64) -> Result<Handled, String> {
        if self.plant_run != Some(sample.plant_run_id) && sample.check_contract().is_ok() {
            // A new plant run: resynchronise on its sequence numbers.
            if self.plant_run.is_some() {
                eprintln!("controller: new plant run {:#x}; resynchronising", sample.plant_run_id);
                self.faults.reconnects += 1;
            }
            self.event("new_plant_run", "", sample.seq, received_ns);
            self.plant_run = Some(sample.plant_run_id);
            self.plant_runs_seen += 1;
            self.last_seq = None;
        }
        if let Err(why) = check_state(&sample, &self.config.safety, self.last_seq, received_ns) {
            self.faults.rejected_samples.add(why);
            self.event("state_rejected", why.name(), sample.seq, received_ns);
            if why == Rejection::Sequence {
                // Already answered: a repeat needs no second answer.
                self.duplicates += 1;
                return Ok(Handled::Continue);
            }
            // Not for the solver. Answer with the previous command so a lockstep plant is
            // not left waiting; the verdict says why.
            let torque = TorqueSample::answering(&sample, self.run_id, self.last_u, verdict::BAD_STATE | verdict::FALLBACK);
            self.publish(endpoint, torque, sample.seq)?;
            return Ok(Handled::Continue);
        }
        if let Some(last) = self.last_seq {
            self.faults.sequence_gaps += sample.seq - last - 1;
        }
        self.last_seq = Some(sample.seq);
        if self.lost {
            self.event("plant_back", "", sample.seq, received_ns);
        }
        self.last_state_ns = received_ns;
        self.lost = false;
        if sample.has(state_flags::FINAL) {
            // Answered so the plant can finish; not a control step.
            let mut torque = TorqueSample::answering(&sample, self.run_id, [0.0, 0.0], verdict::NO_GAIN);
            torque.flags = torque_flags::FINAL;
            torque.recv_mono_ns = received_ns;
            let _ = endpoint.publish_torque(&torque);
            return Ok(Handled::Final);
        }
        if self.opts.faults.at(sample.seq) == Some(FaultKind::Stall) {
            self.faults.injected += 1;
            std::thread::sleep(self.opts.faults.duration());
        }
        self.connect(&sample);
        let law = self.law.as_mut().expect("built at start");
        let z = State::from_column_slice(&sample.z);
        let output = law.update(sample.plant_time_s, &z);
        let mut torque = TorqueSample::answering(&sample, self.run_id, [output.u[0], output.u[1]], verdict_of(&output));
        torque.gamma = output.gamma.unwrap_or(f64::NAN);
        torque.solve_ns = output.solve_time.as_nanos() as u64;
        torque.recv_mono_ns = received_ns;
        if output.input_clamped {
            torque.flags |= torque_flags::SATURATED;
        }
        torque.step_ns = mono_now_ns().saturating_sub(received_ns);
        let record = StepRecord {
            t: sample.plant_time_s,
            z,
            z_d: law.reference_at(sample.plant_time_s).z,
            output,
            gain_age_steps: law.gain_age_steps(),
        };
        self.last_u = torque.u;
        if let Some(sent_ns) = self.publish(endpoint, torque, sample.seq)? {
            self.step_rec.record_ns(sent_ns.saturating_sub(received_ns));
        }
        // An async step without a completed solve reports zero: no solve to time.
        if !output.solve_time.is_zero() {
            self.solve_rec.record_ns(output.solve_time.as_nanos() as u64);
        }
        self.monitor.observe(sample.seq, &output, self.budget);
        self.answered += 1;
        self.clamped += u64::from(output.input_clamped);
        // Flushed per row: after any fault what was written is complete.
        write_row(&mut self.csv, &record)
            .and_then(|_| self.csv.flush())
            .map_err(|e| format!("controller: trajectory.csv: {e}"))?;
        self.tracking.push(&record);
        if self.answered % 50 == 0 {
            // Periodic summary, so a run killed later still leaves a recent one.
            self.write(None)?;
        }
        Ok(Handled::Continue)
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
        RunSummary {
            end,
            mode: self.mode,
            law: self.law.as_ref().map_or("none".into(), |l| l.name().to_string()),
            gain_update: opts.law.gain_update.name(),
            prefix: opts.prefix.clone(),
            solve_budget_ms: self.budget.map(|b| b.as_secs_f64() * 1e3),
            answered: self.answered,
            tracking,
            deadline_misses: self.monitor.misses,
            longest_miss_streak: self.monitor.longest_miss_streak,
            worst_solve_us: self.monitor.worst_solve_us,
            worst_solve_step: self.monitor.worst_solve_step,
            solved_over_budget: self.monitor.solved_over_budget,
            clamped_steps: self.clamped,
            torques_above_umax: self.above_umax,
            plant_runs_seen: self.plant_runs_seen,
            duplicate_samples: self.duplicates,
            faults: self.faults.clone(),
            initial_gain: self.seeded,
            solve_us: self.solve_rec.stats(),
            step_us: self.step_rec.stats(),
            rt: self.rt.clone(),
        }
    }

    /// A checkpoint (`end` None) goes to the writer thread; the final summary is written here,
    /// after the writer has finished (so no late checkpoint replaces it).
    fn write(&mut self, end: Option<RunEnd>) -> Result<(), String> {
        let summary = self.summary(end);
        let text = serde_json::to_string_pretty(&summary).map_err(|e| e.to_string())? + "\n";
        let path = self.dir.join("summary.json");
        if end.is_none() {
            return self.checkpoints.offer(path, text).map_err(|e| format!("summary.json: {e}"));
        }
        let flushed = self.checkpoints.finish();
        write_atomic(&path, &text).map_err(|e| format!("summary.json: {e}"))?;
        flushed.map_err(|e| format!("summary.json checkpoint: {e}"))?;
        fs::write(self.dir.join("solve_us.hist.txt"), self.solve_rec.histogram_text("solve_us")).map_err(|e| e.to_string())?;
        fs::write(self.dir.join("step_us.hist.txt"), self.step_rec.histogram_text("step_us")).map_err(|e| e.to_string())?;
        let mut series = String::from("step,solve_us,step_us\n");
        for (k, (a, b)) in self.solve_rec.series_ns().iter().zip(self.step_rec.series_ns()).enumerate() {
            series.push_str(&format!("{k},{:.3},{:.3}\n", *a as f64 / 1e3, *b as f64 / 1e3));
        }
        fs::write(self.dir.join("series.csv"), series).map_err(|e| e.to_string())?;
        Ok(())
    }
}

/// Runs the controller process until the plant's FINAL sample, a signal, or loss of the plant.
pub fn run(config: &Config, opts: &RunOptions) -> Result<RunEnd, String> {
    signals::install();
    let rt = opts.rt.apply("controller")?;
    let ipc = IpcConfig::new(&opts.prefix).map_err(|e| e.to_string())?.with_wait(opts.wait);
    let mut session = Session::new(config, opts, rt)?;
    session.build_law()?;
    let mut endpoint = ControllerEndpoint::new(&ipc).map_err(|e| format!("controller: {e}"))?;
    eprintln!("controller: prefix {:?}, waiting up to {:?} for a plant", opts.prefix, opts.plant_timeout);
    let result = (|| -> Result<RunEnd, String> {
        loop {
            match endpoint.wait_for_plant(opts.plant_timeout) {
                Ok(true) => {}
                Ok(false) if signals::stop_requested() => return Ok(RunEnd::Interrupted),
                Ok(false) => return Ok(if session.plant_runs_seen == 0 { RunEnd::NoPlant } else { RunEnd::PlantLost }),
                Err(_) if signals::stop_requested() => return Ok(RunEnd::Interrupted),
                Err(e) => return Err(format!("controller: {e}")),
            }
            loop {
                if signals::stop_requested() {
                    return Ok(RunEnd::Interrupted);
                }
                let sample = match endpoint.wait_state(opts.state_timeout) {
                    Ok(WaitResult::Received(s)) => s,
                    Ok(WaitResult::Interrupted) | Err(shared::ipc::IpcError::Interrupted) => continue,
                    Ok(WaitResult::Timeout) | Ok(WaitResult::PeerGone) => {
                        session.plant_lost();
                        if opts.exit_on_plant_lost {
                            eprintln!("controller: plant lost (no state for {:?}); exiting (--on-plant-lost exit)", opts.state_timeout);
                            return Ok(RunEnd::PlantLost);
                        }
                        eprintln!("controller: plant lost (no state for {:?}); waiting for it to reappear", opts.state_timeout);
                        break;
                    }
                    Err(e) => return Err(format!("controller: {e}")),
                };
                if let Handled::Final = session.handle(&mut endpoint, sample, mono_now_ns())? {
                    return Ok(RunEnd::Completed);
                }
            }
        }
    })();
    let end = result.as_ref().copied().unwrap_or(RunEnd::Completed);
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
    let _ = ipc.remove_leftovers();
    written?;
    result
}
