//! The LMI problem in a lifted form, measured with clarabel before the IPM is rewritten for it:
//! a symmetric 5x5 slack W (41 variables instead of 26), one shared 12x12 block
//! [W, Q Q1^1/2, Y' R^1/2; Q1^1/2 Q, gamma I, 0; R^1/2 Y, 0, gamma I] and a 10x10 block
//! [Q - W, (A Q + B Y)'; A Q + B Y, Q] per vertex instead of the 17x17 vertex blocks (Schur
//! complements: the same feasible (Q, Y, gamma)). On the paper's closed-loop states (nominal
//! plant), reference-frame and frozen-heading with independent vertices: the original form with
//! the crate's `ClarabelSolver` (reuse) and the IPM, the lifted form with clarabel (same
//! settings, set up once, then update_A/update_b); prints gamma differences, the lifted
//! solutions' check against the ORIGINAL problem (`lmi::problem::accepts`), iterations, clarabel
//! times and the block-flop ratio. A measurement: it exits 1 only if a lifted solution fails.
//!
//! `cargo run --release -p controller --example lifted_formulation` (about a minute).
use std::time::Instant;

use clarabel::algebra::CscMatrix;
use clarabel::solver::{DefaultSettings, DefaultSettingsBuilder, DefaultSolver, IPSolver, SolverStatus, SupportedConeT};
use controller::law::{model_spec, RhcController};
use controller::offline::{make_solver, simulate_case, SolverKind};
use lmi::clarabel_solver::{svec, ClarabelSolver};
use lmi::formulation::{empty_problem, fill_problem};
use lmi::ipm::{IpmSettings, IpmSolver};
use lmi::problem::{accepts, lmi13_block, lmi16_block, q_index, verify, LmiSolution, ProblemData, GAMMA, M, N, N_Q, N_VARS};
use lmi::solver::{solve_and_verify, LmiSolver, RawStatus};
use nalgebra::{DMatrix, Matrix5};
use shared::config::{Config, Formulation, PlantCase, VertexSet};

/// x[0..26] as in `lmi::problem`, then W's upper triangle.
const N_LIFTED: usize = N_VARS + N_Q;

fn w_index(i: usize, j: usize) -> usize {
    N_VARS + q_index(i, j)
}

/// The lifted form's blocks at x (affine in x): LMI 16, LMI 13, the shared 12x12, a 10x10 per vertex.
fn lifted_blocks(data: &ProblemData, x: &[f64]) -> Vec<DMatrix<f64>> {
    let (s, w) = (LmiSolution::from_x(x), Matrix5::from_fn(|i, j| x[w_index(i, j)]));
    let (b16, b13) = (lmi16_block(data, &s), lmi13_block(data, &s));
    let mut blocks = vec![DMatrix::from_column_slice(1 + N, 1 + N, b16.as_slice()), DMatrix::from_column_slice(M + N, M + N, b13.as_slice())];
    let (q1q, ry) = (data.q1_sqrt * s.q, data.r_sqrt * s.y);
    let mut shared = DMatrix::zeros(2 * N + M, 2 * N + M);
    shared.view_mut((0, 0), (N, N)).copy_from(&w);
    shared.view_mut((N, 0), (N, N)).copy_from(&q1q);
    shared.view_mut((0, N), (N, N)).copy_from(&q1q.transpose());
    shared.view_mut((2 * N, 0), (M, N)).copy_from(&ry);
    shared.view_mut((0, 2 * N), (N, M)).copy_from(&ry.transpose());
    for i in N..2 * N + M {
        shared[(i, i)] = s.gamma;
    }
    blocks.push(shared);
    for vx in &data.vertices {
        let aqby = vx.a * s.q + vx.b * s.y;
        let mut v = DMatrix::zeros(2 * N, 2 * N);
        v.view_mut((0, 0), (N, N)).copy_from(&(s.q - w));
        v.view_mut((N, 0), (N, N)).copy_from(&aqby);
        v.view_mut((0, N), (N, N)).copy_from(&aqby.transpose());
        v.view_mut((N, N), (N, N)).copy_from(&s.q);
        blocks.push(v);
    }
    blocks
}

/// b = svec(M_b0) and the dense columns A[:, i] = -svec(M_bi), blocks stacked.
fn lifted_columns(data: &ProblemData) -> (Vec<f64>, Vec<Vec<f64>>) {
    let stacked = |x: &[f64]| lifted_blocks(data, x).iter().flat_map(svec).collect::<Vec<f64>>();
    let b = stacked(&[0.0; N_LIFTED]);
    let columns = (0..N_LIFTED)
        .map(|i| {
            let mut x = [0.0; N_LIFTED];
            x[i] = 1.0;
            stacked(&x).iter().zip(&b).map(|(m, m0)| -(m - m0)).collect()
        })
        .collect();
    (b, columns)
}

fn settings() -> DefaultSettings<f64> {
    // as ClarabelSolver::settings, without a time limit
    DefaultSettingsBuilder::default()
        .verbose(false)
        .presolve_enable(false)
        .chordal_decomposition_enable(false)
        .input_sparse_dropzeros(false)
        .max_iter(200)
        .build()
        .expect("static clarabel settings are valid")
}

/// clarabel on the lifted form: a fixed sparsity pattern, set up at the first state and
/// updated (update_A, update_b) at every later one, as `ClarabelSolver` with reuse.
struct LiftedClarabel {
    colptr: Vec<usize>,
    rowval: Vec<usize>,
    cones: Vec<SupportedConeT<f64>>,
    solver: Option<DefaultSolver<f64>>,
}

impl LiftedClarabel {
    /// The pattern from all-ones data: every coefficient is a sum of data entries, so none cancels.
    fn new(data: &ProblemData) -> LiftedClarabel {
        let mut ones = data.clone();
        ones.e.fill(1.0);
        ones.q1_sqrt.fill(1.0);
        ones.r_sqrt.fill(1.0);
        for vx in ones.vertices.iter_mut() {
            vx.a.fill(1.0);
            vx.b.fill(1.0);
        }
        let (mut colptr, mut rowval) = (vec![0], Vec::new());
        for column in lifted_columns(&ones).1 {
            rowval.extend(column.iter().enumerate().filter(|(_, v)| **v != 0.0).map(|(r, _)| r));
            colptr.push(rowval.len());
        }
        let dims = [1 + N, M + N, 2 * N + M].into_iter().chain(data.vertices.iter().map(|_| 2 * N));
        LiftedClarabel { colptr, rowval, cones: dims.map(SupportedConeT::PSDTriangleConeT).collect(), solver: None }
    }

    /// Solves one state: status, x, iterations and the time of the solver calls (update and
    /// solve, or set-up and solve at the first state) in ms.
    fn solve(&mut self, data: &ProblemData) -> (SolverStatus, Vec<f64>, u32, f64) {
        let (b, columns) = lifted_columns(data);
        let nzval: Vec<f64> = (0..N_LIFTED)
            .flat_map(|c| self.rowval[self.colptr[c]..self.colptr[c + 1]].iter().map(move |&r| (r, c)))
            .map(|(r, c)| columns[c][r])
            .collect();
        let nonzeros = columns.iter().flatten().filter(|v| **v != 0.0).count();
        assert_eq!(nonzeros, nzval.iter().filter(|v| **v != 0.0).count(), "a coefficient outside the pattern");
        let start = Instant::now();
        match self.solver.as_mut() {
            Some(s) => {
                s.update_A(&nzval).expect("same pattern");
                s.update_b(&b).expect("same length");
            }
            None => {
                let a = CscMatrix::new(b.len(), N_LIFTED, self.colptr.clone(), self.rowval.clone(), nzval);
                let mut q = vec![0.0; N_LIFTED];
                q[GAMMA] = 1.0;
                let p = CscMatrix::zeros((N_LIFTED, N_LIFTED));
                self.solver = Some(DefaultSolver::new(&p, &q, &a, &b, &self.cones, settings()).expect("lifted set-up"));
            }
        }
        let s = self.solver.as_mut().unwrap();
        s.solve();
        let ms = start.elapsed().as_secs_f64() * 1e3;
        (s.solution.status, s.solution.x.clone(), s.solution.iterations, ms)
    }
}

fn pct(v: &mut [f64], q: f64) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    v[((v.len() as f64 - 1.0) * q).round() as usize]
}

/// p50/p99/max with `digits` decimals.
fn spread(v: &mut [f64], digits: usize) -> String {
    format!("{:.*}/{:.*}/{:.*}", digits, pct(v, 0.5), digits, pct(v, 0.99), digits, pct(v, 1.0))
}

fn main() {
    let config = Config::default();
    let tol = config.controller.verify_tolerance;
    // the closed-loop states, as `controller bench` makes them
    let paper = model_spec(&config, Formulation::ReferenceFrame, VertexSet::Independent);
    let mut law = RhcController::new(&config, paper, make_solver(SolverKind::Ipm), None);
    let case = PlantCase { mass_scale: 1.0, inertia_scale: 1.0 };
    let records = simulate_case(&config, &mut law, &case, |_| Ok(()), |_, _| {}, None).expect("the closed-loop run");
    let reference = config.reference.reference();
    let nominal = config.nominal().gains();
    println!("{} closed-loop states of the paper scenario (nominal plant, reference-frame/independent, ipm)", records.len());
    println!("clarabel: both forms set up once per problem family, then update_A/update_b; time = the solver call without verification");
    let mut failures = 0;
    for formulation in [Formulation::ReferenceFrame, Formulation::FrozenHeading] {
        let spec = model_spec(&config, formulation, VertexSet::Independent);
        let mut data = empty_problem(&spec);
        let problems: Vec<ProblemData> = records
            .iter()
            .map(|rec| {
                let r = reference.at(rec.t);
                fill_problem(&spec, &rec.z, &r, r.feed_forward(&nominal).norm(), &mut data);
                data.clone()
            })
            .collect();
        let mut original = ClarabelSolver::new(true);
        let mut ipm = IpmSolver::new(IpmSettings::default());
        let mut lifted = LiftedClarabel::new(&problems[0]);
        let (mut it_orig, mut it_lifted, mut it_ipm) = (Vec::new(), Vec::new(), Vec::new());
        let (mut ms_orig, mut ms_lifted) = (Vec::new(), Vec::new());
        // max |gamma - gamma_clarabel_original| / gamma over states with gamma >= 1, and / max(gamma, 1) over all
        let (mut rel_lifted, mut rel_ipm, mut big, mut worst_eig) = ([0.0f64; 2], [0.0f64; 2], 0, f64::INFINITY);
        let gap = |rel: &mut [f64; 2], g: f64, g0: f64| {
            rel[0] = if g0 >= 1.0 { rel[0].max((g - g0).abs() / g0) } else { rel[0] };
            rel[1] = rel[1].max((g - g0).abs() / g0.max(1.0));
        };
        let (mut orig_ok, mut lifted_ok, mut ipm_ok, mut almost) = (0, 0, 0, [0, 0]);
        for data in &problems {
            let start = Instant::now();
            let raw = original.solve(data, None);
            ms_orig.push(start.elapsed().as_secs_f64() * 1e3);
            it_orig.push(raw.iterations as f64);
            let orig = LmiSolution::from_x(&raw.x);
            let orig_good = matches!(raw.status, RawStatus::Solved | RawStatus::AlmostSolved) && accepts(data, &orig, tol);
            orig_ok += orig_good as usize;
            big += (orig_good && orig.gamma >= 1.0) as usize;
            almost[0] += (raw.status == RawStatus::AlmostSolved) as usize;
            let (status, x, iterations, ms) = lifted.solve(data);
            ms_lifted.push(ms);
            it_lifted.push(iterations as f64);
            almost[1] += (status == SolverStatus::AlmostSolved) as usize;
            let x = if x.len() == N_LIFTED { x } else { vec![f64::NAN; N_LIFTED] };
            let sol = LmiSolution::from_x(&x);
            let check = verify(data, &sol, tol);
            let good = matches!(status, SolverStatus::Solved | SolverStatus::AlmostSolved) && accepts(data, &sol, tol) && sol.gain().is_some();
            if good {
                lifted_ok += 1;
                worst_eig = worst_eig.min(check.min_scaled_eigenvalue);
            } else {
                failures += 1;
                let (e, b) = (check.min_scaled_eigenvalue, check.worst_block);
                eprintln!("{}: lifted solution rejected: {status:?}, gamma {:.3e}, block {b} scaled min eigenvalue {e:.2e}", formulation.name(), sol.gamma);
            }
            if good && orig_good {
                gap(&mut rel_lifted, sol.gamma, orig.gamma);
            }
            let out = solve_and_verify(&mut ipm, data, None, tol);
            it_ipm.push(out.iterations as f64);
            if let Some((s, _)) = out.accepted {
                ipm_ok += 1;
                if orig_good {
                    gap(&mut rel_ipm, s.gamma, orig.gamma);
                }
            }
        }
        let n = problems.len();
        println!("\n{}/independent ({} vertices), {n} states", formulation.name(), problems[0].vertices.len());
        println!("  verified against the original problem: clarabel original {orig_ok}/{n}, clarabel lifted {lifted_ok}/{n}, IPM {ipm_ok}/{n}");
        println!("  clarabel AlmostSolved: original {}, lifted {}; worst scaled min eigenvalue of the accepted lifted solutions (original blocks) {worst_eig:.2e}", almost[0], almost[1]);
        println!(
            "  max |gamma - gamma_clarabel_original| / gamma: lifted {:.2e}, IPM {:.2e} ({big} states with gamma >= 1); / max(gamma, 1), all: lifted {:.2e}, IPM {:.2e}",
            rel_lifted[0], rel_ipm[0], rel_lifted[1], rel_ipm[1]
        );
        let (io, il, ii) = (spread(&mut it_orig, 0), spread(&mut it_lifted, 0), spread(&mut it_ipm, 0));
        println!("  iterations p50/p99/max: clarabel original {io}, clarabel lifted {il}, IPM original {ii}");
        println!("  clarabel ms p50/p99/max: original {}, lifted {}", spread(&mut ms_orig, 1), spread(&mut ms_lifted, 1));
    }
    let cube = |d: usize| (d * d * d) as f64;
    let (vertex_orig, vertex_lifted, small) = (4.0 * cube(17), cube(12) + 4.0 * cube(10), cube(6) + cube(7));
    println!(
        "\nblock flops (sum of d^3, 4 vertices): vertex part {:.2}x fewer (4*17^3 vs 12^3 + 4*10^3), all blocks {:.2}x; variables 26 -> {N_LIFTED}",
        vertex_orig / vertex_lifted,
        (vertex_orig + small) / (vertex_lifted + small)
    );
    if failures > 0 {
        eprintln!("{failures} lifted solutions failed the original problem's verification (tolerance {tol:e})");
        std::process::exit(1);
    }
}
