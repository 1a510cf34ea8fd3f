//! Per-step records, the trajectory CSV and the tracking summary.
//!
//! The CSV header is part of the interface (`controller offline` and `rehearse` write the same
//! columns); more columns may follow the required ones.

use std::collections::VecDeque;
use std::io::{self, Write};

use hdrhistogram::Histogram;
use serde::Serialize;
use shared::model::{Input, State};
use shared::records::Float;

use crate::assurance::AssuranceStep;
use crate::law::{ControlOutput, GainSource};
use lmi::solver::SolveStatus;

pub use shared::records::{Percentiles, SETTLE_THRESHOLD_M, TRAJECTORY_CSV_HEADER as CSV_HEADER};

/// One control step as recorded.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepRecord {
    pub t: f64,
    pub z: State,
    pub z_d: State,
    pub output: ControlOutput,
    /// Steps between the state the applied gain was solved for and this one (async law).
    pub gain_age_steps: u64,
    /// What the run-time assurance found at this step.
    pub assurance: AssuranceStep,
    /// CLOCK_MONOTONIC (ns) when the state sample arrived (`controller run`; None off line):
    /// the stamp to align the row with a rig's logs and with `plant.csv`'s `state_mono_ns`.
    pub state_recv_mono_ns: Option<u64>,
}

impl StepRecord {
    pub fn position_error(&self) -> f64 {
        (self.output.e_world[0].powi(2) + self.output.e_world[1].powi(2)).sqrt()
    }
}

/// Writes one CSV row (no allocation beyond the writer's buffer). Values are written by
/// [`Float`], the one number format of every CSV; `t` is on its grid, in s with 6 decimals.
pub fn write_row(w: &mut impl Write, r: &StepRecord) -> io::Result<()> {
    let o = &r.output;
    let (z, zd, e) = (&r.z, &r.z_d, &o.e_world);
    write!(w, "{:.6},", r.t)?;
    for &v in z.iter().chain(zd.iter()).chain(e.iter()) {
        write!(w, "{},", Float(v))?;
    }
    write!(w, "{},{},{},{},", Float(o.u_e[0]), Float(o.u_e[1]), Float(o.u[0]), Float(o.u[1]))?;
    // Empty when the step has no solution; written without a temporary String.
    match o.gamma {
        Some(g) if g.is_finite() => write!(w, "{},", Float(g))?,
        _ => write!(w, ",")?,
    }
    write!(
        w,
        "{},{},{},{},{},{}",
        o.status.name(),
        o.solve_time.as_micros(),
        o.gain_source.name(),
        u8::from(o.input_clamped),
        o.iterations,
        r.gain_age_steps
    )?;
    crate::assurance::write_columns(w, &r.assurance)?;
    match r.state_recv_mono_ns {
        Some(ns) => writeln!(w, ",{ns}"),
        None => writeln!(w, ","),
    }
}

/// Counts of step outcomes by cause.
#[derive(Debug, Clone, Copy, Default, Serialize, PartialEq)]
pub struct StatusCounts {
    pub solved: usize,
    pub infeasible: usize,
    pub budget_exceeded: usize,
    pub solver_failure: usize,
    pub verification_failed: usize,
    pub not_solved: usize,
}

impl StatusCounts {
    pub fn add(&mut self, s: SolveStatus) {
        match s {
            SolveStatus::Solved => self.solved += 1,
            SolveStatus::Infeasible => self.infeasible += 1,
            SolveStatus::BudgetExceeded => self.budget_exceeded += 1,
            SolveStatus::SolverFailure => self.solver_failure += 1,
            SolveStatus::VerificationFailed => self.verification_failed += 1,
            SolveStatus::NotSolved => self.not_solved += 1,
        }
    }
}

/// The tracking result of one run (one plant case).
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct TrackingSummary {
    pub law: String,
    pub formulation: String,
    pub vertices: String,
    pub solver: String,
    pub reference: String,
    pub mass_scale: f64,
    pub inertia_scale: f64,
    /// gamma at step 0 (None if that step produced no verified solution).
    pub gamma0: Option<f64>,
    pub status0: String,
    /// Why the problem is infeasible by construction, when it is (the printed polytope).
    pub infeasibility_reason: Option<String>,
    pub final_position_error_m: f64,
    pub max_position_error_last_5s_m: f64,
    pub max_input_norm: f64,
    /// First time after which the position error stays below 5 cm (None if never).
    pub settle_time_s: Option<f64>,
    pub steps: usize,
    /// Steps that used the last accepted gain.
    pub fallback_steps: usize,
    /// Steps with no gain at all (u = u_d).
    pub no_gain_steps: usize,
    pub clamped_steps: usize,
    pub status_counts: StatusCounts,
    pub solve_time_ms: Percentiles,
    pub iterations: Percentiles,
    /// Age of the applied gain in steps (0 throughout for the synchronous law).
    pub gain_age_steps: Percentiles,
    /// The run-time assurance (docs/assurance.md): certificate margins, parameter estimates,
    /// `outside_design` events; set by the loop that ran the monitor.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub assurance: Option<crate::assurance::AssuranceSummary>,
}

/// Fixed facts of a run, for the summary.
pub struct RunLabels<'a> {
    pub law: &'a str,
    pub formulation: &'a str,
    pub vertices: &'a str,
    pub solver: &'a str,
    pub reference: &'a str,
    pub mass_scale: f64,
    pub inertia_scale: f64,
    pub infeasibility_reason: Option<String>,
}

impl TrackingSummary {
    pub fn from_records(labels: RunLabels<'_>, records: &[StepRecord], last_state_error_m: Option<f64>) -> TrackingSummary {
        let mut counts = StatusCounts::default();
        let (mut fallback, mut none, mut clamped) = (0, 0, 0);
        let mut max_u = 0.0f64;
        for r in records {
            counts.add(r.output.status);
            match r.output.gain_source {
                GainSource::Fallback => fallback += 1,
                GainSource::None => none += 1,
                GainSource::Fresh | GainSource::Ahead | GainSource::SafeState => {}
            }
            clamped += usize::from(r.output.input_clamped);
            max_u = max_u.max(r.output.u.norm());
        }
        // Settled: the first sample from which every later sample is below the threshold.
        let mut settle = None;
        for r in records.iter().rev() {
            if r.position_error() < SETTLE_THRESHOLD_M {
                settle = Some(r.t);
            } else {
                break;
            }
        }
        let t_end = records.last().map_or(0.0, |r| r.t);
        let last5 = records
            .iter()
            .filter(|r| r.t >= t_end - 5.0 + 1e-9)
            .map(StepRecord::position_error)
            .fold(0.0, f64::max);
        let first = records.first();
        // the solve and gain statistics are over the steps that ran the law
        let solved = || records.iter().filter(|r| r.output.status != SolveStatus::NotSolved);
        let solve_ms: Vec<f64> = solved().map(|r| r.output.solve_time.as_secs_f64() * 1e3).collect();
        let iterations: Vec<f64> = solved().map(|r| r.output.iterations as f64).collect();
        let ages: Vec<f64> = solved().map(|r| r.gain_age_steps as f64).collect();
        TrackingSummary {
            law: labels.law.into(),
            formulation: labels.formulation.into(),
            vertices: labels.vertices.into(),
            solver: labels.solver.into(),
            reference: labels.reference.into(),
            mass_scale: labels.mass_scale,
            inertia_scale: labels.inertia_scale,
            gamma0: first.and_then(|r| r.output.gamma),
            status0: first.map_or("none".into(), |r| r.output.status.name().into()),
            infeasibility_reason: labels.infeasibility_reason,
            final_position_error_m: last_state_error_m
                .unwrap_or_else(|| records.last().map_or(f64::NAN, StepRecord::position_error)),
            max_position_error_last_5s_m: last5,
            max_input_norm: max_u,
            settle_time_s: settle,
            steps: records.len(),
            fallback_steps: fallback,
            no_gain_steps: none,
            clamped_steps: clamped,
            status_counts: counts,
            solve_time_ms: Percentiles::of(&solve_ms),
            iterations: Percentiles::of(&iterations),
            gain_age_steps: Percentiles::of(&ages),
            assurance: None,
        }
    }
}

/// Plant time over which `max_position_error_last_5s_m` is taken (s).
const LAST_WINDOW_S: f64 = 5.0;

/// The [`TrackingSummary`] built one step at a time in bounded memory, for a process that runs
/// as long as its plant does (the controller): [`Self::push`] is O(1) and allocation-free, and
/// [`Self::summary`] costs the same at step 10 as at step 10 million. Keeping every record and
/// calling [`TrackingSummary::from_records`] at each checkpoint instead grows without bound
/// (about 250 bytes a step, 216 MB a day at 10 Hz) and sorts all solve times on the control
/// thread every checkpoint.
///
/// Same figures as `from_records` over the same records when plant time increases (a plant
/// run restarted from t = 0 starts a new "last 5 s" window), except the percentiles, which come
/// from histograms: exact for iteration counts and gain ages, solve times within 0.1 %
/// (3 significant digits; the maximum is exact).
pub struct TrackingAccumulator {
    counts: StatusCounts,
    fallback: usize,
    none: usize,
    clamped: usize,
    max_u: f64,
    steps: usize,
    first: Option<(Option<f64>, SolveStatus)>,
    last: Option<(f64, f64)>,
    /// Start of the current run of steps below the settling threshold.
    settled_since: Option<f64>,
    /// (t, error) of the window's steps with no later step at least as large: the front is
    /// the window's maximum.
    /// Bounded by its capacity, the steps 5 s of a conforming plant's time can hold: a plant
    /// whose time does not advance would otherwise grow it for ever (the oldest entry goes).
    window: VecDeque<(f64, f64)>,
    solve_ns: Histogram<u64>,
    max_solve_ns: u64,
    iterations: Histogram<u64>,
    max_iterations: u64,
    ages: Histogram<u64>,
    max_age: u64,
}

fn bounded_histogram(high: u64) -> Histogram<u64> {
    Histogram::new_with_bounds(1, high, 3).expect("static histogram bounds are valid")
}

impl TrackingAccumulator {
    /// `period_s` sizes the last-5-s window so that pushing never allocates.
    pub fn new(period_s: f64) -> TrackingAccumulator {
        let window = if period_s > 0.0 { (LAST_WINDOW_S / period_s).ceil() as usize + 8 } else { 64 };
        TrackingAccumulator {
            counts: StatusCounts::default(),
            fallback: 0,
            none: 0,
            clamped: 0,
            max_u: 0.0,
            steps: 0,
            first: None,
            last: None,
            settled_since: None,
            window: VecDeque::with_capacity(window.min(1 << 20)),
            // up to 1000 s, 10^6 iterations, 10^9 steps; larger values saturate
            solve_ns: bounded_histogram(1_000_000_000_000),
            max_solve_ns: 0,
            iterations: bounded_histogram(1_000_000),
            max_iterations: 0,
            ages: bounded_histogram(1_000_000_000),
            max_age: 0,
        }
    }

    /// Adds one step.
    pub fn push(&mut self, r: &StepRecord) {
        let o = &r.output;
        self.counts.add(o.status);
        match o.gain_source {
            GainSource::Fallback => self.fallback += 1,
            GainSource::None => self.none += 1,
            GainSource::Fresh | GainSource::Ahead | GainSource::SafeState => {}
        }
        self.clamped += usize::from(o.input_clamped);
        self.max_u = self.max_u.max(o.u.norm());
        self.steps += 1;
        self.first.get_or_insert((o.gamma, o.status));
        let err = r.position_error();
        if self.last.is_some_and(|(t, _)| r.t < t) {
            self.window.clear();
        }
        self.last = Some((r.t, err));
        if err < SETTLE_THRESHOLD_M {
            self.settled_since.get_or_insert(r.t);
        } else {
            self.settled_since = None;
        }
        while self.window.back().is_some_and(|&(_, e)| e <= err) {
            self.window.pop_back();
        }
        if self.window.len() == self.window.capacity() {
            self.window.pop_front();
        }
        self.window.push_back((r.t, err));
        while self.window.front().is_some_and(|&(t, _)| t < r.t - LAST_WINDOW_S + 1e-9) {
            self.window.pop_front();
        }
        if o.status != SolveStatus::NotSolved {
            let ns = o.solve_time.as_nanos().min(u64::MAX as u128) as u64;
            self.solve_ns.saturating_record(ns);
            self.max_solve_ns = self.max_solve_ns.max(ns);
            self.iterations.saturating_record(u64::from(o.iterations));
            self.max_iterations = self.max_iterations.max(u64::from(o.iterations));
            self.ages.saturating_record(r.gain_age_steps);
            self.max_age = self.max_age.max(r.gain_age_steps);
        }
    }

    /// Steps pushed so far.
    pub fn steps(&self) -> usize {
        self.steps
    }

    /// The summary of the steps so far (see [`TrackingSummary::from_records`] for the fields).
    pub fn summary(&self, labels: RunLabels<'_>, last_state_error_m: Option<f64>) -> TrackingSummary {
        let pct = |h: &Histogram<u64>, max: u64, scale: f64| {
            if h.is_empty() {
                Percentiles { p50: 0.0, p99: 0.0, max: 0.0 }
            } else {
                Percentiles {
                    p50: h.value_at_quantile(0.50) as f64 * scale,
                    p99: h.value_at_quantile(0.99) as f64 * scale,
                    max: max as f64 * scale,
                }
            }
        };
        TrackingSummary {
            law: labels.law.into(),
            formulation: labels.formulation.into(),
            vertices: labels.vertices.into(),
            solver: labels.solver.into(),
            reference: labels.reference.into(),
            mass_scale: labels.mass_scale,
            inertia_scale: labels.inertia_scale,
            gamma0: self.first.and_then(|(g, _)| g),
            status0: self.first.map_or("none".into(), |(_, s)| s.name().into()),
            infeasibility_reason: labels.infeasibility_reason,
            final_position_error_m: last_state_error_m.unwrap_or_else(|| self.last.map_or(f64::NAN, |(_, e)| e)),
            max_position_error_last_5s_m: self.window.front().map_or(0.0, |&(_, e)| e),
            max_input_norm: self.max_u,
            settle_time_s: self.settled_since,
            steps: self.steps,
            fallback_steps: self.fallback,
            no_gain_steps: self.none,
            clamped_steps: self.clamped,
            status_counts: self.counts,
            solve_time_ms: pct(&self.solve_ns, self.max_solve_ns, 1e-6),
            iterations: pct(&self.iterations, self.max_iterations, 1.0),
            gain_age_steps: pct(&self.ages, self.max_age, 1.0),
            assurance: None,
        }
    }
}

/// ||u|| of an input.
pub fn input_norm(u: &Input) -> f64 {
    u.norm()
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    #[test]
    fn status_counts_have_a_key_per_record_status() {
        let v = serde_json::to_value(StatusCounts::default()).unwrap();
        let mut keys: Vec<&str> = v.as_object().unwrap().keys().map(String::as_str).collect();
        let mut names = shared::records::SOLVE_STATUSES.to_vec();
        keys.sort();
        names.sort();
        assert_eq!(keys, names);
    }

    fn record(t: f64, err: f64) -> StepRecord {
        let mut e = nalgebra::Vector5::zeros();
        e[0] = err;
        StepRecord {
            t,
            z: State::zeros(),
            z_d: State::zeros(),
            output: ControlOutput {
                u: Input::new(3.0, 4.0),
                u_e: Input::zeros(),
                u_d: Input::zeros(),
                e_world: e,
                gamma: Some(1.0),
                status: SolveStatus::Solved,
                gain_source: GainSource::Fresh,
                solve_time: Duration::from_millis(2),
                iterations: 10,
                input_clamped: false,
            },
            gain_age_steps: 0,
            assurance: AssuranceStep::default(),
            state_recv_mono_ns: Some(42),
        }
    }

    #[test]
    fn settle_time_is_first_time_after_which_error_stays_small() {
        let errs = [1.0, 0.01, 0.2, 0.04, 0.03, 0.01];
        let recs: Vec<_> = errs.iter().enumerate().map(|(k, e)| record(k as f64, *e)).collect();
        let labels = RunLabels { law: "l", formulation: "f", vertices: "v", solver: "s", reference: "r", mass_scale: 1.0, inertia_scale: 1.0, infeasibility_reason: None };
        let s = TrackingSummary::from_records(labels, &recs, None);
        assert_eq!(s.settle_time_s, Some(3.0));
        assert_eq!(s.max_input_norm, 5.0);
        assert_eq!(s.steps, 6);
        let labels = RunLabels { law: "l", formulation: "f", vertices: "v", solver: "s", reference: "r", mass_scale: 1.0, inertia_scale: 1.0, infeasibility_reason: None };
        let never = TrackingSummary::from_records(labels, &recs[..3], None);
        assert_eq!(never.settle_time_s, None);
    }

    fn labels() -> RunLabels<'static> {
        RunLabels { law: "l", formulation: "f", vertices: "v", solver: "s", reference: "r", mass_scale: 1.0, inertia_scale: 1.0, infeasibility_reason: None }
    }

    /// A varied run: errors that rise and fall (settling late), solve times over four decades,
    /// every status and gain source, clamped steps, growing gain ages.
    fn varied_run(n: usize, period: f64) -> Vec<StepRecord> {
        let mut x: u64 = 0x2545_f491_4f6c_dd1d;
        let mut next = move || {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            x
        };
        let statuses = [SolveStatus::Solved, SolveStatus::Infeasible, SolveStatus::BudgetExceeded, SolveStatus::SolverFailure, SolveStatus::VerificationFailed];
        let sources = [GainSource::Fresh, GainSource::Fallback, GainSource::None];
        (0..n)
            .map(|k| {
                let t = k as f64 * period;
                let decay = (-(k as f64) / (n as f64 / 4.0)).exp();
                let mut r = record(t, decay * (0.2 + (next() % 1000) as f64 / 1000.0));
                r.output.status = statuses[(next() % 17 % 5) as usize];
                r.output.gain_source = sources[(next() % 3) as usize];
                r.output.solve_time = Duration::from_nanos(1_000 + next() % 90_000_000);
                r.output.iterations = (next() % 60) as u32;
                r.output.input_clamped = next() % 7 == 0;
                r.output.u = Input::new((next() % 500) as f64 / 100.0, -((next() % 300) as f64) / 100.0);
                r.output.gamma = (k % 11 != 0).then_some(100.0 + k as f64);
                r.gain_age_steps = k as u64 % 23;
                r
            })
            .collect()
    }

    fn accumulate(records: &[StepRecord], period: f64) -> TrackingAccumulator {
        let mut acc = TrackingAccumulator::new(period);
        for r in records {
            acc.push(r);
        }
        acc
    }

    #[test]
    fn the_running_summary_equals_the_one_from_all_records() {
        for (n, period) in [(1, 0.1), (7, 0.1), (60, 0.1), (2000, 0.1), (3000, 0.01)] {
            let recs = varied_run(n, period);
            let acc = accumulate(&recs, period);
            for last in [None, Some(0.125)] {
                let exact = TrackingSummary::from_records(labels(), &recs, last);
                let mut running = acc.summary(labels(), last);
                // histogram percentiles: 3 significant digits
                for (a, b) in [(running.solve_time_ms.p50, exact.solve_time_ms.p50), (running.solve_time_ms.p99, exact.solve_time_ms.p99)] {
                    assert!((a - b).abs() <= 1e-3 * b, "n {n}: solve time percentile {a} vs {b}");
                }
                running.solve_time_ms.p50 = exact.solve_time_ms.p50;
                running.solve_time_ms.p99 = exact.solve_time_ms.p99;
                assert_eq!(running, exact, "n {n}, period {period}");
            }
        }
        // the settling and window figures are not trivially zero or full-run in that data
        let recs = varied_run(2000, 0.1);
        let s = TrackingSummary::from_records(labels(), &recs, None);
        assert!(s.settle_time_s.is_some_and(|t| t > 10.0 && t < 199.0), "{:?}", s.settle_time_s);
        let run_max = recs.iter().map(StepRecord::position_error).fold(0.0, f64::max);
        assert!(s.max_position_error_last_5s_m > 0.0 && s.max_position_error_last_5s_m < run_max / 10.0);
    }

    #[test]
    fn the_running_summary_starts_a_new_window_when_plant_time_restarts() {
        // a plant run started from t = 0 after 100 s: the last 5 s are the new run's
        let mut recs = varied_run(1000, 0.1);
        let restarted: Vec<StepRecord> = (0..30).map(|k| record(k as f64 * 0.1, 0.001 * k as f64)).collect();
        recs.extend(restarted.iter().copied());
        let running = accumulate(&recs, 0.1).summary(labels(), None);
        let window = TrackingSummary::from_records(labels(), &restarted, None).max_position_error_last_5s_m;
        assert_eq!(running.max_position_error_last_5s_m, window);
        assert_eq!(running.steps, 1030);
    }

    /// A plant whose time stands still (a rig that sends a constant plant_time_s) with an error
    /// that only falls: every step stays in the last-5-s window. The window keeps its capacity
    /// instead of growing (it allocated on the loop, 16 bytes a step).
    #[test]
    fn the_window_does_not_grow_when_plant_time_stands_still() {
        let mut acc = TrackingAccumulator::new(0.1);
        let cap = acc.window.capacity();
        for k in 0..100_000 {
            acc.push(&record(1e300, 1.0 / (1.0 + k as f64)));
        }
        assert!(acc.window.len() <= cap, "{} entries", acc.window.len());
        assert_eq!(acc.window.capacity(), cap, "the window reallocated");
    }

    #[test]
    fn percentiles_nearest_rank() {
        let v: Vec<f64> = (1..=100).map(f64::from).collect();
        let p = Percentiles::of(&v);
        assert_eq!((p.p50, p.p99, p.max), (50.0, 99.0, 100.0));
    }

    #[test]
    fn csv_row_has_header_arity() {
        let mut buf = Vec::new();
        write_row(&mut buf, &record(0.0, 1.0)).unwrap();
        let line = String::from_utf8(buf).unwrap();
        assert_eq!(line.trim_end().split(',').count(), CSV_HEADER.split(',').count());
        assert!(CSV_HEADER.ends_with(&format!(",{},state_recv_mono_ns", crate::assurance::CSV_COLUMNS)));
        assert!(line.trim_end().ends_with(",42"), "{line}");
        let off_line = StepRecord { state_recv_mono_ns: None, ..record(0.0, 1.0) };
        let mut buf = Vec::new();
        write_row(&mut buf, &off_line).unwrap();
        assert!(String::from_utf8(buf).unwrap().trim_end().ends_with(','));
    }
}
