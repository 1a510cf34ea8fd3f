//! The realtime plant's clock: periods on an absolute `CLOCK_MONOTONIC` schedule
//! t0 + k * T / time_scale, the answer deadline inside each period, and the absolute sleep.
//!
//! Period starts are computed from k (never accumulated), so there is no drift. A wake-up
//! after the next period already began is an overrun: the missed periods are skipped (the plant
//! integrates them under its hold policy without publishing), never bursted.

use std::time::Duration;

use shared::contract::{mono_now_ns, timespec_of_ns};

/// Absolute period schedule.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Schedule {
    t0_ns: u64,
    period_ns: f64,
}

impl Schedule {
    /// Periods of `period_s / time_scale` seconds from `t0_ns` (monotonic nanoseconds).
    pub fn new(t0_ns: u64, period_s: f64, time_scale: f64) -> Schedule {
        Schedule { t0_ns, period_ns: period_s / time_scale * 1e9 }
    }

    /// Wall-clock length of one period, nanoseconds.
    pub fn period_ns(&self) -> f64 {
        self.period_ns
    }

    /// Start of period k (monotonic ns).
    #[inline]
    pub fn start(&self, k: u64) -> u64 {
        // saturating: a start beyond u64 nanoseconds is "never", not a wrapped time in the past
        self.t0_ns.saturating_add((k as f64 * self.period_ns).round() as u64)
    }

    /// Deadline for the answer to sample k: the start of period k+1 minus `margin_ns` (time kept
    /// to integrate and log before the next period), never before the start of period k.
    #[inline]
    pub fn deadline(&self, k: u64, margin_ns: u64) -> u64 {
        self.start(k + 1).saturating_sub(margin_ns).max(self.start(k))
    }

    /// The period that contains `now`: the k with start(k) <= now < start(k+1) (0 before t0).
    #[inline]
    pub fn period_at(&self, now: u64) -> u64 {
        if now <= self.t0_ns {
            return 0;
        }
        let mut k = ((now - self.t0_ns) as f64 / self.period_ns).floor() as u64;
        // the float estimate may be one off against the rounded starts
        while k > 0 && self.start(k) > now {
            k -= 1;
        }
        while self.start(k + 1) <= now {
            k += 1;
        }
        k
    }

    /// Where to go after waking at `wake` for period `k`: `(served, skipped)`. `served` is the
    /// period that contains `wake` (or `k` when on time); `skipped = served - k` whole periods
    /// were missed.
    #[inline]
    pub fn after_wake(&self, k: u64, wake: u64) -> (u64, u64) {
        if wake < self.start(k + 1) {
            (k, 0)
        } else {
            let served = self.period_at(wake);
            (served, served - k)
        }
    }
}

/// Default time kept between the answer deadline and the next period: a tenth of the period,
/// at most 1 ms (integration and the CSV row take a few microseconds; the rest absorbs the
/// wait's timer overshoot).
pub fn default_margin_ns(period_ns: f64) -> u64 {
    (period_ns / 10.0).min(1e6) as u64
}

/// The longest a stop request can go unseen in [`sleep_until`]: its last stretch.
pub const SLEEP_STOP_LATENCY_NS: u64 = 2_000_000;

/// Longest single wait on the stop descriptor in [`sleep_until`]: a normal thread's poll may
/// end a thousandth of its timeout late (Linux), which must stay inside the last stretch.
const STOP_WAIT_CHUNK_NS: u64 = 1_000_000_000;

/// Sleeps until the absolute monotonic time `t_ns`. Returns `false` when a stop was requested
/// during the sleep and `stop()` says to stop; other interruptions resume the sleep. Returns at
/// once when `t_ns` has passed.
///
/// All but the last [`SLEEP_STOP_LATENCY_NS`] waits on the stop descriptor
/// (`runtime::signals::wait_for_stop`), so a stop that no EINTR reports (a signal taken by
/// another thread, or one that landed just before the sleep) ends a long sleep too; the last
/// stretch is one `clock_nanosleep(TIMER_ABSTIME)` to `t_ns`, whose wake-up the plant measures.
pub fn sleep_until(t_ns: u64, stop: &dyn Fn() -> bool) -> bool {
    loop {
        let left = t_ns.saturating_sub(mono_now_ns());
        if left <= SLEEP_STOP_LATENCY_NS {
            break;
        }
        let chunk = (left - SLEEP_STOP_LATENCY_NS).min(STOP_WAIT_CHUNK_NS);
        if runtime::signals::wait_for_stop(Duration::from_nanos(chunk)) {
            if stop() {
                return false;
            }
            // a stop this caller does not act on: the descriptor stays readable, so sleep the
            // rest without it rather than spin
            break;
        }
    }
    let ts = timespec_of_ns(t_ns);
    loop {
        // SAFETY: valid timespec; the remaining-time pointer may be null with TIMER_ABSTIME.
        let rc = unsafe {
            libc::clock_nanosleep(libc::CLOCK_MONOTONIC, libc::TIMER_ABSTIME, &ts, core::ptr::null_mut())
        };
        match rc {
            0 => return true,
            libc::EINTR => {
                if stop() {
                    return false;
                }
            }
            // EINVAL/ENOTSUP cannot happen with these arguments; do not spin on them.
            _ => return true,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn starts_are_absolute_and_do_not_drift() {
        // 0.1 s / 3 is not a whole number of nanoseconds
        let s = Schedule::new(1_000, 0.1, 3.0);
        assert_eq!(s.start(0), 1_000);
        assert_eq!(s.start(3), 1_000 + 100_000_000);
        assert_eq!(s.start(3_000_000), 1_000 + 100_000_000_000_000);
        for k in 0..1000 {
            let d = s.start(k + 1) - s.start(k);
            assert!((33_333_333..=33_333_334).contains(&d), "{d}");
        }
    }

    #[test]
    fn period_at_matches_the_rounded_starts() {
        let s = Schedule::new(5, 0.1, 7.0);
        for k in [0u64, 1, 2, 10, 999, 123_456] {
            let a = s.start(k);
            let b = s.start(k + 1);
            assert_eq!(s.period_at(a), k);
            assert_eq!(s.period_at(b - 1), k);
            assert_eq!(s.period_at(b), k + 1);
        }
        assert_eq!(s.period_at(0), 0);
    }

    #[test]
    fn late_wake_skips_whole_periods_only() {
        let s = Schedule::new(0, 0.1, 10.0); // 10 ms periods
        let ms = 1_000_000;
        assert_eq!(s.after_wake(4, 40 * ms + 3), (4, 0)); // a little late: still period 4
        assert_eq!(s.after_wake(4, 49 * ms), (4, 0));
        assert_eq!(s.after_wake(4, 50 * ms), (5, 1)); // period 5 began: 4 is lost
        assert_eq!(s.after_wake(4, 72 * ms), (7, 3));
    }

    #[test]
    fn starts_beyond_u64_nanoseconds_saturate_and_period_at_ends() {
        // a period of 1e13 s of wall clock: start(2) is past u64 nanoseconds; wrapped, it would
        // lie in the past and period_at would count up for ever
        let s = Schedule::new(1_000, 10.0, 1e-12);
        assert_eq!(s.start(2), u64::MAX);
        assert!(s.start(1) > s.start(0) && s.start(2) >= s.start(1));
        assert_eq!(s.period_at(2_000), 0);
        assert_eq!(s.deadline(5, 1_000_000), u64::MAX, "never before its own (saturated) start");
    }

    #[test]
    fn deadline_keeps_the_margin_inside_the_period() {
        let s = Schedule::new(0, 0.1, 10.0);
        assert_eq!(s.deadline(2, 1_000_000), 29_000_000);
        assert_eq!(s.deadline(2, 50_000_000), 20_000_000); // margin larger than a period
        assert_eq!(default_margin_ns(s.period_ns()), 1_000_000);
        assert_eq!(default_margin_ns(2e6), 200_000);
    }

    #[test]
    fn sleep_until_the_past_returns_at_once_and_the_future_is_reached() {
        let now = shared::contract::mono_now_ns();
        assert!(sleep_until(now.saturating_sub(1_000_000), &|| false));
        let target = shared::contract::mono_now_ns() + 2_000_000;
        assert!(sleep_until(target, &|| false));
        assert!(shared::contract::mono_now_ns() >= target);
    }
}
