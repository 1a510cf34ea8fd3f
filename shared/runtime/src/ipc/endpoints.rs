//! The plant's and the controller's endpoints: thin, role-named faces of one [`Link`](super::link::Link).

use core::fmt;
use std::time::Duration;

use iceoryx2::prelude::*;

use shared::contract::{ServiceNames, StateSample, TorqueSample};

/// The iceoryx2 service flavour used for all ports (inter-process, single-threaded ports).
use super::*;
use super::link::{Link, CONTROLLER, PLANT};

macro_rules! endpoint_common {
    () => {
        /// iceoryx2's id of the publisher that sent the newest sample returned (0 before the
        /// first). The services allow one publisher, so another id means the peer's endpoint
        /// was replaced (a restart): the previous one is gone.
        pub fn last_origin(&self) -> u128 {
            self.link.last_origin
        }

        /// Counters since creation.
        pub fn stats(&self) -> LinkStats {
            self.link.stats()
        }

        /// The service names in use.
        pub fn names(&self) -> &ServiceNames {
            &self.link.names
        }

        /// The iceoryx2 node (for diagnostics, e.g. its id or config).
        pub fn node(&self) -> &Node<ipc::Service> {
            &self.link.node
        }

        /// With `true`, a stop request (SIGINT or SIGTERM once [`crate::signals::install`]
        /// ran, or [`crate::signals::request_stop`]) ends this endpoint's blocking waits at
        /// once with `Interrupted`, also one requested just before a wait began, which EINTR
        /// alone misses. A level, not an edge: every later wait returns at once too, so use
        /// it where `Interrupted` leads out of the loop, and turn it off for a wait that must
        /// still run after the stop (an answer to a final sample). Off by default.
        pub fn end_waits_on_stop(&mut self, on: bool) {
            self.link.stop_wakes = on;
        }

        /// Handles the endpoint's pending notifications without waiting for a sample: a peer
        /// that joined is connected now (the state's history re-delivered) and rung. For a
        /// caller that blocks on other descriptors and looks with zero-timeout waits (the
        /// bridge), which handle notifications only after a sample was taken.
        pub fn handle_notifications(&mut self) -> Result<(), IpcError> {
            self.link.drain_events().map(|_| ())
        }
    };
}

/// The plant's endpoint: publishes [`StateSample`]s (+ "state ready"), receives
/// [`TorqueSample`]s (+ "torque ready").
pub struct PlantEndpoint {
    link: Link<StateSample, TorqueSample>,
}

impl PlantEndpoint {
    /// Creates the node, opens (or creates) the four services and the plant's ports.
    /// Fails with [`IpcError::RoleTaken`] when a live plant already uses the prefix.
    pub fn new(cfg: &IpcConfig) -> Result<Self, IpcError> {
        let n = cfg.names()?;
        let link = Link::new(
            cfg,
            PLANT,
            (&n.state, STATE_HISTORY),
            (&n.torque, TORQUE_HISTORY),
            &n.state_ready,
            &n.torque_ready,
        )?;
        Ok(PlantEndpoint { link })
    }

    /// Publishes `state` (with `send_mono_ns` stamped now) and rings "state ready".
    /// Returns the stamp. One small heap allocation inside iceoryx2 (see module docs).
    pub fn publish_state(&mut self, state: &StateSample) -> Result<u64, IpcError> {
        self.link.publish(state)
    }

    /// Waits up to `timeout` for torque; returns the newest pending one. The caller checks
    /// `answers_seq` / `plant_run_id`; for a late answer to an older sample, call again with
    /// the remaining time. See [`WaitResult`] for the other outcomes.
    pub fn wait_torque(&mut self, timeout: Duration) -> Result<WaitResult<TorqueSample>, IpcError> {
        self.link.wait(timeout)
    }

    /// The newest pending torque, without waiting.
    pub fn try_torque(&mut self) -> Result<Option<TorqueSample>, IpcError> {
        self.link.take_newest()
    }

    /// True when a live controller is connected (publishes torque and subscribes to state),
    /// after a dead-node scan. Allocates; not for the hot path.
    pub fn controller_present(&mut self) -> bool {
        self.link.peer_present_scan()
    }

    /// Blocks (event-driven, re-checking every 100 ms) until a controller is present, or
    /// `timeout`. On success the latest state is re-delivered and rung. `Ok(false)`: timeout.
    pub fn wait_for_controller(&mut self, timeout: Duration) -> Result<bool, IpcError> {
        self.link.wait_for_peer(timeout)
    }

    endpoint_common!();
}

/// The controller's endpoint: receives [`StateSample`]s (+ "state ready"), publishes
/// [`TorqueSample`]s (+ "torque ready").
pub struct ControllerEndpoint {
    link: Link<TorqueSample, StateSample>,
}

impl ControllerEndpoint {
    /// Creates the node, opens (or creates) the four services and the controller's ports.
    /// Fails with [`IpcError::RoleTaken`] when a live controller already uses the prefix.
    pub fn new(cfg: &IpcConfig) -> Result<Self, IpcError> {
        let n = cfg.names()?;
        let link = Link::new(
            cfg,
            CONTROLLER,
            (&n.torque, TORQUE_HISTORY),
            (&n.state, STATE_HISTORY),
            &n.torque_ready,
            &n.state_ready,
        )?;
        Ok(ControllerEndpoint { link })
    }

    /// Waits up to `timeout` for state; returns the newest pending one. See [`WaitResult`].
    pub fn wait_state(&mut self, timeout: Duration) -> Result<WaitResult<StateSample>, IpcError> {
        self.link.wait(timeout)
    }

    /// The newest pending state, without waiting.
    pub fn try_state(&mut self) -> Result<Option<StateSample>, IpcError> {
        self.link.take_newest()
    }

    /// Publishes `torque` (with `send_mono_ns` stamped now) and rings "torque ready".
    /// Returns the stamp. One small heap allocation inside iceoryx2 (see module docs).
    pub fn publish_torque(&mut self, torque: &TorqueSample) -> Result<u64, IpcError> {
        self.link.publish(torque)
    }

    /// True when a live plant is connected (publishes state and subscribes to torque), after a
    /// dead-node scan. Allocates; not for the hot path.
    pub fn plant_present(&mut self) -> bool {
        self.link.peer_present_scan()
    }

    /// Blocks (event-driven, re-checking every 100 ms) until a plant is present, or `timeout`.
    /// `Ok(false)`: timeout.
    pub fn wait_for_plant(&mut self, timeout: Duration) -> Result<bool, IpcError> {
        self.link.wait_for_peer(timeout)
    }

    endpoint_common!();
}

impl fmt::Debug for PlantEndpoint {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("PlantEndpoint")
            .field("prefix", &self.link.names.prefix)
            .finish()
    }
}

impl fmt::Debug for ControllerEndpoint {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("ControllerEndpoint")
            .field("prefix", &self.link.names.prefix)
            .finish()
    }
}

