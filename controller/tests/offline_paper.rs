//! The paper's scenario through the real `controller offline` binary.

use std::path::Path;
use std::process::Command;

use serde_json::Value;

/// The kit's scratch directory (kept when the test fails).
fn out_dir(name: &str) -> testkit::TempDir {
    testkit::TempDir::new(name)
}

fn controller(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_controller"))
        .env("OPENBLAS_NUM_THREADS", "1")
        .args(args)
        .output()
        .expect("controller binary runs")
}

fn summary(dir: &Path) -> Value {
    let text = std::fs::read_to_string(dir.join("summary.json")).expect("summary.json written");
    serde_json::from_str(&text).expect("summary.json parses")
}

/// Reads a trajectory CSV into (header, rows of fields).
fn csv(path: &Path) -> (Vec<String>, Vec<Vec<String>>) {
    let text = std::fs::read_to_string(path).expect("trajectory.csv written");
    let mut lines = text.lines();
    let header = lines.next().unwrap().split(',').map(String::from).collect();
    (header, lines.map(|l| l.split(',').map(String::from).collect()).collect())
}

#[test]
fn reference_frame_independent_tracks_all_three_mass_cases_within_the_bound() {
    // The whole 20 s with the IPM (a clarabel solve takes ~0.1 s, 600 of them a minute of the
    // suite); the default solver, clarabel, on the first 2 s must start from the same gamma0.
    let dir = out_dir("rf");
    let out = controller(&["offline", "--solver", "ipm", "--out", dir.to_str().unwrap()]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let default_dir = out_dir("rf-default");
    let out = controller(&["offline", "--duration", "2", "--out", default_dir.to_str().unwrap()]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let default = summary(&default_dir);
    let s = summary(&dir);
    for (c, d) in s["cases"].as_array().unwrap().iter().zip(default["cases"].as_array().unwrap()) {
        assert_eq!((d["solver"].as_str(), d["steps"].as_u64(), d["status0"].as_str()), (Some("clarabel"), Some(20), Some("solved")), "{d}");
        let (g, gd) = (c["gamma0"].as_f64().unwrap(), d["gamma0"].as_f64().unwrap());
        assert!((g - gd).abs() <= 1e-4 * gd, "gamma0: ipm {g}, clarabel {gd}");
    }
    let _ = std::fs::remove_dir_all(&default_dir);
    let cases = s["cases"].as_array().unwrap();
    assert_eq!(cases.len(), 3);
    let scales: Vec<f64> = cases.iter().map(|c| c["mass_scale"].as_f64().unwrap()).collect();
    assert_eq!(scales, vec![1.0, 1.25, 1.5]);
    for c in cases {
        assert_eq!(c["formulation"], "reference-frame");
        assert_eq!(c["vertices"], "independent");
        assert_eq!(c["status0"], "solved");
        assert!(c["gamma0"].as_f64().unwrap() > 0.0);
        assert_eq!(c["steps"], 200);
        let settle = c["settle_time_s"].as_f64().expect("settles");
        assert!(settle < 12.0, "settle {settle} for {c}");
        assert!(c["max_position_error_last_5s_m"].as_f64().unwrap() < 0.02, "{c}");
        assert!(c["max_input_norm"].as_f64().unwrap() <= 4.0 + 1e-6, "{c}");
        for k in ["p50", "p99", "max"] {
            assert!(c["solve_time_ms"][k].as_f64().unwrap() > 0.0);
        }
    }
    // The CSV holds the required columns in order, 200 rows, and never exceeds u_max.
    let required = "t,x,y,phi,v,omega,x_d,y_d,phi_d,v_d,omega_d,e1,e2,e3,e4,e5,u_e1,u_e2,u1,u2,gamma,status,solve_us";
    for case in ["m1.000_i1.000", "m1.250_i1.250", "m1.500_i1.500"] {
        let (header, rows) = csv(&dir.join(case).join("trajectory.csv"));
        assert_eq!(header[..23].join(","), required);
        assert_eq!(rows.len(), 200);
        let col = |name: &str| header.iter().position(|h| h == name).unwrap();
        for r in &rows {
            let u1: f64 = r[col("u1")].parse().unwrap();
            let u2: f64 = r[col("u2")].parse().unwrap();
            assert!((u1 * u1 + u2 * u2).sqrt() <= 4.0 + 1e-6);
            // e is the world-frame error z - z_d.
            let x: f64 = r[col("x")].parse().unwrap();
            let xd: f64 = r[col("x_d")].parse().unwrap();
            let e1: f64 = r[col("e1")].parse().unwrap();
            assert!((x - xd - e1).abs() < 1e-8);
        }
        // Initial state is the paper's z(0) and the reference the paper's circle.
        assert_eq!(rows[0][col("x")].parse::<f64>().unwrap(), 4.0);
        assert_eq!(rows[0][col("y_d")].parse::<f64>().unwrap(), 2.0);
    }
    for fig in ["ue1.png", "ue2.png", "xy.png", "position_error.png"] {
        let bytes = std::fs::read(dir.join(fig)).unwrap();
        assert_eq!(&bytes[1..4], b"PNG", "{fig}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn printed_polytope_is_reported_infeasible_without_panic() {
    let dir = out_dir("printed");
    let out = controller(&["offline", "--formulation", "printed", "--mass-scale", "1", "--duration", "0.5", "--out", dir.to_str().unwrap()]);
    assert!(out.status.success(), "a result, not a failure: {}", String::from_utf8_lossy(&out.stderr));
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("infeasible"), "{stdout}");
    let s = summary(&dir);
    let c = &s["cases"][0];
    assert_eq!(c["status0"], "infeasible");
    assert!(c["gamma0"].is_null());
    assert_eq!(c["status_counts"]["infeasible"], 5);
    assert_eq!(c["no_gain_steps"], 5);
    assert!(c["infeasibility_reason"].as_str().unwrap().contains("B = 0"));
    assert!(!String::from_utf8_lossy(&out.stderr).contains("panicked"));
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn invalid_configuration_exits_2_and_names_the_field() {
    let dir = out_dir("badcfg");
    std::fs::create_dir_all(&dir).unwrap();
    let cases = [
        ("[simulation]\nperiod_s = 0.0\n", "simulation.period_s"),
        ("[robot]\nmass_kg = -1.0\n", "robot.mass_kg"),
        ("[limits]\nu_max = -4.0\n", "limits.u_max"),
        ("[weights]\nr = [[0.0, 0.0], [0.0, 1.0]]\n", "weights.r"),
        ("[uncertainty]\ninertia_scale = [2.0, 1.0]\n", "uncertainty.inertia_scale"),
        ("[reference]\nkind = \"figure-eight\"\n[limits]\nu_max = 0.001\n", "limits.u_max"),
        ("[robot]\nmass = 80.0\n", "robot"),
    ];
    for (i, (text, field)) in cases.iter().enumerate() {
        let path = dir.join(format!("bad{i}.toml"));
        std::fs::write(&path, text).unwrap();
        let out = controller(&["offline", "--config", path.to_str().unwrap(), "--out", dir.join("o").to_str().unwrap()]);
        assert_eq!(out.status.code(), Some(2), "{text}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(field), "{text}: {err}");
    }
    let out = controller(&["offline", "--duration=-3"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--duration"));
    let _ = std::fs::remove_dir_all(&dir);
}
