//! What looser IPM stopping tolerances buy and cost on the paper's closed loop (the lever
//! "stop at the accuracy the gain needs" for a faster solve): for each configured plant case and each
//! tolerance set, the offline closed loop with the IPM (reference-frame, independent
//! vertices), printing iterations and solve time (p50, p99), how many steps had a fresh
//! verified gain, the tracking figures, and the largest state and input differences from the
//! run with the default tolerances. A measurement, not a test: it asserts nothing.
//!
//! `cargo run --release -p controller --example ipm_tolerances` (a few seconds).
use controller::law::{model_spec, RhcController};
use controller::offline::simulate_case;
use lmi::ipm::{IpmSettings, IpmSolver};
use shared::config::{Config, Formulation, VertexSet};

fn pct(v: &mut Vec<f64>, q: f64) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    v[((v.len() as f64 - 1.0) * q).round() as usize]
}

fn main() {
    let config = Config::default();
    let spec = model_spec(&config, Formulation::ReferenceFrame, VertexSet::Independent);
    let settings: Vec<(&str, IpmSettings)> = vec![
        ("default", IpmSettings::default()),
        ("1e-8/1e-7/1e-5", IpmSettings { tol_feas: 1e-8, tol_gap_abs: 1e-7, tol_gap_rel: 1e-7, tol_compl: 1e-5, ..IpmSettings::default() }),
        ("1e-7/1e-6/1e-4", IpmSettings { tol_feas: 1e-7, tol_gap_abs: 1e-6, tol_gap_rel: 1e-6, tol_compl: 1e-4, ..IpmSettings::default() }),
        ("1e-6/1e-5/1e-3", IpmSettings { tol_feas: 1e-6, tol_gap_abs: 1e-5, tol_gap_rel: 1e-5, tol_compl: 1e-3, ..IpmSettings::default() }),
        ("1e-5/1e-4/1e-2", IpmSettings { tol_feas: 1e-5, tol_gap_abs: 1e-4, tol_gap_rel: 1e-4, tol_compl: 1e-2, ..IpmSettings::default() }),
    ];
    for case in &config.simulation.cases {
        let mut base: Option<Vec<controller::records::StepRecord>> = None;
        for (name, s) in &settings {
            let mut law = RhcController::new(&config, spec, Box::new(IpmSolver::new(*s)), None);
            let recs = simulate_case(&config, &mut law, case, |_| Ok(()), |_, _| {}, None).unwrap();
            let mut it: Vec<f64> = recs.iter().map(|r| r.output.iterations as f64).collect();
            let mut us: Vec<f64> = recs.iter().map(|r| r.output.solve_time.as_secs_f64() * 1e6).collect();
            let fresh = recs.iter().filter(|r| r.output.status == lmi::solver::SolveStatus::Solved).count();
            let t_end = recs.last().map_or(0.0, |r| r.t);
            let last5 = recs.iter().filter(|r| r.t >= t_end - 5.0).map(|r| r.position_error()).fold(0.0, f64::max);
            let fin = recs.last().unwrap().position_error();
            let (dz, du) = match &base {
                None => (0.0, 0.0),
                Some(b) => (
                    b.iter().zip(&recs).map(|(a, c)| (a.z - c.z).abs().max()).fold(0.0, f64::max),
                    b.iter().zip(&recs).map(|(a, c)| (a.output.u - c.output.u).abs().max()).fold(0.0, f64::max),
                ),
            };
            println!(
                "case m{} i{}  {name:16} iters p50 {:4.1} p99 {:4.1}  us p50 {:6.0} p99 {:6.0}  verified {}/{}  max err last 5 s {:.3e} final {:.3e}  max|dz| {:.2e} max|du| {:.2e}",
                case.mass_scale, case.inertia_scale, pct(&mut it, 0.5), pct(&mut it, 0.99), pct(&mut us, 0.5), pct(&mut us, 0.99), fresh, recs.len(), last5, fin, dz, du
            );
            if base.is_none() {
                base = Some(recs);
            }
        }
    }
}
