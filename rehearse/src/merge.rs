//! Merging the outputs of the processes of one rehearsal (after a crash scenario, a role may
//! have had two processes, each with its own directory) into one summary.

use std::fs;
use std::path::{Path, PathBuf};

use serde_json::{json, Map, Value};

use crate::supervise::CrashReport;

pub fn read_json(path: &Path) -> Option<Value> {
    fs::read_to_string(path).ok().and_then(|t| serde_json::from_str(&t).ok())
}

/// `v[k]` or null.
pub fn get(v: &Value, k: &str) -> Value {
    v.get(k).cloned().unwrap_or(Value::Null)
}

/// Sum of JSON values: numbers add (integers stay integers), objects add key by key, booleans
/// and everything else take the last non-null value.
pub fn sum(values: &[Value]) -> Value {
    let present: Vec<&Value> = values.iter().filter(|v| !v.is_null()).collect();
    let Some(last) = present.last() else { return Value::Null };
    if present.iter().all(|v| v.is_u64()) {
        return json!(present.iter().filter_map(|v| v.as_u64()).sum::<u64>());
    }
    if present.iter().all(|v| v.is_number()) {
        return json!(present.iter().filter_map(|v| v.as_f64()).sum::<f64>());
    }
    if present.iter().all(|v| v.is_object()) {
        let mut keys: Vec<String> = Vec::new();
        for v in &present {
            for k in v.as_object().into_iter().flat_map(|o| o.keys()) {
                if !keys.contains(k) {
                    keys.push(k.clone());
                }
            }
        }
        let mut out = Map::new();
        for k in keys {
            let vs: Vec<Value> = present.iter().map(|v| get(v, &k)).collect();
            out.insert(k, sum(&vs));
        }
        return Value::Object(out);
    }
    (*last).clone()
}

/// Largest number among the values (null if none).
pub fn max(values: &[Value]) -> Value {
    let present: Vec<&Value> = values.iter().filter(|v| !v.is_null()).collect();
    if !present.is_empty() && present.iter().all(|v| v.is_u64()) {
        return json!(present.iter().filter_map(|v| v.as_u64()).max());
    }
    values.iter().filter_map(Value::as_f64).fold(None, |m: Option<f64>, x| Some(m.map_or(x, |m| m.max(x)))).map_or(Value::Null, |x| json!(x))
}

/// The data rows of a CSV text that are complete (end in a newline), and its header.
fn complete_rows(text: &str) -> Option<(&str, Vec<&str>)> {
    let mut lines = text.split_inclusive('\n');
    let header = lines.next()?.trim_end_matches('\n');
    let rows = lines.filter_map(|l| l.strip_suffix('\n')).collect();
    Some((header, rows))
}

/// Why the controllers' trajectories could not be merged.
#[derive(Debug, thiserror::Error)]
pub enum ConcatError {
    #[error("{}: header differs from the first trajectory's", .0.display())]
    Header(PathBuf),
    #[error("no trajectory.csv among {0:?}")]
    Nothing(Vec<PathBuf>),
    #[error(transparent)]
    Write(#[from] runtime::files::ReplaceError),
}

/// Concatenates the trajectory CSVs of the controller processes (same header; an incomplete
/// last line of a killed writer is left out) into `out`. Returns the text written.
pub fn concat_csv(sources: &[&Path], out: &Path) -> Result<String, ConcatError> {
    let mut header: Option<String> = None;
    let mut text = String::new();
    for src in sources {
        let Ok(t) = fs::read_to_string(src) else { continue };
        let Some((h, rows)) = complete_rows(&t) else { continue };
        match &header {
            None => {
                header = Some(h.to_string());
                text.push_str(h);
                text.push('\n');
            }
            Some(h0) if h0 != h => return Err(ConcatError::Header(src.to_path_buf())),
            Some(_) => {}
        }
        for r in rows {
            text.push_str(r);
            text.push('\n');
        }
    }
    if header.is_none() {
        return Err(ConcatError::Nothing(sources.iter().map(|p| p.to_path_buf()).collect()));
    }
    runtime::files::replace_file(out, &text)?;
    Ok(text)
}

/// p50, p99 and max as every summary computes them.
fn percentiles(v: Vec<f64>) -> Value {
    json!(shared::records::Percentiles::of(&v))
}

/// The tracking keys over a trajectory CSV made of several controller runs, computed as
/// `TrackingSummary::from_records` does (from the CSV's 9-decimal values); labels (law,
/// formulation, ...) come from `base` (the first controller's tracking object).
pub fn tracking_from_csv(text: &str, base: &Map<String, Value>) -> Map<String, Value> {
    let mut out = base.clone();
    let Some((header, rows)) = complete_rows(text) else { return out };
    let cols: Vec<&str> = header.split(',').collect();
    let ix = |n: &str| cols.iter().position(|c| *c == n);
    let rows: Vec<Vec<&str>> = rows.iter().map(|r| r.split(',').collect()).filter(|r: &Vec<&str>| r.len() == cols.len()).collect();
    let num = |r: &[&str], n: &str| ix(n).and_then(|i| r[i].parse::<f64>().ok());
    let text_of = |r: &[&str], n: &str| ix(n).map_or("", |i| r[i]).to_string();
    let err = |r: &[&str]| num(r, "e1").unwrap_or(f64::NAN).hypot(num(r, "e2").unwrap_or(f64::NAN));
    let mut counts: Map<String, Value> = shared::records::SOLVE_STATUSES.iter().map(|k| (k.to_string(), json!(0))).collect();
    let (mut fallback, mut none, mut clamped, mut max_u) = (0u64, 0u64, 0u64, 0.0f64);
    for r in &rows {
        if let Some(Value::Number(n)) = counts.get_mut(&text_of(r, "status")) {
            *n = (n.as_u64().unwrap_or(0) + 1).into();
        }
        match text_of(r, "gain").as_str() {
            "fallback" => fallback += 1,
            "none" => none += 1,
            _ => {}
        }
        clamped += u64::from(text_of(r, "clamped") == "1");
        max_u = max_u.max(num(r, "u1").unwrap_or(0.0).hypot(num(r, "u2").unwrap_or(0.0)));
    }
    let mut settle = Value::Null;
    for r in rows.iter().rev() {
        if err(r) < shared::records::SETTLE_THRESHOLD_M {
            settle = json!(num(r, "t"));
        } else {
            break;
        }
    }
    let t_end = rows.last().and_then(|r| num(r, "t")).unwrap_or(0.0);
    let last5 = rows.iter().filter(|r| num(r, "t").is_some_and(|t| t >= t_end - 5.0 + 1e-9)).map(|r| err(r)).fold(0.0, f64::max);
    // the solve and gain statistics are over the steps that ran the law
    let col = |n: &str, scale: f64| rows.iter().filter(|r| text_of(r, "status") != shared::records::NOT_SOLVED).filter_map(|r| num(r, n)).map(|v| v * scale).collect::<Vec<f64>>();
    if let Some(first) = rows.first() {
        out.insert("gamma0".into(), json!(num(first, "gamma")));
        out.insert("status0".into(), json!(text_of(first, "status")));
    }
    out.insert("final_position_error_m".into(), json!(rows.last().map_or(f64::NAN, |r| err(r))));
    out.insert("max_position_error_last_5s_m".into(), json!(last5));
    out.insert("max_input_norm".into(), json!(max_u));
    out.insert("settle_time_s".into(), settle);
    out.insert("steps".into(), json!(rows.len()));
    out.insert("fallback_steps".into(), json!(fallback));
    out.insert("no_gain_steps".into(), json!(none));
    out.insert("clamped_steps".into(), json!(clamped));
    out.insert("status_counts".into(), Value::Object(counts));
    out.insert("solve_time_ms".into(), percentiles(col("solve_us", 1e-3)));
    out.insert("iterations".into(), percentiles(col("iterations", 1.0)));
    out.insert("gain_age_steps".into(), percentiles(col("gain_age", 1.0)));
    out.insert("tracking_merged_from_csv".into(), json!(true));
    out
}

/// A process killed by the launcher left at best a checkpoint summary (written every 50
/// steps): its counters are brought up to date from its CSV, which is complete up to the
/// kill. The controller: `answered` = trajectory rows.
pub fn patch_killed_controller(summary: &mut Value, csv: &Path) {
    let rows = fs::read_to_string(csv).ok().and_then(|t| complete_rows(&t).map(|(_, r)| r.len())).unwrap_or(0);
    if !summary.is_object() {
        *summary = json!({"outcome": "killed"});
    }
    summary["answered"] = json!(rows);
    summary["counters_from_csv"] = json!(true);
}

/// The plant: its counters and safe-state figures recounted from `plant.csv`.
pub fn patch_killed_plant(summary: &mut Value, csv: &Path) {
    let text = fs::read_to_string(csv).unwrap_or_default();
    let Some((header, rows)) = complete_rows(&text) else { return };
    let cols: Vec<&str> = header.split(',').collect();
    let (Some(it), Some(ih), Some(is)) = (cols.iter().position(|c| *c == "torque"), cols.iter().position(|c| *c == "held"), cols.iter().position(|c| *c == "safe_state")) else {
        return;
    };
    let (mut periods, mut answered, mut held, mut late, mut skipped, mut rejected, mut open_loop) = (0u64, 0u64, 0u64, 0u64, 0u64, 0u64, 0u64);
    let (mut safe, mut trips, mut exits) = (0u64, 0u64, 0u64);
    let mut was_safe = false;
    for r in rows {
        let f: Vec<&str> = r.split(',').collect();
        if f.len() != cols.len() || matches!(f[it], "final" | "final_missing") {
            continue;
        }
        periods += 1;
        let status = f[it];
        let is_safe = f[is] == "1";
        match status {
            "ok" => answered += 1,
            "skipped" => skipped += 1,
            "open_loop" => open_loop += 1,
            "late" | "controller_gone" | "interrupted" => late += 1,
            s if s.starts_with("rejected_") => rejected += 1,
            _ => {}
        }
        if status != "skipped" {
            held += u64::from(f[ih] == "1");
            safe += u64::from(is_safe);
            trips += u64::from(is_safe && !was_safe);
            exits += u64::from(!is_safe && was_safe && status == "ok");
            was_safe = is_safe;
        }
    }
    if !summary.is_object() {
        *summary = json!({"outcome": "killed", "faults": {}});
    }
    for (k, v) in [("periods_integrated", periods), ("answered", answered), ("hold_steps", held), ("late_torques", late), ("skipped_periods", skipped), ("rejected_torques", rejected), ("open_loop_answers", open_loop)] {
        summary[k] = json!(v);
    }
    if !summary["faults"].is_object() {
        summary["faults"] = json!({});
    }
    summary["faults"]["safe_state_steps"] = json!(safe);
    summary["faults"]["bad_state_answers"] = json!(open_loop);
    summary["faults"]["watchdog_trips"] = json!(trips);
    summary["faults"]["safe_state_exits"] = json!(exits);
    summary["faults"]["in_safe_state_at_end"] = json!(was_safe);
    summary["counters_from_csv"] = json!(true);
}

/// What a rehearsal injected.
pub struct Injection<'a> {
    pub scenario: Option<&'static str>,
    /// `plant`, `controller` or `launcher`.
    pub into: Option<&'static str>,
    pub step: u64,
    pub every: u64,
    pub ms: f64,
    pub crash: Option<&'a CrashReport>,
    /// Bounds documented in the README, *Faults* (without slack), ms.
    pub plant_detect_bound_ms: f64,
    pub controller_detect_bound_ms: f64,
}

/// The merged `faults` object. `plants` / `controllers`: the summaries of each process of
/// the role, in start order (null when a process left none).
pub fn faults(inj: &Injection<'_>, plants: &[Value], controllers: &[Value]) -> Value {
    let pf: Vec<Value> = plants.iter().map(|p| get(p, "faults")).collect();
    let cf: Vec<Value> = controllers.iter().map(|c| get(c, "faults")).collect();
    let field = |v: &[Value], k: &str| v.iter().map(|f| get(f, k)).collect::<Vec<Value>>();
    let rejected_states = sum(&field(&cf, "rejected_samples"));
    let rejected_torques = sum(&field(&pf, "rejected_samples"));
    let zero = json!({"nan": 0, "out_of_range": 0, "sequence": 0, "stale": 0, "contract": 0, "foreign_run": 0});
    let rejected = sum(&[zero.clone(), rejected_states.clone(), rejected_torques.clone()]);
    let ctl_above = sum(&controllers.iter().map(|c| get(c, "torques_above_umax")).collect::<Vec<_>>());
    let plant_above = sum(&field(&pf, "torques_above_umax"));
    let above = sum(&[json!(0), ctl_above.clone(), plant_above.clone()]);
    let plant_detect = max(&field(&pf, "max_detect_ms"));
    let ctl_detect = max(&field(&cf, "max_detect_ms"));
    let max_detect = max(&[json!(0.0), plant_detect.clone(), ctl_detect.clone()]);
    let reconnects = sum(&[json!(0), sum(&field(&pf, "reconnects")), sum(&field(&cf, "reconnects"))]);
    let injected = sum(&[json!(0), sum(&field(&pf, "injected")), sum(&field(&cf, "injected")), json!(u64::from(inj.crash.is_some_and(|c| c.kill_mono_ns > 0)))]);
    let zero_if_null = |v: Value| if v.is_null() { json!(0) } else { v };
    let mut kill = Value::Null;
    if let Some(c) = inj.crash {
        // the survivor's first reactions after the kill, on the host's monotonic clock
        let after = |kind: &str| -> Value {
            let t = plants
                .iter()
                .flat_map(|p| p.pointer("/faults/events").and_then(Value::as_array).cloned().unwrap_or_default())
                .filter(|e| e["kind"] == kind)
                .filter_map(|e| e["mono_ns"].as_u64())
                .filter(|t| *t >= c.kill_mono_ns)
                .min();
            match (c.kill_mono_ns, t) {
                (k, Some(t)) if k > 0 && c.victim != "plant" => json!((t - k) as f64 / 1e6),
                _ => Value::Null,
            }
        };
        // the controller's reaction (not when the controller itself was killed)
        let lost_at = controllers
            .iter()
            .flat_map(|c| c.pointer("/faults/events").and_then(Value::as_array).cloned().unwrap_or_default())
            .filter(|e| e["kind"] == "plant_lost")
            .filter_map(|e| e["mono_ns"].as_u64())
            .filter(|t| *t >= c.kill_mono_ns)
            .min();
        let kill_to_plant_lost = match (c.kill_mono_ns, lost_at) {
            (k, Some(t)) if k > 0 && c.victim != "controller" => json!((t - k) as f64 / 1e6),
            _ => Value::Null,
        };
        kill = json!({
            "victim": c.victim,
            "rows_at_kill": c.rows_at_kill,
            "rows_after_kill": c.rows_after_kill,
            "kill_mono_ns": c.kill_mono_ns,
            "restarted_after_ms": c.restart_mono_ns.map(|r| (r.saturating_sub(c.kill_mono_ns)) as f64 / 1e6),
            "kill_to_safe_state_ms": after("safe_state_entry"),
            "kill_to_controller_gone_ms": after("controller_gone"),
            "kill_to_plant_lost_ms": kill_to_plant_lost,
            "note": c.note,
        });
    }
    json!({
        "scenario": inj.scenario,
        "injected_into": inj.into,
        "fault_step": inj.scenario.map(|_| inj.step),
        "fault_every": inj.scenario.map(|_| inj.every),
        "fault_ms": inj.scenario.map(|_| inj.ms),
        "injected": injected,
        "watchdog_trips": zero_if_null(sum(&field(&pf, "watchdog_trips"))),
        "safe_state_steps": zero_if_null(sum(&field(&pf, "safe_state_steps"))),
        "safe_state_exits": zero_if_null(sum(&field(&pf, "safe_state_exits"))),
        "in_safe_state_at_end": pf.last().map_or(Value::Null, |f| get(f, "in_safe_state_at_end")),
        "max_detect_ms": max_detect,
        "plant_max_detect_ms": plant_detect,
        "controller_max_detect_ms": ctl_detect,
        "detect_bound_ms": {"plant": inj.plant_detect_bound_ms, "controller": inj.controller_detect_bound_ms},
        "reconnects": reconnects,
        "controller_lost": zero_if_null(sum(&field(&pf, "controller_lost"))),
        "plant_lost": zero_if_null(sum(&field(&cf, "plant_lost"))),
        "rejected_samples": rejected,
        "rejected_states": if rejected_states.is_null() { zero.clone() } else { rejected_states },
        "rejected_torques": if rejected_torques.is_null() { zero } else { rejected_torques },
        "bad_state_answers": zero_if_null(sum(&field(&pf, "bad_state_answers"))),
        "open_loop_answers": {
            "sent": zero_if_null(sum(&controllers.iter().map(|c| get(c, "open_loop_answers")).collect::<Vec<_>>())),
            "received": zero_if_null(sum(&plants.iter().map(|p| get(p, "open_loop_answers")).collect::<Vec<_>>())),
            "safe_state_commands": zero_if_null(sum(&controllers.iter().map(|c| get(c, "safe_state_commands")).collect::<Vec<_>>())),
        },
        "torques_above_umax": above,
        "torques_above_umax_sent": zero_if_null(ctl_above),
        "torques_above_umax_received": zero_if_null(plant_above),
        "kill": kill,
        "plant": pf,
        "controller": cf,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sums_add_numbers_and_objects() {
        let a = json!({"n": 1, "o": {"x": 2, "y": 0.5}, "b": false, "s": "a"});
        let b = json!({"n": 3, "o": {"x": 1, "z": 4}, "b": true, "s": "b"});
        assert_eq!(sum(&[a, Value::Null, b]), json!({"n": 4, "o": {"x": 3, "y": 0.5, "z": 4}, "b": true, "s": "b"}));
        assert_eq!(sum(&[]), Value::Null);
        assert_eq!(max(&[json!(1.5), Value::Null, json!(3)]), json!(3.0));
        assert_eq!(max(&[json!(1), Value::Null, json!(3)]), json!(3));
    }

    #[test]
    fn tracking_over_concatenated_runs() {
        let h = shared::records::TRAJECTORY_CSV_HEADER;
        let n = h.split(',').count();
        let row = |t: f64, e: f64, status: &str, gain: &str| {
            let mut f = vec!["0".to_string(); n];
            let cols: Vec<&str> = h.split(',').collect();
            let set = |f: &mut Vec<String>, c: &str, v: String| f[cols.iter().position(|x| *x == c).unwrap()] = v;
            set(&mut f, "t", t.to_string());
            set(&mut f, "e1", e.to_string());
            set(&mut f, "u1", "3".into());
            set(&mut f, "u2", "4".into());
            set(&mut f, "status", status.into());
            set(&mut f, "gain", gain.into());
            set(&mut f, "gamma", if t == 0.0 { "12.5".into() } else { String::new() });
            f.join(",")
        };
        let text = format!("{h}\n{}\n{}\n{}\n{}\n7,1", row(0.0, 1.0, "solved", "fresh"), row(0.1, 0.5, "budget_exceeded", "fallback"), row(0.2, 0.01, "solved", "fresh"), row(0.3, 0.02, "solved", "none"));
        let m = tracking_from_csv(&text, &Map::new());
        assert_eq!(m["steps"], 4);
        assert_eq!(m["settle_time_s"], 0.2);
        assert_eq!(m["fallback_steps"], 1);
        assert_eq!(m["no_gain_steps"], 1);
        assert_eq!(m["max_input_norm"], 5.0);
        assert_eq!(m["gamma0"], 12.5);
        assert_eq!(m["status_counts"]["solved"], 3);
        assert!((m["final_position_error_m"].as_f64().unwrap() - 0.02).abs() < 1e-12);
    }
}
