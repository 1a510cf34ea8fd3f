//! The dense kernels timed one by one on 17 x 17 (vertex-block) matrices, and some at the
//! lifted formulation's block sizes 12 and 10, for `controller bench` (`ipm_kernels_ns`), compiled with AVX2 when the processor has it, as the solver's
//! iteration is.

use std::hint::black_box;
use std::time::Instant;

use super::kernels::{chol_axpy, chol_axpy2, matmul, mul_upper_full, transpose, upper_inverse};
use super::step::{max_step, tridiagonalize};
use super::{Mat, D, DD};

/// A symmetric positive definite K x K matrix G G' + I/2 from a seeded generator (G's
/// entries uniform in [-1/2, 1/2)).
pub(super) fn pseudo_random_pd(d: usize, seed: u64) -> Mat {
    let mut st = seed;
    let mut rnd = || {
        st = st.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        ((st >> 11) as f64 / (1u64 << 53) as f64) - 0.5
    };
    let mut g = [0.0; DD];
    for k in 0..DD {
        g[k] = rnd();
    }
    let mut out = [0.0; DD];
    for r in 0..d {
        for c in 0..d {
            let mut s = 0.0;
            for k in 0..d {
                s += g[r * D + k] * g[c * D + k];
            }
            out[r * D + c] = s + if r == c { 0.5 } else { 0.0 };
        }
    }
    out
}

/// (kernel, mean nanoseconds per call): the fastest of `batches` batches of `calls` calls,
/// after a warm-up batch (the fastest batch is the one least disturbed on a shared machine).
pub fn kernel_timings(calls: usize, batches: usize) -> Vec<(&'static str, f64)> {
    #[cfg(target_arch = "x86_64")]
    {
        if std::is_x86_feature_detected!("avx2") {
            // SAFETY: the processor supports AVX2 (checked just above).
            return unsafe { timings_avx2(calls, batches) };
        }
    }
    timings(calls, batches)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn timings_avx2(calls: usize, batches: usize) -> Vec<(&'static str, f64)> {
    timings(calls, batches)
}

/// Times `$body` into `$out` as (`$name`, mean ns per call of the fastest batch). A macro, not
/// a closure: a closure is compiled with its defining function's target features, and the
/// bodies must be compiled with AVX2 in `timings_avx2`.
macro_rules! timed {
    ($out:ident, $calls:expr, $batches:expr, $name:expr, $body:block) => {{
        for _ in 0..$calls.min(1000) {
            $body
        }
        let mut best = f64::INFINITY;
        for _ in 0..$batches.max(1) {
            let t0 = Instant::now();
            for _ in 0..$calls {
                $body
            }
            best = best.min(t0.elapsed().as_secs_f64() * 1e9 / $calls.max(1) as f64);
        }
        $out.push(($name, best));
    }};
}

#[inline(always)]
fn timings(calls: usize, batches: usize) -> Vec<(&'static str, f64)> {
    let mut out = Vec::new();
    let s = pseudo_random_pd(D, 3);
    let z = pseudo_random_pd(D, 4);
    let zero = [0.0; DD];
    let mut u = [0.0; DD];
    let mut u2 = [0.0; DD];
    timed!(out, calls, batches, "chol_axpy", {
        black_box(chol_axpy::<D>(black_box(&s), &zero, 0.0, &mut u));
    });
    timed!(out, calls, batches, "chol_axpy2 (S and Z in lockstep)", {
        black_box(chol_axpy2::<D>(black_box(&s), &zero, 0.0, &mut u, black_box(&z), &zero, 0.0, &mut u2));
    });
    timed!(out, calls, batches, "chol_axpy twice (S, then Z)", {
        black_box(chol_axpy::<D>(black_box(&s), &zero, 0.0, &mut u));
        black_box(chol_axpy::<D>(black_box(&z), &zero, 0.0, &mut u2));
    });
    let mut x = [0.0; DD];
    let mut l = [0.0; DD];
    let mut o = [0.0; DD];
    chol_axpy::<D>(&s, &zero, 0.0, &mut u);
    timed!(out, calls, batches, "upper_inverse", {
        upper_inverse::<D>(black_box(&u), &mut x);
        black_box(&x);
    });
    transpose::<D>(&x, &mut l);
    timed!(out, calls, batches, "mul_upper_full (S^-1 = X X')", {
        mul_upper_full::<D>(black_box(&x), &l, &mut o);
        black_box(&o);
    });
    timed!(out, calls, batches, "matmul", {
        matmul::<D>(black_box(&s), &z, &mut o);
        black_box(&o);
    });
    let mut t: Mat;
    let mut diag = [0.0; D];
    let mut off = [0.0; D];
    timed!(out, calls, batches, "tridiagonalize", {
        t = s;
        tridiagonalize::<D>(black_box(&mut t), &mut diag, &mut off);
        black_box(&diag);
    });
    let mut dm = pseudo_random_pd(D, 4);
    for k in 0..DD {
        dm[k] = -dm[k] + 0.3 * s[k];
    }
    let (mut w1, mut w2, mut w3) = ([0.0; DD], [0.0; DD], [0.0; DD]);
    timed!(out, calls, batches, "max_step (binding: exact bound)", {
        black_box(max_step::<D>(black_box(&s), &dm, &u, 1e6, 1e-3, &mut w1, &mut w2, &mut w3));
    });
    // The block sizes of the lifted formulation (docs/measurements.md): its shared block (12)
    // and a vertex block (10), in the same storage, to weigh smaller blocks against 17.
    macro_rules! at_size {
        ($k:literal) => {{
            let s = pseudo_random_pd($k, 3);
            let z = pseudo_random_pd($k, 4);
            timed!(out, calls, batches, concat!("chol_axpy2 K=", stringify!($k)), {
                black_box(chol_axpy2::<$k>(black_box(&s), &zero, 0.0, &mut u, black_box(&z), &zero, 0.0, &mut u2));
            });
            timed!(out, calls, batches, concat!("matmul K=", stringify!($k)), {
                matmul::<$k>(black_box(&s), &z, &mut o);
                black_box(&o);
            });
            timed!(out, calls, batches, concat!("tridiagonalize K=", stringify!($k)), {
                t = s;
                tridiagonalize::<$k>(black_box(&mut t), &mut diag, &mut off);
                black_box(&diag);
            });
            let mut dm = pseudo_random_pd($k, 4);
            for k in 0..DD {
                dm[k] = -dm[k] + 0.3 * s[k];
            }
            chol_axpy::<$k>(&s, &zero, 0.0, &mut u);
            timed!(out, calls, batches, concat!("max_step K=", stringify!($k)), {
                black_box(max_step::<$k>(black_box(&s), &dm, &u, 1e6, 1e-3, &mut w1, &mut w2, &mut w3));
            });
        }};
    }
    at_size!(12);
    at_size!(10);
    out
}
