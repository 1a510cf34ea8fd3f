//! The two-process loop with real `plant`, `controller run` and `rehearse` processes.
//!
//! Lockstep runs use the 1.25 x mass / inertia case for 2-5 s of simulated time (the clarabel
//! solve is ~90 ms per step) and are compared with one `controller offline` run of the same
//! case (computed once per test binary): the RHC law has no dependence on the duration, so a
//! shorter run must equal the offline run's first rows.

use std::path::Path;
use std::sync::OnceLock;
use std::time::Duration;

use testkit::{check_stats, command, compare_trajectories, expect_success, read_json, run, unique_prefix, wait_for_lines, Csv, Proc, TempDir};
use serde_json::Value;
use shared::contract::state_flags;
use runtime::ipc::IpcConfig;

const CASE: [&str; 4] = ["--mass-scale", "1.25", "--inertia-scale", "1.25"];
const REFERENCE_STEPS: usize = 50;
const U_MAX: f64 = 4.0;
/// Lockstep equality bound of the issue (the runs are bit-identical, and so are the CSVs).
const EQUAL_TOL: f64 = 1e-9;

struct Reference {
    trajectory: Csv,
    case: Value,
}

/// `controller offline --duration 5` of [`CASE`] with the default solver, once.
fn offline() -> &'static Reference {
    static REF: OnceLock<Reference> = OnceLock::new();
    REF.get_or_init(|| offline_with(&[]))
}

/// The same with the IPM (about 1 ms a step, clarabel about 90 ms): for the tests whose
/// property (start order, prefixes) does not depend on the solver.
fn offline_ipm() -> &'static Reference {
    static REF: OnceLock<Reference> = OnceLock::new();
    REF.get_or_init(|| offline_with(&["--solver", "ipm"]))
}

/// The same with the IPM solving ahead (`--gain-update ahead`).
fn offline_ahead() -> &'static Reference {
    static REF: OnceLock<Reference> = OnceLock::new();
    REF.get_or_init(|| offline_with(&["--solver", "ipm", "--gain-update", "ahead"]))
}

fn offline_with(args: &[&str]) -> Reference {
    let dir = TempDir::new("offline");
    let mut c = command("controller");
    c.args(["offline", "--duration", "5"]).args(args).args(CASE).arg("--out").arg(dir.path());
    expect_success("controller offline", &run("controller offline", c));
    let trajectory = Csv::read(&dir.join("m1.250_i1.250/trajectory.csv"));
    assert_eq!(trajectory.rows.len(), REFERENCE_STEPS);
    let case = read_json(&dir.join("summary.json"))["cases"][0].clone();
    Reference { trajectory, case }
}

/// A rehearse command writing to `dir` with a fresh prefix. Returns it and the prefix.
fn rehearse(dir: &TempDir, args: &[&str]) -> (std::process::Command, String) {
    let prefix = unique_prefix("rh");
    let mut c = command("rehearse");
    c.arg("--prefix").arg(&prefix).arg("--out").arg(dir.path()).args(args);
    (c, prefix)
}

/// No iceoryx2 file of the prefix is left in /dev/shm.
fn assert_no_leftovers(prefix: &str) {
    let tag = shared::contract::iceoryx2_prefix(prefix);
    let left: Vec<String> = std::fs::read_dir("/dev/shm")
        .map(|d| d.filter_map(|e| e.ok()).map(|e| e.file_name().to_string_lossy().into_owned()).filter(|n| n.starts_with(&tag)).collect())
        .unwrap_or_default();
    assert!(left.is_empty(), "iceoryx2 leftovers of {prefix}: {left:?}");
}

/// Checks a finished lockstep rehearsal against the offline run over `steps` rows.
fn check_lockstep_run(dir: &Path, prefix: &str, steps: usize) -> f64 {
    check_lockstep_against(offline(), dir, prefix, steps)
}

fn check_lockstep_against(reference: &Reference, dir: &Path, prefix: &str, steps: usize) -> f64 {
    let traj = Csv::read(&dir.join("trajectory.csv"));
    assert_eq!(traj.rows.len(), steps, "one row per answered state");
    let max = compare_trajectories(&traj, &reference.trajectory, steps, EQUAL_TOL).unwrap_or_else(|e| panic!("{}: {e}", dir.display()));

    let s = read_json(&dir.join("summary.json"));
    assert_eq!(s["mode"], "lockstep");
    assert_eq!(s["exit_codes"], serde_json::json!({"plant": 0, "controller": 0}));
    assert_eq!(s["late_torques"], 0);
    assert_eq!(s["hold_steps"], 0);
    assert_eq!(s["rejected_torques"], 0);
    assert_eq!(s["steps"], steps);
    assert_eq!(s["prefix"], prefix);
    for cause in ["budget_exceeded", "solver_failure", "infeasible", "verification_failed", "no_gain"] {
        assert_eq!(s["deadline_misses"][cause], 0, "{cause}");
    }
    // the plant answered and integrated every step, and saw no foreign answers
    assert_eq!(s["plant_answered"], steps);
    assert_eq!(s["stale_torques"], 0);
    assert_eq!(s["plant_final_answered"], true);
    // one plant run seen by the controller: nothing from another run leaked in
    let ctl = read_json(&dir.join("controller/summary.json"));
    assert_eq!(ctl["plant_runs_seen"], 1);

    // the plant's own record holds the same states, exactly as published
    let plant = Csv::read(&dir.join("plant/plant.csv"));
    assert_eq!(plant.rows.len(), steps + 1, "{steps} periods + the final sample");
    for col in ["x", "y", "phi", "v", "omega"] {
        let (a, b) = (plant.f64s(col), traj.f64s(col));
        for k in 0..steps {
            assert!((a[k] - b[k]).abs() <= 5e-10, "plant.csv {col}[{k}] {} vs trajectory {}", a[k], b[k]);
        }
    }
    // both records carry the state's monotonic stamps (one host, one clock): the controller
    // received each state after the plant published it, and in the order published
    let stamp = |csv: &Csv, col: &str, k: usize| -> u64 { csv.rows[k][csv.col(col)].parse().unwrap_or_else(|e| panic!("{col}[{k}]: {e}")) };
    for k in 0..steps {
        let (sent, received) = (stamp(&plant, "state_mono_ns", k), stamp(&traj, "state_recv_mono_ns", k));
        assert!(received >= sent && received - sent < 60_000_000_000, "state {k}: sent {sent} ns, received {received} ns");
        if k > 0 {
            assert!(sent > stamp(&plant, "state_mono_ns", k - 1) && received > stamp(&traj, "state_recv_mono_ns", k - 1), "state {k}: stamps not increasing");
        }
    }
    let (torque, flags) = (plant.col("torque"), plant.col("flags"));
    for (k, r) in plant.rows.iter().enumerate() {
        let f: u32 = r[flags].parse().unwrap();
        assert!(f & state_flags::LOCKSTEP != 0);
        if k < steps {
            assert_eq!(r[torque], "ok", "row {k}");
        } else {
            assert_eq!(r[torque], "final");
            assert!(f & state_flags::FINAL != 0);
        }
    }
    assert_no_leftovers(prefix);
    max
}

#[test]
fn lockstep_trajectory_equals_the_offline_simulation() {
    let reference = offline();
    let dir = TempDir::new("lockstep");
    let (mut c, prefix) = rehearse(&dir, &["--duration", "5"]);
    c.args(CASE);
    let out = run("rehearse", c);
    expect_success("rehearse", &out);
    let max = check_lockstep_run(dir.path(), &prefix, REFERENCE_STEPS);
    eprintln!("lockstep vs offline: max |difference| over all numeric columns = {max:e}");

    // the summary carries offline's tracking keys with the same values
    let s = read_json(&dir.join("summary.json"));
    for (k, v) in reference.case.as_object().unwrap() {
        assert!(s.get(k).is_some(), "summary.json lacks offline key {k}");
        if k != "solve_time_ms" {
            assert_eq!(&s[k], v, "tracking key {k}");
        }
    }
    // the timing report: lockstep has solve, step and round trip, one sample per step
    let t = read_json(&dir.join("timing.json"));
    for name in ["solve_us", "step_us", "round_trip_us"] {
        check_stats(name, &t[name], REFERENCE_STEPS as u64);
        assert!(dir.join(format!("{name}.hist.txt")).is_file());
        for png in [format!("{name}_hist.png"), format!("{name}_series.png"), format!("{name}_percentile.png")] {
            let len = std::fs::metadata(dir.join(&png)).map(|m| m.len()).unwrap_or(0);
            assert!(len > 1000, "{png}: {len} bytes");
        }
        check_hgrm(&dir.join(format!("{name}.hgrm")), &t[name]);
        // 50 samples do not support p99.9, and the timing entry says so
        assert_eq!(t[name]["p999_supported"], false, "{name}");
        assert_eq!(t[name]["p99_supported"], false, "{name}: 50 samples do not support p99 either");
    }
    // the final sample's acknowledgement is no round trip: its row has none, the others all do
    let plant = Csv::read(&dir.join("plant/plant.csv"));
    let rt = plant.col("round_trip_us");
    let (last, rows) = plant.rows.split_last().unwrap();
    assert_eq!(last[plant.col("torque")], "final");
    assert_eq!(last[rt], "", "the final row's round trip");
    let min = t["round_trip_us"]["min"].as_f64().unwrap();
    for r in rows {
        assert!(r[rt].parse::<f64>().unwrap() >= min, "{r:?}");
    }
    assert!(t.get("wakeup_jitter_us").is_none() && t.get("period_us").is_none());
    // the one-screen report marks the unsupported p99 and p99.9 (n = 50) and says why
    let stdout = String::from_utf8_lossy(&out.stdout);
    let rt_row = stdout.lines().find(|l| l.trim_start().starts_with("round_trip_us")).expect("a round_trip_us row");
    assert_eq!(rt_row.matches('*').count(), 2, "p99 and p99.9 marked: {rt_row}");
    assert!(stdout.contains("* not supported (p99 by n < 100, p99.9 by n < 1000"), "{stdout}");
    // the round trip contains the controller's step, which contains the solve
    assert!(t["round_trip_us"]["min"].as_f64() >= t["step_us"]["min"].as_f64());
    // the report went to stdout
    assert!(stdout.contains("round_trip_us") && stdout.contains("deadline"), "{stdout}");
    // after warm-up the plant allocated only iceoryx2's one allocation per publish
    let hot = &s["plant_hot_path"];
    assert!(hot["publishes"].as_u64().unwrap() > 0);
    assert_eq!(hot["allocations"], hot["publishes"], "{hot}");
}

#[test]
fn lockstep_solving_ahead_equals_the_offline_simulation() {
    // the law solves after each answer; lockstep runs the same calls in the same order
    let reference = offline_ahead();
    let dir = TempDir::new("lockstep-ahead");
    let (mut c, prefix) = rehearse(&dir, &["--solver", "ipm", "--gain-update", "ahead", "--duration", "3", "--no-plots"]);
    c.args(CASE);
    expect_success("rehearse", &run("rehearse", c));
    let steps = 30;
    check_lockstep_against(reference, dir.path(), &prefix, steps);
    // both of the law's paths were taken (the 1.25 x plant is mispredicted now and then), and
    // in the same steps as off line
    let (traj, offline) = (Csv::read(&dir.join("trajectory.csv")), &reference.trajectory);
    let gains = |csv: &Csv| csv.rows.iter().take(steps).map(|r| r[csv.col("gain")].clone()).collect::<Vec<_>>();
    let lockstep = gains(&traj);
    assert_eq!(lockstep, gains(offline));
    assert!(lockstep.iter().any(|g| g == "ahead") && lockstep.iter().any(|g| g == "fresh"), "{lockstep:?}");
    let s = read_json(&dir.join("summary.json"));
    assert_eq!(s["gain_update"], "ahead");
}

/// `file` is HdrHistogram's percentile table of the timing entry `stats`: it counts every
/// sample, ends at the max, and each percentile of `stats` lies between the table's lines
/// either side of it.
fn check_hgrm(file: &Path, stats: &Value) {
    let text = std::fs::read_to_string(file).unwrap_or_else(|e| panic!("{}: {e}", file.display()));
    let table = shared::timing::parse_hgrm(&text);
    let n = stats["n"].as_u64().unwrap();
    assert_eq!(table.total_count, n, "{}: {text}", file.display());
    let last = table.rows.last().unwrap_or_else(|| panic!("{}: no lines", file.display()));
    assert_eq!((last.1, last.2), (1.0, n), "{text}");
    assert!((last.0 - stats["max"].as_f64().unwrap()).abs() < 1e-3, "{text}");
    for (key, p) in [("p50", 0.5), ("p90", 0.9), ("p99", 0.99), ("p999", 0.999)] {
        let v = stats[key].as_f64().unwrap();
        let above = table.rows.iter().find(|r| r.1 >= p).unwrap().0;
        let below = table.rows.iter().rev().find(|r| r.1 < p).map_or(0.0, |r| r.0);
        assert!(below - 1e-3 <= v && v <= above + 1e-3, "{key} {v} outside [{below}, {above}] of {}", file.display());
    }
}

#[test]
fn start_order_does_not_matter() {
    let reference = offline_ipm();
    let steps = 20;
    let runs: Vec<_> = ["plant-first", "controller-first"]
        .into_iter()
        .map(|order| {
            let dir = TempDir::new(order);
            let (mut c, prefix) = rehearse(&dir, &["--solver", "ipm", "--duration", "2", "--no-plots", "--start", order, "--start-delay-ms", "800"]);
            c.args(CASE);
            (order, dir, prefix, Proc::spawn(order, c))
        })
        .collect();
    for (order, dir, prefix, p) in runs {
        let out = p.finish();
        expect_success(order, &out);
        check_lockstep_against(reference, dir.path(), &prefix, steps);
    }
}

#[test]
fn parallel_runs_with_different_prefixes_do_not_interfere() {
    let reference = offline_ipm();
    let steps = 30;
    // started together; each must equal the offline run and see only its own peer
    let runs: Vec<_> = (0..2)
        .map(|i| {
            let dir = TempDir::new("par");
            let (mut c, prefix) = rehearse(&dir, &["--solver", "ipm", "--duration", "3", "--no-plots"]);
            c.args(CASE);
            (dir, prefix, Proc::spawn(&format!("rehearse #{i}"), c))
        })
        .collect();
    let prefixes: Vec<&String> = runs.iter().map(|r| &r.1).collect();
    assert_ne!(prefixes[0], prefixes[1]);
    for (dir, prefix, p) in runs {
        let out = p.finish();
        expect_success("rehearse", &out);
        check_lockstep_against(reference, dir.path(), &prefix, steps);
    }
}

#[test]
fn realtime_at_time_scale_10_converges_and_reports_timing() {
    let dir = TempDir::new("realtime");
    // the IPM (about 1 ms a solve): with clarabel's ~100 ms, a loaded machine made the async
    // gains 30 periods old and the tracking assertion below a measure of the load
    let (mut c, prefix) = rehearse(&dir, &["--mode", "realtime", "--time-scale", "10", "--solver", "ipm"]);
    c.args(CASE);
    let out = run("rehearse", c);
    expect_success("rehearse realtime", &out);
    let s = read_json(&dir.join("summary.json"));
    let t = read_json(&dir.join("timing.json"));
    assert_eq!(s["mode"], "realtime");
    assert_eq!(s["time_scale"], 10.0);
    assert_eq!(s["gain_update"], "async");
    let steps = s["plant_periods_integrated"].as_u64().unwrap();
    assert_eq!(steps, 200);
    let n = |k: &str| s[k].as_u64().unwrap_or_else(|| panic!("{k} missing"));
    let (answered, late, held, rejected, skipped) = (n("plant_answered"), n("late_torques"), n("hold_steps"), n("rejected_torques"), n("skipped_periods"));
    // every period was answered, held or skipped; a hold is a late or rejected answer
    assert_eq!(answered + held + skipped, steps);
    assert_eq!(held, late + rejected);
    assert_eq!(rejected, 0);
    // the controller answered at most the published periods (a state superseded while it was
    // descheduled is never answered), and at least what the plant received in time
    let ctl_answered = n("answered");
    assert!(ctl_answered <= steps - skipped && ctl_answered >= answered, "{ctl_answered}");

    // the five figures, with sane values and the right counts
    // async: solve_us holds the solves that completed (one per step that picked one up)
    let solves = t["solve_us"]["n"].as_u64().unwrap();
    assert!(solves >= 1 && solves <= ctl_answered, "{solves} solves for {ctl_answered} steps");
    check_stats("solve_us", &t["solve_us"], solves);
    check_stats("step_us", &t["step_us"], ctl_answered);
    // the per-step series is not cut to the (fewer) completed solves
    let series = Csv::read(&dir.join("controller/series.csv"));
    assert_eq!(series.rows.len() as u64, ctl_answered, "one series.csv row per answered step");
    assert_eq!(series.rows.iter().filter(|r| !r[series.col("solve_us")].is_empty()).count() as u64, solves);
    // each step's state arrival, increasing, and the same stamps as trajectory.csv's rows
    let stamps = series.f64s("state_recv_mono_ns");
    assert!(stamps.windows(2).all(|w| w[0] < w[1]), "series.csv stamps not increasing");
    let traj = Csv::read(&dir.join("controller/trajectory.csv"));
    assert_eq!(stamps, traj.f64s("state_recv_mono_ns"), "series.csv and trajectory.csv stamp the same steps");
    check_stats("round_trip_us", &t["round_trip_us"], answered);
    check_stats("wakeup_jitter_us", &t["wakeup_jitter_us"], steps - skipped);
    check_stats("period_us", &t["period_us"], steps - skipped - 1);
    assert!((t["wall_period_us"].as_f64().unwrap() - 10_000.0).abs() < 1e-6);
    // the controller was told the time scale, and the plant's stamps agree: the answer
    // windows are placed on 10 ms periods
    let period = read_json(&dir.join("controller/summary.json"))["plant_period_ms"].as_f64().unwrap();
    assert!((period - 10.0).abs() < 0.01, "{period} ms");
    for name in ["solve_us", "step_us", "round_trip_us", "wakeup_jitter_us", "period_us"] {
        assert!(dir.join(format!("{name}.hist.txt")).is_file(), "{name}.hist.txt");
        assert!(dir.join(format!("{name}_hist.png")).is_file(), "{name}_hist.png");
        assert!(dir.join(format!("{name}_percentile.png")).is_file(), "{name}_percentile.png");
        check_hgrm(&dir.join(format!("{name}.hgrm")), &t[name]);
    }
    // async gain update: the step answers without waiting for the solver
    assert!(t["step_us"]["p50"].as_f64() < t["solve_us"]["max"].as_f64());

    // it tracks: the settle threshold (5 cm) is met at the end and the input stayed bounded
    let err = s["final_position_error_m"].as_f64().unwrap();
    assert!(err < 0.05, "final position error {err} m");
    assert!(s["max_input_norm"].as_f64().unwrap() <= U_MAX + 1e-9);
    assert_no_leftovers(&prefix);
}

#[test]
fn a_tiny_solve_budget_is_reported_as_misses_and_still_tracks_with_the_fallback_gain() {
    // With 1 ms clarabel never finishes a step's solve: every step misses its budget and
    // answers on time with the last accepted gain, here the start-up gain solved for the
    // configured z(0). Misses are counted by cause, the torque goes out every step within the
    // bound, the robot still tracks, and both processes exit 0.
    let dir = TempDir::new("budget");
    let (mut c, prefix) = rehearse(&dir, &["--solve-budget-ms", "1", "--no-plots"]);
    c.args(CASE);
    let out = run("rehearse", c);
    expect_success("rehearse --solve-budget-ms 1", &out);
    let s = read_json(&dir.join("summary.json"));
    assert_eq!(s["exit_codes"], serde_json::json!({"plant": 0, "controller": 0}));
    assert_eq!(s["solve_budget_ms"], 1.0);
    let misses = &s["deadline_misses"];
    let steps = s["steps"].as_u64().unwrap();
    assert_eq!(steps, 200);
    assert_eq!(misses["budget_exceeded"].as_u64().unwrap(), steps, "{misses}");
    assert_eq!(misses["no_gain"], 0, "the start-up gain exists: {misses}");
    assert_eq!(s["longest_miss_streak"].as_u64().unwrap(), steps);
    assert_eq!(s["fallback_steps"].as_u64().unwrap(), steps);
    assert_eq!(s["plant_answered"], 200, "every step answered");
    assert_eq!(s["rejected_torques"], 0);
    // it tracks on the fallback gain alone
    assert!(s["final_position_error_m"].as_f64().unwrap() < 0.05, "{s}");
    assert!(s["settle_time_s"].as_f64().is_some(), "{s}");
    let traj = Csv::read(&dir.join("trajectory.csv"));
    let (u1, u2) = (traj.f64s("u1"), traj.f64s("u2"));
    for k in 0..traj.rows.len() {
        assert!(u1[k].hypot(u2[k]) <= U_MAX + 1e-9, "row {k}: ||u|| = {}", u1[k].hypot(u2[k]));
    }
    let (status, gain) = (traj.col("status"), traj.col("gain"));
    assert!(traj.rows.iter().all(|r| r[status] == "budget_exceeded" && r[gain] == "fallback"));
    // the plant saw the verdicts: budget exceeded with the fallback bit, never "on time"
    let plant = Csv::read(&dir.join("plant/plant.csv"));
    let v = plant.col("verdict");
    assert!(plant.rows[..200].iter().all(|r| r[v] != "0"), "a step claimed on time");
    assert_no_leftovers(&prefix);
}

#[test]
fn ctrl_c_stops_both_processes_with_their_outputs_written() {
    let dir = TempDir::new("sigint");
    let (c, prefix) = rehearse(&dir, &["--no-plots"]); // 200 steps: far longer than we wait
    let p = Proc::spawn("rehearse", c);
    // wait until the loop runs (a few answered steps), then Ctrl-C the launcher
    let csv = dir.join("controller/trajectory.csv");
    wait_for_lines(&csv, 4, Duration::from_secs(120));
    p.signal(libc::SIGINT);
    let out = p.finish();
    assert_eq!(out.status.code(), Some(130), "stderr:\n{}", String::from_utf8_lossy(&out.stderr));
    let s = read_json(&dir.join("summary.json"));
    assert_eq!(s["exit_codes"], serde_json::json!({"plant": 130, "controller": 130}));
    assert_eq!(s["outcomes"], serde_json::json!({"plant": "interrupted", "controller": "interrupted"}));
    // what was written is complete and consistent
    let traj = Csv::read(&dir.join("trajectory.csv"));
    let answered = s["answered"].as_u64().unwrap() as usize;
    assert!((3..200).contains(&answered), "{answered}");
    assert_eq!(traj.rows.len(), answered);
    let plant = Csv::read(&dir.join("plant/plant.csv"));
    let torque = plant.col("torque");
    let ok = plant.rows.iter().filter(|r| r[torque] == "ok").count();
    // the controller may have answered the sample the plant stopped waiting for
    assert!(answered == ok || answered == ok + 1, "controller answered {answered}, plant applied {ok}");
    let last = plant.rows.last().unwrap();
    assert!(last[torque] == "final" || last[torque] == "final_missing", "{last:?}");
    for f in ["controller/summary.json", "plant/summary.json", "timing.json"] {
        read_json(&dir.join(f));
    }
    assert_no_leftovers(&prefix);
}

#[test]
fn bad_input_exits_2_naming_the_field() {
    let cases: [(&str, &[&str], &str); 16] = [
        // a true plant's scales: the configuration's plausible range, named as the option
        ("plant", &["--mass-scale", "1e-320"], "--mass-scale"),
        ("controller", &["offline", "--mass-scale", "0"], "--mass-scale"),
        ("rehearse", &["--inertia-scale", "5000"], "--inertia-scale"),
        ("rehearse", &["--time-scale", "0"], "--time-scale"),
        // below 1e-3 a period's schedule and the timeouts derived from it leave their ranges
        ("rehearse", &["--mode", "realtime", "--time-scale", "1e-7"], "--time-scale"),
        ("plant", &["--mode", "realtime", "--time-scale", "5e-12"], "--time-scale"),
        ("controller", &["offline", "--gain-update", "async", "--time-scale", "1e-300"], "--time-scale"),
        ("rehearse", &["--duration", "-1"], "--duration"),
        ("rehearse", &["--prefix", "a/b"], "prefix"),
        ("plant", &["--mass-scale", "-1"], "--mass-scale"),
        ("plant", &["--time-scale", "inf"], "--time-scale"),
        ("plant", &["--prefix", "no spaces"], "--prefix"),
        ("plant", &["--config", "/nonexistent/x.toml"], "--config"),
        // rehearse's own names for the processes' --cpu, and --duration for too many steps
        ("rehearse", &["--plant-cpu", "4096"], "--plant-cpu"),
        ("rehearse", &["--controller-cpu", "4096"], "--controller-cpu"),
        ("rehearse", &["--duration", "1e8"], "--duration"),
    ];
    testkit::assert_bad_input(&cases);
    // a garbage configuration file
    let dir = TempDir::new("badcfg");
    let cfg = dir.join("bad.toml");
    std::fs::write(&cfg, "[simulation]\nperiod_s = -0.1\n").unwrap();
    let mut c = command("plant");
    c.arg("--config").arg(&cfg).arg("--out").arg(dir.path());
    let out = run("plant", c);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("simulation.period_s"));
}

#[test]
fn a_plant_without_controller_gives_up_with_exit_3() {
    let dir = TempDir::new("alone");
    let prefix = unique_prefix("alone");
    let mut c = command("plant");
    c.args(["--prefix", &prefix, "--controller-timeout-s", "0.3"]).arg("--out").arg(dir.path());
    let out = run("plant", c);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(3), "{err}");
    assert!(err.contains("controller did not appear within 0.3 s"), "{err}");
    let s = read_json(&dir.join("summary.json"));
    assert_eq!(s["outcome"], "controller_absent");
    assert_eq!(s["exit_code"], 3);
    assert_eq!(s["published"], 0);
    let _ = IpcConfig::new(&prefix).unwrap().remove_leftovers();
    assert_no_leftovers(&prefix);
}

/// A standalone `controller run` told the wrong time scale (the default 1, a 100 ms period)
/// against a realtime plant at 10 ms: it measures the plant's period from its stamps, says so
/// once, and places the answer windows with the measured one.
#[test]
fn a_plant_running_at_another_rate_than_the_time_scale_says_is_measured_and_followed() {
    let dir = TempDir::new("period");
    let prefix = unique_prefix("per");
    let mut c = command("controller");
    c.args(["run", "--solver", "ipm", "--prefix", &prefix, "--plant-timeout-s", "30", "--out"]).arg(dir.join("controller"));
    let controller = Proc::spawn("controller run", c);
    let mut p = command("plant");
    // 100 periods of 10 ms
    p.args(["--mode", "realtime", "--time-scale", "10", "--duration", "10", "--prefix", &prefix, "--out"]).arg(dir.join("plant"));
    expect_success("plant", &Proc::spawn("plant", p).finish());
    let out = controller.finish();
    expect_success("controller run", &out);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(stderr.matches("the plant's period is").count(), 1, "said once: {stderr}");
    assert!(stderr.contains("not the 100.000 ms of --time-scale 1"), "{stderr}");
    // the default budget follows: 0.9 of the measured period (9.99x ms, the stamps' delays)
    let said_budget: f64 = stderr
        .split("default solve budget now ")
        .nth(1)
        .and_then(|rest| rest.split_whitespace().next())
        .and_then(|ms| ms.parse().ok())
        .unwrap_or_else(|| panic!("no new budget said: {stderr}"));
    assert!((said_budget - 9.0).abs() < 0.09, "said budget {said_budget} ms: {stderr}");
    let s = read_json(&dir.join("controller/summary.json"));
    let measured = s["plant_period_ms"].as_f64().unwrap();
    assert!((measured - 10.0).abs() < 0.1, "measured {measured} ms");
    assert!(s.to_string().contains("plant_period_mismatch"), "{s}");
    // the budget of the end is the measured period's share (0.9 T)
    let budget = s["solve_budget_ms"].as_f64().unwrap();
    assert!((budget - 9.0).abs() < 0.1, "budget {budget} ms");
    assert_no_leftovers(&prefix);
}
