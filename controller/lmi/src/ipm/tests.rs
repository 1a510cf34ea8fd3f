//! Unit tests of the structure, the closed forms and the kernels against their definitions.

use super::bench::pseudo_random_pd;
use super::kernels::*;
use super::step::max_step;
use super::*;
use crate::problem::ProblemData;
use nalgebra::Matrix5;

/// `problem`'s sample with every A pulled towards 0.8 I, which the kernels' tests need.
fn data(nv: usize) -> ProblemData {
    let mut d = crate::problem::tests::sample_data(nv);
    for v in d.vertices.iter_mut() {
        v.a = Matrix5::from_fn(|r, c| v.a[(r, c)] * 0.3 + if r == c { 0.8 } else { 0.0 });
    }
    d
}

fn inverse_of(m: &Mat, d: usize) -> Mat {
    let (mut u, mut ui, mut li, mut inv) = ([0.0; DD], [0.0; DD], [0.0; DD], [0.0; DD]);
    assert!(by_dim!(d, chol_axpy(m, &[0.0; DD], 0.0, &mut u)));
    by_dim!(d, upper_inverse(&u, &mut ui));
    by_dim!(d, transpose(&ui, &mut li));
    by_dim!(d, mul_upper_full(&ui, &li, &mut inv));
    inv
}

#[test]
fn inverse_kernels() {
    for d in [D0, D1, D] {
        let m = pseudo_random_pd(d, 17 + d as u64);
        let inv = inverse_of(&m, d);
        let mut p = [0.0; DD];
        by_dim!(d, matmul(&m, &inv, &mut p));
        for r in 0..d {
            for c in 0..d {
                let e = if r == c { 1.0 } else { 0.0 };
                assert!((p[r * D + c] - e).abs() < 1e-9, "d {d} ({r},{c}) {}", p[r * D + c]);
            }
        }
    }
}

/// The rank-2 structure reproduces every F_i of the BlockLmi, and the structured Schur
/// complement (generic and closed-form vertex versions) equals the brute-force
/// tr(F_i Z F_j S^-1).
#[test]
fn structured_schur_matches_brute_force() {
    let d = data(2);
    let mut solver = IpmSolver::default();
    solver.setup(&d);
    let lmi = solver.lmi.clone().unwrap();
    for (b, blk) in solver.blocks.iter_mut().enumerate() {
        let dim = blk.dim;
        // F_i from the pairs.
        let mut fi = vec![[0.0; DD]; NV];
        for i in 0..NV {
            let (lo, hi) = blk.prange[i];
            for k in lo..hi {
                let p = blk.pairs[k as usize];
                for r in 0..dim {
                    for c in 0..dim {
                        fi[i][r * D + c] += p.w
                            * (blk.vecs[p.u as usize][r] * blk.vecs[p.v as usize][c]
                                + blk.vecs[p.v as usize][r] * blk.vecs[p.u as usize][c]);
                    }
                }
            }
            let mut e = [0.0; NV];
            e[i] = 1.0;
            let mut direct = [0.0; DD];
            IpmSolver::forward(&lmi, blk.geo(), &blk.f0, &blk.kj, &e, 0.0, &mut direct);
            for k in 0..DD {
                assert!((direct[k] - fi[i][k]).abs() < 1e-12, "block {b} var {i}");
            }
        }
        blk.z = pseudo_random_pd(dim, 7 + b as u64);
        blk.s = pseudo_random_pd(dim, 99 + b as u64);
        blk.sinv = inverse_of(&blk.s, dim);
        let mut brute = [0.0; NV * NV];
        for i in 0..NV {
            let mut t1 = [0.0; DD];
            let mut t2 = [0.0; DD];
            by_dim!(dim, matmul(&fi[i], &blk.z, &mut t1));
            for j in 0..NV {
                by_dim!(dim, matmul(&fi[j], &blk.sinv, &mut t2));
                let mut tr = 0.0;
                for r in 0..dim {
                    for c in 0..dim {
                        tr += t1[r * D + c] * t2[c * D + r];
                    }
                }
                brute[i * NV + j] += tr;
            }
        }
        let mut h = [0.0; NV * NV];
        IpmSolver::schur_block(blk, &mut h);
        let mut hv = [0.0; NV * NV];
        if blk.vertex {
            IpmSolver::gram_vertex(blk);
            IpmSolver::schur_vertex(blk, &mut hv);
        } else {
            IpmSolver::schur_small(blk, &mut hv);
        }
        for i in 0..NV {
            for j in 0..NV {
                let (a, bb) = (h[i * NV + j], brute[i * NV + j]);
                assert!((a - bb).abs() <= 1e-9 * (1.0 + bb.abs()), "block {b} H[{i},{j}] {a} vs {bb}");
                let v = hv[i * NV + j];
                assert!((v - bb).abs() <= 1e-9 * (1.0 + bb.abs()), "closed-form block {b} H[{i},{j}] {v} vs {bb}");
            }
        }
    }
}

/// The closed-form vertex forward map and adjoint equal the entry-list versions.
#[test]
fn vertex_forward_and_adjoint_match_entries() {
    let d = data(3);
    let mut solver = IpmSolver::default();
    solver.setup(&d);
    let lmi = solver.lmi.clone().unwrap();
    let mut x = [0.0; NV];
    for (i, v) in x.iter_mut().enumerate() {
        *v = ((i * 7 + 3) as f64 * 0.77).sin();
    }
    for blk in solver.blocks.iter().filter(|b| b.vertex) {
        let (mut a, mut b) = ([0.0; DD], [0.0; DD]);
        IpmSolver::forward_vertex(&blk.kj, &x, &mut a);
        IpmSolver::forward_entries(&lmi, blk.geo(), &blk.f0, &x, 1.0, &mut b);
        for k in 0..DD {
            assert!((a[k] - b[k]).abs() < 1e-12, "forward entry {k}: {} vs {}", a[k], b[k]);
        }
        let xm = pseudo_random_pd(D, 5);
        let (mut fa, mut fb) = ([0.0; NV], [0.0; NV]);
        IpmSolver::adjoint_vertex(&blk.kj, &xm, &mut fa);
        IpmSolver::adjoint_entries(&lmi, blk, &xm, &mut fb);
        for i in 0..NV {
            assert!((fa[i] - fb[i]).abs() < 1e-10 * (1.0 + fb[i].abs()), "adjoint {i}: {} vs {}", fa[i], fb[i]);
        }
    }
}

/// The arrow product skips only exact zeros of F(x) + c I.
#[test]
fn arrow_product_matches_full() {
    let d = data(1);
    let mut solver = IpmSolver::default();
    solver.setup(&d);
    let blk = &solver.blocks[2];
    let mut x = [0.0; NV];
    for (i, v) in x.iter_mut().enumerate() {
        *v = ((i * 5 + 1) as f64 * 0.61).cos();
    }
    let mut a = [0.0; DD];
    IpmSolver::forward_vertex(&blk.kj, &x, &mut a);
    for r in 0..D {
        a[r * D + r] -= 0.3;
    }
    let b = pseudo_random_pd(D, 9);
    let (mut full, mut arrow) = ([0.0; DD], [0.0; DD]);
    matmul::<D>(&a, &b, &mut full);
    matmul_arrow(&a, &b, &mut arrow);
    assert_eq!(full, arrow);
}

#[test]
fn max_step_matches_definition() {
    let d = 17;
    let s = pseudo_random_pd(d, 3);
    let mut dm = pseudo_random_pd(d, 4);
    for k in 0..DD {
        dm[k] = -dm[k] + 0.3 * s[k];
    }
    let (mut u, mut l, mut t1, mut t2, mut t3) = ([0.0; DD], [0.0; DD], [0.0; DD], [0.0; DD], [0.0; DD]);
    assert!(chol_axpy::<17>(&s, &dm, 0.0, &mut u));
    let a = max_step::<17>(&s, &dm, &u, 1e6, 1e-9, &mut t1, &mut t2, &mut t3);
    assert!(a > 0.0 && a < 1e6);
    assert!(chol_axpy::<17>(&s, &dm, a * (1.0 - 1e-9), &mut l), "inside at {a}");
    assert!(!chol_axpy::<17>(&s, &dm, a * (1.0 + 1e-6), &mut l), "outside beyond {a}");
    // Coarse accuracy stays below the bound, within rtol.
    let coarse = max_step::<17>(&s, &dm, &u, 1e6, 1e-2, &mut t1, &mut t2, &mut t3);
    assert!(coarse <= a * (1.0 + 1e-9) && coarse >= a * (1.0 - 1.1e-2), "{coarse} vs {a}");
    assert_eq!(max_step::<17>(&s, &s, &u, 5.0, 1e-3, &mut t1, &mut t2, &mut t3), 5.0);
    // A cap below the bound is returned as is.
    assert_eq!(max_step::<17>(&s, &dm, &u, 0.5 * a, 1e-3, &mut t1, &mut t2, &mut t3), 0.5 * a);
}

#[test]
fn an_iteration_starts_only_if_it_is_expected_to_end_within_the_limit() {
    use super::iterate::another_iteration_fits;
    use std::time::Duration;
    let us = Duration::from_micros;
    // no iteration measured yet: as long as time is left
    assert!(another_iteration_fits(us(899), Duration::ZERO, us(900)));
    assert!(!another_iteration_fits(us(900), Duration::ZERO, us(900)));
    // one more iteration of 70 us would end at 900 us or later: stop now
    assert!(another_iteration_fits(us(829), us(70), us(900)));
    assert!(!another_iteration_fits(us(830), us(70), us(900)));
    // a pre-empted iteration (seconds) stops the run, and nothing overflows
    assert!(!another_iteration_fits(us(100), Duration::MAX, us(900)));
}
