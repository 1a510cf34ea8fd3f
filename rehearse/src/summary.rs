//! rehearse's `summary.json`: the processes' own summaries merged into one record (counters
//! summed over a role's processes, extremes the largest, the plant's final figures, the
//! faults, the exit codes). A function of what the run left; `timing` and the criteria are
//! added by the caller.

use serde_json::{json, Map, Value};

use crate::cli::{Cli, GainUpdate};
use crate::exit_code_of;
use crate::merge::{self, get};
use crate::supervise::Proc;

/// What the run left, for [`merged`].
pub(crate) struct Runs<'a> {
    pub cli: &'a Cli,
    pub realtime: bool,
    pub gain_update: GainUpdate,
    pub prefix: &'a str,
    pub procs: &'a [Proc],
    /// The plant's and the controller's processes in start order, and their summaries (null
    /// when one left none).
    pub plants: &'a [&'a Proc],
    pub ctls: &'a [&'a Proc],
    pub plant_sums: &'a [Value],
    pub ctl_sums: &'a [Value],
    /// The merged trajectory.csv (for the tracking keys over a restarted controller's rows).
    pub traj_text: Option<&'a str>,
    pub two_host: Option<&'a Value>,
    pub injection: &'a merge::Injection<'a>,
    pub recording: Option<&'a Value>,
    pub wall_s: f64,
    /// Two hosts: the bridges' exit codes are listed too.
    pub bridges: bool,
}

/// The summary (without `timing`, `criteria`, `provenance`, `schema_version`) and the merged
/// `faults` object.
pub(crate) fn merged(r: &Runs<'_>) -> (Map<String, Value>, Value) {
    let (cli, realtime, gain_update, prefix, procs, plants, ctls, plant_sums, ctl_sums, wall_s) =
        (r.cli, r.realtime, r.gain_update, r.prefix, r.procs, r.plants, r.ctls, r.plant_sums, r.ctl_sums, r.wall_s);
    let last = |sums: &[Value]| sums.last().cloned().unwrap_or(Value::Null);
    let (ctl_sum, plant_sum) = (last(ctl_sums), last(plant_sums));
    let last_status = |ps: &[&Proc]| ps.last().and_then(|p| p.status);
    let (plant_status, ctl_status) = (last_status(plants), last_status(ctls));
    let mut summary = Map::new();
    let first_tracking = ctl_sums.iter().find_map(|c| c.get("tracking").and_then(Value::as_object).cloned());
    if let Some(t) = &first_tracking {
        let t = match (r.traj_text, ctls.len() > 1) {
            // a restarted controller: the tracking keys over both processes' rows
            (Some(text), true) => merge::tracking_from_csv(text, t),
            _ => t.clone(),
        };
        for (k, v) in t {
            summary.insert(k, v);
        }
    }
    // the controller does not know the true parameters; the plant does
    summary.insert("mass_scale".into(), json!(cli.mass_scale));
    summary.insert("inertia_scale".into(), json!(cli.inertia_scale));
    summary.insert("mode".into(), json!(if realtime { "realtime" } else { "lockstep" }));
    summary.insert("time_scale".into(), json!(if realtime { cli.time_scale } else { 1.0 }));
    summary.insert("gain_update".into(), json!(gain_update.name()));
    summary.insert("solve_budget_ms".into(), get(&ctl_sum, "solve_budget_ms"));
    summary.insert("hold".into(), json!(cli.hold));
    summary.insert("prefix".into(), json!(prefix));
    if let Some(two) = r.two_host {
        summary.insert("two_host".into(), two.clone());
    }
    let over = |sums: &[Value], k: &str| sums.iter().map(|v| get(v, k)).collect::<Vec<Value>>();
    // counters add up over the processes of a role; extremes take the largest
    for k in ["deadline_misses", "solved_over_budget", "answered", "duplicate_samples", "clamped_steps", "open_loop_answers", "safe_state_commands"] {
        summary.insert(k.into(), merge::sum(&over(ctl_sums, k)));
    }
    for k in ["longest_miss_streak", "worst_solve_us"] {
        summary.insert(k.into(), merge::max(&over(ctl_sums, k)));
    }
    summary.insert("worst_solve_step".into(), get(&ctl_sum, "worst_solve_step"));
    for (k, to) in [
        ("late_torques", "late_torques"),
        ("hold_steps", "hold_steps"),
        ("rejected_torques", "rejected_torques"),
        ("open_loop_answers", "plant_open_loop_answers"),
        ("rejected_by_cause", "rejected_torques_by_cause"),
        ("stale_torques", "stale_torques"),
        ("overruns", "overruns"),
        ("skipped_periods", "skipped_periods"),
        ("published", "plant_published"),
        ("answered", "plant_answered"),
        ("periods_integrated", "plant_periods_integrated"),
    ] {
        summary.insert(to.into(), merge::sum(&over(plant_sums, k)));
    }
    for (k, to) in [
        ("final_answered", "plant_final_answered"),
        ("final_time_s", "plant_final_time_s"),
        ("final_state", "plant_final_state"),
        ("hot_path", "plant_hot_path"),
        ("final_position_error_m", "plant_final_position_error_m"),
    ] {
        summary.insert(to.into(), get(&plant_sum, k));
    }
    let faults = merge::faults(r.injection, plant_sums, ctl_sums);
    summary.insert("rejected_samples".into(), faults["rejected_samples"].clone());
    summary.insert("torques_above_umax".into(), faults["torques_above_umax"].clone());
    summary.insert("faults".into(), faults.clone());
    summary.insert("exit_codes".into(), json!({"plant": exit_code_of(plant_status), "controller": exit_code_of(ctl_status)}));
    let mut all_codes = json!({
        "plant": plants.iter().map(|p| exit_code_of(p.status)).collect::<Vec<_>>(),
        "controller": ctls.iter().map(|p| exit_code_of(p.status)).collect::<Vec<_>>(),
    });
    if r.bridges {
        all_codes["bridges"] = procs.iter().filter(|p| p.service).map(|p| json!({"role": p.role, "instance": p.instance, "exit": exit_code_of(p.status)})).collect();
    }
    summary.insert("exit_codes_all".into(), all_codes);
    if let Some(rec) = r.recording {
        summary.insert("recording".into(), rec.clone());
    }
    summary.insert("outcomes".into(), json!({"plant": get(&plant_sum, "outcome"), "controller": get(&ctl_sum, "outcome")}));
    summary.insert("rt".into(), json!({"plant": get(&plant_sum, "rt"), "controller": get(&ctl_sum, "rt")}));
    summary.insert(
        "process_dirs".into(),
        json!({
            "plant": plants.iter().map(|p| p.out.display().to_string()).collect::<Vec<_>>(),
            "controller": ctls.iter().map(|p| p.out.display().to_string()).collect::<Vec<_>>(),
        }),
    );
    summary.insert("wall_time_s".into(), json!(wall_s));
    (summary, faults)
}
