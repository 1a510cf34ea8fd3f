//! The structure-exploiting IPM (`lmi::ipm`) against clarabel (the reference) on random
//! feasible and infeasible instances of the LMI family, the printed polytope, and a counting
//! allocator proving that a solve after the first allocates nothing.

use std::time::{Duration, Instant};

use lmi::clarabel_solver::ClarabelSolver;
use lmi::formulation::{empty_problem, fill_problem, ModelSpec};
use lmi::ipm::{IpmSettings, IpmSolver};
use lmi::problem::{LmiSolution, ProblemData, Vertex};
use lmi::solver::{solve_and_verify, LmiSolver, RawStatus, SolveStatus};
use heapless::Vec as HVec;
use nalgebra::{Matrix2, Matrix5, Matrix5x2, Vector5};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use runtime::alloc_count::{thread_allocations as allocations, CountingAllocator};
use shared::config::{Formulation, Interval, VertexSet};
use shared::model::State;
use shared::reference::Reference;

// The binaries' own counting allocator (per thread, so parallel tests do not disturb each other).
#[global_allocator]
static GLOBAL: CountingAllocator = CountingAllocator;

// ---------------------------------------------------------------------------------------
// Instances.
// ---------------------------------------------------------------------------------------

const T: f64 = 0.1;
const BETA0: f64 = 1.0 / 6.0;
const ALPHA0: f64 = 0.325 / 0.15;
const VERIFY_TOL: f64 = 1e-7;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kind {
    /// Paper-like data, usually feasible.
    Regular,
    /// One vertex replaced by the printed polytope's B = 0, unit-diagonal upper-triangular A.
    PrintedVertex,
    /// u~ tiny with a large error: the input bound cannot be met by a stabilising gain.
    TinyInput,
}

fn input_matrix(beta: f64, alpha: f64) -> Matrix5x2<f64> {
    let mut b = Matrix5x2::zeros();
    b[(3, 0)] = T * beta;
    b[(4, 1)] = T * alpha;
    b
}

/// eq. (7)'s world-frame A (upper triangular, unit diagonal).
fn world_frame_a(vd: f64, phid: f64, cos4: f64, sin4: f64) -> Matrix5<f64> {
    let mut a = Matrix5::identity();
    a[(0, 2)] = -T * vd * phid.sin();
    a[(1, 2)] = T * vd * phid.cos();
    a[(0, 3)] = T * cos4;
    a[(1, 3)] = T * sin4;
    a[(2, 4)] = T;
    a
}

fn reference_frame_a(vd: f64, wd: f64) -> Matrix5<f64> {
    let mut a = Matrix5::identity();
    a[(0, 1)] = T * wd;
    a[(0, 3)] = T;
    a[(1, 0)] = -T * wd;
    a[(1, 2)] = T * vd;
    a[(2, 4)] = T;
    a
}

fn random_instance(rng: &mut ChaCha8Rng, nv: usize, kind: Kind) -> ProblemData {
    let vd = rng.gen_range(0.2..2.5);
    let wd = rng.gen_range(-1.5..1.5);
    let phid = rng.gen_range(-std::f64::consts::PI..std::f64::consts::PI);
    let a = if rng.gen_bool(0.5) {
        reference_frame_a(vd, wd)
    } else {
        let phi: f64 = phid + rng.gen_range(-0.5..0.5);
        world_frame_a(vd, phid, phi.cos(), phi.sin())
    };
    let noisy = rng.gen_bool(0.3);
    let b0 = BETA0 * rng.gen_range(0.8..1.2);
    let a0 = ALPHA0 * rng.gen_range(0.8..1.2);
    let beta = Interval { min: b0 / rng.gen_range(1.0..2.0), max: b0 };
    let alpha = Interval { min: a0 / rng.gen_range(1.0..2.0), max: a0 };
    let corners: HVec<(f64, f64), 4> = match nv {
        1 => HVec::from_slice(&[(rng.gen_range(beta.min..=beta.max), rng.gen_range(alpha.min..=alpha.max))]).unwrap(),
        2 => HVec::from_slice(&[(beta.min, alpha.min), (beta.max, alpha.max)]).unwrap(),
        _ => HVec::from_slice(&[(beta.min, alpha.min), (beta.max, alpha.min), (beta.min, alpha.max), (beta.max, alpha.max)])
            .unwrap(),
    };
    let mut vertices = HVec::new();
    for &(bb, aa) in &corners {
        let mut aj = a;
        if noisy {
            for v in aj.iter_mut() {
                *v += rng.gen_range(-0.005..0.005);
            }
        }
        vertices.push(Vertex { a: aj, b: input_matrix(bb, aa) }).unwrap();
    }
    let dir = Vector5::from_fn(|_, _| rng.gen_range(-1.0..1.0f64));
    let mut norm = 5.0f64.powf(rng.gen_range(-1.5..1.0));
    let mut u_tilde = if rng.gen_bool(0.5) { 4.0 } else { rng.gen_range(1.0..4.0) };
    match kind {
        Kind::Regular => {}
        Kind::PrintedVertex => {
            let j = rng.gen_range(0..nv);
            let (c4, s4) = if rng.gen_bool(0.5) { (1.0, -1.0) } else { (-1.0, 1.0) };
            vertices[j] = Vertex { a: world_frame_a(vd, phid, c4, s4), b: Matrix5x2::zeros() };
        }
        Kind::TinyInput => {
            norm = rng.gen_range(3.0..5.0);
            u_tilde = 10f64.powf(rng.gen_range(-4.0..-2.0));
        }
    }
    ProblemData {
        e: dir * (norm / dir.norm().max(1e-12)),
        u_tilde_max: u_tilde,
        vertices,
        q1_sqrt: Matrix5::identity(),
        r_sqrt: Matrix2::identity() * 2e-5f64.sqrt(),
    }
}

fn paper_spec(formulation: Formulation, vertices: VertexSet) -> ModelSpec {
    ModelSpec {
        formulation,
        vertices,
        period_s: T,
        beta: Interval { min: BETA0 / 1.5, max: BETA0 },
        alpha: Interval { min: ALPHA0 / 1.5, max: ALPHA0 },
        q1_sqrt: Matrix5::identity(),
        r_sqrt: Matrix2::identity() * 2e-5f64.sqrt(),
        u_max: 4.0,
    }
}

/// Paper-like states: the reference circle at time t and a robot state near it.
fn paper_state(rng: &mut ChaCha8Rng, spec: &ModelSpec, data: &mut ProblemData) {
    let t = rng.gen_range(0.0..20.0);
    let r = Reference::PAPER_CIRCLE.at(t);
    let scale = 10f64.powf(rng.gen_range(-2.0..0.5));
    let z = r.z
        + State::new(
            rng.gen_range(-1.0..1.0) * scale,
            rng.gen_range(-1.0..1.0) * scale,
            rng.gen_range(-0.5..0.5) * scale,
            rng.gen_range(-1.0..1.0) * scale,
            rng.gen_range(-1.0..1.0) * scale,
        );
    fill_problem(spec, &z, &r, 0.0, data);
}

// ---------------------------------------------------------------------------------------
// Comparison.
// ---------------------------------------------------------------------------------------

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Class {
    Solved,
    Infeasible,
    Failed,
}

fn class(s: RawStatus) -> Class {
    match s {
        RawStatus::Solved | RawStatus::AlmostSolved => Class::Solved,
        RawStatus::PrimalInfeasible | RawStatus::DualInfeasible => Class::Infeasible,
        _ => Class::Failed,
    }
}

fn rel(a: f64, b: f64) -> f64 {
    (a - b).abs() / b.abs().max(1.0)
}

#[derive(Default, Debug)]
struct Stats {
    instances: usize,
    both_solved: usize,
    both_infeasible: usize,
    status_mismatch: Vec<String>,
    reference_failed: Vec<String>,
    gamma_mismatch: Vec<String>,
    verify_fail: Vec<String>,
    max_gamma_rel: f64,
    ipm_iters: Vec<u32>,
    ipm_times: Vec<f64>,
    clarabel_times: Vec<f64>,
}

fn compare(label: &str, data: &ProblemData, ipm: &mut IpmSolver, clarabel: &mut ClarabelSolver, st: &mut Stats) {
    compare_tol(label, data, ipm, clarabel, st, 1e-6)
}

fn compare_tol(label: &str, data: &ProblemData, ipm: &mut IpmSolver, clarabel: &mut ClarabelSolver, st: &mut Stats, gamma_tol: f64) {
    st.instances += 1;
    let t0 = Instant::now();
    let raw_ipm = ipm.solve(data, None);
    st.ipm_times.push(t0.elapsed().as_secs_f64());
    let t1 = Instant::now();
    let raw_cl = clarabel.solve(data, None);
    st.clarabel_times.push(t1.elapsed().as_secs_f64());
    st.ipm_iters.push(raw_ipm.iterations);
    let (ci, cc) = (class(raw_ipm.status), class(raw_cl.status));
    let gi = raw_ipm.x[25];
    let gc = raw_cl.x[25];
    if ci == Class::Solved {
        // Every accepted IPM solution passes the independent verification.
        let out = solve_and_verify(&mut FixedRaw(raw_ipm), data, None, VERIFY_TOL);
        if out.status != SolveStatus::Solved {
            st.verify_fail.push(format!("{label}: ipm {:?} verification {:?}", raw_ipm.status, out.verification));
        }
    }
    // On a structurally infeasible instance (B = 0 vertex with unit eigenvalues, infeasible
    // for every gamma) a clarabel 'solution' is a reference error, not a disagreement: the
    // IPM must not claim a solution there.
    let structural = lmi::formulation::structural_infeasibility(data).is_some();
    if structural {
        assert_ne!(ci, Class::Solved, "{label}: IPM solved a structurally infeasible instance");
    }
    if cc == Class::Failed || (structural && cc == Class::Solved) {
        st.reference_failed.push(format!("{label}: clarabel {:?}, ipm {:?}", raw_cl.status, raw_ipm.status));
        return;
    }
    if ci != cc {
        st.status_mismatch.push(format!(
            "{label}: ipm {:?} (gamma {gi:.6e}, it {}) vs clarabel {:?} (gamma {gc:.6e}); ipm info {:?}",
            raw_ipm.status,
            raw_ipm.iterations,
            raw_cl.status,
            ipm.info()
        ));
        return;
    }
    match ci {
        Class::Solved => {
            st.both_solved += 1;
            let r = rel(gi, gc);
            // 1e-6 when both claim full accuracy; clarabel's reduced gap tolerance (5e-5)
            // when either only reached AlmostSolved.
            let full = raw_ipm.status == RawStatus::Solved && raw_cl.status == RawStatus::Solved;
            if full {
                st.max_gamma_rel = st.max_gamma_rel.max(r);
            }
            if r > if full { gamma_tol } else { 5e-5 } {
                let vi = lmi::problem::verify(data, &LmiSolution::from_x(&raw_ipm.x), VERIFY_TOL);
                let vc = lmi::problem::verify(data, &LmiSolution::from_x(&raw_cl.x), VERIFY_TOL);
                st.gamma_mismatch.push(format!(
                    "{label}: gamma ipm {gi:.9e} ({:?}, margin {:.1e}) vs clarabel {gc:.9e} ({:?}, margin {:.1e}) (rel {r:.2e})",
                    raw_ipm.status, vi.min_scaled_eigenvalue, raw_cl.status, vc.min_scaled_eigenvalue
                ));
            }
        }
        Class::Infeasible => st.both_infeasible += 1,
        Class::Failed => {}
    }
}

/// Replays a fixed RawSolve through `solve_and_verify`.
struct FixedRaw(lmi::solver::RawSolve);

impl LmiSolver for FixedRaw {
    fn name(&self) -> &'static str {
        "fixed"
    }
    fn solve(&mut self, _: &ProblemData, _: Option<Duration>) -> lmi::solver::RawSolve {
        self.0
    }
}

fn percentile(v: &[f64], p: f64) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(|a, b| a.partial_cmp(b).unwrap());
    if s.is_empty() {
        return f64::NAN;
    }
    s[((s.len() - 1) as f64 * p).round() as usize]
}

fn report(st: &Stats) {
    let iters: Vec<f64> = st.ipm_iters.iter().map(|&i| i as f64).collect();
    eprintln!(
        "instances {} both solved {} both infeasible {} clarabel failed {} status mismatches {} gamma mismatches {} verify failures {} max gamma rel (both Solved) {:.2e}",
        st.instances,
        st.both_solved,
        st.both_infeasible,
        st.reference_failed.len(),
        st.status_mismatch.len(),
        st.gamma_mismatch.len(),
        st.verify_fail.len(),
        st.max_gamma_rel
    );
    eprintln!(
        "ipm: p50 {:.3} ms p99 {:.3} ms max {:.3} ms; iterations p50 {} p99 {} max {}; clarabel p50 {:.3} ms p99 {:.3} ms",
        percentile(&st.ipm_times, 0.5) * 1e3,
        percentile(&st.ipm_times, 0.99) * 1e3,
        percentile(&st.ipm_times, 1.0) * 1e3,
        percentile(&iters, 0.5),
        percentile(&iters, 0.99),
        percentile(&iters, 1.0),
        percentile(&st.clarabel_times, 0.5) * 1e3,
        percentile(&st.clarabel_times, 0.99) * 1e3,
    );
    for m in st.gamma_mismatch.iter().chain(&st.status_mismatch).chain(&st.verify_fail).take(25) {
        eprintln!("  {m}");
    }
}

// ---------------------------------------------------------------------------------------
// Tests.
// ---------------------------------------------------------------------------------------

/// Independent check of the IPM's final dual iterate with the BlockLmi's own assembly:
/// after Solved, Z̄ is (nearly) dual feasible and closes the gap, so gamma is optimal (weak
/// duality); after PrimalInfeasible, Z is a Farkas-type certificate: Z PSD, <F0, Z> < 0 and
/// |<F_i, Z>| small, so no x with ||x|| < -<F0, Z> / ||F*(Z)|| satisfies the LMI.
/// Returns a description of the failure, if any.
fn check_certificate(ipm: &IpmSolver, data: &ProblemData, raw: &lmi::solver::RawSolve) -> Option<String> {
    let lmi = lmi::problem::BlockLmi::new(data);
    let solved = class(raw.status) == Class::Solved;
    let z = ipm.dual_blocks(solved);
    let zero = [0.0; 26];
    let mut fz = [0.0; 26];
    let mut f0z = 0.0;
    let mut znorm = 0.0f64;
    for (b, zb) in z.iter().enumerate() {
        let lam = nalgebra::SymmetricEigen::new(zb.clone()).eigenvalues.min();
        let scale = zb.iter().fold(1e-300f64, |a, v| a.max(v.abs()));
        if lam < -1e-9 * scale {
            return Some(format!("Z block {b} not PSD: {lam:e} (scale {scale:e})"));
        }
        znorm = znorm.max(scale);
        let f0 = lmi.block_matrix(b, &zero);
        f0z += f0.component_mul(zb).sum();
        for i in 0..26 {
            let mut ei = [0.0; 26];
            ei[i] = 1.0;
            let fi = lmi.block_matrix(b, &ei) - &f0;
            fz[i] += fi.component_mul(zb).sum();
        }
    }
    if solved {
        let mut dres = 0.0f64;
        for i in 0..26 {
            dres = dres.max((fz[i] - lmi.c[i]).abs());
        }
        // Relative to the dual point's size (entries of F_i are O(1)).
        let dres = dres / znorm.max(1.0);
        let gamma = raw.x[25];
        let dual = -f0z;
        // Weak duality with an inexact dual point: gamma* >= dual - ||x*|| dres, so the
        // returned gamma is within the gap of the optimum.
        let tol = if raw.status == RawStatus::Solved { 1e-6 } else { 1e-4 };
        if dres > tol || rel(gamma, dual) > tol {
            return Some(format!("dual certificate weak: dres {dres:e}, gamma {gamma:e} vs dual {dual:e}"));
        }
        None
    } else {
        let nf: f64 = fz.iter().map(|v| v * v).sum::<f64>().sqrt();
        if !(f0z < 0.0) {
            return Some(format!("certificate has <F0, Z> = {f0z:e} >= 0"));
        }
        let radius = -f0z / nf.max(1e-300);
        // A vertex with B = 0 and an eigenvalue of modulus >= 1 makes the problem infeasible
        // for every gamma, but only weakly (no exact Farkas certificate exists; see the
        // solver docs): there the certificate direction is required, not its radius.
        let weak = lmi::formulation::structural_infeasibility(data).is_some();
        if radius < 1e6 && !weak {
            return Some(format!("certificate only excludes ||x|| < {radius:e} (|F*(Z)| {nf:e}, <F0,Z> {f0z:e}, |Z| {znorm:e})"));
        }
        None
    }
}

/// (a) >= 1000 random instances, 1, 2 and 4 vertices, about a fifth built to be infeasible.
/// clarabel is compared on the first `WITH_CLARABEL` (it takes 50-500 ms per solve here);
/// every instance gets the independent verification and certificate checks.
#[test]
fn agrees_with_clarabel_on_random_instances() {
    const WITH_CLARABEL: usize = 180;
    lmi::blas::single_threaded();
    let mut rng = ChaCha8Rng::seed_from_u64(20240606);
    let mut st = Stats::default();
    let mut ipms: Vec<IpmSolver> = (0..3).map(|_| IpmSolver::new(IpmSettings::default())).collect();
    let mut cls: Vec<ClarabelSolver> = (0..3).map(|_| ClarabelSolver::new(true)).collect();
    let n = 1020;
    let mut cert_fail = Vec::new();
    let mut failures: Vec<(Kind, String)> = Vec::new();
    let mut outcomes = [0usize; 3];
    let mut almost = 0usize;
    for i in 0..n {
        let slot = i % 3;
        let nv = [1, 2, 4][slot];
        let kind = match i % 10 {
            7 => Kind::PrintedVertex,
            9 => Kind::TinyInput,
            _ => Kind::Regular,
        };
        let data = random_instance(&mut rng, nv, kind);
        let label = format!("#{i} {kind:?} nv={nv}");
        let raw = if i < WITH_CLARABEL {
            compare(&label, &data, &mut ipms[slot], &mut cls[slot], &mut st);
            ipms[slot].solve(&data, None)
        } else {
            st.instances += 1;
            let t0 = Instant::now();
            let raw = ipms[slot].solve(&data, None);
            st.ipm_times.push(t0.elapsed().as_secs_f64());
            st.ipm_iters.push(raw.iterations);
            if class(raw.status) == Class::Solved {
                let out = solve_and_verify(&mut FixedRaw(raw), &data, None, VERIFY_TOL);
                if out.status != SolveStatus::Solved {
                    st.verify_fail.push(format!("{label}: verification {:?}", out.verification));
                }
            }
            raw
        };
        outcomes[class(raw.status) as usize] += 1;
        almost += (raw.status == RawStatus::AlmostSolved) as usize;
        match class(raw.status) {
            Class::Failed => failures.push((kind, format!("{label}: ipm {:?} info {:?}", raw.status, ipms[slot].info()))),
            _ => {
                if let Some(m) = check_certificate(&ipms[slot], &data, &raw) {
                    cert_fail.push(format!("{label}: ipm {:?}: {m}", raw.status));
                }
            }
        }
    }
    report(&st);
    eprintln!(
        "ipm outcomes (solved, infeasible, failed): {outcomes:?}; AlmostSolved {almost}; certificate failures {}",
        cert_fail.len()
    );
    for m in cert_fail.iter().take(10) {
        eprintln!("  {m}");
    }
    for (_, m) in failures.iter().take(20) {
        eprintln!("  {m}");
    }
    assert!(st.instances >= 1000);
    assert!(st.verify_fail.is_empty(), "accepted IPM solutions that fail verification: {:?}", st.verify_fail);
    assert!(st.status_mismatch.is_empty(), "status disagreements: {:#?}", st.status_mismatch);
    assert!(st.gamma_mismatch.is_empty(), "gamma disagreements: {:#?}", st.gamma_mismatch);
    // Liveness (not safety: a failure is never a false 'solved'): measured 1 weak
    // certificate, 11 failures (2 on regular instances) in 1020 at the time of writing.
    assert!(cert_fail.len() <= n / 200, "weak certificates: {cert_fail:#?}");
    let regular_failures = failures.iter().filter(|(k, _)| *k == Kind::Regular).count();
    assert!(regular_failures <= n / 200, "failures on regular instances: {failures:#?}");
    assert!(failures.len() <= n / 50, "{} failures: {failures:#?}", failures.len());
    // The family must actually exercise both outcomes.
    assert!(outcomes[0] >= 600, "{outcomes:?}");
    assert!(outcomes[1] >= 150, "{outcomes:?}");
}

/// (a') paper-like closed-loop states (circle reference) for every formulation and both
/// vertex sets.
#[test]
fn agrees_with_clarabel_on_paper_states() {
    lmi::blas::single_threaded();
    let mut rng = ChaCha8Rng::seed_from_u64(99);
    let mut st = Stats::default();
    let mut printed = [0usize; 3];
    for formulation in [Formulation::ReferenceFrame, Formulation::FrozenHeading, Formulation::Printed] {
        for vs in [VertexSet::Paired, VertexSet::Independent] {
            let spec = paper_spec(formulation, vs);
            let mut data = empty_problem(&spec);
            let mut ipm = IpmSolver::default();
            let mut cl = ClarabelSolver::new(true);
            for k in 0..25 {
                paper_state(&mut rng, &spec, &mut data);
                // 2e-6: one of 100 fully solved pairs differed by 1.03e-6 at the default
                // tolerances (1.3e-7 with tol_feas = 1e-9).
                compare_tol(&format!("{formulation:?}/{vs:?} #{k}"), &data, &mut ipm, &mut cl, &mut st, 2e-6);
                if formulation == Formulation::Printed {
                    let raw = ipm.solve(&data, None);
                    printed[class(raw.status) as usize] += 1;
                    assert_ne!(class(raw.status), Class::Solved, "printed state solved: {:?}", ipm.info());
                }
            }
        }
    }
    report(&st);
    eprintln!("printed states (solved, infeasible, failed): {printed:?}");
    assert!(st.verify_fail.is_empty(), "{:?}", st.verify_fail);
    assert!(st.status_mismatch.is_empty(), "{:#?}", st.status_mismatch);
    assert!(st.gamma_mismatch.is_empty(), "{:#?}", st.gamma_mismatch);
    // The printed polytope is weakly infeasible; most states get a certificate.
    assert!(printed[1] * 10 >= (printed[1] + printed[2]) * 8, "{printed:?}");
}

/// (a'') the closed-loop states of the paper scenario (as `controller bench` builds them) for
/// the feasible formulations and both vertex sets: the IPM with its default settings (warm
/// starts along the run) on every state, every accepted solution verified, clarabel on every
/// fifth state. (The printed polytope's closed-loop states are only weakly infeasible near
/// the end of the run, e -> 0, where both solvers can return points within tolerance; the
/// acceptance layer rejects those as structurally infeasible.)
#[test]
fn agrees_with_clarabel_on_closed_loop_states() {
    lmi::blas::single_threaded();
    let mut st = Stats::default();
    for (formulation, vs) in [
        (Formulation::ReferenceFrame, VertexSet::Independent),
        (Formulation::ReferenceFrame, VertexSet::Paired),
        (Formulation::FrozenHeading, VertexSet::Independent),
        (Formulation::FrozenHeading, VertexSet::Paired),
    ] {
        let mut ipm = IpmSolver::default();
        let mut cl = ClarabelSolver::new(true);
        for (k, data) in closed_loop_problems(formulation, vs, 200).iter().enumerate() {
            let label = format!("closed loop {formulation:?}/{vs:?} #{k}");
            if k % 5 == 0 {
                compare(&label, data, &mut ipm, &mut cl, &mut st);
            } else {
                st.instances += 1;
                let raw = ipm.solve(data, None);
                assert_eq!(class(raw.status), Class::Solved, "{label}: {:?} {:?}", raw.status, ipm.info());
                let out = solve_and_verify(&mut FixedRaw(raw), data, None, VERIFY_TOL);
                if out.status != SolveStatus::Solved {
                    st.verify_fail.push(format!("{label}: verification {:?}", out.verification));
                }
            }
        }
    }
    report(&st);
    assert!(st.verify_fail.is_empty(), "{:?}", st.verify_fail);
    assert!(st.status_mismatch.is_empty(), "{:#?}", st.status_mismatch);
    assert!(st.gamma_mismatch.is_empty(), "{:#?}", st.gamma_mismatch);
    assert!(st.reference_failed.is_empty(), "{:#?}", st.reference_failed);
}

/// (b) The printed polytope is reported infeasible (a certificate), never solved.
#[test]
fn printed_polytope_is_infeasible() {
    let spec = paper_spec(Formulation::Printed, VertexSet::Paired);
    let mut data = empty_problem(&spec);
    let z = State::new(4.0, 2.0, -std::f64::consts::FRAC_PI_3, 0.0, 0.0);
    let r = Reference::PAPER_CIRCLE.at(0.0);
    fill_problem(&spec, &z, &r, 0.0, &mut data);
    let mut ipm = IpmSolver::default();
    let raw = ipm.solve(&data, None);
    assert_eq!(raw.status, RawStatus::PrimalInfeasible, "{:?}", ipm.info());
    assert!(ipm.info().infeasibility_ratio <= 1e-8, "{:?}", ipm.info());
    let out = solve_and_verify(&mut ipm, &data, None, VERIFY_TOL);
    assert_eq!(out.status, SolveStatus::Infeasible);
}

/// (c) No allocation inside `solve` after the first call (same vertex count), for feasible and
/// infeasible data, cold and warm.
#[test]
fn solve_does_not_allocate_after_first_call() {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    for warm in [false, true] {
        for nv in [1, 2, 4] {
            let mut ipm = IpmSolver::default();
            ipm.set_warm_start(warm);
            let first = random_instance(&mut rng, nv, Kind::Regular);
            let _ = ipm.solve(&first, None);
            let instances: Vec<ProblemData> = (0..30)
                .map(|i| {
                    let kind = [Kind::Regular, Kind::PrintedVertex, Kind::TinyInput][i % 3];
                    random_instance(&mut rng, nv, kind)
                })
                .collect();
            let mut statuses = Vec::with_capacity(instances.len());
            let before = allocations();
            for d in &instances {
                let raw = ipm.solve(d, Some(Duration::from_secs(1)));
                statuses.push(raw.status);
            }
            let after = allocations();
            assert_eq!(after - before, 0, "warm {warm} nv {nv}: {} allocations in 30 solves", after - before);
            assert!(statuses.contains(&RawStatus::Solved), "{statuses:?}");
        }
    }
}

/// The time limit is honoured and reported as MaxTime; the iteration cap as MaxIterations.
#[test]
fn limits_are_reported() {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let data = random_instance(&mut rng, 4, Kind::Regular);
    let mut ipm = IpmSolver::default();
    let raw = ipm.solve(&data, Some(Duration::ZERO));
    assert_eq!(raw.status, RawStatus::MaxTime);
    let mut capped = IpmSolver::new(IpmSettings { max_iterations: 2, ..IpmSettings::default() });
    assert_eq!(capped.solve(&data, None).status, RawStatus::MaxIterations);
    let mut bad = data.clone();
    bad.e[0] = f64::NAN;
    assert_eq!(ipm.solve(&bad, None).status, RawStatus::SetupFailed);
    // And the solver recovers on good data afterwards.
    assert_eq!(class(ipm.solve(&data, None).status), class(ClarabelSolver::new(false).solve(&data, None).status));
}

/// A time limit bounds the solve: the run stops before an iteration that would cross it
/// (rather than at the first check after it, which overran the limit by up to an iteration).
/// Judged by the median of 21 solves, so that one pre-empted iteration does not decide it.
#[test]
fn a_time_limit_bounds_the_solve() {
    let mut rng = ChaCha8Rng::seed_from_u64(12);
    let data = random_instance(&mut rng, 4, Kind::Regular);
    let mut ipm = IpmSolver::default();
    ipm.set_warm_start(false);
    let timed = |ipm: &mut IpmSolver, limit: Option<Duration>| {
        let t0 = Instant::now();
        let raw = ipm.solve(&data, limit);
        (raw, t0.elapsed())
    };
    let mut full: Vec<(lmi::solver::RawSolve, Duration)> = (0..5).map(|_| timed(&mut ipm, None)).collect();
    full.sort_by_key(|f| f.1);
    let (raw, took) = full[2];
    assert_eq!(raw.status, RawStatus::Solved);
    assert!(raw.iterations >= 6, "{} iterations: too few to stop half way", raw.iterations);
    let limit = took / 2;
    let mut limited: Vec<(lmi::solver::RawSolve, Duration)> = (0..21).map(|_| timed(&mut ipm, Some(limit))).collect();
    limited.sort_by_key(|l| l.1);
    let (median_raw, median) = limited[10];
    assert_eq!(median_raw.status, RawStatus::MaxTime, "half the time of a full solve ({took:?}) does not solve it");
    assert!(median < limit, "median limited solve {median:?} against the limit {limit:?} (full solve {took:?}, {} iterations)", raw.iterations);
    assert!(median_raw.iterations > 0, "it stopped before its first iteration");
}

/// clarabel looks at its time limit only after each iteration; the solver passes it on
/// shortened by two of its longest mean iterations so far, so that a limited solve ends within
/// the limit. The median of 11 solves judges it, as above.
#[test]
fn a_time_limit_bounds_the_clarabel_solve() {
    let mut rng = ChaCha8Rng::seed_from_u64(12);
    let data = random_instance(&mut rng, 4, Kind::Regular);
    let mut clarabel = ClarabelSolver::new(true);
    let mut timed = |limit: Option<Duration>| {
        let t0 = Instant::now();
        let raw = clarabel.solve(&data, limit);
        (raw, t0.elapsed())
    };
    let mut full: Vec<(lmi::solver::RawSolve, Duration)> = (0..5).map(|_| timed(None)).collect();
    full.sort_by_key(|f| f.1);
    let (raw, took) = full[2];
    assert!(matches!(raw.status, RawStatus::Solved | RawStatus::AlmostSolved), "{raw:?}");
    assert!(raw.iterations >= 6, "{} iterations: too few to stop half way", raw.iterations);
    let limit = took / 2;
    let mut limited: Vec<(lmi::solver::RawSolve, Duration)> = (0..11).map(|_| timed(Some(limit))).collect();
    limited.sort_by_key(|l| l.1);
    let (median_raw, median) = limited[5];
    // stopped by the limit (clarabel then reports MaxTime, or AlmostSolved when the last point
    // meets its reduced tolerances)
    assert!(median_raw.iterations < raw.iterations, "{median_raw:?} against a full solve of {} iterations", raw.iterations);
    assert!(median < limit, "median limited solve {median:?} against the limit {limit:?} (full solve {took:?}, {} iterations)", raw.iterations);
}

/// A solve cut short by its time limit leaves the last solution as the next warm start: the
/// solve after it is the one it would have been without the cut (same iterations, same
/// point), not a cold start.
#[test]
fn a_solve_cut_by_its_time_limit_keeps_the_warm_start() {
    let problems = closed_loop_problems(Formulation::ReferenceFrame, VertexSet::Independent, 40);
    let (a, b) = (&problems[30], &problems[31]);
    let mut cut = IpmSolver::default();
    let mut uncut = IpmSolver::default();
    assert_eq!(cut.solve(a, None).status, RawStatus::Solved);
    assert_eq!(uncut.solve(a, None).status, RawStatus::Solved);
    assert_eq!(cut.solve(b, Some(Duration::ZERO)).status, RawStatus::MaxTime);
    let after_cut = cut.solve(b, None);
    let plain = uncut.solve(b, None);
    assert_eq!(after_cut.status, RawStatus::Solved);
    assert_eq!((after_cut.iterations, after_cut.x), (plain.iterations, plain.x));
    let cold = IpmSolver::default().solve(b, None);
    assert!(cold.iterations > plain.iterations, "cold {} warm {}: the warm start should save iterations here", cold.iterations, plain.iterations);
}

/// The closed-loop states of the paper scenario, as `controller bench` builds them.
fn closed_loop_problems(formulation: Formulation, vs: VertexSet, n: usize) -> Vec<ProblemData> {
    use controller::law::{model_spec, RhcController};
    use controller::offline::{make_solver, simulate_case, SolverKind};
    let config = shared::config::Config::default();
    let spec0 = model_spec(&config, Formulation::ReferenceFrame, VertexSet::Independent);
    let mut law = RhcController::new(&config, spec0, make_solver(SolverKind::Ipm), None);
    let case = shared::config::PlantCase { mass_scale: 1.0, inertia_scale: 1.0 };
    let records = simulate_case(&config, &mut law, &case, |_| Ok(()), |_, _| {}, None).unwrap();
    let spec = model_spec(&config, formulation, vs);
    let reference = config.reference.reference();
    let nominal = config.nominal().gains();
    let mut data = empty_problem(&spec);
    records
        .iter()
        .take(n)
        .map(|r| {
            let p = reference.at(r.t);
            fill_problem(&spec, &r.z, &p, p.feed_forward(&nominal).norm(), &mut data);
            data.clone()
        })
        .collect()
}

/// The control path's acceptance (`problem::accepts`, Cholesky factorisations) takes the same
/// decision as the eigenvalue verification (`problem::verify`) on solved random instances and
/// closed-loop states, and on each solution pushed across the boundary: gamma shrunk (LMI 12's
/// gamma I blocks) and Q shifted towards singular, which lowers the smallest eigenvalues through
/// -tolerance. Only a block within rounding of the tolerance may be decided differently.
#[test]
fn cholesky_acceptance_agrees_with_the_eigenvalue_verification() {
    let mut rng = ChaCha8Rng::seed_from_u64(23);
    let mut ipm = IpmSolver::new(IpmSettings::default());
    let mut instances: Vec<ProblemData> = (0..60).map(|i| random_instance(&mut rng, 1 + i % 4, [Kind::Regular, Kind::PrintedVertex, Kind::TinyInput][i % 3])).collect();
    instances.extend(closed_loop_problems(Formulation::ReferenceFrame, VertexSet::Independent, 40));
    let (mut compared, mut accepted, mut rejected, mut near) = (0, 0, 0, 0);
    for data in &instances {
        let raw = ipm.solve(data, None);
        if !matches!(raw.status, RawStatus::Solved | RawStatus::AlmostSolved) {
            continue;
        }
        let base = LmiSolution::from_x(&raw.x);
        let q_scale = base.q.symmetric_eigenvalues().min();
        for g in [1.0, 1.0 - 1e-9, 1.0 - 1e-6, 1.0 - 1e-4, 0.99, 0.9, 0.5, 0.1] {
            for shift in [0.0, 0.5, 0.999, 1.001, 2.0] {
                let s = LmiSolution { q: base.q - Matrix5::identity() * (q_scale * shift), y: base.y, gamma: base.gamma * g };
                let v = lmi::problem::verify(data, &s, VERIFY_TOL);
                let fast = lmi::problem::accepts(data, &s, VERIFY_TOL);
                compared += 1;
                let boundary = (v.min_scaled_eigenvalue + VERIFY_TOL).abs() < 1e-12 || v.q_min_eigenvalue.abs() < 1e-12 * q_scale.max(1.0);
                if boundary {
                    near += 1;
                    continue;
                }
                assert_eq!(fast, v.accepted, "gamma x{g}, Q - {shift} lambda_min(Q) I: accepts {fast}, verify {v:?}");
                if v.accepted {
                    accepted += 1;
                } else {
                    rejected += 1;
                }
            }
        }
    }
    // both decisions were exercised, on most of the pairs
    assert!(accepted >= 50 && rejected >= 50 && near * 10 < compared, "accepted {accepted}, rejected {rejected}, near the boundary {near} of {compared}");
}
