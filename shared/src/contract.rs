//! The sample contract between the plant (or a real rig's driver) and the controller.
//!
//! This module is the *interface* a real rig implements: two fixed-size `#[repr(C)]` payloads
//! exchanged through iceoryx2 publish-subscribe services, plus two event services used as
//! "data ready" doorbells. Everything here is plain data: no pointers, no heap, the same bytes
//! on both sides of the shared memory.
//!
//! # Protocol in one paragraph
//!
//! At every sample `k` the plant publishes a [`StateSample`] (`seq = k`) on
//! [`ServiceNames::state`] and rings [`ServiceNames::state_ready`]. The controller answers with
//! one [`TorqueSample`] whose `answers_seq = k` and whose `plant_run_id` echoes the state's, on
//! [`ServiceNames::torque`], and rings [`ServiceNames::torque_ready`]. A receiver rejects a sample
//! whose `contract_version` differs from [`CONTRACT_VERSION`]. A new `plant_run_id` means a new
//! plant run (restart): the controller resynchronises on the new sequence numbers.
//!
//! # Layout rules
//!
//! * Both payloads are `#[repr(C)]`, 8-byte aligned, and have no implicit padding (every gap is
//!   an explicit, zero-filled `_reserved` field). Their sizes are fixed by compile-time asserts
//!   below; changing a field is a contract change and must bump [`CONTRACT_VERSION`] and the
//!   `/vN` suffix of the iceoryx2 type names.
//! * The iceoryx2 type names ([`STATE_TYPE_NAME`], [`TORQUE_TYPE_NAME`]) are set explicitly with
//!   `#[type_name(..)]`, so two separately compiled binaries (or a C/C++ driver) agree on the
//!   service's payload type independently of Rust module paths.
//! * Timestamps are `CLOCK_MONOTONIC` nanoseconds ([`mono_now_ns`]); the clock is shared by all
//!   processes on one host, so differences between the two processes' stamps are meaningful.

use core::fmt;

// the derive (macro namespace) names the trait (type namespace) unqualified: both in scope
use iceoryx2_bb_derive_macros::ZeroCopySend;
use iceoryx2_bb_elementary_traits::zero_copy_send::ZeroCopySend;

/// Version of this contract. Written by every sender into `contract_version`, checked by every
/// receiver. Bump it (and the `/vN` suffix of the type names) on any layout or meaning change,
/// with one exception: a flag bit that is only ever set on an exceptional path may be added
/// within a version when a receiver that does not know it, and so rejects the sample as a
/// contract violation, reacts safely (an older plant counts a torque with
/// [`torque_flags::SAFE_COMMAND`] as a period without a valid torque; an older controller
/// answers a `FINAL | ABORTED` state as a rejected one and then loses its plant).
pub const CONTRACT_VERSION: u32 = 1;

/// iceoryx2 type name of [`StateSample`]; both sides must use the same one to open the service.
pub const STATE_TYPE_NAME: &str = "labmate::StateSample/v1";

/// iceoryx2 type name of [`TorqueSample`]; both sides must use the same one to open the service.
pub const TORQUE_TYPE_NAME: &str = "labmate::TorqueSample/v1";

/// Prefix used when none is given (`--prefix`).
pub const DEFAULT_PREFIX: &str = "labmate";

/// Longest accepted prefix, in bytes.
pub const MAX_PREFIX_LEN: usize = 64;

/// The iceoryx2 settings of the four services (see `docs/contract.md`). Every participant, in
/// any language, opens the services with exactly these values; the Rust endpoints
/// (`runtime::ipc`) refuse a service whose settings differ from them.
pub mod qos {
    /// `history_size` of the state service: a controller that connects late still gets the
    /// newest state.
    pub const STATE_HISTORY: usize = 1;
    /// `history_size` of the torque service: a restarted plant must not receive its
    /// predecessor's answers.
    pub const TORQUE_HISTORY: usize = 0;
    /// `subscriber_max_buffer_size` of both publish-subscribe services, and the buffer size of
    /// every subscriber.
    pub const SUBSCRIBER_BUFFER: usize = 4;
    /// `subscriber_max_borrowed_samples` of both publish-subscribe services.
    pub const SUBSCRIBER_MAX_BORROWED: usize = 2;
    /// `max_publishers` of both publish-subscribe services (the role lock: one plant, one
    /// controller).
    pub const MAX_PUBLISHERS: usize = 1;
    /// `max_subscribers` of both publish-subscribe services (the peer plus observers).
    pub const MAX_SUBSCRIBERS: usize = 4;
    /// `enable_safe_overflow` of both publish-subscribe services: a full subscriber buffer
    /// loses its oldest sample, the publisher never blocks.
    pub const SAFE_OVERFLOW: bool = true;
    /// `max_notifiers` and `max_listeners` of both event services.
    pub const MAX_EVENT_PORTS: usize = 4;
    /// Event id of "a new sample was published" (the notifier's default event id).
    pub const EV_DATA: usize = 1;
    /// `notifier_created_event` of both event services: a peer joined.
    pub const EV_PEER_JOINED: usize = 2;
    /// `notifier_dropped_event` of both event services: a peer left cleanly.
    pub const EV_PEER_LEFT: usize = 3;
    /// `notifier_dead_event` of both event services: a dead peer's notifier was cleaned up.
    pub const EV_PEER_DEAD: usize = 4;
    /// `max_nodes` of both publish-subscribe services (iceoryx2 0.10's default, pinned: a
    /// service made with fewer turns away the second process).
    pub const PUBSUB_MAX_NODES: usize = 20;
    /// `max_nodes` of both event services (iceoryx2 0.10's default, pinned). The event
    /// services have no deadline: a notifier of a service with one fails once it has passed.
    pub const EVENT_MAX_NODES: usize = 36;
}

/// Service names are `<prefix>` followed by one of these.
pub mod service_suffix {
    /// Publish-subscribe service of [`StateSample`](super::StateSample).
    pub const STATE: &str = "/labmate/state";
    /// Publish-subscribe service of [`TorqueSample`](super::TorqueSample).
    pub const TORQUE: &str = "/labmate/torque";
    /// Event service rung by the plant after each state sample.
    pub const STATE_READY: &str = "/labmate/state_ready";
    /// Event service rung by the controller after each torque sample.
    pub const TORQUE_READY: &str = "/labmate/torque_ready";
}

/// Bit flags of [`StateSample::flags`].
pub mod state_flags {
    /// The plant applied its hold policy (held the last torque, or zero) during the period
    /// that ended with this sample, because no valid torque for the previous sample arrived by
    /// the plant's deadline.
    pub const HOLD_APPLIED: u32 = 1 << 0;
    /// The plant is in its safe state (watchdog tripped: no valid torque for the configured
    /// number of periods); it applies the safe-state torque, not the controller's.
    pub const SAFE_STATE: u32 = 1 << 1;
    /// Last sample of the run: the plant will publish nothing after it. The controller should
    /// still answer it (its torque is logged but not applied).
    pub const FINAL: u32 = 1 << 2;
    /// The plant overran: one or more whole periods were skipped (not bursted) before this
    /// sample, so `seq` advanced by more than one since the previous sample.
    pub const OVERRUN: u32 = 1 << 3;
    /// The plant runs in lockstep mode: it waits for the answer to this sample before
    /// integrating, so the controller has no wall-clock deadline.
    pub const LOCKSTEP: u32 = 1 << 4;
    /// Set with [`FINAL`]: the run ended before its configured last sample (stopped by a
    /// signal, or by an error), so a controller must not report the run as completed.
    pub const ABORTED: u32 = 1 << 5;
    /// All flags defined by this contract version; other bits must be zero.
    pub const KNOWN: u32 = HOLD_APPLIED | SAFE_STATE | FINAL | OVERRUN | LOCKSTEP | ABORTED;
    /// Each flag's name, as records spell it (lower case, like the verdict causes).
    pub const NAMES: [(u32, &str); 6] =
        [(HOLD_APPLIED, "hold_applied"), (SAFE_STATE, "safe_state"), (FINAL, "final"), (OVERRUN, "overrun"), (LOCKSTEP, "lockstep"), (ABORTED, "aborted")];

    /// The names of the flags set in `flags`, in bit order (unknown bits are not named).
    pub fn names(flags: u32) -> impl Iterator<Item = &'static str> {
        NAMES.into_iter().filter(move |(bit, _)| flags & bit != 0).map(|(_, name)| name)
    }
}

/// Bit flags of [`TorqueSample::flags`].
pub mod torque_flags {
    /// Last torque of this controller run: the controller shuts down after publishing it.
    pub const FINAL: u32 = 1 << 0;
    /// `u` was clipped to the input bound (`|u_i| <= u_max`) before publishing.
    pub const SATURATED: u32 = 1 << 1;
    /// First torque after the controller resynchronised on a new `plant_run_id`
    /// (plant restart, or the controller restarted mid-run).
    pub const RESYNC: u32 = 1 << 2;
    /// `u` is the safe-state command ([`crate::safe_state::SafeInput`]), not a feedback law:
    /// the controller rejected `safety.watchdog_periods` states in a row (sent with the cause
    /// [`verdict::BAD_STATE`](crate::contract::verdict::BAD_STATE) and without `FALLBACK`), or
    /// it is latched in its safe state after `outside_design` (`--on-outside-design
    /// safe-state`; cause [`verdict::NO_GAIN`](crate::contract::verdict::NO_GAIN): a command
    /// to apply).
    pub const SAFE_COMMAND: u32 = 1 << 3;
    /// All flags defined by this contract version; other bits must be zero.
    pub const KNOWN: u32 = FINAL | SATURATED | RESYNC | SAFE_COMMAND;
}

/// Values of [`TorqueSample::verdict`]: a cause in the low byte, plus the
/// [`FALLBACK`](crate::contract::verdict::FALLBACK) bit.
///
/// The cause says how the step went; `FALLBACK` says which gain produced `u`.
pub mod verdict {
    /// The solve finished within its budget and its gain was accepted and used.
    pub const ON_TIME: u32 = 0;
    /// The solve hit its time budget (solver time limit, or wall-clock step budget).
    pub const BUDGET_EXCEEDED: u32 = 1;
    /// The solver reported a numerical failure (or any status other than solved/infeasible).
    pub const SOLVER_FAILURE: u32 = 2;
    /// The LMI problem was reported (primal or dual) infeasible.
    pub const INFEASIBLE: u32 = 3;
    /// No gain is used: none is available at all (first step failed and no gain was ever
    /// accepted), `u` the controller's documented no-gain output; or, with
    /// [`SAFE_COMMAND`](crate::contract::torque_flags::SAFE_COMMAND), `u` is the safe-state
    /// command. Not a feedback law; applied.
    pub const NO_GAIN: u32 = 4;
    /// A solution came back but failed the controller's verification (e.g. the LMIs do not hold
    /// within tolerance, non-finite gain); it was discarded.
    pub const VERIFICATION_FAILED: u32 = 5;
    /// The state sample was rejected before the solver (non-finite, out of physical bounds,
    /// bad sequence, stale), so `u` was not computed from it: an *open-loop* answer. With
    /// `FALLBACK` it is the previous command; once `safety.watchdog_periods` states in a row
    /// were rejected it is the safe-state command (flag `SAFE_COMMAND`, no `FALLBACK`). A
    /// plant counts an open-loop answer as a period without a valid torque.
    pub const BAD_STATE: u32 = 6;
    /// Bit set when `u` was computed with the last accepted gain (not this step's solve).
    /// Combined with a cause, e.g. `BUDGET_EXCEEDED | FALLBACK`.
    pub const FALLBACK: u32 = 1 << 8;
    /// Mask of the cause part.
    pub const CAUSE_MASK: u32 = 0xff;
    /// Largest cause value defined by this contract version.
    pub const MAX_CAUSE: u32 = BAD_STATE;

    /// The cause part of a verdict word.
    pub const fn cause(v: u32) -> u32 {
        v & CAUSE_MASK
    }

    /// True when `u` came from the last accepted gain.
    pub const fn is_fallback(v: u32) -> bool {
        v & FALLBACK != 0
    }

    /// True when `u` was computed from the state it answers (closed loop): every cause but
    /// [`BAD_STATE`].
    pub const fn is_closed_loop(v: u32) -> bool {
        cause(v) != BAD_STATE
    }

    /// True when the word only uses values defined by this contract version.
    pub const fn is_known(v: u32) -> bool {
        cause(v) <= MAX_CAUSE && (v & !(CAUSE_MASK | FALLBACK)) == 0
    }

    /// Short stable name of a cause (for reports and JSON keys).
    pub const fn cause_name(v: u32) -> &'static str {
        match cause(v) {
            ON_TIME => "on_time",
            BUDGET_EXCEEDED => "budget_exceeded",
            SOLVER_FAILURE => "solver_failure",
            INFEASIBLE => "infeasible",
            NO_GAIN => "no_gain",
            VERIFICATION_FAILED => "verification_failed",
            BAD_STATE => "bad_state",
            _ => "unknown",
        }
    }
}

/// One plant measurement, published once per sample period by the plant (or rig driver).
///
/// Size 80 bytes, alignment 8, no implicit padding.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("labmate::StateSample/v1")]
pub struct StateSample {
    /// Plant sample index `k` (dimensionless). Starts at 0 for every plant run and increases
    /// by one per period; by more than one only when periods were skipped
    /// ([`state_flags::OVERRUN`]).
    pub seq: u64,
    /// Identifier of this plant run (dimensionless, never 0). Chosen once at plant start
    /// ([`new_run_id`]); a different value means a new plant run, so the controller must
    /// resynchronise its sequence tracking.
    pub plant_run_id: u64,
    /// Plant (simulated or rig) time of this measurement, seconds since the start of the run.
    /// In lockstep and realtime modes this is `seq * T`.
    pub plant_time_s: f64,
    /// `CLOCK_MONOTONIC` time at publish, nanoseconds ([`mono_now_ns`]). Stamped by the
    /// endpoint layer immediately before the sample is sent.
    pub send_mono_ns: u64,
    /// Measured state `z = [x, y, phi, v, omega]`: position x and y in metres, heading phi in
    /// radians, linear velocity v in m/s, angular velocity omega in rad/s.
    pub z: [f64; 5],
    /// Bit set of [`state_flags`]; unknown bits must be zero.
    pub flags: u32,
    /// Always [`CONTRACT_VERSION`] when written by a conforming sender.
    pub contract_version: u32,
}

/// The controller's answer to one [`StateSample`].
///
/// Size 96 bytes, alignment 8, no implicit padding.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("labmate::TorqueSample/v1")]
pub struct TorqueSample {
    /// `seq` of the state sample this torque answers (dimensionless).
    pub answers_seq: u64,
    /// `plant_run_id` of the state sample this torque answers (echoed), so a restarted plant
    /// can discard answers meant for its predecessor.
    pub plant_run_id: u64,
    /// Identifier of this controller run (dimensionless, never 0), chosen once at controller
    /// start ([`new_run_id`]). A different value means the controller restarted (reconnect).
    pub controller_run_id: u64,
    /// Input `u = [u1, u2]` in N m, with `u1 = tau1 + tau2` and `u2 = tau1 - tau2`
    /// (tau1, tau2: right and left wheel torques). Within the input bound when published by
    /// a conforming controller.
    pub u: [f64; 2],
    /// The RHC-LMI performance bound gamma of the step (dimensionless, same units as the cost
    /// J); `NaN` when this step produced no solution.
    pub gamma: f64,
    /// Wall time spent in the solver for this step, nanoseconds (0 if no solve ran).
    pub solve_ns: u64,
    /// Controller step time, nanoseconds, measured controller-side: from `recv_mono_ns` to
    /// just before publishing (`send_mono_ns - recv_mono_ns` is the same span plus the
    /// publish call's own start).
    pub step_ns: u64,
    /// `CLOCK_MONOTONIC` time when the controller received the answered state, nanoseconds.
    pub recv_mono_ns: u64,
    /// `CLOCK_MONOTONIC` time at publish, nanoseconds. Stamped by the endpoint layer
    /// immediately before the sample is sent.
    pub send_mono_ns: u64,
    /// How this step went: a [`verdict`] cause, optionally with [`verdict::FALLBACK`].
    pub verdict: u32,
    /// Bit set of [`torque_flags`]; unknown bits must be zero.
    pub flags: u32,
    /// Always [`CONTRACT_VERSION`] when written by a conforming sender.
    pub contract_version: u32,
    /// Explicit padding to an 8-byte multiple; must be zero.
    pub _reserved: u32,
}

const _: () = {
    assert!(core::mem::size_of::<StateSample>() == 80);
    assert!(core::mem::align_of::<StateSample>() == 8);
    assert!(core::mem::size_of::<TorqueSample>() == 96);
    assert!(core::mem::align_of::<TorqueSample>() == 8);
    // field offsets a C driver relies on
    assert!(core::mem::offset_of!(StateSample, z) == 32);
    assert!(core::mem::offset_of!(StateSample, flags) == 72);
    assert!(core::mem::offset_of!(StateSample, contract_version) == 76);
    assert!(core::mem::offset_of!(TorqueSample, u) == 24);
    assert!(core::mem::offset_of!(TorqueSample, verdict) == 80);
    assert!(core::mem::offset_of!(TorqueSample, contract_version) == 88);
};

/// Why a received sample does not conform to this contract version (structure only; value
/// plausibility such as NaN or physical bounds is the consumer's job).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ContractViolation {
    /// `contract_version` differs from [`CONTRACT_VERSION`].
    Version {
        /// The version found in the sample.
        found: u32,
    },
    /// Flag bits outside the ones defined by this version are set.
    UnknownFlags {
        /// The offending bits.
        bits: u32,
    },
    /// The verdict word uses an undefined cause or bit.
    UnknownVerdict {
        /// The verdict word found.
        found: u32,
    },
    /// A run id (`plant_run_id`, or a torque's `controller_run_id`) is zero (reserved for "no
    /// run").
    ZeroRunId,
    /// A reserved field is not zero.
    Reserved,
}

impl fmt::Display for ContractViolation {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ContractViolation::Version { found } => write!(
                f,
                "contract_version is {found}, this build speaks version {CONTRACT_VERSION}"
            ),
            ContractViolation::UnknownFlags { bits } => {
                write!(f, "flags has undefined bits set: {bits:#x}")
            }
            ContractViolation::UnknownVerdict { found } => {
                write!(
                    f,
                    "verdict {found:#x} is not defined by this contract version"
                )
            }
            ContractViolation::ZeroRunId => write!(f, "a run id is 0"),
            ContractViolation::Reserved => write!(f, "a reserved field is not zero"),
        }
    }
}

impl std::error::Error for ContractViolation {}

impl StateSample {
    /// A state sample of the current contract version. `send_mono_ns` is left 0: the endpoint
    /// layer stamps it at publish.
    pub fn new(plant_run_id: u64, seq: u64, plant_time_s: f64, z: [f64; 5], flags: u32) -> Self {
        StateSample {
            seq,
            plant_run_id,
            plant_time_s,
            send_mono_ns: 0,
            z,
            flags,
            contract_version: CONTRACT_VERSION,
        }
    }

    /// True when the given [`state_flags`] bit(s) are all set.
    pub fn has(&self, flag: u32) -> bool {
        self.flags & flag == flag
    }

    /// The plant applied the previous answer over the period before this sample: it neither
    /// held an earlier command (`HOLD_APPLIED`) nor was in its safe state (`SAFE_STATE`).
    pub fn previous_answer_applied(&self) -> bool {
        !self.has(state_flags::HOLD_APPLIED) && !self.has(state_flags::SAFE_STATE)
    }

    /// True when `plant_time_s` and every component of `z` are finite.
    pub fn is_finite(&self) -> bool {
        self.plant_time_s.is_finite() && self.z.iter().all(|v| v.is_finite())
    }

    /// Structural conformance check (version, flags, run id). Does not look at values.
    pub fn check_contract(&self) -> Result<(), ContractViolation> {
        if self.contract_version != CONTRACT_VERSION {
            return Err(ContractViolation::Version {
                found: self.contract_version,
            });
        }
        if self.flags & !state_flags::KNOWN != 0 {
            return Err(ContractViolation::UnknownFlags {
                bits: self.flags & !state_flags::KNOWN,
            });
        }
        if self.plant_run_id == 0 {
            return Err(ContractViolation::ZeroRunId);
        }
        Ok(())
    }
}

impl TorqueSample {
    /// A torque sample of the current contract version answering `state`. Timing fields
    /// (`solve_ns`, `step_ns`, `recv_mono_ns`) are set by the caller; `send_mono_ns` is
    /// stamped by the endpoint layer at publish.
    pub fn answering(
        state: &StateSample,
        controller_run_id: u64,
        u: [f64; 2],
        verdict: u32,
    ) -> Self {
        TorqueSample {
            answers_seq: state.seq,
            plant_run_id: state.plant_run_id,
            controller_run_id,
            u,
            gamma: f64::NAN,
            solve_ns: 0,
            step_ns: 0,
            recv_mono_ns: 0,
            send_mono_ns: 0,
            verdict,
            flags: 0,
            contract_version: CONTRACT_VERSION,
            _reserved: 0,
        }
    }

    /// True when the given [`torque_flags`] bit(s) are all set.
    pub fn has(&self, flag: u32) -> bool {
        self.flags & flag == flag
    }

    /// True when both components of `u` are finite (gamma may be NaN by contract).
    pub fn is_finite(&self) -> bool {
        self.u.iter().all(|v| v.is_finite())
    }

    /// Structural conformance check (version, flags, verdict, reserved, run id).
    pub fn check_contract(&self) -> Result<(), ContractViolation> {
        if self.contract_version != CONTRACT_VERSION {
            return Err(ContractViolation::Version {
                found: self.contract_version,
            });
        }
        if self.flags & !torque_flags::KNOWN != 0 {
            return Err(ContractViolation::UnknownFlags {
                bits: self.flags & !torque_flags::KNOWN,
            });
        }
        if !verdict::is_known(self.verdict) {
            return Err(ContractViolation::UnknownVerdict {
                found: self.verdict,
            });
        }
        if self._reserved != 0 {
            return Err(ContractViolation::Reserved);
        }
        if self.plant_run_id == 0 || self.controller_run_id == 0 {
            return Err(ContractViolation::ZeroRunId);
        }
        Ok(())
    }
}

/// An invalid `--prefix` / `ipc.prefix` value.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PrefixError {
    /// The rejected value.
    pub value: String,
    /// What is wrong with it.
    pub reason: String,
}

impl fmt::Display for PrefixError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "invalid prefix {:?}: {}", self.value, self.reason)
    }
}

impl std::error::Error for PrefixError {}

/// Checks a prefix: 1 to [`MAX_PREFIX_LEN`] bytes of `A-Z a-z 0-9 _ -`, starting with a letter
/// or digit. These characters are safe in iceoryx2 service names and in file names under
/// `/dev/shm` and `/tmp/iceoryx2`.
pub fn validate_prefix(prefix: &str) -> Result<(), PrefixError> {
    let err = |reason: String| PrefixError {
        value: prefix.to_string(),
        reason,
    };
    if prefix.is_empty() {
        return Err(err("must not be empty".into()));
    }
    if prefix.len() > MAX_PREFIX_LEN {
        return Err(err(format!(
            "is {} bytes long, the maximum is {MAX_PREFIX_LEN}",
            prefix.len()
        )));
    }
    if let Some((i, c)) = prefix
        .char_indices()
        .find(|(_, c)| !(c.is_ascii_alphanumeric() || *c == '_' || *c == '-'))
    {
        return Err(err(format!(
            "character {c:?} at byte {i} is not allowed (allowed: A-Z a-z 0-9 _ -)"
        )));
    }
    if !prefix.as_bytes()[0].is_ascii_alphanumeric() {
        return Err(err("must start with a letter or a digit".into()));
    }
    Ok(())
}

/// All iceoryx2 names of one run, derived from its prefix. The single place where service
/// names are spelled.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ServiceNames {
    /// The validated prefix.
    pub prefix: String,
    /// Publish-subscribe service of [`StateSample`]: `<prefix>/labmate/state`.
    pub state: String,
    /// Publish-subscribe service of [`TorqueSample`]: `<prefix>/labmate/torque`.
    pub torque: String,
    /// Event service rung by the plant after each state sample: `<prefix>/labmate/state_ready`.
    pub state_ready: String,
    /// Event service rung by the controller after each torque sample:
    /// `<prefix>/labmate/torque_ready`.
    pub torque_ready: String,
    /// The iceoryx2 `Config.global.prefix` for this run (prefix of every shared-memory and
    /// socket file): `lm<len>_<prefix>_`. The length tag makes the mapping prefix-free, so no
    /// run's files are a name-prefix of another run's (e.g. runs `a` and `a_b`).
    pub iceoryx2_prefix: String,
}

impl ServiceNames {
    /// Validates `prefix` (the error names the `prefix` field) and derives all names.
    pub fn new(prefix: &str) -> Result<Self, PrefixError> {
        validate_prefix(prefix)?;
        Ok(ServiceNames {
            prefix: prefix.to_string(),
            state: format!("{prefix}{}", service_suffix::STATE),
            torque: format!("{prefix}{}", service_suffix::TORQUE),
            state_ready: format!("{prefix}{}", service_suffix::STATE_READY),
            torque_ready: format!("{prefix}{}", service_suffix::TORQUE_READY),
            iceoryx2_prefix: iceoryx2_prefix(prefix),
        })
    }
}

/// The iceoryx2 `global.prefix` of a run: `lm<len>_<prefix>_`, `<len>` the prefix's length in
/// bytes, in decimal (see [`ServiceNames::iceoryx2_prefix`]).
pub fn iceoryx2_prefix(prefix: &str) -> String {
    format!("lm{}_{prefix}_", prefix.len())
}

/// The contract's `plant_time_s` of sample `seq` for the period T: `seq * T` (section 3.1), the
/// time the plant stamps and the controller's check expects.
#[inline]
pub fn plant_time_of(seq: u64, period_s: f64) -> f64 {
    seq as f64 * period_s
}

/// `CLOCK_MONOTONIC` now, in nanoseconds. Comparable across processes on the same host
/// (unlike `std::time::Instant`, whose origin is not exposed).
#[inline]
pub fn mono_now_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: valid pointer to a timespec; CLOCK_MONOTONIC is always supported on Linux.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    debug_assert_eq!(rc, 0);
    (ts.tv_sec as u64) * 1_000_000_000 + ts.tv_nsec as u64
}

/// `ns` nanoseconds as a `timespec`: a timeout, or an absolute `CLOCK_MONOTONIC` time as
/// [`mono_now_ns`] gives it (its inverse).
#[inline]
pub fn timespec_of_ns(ns: u64) -> libc::timespec {
    libc::timespec { tv_sec: (ns / 1_000_000_000) as libc::time_t, tv_nsec: (ns % 1_000_000_000) as libc::c_long }
}

/// A fresh, practically unique run identifier (never 0): pid, wall-clock time, monotonic time
/// and a per-process counter mixed with splitmix64.
pub fn new_run_id() -> u64 {
    use std::sync::atomic::{AtomicU64, Ordering};
    static COUNTER: AtomicU64 = AtomicU64::new(0);
    let wall = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0);
    let mut x = wall
        ^ (std::process::id() as u64).rotate_left(32)
        ^ mono_now_ns().rotate_left(17)
        ^ COUNTER
            .fetch_add(1, Ordering::Relaxed)
            .wrapping_mul(0x9E37_79B9_7F4A_7C15);
    loop {
        // splitmix64 finaliser
        x = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = x;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^= z >> 31;
        if z != 0 {
            return z;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn type_names_are_the_documented_ones() {
        // SAFETY: type_name() is only unsafe because implementors may lie; ours are derived.
        assert_eq!(unsafe { StateSample::type_name() }, STATE_TYPE_NAME);
        assert_eq!(unsafe { TorqueSample::type_name() }, TORQUE_TYPE_NAME);
    }

    #[test]
    fn service_names_come_from_the_prefix() {
        let n = ServiceNames::new("run-7").unwrap();
        assert_eq!(n.state, "run-7/labmate/state");
        assert_eq!(n.torque, "run-7/labmate/torque");
        assert_eq!(n.state_ready, "run-7/labmate/state_ready");
        assert_eq!(n.torque_ready, "run-7/labmate/torque_ready");
        assert_eq!(n.iceoryx2_prefix, "lm5_run-7_");
        // prefix-free mapping
        let a = ServiceNames::new("a").unwrap().iceoryx2_prefix;
        let ab = ServiceNames::new("a_b").unwrap().iceoryx2_prefix;
        assert!(!ab.starts_with(&a) && !a.starts_with(&ab));
    }

    #[test]
    fn bad_prefixes_are_rejected_with_a_reason() {
        for bad in [
            "",
            "a/b",
            "a b",
            "_x",
            "-x",
            "ä",
            &"x".repeat(MAX_PREFIX_LEN + 1),
        ] {
            let e = ServiceNames::new(bad).unwrap_err();
            assert!(e.to_string().starts_with("invalid prefix"), "{e}");
        }
        assert!(ServiceNames::new(&"x".repeat(MAX_PREFIX_LEN)).is_ok());
    }

    #[test]
    fn contract_checks() {
        let s = StateSample::new(new_run_id(), 3, 0.3, [0.0; 5], state_flags::LOCKSTEP);
        assert_eq!(s.check_contract(), Ok(()));
        assert!(s.has(state_flags::LOCKSTEP) && !s.has(state_flags::FINAL));
        let mut bad = s;
        bad.contract_version = 2;
        assert_eq!(
            bad.check_contract(),
            Err(ContractViolation::Version { found: 2 })
        );
        let mut bad = s;
        bad.flags |= 1 << 31;
        assert!(matches!(
            bad.check_contract(),
            Err(ContractViolation::UnknownFlags { .. })
        ));

        let t = TorqueSample::answering(
            &s,
            9,
            [1.0, -1.0],
            verdict::BUDGET_EXCEEDED | verdict::FALLBACK,
        );
        assert_eq!(t.check_contract(), Ok(()));
        assert_eq!(t.answers_seq, 3);
        assert!(t.gamma.is_nan());
        assert!(verdict::is_fallback(t.verdict));
        assert_eq!(verdict::cause_name(t.verdict), "budget_exceeded");
        let mut bad = t;
        bad.verdict = 77;
        assert!(matches!(
            bad.check_contract(),
            Err(ContractViolation::UnknownVerdict { .. })
        ));
        // a torque of "no controller run" is not an answer (the plant applied it, counted as a
        // reconnect)
        let mut bad = t;
        bad.controller_run_id = 0;
        assert_eq!(bad.check_contract(), Err(ContractViolation::ZeroRunId));
    }

    #[test]
    fn clock_and_run_ids() {
        let a = mono_now_ns();
        let b = mono_now_ns();
        assert!(b >= a && a > 0);
        let ids: std::collections::HashSet<u64> = (0..1000).map(|_| new_run_id()).collect();
        assert_eq!(ids.len(), 1000);
        assert!(!ids.contains(&0));
    }
}
