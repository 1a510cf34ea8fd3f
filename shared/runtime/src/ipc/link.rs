//! One side of the loop ([`Link`]): ports, publish, newest-sample receive, event-driven waits.

use std::time::Duration;

use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::{
    event as event_factory, publish_subscribe as pubsub_factory,
};

use shared::contract::{mono_now_ns, ServiceNames};

/// The iceoryx2 service flavour used for all ports (inter-process, single-threaded ports).
use super::*;
use super::scanner::Scanner;
use super::services::{create_node, open_event, open_pubsub, prepare_domain, setup_err, Payload};

/// Which side an endpoint is; decides service directions and settings.
#[derive(Clone, Copy)]
pub(super) struct Role {
    pub(super) name: &'static str,
    /// After a peer joins, re-deliver history and ring the peer (only the state side has history).
    pub(super) renotify_on_join: bool,
}

pub(super) const PLANT: Role = Role {
    name: "plant",
    renotify_on_join: true,
};
pub(super) const CONTROLLER: Role = Role {
    name: "controller",
    renotify_on_join: false,
};

#[derive(Default)]
pub(super) struct Events {
    pub(super) joined: bool,
    pub(super) left: bool,
}

pub(super) enum Poll {
    Ready,
    TimedOut,
    Interrupted,
}

/// One side of the loop: publishes `Out` + rings `out_ready`, receives `In` + listens on `in_ready`.
///
/// Field order is drop order: data ports first, the notifier last among the ports (its
/// "left" event then reaches the peer after our other ports are gone), the node last.
pub(super) struct Link<Out: Payload, In: Payload> {
    pub(super) publisher: Publisher<Svc, Out, ()>,
    pub(super) subscriber: Subscriber<Svc, In, ()>,
    pub(super) listener: Listener<Svc>,
    pub(super) notifier: Notifier<Svc>,
    pub(super) out_service: pubsub_factory::PortFactory<Svc, Out, ()>,
    pub(super) in_service: pubsub_factory::PortFactory<Svc, In, ()>,
    pub(super) _out_ready: event_factory::PortFactory<Svc>,
    pub(super) _in_ready: event_factory::PortFactory<Svc>,
    pub(super) node: Node<Svc>,
    pub(super) names: ServiceNames,
    pub(super) role: Role,
    pub(super) wait: WaitMode,
    pub(super) liveness_interval_ns: u64,
    /// When the last background scan was requested (rate limit of the wait path).
    pub(super) last_scan_request_ns: Option<u64>,
    /// Runs the wait path's dead-node scans off the caller's thread.
    pub(super) scanner: Scanner,
    pub(super) stats: LinkStats,
    /// iceoryx2 id of the publisher of the newest sample returned (0 before the first).
    pub(super) last_origin: u128,
    /// A sample was taken without draining the notifications first (a look without a wait,
    /// or a spin hit), so a datagram may still wait in the listener's socket: the next
    /// blocking wait drains before it polls, instead of being woken by it.
    undrained: bool,
    /// Blocking waits poll the stop eventfd too (`signals::stop_fd`): a stop requested before
    /// the poll began ends it as well, where EINTR covers only a signal during the poll.
    pub(super) stop_wakes: bool,
}

/// Runs iceoryx2's dead-node cleanup for the endpoint on a helper thread, so that a wait
/// timeout never blocks the caller's loop on it.
///
/// Why: removing a dead node is not cheap. iceoryx2 0.10 removes it from every service it was
/// registered with and, per event service, creates a node and a notifier to emit the
/// dead-notifier event: 5-20 ms on a quiet machine, but measured 350-460 ms (the plant's loop
/// skipped 7 periods of 50 ms) on a loaded CI machine, and longer while a restarting peer cleans
/// up the same node. On the helper thread the loop keeps its periods (each answerless period is
/// counted and held as usual); it learns of the dead peer from the dead-notifier event the
/// cleanup emits (which wakes its wait) or from the service counts at its next timeout.
impl<Out: Payload, In: Payload> Link<Out, In> {
    /// `out_name`/`in_name`: publish-subscribe services; `out_ready`/`in_ready`: event services.
    pub(super) fn new(
        cfg: &IpcConfig,
        role: Role,
        (out_name, out_history): (&str, usize),
        (in_name, in_history): (&str, usize),
        out_ready_name: &str,
        in_ready_name: &str,
    ) -> Result<Self, IpcError> {
        let (names, config) = prepare_domain(cfg)?;
        let scanner = Scanner::spawn(config.clone(), role.name)?;
        let node = create_node(&config, &names, role.name)?;

        let out_service = open_pubsub::<Out>(&node, out_name, out_history)?;
        let in_service = open_pubsub::<In>(&node, in_name, in_history)?;
        let out_ready = open_event(&node, out_ready_name)?;
        let in_ready = open_event(&node, in_ready_name)?;

        // Creation order: receive side first, our notifier last, so that the peer's
        // "joined" event implies all our ports exist.
        let subscriber = in_service
            .subscriber_builder()
            .buffer_size(SUBSCRIBER_BUFFER)
            .create()
            .map_err(|e| setup_err("create subscriber", in_name, e))?;
        let listener = in_ready
            .listener_builder()
            .create()
            .map_err(|e| setup_err("create listener", in_ready_name, e))?;
        let publisher = match out_service.publisher_builder().create() {
            Ok(p) => p,
            Err(iceoryx2::port::publisher::PublisherCreateError::ExceedsMaxSupportedPublishers) => {
                return Err(IpcError::RoleTaken {
                    role: role.name,
                    prefix: names.prefix.clone(),
                })
            }
            Err(e) => return Err(setup_err("create publisher", out_name, e)),
        };
        let notifier = out_ready
            .notifier_builder()
            .default_event_id(EventId::new(EV_DATA))
            .create()
            .map_err(|e| setup_err("create notifier", out_ready_name, e))?;

        Ok(Link {
            publisher,
            subscriber,
            listener,
            notifier,
            out_service,
            in_service,
            _out_ready: out_ready,
            _in_ready: in_ready,
            node,
            names,
            role,
            wait: cfg.wait,
            liveness_interval_ns: cfg.liveness_check_interval.as_nanos().min(u64::MAX as u128)
                as u64,
            last_scan_request_ns: None,
            scanner,
            stats: LinkStats::default(),
            last_origin: 0,
            undrained: true,
            stop_wakes: false,
        })
    }

    pub(super) fn publish(&mut self, value: &Out) -> Result<u64, IpcError> {
        let sample = self.publisher.loan_uninit().map_err(IpcError::Loan)?;
        let mut v = *value;
        let now = mono_now_ns();
        v.stamp(now);
        sample.write_payload(v).send().map_err(IpcError::Send)?;
        self.notifier.notify().map_err(IpcError::Notify)?;
        self.stats.published += 1;
        Ok(now)
    }

    /// Drains the subscriber, returns the newest pending sample.
    pub(super) fn take_newest(&mut self) -> Result<Option<In>, IpcError> {
        let mut newest: Option<In> = None;
        while let Some(sample) = self.subscriber.receive().map_err(IpcError::Receive)? {
            if newest.is_some() {
                self.stats.superseded += 1;
            }
            newest = Some(*sample.payload());
            self.last_origin = sample.origin().value();
        }
        if newest.is_some() {
            self.stats.received += 1;
            self.undrained = true;
        }
        Ok(newest)
    }

    /// Collects pending notifications without blocking: empties the socket and resets
    /// iceoryx2's "notified" state (together, so the next notification writes to the socket).
    pub(super) fn drain_events(&mut self) -> Result<Events, IpcError> {
        let mut ev = Events::default();
        self.undrained = false;
        self.listener
            .try_wait(|a| match a.id.as_value() {
                EV_PEER_JOINED => ev.joined = true,
                EV_PEER_LEFT | EV_PEER_DEAD => ev.left = true,
                _ => {}
            })
            .map_err(IpcError::Listen)?;
        if ev.joined {
            self.stats.peer_joins += 1;
            self.on_peer_joined()?;
        }
        Ok(ev)
    }

    /// A peer appeared: connect to it now (delivers our history sample) and ring it.
    pub(super) fn on_peer_joined(&mut self) -> Result<(), IpcError> {
        // Errors here are connection hiccups to the newcomer; the next send retries.
        let _ = self.publisher.update_connections();
        if self.role.renotify_on_join && self.stats.published > 0 {
            self.notifier.notify().map_err(IpcError::Notify)?;
        }
        Ok(())
    }

    /// Blocks until the listener is readable or `timeout_ns` passed.
    pub(super) fn poll_listener(&mut self, timeout_ns: u64) -> Result<Poll, IpcError> {
        // SAFETY: the descriptor is owned by the listener, which outlives this call.
        let fd = unsafe { self.listener.file_descriptor().native_handle() };
        let stop_fd = if self.stop_wakes { crate::signals::stop_fd() } else { None };
        let mut pfds = [
            libc::pollfd { fd, events: libc::POLLIN, revents: 0 },
            libc::pollfd { fd: stop_fd.unwrap_or(-1), events: libc::POLLIN, revents: 0 },
        ];
        let n = if stop_fd.is_some() { 2 } else { 1 };
        let ts = shared::contract::timespec_of_ns(timeout_ns);
        // SAFETY: `n` valid pollfds, valid timespec, no signal mask change.
        let rc = unsafe { libc::ppoll(pfds.as_mut_ptr(), n, &ts, core::ptr::null()) };
        if rc > 0 && pfds[1].revents != 0 {
            Ok(Poll::Interrupted)
        } else if rc > 0 {
            self.stats.wakeups += 1;
            Ok(Poll::Ready)
        } else if rc == 0 {
            Ok(Poll::TimedOut)
        } else {
            let errno = std::io::Error::last_os_error().raw_os_error().unwrap_or(0);
            if errno == libc::EINTR {
                Ok(Poll::Interrupted)
            } else {
                Err(IpcError::Poll(errno))
            }
        }
    }

    /// Peer present by the service counts (no cleanup): it publishes on our input service and
    /// subscribes to our output service.
    pub(super) fn peer_counted(&self) -> bool {
        self.in_service.dynamic_config().number_of_publishers() >= 1
            && self.out_service.dynamic_config().number_of_subscribers() >= 1
    }

    /// Dead-node scan of our services on the caller's thread, then the counts (presence
    /// queries, which may block).
    pub(super) fn peer_present_scan(&mut self) -> bool {
        let state = self.in_service.try_cleanup_dead_nodes();
        self.stats.liveness_scans += 1;
        self.stats.dead_nodes_cleaned += state.cleanups;
        self.peer_counted()
    }

    /// The counts now, after asking the scanner thread for a dead-node scan (at most once per
    /// `liveness_interval`); never blocks on the scan itself (see [`Scanner`]).
    pub(super) fn peer_present_background(&mut self) -> bool {
        let now = mono_now_ns();
        let due = match self.last_scan_request_ns {
            None => true,
            Some(t) => now.saturating_sub(t) >= self.liveness_interval_ns,
        };
        if due {
            self.last_scan_request_ns = Some(now);
            self.scanner.request();
        }
        self.peer_counted()
    }

    /// Counters, including the scanner thread's.
    pub(super) fn stats(&self) -> LinkStats {
        let (scans, cleaned) = self.scanner.counts();
        let mut s = self.stats;
        s.liveness_scans += scans;
        s.dead_nodes_cleaned += cleaned;
        s
    }

    pub(super) fn wait(&mut self, timeout: Duration) -> Result<WaitResult<In>, IpcError> {
        let start = mono_now_ns();
        let deadline = start.saturating_add(timeout.as_nanos().min(u64::MAX as u128) as u64);

        if let Some(v) = self.take_newest()? {
            return Ok(WaitResult::Received(v));
        }
        if let WaitMode::SpinThenBlock { spin_us } = self.wait {
            let spin_end = deadline.min(start.saturating_add(spin_us as u64 * 1000));
            loop {
                if let Some(v) = self.take_newest()? {
                    self.stats.spin_hits += 1;
                    return Ok(WaitResult::Received(v));
                }
                if mono_now_ns() >= spin_end {
                    break;
                }
                // a spin window may be long (--spin-us up to 1 s): a stop ends it too
                if self.stop_wakes && crate::signals::stop_requested() {
                    return Ok(WaitResult::Interrupted);
                }
                core::hint::spin_loop();
            }
        }
        // Drain, look, block; but drain before blocking only when a sample was taken without
        // a drain (`undrained`). iceoryx2's notifier writes to the socket whenever the
        // listener's state is not "notified", which it is only while a datagram waits in the
        // socket, and only a drain empties the socket and resets that state together: so a
        // notification is never missed by `ppoll`, and a skipped drain costs at most one
        // early wake. A drain costs two receive calls even when nothing is pending; after a
        // wake-up it is always needed, before a poll it was needed only after a spin hit or
        // a look without a wait.
        loop {
            if self.undrained {
                let ev = self.drain_events()?;
                if let Some(v) = self.take_newest()? {
                    // taken right after its notification was drained
                    self.undrained = false;
                    return Ok(WaitResult::Received(v));
                }
                if ev.left && !self.peer_counted() {
                    self.stats.peer_gone += 1;
                    return Ok(WaitResult::PeerGone);
                }
            }
            let now = mono_now_ns();
            if now >= deadline {
                break;
            }
            match self.poll_listener(deadline - now)? {
                Poll::Ready | Poll::TimedOut => self.undrained = true,
                Poll::Interrupted => return Ok(WaitResult::Interrupted),
            }
        }
        if self.peer_present_background() {
            self.stats.timeouts += 1;
            Ok(WaitResult::Timeout)
        } else {
            self.stats.peer_gone += 1;
            Ok(WaitResult::PeerGone)
        }
    }

    pub(super) fn wait_for_peer(&mut self, timeout: Duration) -> Result<bool, IpcError> {
        let deadline =
            mono_now_ns().saturating_add(timeout.as_nanos().min(u64::MAX as u128) as u64);
        loop {
            self.drain_events()?;
            if self.peer_present_scan() {
                self.on_peer_joined()?;
                return Ok(true);
            }
            let now = mono_now_ns();
            if now >= deadline {
                return Ok(false);
            }
            // a signal during a poll ends it (EINTR); one that lands between the caller's
            // look at the stop flag and the poll is no EINTR, so it is seen here, at the end
            // of the slice at the latest
            if crate::signals::stop_requested() {
                return Err(IpcError::Interrupted);
            }
            let slice = (deadline - now).min(PRESENCE_SLICE.as_nanos() as u64);
            if let Poll::Interrupted = self.poll_listener(slice)? {
                return Err(IpcError::Interrupted);
            }
        }
    }
}

