//! What a campaign varies and how its cases are drawn: plain data in, plain data out.
//!
//! A case is drawn from the campaign's seed alone (one ChaCha stream, cases in order), so the
//! same seed gives the same cases whatever runs them; each run's measurement noise has its
//! own stream (the run's index), so it does not depend on which thread runs it either.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

/// Most runs one campaign may hold (`--runs`, or the grid's size).
pub const MAX_RUNS: usize = 100_000;
/// Largest input delay in periods (`--input-delay`).
pub const MAX_DELAY_PERIODS: u32 = 100;
/// Plausible range of a parameter scale (as `simulation.cases` accepts).
pub const SCALE_BOUNDS: (f64, f64) = (1e-3, 1e3);

/// Why a range option (`--mass-scale`, `--input-delay`, ...) was refused; clap names the option.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SpanError {
    #[error("'{0}' is not a number")]
    NotANumber(String),
    #[error("'{0}' is not finite")]
    NotFinite(String),
    #[error("'{0}' is not a whole number of periods >= 0")]
    NotAWholeNumber(String),
    #[error("{0} is above the cap of {MAX_DELAY_PERIODS} periods")]
    AboveCap(u32),
    #[error("{0} is inverted: LO must be < HI")]
    Inverted(String),
    #[error("{0} is empty: LO must be < HI")]
    Empty(String),
    #[error("{span} is empty: LO must be < HI (write one value, {value}, for a fixed one)")]
    EmptyReal { span: String, value: f64 },
    #[error("[{lo}, {hi}] must lie within [{min:e}, {max:e}] (a scale is a positive multiple of nominal)")]
    OutOfBounds { lo: f64, hi: f64, min: f64, max: f64 },
}

/// A closed interval [lo, hi] with lo < hi, or one fixed value (lo == hi).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Span {
    pub lo: f64,
    pub hi: f64,
}

impl Span {
    pub fn fixed(v: f64) -> Span {
        Span { lo: v, hi: v }
    }

    pub fn is_fixed(&self) -> bool {
        self.lo == self.hi
    }

    /// `LO..HI` or a single value `V`. An inverted (`2..1`) or empty (`1..1`) range is refused.
    pub fn parse(s: &str) -> Result<Span, SpanError> {
        let num = |t: &str| -> Result<f64, SpanError> {
            let v: f64 = t.trim().parse().map_err(|_| SpanError::NotANumber(t.into()))?;
            if v.is_finite() { Ok(v) } else { Err(SpanError::NotFinite(t.into())) }
        };
        match s.split_once("..") {
            None => Ok(Span::fixed(num(s)?)),
            Some((a, b)) => {
                let (lo, hi) = (num(a)?, num(b)?);
                if lo > hi {
                    Err(SpanError::Inverted(s.into()))
                } else if lo == hi {
                    Err(SpanError::EmptyReal { span: s.into(), value: lo })
                } else {
                    Ok(Span { lo, hi })
                }
            }
        }
    }

    /// Both ends within [min, max].
    pub fn check_within(&self, min: f64, max: f64) -> Result<(), SpanError> {
        if self.lo >= min && self.hi <= max {
            Ok(())
        } else {
            Err(SpanError::OutOfBounds { lo: self.lo, hi: self.hi, min, max })
        }
    }

    /// The point at u in [0, 1) of the span.
    fn at(&self, u: f64) -> f64 {
        if self.is_fixed() { self.lo } else { self.lo + (self.hi - self.lo) * u }
    }

    /// The i-th of k evenly spaced points (k >= 2), ends included.
    fn grid_point(&self, i: usize, k: usize) -> f64 {
        if self.is_fixed() || i == 0 {
            self.lo
        } else if i + 1 == k {
            self.hi
        } else {
            self.lo + (self.hi - self.lo) * i as f64 / (k - 1) as f64
        }
    }
}

/// An integer interval of input delays in periods.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct DelaySpan {
    pub lo: u32,
    pub hi: u32,
}

impl DelaySpan {
    /// `LO..HI` (inclusive) or one value.
    pub fn parse(s: &str) -> Result<DelaySpan, SpanError> {
        let num = |t: &str| -> Result<u32, SpanError> {
            let v: u32 = t.trim().parse().map_err(|_| SpanError::NotAWholeNumber(t.into()))?;
            if v <= MAX_DELAY_PERIODS { Ok(v) } else { Err(SpanError::AboveCap(v)) }
        };
        match s.split_once("..") {
            None => num(s).map(|v| DelaySpan { lo: v, hi: v }),
            Some((a, b)) => {
                let (lo, hi) = (num(a)?, num(b)?);
                if lo > hi {
                    Err(SpanError::Inverted(s.into()))
                } else if lo == hi {
                    Err(SpanError::Empty(s.into()))
                } else {
                    Ok(DelaySpan { lo, hi })
                }
            }
        }
    }

    /// The delay at u in [0, 1): every value of the range equally likely.
    fn at(&self, u: f64) -> u32 {
        let n = (self.hi - self.lo) as f64 + 1.0;
        (self.lo + (u * n) as u32).min(self.hi)
    }
}

/// How cases are drawn.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Sampling {
    /// Independent uniform draws from every range (seeded).
    Random,
    /// Every combination of `points` evenly spaced values per ranged scale and every delay in
    /// the delay range; perturbations are still drawn (seeded).
    Grid,
}

/// What a campaign varies.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Space {
    pub mass_scale: Span,
    pub inertia_scale: Span,
    pub wheel_radius_scale: Span,
    pub half_axle_scale: Span,
    pub input_delay: DelaySpan,
    /// Half-widths of the uniform perturbation of z(0) = [x, y, phi, v, omega].
    pub initial_perturbation: [f64; 5],
}

/// One drawn case: the true parameters as multiples of nominal, the perturbation of z(0) and
/// the input delay.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Case {
    pub run: usize,
    pub mass_scale: f64,
    pub inertia_scale: f64,
    pub wheel_radius_scale: f64,
    pub half_axle_scale: f64,
    pub initial_offset: [f64; 5],
    pub input_delay_periods: u32,
}

impl Case {
    /// The mass and inertia scales that give the same dynamics: the model sees only
    /// beta = 1/(r m) and alpha = l/(r I), so r and l fold into m' = r m and I' = r I / l.
    pub fn effective_scales(&self) -> (f64, f64) {
        (self.mass_scale * self.wheel_radius_scale, self.inertia_scale * self.wheel_radius_scale / self.half_axle_scale)
    }
}

/// How many runs `sampling` gives (`runs` for random, the grid's size for grid).
pub fn run_count(space: &Space, sampling: Sampling, runs: usize, grid_points: usize) -> usize {
    match sampling {
        Sampling::Random => runs,
        Sampling::Grid => grid_axes(space, grid_points).iter().try_fold(1usize, |n, &k| n.checked_mul(k)).unwrap_or(usize::MAX),
    }
}

/// Points per grid axis: mass, inertia, wheel radius, half axle, delay.
fn grid_axes(space: &Space, k: usize) -> [usize; 5] {
    let pts = |s: &Span| if s.is_fixed() { 1 } else { k };
    let d = &space.input_delay;
    [
        pts(&space.mass_scale),
        pts(&space.inertia_scale),
        pts(&space.wheel_radius_scale),
        pts(&space.half_axle_scale),
        (d.hi - d.lo) as usize + 1,
    ]
}

/// Uniform draws per case, whatever is ranged: mass, inertia, wheel radius, half axle,
/// delay, then the five z(0) offsets. A fixed count keeps the cases of a seed the same when
/// another option changes (the same plants with and without a delay range).
const DRAWS_PER_CASE: usize = 10;

/// Every case of the campaign, in run order. `n` is [`run_count`]'s.
pub fn draw_cases(space: &Space, sampling: Sampling, n: usize, grid_points: usize, seed: u64) -> Vec<Case> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let axes = grid_axes(space, grid_points);
    (0..n)
        .map(|run| {
            let u: [f64; DRAWS_PER_CASE] = std::array::from_fn(|_| rng.gen::<f64>());
            let (m, i, r, l, d) = match sampling {
                Sampling::Random => (
                    space.mass_scale.at(u[0]),
                    space.inertia_scale.at(u[1]),
                    space.wheel_radius_scale.at(u[2]),
                    space.half_axle_scale.at(u[3]),
                    space.input_delay.at(u[4]),
                ),
                Sampling::Grid => {
                    // mixed radix, mass slowest
                    let mut idx = [0usize; 5];
                    let mut rest = run;
                    for a in (0..5).rev() {
                        idx[a] = rest % axes[a];
                        rest /= axes[a];
                    }
                    (
                        space.mass_scale.grid_point(idx[0], axes[0]),
                        space.inertia_scale.grid_point(idx[1], axes[1]),
                        space.wheel_radius_scale.grid_point(idx[2], axes[2]),
                        space.half_axle_scale.grid_point(idx[3], axes[3]),
                        space.input_delay.lo + idx[4] as u32,
                    )
                }
            };
            let mut initial_offset = [0.0; 5];
            for (k, (o, w)) in initial_offset.iter_mut().zip(space.initial_perturbation).enumerate() {
                *o = if w > 0.0 { w * (2.0 * u[5 + k] - 1.0) } else { 0.0 };
            }
            Case { run, mass_scale: m, inertia_scale: i, wheel_radius_scale: r, half_axle_scale: l, initial_offset, input_delay_periods: d }
        })
        .collect()
}

/// The noise stream of one run: independent of the case stream and of the other runs.
pub fn noise_rng(seed: u64, run: usize) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(run as u64 + 1);
    rng
}

/// One standard normal draw (Box-Muller; `1 - u` keeps the logarithm finite).
pub fn standard_normal(rng: &mut impl Rng) -> f64 {
    let u1: f64 = 1.0 - rng.gen::<f64>();
    let u2: f64 = rng.gen();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn space() -> Space {
        Space {
            mass_scale: Span { lo: 0.5, hi: 2.0 },
            inertia_scale: Span { lo: 0.5, hi: 2.0 },
            wheel_radius_scale: Span::fixed(1.0),
            half_axle_scale: Span::fixed(1.0),
            input_delay: DelaySpan { lo: 0, hi: 2 },
            initial_perturbation: [0.1, 0.1, 0.0, 0.0, 0.0],
        }
    }

    #[test]
    fn spans_parse_and_refuse_empty_or_inverted() {
        assert_eq!(Span::parse("0.5..2").unwrap(), Span { lo: 0.5, hi: 2.0 });
        assert_eq!(Span::parse("1.25").unwrap(), Span::fixed(1.25));
        assert!(Span::parse("2..1").unwrap_err().to_string().contains("inverted"));
        assert!(Span::parse("1..1").unwrap_err().to_string().contains("empty"));
        assert!(Span::parse("a..1").is_err() && Span::parse("nan").is_err() && Span::parse("1..inf").is_err());
        assert!(Span::parse("-1..2").unwrap().check_within(SCALE_BOUNDS.0, SCALE_BOUNDS.1).is_err());
        assert_eq!(DelaySpan::parse("0..3").unwrap(), DelaySpan { lo: 0, hi: 3 });
        assert!(DelaySpan::parse("3..1").is_err() && DelaySpan::parse("-1").is_err());
        assert!(DelaySpan::parse(&(MAX_DELAY_PERIODS + 1).to_string()).unwrap_err().to_string().contains("cap"));
    }

    #[test]
    fn random_cases_stay_in_range_and_repeat_with_the_seed() {
        let s = space();
        let a = draw_cases(&s, Sampling::Random, 500, 0, 7);
        assert_eq!(a, draw_cases(&s, Sampling::Random, 500, 0, 7));
        assert_ne!(a, draw_cases(&s, Sampling::Random, 500, 0, 8));
        for c in &a {
            assert!((0.5..=2.0).contains(&c.mass_scale) && (0.5..=2.0).contains(&c.inertia_scale));
            assert!(c.wheel_radius_scale == 1.0 && c.input_delay_periods <= 2);
            assert!(c.initial_offset[0].abs() <= 0.1 && c.initial_offset[2] == 0.0);
        }
        // every delay of the range occurs
        assert!((0..=2).all(|d| a.iter().any(|c| c.input_delay_periods == d)));
        // the same plants when another option is ranged
        let fixed_delay = Space { input_delay: DelaySpan { lo: 0, hi: 0 }, ..s.clone() };
        let b = draw_cases(&fixed_delay, Sampling::Random, 500, 0, 7);
        assert!(a.iter().zip(&b).all(|(x, y)| x.mass_scale == y.mass_scale && x.initial_offset == y.initial_offset));
        // a prefix of a longer campaign is the shorter one
        assert_eq!(&draw_cases(&s, Sampling::Random, 600, 0, 7)[..500], &a[..]);
    }

    #[test]
    fn grid_covers_every_combination_once() {
        let s = space();
        let n = run_count(&s, Sampling::Grid, 0, 4);
        assert_eq!(n, 4 * 4 * 3);
        let cases = draw_cases(&s, Sampling::Grid, n, 4, 1);
        let mut keys: Vec<(u64, u64, u32)> = cases.iter().map(|c| (c.mass_scale.to_bits(), c.inertia_scale.to_bits(), c.input_delay_periods)).collect();
        keys.sort();
        keys.dedup();
        assert_eq!(keys.len(), n);
        assert!(cases.iter().any(|c| c.mass_scale == 0.5 && c.inertia_scale == 2.0));
        assert!(cases.iter().any(|c| c.mass_scale == 2.0 && c.inertia_scale == 0.5));
    }

    #[test]
    fn effective_scales_give_the_same_gains() {
        let c = Case { run: 0, mass_scale: 1.2, inertia_scale: 1.1, wheel_radius_scale: 1.05, half_axle_scale: 0.9, initial_offset: [0.0; 5], input_delay_periods: 0 };
        let p = shared::model::RobotParams::LABMATE;
        let full = shared::model::RobotParams {
            mass_kg: p.mass_kg * 1.2,
            inertia_kgm2: p.inertia_kgm2 * 1.1,
            wheel_radius_m: p.wheel_radius_m * 1.05,
            half_axle_m: p.half_axle_m * 0.9,
        }
        .gains();
        let (m, i) = c.effective_scales();
        let folded = p.with_scales(m, i).gains();
        assert!((full.beta / folded.beta - 1.0).abs() < 1e-14 && (full.alpha / folded.alpha - 1.0).abs() < 1e-14);
    }

    #[test]
    fn normal_draws_have_unit_variance() {
        let mut rng = noise_rng(3, 0);
        let xs: Vec<f64> = (0..20_000).map(|_| standard_normal(&mut rng)).collect();
        let mean = xs.iter().sum::<f64>() / xs.len() as f64;
        let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / xs.len() as f64;
        assert!(mean.abs() < 0.03 && (var - 1.0).abs() < 0.05, "{mean} {var}");
        let mut other = noise_rng(3, 1);
        assert_ne!(standard_normal(&mut noise_rng(3, 0)), standard_normal(&mut other));
    }
}
