//! Run-time assurance: does the rig stay inside the polytope the controller was designed for?
//!
//! Three pieces, all functions of plain data (docs/assurance.md has the derivations and the
//! measured figures):
//! - the **certificate monitor**: at step k+1, with Q, gamma of the certificate in force at
//!   step k and the applied input error u_k, the measured decrease margin
//!   `V_k(e_{k+1}) - V_k(e_k) + e_k' Q1 e_k + u_k' R u_k` with `V_k(e) = gamma e' Q^-1 e`
//!   (<= 0 when Kothare's LMI (12) holds for the real transition, up to the linearisation
//!   error), and the ellipsoid value `e_k' Q_k^-1 e_k` (<= 1 by LMI (13) for a fresh solve);
//!   errors in the formulation's own coordinates, those the gain multiplies;
//! - the **parameter estimate**: v and omega integrate exactly under zero-order hold
//!   (v_{k+1} = v_k + T beta u1_k, omega_{k+1} = omega_k + T alpha u2_k), so beta and alpha
//!   are the slopes of two scalar regressions, estimated by recursive least squares with
//!   forgetting, with a standard error from the residuals (which absorb measurement noise);
//! - the **verdict**: `outside_design` when the decrease is violated in N of the last M judged
//!   steps, or an estimate lies beyond its design interval by more than its uncertainty;
//!   cleared after `clear_steps` steps with neither cause.
//!
//! Per step: fixed-size arithmetic, no allocation (checked in `controller bench`).

use hdrhistogram::Histogram;
use nalgebra::{Matrix2, Matrix5, Vector5};
use serde::Serialize;
use shared::assurance::AssuranceConfig;
use shared::config::{Config, Interval};
use shared::model::{Input, State, IOMEGA, IV};
use shared::records::Percentiles;
use shared::config::Formulation;
use shared::model::IPHI;
use lmi::formulation::model_error;

use crate::law::{Certificate, ControlOutput};

/// `(margin, required)` of one transition e0 -> e1 under input error u: margin =
/// V(e1) - V(e0) + required, required = e0' Q1 e0 + u' R u. None when Q is not positive
/// definite or gamma not finite.
pub fn decrease_margin(cert: &Certificate, q1: &Matrix5<f64>, r: &Matrix2<f64>, e0: &Vector5<f64>, e1: &Vector5<f64>, u: &Input) -> Option<(f64, f64)> {
    let chol = cert.q.cholesky()?;
    if !cert.gamma.is_finite() {
        return None;
    }
    let v = |e: &Vector5<f64>| cert.gamma * e.dot(&chol.solve(e));
    let required = e0.dot(&(q1 * e0)) + u.dot(&(r * u));
    Some((v(e1) - v(e0) + required, required))
}

/// e' Q^-1 e (None when Q is not positive definite).
pub fn ellipsoid_value(q: &Matrix5<f64>, e: &Vector5<f64>) -> Option<f64> {
    q.cholesky().map(|c| e.dot(&c.solve(e)))
}

/// An estimate and its standard error.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Estimate {
    pub value: f64,
    pub sigma: f64,
}

/// Recursive least squares for y = theta x with exponential forgetting: the sums are
/// discounted by lambda each step, so the estimate follows the last ~1 / (1 - lambda) steps.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ScalarRls {
    lambda: f64,
    sxx: f64,
    sxy: f64,
    syy: f64,
    /// Effective number of samples (sum of the weights).
    n: f64,
}

impl ScalarRls {
    pub fn new(lambda: f64) -> ScalarRls {
        ScalarRls { lambda, sxx: 0.0, sxy: 0.0, syy: 0.0, n: 0.0 }
    }

    pub fn update(&mut self, x: f64, y: f64) {
        if !(x.is_finite() && y.is_finite()) {
            return;
        }
        let l = self.lambda;
        self.sxx = l * self.sxx + x * x;
        self.sxy = l * self.sxy + x * y;
        self.syy = l * self.syy + y * y;
        self.n = l * self.n + 1.0;
    }

    pub fn effective_samples(&self) -> f64 {
        self.n
    }

    /// theta = Sxy / Sxx with sigma^2 = s^2 / Sxx, s^2 the weighted residual variance; None
    /// before two samples or without excitation.
    pub fn estimate(&self) -> Option<Estimate> {
        if self.n < 2.0 || self.sxx <= f64::MIN_POSITIVE {
            return None;
        }
        let value = self.sxy / self.sxx;
        let residual = (self.syy - self.sxy * value).max(0.0);
        let s2 = residual / (self.n - 1.0);
        Some(Estimate { value, sigma: (s2 / self.sxx).sqrt() })
    }
}

/// The estimate lies beyond the interval by more than `sigmas` standard errors plus
/// `margin` x the interval's nearer bound.
pub fn beyond_interval(e: &Estimate, design: &Interval, sigmas: f64, margin: f64) -> bool {
    let allowance = |bound: f64| sigmas * e.sigma + margin * bound.abs();
    e.value < design.min - allowance(design.min) || e.value > design.max + allowance(design.max)
}

/// Why the rig was judged outside the design.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum OutsideCause {
    /// The decrease was violated in N of the last M judged steps.
    Decrease,
    /// The beta = 1/(r m) estimate is outside its interval beyond its uncertainty.
    Beta,
    /// The alpha = l/(r I) estimate is outside its interval beyond its uncertainty.
    Alpha,
}

impl OutsideCause {
    pub fn name(&self) -> &'static str {
        match self {
            OutsideCause::Decrease => "decrease",
            OutsideCause::Beta => "beta",
            OutsideCause::Alpha => "alpha",
        }
    }
}

/// A change of the verdict at this step.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum VerdictEvent {
    Raised(OutsideCause),
    Cleared,
}

/// What the monitor found at one step (the columns it adds to `trajectory.csv`).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct AssuranceStep {
    /// Margin of the previous step's certificate over the transition that ended here.
    pub decrease_margin: Option<f64>,
    /// margin / required decrease.
    pub relative_margin: Option<f64>,
    /// e' Q^-1 e with this step's certificate.
    pub ellipsoid: Option<f64>,
    pub beta: Option<Estimate>,
    pub alpha: Option<Estimate>,
    pub outside: bool,
    pub event: Option<VerdictEvent>,
    /// `assurance.window` samples have now passed without a transition to check (consecutive
    /// sequence numbers, the previous answer applied): from here on nothing is being judged
    /// until one comes. Raised once per such stretch.
    pub unchecked: bool,
}

/// One control step as the monitor needs it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Observation {
    /// Sample number: a transition is used only from seq to seq + 1.
    pub seq: u64,
    pub z: State,
    /// The error in the formulation's coordinates, and the input error u_e the law applied.
    pub e_model: Vector5<f64>,
    pub u_e: Input,
    /// The whole input u = u_d + u_e sent for this sample.
    pub u: Input,
    pub certificate: Option<Certificate>,
    /// The law bounded this step's input error to the input limit, so u_e is not F e: the
    /// certificate's decrease is for u = F e and does not speak for the transition that follows.
    pub input_clamped: bool,
    /// The period that ended with this sample applied the previous answer (no hold, no safe
    /// state, no skipped period); always true off line.
    pub previous_applied: bool,
}

/// N-of-M window over the last M samples (M <= 64): one bit per sample, set when that
/// sample's transition was judged and violated the decrease. Samples not judged (noise floor,
/// far from the reference, held, clamped) and samples the monitor never saw (skipped periods)
/// age the window like any other, so violations far apart in time do not add up.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
struct Window {
    bits: u64,
}

impl Window {
    /// Moves the window on by `samples` (>= 1) and records the newest one.
    fn push(&mut self, violated: bool, m: u32, samples: u64) {
        let mask = if m >= 64 { u64::MAX } else { (1u64 << m) - 1 };
        let shifted = if samples >= 64 { 0 } else { self.bits << samples };
        self.bits = (shifted | u64::from(violated)) & mask;
    }
    fn count(&self) -> u32 {
        self.bits.count_ones()
    }
}

/// Percentiles of a signed quantity in bounded memory: |x| in two histograms by sign
/// (3 significant digits, values below 1e-9 count as 1e-9).
struct SignedHistogram {
    neg: Histogram<u64>,
    pos: Histogram<u64>,
    max: f64,
}

const HIST_SCALE: f64 = 1e9;

impl SignedHistogram {
    fn new() -> SignedHistogram {
        let h = || Histogram::new_with_bounds(1, 1_000_000_000_000_000, 3).expect("static histogram bounds are valid");
        SignedHistogram { neg: h(), pos: h(), max: f64::NEG_INFINITY }
    }
    fn record(&mut self, x: f64) {
        if !x.is_finite() {
            return;
        }
        self.max = self.max.max(x);
        let v = (x.abs() * HIST_SCALE).clamp(1.0, 1e18) as u64;
        if x < 0.0 { self.neg.saturating_record(v) } else { self.pos.saturating_record(v) }
    }
    fn quantile(&self, q: f64) -> f64 {
        let (nn, np) = (self.neg.len(), self.pos.len());
        let n = nn + np;
        let rank = ((q * n as f64).ceil() as u64).clamp(1, n);
        if rank <= nn {
            -(self.neg.value_at_quantile((nn - rank + 1) as f64 / nn as f64) as f64) / HIST_SCALE
        } else {
            self.pos.value_at_quantile((rank - nn) as f64 / np as f64) as f64 / HIST_SCALE
        }
    }
    fn percentiles(&self) -> Option<Percentiles> {
        (self.neg.len() + self.pos.len() > 0).then(|| Percentiles { p50: self.quantile(0.5), p99: self.quantile(0.99), max: self.max })
    }
}

/// One estimated gain against its design interval, as the summary reports it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct GainReport {
    /// Last estimate (None: never enough excitation).
    pub estimate: Option<f64>,
    pub sigma: Option<f64>,
    pub design_min: f64,
    pub design_max: f64,
    /// Steps at which the estimate was judged outside the interval.
    pub outside_steps: u64,
}

/// The `assurance` object of a summary.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct AssuranceSummary {
    pub enabled: bool,
    /// Transitions with a certificate and the previous answer applied.
    pub checked_steps: u64,
    /// Of those, the ones above the noise floor (`assurance.min_decrease`), and the judged
    /// ones that violated the decrease beyond `assurance.decrease_tolerance`.
    pub judged_steps: u64,
    pub decrease_violations: u64,
    pub decrease_margin: Option<Percentiles>,
    pub relative_margin: Option<Percentiles>,
    pub ellipsoid: Option<Percentiles>,
    pub beta: GainReport,
    pub alpha: GainReport,
    /// `outside_design` events raised and cleared.
    pub outside_design_events: u64,
    pub outside_design_cleared: u64,
    pub first_detection_step: Option<u64>,
    pub first_detection_t: Option<f64>,
    pub first_detection_cause: Option<OutsideCause>,
    pub outside_steps: u64,
    pub outside_at_end: bool,
    /// Samples observed, and the transitions among them the monitor could use (consecutive
    /// sequence numbers with the previous answer applied). A rig that never publishes
    /// consecutive samples, or a loop that holds all the time, gives none: nothing is then
    /// checked, and `unchecked_stretches` says so.
    pub observed_samples: u64,
    pub transitions: u64,
    /// Stretches of at least `assurance.window` samples without a transition, and the longest
    /// such stretch (samples).
    pub unchecked_stretches: u64,
    pub longest_unchecked_samples: u64,
}

/// What `controller run` does when `outside_design` is raised.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum OutsideDesignAction {
    /// Record the event (summary, events, trajectory.csv) and keep controlling.
    #[default]
    Report,
    /// Answer every later sample with the safe-state command (latched for the run).
    SafeState,
    /// Answer the sample, then exit with code 5.
    Exit,
}

/// Exit code of `controller run --on-outside-design exit` (docs/faults.md, *Exit codes*).
pub const OUTSIDE_DESIGN_EXIT_CODE: u8 = 5;

/// The previous step, kept for the next transition.
#[derive(Debug, Clone, Copy)]
struct Previous {
    seq: u64,
    z: State,
    e_model: Vector5<f64>,
    u_e: Input,
    u: Input,
    certificate: Option<Certificate>,
    input_clamped: bool,
}

/// The monitor, estimator and verdict of one run. `observe` is O(1) and allocation-free.
pub struct AssuranceMonitor {
    cfg: AssuranceConfig,
    q1: Matrix5<f64>,
    r: Matrix2<f64>,
    period_s: f64,
    beta_design: Interval,
    alpha_design: Interval,
    beta: ScalarRls,
    alpha: ScalarRls,
    window: Window,
    previous: Option<Previous>,
    outside: bool,
    quiet_steps: u32,
    // summary
    checked: u64,
    judged: u64,
    violations: u64,
    margins: SignedHistogram,
    relative: SignedHistogram,
    ellipsoids: SignedHistogram,
    beta_outside: u64,
    alpha_outside: u64,
    raised: u64,
    cleared: u64,
    first: Option<(u64, f64, OutsideCause)>,
    outside_steps: u64,
    last_beta: Option<Estimate>,
    last_alpha: Option<Estimate>,
    observed: u64,
    transitions: u64,
    since_transition: u64,
    unchecked_stretches: u64,
    longest_unchecked: u64,
}

impl AssuranceMonitor {
    pub fn new(config: &Config) -> AssuranceMonitor {
        let nominal = config.nominal();
        let cfg = config.assurance.clone();
        AssuranceMonitor {
            q1: Matrix5::from_fn(|i, j| config.weights.q1[i][j]),
            r: Matrix2::from_fn(|i, j| config.weights.r[i][j]),
            period_s: config.simulation.period_s,
            beta_design: config.uncertainty.beta_interval(&nominal),
            alpha_design: config.uncertainty.alpha_interval(&nominal),
            beta: ScalarRls::new(cfg.forgetting),
            alpha: ScalarRls::new(cfg.forgetting),
            window: Window::default(),
            previous: None,
            outside: false,
            quiet_steps: 0,
            checked: 0,
            judged: 0,
            violations: 0,
            margins: SignedHistogram::new(),
            relative: SignedHistogram::new(),
            ellipsoids: SignedHistogram::new(),
            beta_outside: 0,
            alpha_outside: 0,
            raised: 0,
            cleared: 0,
            first: None,
            outside_steps: 0,
            last_beta: None,
            last_alpha: None,
            observed: 0,
            transitions: 0,
            since_transition: 0,
            unchecked_stretches: 0,
            longest_unchecked: 0,
            cfg,
        }
    }

    pub fn enabled(&self) -> bool {
        self.cfg.enabled
    }

    /// A new plant run: transitions do not cross it (the estimates carry on: same rig).
    pub fn restart(&mut self) {
        self.previous = None;
    }

    /// One step: the transition from the previous observation (if it is the one just before
    /// and its answer was applied), this step's ellipsoid value, the estimates and the verdict.
    pub fn observe(&mut self, t: f64, obs: &Observation) -> AssuranceStep {
        let mut step = AssuranceStep::default();
        if !self.cfg.enabled {
            return step;
        }
        let previous = self.previous.replace(Previous {
            seq: obs.seq,
            z: obs.z,
            e_model: obs.e_model,
            u_e: obs.u_e,
            u: obs.u,
            certificate: obs.certificate,
            input_clamped: obs.input_clamped,
        });
        // samples since the previous observation (a new plant run starts the count again)
        let samples = previous.map_or(1, |p| obs.seq.wrapping_sub(p.seq).clamp(1, 64));
        let transition = previous.filter(|p| obs.previous_applied && obs.seq == p.seq.wrapping_add(1));
        self.observed += 1;
        if transition.is_some() {
            self.transitions += 1;
            self.since_transition = 0;
        } else {
            let window = u64::from(self.cfg.window);
            let before = self.since_transition;
            self.since_transition += samples;
            self.longest_unchecked = self.longest_unchecked.max(self.since_transition);
            if before < window && self.since_transition >= window {
                self.unchecked_stretches += 1;
                step.unchecked = true;
            }
        }
        let mut decrease_judged = None;
        if let Some(p) = transition {
            // v and omega under zero-order hold: exact slopes beta and alpha.
            let t_s = self.period_s;
            self.beta.update(p.u[0], (obs.z[IV] - p.z[IV]) / t_s);
            self.alpha.update(p.u[1], (obs.z[IOMEGA] - p.z[IOMEGA]) / t_s);
            if let Some((margin, required)) = p.certificate.and_then(|c| decrease_margin(&c, &self.q1, &self.r, &p.e_model, &obs.e_model, &p.u_e)) {
                self.checked += 1;
                step.decrease_margin = Some(margin);
                self.margins.record(margin);
                if required > 0.0 {
                    let rel = margin / required;
                    step.relative_margin = Some(rel);
                    self.relative.record(rel);
                }
                let (e_pos, e_heading) = (p.e_model[0].hypot(p.e_model[1]), p.e_model[2].abs());
                if !p.input_clamped && required >= self.cfg.min_decrease && e_pos <= self.cfg.judge_within_m && e_heading <= self.cfg.judge_within_rad {
                    let violated = margin > self.cfg.decrease_tolerance * required;
                    self.judged += 1;
                    self.violations += u64::from(violated);
                    decrease_judged = Some(violated);
                }
            }
        }
        self.window.push(decrease_judged == Some(true), self.cfg.window, samples);
        step.ellipsoid = obs.certificate.and_then(|c| ellipsoid_value(&c.q, &obs.e_model));
        if let Some(v) = step.ellipsoid {
            self.ellipsoids.record(v);
        }
        let judged_estimate = |rls: &ScalarRls| rls.estimate().filter(|_| rls.effective_samples() >= self.cfg.min_samples);
        step.beta = judged_estimate(&self.beta);
        step.alpha = judged_estimate(&self.alpha);
        self.last_beta = step.beta.or(self.last_beta);
        self.last_alpha = step.alpha.or(self.last_alpha);
        let (sig, mar) = (self.cfg.estimate_sigmas, self.cfg.estimate_margin);
        let beta_out = step.beta.is_some_and(|e| beyond_interval(&e, &self.beta_design, sig, mar));
        let alpha_out = step.alpha.is_some_and(|e| beyond_interval(&e, &self.alpha_design, sig, mar));
        self.beta_outside += u64::from(beta_out);
        self.alpha_outside += u64::from(alpha_out);
        let decrease_out = self.window.count() >= self.cfg.violations;
        let cause = if decrease_out {
            Some(OutsideCause::Decrease)
        } else if beta_out {
            Some(OutsideCause::Beta)
        } else if alpha_out {
            Some(OutsideCause::Alpha)
        } else {
            None
        };
        match (self.outside, cause) {
            (false, Some(c)) => {
                self.outside = true;
                self.quiet_steps = 0;
                self.raised += 1;
                self.first.get_or_insert((obs.seq, t, c));
                step.event = Some(VerdictEvent::Raised(c));
            }
            (true, Some(_)) => self.quiet_steps = 0,
            (true, None) => {
                self.quiet_steps += 1;
                if self.quiet_steps >= self.cfg.clear_steps {
                    self.outside = false;
                    self.cleared += 1;
                    step.event = Some(VerdictEvent::Cleared);
                }
            }
            (false, None) => {}
        }
        step.outside = self.outside;
        self.outside_steps += u64::from(self.outside);
        step
    }

    pub fn summary(&self) -> AssuranceSummary {
        let gain = |e: Option<Estimate>, d: &Interval, outside_steps| GainReport {
            estimate: e.map(|e| e.value),
            sigma: e.map(|e| e.sigma),
            design_min: d.min,
            design_max: d.max,
            outside_steps,
        };
        AssuranceSummary {
            enabled: self.cfg.enabled,
            checked_steps: self.checked,
            judged_steps: self.judged,
            decrease_violations: self.violations,
            decrease_margin: self.margins.percentiles(),
            relative_margin: self.relative.percentiles(),
            ellipsoid: self.ellipsoids.percentiles(),
            beta: gain(self.last_beta, &self.beta_design, self.beta_outside),
            alpha: gain(self.last_alpha, &self.alpha_design, self.alpha_outside),
            outside_design_events: self.raised,
            outside_design_cleared: self.cleared,
            first_detection_step: self.first.map(|f| f.0),
            first_detection_t: self.first.map(|f| f.1),
            first_detection_cause: self.first.map(|f| f.2),
            outside_steps: self.outside_steps,
            outside_at_end: self.outside,
            observed_samples: self.observed,
            transitions: self.transitions,
            unchecked_stretches: self.unchecked_stretches,
            longest_unchecked_samples: self.longest_unchecked,
        }
    }
}

/// The columns [`write_columns`] appends to a `trajectory.csv` row.
pub const CSV_COLUMNS: &str = "decrease_margin,relative_margin,ellipsoid,beta_hat,beta_sigma,alpha_hat,alpha_sigma,outside_design";

/// Writes the assurance columns of a row (leading comma, no newline), empty fields for
/// values the step does not have.
pub fn write_columns(w: &mut impl std::io::Write, s: &AssuranceStep) -> std::io::Result<()> {
    let opt = |w: &mut dyn std::io::Write, v: Option<f64>| match v {
        Some(x) if x.is_finite() => write!(w, ",{}", shared::records::Float(x)),
        _ => write!(w, ","),
    };
    opt(w, s.decrease_margin)?;
    opt(w, s.relative_margin)?;
    opt(w, s.ellipsoid)?;
    opt(w, s.beta.map(|e| e.value))?;
    opt(w, s.beta.map(|e| e.sigma))?;
    opt(w, s.alpha.map(|e| e.value))?;
    opt(w, s.alpha.map(|e| e.sigma))?;
    write!(w, ",{}", u8::from(s.outside))
}

/// The monitor's view of one control step: the error in the formulation's coordinates (those
/// the gain multiplies), the input error and input applied, the law's certificate.
pub fn observation(
    formulation: Formulation,
    seq: u64,
    z: &State,
    z_d: &State,
    out: &ControlOutput,
    certificate: Option<Certificate>,
    previous_applied: bool,
) -> Observation {
    Observation {
        seq,
        z: *z,
        e_model: model_error(formulation, &out.e_world, z_d[IPHI]),
        u_e: out.u_e,
        u: out.u,
        certificate,
        input_clamped: out.input_clamped,
        previous_applied,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_margin_is_the_measured_decrease_of_v_against_the_required_one() {
        let cert = Certificate { q: Matrix5::identity() * 2.0, gamma: 4.0 };
        let (q1, r) = (Matrix5::identity(), Matrix2::identity() * 0.5);
        let e0 = Vector5::new(1.0, 0.0, 0.0, 0.0, 0.0);
        let e1 = Vector5::new(0.5, 0.0, 0.0, 0.0, 0.0);
        let u = Input::new(1.0, 0.0);
        // V(e) = 4 e'e / 2 = 2 e'e: V(e1) - V(e0) = 0.5 - 2 = -1.5; required 1 + 0.5
        let (m, req) = decrease_margin(&cert, &q1, &r, &e0, &e1, &u).unwrap();
        assert!((req - 1.5).abs() < 1e-12 && m.abs() < 1e-12, "{m} {req}");
        let (m, _) = decrease_margin(&cert, &q1, &r, &e0, &e0, &u).unwrap();
        assert!((m - 1.5).abs() < 1e-12);
        assert!((ellipsoid_value(&cert.q, &e0).unwrap() - 0.5).abs() < 1e-12);
        let bad = Certificate { q: -Matrix5::identity(), gamma: 1.0 };
        assert!(decrease_margin(&bad, &q1, &r, &e0, &e1, &u).is_none());
    }

    #[test]
    fn rls_recovers_a_slope_with_an_honest_standard_error() {
        // y = 0.125 x + noise (sigma 0.01), x alternating in sign
        let mut seed: u64 = 0x9e37_79b9_7f4a_7c15;
        let mut gauss = move || {
            let mut s = 0.0;
            for _ in 0..12 {
                seed ^= seed << 13;
                seed ^= seed >> 7;
                seed ^= seed << 17;
                s += (seed >> 11) as f64 / (1u64 << 53) as f64;
            }
            s - 6.0
        };
        let mut inside = 0;
        for trial in 0..200 {
            let mut rls = ScalarRls::new(0.98);
            for k in 0..300 {
                let x = if k % 2 == 0 { 1.0 } else { -0.5 } * (1.0 + trial as f64 * 0.01);
                rls.update(x, 0.125 * x + 0.01 * gauss());
            }
            let e = rls.estimate().unwrap();
            assert!(e.sigma > 0.0 && e.sigma < 0.01);
            inside += usize::from((e.value - 0.125).abs() <= 2.0 * e.sigma);
        }
        // about 95 % within 2 sigma
        assert!((180..=200).contains(&inside), "{inside}");
        let mut none = ScalarRls::new(0.98);
        none.update(0.0, 1.0);
        none.update(0.0, 1.0);
        assert!(none.estimate().is_none());
    }

    #[test]
    fn beyond_interval_needs_the_uncertainty_and_the_margin_exceeded() {
        let d = Interval { min: 1.0, max: 2.0 };
        assert!(!beyond_interval(&Estimate { value: 2.05, sigma: 0.0 }, &d, 4.0, 0.05));
        assert!(beyond_interval(&Estimate { value: 2.2, sigma: 0.01 }, &d, 4.0, 0.05));
        assert!(!beyond_interval(&Estimate { value: 2.2, sigma: 0.05 }, &d, 4.0, 0.05));
        assert!(beyond_interval(&Estimate { value: 0.8, sigma: 0.01 }, &d, 4.0, 0.05));
    }

    #[test]
    fn the_window_counts_the_last_m_samples() {
        let mut w = Window::default();
        for k in 0..100 {
            w.push(k % 3 == 0, 10, 1);
        }
        assert!(w.count() <= 4 && w.count() >= 3);
        let mut all = Window::default();
        for _ in 0..70 {
            all.push(true, 64, 1);
        }
        assert_eq!(all.count(), 64);
        // skipped samples age it: 9 violations, then a gap of 15 samples leaves 5 of them
        let mut gap = Window::default();
        for _ in 0..9 {
            gap.push(true, 20, 1);
        }
        gap.push(false, 20, 15);
        assert_eq!(gap.count(), 5);
        gap.push(false, 20, 100);
        assert_eq!(gap.count(), 0);
    }

    #[test]
    fn signed_percentiles_follow_nearest_rank() {
        let mut h = SignedHistogram::new();
        for k in -50..50 {
            h.record(k as f64 + 0.5);
        }
        let p = h.percentiles().unwrap();
        assert!((p.p50 - (-0.5)).abs() < 1e-3, "{p:?}");
        assert!((p.p99 - 48.5).abs() < 0.05, "{p:?}");
        assert_eq!(p.max, 49.5);
    }

    fn obs(seq: u64, z: State, u: Input, cert: Option<Certificate>) -> Observation {
        Observation { seq, z, e_model: Vector5::zeros(), u_e: Input::zeros(), u, certificate: cert, input_clamped: false, previous_applied: true }
    }

    /// Exact v, omega transitions of a plant with the given gains and excitation.
    fn drive(monitor: &mut AssuranceMonitor, beta: f64, alpha: f64, steps: u64, held_every: u64) -> Vec<AssuranceStep> {
        let mut z = State::zeros();
        let mut out = Vec::new();
        for k in 0..steps {
            let u = Input::new((k as f64 * 0.7).sin() * 5.0, (k as f64 * 0.3).cos() * 3.0);
            let mut o = obs(k, z, u, None);
            o.previous_applied = held_every == 0 || k % held_every != 0;
            out.push(monitor.observe(k as f64 * 0.1, &o));
            // a held period applies zero instead of u: must not bias the estimate
            let applied = if held_every != 0 && (k + 1) % held_every == 0 { Input::zeros() } else { u };
            z[IV] += 0.1 * beta * applied[0];
            z[IOMEGA] += 0.1 * alpha * applied[1];
        }
        out
    }

    #[test]
    fn estimates_find_the_true_gains_and_the_verdict_fires_only_outside() {
        let config = Config::default();
        let nominal = config.nominal().gains();
        for (scale, outside) in [(1.0, false), (1.25, false), (1.5, false), (2.0, true), (0.5, true)] {
            let mut m = AssuranceMonitor::new(&config);
            let steps = drive(&mut m, nominal.beta / scale, nominal.alpha, 200, 7);
            let last = steps.last().unwrap();
            let b = last.beta.unwrap();
            assert!((b.value - nominal.beta / scale).abs() < 1e-9 + 3.0 * b.sigma, "{scale}: {b:?}");
            let s = m.summary();
            assert_eq!(s.outside_design_events > 0, outside, "mass x{scale}: {s:?}");
            if outside {
                assert_eq!(s.first_detection_cause, Some(OutsideCause::Beta));
                assert!(s.first_detection_step.unwrap() <= 20, "{s:?}");
            }
        }
    }

    /// Observations whose error never shrinks (V constant: margin = required, a violation
    /// when judged) near the reference; `clamped(k)` and `seq(k)` say which input was bounded
    /// and which sample step k is.
    fn stuck(monitor: &mut AssuranceMonitor, steps: u64, clamped: impl Fn(u64) -> bool, seq: impl Fn(u64) -> u64) -> AssuranceSummary {
        let cert = Certificate { q: Matrix5::identity(), gamma: 1.0 };
        for k in 0..steps {
            let mut o = obs(seq(k), State::zeros(), Input::zeros(), Some(cert));
            o.e_model = Vector5::new(0.1, 0.0, 0.0, 0.0, 0.0);
            o.input_clamped = clamped(k);
            monitor.observe(k as f64 * 0.1, &o);
        }
        monitor.summary()
    }

    #[test]
    fn the_decrease_verdict_needs_n_violations_among_the_last_m_samples_of_unclamped_inputs() {
        let config = Config::default();
        let (m, n) = (config.assurance.window as u64, config.assurance.violations as u64);
        // every transition judged and violated: raised once the window holds N of them
        let s = stuck(&mut AssuranceMonitor::new(&config), 40, |_| false, |k| k);
        assert_eq!(s.outside_design_events, 1, "{s:?}");
        assert_eq!(s.first_detection_cause, Some(OutsideCause::Decrease));
        assert_eq!(s.first_detection_step, Some(n), "{s:?}");
        // a clamped input is not u = F e: its transition is checked but not judged
        let s = stuck(&mut AssuranceMonitor::new(&config), 40, |_| true, |k| k);
        assert_eq!((s.checked_steps, s.judged_steps, s.outside_design_events), (39, 0, 0), "{s:?}");
        // the same violations, one every M / N + 1 samples (seq jumps over the others):
        // never N within M samples, however many there are
        let s = stuck(&mut AssuranceMonitor::new(&config), 400, |_| false, |k| (k / 2) * (m / n + 1) * 2 + k % 2);
        assert!(s.decrease_violations >= 150, "{s:?}");
        assert_eq!(s.outside_design_events, 0, "{s:?}");
    }

    #[test]
    fn a_rig_that_never_publishes_consecutive_samples_is_reported_unchecked() {
        let config = Config::default();
        let m = config.assurance.window as u64;
        // every other sequence number: no transition, nothing judged, however far outside
        let mut monitor = AssuranceMonitor::new(&config);
        let mut flagged = Vec::new();
        for k in 0..100u64 {
            let step = monitor.observe(k as f64 * 0.2, &obs(2 * k, State::zeros(), Input::new(1.0, 1.0), None));
            if step.unchecked {
                flagged.push(2 * k);
            }
        }
        let s = monitor.summary();
        assert_eq!((s.observed_samples, s.transitions, s.checked_steps, s.outside_design_events), (100, 0, 0, 0), "{s:?}");
        // once per stretch: the first observation counts one sample, every later one two
        assert_eq!(s.unchecked_stretches, 1, "{s:?}");
        assert_eq!(flagged, vec![m], "flagged when the stretch reached {m} samples");
        assert_eq!(s.longest_unchecked_samples, 1 + 2 * 99);
        // consecutive samples: every one after the first is a transition, no stretch
        let mut monitor = AssuranceMonitor::new(&config);
        drive(&mut monitor, 0.1, 1.0, 100, 0);
        let s = monitor.summary();
        assert_eq!((s.transitions, s.unchecked_stretches), (99, 0), "{s:?}");
    }

    #[test]
    fn the_event_clears_after_quiet_steps_and_a_disabled_monitor_says_nothing() {
        let mut config = Config::default();
        config.assurance.clear_steps = 5;
        let mut m = AssuranceMonitor::new(&config);
        let nominal = config.nominal().gains();
        drive(&mut m, nominal.beta * 3.0, nominal.alpha, 60, 0);
        assert!(m.summary().outside_at_end);
        // a long run at the true gains: the forgetting lets the estimate come back in
        let steps = drive(&mut m, nominal.beta, nominal.alpha, 600, 0);
        let s = m.summary();
        assert!(!s.outside_at_end && s.outside_design_cleared >= 1, "{s:?}");
        assert!(steps.iter().any(|st| st.event == Some(VerdictEvent::Cleared)));
        config.assurance.enabled = false;
        let mut off = AssuranceMonitor::new(&config);
        assert!(drive(&mut off, nominal.beta * 3.0, nominal.alpha, 60, 0).iter().all(|s| *s == AssuranceStep::default()));
    }

    #[test]
    fn csv_columns_match_their_header() {
        let mut buf = Vec::new();
        write_columns(&mut buf, &AssuranceStep { decrease_margin: Some(-1.0), beta: Some(Estimate { value: 0.1, sigma: 0.0 }), ..Default::default() }).unwrap();
        let s = String::from_utf8(buf).unwrap();
        assert_eq!(s.matches(',').count(), CSV_COLUMNS.split(',').count(), "{s}");
    }
}
