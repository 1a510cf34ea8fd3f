//! One run's figures and the campaign's summary: functions of plain data.
//!
//! `campaign.csv` holds only what the same seed and options reproduce exactly (numbers in
//! the CSVs' one format, `shared::records::Float`); the solver times, which vary from run to run of the same
//! campaign, go to `solver_times.csv`.

use serde::Serialize;
use shared::config::{Interval, VertexSet};
use shared::records::Percentiles;

use super::sample::Case;
use crate::records::TrackingSummary;

/// The columns of `campaign.csv`, in order.
pub const CAMPAIGN_CSV_HEADER: &str = "run,mass_scale,inertia_scale,wheel_radius_scale,half_axle_scale,\
dx0,dy0,dphi0,dv0,domega0,input_delay_periods,effective_mass_scale,effective_inertia_scale,beta,alpha,\
inside_design_polytope,settled,settle_time_s,max_input_norm,input_bound_held,final_position_error_m,\
max_position_error_m,max_position_error_last_5s_m,infeasible_steps,failed_steps,fallback_steps,no_gain_steps,clamped_steps,\
beta_hat,alpha_hat,assurance_checked_steps,outside_design_events,first_detection_step";

/// The columns of `solver_times.csv` (wall-clock figures: not reproducible bit for bit).
pub const SOLVER_TIMES_CSV_HEADER: &str = "run,solve_ms_p50,solve_ms_p99,solve_ms_max";

/// The outcome of one run.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RunResult {
    #[serde(flatten)]
    pub case: Case,
    pub beta: f64,
    pub alpha: f64,
    pub inside_design_polytope: bool,
    /// Settled (see [`Criteria`]) by the deadline.
    pub settled: bool,
    /// As `offline`'s summary: first time after which the error stays below 5 cm.
    pub settle_time_s: Option<f64>,
    pub max_input_norm: f64,
    pub input_bound_held: bool,
    pub final_position_error_m: f64,
    pub max_position_error_m: f64,
    pub max_position_error_last_5s_m: f64,
    pub infeasible_steps: usize,
    /// Budget exceeded, solver failure or verification failed.
    pub failed_steps: usize,
    pub fallback_steps: usize,
    pub no_gain_steps: usize,
    pub clamped_steps: usize,
    /// The run-time assurance's parameter estimates at the end of the run (docs/assurance.md;
    /// empty before the estimator has enough excitation).
    pub beta_hat: Option<f64>,
    pub alpha_hat: Option<f64>,
    /// Transitions the monitor checked: 0 means it never judged this run.
    pub assurance_checked_steps: u64,
    /// `outside_design` events raised, and the step of the first.
    pub outside_design_events: u64,
    pub first_detection_step: Option<u64>,
    #[serde(skip)]
    pub solve_ms: Percentiles,
}

/// What counts as success.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Criteria {
    /// Settled means a settle time at most this (s).
    pub settle_by_s: f64,
    pub u_max: f64,
}

/// The design polytope in (beta, alpha): the box of the intervals (independent vertices) or
/// its diagonal from (min, min) to (max, max) (the paper's paired vertices).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DesignPolytope {
    pub beta: Interval,
    pub alpha: Interval,
    pub vertices: VertexSet,
}

impl DesignPolytope {
    /// Relative slack for points on the boundary (a scale of exactly 1.5 is inside).
    const TOL: f64 = 1e-12;

    pub fn contains(&self, beta: f64, alpha: f64) -> bool {
        let unit = |v: f64, i: &Interval| if i.max > i.min { (v - i.min) / (i.max - i.min) } else if (v - i.min).abs() <= Self::TOL * i.min.abs() { 0.0 } else { f64::NAN };
        let (sb, sa) = (unit(beta, &self.beta), unit(alpha, &self.alpha));
        let in_unit = |s: f64| (-Self::TOL..=1.0 + Self::TOL).contains(&s);
        match self.vertices {
            VertexSet::Independent => in_unit(sb) && in_unit(sa),
            VertexSet::Paired => {
                let degenerate = |i: &Interval| i.max <= i.min;
                in_unit(sb) && in_unit(sa) && (degenerate(&self.beta) || degenerate(&self.alpha) || (sb - sa).abs() <= 1e-9)
            }
        }
    }
}

/// Folds one run's tracking summary into its row.
pub fn run_result(case: Case, gains: (f64, f64), polytope: &DesignPolytope, criteria: &Criteria, s: &TrackingSummary, max_position_error_m: f64) -> RunResult {
    let c = &s.status_counts;
    let a = s.assurance.as_ref();
    RunResult {
        case,
        beta: gains.0,
        alpha: gains.1,
        inside_design_polytope: polytope.contains(gains.0, gains.1),
        settled: s.settle_time_s.is_some_and(|t| t <= criteria.settle_by_s),
        settle_time_s: s.settle_time_s,
        max_input_norm: s.max_input_norm,
        input_bound_held: s.max_input_norm <= criteria.u_max * (1.0 + 1e-9),
        final_position_error_m: s.final_position_error_m,
        max_position_error_m,
        max_position_error_last_5s_m: s.max_position_error_last_5s_m,
        infeasible_steps: c.infeasible,
        failed_steps: c.budget_exceeded + c.solver_failure + c.verification_failed,
        fallback_steps: s.fallback_steps,
        no_gain_steps: s.no_gain_steps,
        clamped_steps: s.clamped_steps,
        beta_hat: a.and_then(|a| a.beta.estimate),
        alpha_hat: a.and_then(|a| a.alpha.estimate),
        assurance_checked_steps: a.map_or(0, |a| a.checked_steps),
        outside_design_events: a.map_or(0, |a| a.outside_design_events),
        first_detection_step: a.and_then(|a| a.first_detection_step),
        solve_ms: s.solve_time_ms,
    }
}

/// One `campaign.csv` row (with its newline).
pub fn csv_row(r: &RunResult) -> String {
    let c = &r.case;
    let (m, i) = c.effective_scales();
    let o = &c.initial_offset;
    use shared::records::Float as F;
    let blank = |v: Option<String>| v.unwrap_or_default();
    let settle = blank(r.settle_time_s.map(|t| F(t).to_string()));
    format!(
        "{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{}\n",
        c.run,
        F(c.mass_scale),
        F(c.inertia_scale),
        F(c.wheel_radius_scale),
        F(c.half_axle_scale),
        F(o[0]),
        F(o[1]),
        F(o[2]),
        F(o[3]),
        F(o[4]),
        c.input_delay_periods,
        F(m),
        F(i),
        F(r.beta),
        F(r.alpha),
        u8::from(r.inside_design_polytope),
        u8::from(r.settled),
        settle,
        F(r.max_input_norm),
        u8::from(r.input_bound_held),
        F(r.final_position_error_m),
        F(r.max_position_error_m),
        F(r.max_position_error_last_5s_m),
        r.infeasible_steps,
        r.failed_steps,
        r.fallback_steps,
        r.no_gain_steps,
        r.clamped_steps,
        blank(r.beta_hat.map(|v| F(v).to_string())),
        blank(r.alpha_hat.map(|v| F(v).to_string())),
        r.assurance_checked_steps,
        r.outside_design_events,
        blank(r.first_detection_step.map(|v| v.to_string()))
    )
}

/// One `solver_times.csv` row.
pub fn solver_times_row(r: &RunResult) -> String {
    format!("{},{:.4},{:.4},{:.4}\n", r.case.run, r.solve_ms.p50, r.solve_ms.p99, r.solve_ms.max)
}

/// Figures of one side of the polytope's boundary.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct GroupSummary {
    pub runs: usize,
    pub settled: usize,
    /// settled / runs (None without runs).
    pub share_settled: Option<f64>,
    pub input_bound_held: usize,
    pub max_input_norm: Option<f64>,
    /// Over the runs that settled at all.
    pub settle_time_s: Option<Percentiles>,
    pub worst_final_position_error_m: Option<f64>,
    /// Runs in which the run-time assurance raised `outside_design`: false alarms inside the
    /// design polytope, detections outside it.
    pub outside_design_detected: usize,
}

fn group<'a>(runs: impl Iterator<Item = &'a RunResult>) -> GroupSummary {
    let runs: Vec<&RunResult> = runs.collect();
    let n = runs.len();
    let settled = runs.iter().filter(|r| r.settled).count();
    let times: Vec<f64> = runs.iter().filter_map(|r| r.settle_time_s).collect();
    let fold_max = |f: fn(&RunResult) -> f64| runs.iter().map(|r| f(r)).reduce(f64::max);
    GroupSummary {
        runs: n,
        settled,
        share_settled: (n > 0).then(|| settled as f64 / n as f64),
        input_bound_held: runs.iter().filter(|r| r.input_bound_held).count(),
        max_input_norm: fold_max(|r| r.max_input_norm),
        settle_time_s: (!times.is_empty()).then(|| Percentiles::of(&times)),
        worst_final_position_error_m: fold_max(|r| r.final_position_error_m),
        outside_design_detected: runs.iter().filter(|r| r.outside_design_events > 0).count(),
    }
}

/// Inside and outside the design polytope.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Outcome {
    pub runs: usize,
    pub inside: GroupSummary,
    pub outside: GroupSummary,
    /// Every run inside settled by the deadline with ||u|| <= u_max (the paper's claim).
    pub inside_claim_holds: bool,
}

pub fn outcome(results: &[RunResult]) -> Outcome {
    let inside = group(results.iter().filter(|r| r.inside_design_polytope));
    let outside = group(results.iter().filter(|r| !r.inside_design_polytope));
    let inside_claim_holds = inside.settled == inside.runs && inside.input_bound_held == inside.runs;
    Outcome { runs: results.len(), inside, outside, inside_claim_holds }
}

/// The `n` worst runs, worst first: not settled by the deadline before settled, then later
/// settling (never counts as latest), then larger error over the last 5 s, then run order.
pub fn worst_runs(results: &[RunResult], n: usize) -> Vec<&RunResult> {
    let mut v: Vec<&RunResult> = results.iter().collect();
    v.sort_by(|a, b| {
        let settle = |r: &RunResult| r.settle_time_s.unwrap_or(f64::INFINITY);
        a.settled
            .cmp(&b.settled)
            .then(settle(b).total_cmp(&settle(a)))
            .then(b.max_position_error_last_5s_m.total_cmp(&a.max_position_error_last_5s_m))
            .then(a.case.run.cmp(&b.case.run))
    });
    v.truncate(n);
    v
}

/// Empirical CDF of settle times as a step line from (0, 0): runs that never settle count in
/// the denominator, so the curve ends at the settled share.
pub fn ecdf(settle_times: &[Option<f64>], t_end: f64) -> Vec<(f64, f64)> {
    let n = settle_times.len();
    let mut t: Vec<f64> = settle_times.iter().flatten().copied().collect();
    t.sort_by(f64::total_cmp);
    let mut pts = vec![(0.0, 0.0)];
    for (k, &x) in t.iter().enumerate() {
        pts.push((x, k as f64 / n as f64));
        pts.push((x, (k + 1) as f64 / n as f64));
    }
    pts.push((t_end, if n == 0 { 0.0 } else { t.len() as f64 / n as f64 }));
    pts
}

#[cfg(test)]
mod tests {
    use super::*;

    fn result(run: usize, inside: bool, settle: Option<f64>, u: f64) -> RunResult {
        RunResult {
            case: Case { run, mass_scale: 1.0, inertia_scale: 1.0, wheel_radius_scale: 1.0, half_axle_scale: 1.0, initial_offset: [0.0; 5], input_delay_periods: 0 },
            beta: 0.1,
            alpha: 1.0,
            inside_design_polytope: inside,
            settled: settle.is_some_and(|t| t <= 12.0),
            settle_time_s: settle,
            max_input_norm: u,
            input_bound_held: u <= 4.0,
            final_position_error_m: 0.01 * run as f64,
            max_position_error_m: 1.0,
            max_position_error_last_5s_m: 0.02,
            infeasible_steps: 0,
            failed_steps: 0,
            fallback_steps: 0,
            no_gain_steps: 0,
            clamped_steps: 0,
            beta_hat: None,
            alpha_hat: None,
            assurance_checked_steps: 0,
            outside_design_events: u64::from(!inside),
            first_detection_step: (!inside).then_some(12),
            solve_ms: Percentiles::of(&[1.0]),
        }
    }

    #[test]
    fn polytope_membership_box_and_diagonal() {
        let beta = Interval { min: 1.0 / 9.0, max: 1.0 / 6.0 };
        let alpha = Interval { min: 1.0, max: 1.5 };
        let boxed = DesignPolytope { beta, alpha, vertices: VertexSet::Independent };
        assert!(boxed.contains(1.0 / 9.0, 1.5) && boxed.contains(0.15, 1.2));
        assert!(!boxed.contains(0.2, 1.2) && !boxed.contains(0.15, 0.99));
        let paired = DesignPolytope { vertices: VertexSet::Paired, ..boxed };
        assert!(paired.contains(1.0 / 9.0, 1.0) && paired.contains(1.0 / 6.0, 1.5));
        assert!(!paired.contains(1.0 / 9.0, 1.5));
    }

    #[test]
    fn outcome_splits_and_checks_the_claim() {
        let rs = vec![result(0, true, Some(5.0), 3.9), result(1, true, Some(8.0), 3.0), result(2, false, None, 4.0), result(3, false, Some(15.0), 2.0)];
        let o = outcome(&rs);
        assert_eq!((o.inside.runs, o.inside.settled, o.outside.runs, o.outside.settled), (2, 2, 2, 0));
        assert!(o.inside_claim_holds);
        assert_eq!(o.outside.settle_time_s.unwrap().max, 15.0);
        assert_eq!(o.outside.share_settled, Some(0.0));
        assert_eq!((o.inside.outside_design_detected, o.outside.outside_design_detected), (0, 2));
        let mut bad = rs.clone();
        bad[1].max_input_norm = 4.5;
        bad[1].input_bound_held = false;
        assert!(!outcome(&bad).inside_claim_holds);
        let w: Vec<usize> = worst_runs(&rs, 3).iter().map(|r| r.case.run).collect();
        assert_eq!(w, vec![2, 3, 1]);
    }

    #[test]
    fn ecdf_ends_at_the_settled_share() {
        let pts = ecdf(&[Some(2.0), None, Some(1.0), None], 20.0);
        assert_eq!(pts.first(), Some(&(0.0, 0.0)));
        assert_eq!(pts.last(), Some(&(20.0, 0.5)));
        assert!(pts.windows(2).all(|w| w[0].0 <= w[1].0 && w[0].1 <= w[1].1));
    }

    #[test]
    fn rows_have_the_header_s_columns_and_empty_settle_when_never() {
        let cols = CAMPAIGN_CSV_HEADER.split(',').count();
        let row = csv_row(&result(4, false, None, 1.0));
        assert_eq!(row.trim_end().split(',').count(), cols);
        let settle_col = CAMPAIGN_CSV_HEADER.split(',').position(|c| c == "settle_time_s").unwrap();
        assert_eq!(row.trim_end().split(',').nth(settle_col), Some(""));
        let col = |name: &str| CAMPAIGN_CSV_HEADER.split(',').position(|c| c == name).unwrap();
        let cells: Vec<&str> = row.trim_end().split(',').collect();
        assert_eq!((cells[col("beta_hat")], cells[col("outside_design_events")], cells[col("first_detection_step")]), ("", "1", "12"));
        assert_eq!(solver_times_row(&result(4, false, None, 1.0)).split(',').count(), SOLVER_TIMES_CSV_HEADER.split(',').count());
    }
}
