//! When a polling recorder looks for samples next: in the middle of the loop's period, where
//! the loop is idle, once its rhythm is known; every `--poll-ms` otherwise.
//!
//! A paced loop publishes a state at the start of each period and its answer shortly after,
//! then sleeps. A recorder that wakes at its own pace lands, now and then, on the loop's busy
//! moment and (on 2 cores) delays it; one that wakes half a period after the newest state
//! finds both samples there and the loop asleep; a fast loop is looked at only every second
//! or third period, since each wake-up costs the machine (about 17 us of CPU on the
//! development VM). The rhythm is the interval between two
//! consecutive states of one plant run; it is trusted once two intervals in a row agree
//! within a quarter, and forgotten when a run changes or the intervals stop agreeing.
//! Waking once per period loses nothing (the subscriber buffer holds 4 samples per stream); a
//! loop that speeds up more than fourfold from one period to the next can lose samples until
//! the new rhythm is caught (the sequence numbers show it). A stream faster than 2 kHz cannot
//! be kept whole through a 4-sample buffer by any observer; it is looked at every 10 ms.

/// Shortest period waited on: a faster loop has no idle half worth aiming at, and is polled
/// every `--poll-ms`.
pub const MIN_LOCKED_PERIOD_NS: u64 = 500_000;

/// How often a stream faster than 2 kHz is looked at. No observer with the contract's 4-sample
/// buffer keeps such a stream whole, so the file shows gaps however often it looks; looking
/// rarely keeps the cost to the loop small (measured: 1 ms looks put a back-to-back loop's
/// round-trip p99 at about 1.1-1.2x).
pub const TOO_FAST_POLL_NS: u64 = 10_000_000;

/// A newest state older than this many periods gives no phase (the loop stalled or stopped).
pub const STALE_PERIODS: u64 = 4;

/// Longest sleep, however slow the loop: bounds how late a signal or a new run is seen.
pub const MAX_SLEEP_NS: u64 = 100_000_000;

/// A fast loop is looked at every `stride` periods, as many as fit in this span...
pub const STRIDE_SPAN_NS: u64 = 3_000_000;

/// ...but at most this many, so that a look that comes a period late still finds the buffer
/// (4 samples per stream) not full.
pub const MAX_STRIDE: u64 = 3;
const _: () = assert!(
    MAX_STRIDE < shared::contract::qos::SUBSCRIBER_BUFFER as u64,
    "a look one period late must find the subscriber buffer not full"
);

/// The loop's rhythm as seen in the state stream.
#[derive(Debug, Default, Clone, Copy)]
pub struct Rhythm {
    /// (plant run, seq, send stamp) of the newest state.
    last: Option<(u64, u64, u64)>,
    /// The last interval between consecutive states, ns.
    interval_ns: Option<u64>,
    /// The period waited on: set once two intervals in a row agree.
    period_ns: Option<u64>,
    /// Two intervals in a row shorter than [`MIN_LOCKED_PERIOD_NS`]: a stream no 4-sample
    /// buffer keeps whole, looked at every [`TOO_FAST_POLL_NS`].
    too_fast: bool,
}

impl Rhythm {
    /// A state of plant run `run` with sequence number `seq`, stamped `send_ns` by its sender.
    pub fn observe_state(&mut self, run: u64, seq: u64, send_ns: u64) {
        let interval = match self.last {
            Some((r, s, t)) if r == run && seq == s + 1 && send_ns > t => Some(send_ns - t),
            Some((r, s, _)) if r == run && seq <= s => return, // history re-delivered, or older
            _ => None,
        };
        self.last = Some((run, seq, send_ns));
        self.period_ns = match (self.interval_ns, interval) {
            (Some(prev), Some(now)) if now.abs_diff(prev) <= prev / 4 && now >= MIN_LOCKED_PERIOD_NS => Some(now),
            _ => None,
        };
        self.too_fast = matches!((self.interval_ns, interval), (Some(prev), Some(now)) if prev < MIN_LOCKED_PERIOD_NS && now < MIN_LOCKED_PERIOD_NS);
        self.interval_ns = interval;
    }

    /// The period waited on, when the rhythm is known.
    pub fn period_ns(&self) -> Option<u64> {
        self.period_ns
    }

    /// Whether the rhythm is known and the newest state's stamp gives its phase at `now_ns`.
    /// The stamp must be on this host's clock: one from the future or older than
    /// [`STALE_PERIODS`] periods (a sender with another clock, a stalled loop) gives none.
    pub fn phase_usable(&self, now_ns: u64) -> bool {
        match (self.period_ns, self.last) {
            (Some(period), Some((_, _, sent))) => sent <= now_ns.saturating_add(period) && now_ns.saturating_sub(sent) <= STALE_PERIODS * period,
            _ => false,
        }
    }

    /// The newest two intervals were both shorter than [`MIN_LOCKED_PERIOD_NS`].
    pub fn too_fast(&self) -> bool {
        self.too_fast
    }

    /// How long to sleep from `now_ns`: when the rhythm is known, to the middle of a period
    /// (half a period after the newest state's stamp, plus whole periods: [`MAX_STRIDE`] - 1
    /// more for a loop faster than [`STRIDE_SPAN_NS`] a period, or the next middle when that
    /// is past), else `poll_ns` (also when the newest stamp is not on this host's clock or
    /// older than [`STALE_PERIODS`]); never more than [`MAX_SLEEP_NS`].
    pub fn sleep_ns(&self, now_ns: u64, poll_ns: u64) -> u64 {
        let fallback = if self.too_fast { TOO_FAST_POLL_NS } else { poll_ns.min(MAX_SLEEP_NS) };
        let (Some(period), Some((_, _, sent))) = (self.period_ns, self.last) else {
            return fallback;
        };
        if !self.phase_usable(now_ns) {
            return fallback;
        }
        let stride = stride_of(period);
        let mid = sent.saturating_add(period / 2 + (stride - 1) * period);
        let target = match mid.checked_sub(now_ns) {
            Some(ahead) => now_ns + ahead,
            None => mid + ((now_ns - mid) / period + 1) * period,
        };
        (target - now_ns).clamp(1, MAX_SLEEP_NS)
    }
}

/// Every how many periods a loop of this period is looked at: fewer wake-ups of a fast loop,
/// with room left in the buffer.
pub fn stride_of(period_ns: u64) -> u64 {
    (STRIDE_SPAN_NS / period_ns.max(1)).clamp(1, MAX_STRIDE)
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    #[test]
    fn unknown_rhythm_polls_at_the_given_period() {
        let mut r = Rhythm::default();
        assert_eq!(r.sleep_ns(0, MS), MS);
        r.observe_state(7, 0, 10 * MS);
        r.observe_state(7, 1, 11 * MS);
        assert_eq!(r.period_ns(), None, "one interval is not a rhythm yet");
        assert_eq!(r.sleep_ns(11 * MS + 100, MS), MS);
    }

    #[test]
    fn a_steady_loop_is_woken_on_in_the_middle_of_its_period() {
        let mut r = Rhythm::default();
        for k in 0..4 {
            r.observe_state(7, k, 10 * MS + k * 2 * MS + (k % 2) * 10_000);
        }
        let period = r.period_ns().expect("locked");
        assert!(period.abs_diff(2 * MS) <= 10_000);
        let sent = 10 * MS + 3 * 2 * MS + 10_000;
        // just after the state: sleep to half a period after it
        assert_eq!(r.sleep_ns(sent + 50_000, MS), sent + period / 2 - (sent + 50_000));
        // past the middle (the recorder was late): the next period's middle, not a burst now
        let late = sent + period / 2 + 300_000;
        let s = r.sleep_ns(late, MS);
        assert_eq!(late + s, sent + period / 2 + period);
        // a loop a few periods late: still a middle of its rhythm
        let late = sent + 3 * period + 1;
        let s = r.sleep_ns(late, MS);
        assert!(s <= period && (late + s - sent) % period == period / 2, "{s}");
        // a stalled loop: polled again until it is back
        assert_eq!(r.sleep_ns(sent + 10 * period, MS), MS);
    }

    #[test]
    fn stamps_on_another_clock_give_no_phase() {
        // a rig that stamps CLOCK_REALTIME (about 1.8e18 ns) seen by a host whose
        // CLOCK_MONOTONIC reads about 5e13: a steady rhythm, but no usable phase
        let mut r = Rhythm::default();
        let epoch = 1_800_000_000 * 1_000 * MS;
        for k in 0..4 {
            r.observe_state(1, k, epoch + k * MS);
        }
        assert!(r.period_ns().is_some());
        assert_eq!(r.sleep_ns(50_000 * 1_000 * MS, MS), MS, "a stamp from the future");
        assert!(!r.phase_usable(50_000 * 1_000 * MS));
        let mut r = Rhythm::default();
        for k in 0..4 {
            r.observe_state(1, k, 1_000 + k * MS);
        }
        assert_eq!(r.sleep_ns(50_000 * 1_000 * MS, MS), MS, "a stamp far in the past");
    }

    #[test]
    fn a_new_run_a_gap_or_a_changed_rate_forgets_the_rhythm() {
        let steady = |r: &mut Rhythm, run: u64, from: u64, t0: u64| {
            for k in 0..3 {
                r.observe_state(run, from + k, t0 + k * 10 * MS);
            }
            assert!(r.period_ns().is_some());
        };
        let mut r = Rhythm::default();
        steady(&mut r, 1, 0, 0);
        r.observe_state(2, 0, 25 * MS); // a restarted plant
        assert_eq!(r.period_ns(), None);

        let mut r = Rhythm::default();
        steady(&mut r, 1, 0, 0);
        r.observe_state(1, 5, 50 * MS); // lost samples
        assert_eq!(r.period_ns(), None);

        let mut r = Rhythm::default();
        steady(&mut r, 1, 0, 0);
        r.observe_state(1, 3, 21 * MS); // the loop sped up tenfold
        assert_eq!(r.period_ns(), None);
        assert_eq!(r.sleep_ns(21 * MS, MS), MS);

        let mut r = Rhythm::default();
        steady(&mut r, 1, 0, 0);
        r.observe_state(1, 2, 20 * MS); // the state's history, delivered again: ignored
        assert!(r.period_ns().is_some());
    }

    #[test]
    fn a_fast_loop_is_looked_at_every_few_periods_with_room_in_the_buffer() {
        let mut r = Rhythm::default();
        for k in 0..4 {
            r.observe_state(1, k, k * MS);
        }
        let sent = 3 * MS;
        // 1 ms periods: every third, in the middle of the third period after the newest state
        assert_eq!(sent + 100 + r.sleep_ns(sent + 100, MS), sent + 2 * MS + MS / 2);
    }

    #[test]
    fn a_back_to_back_loop_is_looked_at_rarely() {
        let mut r = Rhythm::default();
        r.observe_state(1, 0, 0);
        r.observe_state(1, 1, 20_000);
        assert!(!r.too_fast(), "one short interval is not enough");
        assert_eq!(r.sleep_ns(30_000, MS), MS);
        for k in 2..10 {
            r.observe_state(1, k, k * 20_000);
        }
        assert_eq!(r.period_ns(), None);
        assert!(r.too_fast());
        assert_eq!(r.sleep_ns(200_000, MS), TOO_FAST_POLL_NS);
        // the next look finds a gap, then consecutive samples again: still too fast
        r.observe_state(1, 500, 10 * MS);
        assert!(!r.too_fast());
        r.observe_state(1, 501, 10 * MS + 20_000);
        r.observe_state(1, 502, 10 * MS + 40_000);
        assert!(r.too_fast());
        // the loop slows to 1 kHz: polled every poll_ns until the rhythm is caught
        r.observe_state(1, 503, 11 * MS);
        assert!(!r.too_fast());
        assert_eq!(r.sleep_ns(11 * MS, MS), MS);
    }

    #[test]
    fn a_slow_loop_sleeps_at_most_the_cap() {
        let mut r = Rhythm::default();
        for k in 0..3 {
            r.observe_state(1, k, k * 1_000 * MS);
        }
        assert!(r.sleep_ns(2_000 * MS + 1, MS) <= MAX_SLEEP_NS);
    }
}
