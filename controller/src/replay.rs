//! `controller replay FILE.mcap`: the recorded states through this build's law, in one process,
//! each computed torque compared with the recorded one (regression replay).
//!
//! The law is built as `controller run` builds it (same options, same start-up solve), and
//! rebuilt when the recorded torques show a new controller run, so a recording of a lockstep
//! session replays bit for bit with the same build and configuration. A state is fed to the
//! law when the recording holds the controller's closed-loop answer to it; the plant's final
//! sample (answered with a zero torque, not a control step), open-loop answers (the controller
//! rejected the state: no law step) and states without a recorded answer are counted, not fed.
//! A realtime recording replays without its wall-clock budget (unless `--solve-budget-ms`)
//! and, with `--gain-update async`, without its timing: differences are then expected.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::Duration;

use recorder::{ReadError, Recording};
use serde::Serialize;
use shared::config::Config;
use shared::contract::{state_flags, torque_flags, verdict, TorqueSample};
use shared::model::State;

use crate::law::ControlLaw;
use crate::offline::LawChoice;

/// What `controller replay` needs besides the configuration.
pub struct ReplayOptions {
    pub file: PathBuf,
    pub law: LawChoice,
    pub seed: bool,
    pub solve_budget: Option<Duration>,
    /// Largest |du| (per component, N m) that counts as equal; 0: bit for bit.
    pub tolerance: f64,
}

/// The first torque that differs.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Difference {
    pub plant_run_id: String,
    pub seq: u64,
    pub recorded_u: [f64; 2],
    pub replayed_u: [f64; 2],
}

/// The replay's figures (`--out` writes them as JSON).
#[derive(Debug, Clone, Default, Serialize, PartialEq)]
pub struct ReplayReport {
    pub file: String,
    pub law: String,
    pub tolerance: f64,
    pub states: usize,
    pub torques: usize,
    /// States fed to the law and compared.
    pub compared: usize,
    pub equal: usize,
    pub differing: usize,
    /// Largest |u_replayed - u_recorded| over both components and all compared steps, N m
    /// (and the seq where it is; null when it is 0).
    pub max_abs_du: f64,
    pub max_abs_du_seq: Option<u64>,
    pub first_difference: Option<Difference>,
    /// Compared steps whose recomputed verdict differs from the recorded one.
    pub verdict_mismatches: usize,
    pub final_states: usize,
    pub open_loop_answers: usize,
    /// Safe-state commands answering states that were not rejected (`--on-outside-design
    /// safe-state` after `outside_design`): not the law's command, not fed.
    pub safe_state_answers: usize,
    pub unanswered_states: usize,
    pub controller_runs: usize,
    /// `lockstep` or `realtime` (from the states' flags).
    pub mode: &'static str,
    /// Why the file ended before its footer, if it did (recorder killed, disk full).
    pub truncated: Option<String>,
}

/// Why a replay could not run; [`ReplayError::exit_code`] maps them to exit codes.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    #[error(transparent)]
    Read(#[from] ReadError),
    /// The recorded configuration differs from the one given (names the first key).
    #[error("{file}: the recorded configuration differs from this one at {key}: recorded {recorded}, given {given} (pass the recording's --config)")]
    Config { file: PathBuf, key: String, recorded: String, given: String },
    #[error("{0}: the recorded configuration does not parse: {1}")]
    BadConfig(PathBuf, String),
    /// The second field: why reading stopped early, if it did (else empty).
    #[error("{0}: no closed-loop torque to compare (an empty recording, or one without the controller's answers){note}", note = recorder::file::damaged_note(.1))]
    Nothing(PathBuf, String),
    #[error(transparent)]
    Law(#[from] crate::offline::LawError),
    /// SIGINT/SIGTERM/SIGHUP ([`runtime::signals`], installed by the caller): no report.
    #[error("stopped by a signal; no report written")]
    Stopped(#[from] runtime::signals::Stopped),
}

impl ReplayError {
    /// All are bad input (2) but a law that cannot be built (1) and a stop (128 + n).
    pub fn exit_code(&self) -> u8 {
        match self {
            ReplayError::Stopped(_) => runtime::signals::exit_code(),
            ReplayError::Read(ReadError::Io(..)) | ReplayError::Law(_) => 1,
            _ => 2,
        }
    }
}

/// The first key (dotted path) where two TOML values differ, with both sides.
fn first_difference(path: &str, a: &toml::Value, b: &toml::Value) -> Option<(String, String, String)> {
    match (a, b) {
        (toml::Value::Table(x), toml::Value::Table(y)) => {
            let mut keys: Vec<&String> = x.keys().chain(y.keys()).collect();
            keys.sort();
            keys.dedup();
            keys.into_iter().find_map(|k| {
                let p = if path.is_empty() { k.clone() } else { format!("{path}.{k}") };
                match (x.get(k), y.get(k)) {
                    (Some(u), Some(v)) => first_difference(&p, u, v),
                    (u, v) => Some((p, u.map_or("(absent)".into(), |u| u.to_string()), v.map_or("(absent)".into(), |v| v.to_string()))),
                }
            })
        }
        _ if a == b => None,
        _ => Some((path.to_string(), a.to_string(), b.to_string())),
    }
}

/// Refuses a configuration that differs from the recorded one (when the recording has one).
fn check_config(file: &Path, rec: &Recording, config: &Config) -> Result<(), ReplayError> {
    let Some(text) = rec.metadata.get("config_toml") else {
        eprintln!("controller replay: {}: no recorded configuration (recorder started without --config); not checked", file.display());
        return Ok(());
    };
    let recorded = Config::from_toml(text).map_err(|e| ReplayError::BadConfig(file.into(), e.to_string()))?;
    let as_value = |c: &Config| toml::Value::try_from(c).expect("a configuration is a TOML table");
    match first_difference("", &as_value(&recorded), &as_value(config)) {
        Some((key, recorded, given)) => Err(ReplayError::Config { file: file.into(), key, recorded, given }),
        None => Ok(()),
    }
}

/// Largest componentwise |a - b|; infinite when exactly one side is not finite or they differ
/// in NaN-ness.
fn abs_du(a: [f64; 2], b: [f64; 2]) -> f64 {
    a.iter().zip(b).map(|(x, y)| if x.to_bits() == y.to_bits() { 0.0 } else if x.is_finite() && y.is_finite() { (x - y).abs() } else { f64::INFINITY }).fold(0.0, f64::max)
}

/// Reads the recording `file` and refuses it if its recorded configuration differs from
/// `config`: done before the law is prepared (the table law's build takes seconds), so a bad
/// file is refused at once.
pub fn read_recording(file: &Path, config: &Config) -> Result<Recording, ReplayError> {
    let rec = Recording::read(file)?;
    if rec.trailing_bytes > 0 {
        eprintln!("controller replay: {}: {} bytes after the recording's end are not part of it; ignored", file.display(), rec.trailing_bytes);
    }
    check_config(file, &rec, config)?;
    Ok(rec)
}

/// Runs the replay of `rec` ([`read_recording`] of `opts.file`). Equality per step: at
/// tolerance 0 the same bits, else |du| <= tolerance.
pub fn replay(config: &Config, rec: &Recording, opts: &ReplayOptions) -> Result<ReplayReport, ReplayError> {
    let mut answers: HashMap<(u64, u64), TorqueSample> = HashMap::with_capacity(rec.torques.len());
    for t in &rec.torques {
        answers.entry((t.sample.plant_run_id, t.sample.answers_seq)).or_insert(t.sample);
    }
    let mut report = ReplayReport {
        file: opts.file.display().to_string(),
        law: opts.law.label(),
        tolerance: opts.tolerance,
        states: rec.states.len(),
        torques: rec.torques.len(),
        mode: if rec.states.first().is_some_and(|s| s.sample.has(state_flags::LOCKSTEP)) { "lockstep" } else { "realtime" },
        truncated: rec.truncated.clone(),
        ..ReplayReport::default()
    };
    let mut law: Option<Box<dyn ControlLaw>> = None;
    let mut controller_run = None;
    for s in rec.states.iter().map(|s| &s.sample) {
        // a clarabel replay of a long recording runs for minutes: a stop ends it at a state
        runtime::signals::unless_stopped()?;
        if s.has(state_flags::FINAL) {
            report.final_states += 1;
            continue;
        }
        let Some(t) = answers.get(&(s.plant_run_id, s.seq)) else {
            report.unanswered_states += 1;
            continue;
        };
        if !verdict::is_closed_loop(t.verdict) {
            report.open_loop_answers += 1;
            continue;
        }
        if controller_run != Some(t.controller_run_id) {
            // a new controller process: a fresh law, as it had
            let (mut fresh, _) = crate::offline::build_law(config, &opts.law, opts.seed).map_err(ReplayError::Law)?;
            fresh.set_budget(opts.solve_budget);
            law = Some(fresh);
            controller_run = Some(t.controller_run_id);
            report.controller_runs += 1;
        }
        if t.flags & torque_flags::SAFE_COMMAND != 0 {
            // the controller is latched in its safe state from here to the end of its run and
            // runs its law no more
            report.safe_state_answers += 1;
            continue;
        }
        let law = law.as_mut().expect("built above");
        let z = State::from_column_slice(&s.z);
        if !s.previous_answer_applied() {
            law.command_not_applied();
        }
        let out = law.update(s.plant_time_s, &z);
        // as the controller did once it had answered (a torque fault injected after that is
        // not what the controller meant, and its law's command is what it predicted with)
        law.after_answer(s.plant_time_s, &z, &out.u);
        let replayed = [out.u[0], out.u[1]];
        report.compared += 1;
        if crate::deadline::verdict_of(&out) != t.verdict {
            report.verdict_mismatches += 1;
        }
        let du = abs_du(replayed, t.u);
        if du > report.max_abs_du {
            report.max_abs_du = du;
            report.max_abs_du_seq = Some(s.seq);
        }
        let same_bits = replayed.iter().zip(t.u).all(|(a, b)| a.to_bits() == b.to_bits());
        let equal = if opts.tolerance == 0.0 { same_bits } else { du <= opts.tolerance };
        if equal {
            report.equal += 1;
        } else {
            report.differing += 1;
            if report.first_difference.is_none() {
                report.first_difference = Some(Difference { plant_run_id: shared::records::RunIdHex(s.plant_run_id).to_string(), seq: s.seq, recorded_u: t.u, replayed_u: replayed });
            }
        }
    }
    if report.compared == 0 {
        return Err(ReplayError::Nothing(opts.file.clone(), report.truncated.clone().unwrap_or_default()));
    }
    Ok(report)
}

/// The report as a few lines for the terminal.
pub fn report_text(r: &ReplayReport) -> String {
    let mut s = format!(
        "replay {} ({}, {}): {} states, {} torques; compared {}: {} equal, {} differing (tolerance {}); largest |du| {:e} N m{}\n",
        r.file,
        r.mode,
        r.law,
        r.states,
        r.torques,
        r.compared,
        r.equal,
        r.differing,
        r.tolerance,
        r.max_abs_du,
        r.max_abs_du_seq.map_or(String::new(), |q| format!(" at seq {q}"))
    );
    s += &format!(
        "  not fed: {} final, {} open-loop answers, {} safe-state answers, {} without a recorded answer; {} controller run(s); {} verdict mismatches\n",
        r.final_states, r.open_loop_answers, r.safe_state_answers, r.unanswered_states, r.controller_runs, r.verdict_mismatches
    );
    if let Some(d) = &r.first_difference {
        s += &format!("  first difference: plant run {} seq {}: recorded u {:?}, replayed {:?}\n", d.plant_run_id, d.seq, d.recorded_u, d.replayed_u);
    }
    if let Some(t) = &r.truncated {
        s += &format!("  note: the file ends early ({t}); replayed up to its last complete chunk\n");
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_differing_key_is_named_by_its_path() {
        let a: toml::Value = toml::from_str("[simulation]\nperiod_s = 0.1\nduration_s = 20.0\n").unwrap();
        let b: toml::Value = toml::from_str("[simulation]\nperiod_s = 0.1\nduration_s = 10.0\n").unwrap();
        let (key, x, y) = first_difference("", &a, &b).unwrap();
        assert_eq!((key.as_str(), x.as_str(), y.as_str()), ("simulation.duration_s", "20.0", "10.0"));
        assert_eq!(first_difference("", &a, &a), None);
    }

    #[test]
    fn du_is_zero_only_for_the_same_bits() {
        assert_eq!(abs_du([1.0, -0.5], [1.0, -0.5]), 0.0);
        assert_eq!(abs_du([1.0, 0.0], [1.0 + f64::EPSILON, 0.0]), f64::EPSILON);
        assert_eq!(abs_du([f64::NAN, 0.0], [1.0, 0.0]), f64::INFINITY);
        // -0.0 and 0.0 differ in their bits but by nothing (replay's bit check tells them apart)
        assert_eq!(abs_du([0.0, 0.0], [-0.0, 0.0]), 0.0);
    }
}
