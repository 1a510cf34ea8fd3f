//! Latency recording for the timing report: hdrhistogram plus a per-step series.
//!
//! A [`LatencyRecorder`] is created with room for the whole run, so recording on the hot
//! path allocates nothing. Values are nanoseconds in, microseconds out.
//!
//! Two text forms of a histogram: [`LatencyRecorder::histogram_text`] (non-empty buckets at
//! 1 us, read by `deploy/measure-rt.sh`) and [`LatencyRecorder::hgrm_text`] (HdrHistogram's
//! own percentile distribution, the `.hgrm` files its plotting tools read).

use std::fmt::Write as _;

use hdrhistogram::Histogram;
use serde::{Deserialize, Serialize};

/// n, min, mean and percentiles in microseconds (the `timing.json` entry format).
#[derive(Debug, Clone, Copy, Default, Serialize, Deserialize, PartialEq)]
pub struct LatencyStats {
    pub n: u64,
    pub min: f64,
    pub mean: f64,
    pub p50: f64,
    pub p90: f64,
    pub p99: f64,
    pub p999: f64,
    pub max: f64,
    /// False when n is too small for p99.9 to be a sample quantile (see
    /// [`percentile_supported`]): then `p999` is the largest sample, nothing more.
    #[serde(default)]
    pub p999_supported: bool,
    /// The same for p99 (n < 100: `p99` is the largest sample).
    #[serde(default)]
    pub p99_supported: bool,
}

/// True when `n` samples support the percentile `p` (a fraction): p <= 1 - 1/n, i.e. at least
/// one sample lies above it. Beyond that the quantile of the sample is its maximum, whatever
/// the distribution's tail is (p99.9 needs n >= 1000).
pub fn percentile_supported(p: f64, n: u64) -> bool {
    n > 0 && p <= 1.0 - 1.0 / n as f64 + 1e-12
}

/// Percentile ticks per half distance of the `.hgrm` output (HdrHistogram's default).
const HGRM_TICKS_PER_HALF: u32 = 5;

/// A parsed `.hgrm` table (see [`LatencyRecorder::hgrm_text`]).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct HgrmTable {
    /// `(value us, percentile fraction, total count to this value)` per line, in order.
    pub rows: Vec<(f64, f64, u64)>,
    /// The footer's `Total count`.
    pub total_count: u64,
}

/// Parses `.hgrm` text: the value lines and the footer's total count (0 when absent).
pub fn parse_hgrm(text: &str) -> HgrmTable {
    let rows = text
        .lines()
        .filter(|l| !l.starts_with('#'))
        .filter_map(|l| {
            let mut it = l.split_whitespace();
            Some((it.next()?.parse().ok()?, it.next()?.parse().ok()?, it.next()?.parse().ok()?))
        })
        .collect();
    let total = text.lines().find_map(|l| l.split_once("Total count")?.1.trim_start_matches([' ', '=']).trim_end_matches(']').trim().parse().ok());
    HgrmTable { rows, total_count: total.unwrap_or(0) }
}

pub struct LatencyRecorder {
    hist: Histogram<u64>,
    /// Per-sample value in ns, in order (for plots against step index).
    series: Vec<u64>,
}

/// Longest representable latency: 100 s. Larger values saturate.
const MAX_NS: u64 = 100_000_000_000;

impl LatencyRecorder {
    /// Room for `capacity` series entries; more are kept in the histogram only.
    pub fn new(capacity: usize) -> LatencyRecorder {
        LatencyRecorder {
            // 1 ns resolution floor, 3 significant digits: < 0.1 % relative error.
            hist: Histogram::new_with_bounds(1, MAX_NS, 3).expect("static histogram bounds are valid"),
            series: Vec::with_capacity(capacity),
        }
    }

    /// Records one latency. Allocation-free while the series has spare capacity.
    #[inline]
    pub fn record_ns(&mut self, ns: u64) {
        self.hist.saturating_record(ns.clamp(1, MAX_NS));
        if self.series.len() < self.series.capacity() {
            self.series.push(ns);
        }
    }

    pub fn len(&self) -> u64 {
        self.hist.len()
    }

    pub fn is_empty(&self) -> bool {
        self.hist.is_empty()
    }

    pub fn series_ns(&self) -> &[u64] {
        &self.series
    }

    pub fn stats(&self) -> LatencyStats {
        if self.hist.is_empty() {
            return LatencyStats::default();
        }
        let us = |ns: u64| ns as f64 / 1e3;
        let q = |p: f64| us(self.hist.value_at_quantile(p));
        LatencyStats {
            n: self.hist.len(),
            min: us(self.hist.min()),
            mean: self.hist.mean() / 1e3,
            p50: q(0.50),
            p90: q(0.90),
            p99: q(0.99),
            p999: q(0.999),
            max: us(self.hist.max()),
            p999_supported: percentile_supported(0.999, self.hist.len()),
            p99_supported: percentile_supported(0.99, self.hist.len()),
        }
    }

    /// HdrHistogram's percentile distribution text (the `.hgrm` format of its
    /// `outputPercentileDistribution`, values in us): one line per percentile step,
    /// `Value Percentile TotalCount 1/(1-Percentile)`, then the mean, max and count footer.
    pub fn hgrm_text(&self) -> String {
        let h = &self.hist;
        let mut out = String::new();
        let _ = writeln!(out, "{:>12} {:>14} {:>10} {:>14}\n", "Value", "Percentile", "TotalCount", "1/(1-Percentile)");
        let mut total = 0u64;
        if !h.is_empty() {
            for v in h.iter_quantiles(HGRM_TICKS_PER_HALF) {
                total += v.count_since_last_iteration();
                let (value, q) = (v.value_iterated_to() as f64 / 1e3, v.quantile_iterated_to());
                if q < 1.0 {
                    let _ = writeln!(out, "{value:12.3} {q:2.12} {total:10} {:14.2}", 1.0 / (1.0 - q));
                } else {
                    let _ = writeln!(out, "{value:12.3} {q:2.12} {total:10}");
                }
            }
        }
        let (mean, sd) = if h.is_empty() { (0.0, 0.0) } else { (h.mean() / 1e3, h.stdev() / 1e3) };
        let _ = writeln!(out, "#[Mean    = {mean:12.3}, StdDeviation   = {sd:12.3}]");
        let _ = writeln!(out, "#[Max     = {:12.3}, Total count    = {:12}]", h.max() as f64 / 1e3, h.len());
        // sub-buckets: the smallest power of two holding 2 * 10^digits (2048 for 3 digits)
        let sub_buckets = (2 * 10u32.pow(u32::from(h.sigfig()))).next_power_of_two();
        let _ = writeln!(out, "#[Buckets = {:12}, SubBuckets     = {sub_buckets:12}]", h.buckets());
        out
    }

    /// The non-empty buckets of the histogram at 1 us, `<us> <count>` lines after a `#` header
    /// with the summary figures. Not cyclictest's format: only non-empty bins are listed, and
    /// a bin holds one hdrhistogram bucket (3 significant digits: about 32 us wide at 65 ms,
    /// under 1 us below 2 ms), labelled with the bucket's highest value.
    pub fn histogram_text(&self, name: &str) -> String {
        let s = self.stats();
        let mut out = String::new();
        let _ = writeln!(out, "# {name}: latency histogram, non-empty hdrhistogram buckets (3 significant digits) at 1 us (value in us, count)");
        let _ = writeln!(
            out,
            "# n {} min {:.1} mean {:.1} p50 {:.1} p90 {:.1} p99 {:.1} p99.9 {:.1} max {:.1} (us)",
            s.n, s.min, s.mean, s.p50, s.p90, s.p99, s.p999, s.max
        );
        let mut bins: std::collections::BTreeMap<u64, u64> = std::collections::BTreeMap::new();
        for v in self.hist.iter_recorded() {
            *bins.entry(v.value_iterated_to() / 1000).or_default() += v.count_at_value();
        }
        for (us, count) in bins {
            let _ = writeln!(out, "{us:06} {count}");
        }
        out
    }

    /// Bins of width `bin_us` for plotting: (bin start us, count).
    pub fn bins(&self, bin_us: u64) -> Vec<(u64, u64)> {
        let mut bins: std::collections::BTreeMap<u64, u64> = std::collections::BTreeMap::new();
        for v in self.hist.iter_recorded() {
            let b = v.value_iterated_to() / 1000 / bin_us.max(1) * bin_us.max(1);
            *bins.entry(b).or_default() += v.count_at_value();
        }
        bins.into_iter().collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stats_of_a_known_sample() {
        let mut r = LatencyRecorder::new(1000);
        for i in 1..=1000u64 {
            r.record_ns(i * 1000); // 1..1000 us
        }
        let s = r.stats();
        assert_eq!(s.n, 1000);
        assert!((s.min - 1.0).abs() < 0.01);
        assert!((s.max - 1000.0).abs() < 1.0);
        assert!((s.p50 - 500.0).abs() < 1.0, "{}", s.p50);
        assert!((s.p99 - 990.0).abs() < 1.5, "{}", s.p99);
        assert!((s.mean - 500.5).abs() < 0.5);
        assert_eq!(r.series_ns().len(), 1000);
        let text = r.histogram_text("x");
        assert!(text.lines().filter(|l| !l.starts_with('#')).count() >= 990);
    }

    #[test]
    fn series_capacity_is_respected_and_histogram_keeps_counting() {
        let mut r = LatencyRecorder::new(2);
        for _ in 0..5 {
            r.record_ns(10);
        }
        assert_eq!(r.series_ns().len(), 2);
        assert_eq!(r.len(), 5);
        assert_eq!(LatencyRecorder::new(0).stats(), LatencyStats::default());
    }

    #[test]
    fn a_percentile_is_supported_only_with_a_sample_above_it() {
        assert!(percentile_supported(0.99, 100));
        assert!(!percentile_supported(0.995, 100));
        assert!(!percentile_supported(0.999, 200));
        assert!(percentile_supported(0.999, 1000));
        assert!(!percentile_supported(0.5, 1));
        assert!(!percentile_supported(0.5, 0));
        let mut r = LatencyRecorder::new(0);
        (1..=50u64).for_each(|i| r.record_ns(i * 1000));
        assert!(!r.stats().p99_supported, "50 samples: p99 is the max");
        (51..=200u64).for_each(|i| r.record_ns(i * 1000));
        let s = r.stats();
        assert!(!s.p999_supported && s.p99_supported);
        assert!((s.p999 - s.max).abs() < 0.5, "at n = 200, p99.9 is the max: {s:?}");
        (1..=800u64).for_each(|i| r.record_ns(i * 1000));
        assert!(r.stats().p999_supported);
    }

    #[test]
    fn hgrm_lines_climb_to_the_max_and_the_footer_counts_every_sample() {
        let mut r = LatencyRecorder::new(0);
        (1..=1000u64).for_each(|i| r.record_ns(i * 1000));
        let text = r.hgrm_text();
        let rows: Vec<Vec<f64>> = text
            .lines()
            .filter(|l| !l.starts_with('#'))
            .filter_map(|l| l.split_whitespace().map(str::parse).collect::<Result<Vec<f64>, _>>().ok())
            .filter(|f| f.len() >= 3)
            .collect();
        let table = parse_hgrm(&text);
        assert_eq!(table.total_count, 1000);
        assert_eq!(table.rows.len(), rows.len());
        assert_eq!(table.rows.last().map(|r| r.2), Some(1000));
        assert!(rows.len() > 20, "{text}");
        assert!(rows.windows(2).all(|w| w[0][0] <= w[1][0] && w[0][1] <= w[1][1] && w[0][2] <= w[1][2]), "{text}");
        let last = rows.last().unwrap();
        assert_eq!((last[1], last[2]), (1.0, 1000.0), "{text}");
        assert!((last[0] - 1000.0).abs() < 1.0);
        // the 4th column is 1/(1-Percentile) on every line but the last
        for f in &rows[..rows.len() - 1] {
            assert!((f[3] - 1.0 / (1.0 - f[1])).abs() < 0.01 * f[3].max(1.0), "{f:?}");
        }
        assert!(text.contains("Total count    =         1000]"), "{text}");
        assert!(text.contains("SubBuckets     =         2048]"), "{text}");
        assert!(text.starts_with("       Value     Percentile TotalCount 1/(1-Percentile)\n\n"), "{text}");
        assert!(LatencyRecorder::new(0).hgrm_text().contains("Total count    =            0]"));
    }
}
