//! The IPM with and without its worker thread (`IpmSettings::worker_thread`), state by state
//! on the paper's closed-loop states (nominal plant), both warm along the run, the two solves
//! of a state back to back in alternating order (so that a slow spell of a shared machine
//! falls on both). Prints the solve times (solve only, no verification) of each, the
//! per-state ratio, and whether the two returned the same bits: it exits 1 if any state's
//! status, iterations or solution differ.
//!
//! `cargo run --release -p controller --example ipm_worker [passes]` (default 5; about 10 s a pass).
use std::time::Instant;

use controller::law::{model_spec, RhcController};
use controller::offline::{make_solver, simulate_case, SolverKind};
use lmi::formulation::{empty_problem, fill_problem};
use lmi::ipm::{IpmSettings, IpmSolver};
use lmi::problem::ProblemData;
use lmi::solver::LmiSolver;
use shared::config::{Config, Formulation, PlantCase, VertexSet};

fn percentile(v: &mut [f64], q: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * q).round() as usize]
}

fn main() {
    let passes: usize = std::env::args().nth(1).map_or(5, |a| a.parse().expect("passes: a whole number"));
    let config = Config::default();
    let paper = model_spec(&config, Formulation::ReferenceFrame, VertexSet::Independent);
    let mut law = RhcController::new(&config, paper, make_solver(SolverKind::Ipm), None);
    let case = PlantCase { mass_scale: 1.0, inertia_scale: 1.0 };
    let records = simulate_case(&config, &mut law, &case, |_| Ok(()), |_, _| {}, None).expect("the closed-loop run");
    let reference = config.reference.reference();
    let nominal = config.nominal().gains();
    println!("{} closed-loop states of the paper scenario, {passes} passes; solve time in us (no verification)", records.len());
    println!("{:<16} {:<12} {:>8} {:>8} {:>8} {:>8} {:>8} {:>8}   {:>22}  same bits", "formulation", "vertices", "1 p50", "1 p99", "1 max", "2 p50", "2 p99", "2 max", "ratio 1/2 p10/p50/p90");
    let mut differ = 0;
    for (f, v) in [
        (Formulation::ReferenceFrame, VertexSet::Independent),
        (Formulation::ReferenceFrame, VertexSet::Paired),
        (Formulation::FrozenHeading, VertexSet::Independent),
        (Formulation::FrozenHeading, VertexSet::Paired),
    ] {
        let spec = model_spec(&config, f, v);
        let mut data = empty_problem(&spec);
        let problems: Vec<ProblemData> = records
            .iter()
            .map(|rec| {
                let r = reference.at(rec.t);
                fill_problem(&spec, &rec.z, &r, r.feed_forward(&nominal).norm(), &mut data);
                data.clone()
            })
            .collect();
        let (mut one, mut two, mut ratio) = (Vec::new(), Vec::new(), Vec::new());
        let mut same = 0;
        for pass in 0..passes {
            let mut single = IpmSolver::new(IpmSettings::default());
            let mut team = IpmSolver::new(IpmSettings { worker_thread: true, ..IpmSettings::default() });
            for (k, d) in problems.iter().enumerate() {
                let timed = |s: &mut IpmSolver| {
                    let t0 = Instant::now();
                    let raw = s.solve(d, None);
                    (t0.elapsed().as_secs_f64() * 1e6, raw)
                };
                let ((t1, r1), (t2, r2)) = if (k + pass) % 2 == 0 {
                    let a = timed(&mut single);
                    (a, timed(&mut team))
                } else {
                    let b = timed(&mut team);
                    (timed(&mut single), b)
                };
                one.push(t1);
                two.push(t2);
                ratio.push(t1 / t2);
                if r1.status == r2.status && r1.iterations == r2.iterations && r1.x.iter().zip(&r2.x).all(|(a, b)| a.to_bits() == b.to_bits()) {
                    same += 1;
                } else {
                    differ += 1;
                }
            }
        }
        let n = one.len();
        println!(
            "{:<16} {:<12} {:>8.0} {:>8.0} {:>8.0} {:>8.0} {:>8.0} {:>8.0}   {:>22}  {same}/{n}",
            f.name(),
            v.name(),
            percentile(&mut one, 0.5),
            percentile(&mut one, 0.99),
            percentile(&mut one, 1.0),
            percentile(&mut two, 0.5),
            percentile(&mut two, 0.99),
            percentile(&mut two, 1.0),
            format!("{:.2}/{:.2}/{:.2}", percentile(&mut ratio, 0.1), percentile(&mut ratio, 0.5), percentile(&mut ratio, 0.9)),
        );
    }
    if differ > 0 {
        eprintln!("ipm_worker: {differ} solves differ between one and two threads");
        std::process::exit(1);
    }
}
