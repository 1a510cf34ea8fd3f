#!/usr/bin/env python3
"""A lockstep plant written from docs/contract.md alone, with iceoryx2's own Python bindings
and the standard library: it does not import the project's package (labmate_rig). The paper's
scenario; usage: spec_plant.py PREFIX [DURATION_S [EVERY]]. With EVERY = n it publishes only
every n-th period's state (and the final one), holding the last input over the others, as a
rig driver sampling at a lower rate would. Prints the largest ||u|| applied and the number of
answers; exit 0 when every published sample was answered."""

import ctypes
import math
import os
import sys
import time

import iceoryx2 as iox


class StateSample(ctypes.Structure):
    _fields_ = [("seq", ctypes.c_uint64), ("plant_run_id", ctypes.c_uint64),
                ("plant_time_s", ctypes.c_double), ("send_mono_ns", ctypes.c_uint64),
                ("z", ctypes.c_double * 5), ("flags", ctypes.c_uint32),
                ("contract_version", ctypes.c_uint32)]

    @staticmethod
    def type_name():
        return "labmate::StateSample/v1"


class TorqueSample(ctypes.Structure):
    _fields_ = [("answers_seq", ctypes.c_uint64), ("plant_run_id", ctypes.c_uint64),
                ("controller_run_id", ctypes.c_uint64), ("u", ctypes.c_double * 2),
                ("gamma", ctypes.c_double), ("solve_ns", ctypes.c_uint64),
                ("step_ns", ctypes.c_uint64), ("recv_mono_ns", ctypes.c_uint64),
                ("send_mono_ns", ctypes.c_uint64), ("verdict", ctypes.c_uint32),
                ("flags", ctypes.c_uint32), ("contract_version", ctypes.c_uint32),
                ("_reserved", ctypes.c_uint32)]

    @staticmethod
    def type_name():
        return "labmate::TorqueSample/v1"


LOCKSTEP, FINAL = 1 << 4, 1 << 2
prefix = sys.argv[1]
duration = float(sys.argv[2]) if len(sys.argv) > 2 else 20.0
every = int(sys.argv[3]) if len(sys.argv) > 3 else 1

cfg = iox.config.default()
cfg.global_cfg.prefix = iox.FileName.new(f"lm{len(prefix)}_{prefix}_")
root = f"/tmp/iceoryx2-u{os.geteuid()}/"
os.makedirs(root, mode=0o700, exist_ok=True)
cfg.global_cfg.root_path = iox.Path.new(root)
node = iox.NodeBuilder.new().config(cfg).create(iox.ServiceType.Ipc)


def pubsub(suffix, payload, history):
    return (node.service_builder(iox.ServiceName.new(prefix + suffix)).publish_subscribe(payload)
            .history_size(history).subscriber_max_buffer_size(4).subscriber_max_borrowed_samples(2)
            .enable_safe_overflow(True).max_publishers(1).max_subscribers(4).open_or_create())


def event(suffix):
    return (node.service_builder(iox.ServiceName.new(prefix + suffix)).event()
            .max_notifiers(4).max_listeners(4).notifier_created_event(iox.EventId.new(2))
            .notifier_dropped_event(iox.EventId.new(3)).notifier_dead_event(iox.EventId.new(4))
            .open_or_create())


state = pubsub("/labmate/state", StateSample, 1)
torque = pubsub("/labmate/torque", TorqueSample, 0)
state_ready, torque_ready = event("/labmate/state_ready"), event("/labmate/torque_ready")
subscriber = torque.subscriber_builder().buffer_size(4).create()
listener = torque_ready.listener_builder().create()
publisher = state.publisher_builder().create()
notifier = state_ready.notifier_builder().default_event_id(iox.EventId.new(1)).create()

deadline = time.monotonic() + 10
while not (torque.dynamic_config.number_of_publishers >= 1 and state.dynamic_config.number_of_subscribers >= 1):
    if time.monotonic() > deadline:
        sys.exit("no controller")
    time.sleep(0.05)
publisher.update_connections()

m, inertia, r, half_axle = 80.0, 2.0, 0.075, 0.325
beta, alpha = 1 / (r * m), half_axle / (r * inertia)


def f(z, u):
    return [z[3] * math.cos(z[2]), z[3] * math.sin(z[2]), z[4], beta * u[0], alpha * u[1]]


def rk4(z, u, h):
    k1 = f(z, u)
    k2 = f([a + 0.5 * h * b for a, b in zip(z, k1)], u)
    k3 = f([a + 0.5 * h * b for a, b in zip(z, k2)], u)
    k4 = f([a + h * b for a, b in zip(z, k3)], u)
    return [a + (p + 2 * q + 2 * s + w) * h / 6 for a, p, q, s, w in zip(z, k1, k2, k3, k4)]


run_id = int.from_bytes(os.urandom(8), "little") | 1
z, u, max_u, answered = [4.0, 2.0, -math.pi / 3, 0.0, 0.0], [0.0, 0.0], 0.0, 0
steps = math.ceil(duration / 0.1 - 1e-9)
for k in range(steps + 1):
    if k % every and k != steps:
        for _ in range(10):
            z = rk4(z, u, 0.01)
        continue
    s = StateSample(seq=k, plant_run_id=run_id, plant_time_s=k * 0.1, z=(ctypes.c_double * 5)(*z),
                    flags=LOCKSTEP | (FINAL if k == steps else 0), contract_version=1)
    s.send_mono_ns = time.clock_gettime_ns(time.CLOCK_MONOTONIC)
    publisher.send_copy(s)
    notifier.notify()
    answer, give_up = None, time.monotonic() + 5
    while answer is None and time.monotonic() < give_up:
        listener.timed_wait(iox.Duration.from_millis(100))
        while (sample := subscriber.receive()) is not None:
            t = TorqueSample.from_buffer_copy(sample.payload().contents)
            if t.plant_run_id == run_id and t.answers_seq == k:
                answer = t
    if answer is None:
        sys.exit(f"no answer to sample {k}")
    if k == steps:
        break
    u = [answer.u[0], answer.u[1]]
    assert all(math.isfinite(v) for v in u) and math.hypot(*u) <= 4.0 * (1 + 1e-9), u
    max_u, answered = max(max_u, math.hypot(*u)), answered + 1
    for _ in range(10):
        z = rk4(z, u, 0.01)
print(f"answered {answered} max_u {max_u:.6f}")
