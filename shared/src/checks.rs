//! Sample checks: a bad sample is rejected before it reaches the solver or the integrator,
//! with its cause counted. Pure functions of plain data, used by both processes.

use serde::Serialize;

use crate::config::SafetyConfig;
use crate::contract::{plant_time_of, StateSample, TorqueSample};

/// Why a sample was rejected.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Rejection {
    /// A NaN or infinite value.
    Nan,
    /// A finite value outside the physical bounds (or the input bound, for torque).
    OutOfRange,
    /// The sequence number went backwards or repeated.
    Sequence,
    /// Older than `safety.stale_after_ms` on arrival.
    Stale,
    /// Broke the contract (version, unknown flags or verdict, reserved fields).
    Contract,
    /// A state of another plant run while the current run's plant is live and has not ended
    /// (same publisher, another `plant_run_id`): not this loop's plant, not answered.
    ForeignRun,
}

impl Rejection {
    /// The cause's key in [`RejectionCounts`] (`nan`, `out_of_range`, ...).
    pub fn name(&self) -> &'static str {
        match self {
            Rejection::Nan => "nan",
            Rejection::OutOfRange => "out_of_range",
            Rejection::Sequence => "sequence",
            Rejection::Stale => "stale",
            Rejection::Contract => "contract",
            Rejection::ForeignRun => "foreign_run",
        }
    }
}

/// Rejections by cause (the `rejected_samples` object of the summaries).
#[derive(Debug, Clone, Copy, Default, Serialize, PartialEq, Eq)]
pub struct RejectionCounts {
    pub nan: u64,
    pub out_of_range: u64,
    pub sequence: u64,
    pub stale: u64,
    pub contract: u64,
    pub foreign_run: u64,
}

impl RejectionCounts {
    pub fn add(&mut self, r: Rejection) {
        match r {
            Rejection::Nan => self.nan += 1,
            Rejection::OutOfRange => self.out_of_range += 1,
            Rejection::Sequence => self.sequence += 1,
            Rejection::Stale => self.stale += 1,
            Rejection::Contract => self.contract += 1,
            Rejection::ForeignRun => self.foreign_run += 1,
        }
    }

    pub fn total(&self) -> u64 {
        self.nan + self.out_of_range + self.sequence + self.stale + self.contract + self.foreign_run
    }
}

/// The largest |phi| accepted (rad). A rig need not wrap its heading, but beyond this a
/// double resolves it no finer than 1.2e-10 rad (and at 1e18, to 128 rad): the value has
/// stopped being a heading.
pub const MAX_HEADING_RAD: f64 = 1e6;

/// How far `plant_time_s` may lie from `seq * T`, in periods. The contract defines the time as
/// `seq * T`; half a period keeps rounding and a rig's own time keeping inside while a time
/// that names another period than its `seq` (a clock that went back, a garbage value) is
/// refused: the controller evaluates the reference at this time.
pub const PLANT_TIME_TOLERANCE_PERIODS: f64 = 0.5;

/// Whether plant time `t` is sample `seq`'s: never negative, and within
/// [`PLANT_TIME_TOLERANCE_PERIODS`] of `seq * period_s`.
pub fn time_matches_seq(t: f64, seq: u64, period_s: f64) -> bool {
    t >= 0.0 && (t - plant_time_of(seq, period_s)).abs() <= PLANT_TIME_TOLERANCE_PERIODS * period_s
}

/// Whether the state `z` lies inside the configured envelope (positions, speeds) and
/// [`MAX_HEADING_RAD`]; false for a value that is not finite.
pub fn in_envelope(z: &[f64; 5], safety: &SafetyConfig) -> bool {
    z[0].abs() <= safety.max_position_m
        && z[1].abs() <= safety.max_position_m
        && z[2].abs() <= MAX_HEADING_RAD
        && z[3].abs() <= safety.max_speed_m_s
        && z[4].abs() <= safety.max_turn_rate_rad_s
}

/// Checks a state sample. `period_s` is the sample period T, `last_seq` the last accepted
/// sequence number of the same plant run (None after a resync) and `now_ns` the arrival time
/// on this host's `CLOCK_MONOTONIC`. A skipped sequence number is accepted (the newest state
/// is the best information; the gap is counted by the caller) — only backwards and repeats
/// are rejected.
pub fn check_state(s: &StateSample, safety: &SafetyConfig, period_s: f64, last_seq: Option<u64>, now_ns: u64) -> Result<(), Rejection> {
    if s.check_contract().is_err() {
        return Err(Rejection::Contract);
    }
    if !s.is_finite() {
        return Err(Rejection::Nan);
    }
    if !in_envelope(&s.z, safety) || !time_matches_seq(s.plant_time_s, s.seq, period_s) {
        return Err(Rejection::OutOfRange);
    }
    if last_seq.is_some_and(|l| s.seq <= l) {
        return Err(Rejection::Sequence);
    }
    // A stamp after the arrival is not a time on this host's clock (the publisher stamps just
    // before sending; a bridge restamps on its host): without this a stamp far in the future
    // would never count as stale.
    let age_ns = now_ns.saturating_sub(s.send_mono_ns);
    if s.send_mono_ns == 0 || s.send_mono_ns > now_ns || age_ns as f64 > safety.stale_after_ms * 1e6 {
        return Err(Rejection::Stale);
    }
    Ok(())
}

/// Checks a torque sample against the input bound. Which sample it answers (sequence and
/// run id) is the caller's matter: a late answer to an old sample is not a bad sample.
pub fn check_torque(t: &TorqueSample, u_max: f64) -> Result<(), Rejection> {
    if t.check_contract().is_err() {
        return Err(Rejection::Contract);
    }
    if !t.is_finite() {
        return Err(Rejection::Nan);
    }
    // A hair above u_max is rounding in the controller's output stage; more is a fault.
    if (t.u[0] * t.u[0] + t.u[1] * t.u[1]).sqrt() > u_max * (1.0 + 1e-9) {
        return Err(Rejection::OutOfRange);
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    const T: f64 = 0.1;
    /// When the states of these tests were sent (ns), and when they arrive.
    const SENT: u64 = 5_000_000_000;
    const NOW: u64 = SENT + 200_000;

    fn state(seq: u64) -> StateSample {
        let mut s = StateSample::new(7, seq, T * seq as f64, [1.0, 2.0, 0.3, 1.0, -0.5], 0);
        s.send_mono_ns = SENT;
        s
    }

    #[test]
    fn state_checks_by_cause() {
        let sf = SafetyConfig::default();
        let check = |s: &StateSample, last: Option<u64>| check_state(s, &sf, T, last, NOW);
        assert_eq!(check(&state(3), Some(2)), Ok(()));
        assert_eq!(check(&state(5), Some(2)), Ok(()), "gaps are accepted");
        assert_eq!(check(&state(2), Some(2)), Err(Rejection::Sequence));
        assert_eq!(check(&state(1), Some(2)), Err(Rejection::Sequence));
        let mut s = state(3);
        s.z[2] = f64::NAN;
        assert_eq!(check(&s, None), Err(Rejection::Nan));
        let mut s = state(3);
        s.z[3] = 1e3;
        assert_eq!(check(&s, None), Err(Rejection::OutOfRange));
        let mut s = state(3);
        s.send_mono_ns = NOW - 2_000_000_000;
        assert_eq!(check(&s, None), Err(Rejection::Stale));
        let mut s = state(3);
        s.contract_version = 99;
        assert_eq!(check(&s, None), Err(Rejection::Contract));
    }

    /// A heading a double no longer resolves is out of range; an unwrapped one of many turns
    /// is not.
    #[test]
    fn a_heading_beyond_the_bound_is_out_of_range() {
        let sf = SafetyConfig::default();
        for (phi, ok) in [(1e5, true), (-MAX_HEADING_RAD, true), (1.000001 * MAX_HEADING_RAD, false), (-1e18, false)] {
            let mut s = state(3);
            s.z[2] = phi;
            let want = if ok { Ok(()) } else { Err(Rejection::OutOfRange) };
            assert_eq!(check_state(&s, &sf, T, None, NOW), want, "phi = {phi}");
        }
    }

    /// The time names the sample's period: within half a period of seq * T. A time that went
    /// back, one far in the future and one of another period length are out of range.
    #[test]
    fn a_plant_time_that_is_not_seq_times_t_is_out_of_range() {
        let sf = SafetyConfig::default();
        for (seq, t, ok) in [
            (0, 0.0, true),
            (10, 1.0 + 0.049, true),
            (10, 1.0 - 0.049, true),
            (10, 1.0 + 0.051, false),
            (10, 0.5, false),
            (10, 1e18, false),
            (4_000_000_000, 4e8, true),
            (4_000_000_000, 4e8 - 0.1, false),
        ] {
            let mut s = state(seq);
            s.plant_time_s = t;
            let want = if ok { Ok(()) } else { Err(Rejection::OutOfRange) };
            assert_eq!(check_state(&s, &sf, T, None, NOW), want, "seq {seq}, t = {t}");
        }
        // another period length than the controller's: refused from the second sample on
        let s = state(2);
        assert_eq!(check_state(&s, &sf, 0.05, None, NOW), Err(Rejection::OutOfRange));
    }

    /// A stamp after the arrival is no time of this host's clock: stale, however fresh it
    /// claims to be; a stamp equal to the arrival is accepted.
    #[test]
    fn a_send_stamp_after_the_arrival_is_stale() {
        let sf = SafetyConfig::default();
        for (stamp, ok) in [(NOW, true), (NOW + 1, false), (u64::MAX, false), (0, false)] {
            let mut s = state(3);
            s.send_mono_ns = stamp;
            let want = if ok { Ok(()) } else { Err(Rejection::Stale) };
            assert_eq!(check_state(&s, &sf, T, None, NOW), want, "stamp {stamp}");
        }
    }

    #[test]
    fn torque_checks_by_cause() {
        let s = state(1);
        let ok = TorqueSample::answering(&s, 9, [2.0, 2.0], 0);
        assert_eq!(check_torque(&ok, 4.0), Ok(()));
        let big = TorqueSample::answering(&s, 9, [4.0, 0.1], 0);
        assert_eq!(check_torque(&big, 4.0), Err(Rejection::OutOfRange));
        let nan = TorqueSample::answering(&s, 9, [f64::INFINITY, 0.0], 0);
        assert_eq!(check_torque(&nan, 4.0), Err(Rejection::Nan));
        let mut counts = RejectionCounts::default();
        counts.add(Rejection::Nan);
        counts.add(Rejection::Stale);
        assert_eq!((counts.nan, counts.stale, counts.total()), (1, 1, 2));
    }
}
