//! Fault injection for process-level tests and rehearsals of failure.
//!
//! Both binaries take the same options; the rehearsal launcher maps its named scenarios onto
//! them (and does the crashes itself, with a real SIGKILL). A fault fires at step
//! `--fault-step K` and, with `--fault-every N > 0`, again every N steps after it.

use std::time::Duration;

/// What to do to this step's outgoing sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum FaultKind {
    /// Do not send the sample.
    Drop,
    /// Send it `--fault-ms` late.
    Delay,
    /// Replace a value of the sample with NaN.
    Nan,
    /// Stop responding for `--fault-ms` (the process sleeps in its loop).
    Stall,
    /// Exit abruptly (abort, no clean-up) at the step.
    Exit,
}

#[derive(Debug, Clone, Default, PartialEq, clap::Args)]
pub struct FaultArgs {
    /// Inject this fault into the samples this process sends.
    #[arg(long, value_enum)]
    pub fault: Option<FaultKind>,
    /// First step at which the fault fires.
    #[arg(long, default_value_t = 0)]
    pub fault_step: u64,
    /// Fire again every N steps after the first (0: once).
    #[arg(long, default_value_t = 0)]
    pub fault_every: u64,
    /// Length of a delay or stall, in ms.
    #[arg(long, default_value_t = 0.0)]
    pub fault_ms: f64,
}

impl FaultArgs {
    pub fn validate(&self) -> Result<(), crate::cli::BadOption> {
        let bad = |message: String| Err(crate::cli::BadOption { option: "--fault-ms", message });
        if !(self.fault_ms.is_finite() && (0.0..=600_000.0).contains(&self.fault_ms)) {
            return bad(format!("{} must be in [0, 600000]", self.fault_ms));
        }
        if matches!(self.fault, Some(FaultKind::Delay | FaultKind::Stall)) && self.fault_ms <= 0.0 {
            return bad("must be > 0 for a delay or stall".into());
        }
        Ok(())
    }

    /// The first step at or after `step` at which the fault is scheduled, if any. A loop
    /// that can skip steps (a realtime plant that overran) fires a fault at the first step it
    /// serves at or after this one, so a scheduled fault is never lost to an overrun.
    pub fn next_at_or_after(&self, step: u64) -> Option<u64> {
        self.fault?;
        if step <= self.fault_step {
            return Some(self.fault_step);
        }
        if self.fault_every == 0 {
            return None;
        }
        let n = (step - self.fault_step).div_ceil(self.fault_every);
        Some(self.fault_step + n * self.fault_every)
    }

    pub fn duration(&self) -> Duration {
        Duration::from_secs_f64(self.fault_ms / 1e3)
    }
}

/// A fault schedule as a loop that may skip steps serves it: each scheduled fault fires at
/// the first served step at or after its own (a plant that overran, or a controller whose
/// plant skipped periods, must not lose it).
#[derive(Debug, Clone)]
pub struct FaultSchedule {
    args: FaultArgs,
    next: Option<u64>,
}

impl FaultSchedule {
    /// The schedule of `args` for a loop whose first step is `first_step`.
    pub fn new(args: FaultArgs, first_step: u64) -> FaultSchedule {
        let next = args.next_at_or_after(first_step);
        FaultSchedule { args, next }
    }

    /// The fault to apply at `step` (steps served in increasing order, possibly with gaps).
    pub fn fire(&mut self, step: u64) -> Option<FaultKind> {
        match self.next {
            Some(due) if step >= due => {
                self.next = self.args.next_at_or_after(step + 1);
                self.args.fault
            }
            _ => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fires_once_or_periodically() {
        // every step served: the schedule fires exactly at the scheduled steps
        let fired = |args: &FaultArgs| -> Vec<u64> {
            let mut schedule = FaultSchedule::new(args.clone(), 0);
            (0..20).filter(|k| schedule.fire(*k).is_some()).collect()
        };
        let once = FaultArgs { fault: Some(FaultKind::Nan), fault_step: 5, ..Default::default() };
        assert_eq!(fired(&once), vec![5]);
        let every = FaultArgs { fault: Some(FaultKind::Drop), fault_step: 3, fault_every: 4, ..Default::default() };
        assert_eq!(fired(&every), vec![3, 7, 11, 15, 19]);
        assert_eq!(fired(&FaultArgs::default()), Vec::<u64>::new());
        let scheduled = |j: u64| j == 3 || (j > 3 && (j - 3).is_multiple_of(4));
        for k in 0..30 {
            let next = (k..40).find(|j| scheduled(*j));
            assert_eq!(every.next_at_or_after(k), next, "{k}");
        }
        assert_eq!(once.next_at_or_after(6), None);
        assert_eq!(FaultArgs::default().next_at_or_after(0), None);
    }

    #[test]
    fn a_schedule_fires_a_fault_whose_step_was_skipped_at_the_next_served_step() {
        let every = FaultArgs { fault: Some(FaultKind::Drop), fault_step: 3, fault_every: 4, ..Default::default() };
        // steps 3 and 11 are skipped (never served): their faults fire at 4 and 12, 7 on time
        let served = [0, 1, 2, 4, 5, 6, 7, 8, 9, 10, 12, 13, 14, 15];
        let mut schedule = FaultSchedule::new(every, 0);
        let fired: Vec<u64> = served.iter().copied().filter(|k| schedule.fire(*k).is_some()).collect();
        assert_eq!(fired, vec![4, 7, 12, 15]);
        // a schedule started late fires the first fault due at or after its start, once
        let once = FaultArgs { fault: Some(FaultKind::Nan), fault_step: 5, ..Default::default() };
        let mut late = FaultSchedule::new(once, 2);
        assert_eq!((2..20).filter(|k| late.fire(*k).is_some()).collect::<Vec<_>>(), vec![5]);
        assert_eq!(FaultSchedule::new(FaultArgs::default(), 0).fire(0), None);
    }

    #[test]
    fn validation() {
        assert!(FaultArgs { fault: Some(FaultKind::Stall), ..Default::default() }.validate().is_err());
        assert!(FaultArgs { fault_ms: -1.0, ..Default::default() }.validate().is_err());
        assert!(FaultArgs { fault: Some(FaultKind::Delay), fault_ms: 50.0, ..Default::default() }.validate().is_ok());
    }
}
