//! The run-time assurance (docs/assurance.md) on real processes: `controller offline`, and
//! `plant` + `controller run` over iceoryx2 (lockstep and realtime, with measurement noise).
//!
//! Inside the design polytope (the paper's three cases) no `outside_design` event may fire;
//! outside it (mass or inertia at 2x and 0.5x) the event must fire within
//! [`DETECTION_STEPS`] steps with the estimate within its stated uncertainty of the truth.

use std::path::Path;
use std::time::Duration;

use serde_json::Value;
use testkit::{command, expect_exit, expect_success, read_json, run, unique_prefix, Csv, Proc, TempDir};

/// Documented detection bound (docs/assurance.md): the estimates are judged from
/// `assurance.min_samples` = 10 effective samples on, which forgetting 0.98 reaches at the
/// 11th transition; measured: step 12 in every outside case, with or without noise.
const DETECTION_STEPS: u64 = 20;
/// The measurement noise of the tests: 1 mm, 1 mm, 1 mrad, 1 mm/s, 1 mrad/s.
const NOISE: &str = "0.001,0.001,0.001,0.001,0.001";
const BETA_NOMINAL: f64 = 1.0 / (0.075 * 80.0);
const ALPHA_NOMINAL: f64 = 0.325 / (0.075 * 2.0);

fn assurance_of(case: &Value) -> &Value {
    let a = &case["assurance"];
    assert!(a.is_object(), "no assurance object in {case}");
    assert_eq!(a["enabled"], true);
    a
}

fn no_event(what: &str, a: &Value) {
    assert_eq!(a["outside_design_events"], 0, "{what}: {a}");
    assert!(a["first_detection_step"].is_null(), "{what}: {a}");
    assert!(a["judged_steps"].as_u64().unwrap() > 10, "{what}: the decrease was judged: {a}");
}

/// The estimate of `gain` ("beta" or "alpha") is within `sigmas` of `truth` (plus rounding).
fn estimate_near(what: &str, a: &Value, gain: &str, truth: f64, sigmas: f64) {
    let g = &a[gain];
    let (v, s) = (g["estimate"].as_f64().unwrap(), g["sigma"].as_f64().unwrap());
    assert!((v - truth).abs() <= sigmas * s + 1e-9 * truth, "{what}: {gain} = {v} +- {s}, true {truth}");
}

fn detected(what: &str, a: &Value, cause: &str) -> u64 {
    assert!(a["outside_design_events"].as_u64().unwrap() >= 1, "{what}: not detected: {a}");
    assert_eq!(a["first_detection_cause"], cause, "{what}: {a}");
    let step = a["first_detection_step"].as_u64().unwrap();
    assert!(step <= DETECTION_STEPS, "{what}: detected at step {step}: {a}");
    step
}

#[test]
fn offline_paper_cases_stay_inside_and_the_estimates_are_the_true_gains() {
    let dir = TempDir::new("as-off");
    let mut c = command("controller");
    c.args(["offline", "--solver", "ipm", "--out"]).arg(dir.path());
    expect_success("controller offline", &run("controller offline", c));
    let summary = read_json(&dir.join("summary.json"));
    for case in summary["cases"].as_array().unwrap() {
        let scale = case["mass_scale"].as_f64().unwrap();
        let what = format!("mass x{scale}");
        let a = assurance_of(case);
        no_event(&what, a);
        assert_eq!(a["checked_steps"], 199, "{what}: every transition has a certificate");
        estimate_near(&what, a, "beta", BETA_NOMINAL / scale, 4.0);
        estimate_near(&what, a, "alpha", ALPHA_NOMINAL / case["inertia_scale"].as_f64().unwrap(), 4.0);
        // fresh solves: e' Q^-1 e <= 1 (LMI 13) up to solver accuracy at the median
        assert!(a["ellipsoid"]["p50"].as_f64().unwrap() <= 1.001, "{what}: {a}");
        let csv = Csv::read(&dir.join(format!("m{scale:.3}_i{scale:.3}/trajectory.csv")));
        assert_eq!(csv.rows.len(), 200);
        let outside = csv.f64s("outside_design");
        assert!(outside.iter().all(|&v| v == 0.0));
        // the existing columns keep their place
        assert_eq!(csv.col("t"), 0);
        assert_eq!(csv.col("gain_age"), 26);
    }
    assert!(dir.join("assurance.png").is_file() && dir.join("mass_estimate.png").is_file());
}

#[test]
fn offline_cases_outside_the_polytope_are_detected_with_the_true_estimate() {
    let dir = TempDir::new("as-out");
    let config = dir.join("outside.toml");
    std::fs::write(
        &config,
        "[simulation]\ncases = [ { mass_scale = 2.0, inertia_scale = 1.0 }, { mass_scale = 0.5, inertia_scale = 1.0 }, \
         { mass_scale = 1.0, inertia_scale = 2.0 }, { mass_scale = 1.0, inertia_scale = 0.5 } ]\n",
    )
    .unwrap();
    let mut c = command("controller");
    c.args(["offline", "--solver", "ipm", "--config"]).arg(&config).arg("--out").arg(dir.path());
    expect_success("controller offline", &run("controller offline", c));
    let summary = read_json(&dir.join("summary.json"));
    for case in summary["cases"].as_array().unwrap() {
        let (m, i) = (case["mass_scale"].as_f64().unwrap(), case["inertia_scale"].as_f64().unwrap());
        let what = format!("mass x{m}, inertia x{i}");
        let a = assurance_of(case);
        detected(&what, a, if m != 1.0 { "beta" } else { "alpha" });
        estimate_near(&what, a, "beta", BETA_NOMINAL / m, 4.0);
        estimate_near(&what, a, "alpha", ALPHA_NOMINAL / i, 4.0);
    }
}

/// `plant` and `controller run` on one prefix; returns (plant output dir, controller output
/// dir, controller exit code).
fn two_process(dir: &TempDir, plant_args: &[&str], controller_args: &[&str]) -> (std::path::PathBuf, std::path::PathBuf, i32) {
    let prefix = unique_prefix("as");
    let (pdir, cdir) = (dir.join("plant"), dir.join("controller"));
    let mut c = command("controller");
    c.args(["run", "--solver", "ipm", "--prefix", &prefix, "--plant-timeout-s", "30", "--out"]).arg(&cdir).args(controller_args);
    let controller = Proc::spawn("controller run", c);
    let mut p = command("plant");
    p.args(["--prefix", &prefix, "--out"]).arg(&pdir).args(plant_args);
    let plant = Proc::spawn("plant", p);
    let cout = controller.finish();
    let pout = plant.finish();
    let code = cout.status.code().unwrap_or(-1);
    assert!(pout.status.code().is_some(), "plant: {pout:?}");
    (pdir, cdir, code)
}

fn controller_assurance(cdir: &Path) -> Value {
    read_json(&cdir.join("summary.json"))["tracking"]["assurance"].clone()
}

#[test]
fn lockstep_with_measurement_noise_inside_raises_nothing_outside_is_detected() {
    for (m, i) in [(1.0, 1.0), (1.5, 1.5), (2.0, 1.0), (1.0, 0.5)] {
        let dir = TempDir::new("as-noise");
        let (ms, is) = (m.to_string(), i.to_string());
        let (_, cdir, code) = two_process(
            &dir,
            &["--mass-scale", &ms, "--inertia-scale", &is, "--state-noise", NOISE, "--noise-seed", "7"],
            &[],
        );
        assert_eq!(code, 0, "controller exit code, case {m} / {i}");
        let a = controller_assurance(&cdir);
        let what = format!("noise, mass x{m}, inertia x{i}");
        if (1.0..=1.5).contains(&m) && (1.0..=1.5).contains(&i) {
            no_event(&what, &a);
        } else {
            detected(&what, &a, if m != 1.0 { "beta" } else { "alpha" });
        }
        estimate_near(&what, &a, "beta", BETA_NOMINAL / m, 4.0);
        estimate_near(&what, &a, "alpha", ALPHA_NOMINAL / i, 4.0);
        let csv = Csv::read(&cdir.join("trajectory.csv"));
        assert_eq!(csv.rows.len(), 200, "{what}");
    }
}

#[test]
fn on_outside_design_exit_ends_the_controller_with_code_5_and_safe_state_commands_the_plant() {
    let dir = TempDir::new("as-exit");
    let (_, cdir, code) = two_process(&dir, &["--mass-scale", "2", "--controller-timeout-s", "1"], &["--on-outside-design", "exit"]);
    assert_eq!(code, 5, "exit code of --on-outside-design exit");
    let s = read_json(&cdir.join("summary.json"));
    assert_eq!(s["outcome"], "outside_design");
    let step = detected("exit", &s["tracking"]["assurance"], "beta");
    assert_eq!(s["answered"].as_u64().unwrap(), step + 1, "it answered the detecting sample, then stopped");

    let dir = TempDir::new("as-safe");
    let (pdir, cdir, code) = two_process(&dir, &["--mass-scale", "2"], &["--on-outside-design", "safe-state"]);
    assert_eq!(code, 0);
    let s = read_json(&cdir.join("summary.json"));
    let step = detected("safe-state", &s["tracking"]["assurance"], "beta");
    assert_eq!(s["safe_state_commands"].as_u64().unwrap(), 200 - step, "every answer from the detection on: {s}");
    // From the detection on the record shows the safe command the plant applied, and after
    // the detecting step the law no longer runs: no solve holds up the safe command.
    let traj = Csv::read(&cdir.join("trajectory.csv"));
    let plant = Csv::read(&pdir.join("plant.csv"));
    assert_eq!(traj.rows.len(), 200);
    let (gain, status, iters, solve, gamma) = (traj.col("gain"), traj.col("status"), traj.col("iterations"), traj.col("solve_us"), traj.col("gamma"));
    let (u1, u2, pu1, pu2, pseq, pverdict) = (traj.col("u1"), traj.col("u2"), plant.col("u1"), plant.col("u2"), plant.col("seq"), plant.col("verdict_name"));
    let clamped = traj.col("clamped");
    let mut at_bound = 0;
    for (k, r) in traj.rows.iter().enumerate() {
        let latched = k as u64 > step;
        assert_eq!(r[gain] == "safe_state", k as u64 >= step, "row {k}: {r:?}");
        assert_eq!(r[status] == "not_solved", latched, "row {k}: {r:?}");
        if latched {
            assert!(r[iters] == "0" && r[solve] == "0" && r[gamma].is_empty(), "row {k}: {r:?}");
        }
        if k as u64 >= step {
            let p = plant.rows.iter().find(|p| p[pseq] == k.to_string()).unwrap_or_else(|| panic!("no plant row {k}"));
            assert_eq!((&r[u1], &r[u2]), (&p[pu1], &p[pu2]), "row {k}: the command recorded is the one applied");
            assert_eq!(p[pverdict], "no_gain", "plant row {k}: the safe command's verdict: {p:?}");
            // the brake scaled down to u_max (4 N m by default) is marked as clipped
            let norm = r[u1].parse::<f64>().unwrap().hypot(r[u2].parse::<f64>().unwrap());
            let clipped = norm > 4.0 * (1.0 - 1e-12);
            at_bound += usize::from(clipped);
            assert_eq!(r[clamped] == "1", clipped, "row {k}: ||u|| = {norm}: {r:?}");
        }
    }
    assert_eq!(s["tracking"]["status_counts"]["not_solved"].as_u64().unwrap(), 199 - step, "{s}");
    assert!(at_bound > 0, "the mass x2 robot is fast enough at the detection for the brake to be clipped");

    let mut bad = command("controller");
    bad.args(["run", "--on-outside-design", "panic"]);
    expect_exit("controller run", &run("controller run", bad), 2, &["--on-outside-design"]);
    let mut bad = command("plant");
    bad.args(["--state-noise", "0.1,0.1,-1,0,0"]);
    expect_exit("plant", &run("plant", bad), 2, &["--state-noise", "phi"]);
}

/// 10,000 realtime periods at time scale 50 (2 ms), the async law, with noise: no event.
#[test]
fn a_ten_thousand_step_realtime_soak_inside_raises_nothing() {
    let dir = TempDir::new("as-soak");
    let started = std::time::Instant::now();
    let (pdir, cdir, code) = two_process(
        &dir,
        &["--mode", "realtime", "--time-scale", "50", "--duration", "1000", "--mass-scale", "1.25", "--inertia-scale", "1.25", "--state-noise", NOISE],
        &["--gain-update", "async"],
    );
    assert_eq!(code, 0);
    let a = controller_assurance(&cdir);
    no_event("soak", &a);
    // On a loaded machine some 2 ms periods are skipped or held (the monitor leaves those
    // transitions out); the plant integrates all 10,000.
    let plant = read_json(&pdir.join("summary.json"));
    assert_eq!(plant["periods_integrated"], 10_000, "{plant}");
    let answered = read_json(&cdir.join("summary.json"))["answered"].as_u64().unwrap();
    assert!(answered >= 5_000, "answered {answered}");
    assert!(a["checked_steps"].as_u64().unwrap() >= 4_000, "{a}");
    eprintln!("soak: {answered} answers in {:?}; {a}", started.elapsed());
    assert!(started.elapsed() < Duration::from_secs(120));
}
