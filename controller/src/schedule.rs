//! Where a realtime plant's answer windows fall on this process's clock, so that a solve can
//! be bounded by the time its answer is still useful instead of by a budget counted from its
//! own start (which lets the work of one late step push the next answers late too).
//!
//! The plant's period k starts at `t0 + k P` (P = T / time scale) and it waits for the answer
//! until the next start minus its margin (docs/contract.md 4.2: a tenth of the period, at most
//! 1 ms). A sample arrives at its period's start plus a delay that is never negative (the
//! plant's wake-up, the transport, this process's wake-up), so the least of `arrival - seq P`
//! over recent samples places `t0` (late by the smallest delay seen). Pure: samples in,
//! times out; no clock is read here.

use heapless::Deque;

/// Recent arrivals kept: the smallest delay among them places the schedule (a plant's clock
/// may drift against this one; a short window follows it).
const WINDOW: usize = 64;
/// Samples of a plant run before its measured period is compared with the assumed one.
const MEASURE_AFTER: u64 = 64;
/// Measured and assumed periods further apart than this (relative) mean the assumed one is
/// wrong (a `--time-scale` other than the plant's): the measured one is used from then on.
const MISMATCH: f64 = 0.05;

/// The plant's answer windows, from its samples' sequence numbers and arrival times.
#[derive(Debug, Clone)]
pub struct PlantSchedule {
    assumed_period_ns: f64,
    period_ns: f64,
    plant_run_id: Option<u64>,
    /// (seq, send stamp) of the plant run's first sample: the span the period is measured on.
    first: (u64, u64),
    last_seq: u64,
    /// (seq, arrival) of recent samples.
    recent: Deque<(u64, u64), WINDOW>,
    mismatch_reported: bool,
}

/// What [`PlantSchedule::observe`] found worth saying once.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PeriodMismatch {
    pub assumed_ms: f64,
    pub measured_ms: f64,
}

impl PlantSchedule {
    /// For a plant whose wall-clock period is `period_ns` as far as this process knows.
    pub fn new(period_ns: f64) -> PlantSchedule {
        PlantSchedule {
            assumed_period_ns: period_ns,
            period_ns,
            plant_run_id: None,
            first: (0, 0),
            last_seq: 0,
            recent: Deque::new(),
            mismatch_reported: false,
        }
    }

    /// One accepted sample: its plant run, sequence number, send stamp (the plant's clock) and
    /// arrival (this process's clock). A new plant run starts the schedule again. Returns the
    /// mismatch between the assumed and the measured period the first time it is seen.
    pub fn observe(&mut self, plant_run_id: u64, seq: u64, send_ns: u64, arrival_ns: u64) -> Option<PeriodMismatch> {
        if self.plant_run_id != Some(plant_run_id) || seq < self.last_seq {
            self.plant_run_id = Some(plant_run_id);
            self.first = (seq, send_ns);
            self.recent.clear();
            self.period_ns = self.assumed_period_ns;
        }
        self.last_seq = seq;
        if self.recent.is_full() {
            self.recent.pop_front();
        }
        let _ = self.recent.push_back((seq, arrival_ns));
        let span = seq - self.first.0;
        if span < MEASURE_AFTER || send_ns <= self.first.1 {
            return None;
        }
        // the plant's own stamps over the whole run: their delays do not add up
        let measured = (send_ns - self.first.1) as f64 / span as f64;
        if (measured / self.assumed_period_ns - 1.0).abs() <= MISMATCH {
            return None;
        }
        self.period_ns = measured;
        if std::mem::replace(&mut self.mismatch_reported, true) {
            return None;
        }
        Some(PeriodMismatch { assumed_ms: self.assumed_period_ns / 1e6, measured_ms: measured / 1e6 })
    }

    /// The period in use (ns): the assumed one, or the measured one after a mismatch.
    pub fn period_ns(&self) -> f64 {
        self.period_ns
    }

    /// Latest arrival time (this process's clock, ns) at which the answer to state `seq` still
    /// meets the plant's deadline, less `guard` of a period for sending it; None before any
    /// sample.
    pub fn answer_by_ns(&self, seq: u64, guard: f64) -> Option<u64> {
        let p = self.period_ns;
        // t0 + (smallest delay): the least of arrival - seq P
        let t0 = self.recent.iter().map(|&(k, at)| at as f64 - k as f64 * p).min_by(f64::total_cmp)?;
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
        // a 100 ms period: the plant's margin is at most 1 ms
        let mut s = PlantSchedule::new(100.0 * MS);
        feed(&mut s, 1, 0..10, 100.0 * MS, t0);
        let by = s.answer_by_ns(10, 0.0).unwrap() as f64;
        assert!((by - (t0 as f64 + 1099.0 * MS)).abs() <= 6_000.0, "{by}");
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
    fn a_new_plant_run_starts_again_and_a_wrong_period_is_measured_and_said_once() {
        let mut s = PlantSchedule::new(10.0 * MS);
        feed(&mut s, 1, 0..100, 10.0 * MS, 0);
        // a restarted plant runs at 1 ms, not at the assumed 10 ms
        let t0 = 2_000_000_000;
        let mut said = Vec::new();
        for k in 0..200u64 {
            let start = t0 + k * 1_000_000;
            if let Some(m) = s.observe(2, k, start + 2_000, start + 10_000) {
                said.push((k, m));
            }
        }
        assert_eq!(said.len(), 1, "{said:?}");
        let (k, m) = said[0];
        assert_eq!(k, MEASURE_AFTER);
        assert!((m.assumed_ms - 10.0).abs() < 1e-9 && (m.measured_ms - 1.0).abs() < 1e-6, "{m:?}");
        assert!((s.period_ns() - 1.0 * MS).abs() < 1.0);
        let by = s.answer_by_ns(200, 0.1).unwrap();
        assert_eq!(by, t0 + 200 * 1_000_000 + 10_000 + 800_000);
    }
}
