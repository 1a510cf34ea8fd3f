//! `controller campaign` through the real binary: its rows are `controller offline`'s for the
//! same case, the same seed gives the same file whatever the thread count, the paper's claim
//! holds inside the design polytope, and bad input is refused naming the option.

use std::path::Path;
use std::process::Output;

use testkit::{command, expect_success, read_json, run, Csv, TempDir};

fn campaign(out: &Path, args: &[&str]) -> Output {
    let mut c = command("controller");
    c.arg("campaign").arg("--out").arg(out).args(args);
    let o = run("controller campaign", c);
    expect_success("controller campaign", &o);
    o
}

fn cell<'a>(csv: &'a Csv, row: usize, name: &str) -> &'a str {
    &csv.rows[row][csv.col(name)]
}

fn num(csv: &Csv, row: usize, name: &str) -> f64 {
    cell(csv, row, name).parse().unwrap_or_else(|_| panic!("{name} = {:?}", cell(csv, row, name)))
}

/// The configuration `controller offline` needs for one row, built from the row's own cells.
fn offline_config(csv: &Csv, row: usize) -> String {
    let z0 = shared::config::Config::default().simulation.initial_state;
    let offsets = ["dx0", "dy0", "dphi0", "dv0", "domega0"].map(|c| num(csv, row, c));
    let z: Vec<String> = z0.iter().zip(offsets).map(|(a, d)| format!("{}", a + d)).collect();
    format!(
        "[simulation]\ninitial_state = [{}]\n[[simulation.cases]]\nmass_scale = {}\ninertia_scale = {}\n",
        z.join(", "),
        cell(csv, row, "effective_mass_scale"),
        cell(csv, row, "effective_inertia_scale")
    )
}

#[test]
fn every_row_is_what_offline_gives_for_that_case() {
    let dir = TempDir::new("campaign-offline");
    let out = dir.join("campaign");
    campaign(
        &out,
        &[
            "--runs", "10", "--seed", "11", "--quiet",
            "--mass-scale", "0.6..2.2", "--inertia-scale", "0.5..2",
            "--wheel-radius-scale", "0.95..1.05", "--half-axle-scale", "0.95..1.05",
            "--initial-perturbation", "0.3,0.3,0.2,0.1,0.1",
        ],
    );
    let csv = Csv::read(&out.join("campaign.csv"));
    assert_eq!(csv.rows.len(), 10);
    let worst: Vec<String> = read_json(&out.join("campaign.json"))["worst_cases"].as_array().unwrap().iter().map(|w| w["run"].to_string()).collect();
    // a few rows: the first, the worst (its trajectory is written) and one more
    let rows: Vec<usize> = vec![0, worst[0].parse().unwrap(), 7];
    for &row in &rows {
        assert_eq!(cell(&csv, row, "run"), row.to_string());
        let case_dir = dir.join(format!("offline{row}"));
        std::fs::create_dir_all(&case_dir).unwrap();
        let config = case_dir.join("case.toml");
        std::fs::write(&config, offline_config(&csv, row)).unwrap();
        let mut c = command("controller");
        c.args(["offline", "--solver", "ipm", "--config"]).arg(&config).arg("--out").arg(&case_dir);
        expect_success("controller offline", &run("controller offline", c));
        let summary = read_json(&case_dir.join("summary.json"));
        let s = &summary["cases"][0];
        let same = |col: &str, v: &serde_json::Value| {
            let ours = cell(&csv, row, col);
            let theirs = if v.is_null() { String::new() } else { shared::records::Float(v.as_f64().unwrap()).to_string() };
            assert_eq!(ours, theirs, "row {row} column {col}: campaign {ours:?} vs offline {theirs:?}");
        };
        same("settle_time_s", &s["settle_time_s"]);
        same("max_input_norm", &s["max_input_norm"]);
        same("final_position_error_m", &s["final_position_error_m"]);
        same("max_position_error_last_5s_m", &s["max_position_error_last_5s_m"]);
        same("infeasible_steps", &s["status_counts"]["infeasible"]);
        same("fallback_steps", &s["fallback_steps"]);
        same("no_gain_steps", &s["no_gain_steps"]);
        same("clamped_steps", &s["clamped_steps"]);
        let a = &s["assurance"];
        same("beta_hat", &a["beta"]["estimate"]);
        same("alpha_hat", &a["alpha"]["estimate"]);
        same("assurance_checked_steps", &a["checked_steps"]);
        same("outside_design_events", &a["outside_design_events"]);
        same("first_detection_step", &a["first_detection_step"]);
        let c = &s["status_counts"];
        let failed = ["budget_exceeded", "solver_failure", "verification_failed"].iter().map(|k| c[k].as_u64().unwrap()).sum::<u64>();
        assert_eq!(cell(&csv, row, "failed_steps"), failed.to_string());
        // the worst runs' trajectories are offline's, step for step
        let traj = out.join(format!("worst/run{row}/trajectory.csv"));
        if traj.exists() {
            let name = std::fs::read_dir(&case_dir).unwrap().flatten().find(|e| e.path().is_dir()).unwrap().path();
            let diff = testkit::compare_trajectories(&Csv::read(&traj), &Csv::read(&name.join("trajectory.csv")), 200, 0.0);
            assert_eq!(diff, Ok(0.0), "run {row}");
        } else {
            assert_ne!(row, rows[1], "the worst run's trajectory is written");
        }
    }
}

#[test]
fn same_seed_same_csv_whatever_the_threads() {
    let dir = TempDir::new("campaign-threads");
    let args = ["--runs", "24", "--noise-sigma", "0.01,0.01,0.005,0.01,0.01", "--input-delay", "0..2", "--initial-perturbation", "0.2,0.2,0.1,0,0"];
    let one = campaign(&dir.join("one"), &[&args[..], &["--seed", "5", "--threads", "1"]].concat());
    campaign(&dir.join("two"), &[&args[..], &["--seed", "5", "--threads", "2", "--quiet"]].concat());
    let a = std::fs::read(dir.join("one/campaign.csv")).unwrap();
    assert_eq!(a, std::fs::read(dir.join("two/campaign.csv")).unwrap(), "campaign.csv differs between 1 and 2 threads");
    // the options change it: another seed draws other cases and other noise
    campaign(&dir.join("other"), &[&args[..], &["--seed", "6", "--quiet"]].concat());
    assert_ne!(a, std::fs::read(dir.join("other/campaign.csv")).unwrap());
    // noise and delay reach the runs: without them the same cases give other figures
    campaign(&dir.join("clean"), &["--runs", "24", "--seed", "5", "--initial-perturbation", "0.2,0.2,0.1,0,0", "--quiet"]);
    let (noisy, clean) = (Csv::read(&dir.join("one/campaign.csv")), Csv::read(&dir.join("clean/campaign.csv")));
    assert_eq!(noisy.f64s("mass_scale"), clean.f64s("mass_scale"), "the case stream does not depend on noise or delay");
    assert_ne!(noisy.f64s("final_position_error_m"), clean.f64s("final_position_error_m"));
    assert!(noisy.f64s("input_delay_periods").contains(&2.0));
    // off a terminal: plain status lines; --quiet: none
    let err = String::from_utf8_lossy(&one.stderr);
    assert!(err.contains("24/24 runs"), "{err}");
    let solver = Csv::read(&dir.join("two/solver_times.csv"));
    assert_eq!(solver.rows.len(), 24);
    assert!(solver.f64s("solve_ms_p99").iter().all(|t| *t > 0.0));
}

#[test]
fn inside_the_design_polytope_every_run_settles_within_the_bound_and_outside_tracking_is_lost_somewhere() {
    let dir = TempDir::new("campaign-claim");
    let inside = dir.join("inside");
    campaign(&inside, &["--runs", "16", "--seed", "2", "--mass-scale", "1..1.5", "--inertia-scale", "1..1.5", "--quiet"]);
    let csv = Csv::read(&inside.join("campaign.csv"));
    let u_max = shared::config::Config::default().limits.u_max;
    for r in 0..csv.rows.len() {
        assert_eq!(cell(&csv, r, "inside_design_polytope"), "1", "row {r}");
        assert!(num(&csv, r, "settle_time_s") <= 12.0, "row {r}");
        assert!(num(&csv, r, "max_input_norm") <= u_max + 1e-9, "row {r}");
    }
    let s = read_json(&inside.join("campaign.json"));
    assert_eq!(s["schema_version"], 1);
    assert_eq!((s["inside"]["runs"].as_u64(), s["inside"]["settled"].as_u64()), (Some(16), Some(16)));
    assert_eq!(s["inside_claim_holds"], true);
    // a grid over and beyond the polytope: its corners are in the design, 0.5x is not
    let grid = dir.join("grid");
    campaign(&grid, &["--sampling", "grid", "--grid-points", "3", "--mass-scale", "0.5..1.5", "--inertia-scale", "0.5..1.5", "--quiet"]);
    let g = Csv::read(&grid.join("campaign.csv"));
    assert_eq!(g.rows.len(), 9);
    let inside_rows: Vec<usize> = (0..9).filter(|&r| cell(&g, r, "inside_design_polytope") == "1").collect();
    assert_eq!(inside_rows.len(), 4, "(1, 1), (1, 1.5), (1.5, 1), (1.5, 1.5)");
    assert!(inside_rows.iter().all(|&r| cell(&g, r, "settled") == "1"));
    let lost: Vec<usize> = (0..9).filter(|&r| cell(&g, r, "settled") == "0").collect();
    assert!(!lost.is_empty() && lost.iter().all(|r| !inside_rows.contains(r)), "lost {lost:?}");
    // the run-time assurance: no alarm inside; at half the mass (beta twice the design's
    // largest) it is raised, and its estimate is the plant's beta
    for r in 0..9 {
        assert!(num(&g, r, "assurance_checked_steps") > 0.0, "row {r} was never checked");
        let raised = num(&g, r, "outside_design_events") > 0.0;
        if inside_rows.contains(&r) {
            assert!(!raised, "row {r}: outside_design raised inside the design polytope");
        } else if num(&g, r, "effective_mass_scale") == 0.5 {
            assert!(raised && !cell(&g, r, "first_detection_step").is_empty(), "row {r}: half the mass not detected");
            let (beta, beta_hat) = (num(&g, r, "beta"), num(&g, r, "beta_hat"));
            assert!((beta_hat - beta).abs() < 0.05 * beta, "row {r}: beta_hat {beta_hat} vs beta {beta}");
        }
    }
    let s = read_json(&grid.join("campaign.json"));
    assert_eq!(s["inside"]["outside_design_detected"], 0);
    assert!(s["outside"]["outside_design_detected"].as_u64().unwrap() >= 3);
    assert!(s["outside"]["share_settled"].as_f64().unwrap() < 1.0);
    for f in ["margin_map.png", "settle_ecdf.png", "worst_position_error.png", "worst_xy.png"] {
        assert!(std::fs::metadata(grid.join(f)).unwrap().len() > 1000, "{f}");
    }
}

#[test]
fn bad_input_exits_2_naming_the_option() {
    let dir = TempDir::new("campaign-bad");
    let bad_config = dir.join("bad.toml");
    std::fs::write(&bad_config, "[robot]\nmass = 80.0\n").unwrap();
    let bad_config = bad_config.to_str().unwrap().to_string();
    testkit::assert_bad_input(&[
        ("controller", &["campaign", "--mass-scale", "2..1"], "--mass-scale"),
        ("controller", &["campaign", "--inertia-scale", "1..1"], "--inertia-scale"),
        ("controller", &["campaign", "--mass-scale", "-1..2"], "--mass-scale"),
        ("controller", &["campaign", "--wheel-radius-scale", "0"], "--wheel-radius-scale"),
        ("controller", &["campaign", "--runs", "100001"], "--runs"),
        ("controller", &["campaign", "--runs", "0"], "--runs"),
        ("controller", &["campaign", "--input-delay", "101"], "--input-delay"),
        ("controller", &["campaign", "--input-delay", "3..1"], "--input-delay"),
        ("controller", &["campaign", "--threads", "0"], "--threads"),
        ("controller", &["campaign", "--noise-sigma", "1,2"], "--noise-sigma"),
        ("controller", &["campaign", "--noise-sigma", "-1,0,0,0,0"], "--noise-sigma"),
        ("controller", &["campaign", "--sampling", "grid", "--grid-points", "1000"], "--grid-points"),
        ("controller", &["campaign", "--sampling", "grid", "--runs", "5"], "--runs"),
        ("controller", &["campaign", "--initial-perturbation", "500,0,0,0,0"], "--initial-perturbation"),
        ("controller", &["campaign", "--settle-by-s", "-1"], "--settle-by-s"),
        ("controller", &["campaign", "--no-such-option"], "--no-such-option"),
        ("controller", &["campaign", "--config", &bad_config], "--config"),
    ]);
}

/// The plant of paper eq. (2), written here anew from the paper (not `shared::model`):
/// x' = v cos phi, y' = v sin phi, phi' = omega, v' = beta u1, omega' = alpha u2, under
/// zero-order hold, classical RK4 with `n` substeps.
fn reference_plant_step(z: [f64; 5], u: [f64; 2], beta: f64, alpha: f64, period: f64, n: usize) -> [f64; 5] {
    let f = |s: [f64; 5]| [s[3] * s[2].cos(), s[3] * s[2].sin(), s[4], beta * u[0], alpha * u[1]];
    let add = |a: [f64; 5], b: [f64; 5], h: f64| std::array::from_fn::<f64, 5, _>(|i| a[i] + h * b[i]);
    let h = period / n as f64;
    let mut s = z;
    for _ in 0..n {
        let k1 = f(s);
        let k2 = f(add(s, k1, h / 2.0));
        let k3 = f(add(s, k2, h / 2.0));
        let k4 = f(add(s, k3, h));
        s = std::array::from_fn(|i| s[i] + h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]));
    }
    s
}

#[test]
fn the_worst_runs_agree_with_an_independent_closed_loop_reference() {
    // noise, delay and all four parameters varied: the written trajectories of the worst runs
    // are replayed through a separately written plant, and the row's figures recomputed
    let dir = TempDir::new("campaign-reference");
    let out = dir.join("c");
    campaign(
        &out,
        &[
            "--runs", "8", "--seed", "21", "--quiet", "--mass-scale", "0.5..2.5", "--inertia-scale", "0.5..2.5",
            "--wheel-radius-scale", "0.9..1.1", "--half-axle-scale", "0.9..1.1", "--input-delay", "0..2",
            "--noise-sigma", "0.005,0.005,0.002,0.005,0.005", "--initial-perturbation", "0.2,0.2,0.1,0,0",
        ],
    );
    let rows = Csv::read(&out.join("campaign.csv"));
    let nominal = shared::config::Config::default().robot;
    let worst = read_json(&out.join("campaign.json"))["worst_cases"].as_array().unwrap().iter().take(5).map(|w| w["run"].as_u64().unwrap() as usize).collect::<Vec<_>>();
    assert_eq!(worst.len(), 5);
    for run_index in worst {
        let traj = Csv::read(&out.join(format!("worst/run{run_index}/trajectory.csv")));
        let (sm, si, sr, sl) = (num(&rows, run_index, "mass_scale"), num(&rows, run_index, "inertia_scale"), num(&rows, run_index, "wheel_radius_scale"), num(&rows, run_index, "half_axle_scale"));
        let beta = 1.0 / (nominal.wheel_radius_m * sr * nominal.mass_kg * sm);
        let alpha = nominal.half_axle_m * sl / (nominal.wheel_radius_m * sr * nominal.inertia_kgm2 * si);
        let col = |name: &str| traj.f64s(name);
        let (t, x, y, phi, v, w, u1, u2) = (col("t"), col("x"), col("y"), col("phi"), col("v"), col("omega"), col("u1"), col("u2"));
        let (xd, yd) = (col("x_d"), col("y_d"));
        assert_eq!(t.len(), 200);
        // the plant: every next state from this state and the applied input
        for k in 0..t.len() - 1 {
            let next = reference_plant_step([x[k], y[k], phi[k], v[k], w[k]], [u1[k], u2[k]], beta, alpha, 0.1, 10);
            let got = [x[k + 1], y[k + 1], phi[k + 1], v[k + 1], w[k + 1]];
            for i in 0..5 {
                assert!((next[i] - got[i]).abs() < 1e-6, "run {run_index} step {k} state {i}: reference {} vs campaign {}", next[i], got[i]);
            }
        }
        // the row's figures from the trajectory, recomputed here
        let err: Vec<f64> = (0..t.len()).map(|k| ((x[k] - xd[k]).powi(2) + (y[k] - yd[k]).powi(2)).sqrt()).collect();
        let mut settle = None;
        for k in (0..t.len()).rev() {
            if err[k] < 0.05 { settle = Some(t[k]) } else { break }
        }
        let row_settle = cell(&rows, run_index, "settle_time_s");
        match settle {
            None => assert_eq!(row_settle, "", "run {run_index}"),
            Some(s) => assert!((s - row_settle.parse::<f64>().unwrap()).abs() < 1e-9, "run {run_index}: {s} vs {row_settle}"),
        }
        let max_u = (0..t.len()).map(|k| u1[k].hypot(u2[k])).fold(0.0, f64::max);
        assert!((max_u - num(&rows, run_index, "max_input_norm")).abs() < 1e-8, "run {run_index}");
        assert!((err[t.len() - 1] - num(&rows, run_index, "final_position_error_m")).abs() < 1e-8, "run {run_index}");
        assert!((err.iter().copied().fold(0.0, f64::max) - num(&rows, run_index, "max_position_error_m")).abs() < 1e-8, "run {run_index}");
        // the delay: no torque before the first command arrives
        let d = num(&rows, run_index, "input_delay_periods") as usize;
        assert!((0..d).all(|k| u1[k] == 0.0 && u2[k] == 0.0), "run {run_index}: torque before the delay");
    }
}
