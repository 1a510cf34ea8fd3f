//! Where a realtime plant's answer windows fall on this process's clock, so that a solve can
//! be bounded by the time its answer is still useful instead of by a budget counted from its
//! own start (which lets the work of one late step push the next answers late too).
//!
//! The plant's period k starts at `t0 + k P` and it waits for the answer until the next start
//! minus its margin (docs/contract.md 4.2: a tenth of the period, at most 1 ms). Every stamp
//! is late by a delay that is never negative (the plant's wake-up; for arrivals also the
//! transport and this process's wake-up), so the least delayed samples lie on the schedule:
//! P is the slope between the least delayed send stamps of the run's first samples and of its
//! latest ones (the assumed P, T over the time scale, until they are far enough apart), and
//! t0 the least of `arrival - seq P` over the latest arrivals. One late stamp, at the start
//! or now, moves neither. Pure: samples in, times out; no clock is read here.

use heapless::Deque;

/// Recent arrivals kept: the least delayed of them places t0 (a rig's clock may drift
/// against this one; a short window follows it).
const WINDOW: usize = 64;
/// Of them, those used while the period is not measured yet: an assumed period off by e
/// moves t0 by up to e periods per arrival used.
const WINDOW_UNMEASURED: usize = 4;
/// Samples at the start of a run, and at its end, among which the least delayed send stamp
/// is taken for the period.
const ENDS: usize = 16;
/// Periods between the two ends before the measured period replaces the assumed one.
const MEASURE_SPAN: u64 = 32;
/// Measured and assumed periods further apart than this (relative) are said once per plant
/// run: the assumed one (`--time-scale`) is wrong.
const MISMATCH: f64 = 0.05;

/// The plant's answer windows, from its samples' sequence numbers and stamps.
#[derive(Debug, Clone)]
pub struct PlantSchedule {
    assumed_period_ns: f64,
    period_ns: f64,
    plant_run_id: Option<u64>,
    last_seq: u64,
    /// (seq, send stamp) of the run's first samples, and of its latest ones.
    first_sends: Deque<(u64, u64), ENDS>,
    latest_sends: Deque<(u64, u64), ENDS>,
    /// (seq, arrival) of recent samples.
    arrivals: Deque<(u64, u64), WINDOW>,
    mismatch_reported: bool,
    /// The period is this run's own (its stamps span enough periods).
    measured: bool,
}

/// What [`PlantSchedule::observe`] found worth saying once per plant run.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PeriodMismatch {
    pub assumed_ms: f64,
    pub measured_ms: f64,
}

/// The sample of `points` least delayed against a schedule of period `p`.
fn least_delayed(points: &Deque<(u64, u64), ENDS>, p: f64) -> Option<(u64, u64)> {
    points.iter().copied().min_by(|a, b| (a.1 as f64 - a.0 as f64 * p).total_cmp(&(b.1 as f64 - b.0 as f64 * p)))
}

impl PlantSchedule {
    /// For a plant whose wall-clock period is `period_ns` as far as this process knows.
    pub fn new(period_ns: f64) -> PlantSchedule {
        PlantSchedule {
            assumed_period_ns: period_ns,
            period_ns,
            plant_run_id: None,
            last_seq: 0,
            first_sends: Deque::new(),
            latest_sends: Deque::new(),
            arrivals: Deque::new(),
            mismatch_reported: false,
            measured: false,
        }
    }

    /// One accepted sample: its plant run, sequence number, send stamp (the plant's clock) and
    /// arrival (this process's clock). A new plant run starts the schedule again, from the
    /// period in use. Returns the
    /// mismatch between the assumed and the measured period the first time a run shows it.
    pub fn observe(&mut self, plant_run_id: u64, seq: u64, send_ns: u64, arrival_ns: u64) -> Option<PeriodMismatch> {
        if self.plant_run_id != Some(plant_run_id) || seq < self.last_seq {
            // a restarted plant most likely runs at the rate last measured
            let period_ns = self.period_ns;
            *self = PlantSchedule { plant_run_id: Some(plant_run_id), period_ns, ..PlantSchedule::new(self.assumed_period_ns) };
        }
        self.last_seq = seq;
        if !self.first_sends.is_full() {
            let _ = self.first_sends.push_back((seq, send_ns));
        }
        if self.latest_sends.is_full() {
            self.latest_sends.pop_front();
        }
        let _ = self.latest_sends.push_back((seq, send_ns));
        if self.arrivals.is_full() {
            self.arrivals.pop_front();
        }
        let _ = self.arrivals.push_back((seq, arrival_ns));
        let (Some(a), Some(b)) = (least_delayed(&self.first_sends, self.period_ns), least_delayed(&self.latest_sends, self.period_ns)) else {
            return None;
        };
        if b.0 < a.0 + MEASURE_SPAN || b.1 <= a.1 {
            return None;
        }
        self.period_ns = (b.1 - a.1) as f64 / (b.0 - a.0) as f64;
        self.measured = true;
        let off = (self.period_ns / self.assumed_period_ns - 1.0).abs() > MISMATCH;
        if !off || std::mem::replace(&mut self.mismatch_reported, true) {
            return None;
        }
        Some(PeriodMismatch { assumed_ms: self.assumed_period_ns / 1e6, measured_ms: self.period_ns / 1e6 })
    }

    /// The period in use (ns): the assumed one until the run's stamps span enough periods,
    /// then the measured one.
    pub fn period_ns(&self) -> f64 {
        self.period_ns
    }

    /// Latest arrival time (this process's clock, ns) at which the answer to state `seq` still
    /// meets the plant's deadline, less `guard` of a period for sending it; None before any
    /// sample.
    pub fn answer_by_ns(&self, seq: u64, guard: f64) -> Option<u64> {
        let p = self.period_ns;
        // t0 + (smallest delay): the least of arrival - seq P, over the latest few arrivals
        // while P is not this run's own
        let used = if self.measured { WINDOW } else { WINDOW_UNMEASURED };
        let t0 = self.arrivals.iter().rev().take(used).map(|&(k, at)| at as f64 - k as f64 * p).min_by(f64::total_cmp)?;
        let plant_margin = (0.1 * p).min(1e6);
        let by = t0 + (seq as f64 + 1.0) * p - plant_margin - guard * p;
        Some(by.max(0.0) as u64)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: f64 = 1e6;

    /// Arrivals at start + delay, delays from a fixed pseudo-random sequence with a floor of 5 us.
    fn feed(s: &mut PlantSchedule, run: u64, seqs: std::ops::Range<u64>, period_ns: f64, t0: u64) {
        for k in seqs {
            let delay = 5_000 + (k * 7919 % 97) * 1_000; // 5 to 101 us
            let start = t0 + (k as f64 * period_ns) as u64;
            assert_eq!(s.observe(run, k, start + 2_000, start + delay), None);
        }
    }

    #[test]
    fn the_answer_window_is_the_next_start_less_the_plants_margin_and_the_guard() {
        let mut s = PlantSchedule::new(1.0 * MS);
        assert_eq!(s.answer_by_ns(0, 0.1), None);
        let t0 = 5_000_000_000;
        feed(&mut s, 1, 0..200, 1.0 * MS, t0);
        // period 200 starts at t0 + 200 ms; the plant waits until 0.9 ms after; guard 0.1 ms
        let by = s.answer_by_ns(200, 0.1).unwrap() as f64;
        let exact = t0 as f64 + 200.0 * MS + 0.8 * MS;
        // late by the smallest delay seen (5 us), never early
        assert!(by >= exact && by - exact <= 6_000.0, "{} us after the exact bound", (by - exact) / 1e3);
        // a 100 ms period: the plant's margin is at most 1 ms (10 states: the period not yet
        // measured, t0 from the latest 4, delays 16 us and more)
        let mut s = PlantSchedule::new(100.0 * MS);
        feed(&mut s, 1, 0..10, 100.0 * MS, t0);
        let by = s.answer_by_ns(10, 0.0).unwrap() as f64 - (t0 as f64 + 1099.0 * MS);
        assert!((0.0..=101_000.0).contains(&by), "{by}");
    }

    #[test]
    fn a_late_arrival_does_not_move_the_window() {
        let mut s = PlantSchedule::new(1.0 * MS);
        let t0 = 1_000_000_000;
        feed(&mut s, 7, 0..100, 1.0 * MS, t0);
        let before = s.answer_by_ns(101, 0.1).unwrap();
        // state 100 arrives 0.7 ms into its period (this process was busy)
        s.observe(7, 100, t0 + 100_002_000, t0 + 100_700_000);
        assert_eq!(s.answer_by_ns(101, 0.1).unwrap(), before);
    }

    #[test]
    fn a_new_plant_run_starts_again_and_a_wrong_period_is_measured_and_said_once_per_run() {
        let mut s = PlantSchedule::new(10.0 * MS);
        feed(&mut s, 1, 0..100, 10.0 * MS, 0);
        // restarted plants run at 1 ms, not at the assumed 10 ms: each run says so once
        for (run, t0) in [(2u64, 2_000_000_000u64), (3, 3_000_000_000)] {
            let mut said = Vec::new();
            for k in 0..200u64 {
                let start = t0 + k * 1_000_000;
                if let Some(m) = s.observe(run, k, start + 2_000, start + 10_000) {
                    said.push((k, m));
                }
                if run == 3 && k == 5 {
                    // before its own stamps span enough, a restarted plant's windows are placed
                    // with the period last measured, not the assumed one
                    assert_eq!(s.answer_by_ns(5, 0.1).unwrap(), t0 + 5 * 1_000_000 + 10_000 + 800_000);
                }
            }
            assert_eq!(said.len(), 1, "run {run}: {said:?}");
            let (k, m) = said[0];
            assert!(k < 64, "said at step {k}");
            assert!((m.assumed_ms - 10.0).abs() < 1e-9 && (m.measured_ms - 1.0).abs() < 1e-6, "{m:?}");
            assert!((s.period_ns() - 1.0 * MS).abs() < 1.0);
            let by = s.answer_by_ns(200, 0.1).unwrap();
            assert!(by.abs_diff(t0 + 200 * 1_000_000 + 10_000 + 800_000) <= 1, "{by}");
        }
    }

    #[test]
    fn a_period_slightly_off_the_assumed_one_is_followed_not_left_to_move_the_window() {
        // the time scale says 1 ms; the plant runs at 1.01 ms (and at 0.995 ms): no mismatch
        // to say, but the window must still be where the plant's is, not 64 x 1 % early
        for true_ms in [1.01, 0.995] {
            let mut s = PlantSchedule::new(1.0 * MS);
            let t0 = 7_000_000_000;
            for (upto, within_us) in [(30u64, 150.0), (500, 10.0)] {
                // before the period is measured (30 states) the latest 4 arrivals place t0:
                // off by at most 4 % of a period plus their least delay; after, by the delay
                feed(&mut s, 1, if upto == 30 { 0..30 } else { 30..500 }, true_ms * MS, t0);
                let by = s.answer_by_ns(upto, 0.1).unwrap() as f64;
                let exact = t0 as f64 + upto as f64 * true_ms * MS + 0.8 * true_ms * MS;
                assert!((by - exact).abs() <= within_us * 1e3, "{true_ms} ms, {upto} states: {} us off", (by - exact) / 1e3);
            }
        }
    }

    #[test]
    fn one_late_stamp_at_the_start_or_later_does_not_change_the_period() {
        for late_seq in [0u64, 64] {
            let mut s = PlantSchedule::new(1.0 * MS);
            let t0 = 9_000_000_000;
            for k in 0..300u64 {
                let start = t0 + k * 1_000_000;
                // that state is published 50 ms late
                let late = if k == late_seq { 50_000_000 } else { 0 };
                assert_eq!(s.observe(4, k, start + 2_000 + late, start + 20_000 + late), None, "late stamp at {late_seq}, step {k}");
            }
            assert!((s.period_ns() - 1.0 * MS).abs() < 1.0, "{}", s.period_ns());
        }
    }
}
