"""The plant's and the controller's side of the loop over iceoryx2 (docs/contract.md).

A link opens (or creates) the four services with exactly the contract's settings and refuses
a service whose settings differ (:class:`ContractSettingsError`), creates its ports in the
contract's order (receive side first, its notifier last) and removes them in reverse.
Waits block on the event listener with a timeout; a peer is present while it publishes on
our input service and subscribes to our output service; a peer that exits is reported by its
notifier's "left" event, one killed by the dead-node clean-up a wait timeout runs.
"""

import os
import stat
import time
from dataclasses import dataclass
from typing import Optional

import iceoryx2 as iox

from . import contract as c


class ContractSettingsError(RuntimeError):
    """A service exists with settings other than the contract's (or cannot be opened)."""


@dataclass
class WaitResult:
    """Outcome of a wait: ``kind`` is ``received`` (``sample`` set), ``timeout`` or
    ``peer_gone``."""
    kind: str
    sample: Optional[object] = None


@dataclass
class LinkStats:
    published: int = 0
    received: int = 0
    superseded: int = 0
    timeouts: int = 0
    peer_joins: int = 0
    peer_gone: int = 0


_RETRIES = 100
_RETRY_PAUSE_S = 0.01
_TRANSIENT = ("InFlux", "MarkedForDestruction")


def prepare_root(root: str) -> str:
    """Creates the iceoryx2 root (0700) if missing; refuses one that another user owns or that
    group or others may write (as the Rust processes do). Returns it with a trailing slash."""
    os.makedirs(root, mode=0o700, exist_ok=True)
    st = os.lstat(root)
    if not stat.S_ISDIR(st.st_mode):
        raise ContractSettingsError(f"iceoryx2 root {root}: is a symbolic link or not a directory")
    if st.st_uid != os.geteuid():
        raise ContractSettingsError(f"iceoryx2 root {root}: owned by uid {st.st_uid}, not by this user")
    if st.st_mode & 0o022:
        raise ContractSettingsError(f"iceoryx2 root {root}: writable by group or others")
    return root.rstrip("/") + "/"


def iceoryx2_config(prefix: str, root: Optional[str] = None):
    """iceoryx2 configuration of a run: defaults, ``global.prefix`` from the run prefix,
    ``global.root_path`` the shared root (default ``/tmp/iceoryx2-u<euid>``)."""
    cfg = iox.config.default()
    cfg.global_cfg.prefix = iox.FileName.new(c.iceoryx2_prefix(prefix))
    cfg.global_cfg.root_path = iox.Path.new(prepare_root(root or c.default_root()))
    return cfg


def _retrying(what, make):
    for attempt in range(_RETRIES + 1):
        try:
            return make()
        except Exception as e:  # iceoryx2 raises its own exception types
            if attempt < _RETRIES and any(t in repr(e) for t in _TRANSIENT):
                time.sleep(_RETRY_PAUSE_S)
                continue
            raise ContractSettingsError(f"{what}: {e!r}") from e


def _check(service: str, found, required, setting: str):
    if found != required:
        raise ContractSettingsError(f"{service}: {setting} is {found}, the contract requires {required}")


def _open_pubsub(node, name: str, payload, history: int):
    def make():
        return (node.service_builder(iox.ServiceName.new(name)).publish_subscribe(payload)
                .history_size(history)
                .subscriber_max_buffer_size(c.SUBSCRIBER_BUFFER)
                .subscriber_max_borrowed_samples(c.SUBSCRIBER_MAX_BORROWED)
                .enable_safe_overflow(c.SAFE_OVERFLOW)
                .max_publishers(c.MAX_PUBLISHERS)
                .max_subscribers(c.MAX_SUBSCRIBERS)
                .max_nodes(c.PUBSUB_MAX_NODES)
                .open_or_create())
    f = _retrying(f"open publish-subscribe service {name}", make)
    # open_or_create accepts larger limits than requested: compare every setting exactly
    s = f.static_config
    _check(name, s.max_publishers, c.MAX_PUBLISHERS, "max_publishers")
    _check(name, s.max_subscribers, c.MAX_SUBSCRIBERS, "max_subscribers")
    _check(name, s.history_size, history, "history_size")
    _check(name, s.subscriber_max_buffer_size, c.SUBSCRIBER_BUFFER, "subscriber_max_buffer_size")
    _check(name, s.subscriber_max_borrowed_samples, c.SUBSCRIBER_MAX_BORROWED, "subscriber_max_borrowed_samples")
    _check(name, s.has_safe_overflow, c.SAFE_OVERFLOW, "safe_overflow")
    _check(name, s.max_nodes, c.PUBSUB_MAX_NODES, "max_nodes")
    return f


def _event_id(e):
    return None if e is None else e.as_value


def _open_event(node, name: str):
    def make():
        return (node.service_builder(iox.ServiceName.new(name)).event()
                .max_notifiers(c.MAX_EVENT_PORTS)
                .max_listeners(c.MAX_EVENT_PORTS)
                .notifier_created_event(iox.EventId.new(c.EV_PEER_JOINED))
                .notifier_dropped_event(iox.EventId.new(c.EV_PEER_LEFT))
                .notifier_dead_event(iox.EventId.new(c.EV_PEER_DEAD))
                .max_nodes(c.EVENT_MAX_NODES)
                .open_or_create())
    f = _retrying(f"open event service {name}", make)
    s = f.static_config
    _check(name, s.max_notifiers, c.MAX_EVENT_PORTS, "max_notifiers")
    _check(name, s.max_listeners, c.MAX_EVENT_PORTS, "max_listeners")
    _check(name, _event_id(s.notifier_created_event), c.EV_PEER_JOINED, "notifier_created_event")
    _check(name, _event_id(s.notifier_dropped_event), c.EV_PEER_LEFT, "notifier_dropped_event")
    _check(name, _event_id(s.notifier_dead_event), c.EV_PEER_DEAD, "notifier_dead_event")
    _check(name, s.max_nodes, c.EVENT_MAX_NODES, "max_nodes")
    _check(name, s.deadline, None, "deadline")
    return f


class _Link:
    """One side: publishes ``out`` and rings ``out_ready``; receives ``in`` on ``in_ready``."""

    def __init__(self, role, prefix, root, out_name, out_type, out_history, in_name, in_type,
                 in_history, out_ready, in_ready, renotify_on_join):
        iox.set_log_level_from_env_or(iox.LogLevel.Warn)
        self.prefix = c.validate_prefix(prefix)
        self.role = role
        self.stats = LinkStats()
        self._renotify_on_join = renotify_on_join
        self._in_type = in_type
        cfg = iceoryx2_config(prefix, root)
        self.node = (iox.NodeBuilder.new().name(iox.NodeName.new(f"labmate-{role}")).config(cfg)
                     .signal_handling_mode(iox.SignalHandlingMode.Disabled)
                     .create(iox.ServiceType.Ipc))
        self.out_service = _open_pubsub(self.node, out_name, out_type, out_history)
        self.in_service = _open_pubsub(self.node, in_name, in_type, in_history)
        self._out_ready = _open_event(self.node, out_ready)
        self._in_ready = _open_event(self.node, in_ready)
        # receive side first, the notifier last: the peer's "joined" means all ports exist
        self.subscriber = self.in_service.subscriber_builder().buffer_size(c.SUBSCRIBER_BUFFER).create()
        self.listener = self._in_ready.listener_builder().create()
        try:
            self.publisher = self.out_service.publisher_builder().create()
        except Exception as e:
            raise ContractSettingsError(
                f"the {role} role of prefix {prefix!r} is taken (one publisher per service): {e!r}") from e
        self.notifier = self._out_ready.notifier_builder().default_event_id(iox.EventId.new(c.EV_DATA)).create()
        self.last_origin = None

    # -- publish / receive ----------------------------------------------------------------
    def publish(self, sample) -> int:
        """Stamps ``send_mono_ns``, sends a copy, rings the peer. Returns the stamp."""
        now = c.mono_now_ns()
        sample.send_mono_ns = now
        self.publisher.send_copy(sample)
        self.notifier.notify()
        self.stats.published += 1
        return now

    def publish_raw(self, sample) -> None:
        """Sends ``sample`` exactly as given (no stamp): for conformance tests of bad samples."""
        self.publisher.send_copy(sample)
        self.notifier.notify()
        self.stats.published += 1

    def take_newest(self):
        """The newest pending sample (older pending ones are counted as superseded), or None."""
        newest = None
        while True:
            s = self.subscriber.receive()
            if s is None:
                break
            if newest is not None:
                self.stats.superseded += 1
            newest = self._in_type.from_buffer_copy(s.payload().contents)
            self.last_origin = s.header.publisher_id.value
            s.delete()
        if newest is not None:
            self.stats.received += 1
        return newest

    def _events(self, activations, joined=False):
        left = False
        for a in activations:
            v = a.id.as_value
            if v == c.EV_PEER_JOINED:
                joined = True
            elif v in (c.EV_PEER_LEFT, c.EV_PEER_DEAD):
                left = True
        if joined:
            self.stats.peer_joins += 1
            self.publisher.update_connections()  # delivers our history to the newcomer
            if self._renotify_on_join and self.stats.published > 0:
                self.notifier.notify()
        return left

    def peer_counted(self) -> bool:
        return (self.in_service.dynamic_config.number_of_publishers >= 1
                and self.out_service.dynamic_config.number_of_subscribers >= 1)

    def peer_present(self) -> bool:
        """True when a live peer is connected, after removing dead nodes of the services."""
        self.in_service.try_cleanup_dead_nodes()
        self.out_service.try_cleanup_dead_nodes()
        return self.peer_counted()

    def wait(self, timeout_s: float) -> WaitResult:
        """Waits up to ``timeout_s`` for the peer's sample; returns the newest pending one."""
        deadline = time.monotonic() + timeout_s
        # notifications first, then the data: a sample published in between is not missed
        activations = self.listener.try_wait()
        while True:
            left = self._events(activations)
            s = self.take_newest()
            if s is not None:
                return WaitResult("received", s)
            if left and not self.peer_counted():
                self.stats.peer_gone += 1
                return WaitResult("peer_gone")
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                break
            # the listener's timeout is rounded to scheduler ticks (a few ms): fine for Python
            activations = self.listener.timed_wait(iox.Duration.from_secs_f64(remaining))
        # nothing announces a killed peer: clean dead nodes up, then count again
        if self.peer_present():
            self.stats.timeouts += 1
            return WaitResult("timeout")
        self.stats.peer_gone += 1
        return WaitResult("peer_gone")

    def wait_for_peer(self, timeout_s: float) -> bool:
        """Blocks (re-checking every 100 ms) until a peer is present or ``timeout_s`` passed."""
        deadline = time.monotonic() + timeout_s
        while True:
            self._events(self.listener.try_wait())
            if self.peer_present():
                self._events([], joined=True)
                return True
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return False
            self._events(self.listener.timed_wait(iox.Duration.from_secs_f64(min(remaining, 0.1))))

    def close(self) -> None:
        """Removes the ports (data ports first, the notifier last, then the node)."""
        for name in ("publisher", "subscriber", "listener", "notifier"):
            port = self.__dict__.pop(name, None)
            if port is not None:
                port.delete()
        for name in ("out_service", "in_service", "_out_ready", "_in_ready", "node"):
            self.__dict__.pop(name, None)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class PlantLink(_Link):
    """The plant's side: publishes :class:`StateSample`, receives :class:`TorqueSample`."""

    def __init__(self, prefix: str = c.DEFAULT_PREFIX, root: Optional[str] = None):
        n = c.service_names(prefix)
        super().__init__("plant", prefix, root, n["state"], c.StateSample, c.STATE_HISTORY,
                         n["torque"], c.TorqueSample, c.TORQUE_HISTORY, n["state_ready"],
                         n["torque_ready"], renotify_on_join=True)

    def publish_state(self, s) -> int:
        return self.publish(s)

    def wait_torque(self, timeout_s: float) -> WaitResult:
        return self.wait(timeout_s)

    def controller_present(self) -> bool:
        return self.peer_present()

    def wait_for_controller(self, timeout_s: float) -> bool:
        return self.wait_for_peer(timeout_s)


class ControllerLink(_Link):
    """The controller's side: receives :class:`StateSample`, publishes :class:`TorqueSample`."""

    def __init__(self, prefix: str = c.DEFAULT_PREFIX, root: Optional[str] = None):
        n = c.service_names(prefix)
        super().__init__("controller", prefix, root, n["torque"], c.TorqueSample, c.TORQUE_HISTORY,
                         n["state"], c.StateSample, c.STATE_HISTORY, n["torque_ready"],
                         n["state_ready"], renotify_on_join=False)

    def publish_torque(self, t) -> int:
        return self.publish(t)

    def wait_state(self, timeout_s: float) -> WaitResult:
        return self.wait(timeout_s)

    def plant_present(self) -> bool:
        return self.peer_present()

    def wait_for_plant(self, timeout_s: float) -> bool:
        return self.wait_for_peer(timeout_s)


def remove_leftovers(prefix: str, root: Optional[str] = None) -> bool:
    """Removes what a run's processes leave behind once all of them ended: the resources of
    dead (killed) nodes, and the 16-byte "global management" file iceoryx2 0.10 keeps per
    prefix in /dev/shm (as the Rust `IpcConfig::remove_leftovers`). Returns False, keeping that
    file, while any node of the prefix is left (a live one, or a dead one whose resources could
    not be removed). For launchers and tests with one-off
    prefixes; not atomic, so not while a process may be starting on the prefix."""
    cfg = iceoryx2_config(prefix, root)
    for n in iox.Node.list(iox.ServiceType.Ipc, cfg):
        if isinstance(n, iox.NodeState.Dead):
            try:
                # (the 0.10 binding returns None, whatever it did: the list below decides)
                n._0.try_remove_stale_resources()
            except Exception:  # NodeCleanupFailure, e.g. AlreadyCleanedUp
                pass
    # the prefix is free only if no node of it is left, alive or dead
    if iox.Node.list(iox.ServiceType.Ipc, cfg):
        return False
    tag = c.iceoryx2_prefix(prefix)
    for name in os.listdir("/dev/shm"):
        if name.startswith(tag) and name.endswith("global_mgmt"):
            try:
                os.remove(os.path.join("/dev/shm", name))
            except FileNotFoundError:
                pass
    return True
