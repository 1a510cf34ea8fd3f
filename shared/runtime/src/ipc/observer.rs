//! A passive participant ([`ObserverEndpoint`]): subscribes to both sample streams and listens
//! to both doorbells, publishes and notifies nothing.
//!
//! It takes one of the spare subscriber slots of `state` and `torque` and one spare listener
//! slot of each event service (the services allow [`MAX_SUBSCRIBERS`] and
//! [`MAX_EVENT_PORTS`]). The loop's presence checks count a peer by "publishes on my input
//! *and* subscribes to my output", and an observer publishes nothing, so it is never taken for
//! a plant or a controller; it creates no notifier, so it rings no "joined"/"left" event either.
//! What it costs the loop: each publish copies a pointer into one more subscriber queue and
//! each notify writes to one more listener socket.
//!
//! An observer may start before the loop (it then creates the services with the contract's
//! settings) or after it (`state` keeps its last sample as history, so the first state it sees
//! may be older than its start). Publishers that appear later (a restarted plant or controller)
//! are connected at their first send; the observer sees their new run ids in the samples.

use std::time::Duration;

use iceoryx2::port::listener::Listener;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::{event as event_factory, publish_subscribe as pubsub_factory};

use shared::contract::{mono_now_ns, ServiceNames, StateSample, TorqueSample};

use super::services::{create_node, open_event, open_pubsub, prepare_domain, setup_err};
use super::*;

/// One received sample of either stream, with the observer's receive time.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Observed {
    State(StateSample),
    Torque(TorqueSample),
}

/// The observer's ports. Field order is drop order (ports before their services and node).
pub struct ObserverEndpoint {
    state_sub: Subscriber<Svc, StateSample, ()>,
    torque_sub: Subscriber<Svc, TorqueSample, ()>,
    /// None when not listening ([`ObserverEndpoint::set_listening`]): then no doorbell rings
    /// for us, and [`ObserverEndpoint::wait`] sleeps its timeout.
    listeners: Option<(Listener<Svc>, Listener<Svc>)>,
    state_service: pubsub_factory::PortFactory<Svc, StateSample, ()>,
    torque_service: pubsub_factory::PortFactory<Svc, TorqueSample, ()>,
    state_ready: event_factory::PortFactory<Svc>,
    torque_ready: event_factory::PortFactory<Svc>,
    _node: Node<Svc>,
    names: ServiceNames,
}

impl ObserverEndpoint {
    /// Creates the node `labmate-observer`, opens (or creates) the four services with the
    /// contract's settings and the observer's two subscribers and two listeners
    /// ([`ObserverEndpoint::set_listening`] drops and recreates the listeners).
    pub fn new(cfg: &IpcConfig) -> Result<Self, IpcError> {
        let (names, config) = prepare_domain(cfg)?;
        let node = create_node(&config, &names, "observer")?;
        let state_service = open_pubsub::<StateSample>(&node, &names.state, 1)?;
        let torque_service = open_pubsub::<TorqueSample>(&node, &names.torque, 0)?;
        let state_ready = open_event(&node, &names.state_ready)?;
        let torque_ready = open_event(&node, &names.torque_ready)?;
        let full = |service: &str| IpcError::Setup { step: "create subscriber", name: service.to_string(), detail: "no spare subscriber slot (too many observers on this prefix)".into() };
        let state_sub = state_service.subscriber_builder().buffer_size(SUBSCRIBER_BUFFER).create().map_err(|_| full(&names.state))?;
        let torque_sub = torque_service.subscriber_builder().buffer_size(SUBSCRIBER_BUFFER).create().map_err(|_| full(&names.torque))?;
        let mut observer = ObserverEndpoint {
            state_sub,
            torque_sub,
            listeners: None,
            state_service,
            torque_service,
            state_ready,
            torque_ready,
            _node: node,
            names,
        };
        observer.set_listening(true)?;
        Ok(observer)
    }

    /// Whether the loop's doorbells wake this observer.
    pub fn is_listening(&self) -> bool {
        self.listeners.is_some()
    }

    /// Starts (creates the two listeners) or stops (drops them) waking on the loop's
    /// doorbells; [`ObserverEndpoint::wait`] then waits on them, or sleeps its timeout.
    pub fn set_listening(&mut self, on: bool) -> Result<(), IpcError> {
        match (on, self.listeners.is_some()) {
            (true, false) => {
                let names = &self.names;
                self.listeners = Some((
                    self.state_ready.listener_builder().create().map_err(|e| setup_err("create listener", &names.state_ready, e))?,
                    self.torque_ready.listener_builder().create().map_err(|e| setup_err("create listener", &names.torque_ready, e))?,
                ));
            }
            (false, true) => self.listeners = None,
            _ => {}
        }
        Ok(())
    }

    /// The service names in use.
    pub fn names(&self) -> &ServiceNames {
        &self.names
    }

    /// Publishers now on (`state`, `torque`): 1 each while a plant and a controller run.
    pub fn publishers(&self) -> (usize, usize) {
        (self.state_service.dynamic_config().number_of_publishers(), self.torque_service.dynamic_config().number_of_publishers())
    }

    /// Waits up to `timeout` for a doorbell of either stream (polling: sleeps `timeout`,
    /// unless something is pending already), then hands every pending sample
    /// to `sink`, each stream oldest first, with the receive time (`CLOCK_MONOTONIC` ns).
    /// Returns how many were handed over; `Err(IpcError::Interrupted)` when a signal ended the
    /// wait. A reader slower than the loop loses the oldest samples (safe overflow): the
    /// sequence numbers show the gap.
    pub fn wait(&mut self, timeout: Duration, sink: &mut dyn FnMut(Observed, u64)) -> Result<usize, IpcError> {
        // Look, block, then drain the listeners that rang, then look again. No drain before
        // the poll (as in the endpoints' wait): a notification left from samples already
        // taken only wakes the poll once more, while a drain costs one or two receive calls
        // per listener even when nothing is pending.
        let mut n = self.take_pending(sink)?;
        if n > 0 {
            return Ok(n);
        }
        let rang = self.poll(timeout)?;
        self.drain_events(rang)?;
        n += self.take_pending(sink)?;
        Ok(n)
    }

    /// Empties the listeners that rang (`[state, torque]`) and resets their "notified" state.
    fn drain_events(&mut self, rang: [bool; 2]) -> Result<(), IpcError> {
        if let Some((state, torque)) = &self.listeners {
            if rang[0] {
                state.try_wait(|_| {}).map_err(IpcError::Listen)?;
            }
            if rang[1] {
                torque.try_wait(|_| {}).map_err(IpcError::Listen)?;
            }
        }
        Ok(())
    }

    fn take_pending(&mut self, sink: &mut dyn FnMut(Observed, u64)) -> Result<usize, IpcError> {
        let mut n = 0;
        while let Some(s) = self.state_sub.receive().map_err(IpcError::Receive)? {
            sink(Observed::State(*s.payload()), mono_now_ns());
            n += 1;
        }
        while let Some(s) = self.torque_sub.receive().map_err(IpcError::Receive)? {
            sink(Observed::Torque(*s.payload()), mono_now_ns());
            n += 1;
        }
        Ok(n)
    }

    /// `ppoll` on both listeners' descriptors (see the module docs of [`super`] for why not
    /// iceoryx2's own timed waits); which of them (`[state, torque]`) are readable.
    fn poll(&mut self, timeout: Duration) -> Result<[bool; 2], IpcError> {
        // polling: no descriptor, ppoll only sleeps
        // SAFETY: the descriptors are owned by the listeners, which outlive this call.
        let fds = self.listeners.as_ref().map_or([-1, -1], |(s, t)| unsafe { [s.file_descriptor().native_handle(), t.file_descriptor().native_handle()] });
        let mut pfds = fds.map(|fd| libc::pollfd { fd, events: libc::POLLIN, revents: 0 });
        let ns = timeout.as_nanos().min(u64::MAX as u128) as u64;
        let ts = shared::contract::timespec_of_ns(ns);
        // SAFETY: two valid pollfds, a valid timespec, no signal mask change.
        let rc = unsafe { libc::ppoll(pfds.as_mut_ptr(), pfds.len() as libc::nfds_t, &ts, core::ptr::null()) };
        if rc >= 0 {
            // POLLIN, or POLLERR / POLLHUP: either way a drain tells
            return Ok(pfds.map(|p| p.fd >= 0 && p.revents != 0));
        }
        match std::io::Error::last_os_error().raw_os_error().unwrap_or(0) {
            libc::EINTR => Err(IpcError::Interrupted),
            errno => Err(IpcError::Poll(errno)),
        }
    }
}

impl core::fmt::Debug for ObserverEndpoint {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("ObserverEndpoint").field("prefix", &self.names.prefix).finish()
    }
}

/// Which roles a live participant holds on a prefix now.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct LiveRoles {
    /// Someone publishes states: a plant (any implementation of the contract, or a bridge).
    pub plant: bool,
    /// Someone publishes torques: a controller.
    pub controller: bool,
}

/// The roles held on `cfg`'s prefix (dead participants cleaned up first, as a joining
/// endpoint does), for a launcher that starts both roles itself: its own plant would be
/// refused, but its controller would join a foreign plant's loop. The probe's node opens the
/// two sample services and makes no port; services it created go with it.
pub fn live_roles(cfg: &IpcConfig) -> Result<LiveRoles, IpcError> {
    // dropped after the node: the prefix's management segment, when no one else is there, goes
    // too (a probe of an unused prefix leaves nothing in /dev/shm)
    let _leftovers = LeftoversAtExit(cfg);
    let (names, config) = prepare_domain(cfg)?;
    let node = create_node(&config, &names, "probe")?;
    let state = open_pubsub::<StateSample>(&node, &names.state, STATE_HISTORY)?;
    let torque = open_pubsub::<TorqueSample>(&node, &names.torque, TORQUE_HISTORY)?;
    Ok(LiveRoles { plant: state.dynamic_config().number_of_publishers() > 0, controller: torque.dynamic_config().number_of_publishers() > 0 })
}
