//! What a plant run counts: its periods and answers ([`Counters`]), the controller runs that
//! answered it, its fault events and how it reacted ([`PlantFaults`]). Plain data, filled by
//! the loop (`run.rs`), written by the log and the summary.

use serde::{Serialize, Serializer};
use shared::checks::RejectionCounts;

/// Counters of one run.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct Counters {
    /// State samples published (including the final one; not the injected drops).
    pub published: u64,
    /// Periods whose valid answer arrived in time and was applied.
    pub answered: u64,
    /// Periods whose answer did not arrive by the deadline (no live controller and interrupted
    /// waits too).
    pub late_torques: u64,
    /// Published periods without a valid torque (late or rejected): the hold policy supplied
    /// the input, or the safe state (`faults.safe_state_steps` of them).
    pub hold_steps: u64,
    /// Answers rejected before the integrator (nan + out_of_range + contract).
    pub rejected_torques: u64,
    /// Answers not computed from the state they answer (verdict `BAD_STATE`: the controller
    /// rejected the state): counted as periods without a valid torque, never applied.
    pub open_loop_answers: u64,
    /// Torque rejections by cause; `stale` counts the stale answers below, `sequence` answers
    /// to a sample not yet published.
    pub rejected_by_cause: RejectionCounts,
    /// Answers discarded because they answered an older sample or another plant run.
    pub stale_torques: u64,
    /// Realtime: wake-ups after the next period had begun.
    pub overruns: u64,
    /// Realtime: whole periods skipped by those overruns (integrated under hold, not published).
    pub skipped_periods: u64,
    /// Periods integrated (published and skipped).
    pub periods_integrated: u64,
    /// The controller answered the final sample.
    pub final_answered: bool,
}

fn hex<S: Serializer>(v: &u64, s: S) -> Result<S::Ok, S::Error> {
    shared::records::RunIdHex(*v).serialize(s)
}

/// Answers received from one controller run.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ControllerRun {
    #[serde(serialize_with = "hex")]
    pub controller_run_id: u64,
    /// Sample the first valid answer of this run answered.
    pub first_seq: u64,
    /// Valid answers applied.
    pub answered: u64,
}

/// One fault-related event, with the monotonic clock (shared by all processes of the host).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct FaultEvent {
    /// `safe_state_entry`, `safe_state_exit`, `controller_gone`, `new_controller`.
    pub kind: &'static str,
    /// Entry: `missing_periods`, `lockstep_timeout` or `controller_gone`; otherwise empty.
    pub cause: &'static str,
    /// Sample being served.
    pub seq: u64,
    /// `CLOCK_MONOTONIC`, ns.
    pub mono_ns: u64,
    /// Time since the last valid torque was received, ms.
    pub since_last_valid_ms: f64,
}

/// What the plant saw go wrong, and how it reacted (`faults` in `summary.json`).
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct PlantFaults {
    /// Entries into the safe state (any cause).
    pub watchdog_trips: u64,
    /// Published periods integrated under the safe-state input (a subset of `hold_steps`).
    pub safe_state_steps: u64,
    /// Exits from the safe state (fresh valid torque).
    pub safe_state_exits: u64,
    /// The run ended in the safe state.
    pub in_safe_state_at_end: bool,
    /// Longest time from the last valid torque to entering the safe state, ms.
    pub max_detect_ms: f64,
    /// Times the controller was found gone (`PeerGone`), once per absence.
    pub controller_lost: u64,
    /// Longest time from the last valid torque to finding the controller gone, ms.
    pub max_peer_gone_ms: f64,
    /// Valid answers from a new `controller_run_id` after the first one (restarts).
    pub reconnects: u64,
    /// Torque rejections by cause (same object as `rejected_by_cause`).
    pub rejected_samples: RejectionCounts,
    /// Torques received with `||u|| > u_max` (rejected; must be 0 from a conforming controller).
    pub torques_above_umax: u64,
    /// Answers whose verdict says the controller rejected the state (`BAD_STATE`); the same
    /// count as `open_loop_answers`: none of them was applied.
    pub bad_state_answers: u64,
    /// Faults this plant injected into its state samples.
    pub injected: u64,
    /// Older pending answers the endpoint skipped for a newer one (newest wins).
    pub superseded_torques: u64,
    pub controller_runs: Vec<ControllerRun>,
    pub events: Vec<FaultEvent>,
    /// Events not kept (beyond [`MAX_EVENTS`]).
    pub events_dropped: u64,
}
