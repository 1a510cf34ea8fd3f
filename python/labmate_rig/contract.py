"""Payloads and constants of contract version 1, equal to shared/include/labmate_contract.h
(checked by tests/python/test_contract.py against the compiled header)."""

import ctypes
import os
import re
import time

__all__ = [
    "CONTRACT_VERSION", "STATE_TYPE_NAME", "TORQUE_TYPE_NAME", "DEFAULT_PREFIX", "MAX_PREFIX_LEN",
    "STATE_SERVICE_SUFFIX", "TORQUE_SERVICE_SUFFIX", "STATE_READY_SERVICE_SUFFIX",
    "TORQUE_READY_SERVICE_SUFFIX", "STATE_HISTORY", "TORQUE_HISTORY", "SUBSCRIBER_BUFFER",
    "SUBSCRIBER_MAX_BORROWED", "MAX_PUBLISHERS", "MAX_SUBSCRIBERS", "SAFE_OVERFLOW",
    "MAX_EVENT_PORTS", "PUBSUB_MAX_NODES", "EVENT_MAX_NODES", "EV_DATA", "EV_PEER_JOINED", "EV_PEER_LEFT", "EV_PEER_DEAD",
    "StateFlags", "TorqueFlags", "Verdict", "StateSample", "TorqueSample",
    "validate_prefix", "iceoryx2_prefix", "service_names", "default_root", "mono_now_ns",
    "new_run_id",
]

CONTRACT_VERSION = 1
STATE_TYPE_NAME = "labmate::StateSample/v1"
TORQUE_TYPE_NAME = "labmate::TorqueSample/v1"
DEFAULT_PREFIX = "labmate"
MAX_PREFIX_LEN = 64

STATE_SERVICE_SUFFIX = "/labmate/state"
TORQUE_SERVICE_SUFFIX = "/labmate/torque"
STATE_READY_SERVICE_SUFFIX = "/labmate/state_ready"
TORQUE_READY_SERVICE_SUFFIX = "/labmate/torque_ready"

# QoS of the four services (docs/contract.md, "Services")
STATE_HISTORY = 1
TORQUE_HISTORY = 0
SUBSCRIBER_BUFFER = 4
SUBSCRIBER_MAX_BORROWED = 2
MAX_PUBLISHERS = 1
MAX_SUBSCRIBERS = 4
SAFE_OVERFLOW = True
MAX_EVENT_PORTS = 4
PUBSUB_MAX_NODES = 20  # iceoryx2 0.10's default, pinned
EVENT_MAX_NODES = 36  # iceoryx2 0.10's default, pinned; the event services have no deadline
EV_DATA = 1
EV_PEER_JOINED = 2
EV_PEER_LEFT = 3
EV_PEER_DEAD = 4


class StateFlags:
    """Bits of ``StateSample.flags``."""
    HOLD_APPLIED = 1 << 0
    SAFE_STATE = 1 << 1
    FINAL = 1 << 2
    OVERRUN = 1 << 3
    LOCKSTEP = 1 << 4
    ABORTED = 1 << 5
    KNOWN = 0x3F


class TorqueFlags:
    """Bits of ``TorqueSample.flags``."""
    FINAL = 1 << 0
    SATURATED = 1 << 1
    RESYNC = 1 << 2
    SAFE_COMMAND = 1 << 3
    KNOWN = 0xF


class Verdict:
    """``TorqueSample.verdict``: a cause in the low byte, plus the FALLBACK bit."""
    ON_TIME = 0
    BUDGET_EXCEEDED = 1
    SOLVER_FAILURE = 2
    INFEASIBLE = 3
    NO_GAIN = 4
    VERIFICATION_FAILED = 5
    BAD_STATE = 6
    MAX_CAUSE = 6
    FALLBACK = 1 << 8
    CAUSE_MASK = 0xFF

    @staticmethod
    def cause(v: int) -> int:
        return v & Verdict.CAUSE_MASK

    @staticmethod
    def is_closed_loop(v: int) -> bool:
        """True unless the answer is open loop (the controller rejected the state)."""
        return Verdict.cause(v) != Verdict.BAD_STATE


class StateSample(ctypes.Structure):
    """One plant measurement (80 bytes, alignment 8). See docs/contract.md."""
    _fields_ = [
        ("seq", ctypes.c_uint64),
        ("plant_run_id", ctypes.c_uint64),
        ("plant_time_s", ctypes.c_double),
        ("send_mono_ns", ctypes.c_uint64),
        ("z", ctypes.c_double * 5),
        ("flags", ctypes.c_uint32),
        ("contract_version", ctypes.c_uint32),
    ]

    @staticmethod
    def type_name() -> str:
        """The iceoryx2 payload type name (iceoryx2's Python bindings call this)."""
        return STATE_TYPE_NAME

    @classmethod
    def make(cls, plant_run_id, seq, plant_time_s, z, flags=0):
        """A sample of this contract version; ``send_mono_ns`` is stamped at publish."""
        return cls(seq=seq, plant_run_id=plant_run_id, plant_time_s=plant_time_s, send_mono_ns=0,
                   z=(ctypes.c_double * 5)(*z), flags=flags, contract_version=CONTRACT_VERSION)


class TorqueSample(ctypes.Structure):
    """The controller's answer to one state (96 bytes, alignment 8). See docs/contract.md."""
    _fields_ = [
        ("answers_seq", ctypes.c_uint64),
        ("plant_run_id", ctypes.c_uint64),
        ("controller_run_id", ctypes.c_uint64),
        ("u", ctypes.c_double * 2),
        ("gamma", ctypes.c_double),
        ("solve_ns", ctypes.c_uint64),
        ("step_ns", ctypes.c_uint64),
        ("recv_mono_ns", ctypes.c_uint64),
        ("send_mono_ns", ctypes.c_uint64),
        ("verdict", ctypes.c_uint32),
        ("flags", ctypes.c_uint32),
        ("contract_version", ctypes.c_uint32),
        ("_reserved", ctypes.c_uint32),
    ]

    @staticmethod
    def type_name() -> str:
        return TORQUE_TYPE_NAME

    @classmethod
    def answering(cls, state, controller_run_id, u, verdict=Verdict.ON_TIME, flags=0):
        """An answer to ``state`` (echoes its seq and run id); gamma NaN, timings 0."""
        return cls(answers_seq=state.seq, plant_run_id=state.plant_run_id,
                   controller_run_id=controller_run_id, u=(ctypes.c_double * 2)(*u),
                   gamma=float("nan"), solve_ns=0, step_ns=0, recv_mono_ns=0, send_mono_ns=0,
                   verdict=verdict, flags=flags, contract_version=CONTRACT_VERSION, _reserved=0)


_PREFIX = re.compile(r"[A-Za-z0-9][A-Za-z0-9_-]*\Z")


def validate_prefix(prefix: str) -> str:
    """1..64 bytes of A-Z a-z 0-9 _ -, starting with a letter or digit; raises ValueError."""
    if not prefix or len(prefix.encode()) > MAX_PREFIX_LEN or not _PREFIX.match(prefix):
        raise ValueError(f"invalid prefix {prefix!r}: 1 to {MAX_PREFIX_LEN} bytes of A-Z a-z 0-9 _ -, "
                         "starting with a letter or a digit")
    return prefix


def iceoryx2_prefix(prefix: str) -> str:
    """iceoryx2's ``global.prefix`` of a run: ``lm<len>_<prefix>_``."""
    validate_prefix(prefix)
    return f"lm{len(prefix.encode())}_{prefix}_"


def service_names(prefix: str) -> dict:
    """The four service names of a run."""
    validate_prefix(prefix)
    return {
        "state": prefix + STATE_SERVICE_SUFFIX,
        "torque": prefix + TORQUE_SERVICE_SUFFIX,
        "state_ready": prefix + STATE_READY_SERVICE_SUFFIX,
        "torque_ready": prefix + TORQUE_READY_SERVICE_SUFFIX,
    }


def default_root() -> str:
    """The default iceoryx2 root of the Rust processes: ``/tmp/iceoryx2-u<euid>``."""
    return f"/tmp/iceoryx2-u{os.geteuid()}"


def mono_now_ns() -> int:
    """CLOCK_MONOTONIC in nanoseconds (Python's monotonic clock on Linux)."""
    return time.clock_gettime_ns(time.CLOCK_MONOTONIC)


def new_run_id() -> int:
    """A random non-zero 64-bit run id."""
    while True:
        v = int.from_bytes(os.urandom(8), "little")
        if v:
            return v
