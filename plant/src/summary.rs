//! `summary.json` and the histogram files of a plant run.

use std::path::Path;

use runtime::files::{replace_file, ReplaceError};
use serde::Serialize;
use shared::config::Config;
use shared::timing::LatencyStats;

use crate::log::Checkpoint;
use crate::model::Plant;
use crate::counts::{Counters, PlantFaults};
use crate::run::{HotPath, Outcome};

/// Fixed facts of the run.
#[derive(Debug, Clone, Serialize)]
pub struct Labels {
    pub mode: &'static str,
    pub time_scale: f64,
    pub hold: &'static str,
    pub wait: String,
    pub prefix: String,
    /// Hex, so JSON readers with 53-bit numbers keep it exact.
    pub plant_run_id: String,
    pub mass_scale: f64,
    pub inertia_scale: f64,
    pub period_s: f64,
    pub u_max: f64,
    /// `safety.watchdog_periods`, `safety.safe_state`, and the lockstep watchdog (s).
    pub watchdog_periods: u32,
    pub safe_state: &'static str,
    pub lockstep_watchdog_s: f64,
    /// First sample served (0 unless resumed).
    pub first_seq: u64,
    /// The killed plant's `plant.csv` this run resumed from (`--resume-from`).
    pub resumed_from: Option<String>,
    /// Faults this plant was asked to inject (`--fault`), e.g. `nan at 10 every 7`.
    pub fault_injection: Option<String>,
}

/// `summary.json` of the plant.
#[derive(Debug, Clone, Serialize)]
pub struct PlantSummary {
    #[serde(flatten)]
    pub labels: Labels,
    /// Periods configured (samples 0..steps; the final sample is `steps`).
    pub steps: u64,
    /// `completed`, `interrupted`, `controller_lost` (no live controller for longer than the
    /// controller timeout), `controller_absent` (never appeared), `failed` (I/O or IPC
    /// error), or `running` (a checkpoint written during the run). The key is `outcome`: `end`
    /// is a jq keyword.
    #[serde(rename = "outcome")]
    pub end: String,
    /// Details of a failed or lost run.
    #[serde(rename = "outcome_detail")]
    pub end_detail: Option<String>,
    pub exit_code: i32,
    #[serde(flatten)]
    pub counters: Counters,
    pub faults: PlantFaults,
    pub round_trip_us: LatencyStats,
    /// Realtime only (null in lockstep).
    pub wakeup_jitter_us: Option<LatencyStats>,
    /// Realtime only: wake-up to wake-up.
    pub period_us: Option<LatencyStats>,
    /// Realtime: wall-clock period and the deadline margin inside it.
    pub wall_period_us: Option<f64>,
    pub deadline_margin_us: Option<f64>,
    pub hot_path: HotPath,
    /// Plant time and state after the last integrated period (the final sample's).
    pub final_time_s: f64,
    pub final_state: [f64; 5],
    /// ||(x - x_d, y - y_d)|| at `final_time_s`.
    pub final_position_error_m: f64,
    /// Real-time setup as applied (or refused).
    pub rt: serde_json::Value,
}

impl PlantSummary {
    /// A summary for a run that never got to its loop (no controller, set-up failure).
    pub fn without_loop(labels: Labels, steps: u64, plant: &Plant, config: &Config, end: &str, detail: Option<String>, exit_code: i32) -> PlantSummary {
        let (t, z, err) = final_of(plant, config, labels.first_seq);
        PlantSummary {
            labels,
            steps,
            end: end.into(),
            end_detail: detail,
            exit_code,
            counters: Counters::default(),
            faults: PlantFaults::default(),
            round_trip_us: LatencyStats::default(),
            wakeup_jitter_us: None,
            period_us: None,
            wall_period_us: None,
            deadline_margin_us: None,
            hot_path: HotPath::default(),
            final_time_s: t,
            final_state: z,
            final_position_error_m: err,
            rt: serde_json::Value::Null,
        }
    }

    pub fn from_outcome(labels: Labels, steps: u64, plant: &Plant, config: &Config, o: &Outcome, exit_code: i32) -> PlantSummary {
        let realtime = labels.mode == "realtime";
        let (t, z, err) = final_of(plant, config, labels.first_seq + o.counters.periods_integrated);
        let end_detail = match o.end {
            crate::run::End::ControllerLost { seq } => {
                Some(format!("no live controller for longer than the controller timeout (while serving sample {seq})"))
            }
            _ => None,
        };
        PlantSummary {
            wall_period_us: realtime.then(|| labels.period_s / labels.time_scale * 1e6),
            labels,
            steps,
            end: o.end.name().into(),
            end_detail,
            exit_code,
            counters: o.counters,
            faults: o.faults.clone(),
            round_trip_us: o.round_trip.stats(),
            wakeup_jitter_us: realtime.then(|| o.wakeup_jitter.stats()),
            period_us: realtime.then(|| o.period.stats()),
            deadline_margin_us: o.margin_ns.map(|m| m as f64 / 1e3),
            hot_path: o.hot_path,
            final_time_s: t,
            final_state: z,
            final_position_error_m: err,
            rt: serde_json::Value::Null,
        }
    }
}

impl PlantSummary {
    /// A summary written during the run (`outcome: "running"`), from a loop checkpoint: the
    /// counters so far; latency statistics are left empty (they are written at the end).
    pub fn checkpoint(labels: Labels, steps: u64, config: &Config, c: &Checkpoint<'_>) -> PlantSummary {
        let t = c.next_seq as f64 * labels.period_s;
        let err = position_error(config, t, &c.z);
        PlantSummary {
            labels,
            steps,
            end: "running".into(),
            end_detail: None,
            exit_code: -1,
            counters: *c.counters,
            faults: c.faults.clone(),
            round_trip_us: LatencyStats::default(),
            wakeup_jitter_us: None,
            period_us: None,
            wall_period_us: None,
            deadline_margin_us: None,
            hot_path: HotPath::default(),
            final_time_s: t,
            final_state: c.z,
            final_position_error_m: err,
            rt: serde_json::Value::Null,
        }
    }
}

fn position_error(config: &Config, t: f64, z: &[f64; 5]) -> f64 {
    let zd = config.reference.reference().at(t).z;
    ((z[0] - zd[0]).powi(2) + (z[1] - zd[1]).powi(2)).sqrt()
}

/// Plant time, state and position error after `periods` periods from `first_seq`.
fn final_of(plant: &Plant, config: &Config, seq: u64) -> (f64, [f64; 5], f64) {
    let t = plant.time_of(seq);
    let z = plant.state();
    let z = [z[0], z[1], z[2], z[3], z[4]];
    (t, z, position_error(config, t, &z))
}

/// Why summary.json or a histogram file could not be written.
#[derive(Debug, thiserror::Error)]
pub enum SummaryError {
    #[error(transparent)]
    Write(#[from] ReplaceError),
    #[error("summary.json: {0}")]
    Encode(#[from] serde_json::Error),
}

/// The text of `summary.json`.
pub fn summary_json(s: &PlantSummary) -> Result<String, serde_json::Error> {
    shared::records::json_text(s)
}

/// Writes `DIR/summary.json` atomically.
pub fn write_summary(dir: &Path, s: &PlantSummary) -> Result<(), SummaryError> {
    Ok(replace_file(&dir.join("summary.json"), &summary_json(s)?)?)
}

/// Writes `round_trip_us.hist.txt` and `round_trip_us.hgrm` and, in realtime, the same two of
/// `wakeup_jitter_us` and `period_us` (see `shared::timing` for the two formats).
pub fn write_histograms(dir: &Path, o: &Outcome, realtime: bool) -> Result<(), ReplaceError> {
    let mut figures = vec![("round_trip_us", &o.round_trip)];
    if realtime {
        figures.extend([("wakeup_jitter_us", &o.wakeup_jitter), ("period_us", &o.period)]);
    }
    for (name, rec) in figures {
        replace_file(&dir.join(format!("{name}.hist.txt")), &rec.histogram_text(name))?;
        replace_file(&dir.join(format!("{name}.hgrm")), &rec.hgrm_text())?;
    }
    Ok(())
}
