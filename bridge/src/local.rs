//! The bridge's local side: the iceoryx2 endpoint it holds on behalf of the remote process,
//! the local process's presence, and a race-free way to wait for local samples and network
//! frames at once.
//!
//! * **plant side** (host A): the bridge stands in for the remote *controller*: it holds a
//!   [`ControllerEndpoint`] on the local prefix, reads the plant's state and publishes torque.
//! * **controller side** (host B): it stands in for the remote *plant*: it holds a
//!   [`PlantEndpoint`], publishes state and reads the controller's torque.
//!
//! # Presence without ports
//!
//! Whether the local process is there is read from iceoryx2's node registry of the prefix
//! ([`local_peer_alive`]): the endpoint layer names its nodes `labmate-plant` /
//! `labmate-controller` (checked by a test here), and a node whose process died shows as
//! dead. This needs no port on the services, so the bridge can see the local process while it
//! holds no endpoint itself — which is what lets it hold its endpoint *only* while the remote
//! peer is present, and so present a lost link exactly as a dead peer.
//!
//! # Waiting on two sources
//!
//! The endpoint's own waits block on its private event listener, which cannot be multiplexed
//! with the network. The bridge therefore opens one more listener (the *doorbell*) on the same
//! "ready" event service the local process rings, through the endpoint's node, and blocks in
//! `ppoll` on the doorbell and on an eventfd ([`Waker`]) that the network callbacks write.
//! Before blocking it drains the doorbell, the eventfd and the endpoint (its own notifications,
//! then a zero-timeout wait: [`LocalLink::take_out`]), so a sample or a frame arriving at
//! any point after that makes `ppoll` return: no lost wake-ups, no polling interval.

use std::os::fd::RawFd;
use std::time::Duration;

use iceoryx2::node::NodeView;
use iceoryx2::port::listener::Listener;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::event as event_factory;

use shared::contract::{ServiceNames, StateSample, TorqueSample};
use runtime::ipc::{ControllerEndpoint, IpcConfig, IpcError, LinkStats, PlantEndpoint, WaitResult};

use crate::wire::WireSample;

/// Node name the endpoint layer gives the plant's endpoint (`runtime::ipc`).
pub const PLANT_NODE_NAME: &str = "labmate-plant";
/// Node name the endpoint layer gives the controller's endpoint (`runtime::ipc`).
pub const CONTROLLER_NODE_NAME: &str = "labmate-controller";

/// Which half of the two-host layout this bridge is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Side {
    /// On the plant's host: holds a controller endpoint locally.
    PlantSide,
    /// On the controller's host: holds a plant endpoint locally.
    ControllerSide,
}

impl Side {
    pub fn name(self) -> &'static str {
        match self {
            Side::PlantSide => "plant-side",
            Side::ControllerSide => "controller-side",
        }
    }

    /// The local process this side serves (`plant` / `controller`).
    pub fn local_process(self) -> &'static str {
        match self {
            Side::PlantSide => "plant",
            Side::ControllerSide => "controller",
        }
    }

    /// The process on the other host.
    pub fn remote_process(self) -> &'static str {
        match self {
            Side::PlantSide => "controller",
            Side::ControllerSide => "plant",
        }
    }

    pub fn other(self) -> Side {
        match self {
            Side::PlantSide => Side::ControllerSide,
            Side::ControllerSide => Side::PlantSide,
        }
    }
}

/// What differs between the two sides, as types.
pub trait LocalRole: 'static {
    const SIDE: Side;
    /// The endpoint the bridge holds (the remote process's role).
    type Endpoint;
    /// Read locally, sent to the network.
    type Out: WireSample + core::fmt::Debug;
    /// Received from the network, published locally.
    type In: WireSample + core::fmt::Debug;
    /// Node name of the local process.
    const LOCAL_PEER_NODE: &'static str;
    fn create(cfg: &IpcConfig) -> Result<Self::Endpoint, IpcError>;
    /// The event service the local process rings after publishing `Out`.
    fn out_ready(names: &ServiceNames) -> &str;
    fn wait_out(ep: &mut Self::Endpoint, timeout: Duration) -> Result<WaitResult<Self::Out>, IpcError>;
    fn handle_notifications(ep: &mut Self::Endpoint) -> Result<(), IpcError>;
    fn publish_in(ep: &mut Self::Endpoint, v: &Self::In) -> Result<u64, IpcError>;
    fn node(ep: &Self::Endpoint) -> &Node<ipc::Service>;
    fn stats(ep: &Self::Endpoint) -> LinkStats;
}

/// Plant side: stands in for the controller.
pub struct PlantSide;
/// Controller side: stands in for the plant.
pub struct ControllerSide;

impl LocalRole for PlantSide {
    const SIDE: Side = Side::PlantSide;
    type Endpoint = ControllerEndpoint;
    type Out = StateSample;
    type In = TorqueSample;
    const LOCAL_PEER_NODE: &'static str = PLANT_NODE_NAME;
    fn create(cfg: &IpcConfig) -> Result<ControllerEndpoint, IpcError> {
        ControllerEndpoint::new(cfg)
    }
    fn out_ready(names: &ServiceNames) -> &str {
        &names.state_ready
    }
    fn wait_out(ep: &mut ControllerEndpoint, timeout: Duration) -> Result<WaitResult<StateSample>, IpcError> {
        ep.wait_state(timeout)
    }
    fn handle_notifications(ep: &mut ControllerEndpoint) -> Result<(), IpcError> {
        ep.handle_notifications()
    }
    fn publish_in(ep: &mut ControllerEndpoint, v: &TorqueSample) -> Result<u64, IpcError> {
        ep.publish_torque(v)
    }
    fn node(ep: &ControllerEndpoint) -> &Node<ipc::Service> {
        ep.node()
    }
    fn stats(ep: &ControllerEndpoint) -> LinkStats {
        ep.stats()
    }
}

impl LocalRole for ControllerSide {
    const SIDE: Side = Side::ControllerSide;
    type Endpoint = PlantEndpoint;
    type Out = TorqueSample;
    type In = StateSample;
    const LOCAL_PEER_NODE: &'static str = CONTROLLER_NODE_NAME;
    fn create(cfg: &IpcConfig) -> Result<PlantEndpoint, IpcError> {
        PlantEndpoint::new(cfg)
    }
    fn out_ready(names: &ServiceNames) -> &str {
        &names.torque_ready
    }
    fn wait_out(ep: &mut PlantEndpoint, timeout: Duration) -> Result<WaitResult<TorqueSample>, IpcError> {
        ep.wait_torque(timeout)
    }
    fn handle_notifications(ep: &mut PlantEndpoint) -> Result<(), IpcError> {
        ep.handle_notifications()
    }
    fn publish_in(ep: &mut PlantEndpoint, v: &StateSample) -> Result<u64, IpcError> {
        ep.publish_state(v)
    }
    fn node(ep: &PlantEndpoint) -> &Node<ipc::Service> {
        ep.node()
    }
    fn stats(ep: &PlantEndpoint) -> LinkStats {
        ep.stats()
    }
}

/// True when a live node named `node_name` exists on the prefix of `cfg` (dead nodes of
/// killed processes do not count). Lists the prefix's node registry: no ports, no cleanup.
pub fn local_peer_alive(cfg: &IpcConfig, node_name: &str) -> Result<bool, IpcError> {
    let config = cfg.iceoryx2_config()?;
    let mut found = false;
    Node::<ipc::Service>::list(&config, |state| {
        if let NodeState::Alive(view) = &state {
            if view.details().as_ref().is_some_and(|d| d.name().as_str() == node_name) {
                found = true;
                return CallbackProgression::Stop;
            }
        }
        CallbackProgression::Continue
    })
    .map_err(|e| IpcError::Setup { step: "list iceoryx2 nodes", name: cfg.prefix.clone(), detail: format!("{e:?}") })?;
    Ok(found)
}

/// The endpoint and its doorbell. Field order is drop order: the doorbell goes first.
struct Held<R: LocalRole> {
    doorbell: Listener<ipc::Service>,
    _doorbell_service: event_factory::PortFactory<ipc::Service>,
    ep: R::Endpoint,
}

/// The endpoint the bridge holds on behalf of the remote process, when it holds one.
pub struct LocalLink<R: LocalRole> {
    cfg: IpcConfig,
    held: Option<Held<R>>,
    /// Endpoints created / dropped so far.
    pub creates: u64,
    pub drops: u64,
    /// Counters of endpoints already dropped (so totals survive reconnects).
    retired: LinkStats,
}

fn add_stats(a: &mut LinkStats, b: LinkStats) {
    a.published += b.published;
    a.received += b.received;
    a.superseded += b.superseded;
    a.spin_hits += b.spin_hits;
    a.wakeups += b.wakeups;
    a.timeouts += b.timeouts;
    a.peer_gone += b.peer_gone;
    a.peer_joins += b.peer_joins;
    a.liveness_scans += b.liveness_scans;
    a.dead_nodes_cleaned += b.dead_nodes_cleaned;
}

impl<R: LocalRole> LocalLink<R> {
    pub fn new(cfg: IpcConfig) -> Self {
        LocalLink { cfg, held: None, creates: 0, drops: 0, retired: LinkStats::default() }
    }

    pub fn config(&self) -> &IpcConfig {
        &self.cfg
    }

    pub fn is_held(&self) -> bool {
        self.held.is_some()
    }

    /// Creates the endpoint (the local process now sees its peer join) and the doorbell.
    pub fn open(&mut self) -> Result<(), IpcError> {
        if self.held.is_some() {
            return Ok(());
        }
        let ep = R::create(&self.cfg)?;
        let names = self.cfg.names()?;
        let ready = R::out_ready(&names);
        let sname = ServiceName::new(ready).map_err(|e| IpcError::Setup { step: "make service name", name: ready.into(), detail: format!("{e:?}") })?;
        // The endpoint created the service with the layer's settings; open it as it is.
        let service = R::node(&ep)
            .service_builder(&sname)
            .event()
            .open()
            .map_err(|e| IpcError::Setup { step: "open event service for the bridge's doorbell", name: ready.into(), detail: format!("{e:?}") })?;
        let doorbell = service
            .listener_builder()
            .create()
            .map_err(|e| IpcError::Setup { step: "create the bridge's doorbell listener", name: ready.into(), detail: format!("{e:?}") })?;
        self.held = Some(Held { doorbell, _doorbell_service: service, ep });
        self.creates += 1;
        Ok(())
    }

    /// Drops the endpoint: to the local process its peer left.
    pub fn close(&mut self) {
        if let Some(h) = self.held.take() {
            add_stats(&mut self.retired, R::stats(&h.ep));
            drop(h);
            self.drops += 1;
        }
    }

    /// The doorbell's descriptor (readable when the local process rang), if held.
    pub fn doorbell_fd(&self) -> Option<RawFd> {
        // SAFETY: the descriptor is owned by the listener, which lives as long as `held`.
        self.held.as_ref().map(|h| unsafe { h.doorbell.file_descriptor().native_handle() })
    }

    /// Collects the doorbell's pending notifications (must run before every blocking poll).
    pub fn drain_doorbell(&mut self) -> Result<(), IpcError> {
        if let Some(h) = &self.held {
            h.doorbell.try_wait(|_| {}).map_err(IpcError::Listen)?;
        }
        Ok(())
    }

    /// The newest pending local sample, without blocking (a zero-timeout endpoint wait, with
    /// rate-limited liveness scans), after the endpoint's own notifications: the local process
    /// is announced as soon as its node exists, so its ports may come after a sample was
    /// published to it; its "joined" (its last port) connects it now and re-delivers the
    /// state's history. A zero-timeout wait alone handles notifications only after a sample,
    /// and the first state was lost in about 1 of 15 bridged lockstep start-ups.
    pub fn take_out(&mut self) -> Result<Option<R::Out>, IpcError> {
        match &mut self.held {
            None => Ok(None),
            Some(h) => match {
                R::handle_notifications(&mut h.ep)?;
                R::wait_out(&mut h.ep, Duration::ZERO)?
            } {
                WaitResult::Received(v) => Ok(Some(v)),
                _ => Ok(None),
            },
        }
    }

    /// Publishes `v` locally (the endpoint stamps `send_mono_ns` on this host's clock).
    /// `Ok(None)` when no endpoint is held.
    pub fn publish_in(&mut self, v: &R::In) -> Result<Option<u64>, IpcError> {
        match &mut self.held {
            None => Ok(None),
            Some(h) => R::publish_in(&mut h.ep, v).map(Some),
        }
    }

    /// Endpoint counters summed over all endpoints held so far.
    pub fn stats(&self) -> LinkStats {
        let mut s = self.retired;
        if let Some(h) = &self.held {
            add_stats(&mut s, R::stats(&h.ep));
        }
        s
    }
}

/// An eventfd the network callbacks write to wake the bridge's loop (Send + Sync).
#[derive(Debug)]
pub struct Waker {
    fd: RawFd,
}

impl Waker {
    pub fn new() -> std::io::Result<Waker> {
        // SAFETY: plain syscall.
        let fd = unsafe { libc::eventfd(0, libc::EFD_NONBLOCK | libc::EFD_CLOEXEC) };
        if fd < 0 {
            return Err(std::io::Error::last_os_error());
        }
        Ok(Waker { fd })
    }

    pub fn fd(&self) -> RawFd {
        self.fd
    }

    /// Makes the descriptor readable (async-signal-safe: one write).
    pub fn wake(&self) {
        let one: u64 = 1;
        // SAFETY: writes 8 bytes from a valid u64 to our eventfd; EAGAIN (counter full) is fine.
        unsafe { libc::write(self.fd, &one as *const u64 as *const libc::c_void, 8) };
    }

    /// Resets the counter.
    pub fn drain(&self) {
        let mut v: u64 = 0;
        // SAFETY: reads 8 bytes into a valid u64; EAGAIN when nothing is pending.
        unsafe { libc::read(self.fd, &mut v as *mut u64 as *mut libc::c_void, 8) };
    }
}

impl Drop for Waker {
    fn drop(&mut self) {
        // SAFETY: we own the descriptor.
        unsafe { libc::close(self.fd) };
    }
}

/// Outcome of [`wait_readable`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Readiness {
    Ready,
    TimedOut,
    Interrupted,
}

/// `ppoll` on the given descriptors (POLLIN) for at most `timeout`.
pub fn wait_readable(fds: &[RawFd], timeout: Duration) -> std::io::Result<Readiness> {
    let mut pfds = [libc::pollfd { fd: -1, events: libc::POLLIN, revents: 0 }; 4];
    let n = fds.len().min(pfds.len());
    for (p, fd) in pfds.iter_mut().zip(fds) {
        p.fd = *fd;
    }
    let ns = timeout.as_nanos().min(i64::MAX as u128) as u64;
    let ts = shared::contract::timespec_of_ns(ns);
    // SAFETY: n valid pollfds, a valid timespec, no signal mask change.
    let rc = unsafe { libc::ppoll(pfds.as_mut_ptr(), n as libc::nfds_t, &ts, core::ptr::null()) };
    if rc > 0 {
        Ok(Readiness::Ready)
    } else if rc == 0 {
        Ok(Readiness::TimedOut)
    } else {
        let e = std::io::Error::last_os_error();
        if e.raw_os_error() == Some(libc::EINTR) {
            Ok(Readiness::Interrupted)
        } else {
            Err(e)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use shared::contract::{new_run_id, StateSample};

    use std::time::Instant;

    fn domain(tag: &str) -> runtime::ipc::ScratchDomain {
        runtime::ipc::ScratchDomain::new(&testkit::unique_prefix(tag))
    }

    #[test]
    fn the_endpoint_layer_names_its_nodes_as_the_bridge_expects() {
        let d = domain("names");
        assert!(!local_peer_alive(&d.0, PLANT_NODE_NAME).unwrap());
        let plant = PlantEndpoint::new(&d.0).unwrap();
        assert!(local_peer_alive(&d.0, PLANT_NODE_NAME).unwrap());
        assert!(!local_peer_alive(&d.0, CONTROLLER_NODE_NAME).unwrap());
        let ctl = ControllerEndpoint::new(&d.0).unwrap();
        assert!(local_peer_alive(&d.0, CONTROLLER_NODE_NAME).unwrap());
        drop(plant);
        assert!(!local_peer_alive(&d.0, PLANT_NODE_NAME).unwrap());
        drop(ctl);
    }

    /// What the local process receives from the bridge is the remote sample field for field;
    /// only `send_mono_ns` is this host's publish time (the endpoint layer stamps it, and the
    /// receivers' staleness checks compare it with their own clock).
    #[test]
    fn a_sample_from_the_wire_reaches_the_local_process_unchanged_but_for_the_publish_stamp() {
        use crate::wire;
        use shared::contract::{mono_now_ns, verdict, TorqueSample};
        let d = domain("bytes");
        let mut plant = PlantEndpoint::new(&d.0).unwrap();
        let mut link = LocalLink::<PlantSide>::new(d.0.clone());
        link.open().unwrap();
        let run = new_run_id();
        let s = StateSample::new(run, 9, 0.9, [1.0; 5], 0);
        let mut t = TorqueSample::answering(&s, 77, [0.125, -2.5], verdict::ON_TIME);
        t.gamma = 371.886;
        t.solve_ns = 80_000_000;
        t.step_ns = 80_500_000;
        t.recv_mono_ns = 1_000; // another host's clock
        t.send_mono_ns = 2_000;
        let mut buf = Vec::new();
        wire::encode(&t, 0, shared::contract::CONTRACT_VERSION, &mut buf);
        let frame = wire::decode::<TorqueSample>(&buf).unwrap();
        let before = mono_now_ns();
        let stamp = link.publish_in(&frame.sample).unwrap().unwrap();
        let got = match plant.wait_torque(Duration::from_secs(2)).unwrap() {
            WaitResult::Received(v) => v,
            other => panic!("{other:?}"),
        };
        assert!(got.send_mono_ns == stamp && stamp >= before);
        let mut expect = t;
        expect.send_mono_ns = stamp;
        assert_eq!(got, expect);
        assert_eq!(got.recv_mono_ns, 1_000);
    }

    #[test]
    fn the_doorbell_wakes_on_local_samples_and_the_endpoint_comes_and_goes() {
        let d = domain("bell");
        let mut plant = PlantEndpoint::new(&d.0).unwrap();
        let mut link = LocalLink::<PlantSide>::new(d.0.clone());
        assert!(!plant.controller_present());
        link.open().unwrap();
        assert!(plant.controller_present());
        let waker = Waker::new().unwrap();
        let fds = [link.doorbell_fd().unwrap(), waker.fd()];

        // nothing pending: times out
        link.drain_doorbell().unwrap();
        assert_eq!(link.take_out().unwrap(), None);
        assert_eq!(wait_readable(&fds, Duration::from_millis(20)).unwrap(), Readiness::TimedOut);

        // the plant publishes: the doorbell rings
        let run = new_run_id();
        plant.publish_state(&StateSample::new(run, 5, 0.5, [1.0; 5], 0)).unwrap();
        assert_eq!(wait_readable(&fds, Duration::from_secs(2)).unwrap(), Readiness::Ready);
        link.drain_doorbell().unwrap();
        let s = link.take_out().unwrap().unwrap();
        assert_eq!((s.seq, s.plant_run_id), (5, run));

        // the waker wakes too
        waker.wake();
        let t0 = Instant::now();
        assert_eq!(wait_readable(&fds, Duration::from_secs(2)).unwrap(), Readiness::Ready);
        assert!(t0.elapsed() < Duration::from_millis(500));
        waker.drain();

        // closing the link: the plant sees its controller gone
        link.close();
        assert!(!plant.controller_present());
        assert_eq!(link.doorbell_fd(), None);
        assert_eq!((link.creates, link.drops), (1, 1));
        assert_eq!(link.stats().received, 1);
    }
}
