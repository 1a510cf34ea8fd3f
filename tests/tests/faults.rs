//! Fault scenarios against the real binaries (`rehearse --fault ...`, kill -9 included): the
//! survivor's summary must match what was injected. See the README, *Faults*, for the matrix.
//!
//! Settings: the default configuration (T = 0.1 s, safety.watchdog_periods W = 3, brake),
//! `--solver ipm` (a few ms per solve). Realtime scenarios run at time scale 10 (10 ms
//! wall-clock periods, 20 s of plant time in 2 s); lockstep ones for 6 s of plant time with a
//! 0.3 s lockstep watchdog. Detection bounds are derived from these settings plus
//! [`DETECT_SLACK_MS`].

use std::path::Path;
use std::process::{Command, Output};

use testkit::{
    assert_no_panic, assert_outputs_parseable, command, expect_success, f64_at, read_json, run, u64_at, unique_prefix, Csv, TempDir, DETECT_SLACK_MS,
};
use serde_json::Value;
use shared::config::Config;
use shared::contract::verdict;
use shared::model::{integrate_zoh, Input, State};

const T: f64 = 0.1;
const W: f64 = 3.0;
const TIME_SCALE: f64 = 10.0;
/// Wall-clock period at [`TIME_SCALE`], ms.
const WALL_MS: f64 = T / TIME_SCALE * 1e3;
/// Realtime plant: last valid torque -> safe state within (W + 1) wall-clock periods.
const PLANT_BOUND_MS: f64 = (W + 1.0) * WALL_MS + DETECT_SLACK_MS;
/// The controller's state timeout rehearse derives for realtime: max(2 W T / ts, 0.2 s).
const STATE_TIMEOUT_MS: f64 = 200.0;
/// Controller: last state -> plant lost within the state timeout (+ one period, + slack).
const CONTROLLER_BOUND_MS: f64 = STATE_TIMEOUT_MS + WALL_MS + DETECT_SLACK_MS;
const LOCKSTEP_WATCHDOG_MS: f64 = 300.0;
const U_MAX: f64 = 4.0;

const REALTIME: [&str; 6] = ["--mode", "realtime", "--time-scale", "10", "--solver", "ipm"];
const LOCKSTEP: [&str; 8] = ["--mode", "lockstep", "--duration", "6", "--solver", "ipm", "--lockstep-watchdog-s", "0.3"];

/// Runs `rehearse --fault ...` into `dir`; returns its output and the merged summary.
fn rehearse(dir: &TempDir, args: &[&str]) -> (Output, Value, String) {
    let prefix = unique_prefix("flt");
    let mut c = command("rehearse");
    c.arg("--prefix").arg(&prefix).arg("--out").arg(dir.path()).arg("--no-plots").args(args);
    let out = run("rehearse", c);
    let s = read_json(&dir.join("summary.json"));
    (out, s, prefix)
}

/// What every fault run must show: exit 0, nothing above u_max either way, no panic,
/// parseable outputs, no iceoryx2 leftovers.
fn common_checks(dir: &TempDir, out: &Output, s: &Value, prefix: &str) {
    expect_success("rehearse", out);
    let f = &s["faults"];
    assert_eq!(f["torques_above_umax"], 0, "{f}");
    assert_eq!(f["torques_above_umax_sent"], 0);
    assert_eq!(f["torques_above_umax_received"], 0);
    assert!(s["max_input_norm"].as_f64().unwrap() <= U_MAX + 1e-9);
    let traj = Csv::read(&dir.join("trajectory.csv"));
    let (u1, u2) = (traj.f64s("u1"), traj.f64s("u2"));
    assert!(u1.iter().zip(&u2).all(|(a, b)| a.hypot(*b) <= U_MAX + 1e-9));
    assert_no_panic(dir.path(), &[&out.stdout, &out.stderr]);
    assert!(assert_outputs_parseable(dir.path()) >= 6);
    let tag = shared::contract::iceoryx2_prefix(prefix);
    let left: Vec<String> = std::fs::read_dir("/dev/shm")
        .map(|d| d.filter_map(|e| e.ok()).map(|e| e.file_name().to_string_lossy().into_owned()).filter(|n| n.starts_with(&tag)).collect())
        .unwrap_or_default();
    assert!(left.is_empty(), "iceoryx2 leftovers of {prefix}: {left:?}");
}

/// Rows of a plant.csv with a given torque status / flag.
fn plant_rows(path: &Path) -> Csv {
    Csv::read(path)
}

fn col_is(csv: &Csv, name: &str, value: &str) -> Vec<usize> {
    let c = csv.col(name);
    csv.rows.iter().enumerate().filter(|(_, r)| r[c] == value).map(|(i, _)| i).collect()
}

fn seqs(csv: &Csv, idx: &[usize]) -> Vec<u64> {
    let c = csv.col("seq");
    idx.iter().map(|i| csv.rows[*i][c].parse().unwrap()).collect()
}

#[test]
fn controller_crash_kill_9_the_plant_goes_safe_and_a_restarted_controller_resumes_the_loop() {
    let dir = TempDir::new("ccrash");
    let (out, s, prefix) = rehearse(&dir, &[&REALTIME[..], &["--fault", "controller-crash", "--fault-step", "60", "--fault-ms", "300"]].concat());
    common_checks(&dir, &out, &s, &prefix);
    // the killed controller's SIGKILL is expected; the restarted one and the plant completed
    assert_eq!(s["exit_codes_all"], serde_json::json!({"plant": [0], "controller": [137, 0]}), "{}", s["exit_codes_all"]);
    assert_eq!(s["outcomes"], serde_json::json!({"plant": "completed", "controller": "completed"}));
    let f = &s["faults"];
    assert_eq!(f["injected_into"], "launcher");
    // the plant found the controller gone (dead-node scan), went safe, and a new controller
    // run brought it out again
    assert_eq!(u64_at(f, "/controller_lost"), 1, "{f}");
    assert_eq!(u64_at(f, "/reconnects"), 1, "{f}");
    let trips = u64_at(f, "/watchdog_trips");
    assert!(trips >= 1 && u64_at(f, "/safe_state_exits") == trips, "{f}");
    assert_eq!(f["in_safe_state_at_end"], false);
    // 300 ms without a controller at 10 ms periods: most of them in the safe state
    assert!(u64_at(f, "/safe_state_steps") >= 20, "{f}");
    let detect = f64_at(f, "/max_detect_ms");
    let from_kill = f64_at(f, "/kill/kill_to_safe_state_ms");
    assert!(detect > 0.0 && detect <= PLANT_BOUND_MS, "detected after {detect} ms (bound {PLANT_BOUND_MS})");
    assert!(from_kill <= PLANT_BOUND_MS, "safe {from_kill} ms after the kill");
    eprintln!("controller crash: plant safe {from_kill:.1} ms after the kill, {detect:.1} ms after the last valid torque; {} safe periods", f["safe_state_steps"]);

    // the killed controller's records are intact, and match what the plant saw from it
    let c1 = Csv::read(&dir.join("controller/trajectory.csv"));
    let c2 = Csv::read(&dir.join("controller.2/trajectory.csv"));
    let at_kill = u64_at(f, "/kill/rows_at_kill") as usize;
    assert!(c1.rows.len() >= at_kill && at_kill >= 60, "{} rows, {at_kill} at the kill", c1.rows.len());
    let plant = plant_rows(&dir.join("plant/plant.csv"));
    let runs = &f["plant"][0]["controller_runs"];
    let (id1, id2) = (runs[0]["controller_run_id"].as_str().unwrap(), runs[1]["controller_run_id"].as_str().unwrap());
    // ids are written one way: the CSV column holds the JSON's string
    let (run_col, torque_col, t_col) = (plant.col("controller_run"), plant.col("torque"), plant.col("t"));
    let applied1: Vec<&Vec<String>> = plant.rows.iter().filter(|r| r[run_col] == id1 && r[torque_col] == "ok").collect();
    let answered1 = u64_at(runs, "/0/answered");
    assert_eq!(applied1.len() as u64, answered1, "plant.csv and the plant's summary agree");
    assert_eq!(plant.rows.iter().filter(|r| r[run_col] == id2 && r[torque_col] == "ok").count() as u64, u64_at(runs, "/1/answered"));
    // every answer the plant applied from controller #1 is a row of its trajectory (same t);
    // the controller wrote at most one row the plant did not apply before the kill, plus any
    // answer that came too late
    let t1: Vec<&String> = c1.rows.iter().map(|r| &r[c1.col("t")]).collect();
    for r in &applied1 {
        assert!(t1.contains(&&r[t_col]), "plant applied an answer at t = {} the controller has no row for", r[t_col]);
    }
    let late_before_kill = plant.rows.iter().take(at_kill).filter(|r| r[plant.col("torque")] == "late").count() as u64;
    assert!(answered1 <= c1.rows.len() as u64 && c1.rows.len() as u64 <= answered1 + late_before_kill + 1, "plant applied {answered1}, controller #1 wrote {}", c1.rows.len());
    assert!(u64_at(runs, "/1/answered") >= 90, "{runs}");
    // merged records: both controllers' rows, one plant run
    let merged = Csv::read(&dir.join("trajectory.csv"));
    assert_eq!(merged.rows.len(), c1.rows.len() + c2.rows.len());
    assert_eq!(s["steps"].as_u64().unwrap() as usize, merged.rows.len());
    assert_eq!(s["tracking_merged_from_csv"], true);
    assert_eq!(read_json(&dir.join("controller.2/summary.json"))["outcome"], "completed");
    // it tracks again after the restart
    assert!(s["final_position_error_m"].as_f64().unwrap() < 0.05, "{}", s["final_position_error_m"]);
}

#[test]
fn plant_crash_kill_9_the_controller_sees_it_lost_and_a_restarted_plant_resumes_where_it_was() {
    let dir = TempDir::new("pcrash");
    let (out, s, prefix) = rehearse(&dir, &[&REALTIME[..], &["--fault", "plant-crash", "--fault-step", "60", "--fault-ms", "300"]].concat());
    common_checks(&dir, &out, &s, &prefix);
    assert_eq!(s["exit_codes_all"], serde_json::json!({"plant": [137, 0], "controller": [0]}), "{}", s["exit_codes_all"]);
    assert_eq!(s["outcomes"], serde_json::json!({"plant": "completed", "controller": "completed"}));
    let f = &s["faults"];
    // the controller declared the plant lost once, and resynchronised on the new plant run
    assert_eq!(u64_at(f, "/plant_lost"), 1, "{f}");
    assert_eq!(u64_at(f, "/reconnects"), 1, "{f}");
    let detect = f64_at(f, "/controller_max_detect_ms");
    assert!((STATE_TIMEOUT_MS * 0.9..=CONTROLLER_BOUND_MS).contains(&detect), "plant loss detected after {detect} ms (bound {CONTROLLER_BOUND_MS})");
    // timed from the kill itself (the controller's events, on the host's monotonic clock)
    let from_kill = f64_at(f, "/kill/kill_to_plant_lost_ms");
    assert!(from_kill > 0.0 && from_kill <= CONTROLLER_BOUND_MS, "plant lost {from_kill} ms after the kill (bound {CONTROLLER_BOUND_MS})");
    eprintln!("plant crash: controller declared the plant lost {detect:.1} ms after its last state, {from_kill:.1} ms after the kill");
    let ctl = read_json(&dir.join("controller/summary.json"));
    assert_eq!(ctl["plant_runs_seen"], 2);
    let kinds: Vec<&str> = ctl["faults"]["events"].as_array().unwrap().iter().map(|e| e["kind"].as_str().unwrap()).collect();
    assert_eq!(kinds, ["new_plant_run", "plant_lost", "new_plant_run", "plant_back"], "{}", ctl["faults"]["events"]);

    // the killed plant left its last checkpoint (written every 50 periods by its writer
    // thread): a whole summary, at most one checkpoint interval behind its CSV
    let p1 = plant_rows(&dir.join("plant/plant.csv"));
    let ck = read_json(&dir.join("plant/summary.json"));
    assert_eq!(ck["outcome"], "running", "{ck}");
    let at_checkpoint = u64_at(&ck, "/periods_integrated");
    let logged = p1.rows.len() as u64;
    assert!(at_checkpoint.is_multiple_of(50) && at_checkpoint <= logged && logged < at_checkpoint + 50 + 2, "checkpoint at {at_checkpoint} periods, {logged} logged");
    let p2 = plant_rows(&dir.join("plant.2/plant.csv"));
    let last = p1.rows.last().unwrap();
    let num = |csv: &Csv, r: &[String], c: &str| -> f64 { r[csv.col(c)].parse().unwrap() };
    let z: Vec<f64> = ["x", "y", "phi", "v", "omega"].iter().map(|c| num(&p1, last, c)).collect();
    let u = Input::new(num(&p1, last, "u1"), num(&p1, last, "u2"));
    let config = Config::default();
    let next = integrate_zoh(&config.nominal().gains(), &State::from_column_slice(&z), &u, T, config.simulation.rk4_substeps);
    let first = &p2.rows[0];
    let seq1: u64 = last[p1.col("seq")].parse().unwrap();
    assert_eq!(first[p2.col("seq")].parse::<u64>().unwrap(), seq1 + 1);
    for (i, c) in ["x", "y", "phi", "v", "omega"].iter().enumerate() {
        assert_eq!(num(&p2, first, c).to_bits(), next[i].to_bits(), "{c}");
    }
    let s2 = read_json(&dir.join("plant.2/summary.json"));
    assert_eq!(s2["first_seq"], seq1 + 1);
    assert_eq!(p2.rows.len() as u64, 200 - (seq1 + 1) + 1, "the rest of the run plus the final sample");
    // the controller answered what both plants published: the killed one's applied answers,
    // possibly one published sample it did not live to log, and the restarted one's
    let traj = Csv::read(&dir.join("trajectory.csv"));
    let applied = (col_is(&p1, "torque", "ok").len() + col_is(&p2, "torque", "ok").len()) as u64;
    let late = (col_is(&p1, "torque", "late").len() + col_is(&p2, "torque", "late").len()) as u64;
    let rows = traj.rows.len() as u64;
    assert!(applied <= rows && rows <= applied + late + 2, "controller wrote {rows} rows, the plants applied {applied}");
    assert!(s["final_position_error_m"].as_f64().unwrap() < 0.05);
}

#[test]
fn controller_stall_trips_the_plant_watchdog_once_and_fresh_torque_ends_the_safe_state() {
    let dir = TempDir::new("cstall");
    let (out, s, prefix) = rehearse(&dir, &[&REALTIME[..], &["--fault", "controller-stall", "--fault-step", "50", "--fault-ms", "400"]].concat());
    common_checks(&dir, &out, &s, &prefix);
    assert_eq!(s["exit_codes"], serde_json::json!({"plant": 0, "controller": 0}));
    let f = &s["faults"];
    assert_eq!(u64_at(f, "/injected"), 1);
    assert_eq!((u64_at(f, "/controller_lost"), u64_at(f, "/plant_lost"), u64_at(f, "/reconnects")), (0, 0, 0), "{f}");
    // one trip for the stall; a loaded machine may add trips of its own (W periods without a
    // valid torque in a row, skipped periods included): each is such a run of plant.csv
    let p = plant_rows(&dir.join("plant/plant.csv"));
    let trips = u64_at(f, "/watchdog_trips");
    assert!(trips >= 1 && trips == runs_without_torque(&p, 3) && u64_at(f, "/safe_state_exits") == trips, "{f}");
    let detect = f64_at(f, "/max_detect_ms");
    assert!((2.0 * WALL_MS..=PLANT_BOUND_MS).contains(&detect), "detected after {detect} ms (bound {PLANT_BOUND_MS})");
    // the stall's safe block: it starts within W + 1 periods of the stall, 400 ms = 40 periods
    // without torque of which W held and the rest safe (give or take scheduling)
    let safe_rows = col_is(&p, "safe_state", "1");
    let seq_of = |i: usize| p.rows[i][p.col("seq")].parse::<u64>().unwrap();
    let first = safe_rows.iter().position(|i| (50..=54).contains(&seq_of(*i))).expect("the stall's safe block");
    let block: Vec<usize> = safe_rows[first..].iter().enumerate().take_while(|(j, i)| **i == safe_rows[first] + j).map(|(_, i)| *i).collect();
    assert!((30..=45).contains(&block.len()), "{} safe periods in the stall's block", block.len());
    eprintln!("controller stall: plant safe {detect:.1} ms after the last valid torque, {} safe periods", block.len());
    // published samples in it carry SAFE_STATE, an answered row follows
    let safe_rows = block;
    let after = *safe_rows.last().unwrap() + 1;
    assert_eq!(p.rows[after][p.col("torque")], "ok", "left at the first fresh answer");
    let flags: u32 = p.rows[after][p.col("flags")].parse().unwrap();
    assert!(flags & shared::contract::state_flags::SAFE_STATE != 0, "the sample published in the safe state is flagged");
    let brake_u: Vec<f64> = safe_rows.iter().map(|i| p.f64s("u1")[*i].hypot(p.f64s("u2")[*i])).collect();
    assert!(brake_u.iter().all(|u| *u <= U_MAX + 1e-9));
    assert!(s["final_position_error_m"].as_f64().unwrap() < 0.05);
}

#[test]
fn plant_stall_is_a_lost_plant_for_the_controller_which_carries_on_when_states_resume() {
    let dir = TempDir::new("pstall");
    // 300 ms: longer than the controller's 200 ms state timeout, shorter than two of them
    let (out, s, prefix) = rehearse(&dir, &[&REALTIME[..], &["--fault", "plant-stall", "--fault-step", "50", "--fault-ms", "300"]].concat());
    common_checks(&dir, &out, &s, &prefix);
    assert_eq!(s["exit_codes"], serde_json::json!({"plant": 0, "controller": 0}));
    let f = &s["faults"];
    assert_eq!(u64_at(f, "/plant_lost"), 1, "{f}");
    assert_eq!(u64_at(f, "/reconnects"), 0, "the same plant run came back");
    let detect = f64_at(f, "/controller_max_detect_ms");
    assert!((STATE_TIMEOUT_MS * 0.9..=CONTROLLER_BOUND_MS).contains(&detect), "{detect} ms");
    // the stalled plant overran: the missed periods were skipped (integrated, not published)
    assert!(s["skipped_periods"].as_u64().unwrap() >= 25, "{}", s["skipped_periods"]);
    assert!(s["final_position_error_m"].as_f64().unwrap() < 0.05);
}

#[test]
fn nan_state_samples_are_rejected_by_the_controller_and_answered_open_loop_which_the_plant_does_not_apply() {
    let dir = TempDir::new("nanstate");
    let (out, s, prefix) = rehearse(&dir, &[&LOCKSTEP[..], &["--fault", "nan-state", "--fault-step", "10", "--fault-every", "15"]].concat());
    common_checks(&dir, &out, &s, &prefix);
    let f = &s["faults"];
    // injected at 10, 25, 40, 55: each rejected by cause before the solver
    assert_eq!(u64_at(f, "/injected"), 4);
    assert_eq!(u64_at(f, "/rejected_states/nan"), 4, "{f}");
    assert_eq!(u64_at(f, "/rejected_samples/nan"), 4);
    assert_eq!(u64_at(f, "/rejected_torques/nan"), 0);
    // ... and answered with BAD_STATE | FALLBACK (the previous command): an open-loop answer,
    // which the plant counts as a period without a valid torque and does not apply; one at a
    // time is fewer than W = 3 in a row, so no trip
    assert_eq!(u64_at(f, "/bad_state_answers"), 4);
    assert_eq!((u64_at(f, "/open_loop_answers/sent"), u64_at(f, "/open_loop_answers/received")), (4, 4), "{f}");
    assert_eq!(u64_at(f, "/open_loop_answers/safe_state_commands"), 0);
    assert_eq!((s["open_loop_answers"].as_u64(), s["plant_open_loop_answers"].as_u64()), (Some(4), Some(4)));
    assert_eq!(u64_at(f, "/watchdog_trips"), 0);
    let p = plant_rows(&dir.join("plant/plant.csv"));
    let nan = col_is(&p, "fault", "nan");
    assert_eq!(seqs(&p, &nan), vec![10, 25, 40, 55]);
    for i in &nan {
        let v: u32 = p.rows[*i][p.col("verdict")].parse().unwrap();
        assert_eq!(v, verdict::BAD_STATE | verdict::FALLBACK);
        assert_eq!((p.rows[*i][p.col("torque")].as_str(), p.rows[*i][p.col("held")].as_str()), ("open_loop", "1"));
        // held under the hold policy (hold-last: the input of the period before)
        assert_eq!(p.rows[*i][p.col("u1")], p.rows[*i - 1][p.col("u1")]);
    }
    // counts match across the processes: the controller's rows are the states it accepted,
    // and the plant applied exactly their answers
    let traj = Csv::read(&dir.join("trajectory.csv"));
    assert_eq!(traj.rows.len(), 60 - 4);
    assert_eq!(s["plant_answered"].as_u64().unwrap(), traj.rows.len() as u64);
    assert_eq!(s["hold_steps"], 4);
}

#[test]
fn nan_torques_are_rejected_by_the_plant_and_held() {
    let dir = TempDir::new("nantorque");
    let (out, s, prefix) = rehearse(&dir, &[&LOCKSTEP[..], &["--fault", "nan-torque", "--fault-step", "10", "--fault-every", "15"]].concat());
    common_checks(&dir, &out, &s, &prefix);
    let f = &s["faults"];
    assert_eq!(u64_at(f, "/injected"), 4);
    assert_eq!(u64_at(f, "/rejected_torques/nan"), 4, "{f}");
    assert_eq!(u64_at(f, "/rejected_samples/nan"), 4);
    assert_eq!(u64_at(f, "/rejected_states/nan"), 0);
    assert_eq!(u64_at(f, "/watchdog_trips"), 0, "single rejections are held, not a trip (W = 3)");
    assert_eq!(s["hold_steps"], 4);
    let p = plant_rows(&dir.join("plant/plant.csv"));
    assert_eq!(seqs(&p, &col_is(&p, "torque", "rejected_nan")), vec![10, 25, 40, 55]);
    // every applied input is finite and bounded
    assert!(p.f64s("u1").iter().take(60).all(|u| u.is_finite()));
    let traj = Csv::read(&dir.join("trajectory.csv"));
    assert_eq!(traj.rows.len(), 60);
    assert_eq!(s["plant_answered"].as_u64().unwrap(), 60 - 4);
}

#[test]
fn dropped_torques_trip_the_lockstep_watchdog_once_each_and_lockstep_resumes() {
    let dir = TempDir::new("droptorque");
    let (out, s, prefix) = rehearse(&dir, &[&LOCKSTEP[..], &["--fault", "drop-torque", "--fault-step", "10", "--fault-every", "15"]].concat());
    common_checks(&dir, &out, &s, &prefix);
    let f = &s["faults"];
    assert_eq!(u64_at(f, "/injected"), 4);
    // each drop: the lockstep watchdog expires, one period in the safe state, out at the next
    assert_eq!((u64_at(f, "/watchdog_trips"), u64_at(f, "/safe_state_steps"), u64_at(f, "/safe_state_exits")), (4, 4, 4), "{f}");
    let detect = f64_at(f, "/max_detect_ms");
    assert!((LOCKSTEP_WATCHDOG_MS..=LOCKSTEP_WATCHDOG_MS + DETECT_SLACK_MS).contains(&detect), "{detect} ms");
    let p = plant_rows(&dir.join("plant/plant.csv"));
    assert_eq!(seqs(&p, &col_is(&p, "safe_state", "1")), vec![10, 25, 40, 55]);
    let traj = Csv::read(&dir.join("trajectory.csv"));
    assert_eq!(traj.rows.len(), 60, "the controller computed every step");
    assert_eq!(s["plant_answered"].as_u64().unwrap(), 60 - 4, "the plant applied all but the dropped ones");
    assert_eq!(s["late_torques"], 4);
}

#[test]
fn dropped_states_are_gaps_for_the_controller_and_trips_for_the_lockstep_plant() {
    let dir = TempDir::new("dropstate");
    let (out, s, prefix) = rehearse(&dir, &[&LOCKSTEP[..], &["--fault", "drop-state", "--fault-step", "10", "--fault-every", "15"]].concat());
    common_checks(&dir, &out, &s, &prefix);
    let f = &s["faults"];
    assert_eq!(u64_at(f, "/injected"), 4);
    assert_eq!(u64_at(f, "/watchdog_trips"), 4);
    assert_eq!(u64_at(f, "/controller/0/sequence_gaps"), 4, "{f}");
    assert_eq!(Csv::read(&dir.join("trajectory.csv")).rows.len(), 60 - 4);
}

#[test]
fn delayed_torques_miss_their_period_are_held_and_ignored_when_they_arrive() {
    let dir = TempDir::new("delay");
    // default delay: 1.5 wall-clock periods (15 ms), at 50, 90, 130, 170
    let (out, s, prefix) = rehearse(&dir, &[&REALTIME[..], &["--fault", "delay-torque", "--fault-step", "50", "--fault-every", "40"]].concat());
    common_checks(&dir, &out, &s, &prefix);
    let f = &s["faults"];
    assert_eq!(u64_at(f, "/injected"), 4);
    assert_eq!(f["fault_ms"], 15.0);
    let p = plant_rows(&dir.join("plant/plant.csv"));
    let late = seqs(&p, &col_is(&p, "torque", "late"));
    for k in [50, 90, 130, 170] {
        assert!(late.contains(&k), "the delayed answer to {k} was applied: late {late:?}");
    }
    // when the late answer arrives the plant is serving a newer sample: stale, or skipped for
    // the newer answer that came right behind it
    let superseded = u64_at(f, "/plant/0/superseded_torques");
    assert!(s["stale_torques"].as_u64().unwrap() + superseded >= 4, "stale {} superseded {superseded}", s["stale_torques"]);
    assert_eq!(s["hold_steps"], s["late_torques"]);
    // one missed period per delay is fewer than W = 3 in a row: no trip from the delays. A
    // loaded machine may add skipped periods of the plant's own next to one, and W periods
    // without a valid torque in a row do trip: every trip must be such a run of plant.csv.
    assert_eq!(u64_at(f, "/watchdog_trips"), runs_without_torque(&p, 3), "{f}");
}

/// Maximal runs of at least `w` consecutive periods without a valid torque in a plant.csv
/// (late, rejected, open loop, skipped): the realtime watchdog trips once per such run.
fn runs_without_torque(p: &Csv, w: usize) -> u64 {
    let (tc, mut runs, mut streak) = (p.col("torque"), 0, 0usize);
    for r in p.rows.iter().filter(|r| !r[tc].starts_with("final")) {
        if r[tc] == "ok" {
            streak = 0;
        } else {
            streak += 1;
            runs += u64::from(streak == w);
        }
    }
    runs
}

/// Bad fault options are bad input (exit 2, the option named).
#[test]
fn bad_fault_options_exit_2_naming_the_option() {
    let cases: [(&str, &[&str], &str); 7] = [
        ("rehearse", &["--fault", "controller-crash", "--fault-every", "3"], "--fault-every"),
        ("rehearse", &["--fault", "plant-crash", "--fault-step", "0"], "--fault-step"),
        ("rehearse", &["--fault", "nan-state", "--fault-step", "500"], "--fault-step"),
        ("rehearse", &["--fault", "controller-stall", "--fault-ms", "0"], "--fault-ms"),
        ("rehearse", &["--fault", "delay-torque", "--fault-ms", "nan"], "--fault-ms"),
        ("plant", &["--fault", "delay"], "--fault-ms"),
        ("plant", &["--lockstep-watchdog-s", "0"], "--lockstep-watchdog-s"),
    ];
    testkit::assert_bad_input(&cases);
    let dir = TempDir::new("resume");
    std::fs::write(dir.join("bad.csv"), "not,a,plant,csv\n").unwrap();
    let mut c = command("plant");
    c.arg("--resume-from").arg(dir.join("bad.csv")).arg("--out").arg(dir.path());
    let out = run("plant", c);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--resume-from"));
}

/// A small deterministic generator (xorshift64*), so failures reproduce.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_f491_4f6c_dd1d)
    }

    fn below(&mut self, n: usize) -> usize {
        (self.next() % n as u64) as usize
    }
}

/// Configuration files that must be refused: random bytes, truncated and mangled TOML, huge
/// numbers, deep nesting, wrong types, invalid UTF-8.
fn fuzz_inputs() -> Vec<(String, Vec<u8>)> {
    let mut rng = Rng(0x5eed_1234_abcd_9876);
    let paper = std::fs::read(testkit::workspace_root().join("deploy/paper.toml")).expect("deploy/paper.toml");
    let mut v: Vec<(String, Vec<u8>)> = Vec::new();
    for i in 0..8 {
        let n = 1 + rng.below(300);
        v.push((format!("random bytes #{i}"), (0..n).map(|_| rng.next() as u8).collect()));
    }
    for i in 0..12 {
        let cut = 1 + rng.below(paper.len() - 1);
        v.push((format!("paper.toml cut at byte {cut} (#{i})"), paper[..cut].to_vec()));
    }
    for i in 0..6 {
        let mut b = paper.clone();
        for _ in 0..3 {
            let at = rng.below(b.len());
            let pool = b"[]{}=\"',.#\n\x00\xff9e";
            b[at] = pool[rng.below(pool.len())];
        }
        v.push((format!("paper.toml with 3 bytes mangled (#{i})"), b));
    }
    let text = |name: &str, t: String| (name.to_string(), t.into_bytes());
    v.extend([
        text("deep arrays", format!("a = {}{}\n", "[".repeat(100_000), "]".repeat(100_000))),
        text("deep arrays in a known key", format!("[simulation]\ninitial_state = {}1{}\n", "[".repeat(5_000), "]".repeat(5_000))),
        text("deep inline tables", format!("x = {}{}\n", "{a=".repeat(3_000), "}".repeat(3_000))),
        text("deep tables", format!("[{}]\n", vec!["a"; 20_000].join("."))),
        text("huge float", "[simulation]\nperiod_s = 1e400\n".into()),
        text("huge duration", "[simulation]\nduration_s = 1e300\n".into()),
        text("tiny period", "[simulation]\nperiod_s = 1e-300\n".into()),
        text("huge integer", "[simulation]\nrk4_substeps = 99999999999999999999999\n".into()),
        text("watchdog periods beyond u32", "[safety]\nwatchdog_periods = 4294967296\n".into()),
        text("zero watchdog periods", "[safety]\nwatchdog_periods = 0\n".into()),
        text("negative u_max", "[limits]\nu_max = -4\n".into()),
        text("nan u_max", "[limits]\nu_max = nan\n".into()),
        text("inf stale", "[safety]\nstale_after_ms = inf\n".into()),
        text("unknown safe state", "[safety]\nsafe_state = \"explode\"\n".into()),
        text("wrong type", "[simulation]\nperiod_s = \"fast\"\n".into()),
        text("array for a table", "simulation = [1, 2, 3]\n".into()),
        text("short initial state", "[simulation]\ninitial_state = [1.0, 2.0]\n".into()),
        text("huge initial state", format!("[simulation]\ninitial_state = [{}]\n", ["1e308"; 5].join(","))),
        text("unknown key", "[simulation]\nperiod = 0.1\n".into()),
        text("duplicate key", "[limits]\nu_max = 4\nu_max = 5\n".into()),
        text("unterminated string", "[reference]\nkind = \"circ\n".into()),
        text("long key", format!("{} = 1\n", "k".repeat(1_000_000))),
        ("invalid utf-8".to_string(), b"[limits]\nu_max = \xff\xfe\n".to_vec()),
        ("nul bytes".to_string(), b"\x00\x00\x00".to_vec()),
    ]);
    v
}

fn fuzz_command(bin: &str, cfg: &Path, out: &Path) -> Command {
    let mut c = command(bin);
    let prefix = unique_prefix("fz");
    match bin {
        "controller" => {
            c.args(["run", "--plant-timeout-s", "0.2", "--prefix", &prefix]);
        }
        "plant" => {
            c.args(["--controller-timeout-s", "0.2", "--prefix", &prefix]);
        }
        _ => {
            c.args(["--peer-timeout-s", "0.2", "--no-plots", "--prefix", &prefix]);
        }
    }
    c.arg("--config").arg(cfg).arg("--out").arg(out);
    c
}

#[test]
fn arbitrary_bytes_as_config_give_exit_2_and_never_a_panic() {
    let dir = TempDir::new("fuzz");
    let mut refused = 0;
    for (i, (name, bytes)) in fuzz_inputs().into_iter().enumerate() {
        let cfg = dir.join(format!("in{i}.toml"));
        std::fs::write(&cfg, &bytes).unwrap();
        // the library must not panic either; an input it accepts is a valid configuration
        // (e.g. paper.toml cut at a line end), not bad input: skip it
        let verdict = std::panic::catch_unwind(|| runtime::files::load_config(&cfg).map(|_| ()));
        let verdict = verdict.unwrap_or_else(|_| panic!("Config::load panicked on {name}"));
        if verdict.is_ok() {
            continue;
        }
        refused += 1;
        for bin in ["controller", "plant", "rehearse"] {
            let out = run(bin, fuzz_command(bin, &cfg, &dir.join(format!("out{i}"))));
            let err = String::from_utf8_lossy(&out.stderr);
            assert_eq!(out.status.code(), Some(2), "{bin} with {name}: {}\n{err}", out.status);
            assert!(!err.contains("panicked") && !err.contains("RUST_BACKTRACE"), "{bin} with {name}: {err}");
            assert!(err.contains("config") || err.contains("TOML") || err.contains('.'), "{bin} with {name}: no reason given: {err}");
        }
    }
    assert!(refused >= 40, "only {refused} inputs were invalid");
    // a missing or unreadable file is bad input too
    for bin in ["controller", "plant", "rehearse"] {
        let out = run(bin, fuzz_command(bin, &dir.join("does-not-exist.toml"), &dir.join("outx")));
        assert_eq!(out.status.code(), Some(2), "{bin}");
    }
}
