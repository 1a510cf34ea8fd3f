//! Whether the IPM needs fewer iterations on each step's SDP normalised to ||e|| = 1: with
//! eps = ||e||, the problem for (e / eps, u~max / eps) has the solution (Q, Y, gamma) / eps^2
//! exactly (the vertex LMIs are homogeneous in (Q, Y, gamma); block 0 and the input block
//! follow by congruence), so the gain F = Y Q^-1 is the same in exact arithmetic. For the
//! reference-frame and frozen-heading formulations (independent vertices) and each configured
//! plant case, the offline closed loop with the IPM as it is and with the normalising wrapper:
//! iterations, solve time, verified steps, tracking, and the largest input difference.
//! `SHOW=1` also prints every tenth step's ||e||, iterations and gamma. A measurement, not a
//! test: it asserts nothing.
//!
//! `cargo run --release -p controller --example normalized_error` (about 15 s).
use controller::law::{model_spec, RhcController};
use controller::offline::simulate_case;
use lmi::ipm::{IpmSettings, IpmSolver};
use lmi::problem::ProblemData;
use lmi::solver::{LmiSolver, RawSolve};
use shared::config::{Config, Formulation, VertexSet};
use std::time::Duration;

struct Normalized {
    inner: IpmSolver,
    scaled: Option<ProblemData>,
}

impl LmiSolver for Normalized {
    fn name(&self) -> &'static str {
        "ipm-normalized"
    }
    fn solve(&mut self, data: &ProblemData, tl: Option<Duration>) -> RawSolve {
        let eps = data.e.norm();
        if !(eps > 0.0 && eps.is_finite()) {
            return self.inner.solve(data, tl);
        }
        let s = self.scaled.get_or_insert_with(|| data.clone());
        s.clone_from(data);
        s.e = data.e / eps;
        s.u_tilde_max = data.u_tilde_max / eps;
        let mut raw = self.inner.solve(s, tl);
        for v in raw.x.iter_mut() {
            *v *= eps * eps;
        }
        raw
    }
}

fn pct(v: &[f64], q: f64) -> f64 {
    let mut v = v.to_vec();
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    v[((v.len() as f64 - 1.0) * q).round() as usize]
}

fn main() {
    let config = Config::default();
    for (f, vs) in [(Formulation::ReferenceFrame, VertexSet::Independent), (Formulation::FrozenHeading, VertexSet::Independent)] {
        let spec = model_spec(&config, f, vs);
        for case in &config.simulation.cases {
            let mut base: Option<Vec<controller::records::StepRecord>> = None;
            for norm in [false, true] {
                let solver: Box<dyn LmiSolver> = if norm {
                    Box::new(Normalized { inner: IpmSolver::new(IpmSettings::default()), scaled: None })
                } else {
                    Box::new(IpmSolver::new(IpmSettings::default()))
                };
                let mut law = RhcController::new(&config, spec, solver, None);
                let recs = simulate_case(&config, &mut law, case, |_| Ok(()), |_, _| {}, None).unwrap();
                let it: Vec<f64> = recs.iter().map(|r| r.output.iterations as f64).collect();
                let us: Vec<f64> = recs.iter().map(|r| r.output.solve_time.as_secs_f64() * 1e6).collect();
                let fresh = recs.iter().filter(|r| r.output.status == lmi::solver::SolveStatus::Solved).count();
                let du = match &base {
                    None => 0.0,
                    Some(b) => b.iter().zip(&recs).map(|(a, c)| (a.output.u - c.output.u).abs().max()).fold(0.0, f64::max),
                };
                let maxu = recs.iter().map(|r| r.output.u.abs().max()).fold(0.0, f64::max);
                println!(
                    "{f:?} m{} norm {norm:5}  iters p50 {:4.1} p99 {:4.1} max {:4.1} sum {:5.0}  us p50 {:6.0} p99 {:6.0}  verified {}/{}  gamma0 {:.3} max|u| {:.3} final err {:.3e} max|du| {:.2e}",
                    case.mass_scale, pct(&it, 0.5), pct(&it, 0.99), pct(&it, 1.0), it.iter().sum::<f64>(), pct(&us, 0.5), pct(&us, 0.99), fresh, recs.len(),
                    recs[0].output.gamma.unwrap_or(f64::NAN), maxu, recs.last().unwrap().position_error(), du
                );
                if std::env::var("SHOW").is_ok() {
                    for (k, r) in recs.iter().enumerate().step_by(10) {
                        println!("   k {k:3} |e| {:.2e} iters {:2} gamma {:.3e}", r.output.e_world.norm(), r.output.iterations, r.output.gamma.unwrap_or(f64::NAN));
                    }
                }
                if base.is_none() {
                    base = Some(recs);
                }
            }
        }
    }
}
