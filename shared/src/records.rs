//! The formats of the record files the processes write, which the launcher, the tests and a
//! rig's tools read: the CSV headers, the settle threshold, and the percentiles every summary
//! computes the same way.
//!
//! **Numbers in every CSV** (`trajectory.csv`, `plant.csv`, `campaign.csv`): a value is
//! written by [`Float`], the shortest decimal that reads back to the same bits, without an
//! exponent from 1e-5 to 1e16 and with one outside (so a number is at most 24 characters:
//! 1e-300 is not 300 zeros); a time is a decimal on its grid: `t` in s with 6 decimals,
//! latencies (`*_us`) in us with 3 (1 ns), stamps (`*_ns`) in integer ns.

use serde::Serialize;

/// How often a process rewrites its `summary.json` while it runs (periods, or answered
/// samples for the controller), so that one killed later still leaves a recent summary.
pub const CHECKPOINT_PERIODS: u64 = 50;

/// Columns of `trajectory.csv` (`controller offline` and `controller run`, one row per solved
/// step). More columns may follow these in a later version; these stay. The last eight are the
/// run-time assurance's (docs/assurance.md), empty where a step has no value.
pub const TRAJECTORY_CSV_HEADER: &str =
    "t,x,y,phi,v,omega,x_d,y_d,phi_d,v_d,omega_d,e1,e2,e3,e4,e5,u_e1,u_e2,u1,u2,gamma,status,solve_us,gain,clamped,iterations,gain_age,\
decrease_margin,relative_margin,ellipsoid,beta_hat,beta_sigma,alpha_hat,alpha_sigma,outside_design,state_recv_mono_ns";

/// The values of `trajectory.csv`'s `status` column and the keys of `status_counts` in every
/// summary, in the order of the solver's `SolveStatus`; the last is a step the law did not run
/// (the controller latched in its safe state).
pub const SOLVE_STATUSES: [&str; 6] = ["solved", "infeasible", "budget_exceeded", "solver_failure", "verification_failed", NOT_SOLVED];
/// [`SOLVE_STATUSES`]' step without a solve: left out of the solve-time statistics.
pub const NOT_SOLVED: &str = "not_solved";

/// Columns of `plant.csv` (one row per period the plant integrated, plus the final sample);
/// their meaning is documented at `plant::log`.
pub const PLANT_CSV_HEADER: &str =
    "seq,t,x,y,phi,v,omega,u1,u2,held,torque,round_trip_us,wakeup_jitter_us,flags,verdict,safe_state,fault,controller_run,flag_names,verdict_name,state_mono_ns";

/// Version of the layout of the JSON records (`summary.json` of every process and of
/// `rehearse`, `timing.json`, `bench.json`, `bridge_summary.json`): raised when a key changes
/// meaning or goes; new keys do not raise it.
pub const SCHEMA_VERSION: u32 = 2;

/// A record with `schema_version` as its first key (the record's own keys follow).
#[derive(Serialize)]
pub struct Versioned<'a, T: Serialize> {
    pub schema_version: u32,
    #[serde(flatten)]
    pub record: &'a T,
}

impl<'a, T: Serialize> Versioned<'a, T> {
    pub fn new(record: &'a T) -> Versioned<'a, T> {
        Versioned { schema_version: SCHEMA_VERSION, record }
    }
}

/// A record's file text: `schema_version` first, pretty-printed, ending in a newline.
pub fn json_text<T: Serialize>(record: &T) -> serde_json::Result<String> {
    serde_json::to_string_pretty(&Versioned::new(record)).map(|t| t + "\n")
}

/// A CSV value (see the module's text): Rust's shortest round-trip decimal, in exponent form
/// (`1.5e-7`) when its magnitude is below 1e-5 or from 1e16, plain (`0.046134`, `4`, `-0`)
/// otherwise; `NaN`, `inf`, `-inf` as Rust writes them. At most 24 characters, formatted
/// without allocating.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Float(pub f64);

impl std::fmt::Display for Float {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let a = self.0.abs();
        if a != 0.0 && a.is_finite() && !(1e-5..1e16).contains(&a) {
            write!(f, "{:e}", self.0)
        } else {
            write!(f, "{}", self.0)
        }
    }
}

/// A run id as every record writes it (CSV cells, JSON strings, messages): `0x` and 16 hex
/// digits. Formatting it does not allocate.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RunIdHex(pub u64);

impl std::fmt::Display for RunIdHex {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{:#018x}", self.0)
    }
}

impl Serialize for RunIdHex {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_str(self)
    }
}

/// Position error at which the robot counts as settled (m).
pub const SETTLE_THRESHOLD_M: f64 = 0.05;

/// Nearest-rank p50, p99 and maximum of a sample.
#[derive(Debug, Clone, Copy, Serialize, PartialEq)]
pub struct Percentiles {
    pub p50: f64,
    pub p99: f64,
    pub max: f64,
}

impl Percentiles {
    /// Nearest-rank percentiles of a sample (all zeros when empty).
    pub fn of(values: &[f64]) -> Percentiles {
        if values.is_empty() {
            return Percentiles { p50: 0.0, p99: 0.0, max: 0.0 };
        }
        let mut v = values.to_vec();
        v.sort_by(f64::total_cmp);
        let rank = |p: f64| v[(((p * v.len() as f64).ceil() as usize).max(1) - 1).min(v.len() - 1)];
        Percentiles { p50: rank(0.50), p99: rank(0.99), max: *v.last().unwrap() }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_versioned_record_leads_with_its_schema_version() {
        #[derive(Serialize)]
        struct R {
            outcome: &'static str,
            n: u32,
        }
        let text = serde_json::to_string(&Versioned::new(&R { outcome: "completed", n: 3 })).unwrap();
        assert_eq!(text, r#"{"schema_version":2,"outcome":"completed","n":3}"#);
        assert_eq!(json_text(&R { outcome: "x", n: 1 }).unwrap(), "{\n  \"schema_version\": 2,\n  \"outcome\": \"x\",\n  \"n\": 1\n}\n");
    }

    #[test]
    fn csv_floats_read_back_to_the_same_bits_and_stay_short() {
        for v in [0.0, -0.0, 4.0, 0.046134022694672, -1.0471975511965979, 1e-5, 9.999999999999999e-6, 1e-300, -5e-324, f64::MIN_POSITIVE, 1e16, 9999999999999998.0, f64::MAX, -f64::MAX, 13.700000000000001] {
            let text = Float(v).to_string();
            assert_eq!(text.parse::<f64>().unwrap().to_bits(), v.to_bits(), "{v:e} -> {text}");
            assert!(text.len() <= 24, "{v:e} -> {text} ({} characters)", text.len());
        }
        assert_eq!((Float(4.0).to_string(), Float(1.5e-7).to_string(), Float(2e16).to_string()), ("4".into(), "1.5e-7".into(), "2e16".into()));
        assert_eq!((Float(f64::NAN).to_string(), Float(f64::NEG_INFINITY).to_string()), ("NaN".into(), "-inf".into()));
    }

    #[test]
    fn run_ids_are_0x_and_sixteen_hex_digits() {
        assert_eq!(RunIdHex(0xab).to_string(), "0x00000000000000ab");
        assert_eq!(serde_json::to_string(&RunIdHex(u64::MAX)).unwrap(), "\"0xffffffffffffffff\"");
    }
}
