//! Thin iceoryx2 endpoint layer used by both binaries: the plant side ([`PlantEndpoint`]) and the
//! controller side ([`ControllerEndpoint`]) of the [`contract`](shared::contract).
//!
//! # Services (all under one [`ServiceNames`] prefix)
//!
//! | service | pattern | writer | reader |
//! |---|---|---|---|
//! | `<p>/labmate/state` | publish-subscribe [`StateSample`] | plant (1 publisher max) | controller |
//! | `<p>/labmate/torque` | publish-subscribe [`TorqueSample`] | controller (1 publisher max) | plant |
//! | `<p>/labmate/state_ready` | event | plant | controller |
//! | `<p>/labmate/torque_ready` | event | controller | plant |
//!
//! Quality of service (both sides open the services with identical settings):
//! * **history**: `state` keeps the last sample (`history_size(1)`): a controller that connects
//!   after the plant published sample k still receives k (the plant re-delivers it when it sees
//!   the controller appear). `torque` keeps none (`history_size(0)`): a torque only means
//!   something as the answer to a state the plant already sent, so the plant's subscriber
//!   always exists before it; a restarted plant must not receive its predecessor's answers.
//! * **buffer**: every subscriber buffers [`SUBSCRIBER_BUFFER`] samples with *safe overflow*:
//!   when a reader falls behind, the publisher overwrites the reader's oldest sample and never
//!   blocks. Readers take the newest pending sample ([`WaitResult::Received`]) and count the
//!   older ones they skipped ([`LinkStats::superseded`]); sequence gaps are visible in `seq`.
//! * **role lock**: each publish-subscribe service allows one publisher, so a second live plant
//!   (or controller) on the same prefix fails with [`IpcError::RoleTaken`]. Dead peers are
//!   cleaned up first (iceoryx2 dead-node cleanup), so a restart after `kill -9` works.
//! * **events**: data notifications use [`EV_DATA`]; iceoryx2 itself emits [`EV_PEER_JOINED`]
//!   when a notifier is created, [`EV_PEER_LEFT`] when it is dropped and [`EV_PEER_DEAD`] when a
//!   dead peer's notifier is cleaned up. Each endpoint creates its notifier *last* and drops it
//!   *last*, so "joined" means all of the peer's ports exist and "left" means they are gone.
//!
//! # Waiting
//!
//! Waits block on the iceoryx2 event [`Listener`]: its file descriptor is multiplexed with
//! `ppoll(2)` (a nanosecond timeout, hrtimer-backed) and the pending notifications are then
//! collected with `Listener::try_wait`, after a wake-up only (before a poll only when a sample
//! was taken without one: each `try_wait` costs one or two receive calls). We do not use `Listener::timed_wait` (it sets
//! `SO_RCVTIMEO`, which the kernel rounds to scheduler ticks: 4 ms at HZ=250) nor
//! `WaitSet::wait_and_process_once_with_timeout` (epoll with milliseconds, rounded up, and heap
//! allocations per wake-up), because the realtime plant's per-period deadline needs better than
//! millisecond resolution. [`WaitMode::SpinThenBlock`] first polls the subscriber for `spin_us`.
//!
//! Measured on the 2-core development VM (loaded): overshoot beyond the requested timeout is
//! 70-150 us with `ppoll` (20-80 us after `prctl(PR_SET_TIMERSLACK, 1)`; SCHED_FIFO threads
//! get zero slack anyway), versus 3-10 ms for `Listener::timed_wait` and 0.6-1 ms for the
//! WaitSet.
//!
//! A killed peer is not announced by anything: on a wait timeout the endpoint asks its scanner
//! thread for iceoryx2's dead-node cleanup (at most once per
//! [`IpcConfig::liveness_check_interval`]); once the dead peer is removed its ports disappear
//! from the service counts, and the cleanup's dead-notifier event wakes a wait in progress,
//! which then reports [`WaitResult::PeerGone`] (otherwise the next timeout does). The scan runs
//! off the caller's thread because removing a dead node is not cheap: 5-20 ms here on a quiet
//! machine, 350-460 ms measured on a loaded CI machine, where a scan on the loop thread made the
//! realtime plant skip periods. A scan that finds nobody dead costs about 0.14 ms. Detection of
//! a `kill -9`ed peer is therefore bounded by: wait timeout + liveness interval + cleanup time
//! (+ one wait). The presence queries (`*_present`, `wait_for_*`) scan on the caller's thread.
//! A peer that exits normally is reported at once (its notifier's "left" event). Dead peers are
//! also cleaned when an endpoint is created, so a restart after `kill -9` needs no manual
//! deletion.
//!
//! # Hot path
//!
//! After warm-up, `wait_*` / `try_*` when data arrives make no heap allocation, and `publish_*`
//! (loan_uninit / write_payload / send / notify) makes exactly one: iceoryx2 0.10's
//! `Publisher::loan_uninit` puts the loan's bookkeeping in an `Rc` (about 50 bytes, freed again
//! by `send`); no public iceoryx2 API avoids it. Both facts are asserted by a test with a
//! counting allocator. A wait timeout allocates nothing on the caller's thread (the scan, about a
//! thousand allocations, runs on the scanner thread); presence queries and everything at
//! connection changes allocate.
//!
//! # Process-wide effects (read before writing `main`)
//!
//! * iceoryx2 logs to stderr at level Info by default and warns "No config file was loaded"
//!   when a node is built from the global config. Endpoints build their node from an explicit
//!   [`iceoryx2::config::Config`] (no file lookup, no warning) and [`init_iceoryx2_logging`]
//!   sets the level to Warn unless `IOX2_LOG_LEVEL` says otherwise.
//! * Signals: nodes are created with `SignalHandlingMode::Disabled` and this layer never calls
//!   `Node::wait` or a WaitSet, so iceoryx2 installs no signal handler (checked: SIGINT/SIGTERM
//!   handlers installed before endpoint creation stay in place). The binaries own SIGINT and
//!   SIGTERM; a signal delivered during a wait ends it with [`WaitResult::Interrupted`]
//!   (`ppoll` returns EINTR even with `SA_RESTART`), so check your stop flag then. A signal
//!   that lands between that check and the poll is no EINTR: an endpoint with
//!   `end_waits_on_stop(true)` polls [`crate::signals::stop_fd`] too, so its waits end at once
//!   on any stop requested before or during them.
//! * iceoryx2 0.10 keeps one 16-byte file per prefix in `/dev/shm` after all processes ended
//!   (its "global management" segment). Reusing a prefix reuses it; one-off prefixes can remove
//!   it with [`IpcConfig::remove_leftovers`].

use core::fmt;
use core::fmt::Debug;
use std::sync::Once;
use std::time::Duration;

use iceoryx2::config::Config;
use iceoryx2::port::notifier::NotifierNotifyError;
use iceoryx2::port::{LoanError, ReceiveError, SendError};
use iceoryx2::prelude::*;

use shared::contract::{PrefixError, ServiceNames};
use crate::iox_domain;

mod endpoints;
mod link;
mod observer;
mod scanner;
mod services;
#[cfg(test)]
mod tests;

pub use endpoints::{ControllerEndpoint, PlantEndpoint};
pub use observer::{live_roles, LiveRoles, Observed, ObserverEndpoint};
use scanner::cleanup_dead_nodes_forcing;
use services::setup_err;

/// The iceoryx2 service type of every port: `ipc`, the one the Python and C bindings open (its
/// Unix datagram event is the only bounded blocking wait 0.10 offers; docs/measurements.md).
type Svc = ipc::Service;

// The services' settings are the contract's (`shared::contract::qos`, one source for the Rust
// endpoints, the C header's test and `docs/contract.md`); re-exported under their old names.
pub use shared::contract::qos::{EV_DATA, EV_PEER_DEAD, EV_PEER_JOINED, EV_PEER_LEFT, SUBSCRIBER_BUFFER};
use shared::contract::qos::{EVENT_MAX_NODES, MAX_EVENT_PORTS, MAX_PUBLISHERS, MAX_SUBSCRIBERS, PUBSUB_MAX_NODES, SAFE_OVERFLOW, STATE_HISTORY, SUBSCRIBER_MAX_BORROWED, TORQUE_HISTORY};

/// Slice length of [`PlantEndpoint::wait_for_controller`] / [`ControllerEndpoint::wait_for_plant`]:
/// between two slices the peer's presence is re-checked (with dead-node cleanup).
const PRESENCE_SLICE: Duration = Duration::from_millis(100);

/// How a wait blocks.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WaitMode {
    /// Block on the event listener right away (no CPU burnt while waiting).
    Block,
    /// Poll the subscriber for up to `spin_us` microseconds (one core at 100 %), then block.
    /// Lowest latency when the answer usually comes within the spin window.
    SpinThenBlock {
        /// Spin window in microseconds.
        spin_us: u32,
    },
}

/// Settings of an endpoint.
#[derive(Debug, Clone, PartialEq)]
pub struct IpcConfig {
    /// Run prefix (`--prefix`); isolates runs and tests from each other. See
    /// [`shared::contract::validate_prefix`] for the accepted form.
    pub prefix: String,
    /// How waits block.
    pub wait: WaitMode,
    /// Minimum time between two dead-node scans requested by wait timeouts (default 100 ms;
    /// they run on the endpoint's scanner thread), so a run of deadline misses does not start a
    /// scan each. `ZERO` requests one on every timeout. Presence queries (`*_present`,
    /// `wait_for_*`) always scan, on the caller's thread.
    pub liveness_check_interval: Duration,
    /// iceoryx2's root directory (sockets, service and node files): per user by default, see
    /// [`crate::iox_domain`]. Both processes of a loop must use the same one.
    pub root: std::path::PathBuf,
}

impl IpcConfig {
    /// Blocking waits, dead-node scans at most every 100 ms on timeouts, the default root
    /// ([`iox_domain::default_root`]). Validates the prefix (form, and that its socket paths
    /// fit under the root).
    pub fn new(prefix: &str) -> Result<Self, IpcError> {
        ServiceNames::new(prefix).map_err(IpcError::InvalidPrefix)?;
        let root = iox_domain::default_root();
        iox_domain::check_prefix_fits(prefix, &root).map_err(IpcError::Domain)?;
        Ok(IpcConfig {
            prefix: prefix.to_string(),
            wait: WaitMode::Block,
            liveness_check_interval: Duration::from_millis(100),
            root,
        })
    }

    /// The root a process uses: `--iceoryx2-root` if given, else the configuration's
    /// `ipc.root_dir`, else the default.
    pub fn with_root_from(self, cli: Option<&std::path::Path>, config: &shared::config::Config) -> Result<Self, IpcError> {
        let from_config = config.ipc.root_dir.as_deref().map(std::path::Path::new);
        self.with_root(cli.or(from_config))
    }

    /// Same configuration under another iceoryx2 root (`--iceoryx2-root`); `None` keeps it.
    /// Checks again that the prefix fits under it.
    pub fn with_root(mut self, root: Option<&std::path::Path>) -> Result<Self, IpcError> {
        if let Some(given) = root {
            let r = iox_domain::normalized(given);
            if !r.is_absolute() {
                return Err(IpcError::Domain(iox_domain::DomainError::RootIo(r, "must be an absolute path".into())));
            }
            // iceoryx2 takes the root as a path of its own, of a restricted character set (it
            // calls any other "ExceedsMaximumLength")
            let text = format!("{}/", r.display());
            if given.to_str().is_none() || Path::new(text.as_bytes()).is_err() {
                return Err(IpcError::Domain(iox_domain::DomainError::RootChars(r)));
            }
            iox_domain::check_prefix_fits(&self.prefix, &r).map_err(IpcError::Domain)?;
            self.root = r;
        }
        Ok(self)
    }

    /// Same configuration with another wait mode.
    pub fn with_wait(mut self, wait: WaitMode) -> Self {
        self.wait = wait;
        self
    }

    /// The run's service names (validates the prefix).
    pub fn names(&self) -> Result<ServiceNames, IpcError> {
        ServiceNames::new(&self.prefix).map_err(IpcError::InvalidPrefix)
    }

    /// The iceoryx2 configuration of this run, built in code (no config file is read):
    /// defaults, with `global.prefix` = [`ServiceNames::iceoryx2_prefix`], so all shared-memory
    /// and socket files of the run carry it and runs with different prefixes cannot see each
    /// other; `global.root_path` = [`IpcConfig::root`] (shared memory stays in `/dev/shm`).
    pub fn iceoryx2_config(&self) -> Result<Config, IpcError> {
        let names = self.names()?;
        let mut config = Config::default();
        let root = format!("{}/", iox_domain::normalized(&self.root).display());
        let root = Path::new(root.as_bytes()).map_err(|e| IpcError::Setup { step: "set iceoryx2 global.root_path", name: root.clone(), detail: format!("{e:?}") })?;
        config.global.set_root_path(&root);
        config.global.prefix =
            FileName::new(names.iceoryx2_prefix.as_bytes()).map_err(|e| IpcError::Setup {
                step: "set iceoryx2 global.prefix",
                name: names.iceoryx2_prefix.clone(),
                detail: format!("{e:?}"),
            })?;
        // Dead peers are cleaned when a node is created and when a service is opened (defaults,
        // stated here because restart-after-kill relies on them).
        config.global.node.cleanup_dead_nodes_on_creation = true;
        config.global.node.cleanup_dead_nodes_on_destruction = true;
        config.global.service.cleanup_dead_nodes_on_open = true;
        Ok(config)
    }
}

impl IpcConfig {
    /// Removes what iceoryx2 leaves behind for this prefix after all its processes ended:
    /// stale resources of dead nodes, and the 16-byte "global management" shared-memory file
    /// (`/dev/shm/<iceoryx2_prefix>…_node.0_10_0.global_mgmt`) that iceoryx2 0.10 keeps per
    /// prefix by design. Returns `Ok(false)` and removes nothing while any live node uses the
    /// prefix. Intended for launchers and tests that use one-off prefixes; the check and the
    /// removal are not atomic, so do not call it while a process may be starting on the prefix.
    /// (Uses iceoryx2's doc-hidden `testing::remove_global_mgmt_segment`, pinned to 0.10.)
    pub fn remove_leftovers(&self) -> Result<bool, IpcError> {
        // no process of the prefix is alive or starting, the caller says: stuck clean-ups and
        // node entries without a monitor are forced at once
        self.remove_leftovers_forcing_after(Duration::ZERO)
    }

    /// [`remove_leftovers`](Self::remove_leftovers) for a process's own exit, when another
    /// process of the prefix may be starting right now: only what is at least
    /// [`iox_domain::ORPHAN_MIN_AGE`] old is forced, so a node being created is never touched.
    pub fn remove_leftovers_at_exit(&self) -> Result<bool, IpcError> {
        self.remove_leftovers_forcing_after(crate::iox_domain::ORPHAN_MIN_AGE)
    }

    fn remove_leftovers_forcing_after(&self, force_after: Duration) -> Result<bool, IpcError> {
        let config = self.iceoryx2_config()?;
        // dead nodes whose details a kill removed, and nodes killed before their monitor
        // existed, would otherwise stay for ever (see `iox_domain`)
        cleanup_dead_nodes_forcing(&config, force_after);
        let mut others = 0usize;
        Node::<Svc>::list(&config, |state| {
            match state {
                NodeState::Dead(view) => {
                    if view.try_remove_stale_resources().is_err() {
                        others += 1;
                    }
                }
                _ => others += 1,
            }
            CallbackProgression::Continue
        })
        .map_err(|e| setup_err("list nodes", &self.prefix, e))?;
        if others > 0 {
            return Ok(false);
        }
        // SAFETY: no node of this iceoryx2 domain (prefix) exists, so nobody uses the segment.
        unsafe { iceoryx2::testing::remove_global_mgmt_segment::<Svc>(&config) }
            .map_err(|e| setup_err("remove global management segment", &self.prefix, e))
    }
}

/// A process's own prefix, whose iceoryx2 leftovers are removed when this drops, if no process
/// of it is left ([`IpcConfig::remove_leftovers_at_exit`]): declared before the endpoint, it
/// drops after it, on every way out (a refused second process leaves the live run's files).
pub struct LeftoversAtExit<'a>(pub &'a IpcConfig);

impl Drop for LeftoversAtExit<'_> {
    fn drop(&mut self) {
        let _ = self.0.remove_leftovers_at_exit();
    }
}

/// A one-off prefix (tests, launchers) whose iceoryx2 leftovers are removed when it drops:
/// declare it before the endpoints on it, so they drop first. Outside a panic, leftovers that
/// cannot be removed (a process of the prefix still alive) fail loudly.
#[derive(Debug)]
pub struct ScratchDomain(pub IpcConfig);

impl ScratchDomain {
    /// The prefix must be unique to the caller (e.g. the test kit's `unique_prefix`).
    pub fn new(prefix: &str) -> ScratchDomain {
        ScratchDomain(IpcConfig::new(prefix).unwrap_or_else(|e| panic!("scratch prefix {prefix:?}: {e}")))
    }

    pub fn config(&self) -> &IpcConfig {
        &self.0
    }
}

impl Drop for ScratchDomain {
    fn drop(&mut self) {
        let removed = self.0.remove_leftovers();
        if !std::thread::panicking() {
            assert_eq!(removed, Ok(true), "iceoryx2 leftovers of {}", self.0.prefix);
        }
    }
}

/// A one-off prefix of processes that remove their own leftovers as they exit (tests): when
/// the holder panics, the processes its guards then kill cannot, so this removes theirs.
/// Declare it before the processes, so it drops after them.
#[derive(Debug)]
pub struct LeftoversOnPanic(pub IpcConfig);

impl LeftoversOnPanic {
    pub fn new(prefix: &str) -> LeftoversOnPanic {
        LeftoversOnPanic(IpcConfig::new(prefix).unwrap_or_else(|e| panic!("scratch prefix {prefix:?}: {e}")))
    }
}

impl Drop for LeftoversOnPanic {
    fn drop(&mut self) {
        if std::thread::panicking() {
            let _ = self.0.remove_leftovers();
        }
    }
}

/// Sets iceoryx2's log level to Warn, or to `IOX2_LOG_LEVEL` when that variable is set
/// (trace, debug, info, warn, error, fatal). Runs once per process; endpoints call it.
pub fn init_iceoryx2_logging() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| set_log_level_from_env_or(LogLevel::Warn));
}

/// Outcome of a wait.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum WaitResult<T> {
    /// The newest pending sample (older pending ones were skipped and counted).
    Received(T),
    /// Nothing arrived within the timeout, and the peer is (still) present.
    Timeout,
    /// Nothing arrived and no live peer endpoint exists: it left, was found dead by the
    /// dead-node scan, or never came.
    PeerGone,
    /// A signal interrupted the wait (e.g. Ctrl-C); nothing was received.
    Interrupted,
}

/// Counters of one endpoint (monotonic since creation).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct LinkStats {
    /// Samples published.
    pub published: u64,
    /// Samples returned to the caller.
    pub received: u64,
    /// Pending samples skipped because a newer one was pending too.
    pub superseded: u64,
    /// Samples found while spinning ([`WaitMode::SpinThenBlock`]).
    pub spin_hits: u64,
    /// Wake-ups from the blocking listener wait.
    pub wakeups: u64,
    /// Waits that ended in [`WaitResult::Timeout`].
    pub timeouts: u64,
    /// Waits that ended in [`WaitResult::PeerGone`].
    pub peer_gone: u64,
    /// "Peer joined" events seen.
    pub peer_joins: u64,
    /// Dead-node scans run.
    pub liveness_scans: u64,
    /// Dead nodes removed by our scans.
    pub dead_nodes_cleaned: u64,
}

/// Errors of the endpoint layer. Hot-path variants carry only `Copy` data (no allocation).
#[derive(Debug, Clone, PartialEq)]
pub enum IpcError {
    /// The prefix is invalid (names the `prefix` field and the reason).
    InvalidPrefix(PrefixError),
    /// A live process already holds this role (`plant` or `controller`) under this prefix.
    RoleTaken {
        /// `"plant"` or `"controller"`.
        role: &'static str,
        /// The prefix in use.
        prefix: String,
    },
    /// The existing service was created with another payload type or settings (e.g. the other
    /// side speaks another contract version).
    Incompatible {
        /// Service name.
        service: String,
        /// iceoryx2's reason.
        detail: String,
    },
    /// The root directory or the prefix's shared memory cannot be used safely (names the
    /// option: `--iceoryx2-root` or `--prefix`).
    Domain(iox_domain::DomainError),
    /// The existing service's settings differ from the contract's (e.g. a foreign participant
    /// created it with more publishers, which would void the one-plant-per-prefix lock).
    Settings {
        /// Service name.
        service: String,
        /// The iceoryx2 setting, e.g. `max_publishers`.
        setting: &'static str,
        found: String,
        required: String,
    },
    /// Any other failure while creating the node, services or ports.
    Setup {
        /// What was being done.
        step: &'static str,
        /// Service or resource name.
        name: String,
        /// iceoryx2's reason.
        detail: String,
    },
    /// Loaning a sample from shared memory failed.
    Loan(LoanError),
    /// Sending a sample failed.
    Send(SendError),
    /// Receiving a sample failed.
    Receive(ReceiveError),
    /// Notifying the peer failed.
    Notify(NotifierNotifyError),
    /// Collecting notifications failed.
    Listen(iceoryx2::port::listener::ListenerWaitError),
    /// `ppoll` on the listener failed with this errno.
    Poll(i32),
    /// A signal interrupted a wait for the peer.
    Interrupted,
}

impl IpcError {
    /// A refusal of the prefix as given (another holder of the role, an invalid name, services
    /// of other settings): bad input, exit 2, named `--prefix`. `Domain` errors are bad input
    /// too but name their own option.
    pub fn is_refused_prefix(&self) -> bool {
        matches!(self, IpcError::RoleTaken { .. } | IpcError::InvalidPrefix(_) | IpcError::Incompatible { .. } | IpcError::Settings { .. })
    }
}

impl fmt::Display for IpcError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            IpcError::InvalidPrefix(e) => write!(f, "prefix: {e}"),
            IpcError::RoleTaken { role, prefix } => write!(
                f,
                "prefix {prefix:?} is already in use by a live {role} (one {role} per prefix); \
                 stop it or choose another --prefix"
            ),
            IpcError::Incompatible { service, detail } => write!(
                f,
                "service {service:?} exists with an incompatible payload type or settings \
                 (peer built from another contract version?): {detail}"
            ),
            IpcError::Domain(e) => write!(f, "{e}"),
            IpcError::Settings { service, setting, found, required } => write!(
                f,
                "service {service:?} exists with {setting} = {found}, the contract requires {required} \
                 (created by a foreign participant?); refusing to join it"
            ),
            IpcError::Setup { step, name, detail } => {
                write!(f, "iceoryx2 setup failed: {step} ({name}): {detail}")
            }
            IpcError::Loan(e) => write!(f, "loaning a sample failed: {e:?}"),
            IpcError::Send(e) => write!(f, "sending a sample failed: {e:?}"),
            IpcError::Receive(e) => write!(f, "receiving a sample failed: {e:?}"),
            IpcError::Notify(e) => write!(f, "notifying the peer failed: {e:?}"),
            IpcError::Listen(e) => write!(f, "collecting notifications failed: {e:?}"),
            IpcError::Poll(errno) => write!(f, "ppoll on the event listener failed: errno {errno}"),
            IpcError::Interrupted => write!(f, "interrupted by a signal"),
        }
    }
}

impl std::error::Error for IpcError {}
