#!/usr/bin/env python3
"""A plant in Python (lockstep or realtime): the paper's scenario (LABMATE on the circle,
z(0) = (4, 2, -pi/3, 0, 0), T = 0.1 s) against `controller run`.

    python/.venv/bin/python python/examples/python_plant.py --prefix demo --out plant.json &
    target/release/controller run --prefix demo --solver ipm --out out/ctl

Lockstep (default), each period: publish the state (flag LOCKSTEP), wait for the torque answering it (same seq and
plant run id; stale answers are skipped), check it (contract, finite, ||u|| <= u_max), apply it
for one period (RK4, 10 substeps), or hold the last input when none came. After the last
period the FINAL sample goes out. Writes a JSON summary (round trip, tracking) to --out.

--mode realtime: period k starts at t0 + k T / time_scale; the answer must come by the next
start minus a margin, else the last input is held (HOLD_APPLIED on the next sample); a late
wake-up skips the missed periods (held, not published; OVERRUN on the next sample). After
W = 3 periods in a row without a valid torque the plant applies zero torque and sets
SAFE_STATE until a valid torque comes (a minimal watchdog; the Rust plant's is richer).
"""

import time

import argparse
import json
import math
import sys

from labmate_rig import (PlantLink, StateFlags, StateSample, Verdict, CONTRACT_VERSION,
                         TorqueFlags, mono_now_ns, new_run_id, model)


def percentiles(ns):
    if not ns:
        return None
    s = sorted(ns)
    pick = lambda q: s[min(len(s) - 1, int(q * len(s)))] / 1e3
    return {"n": len(s), "p50": pick(0.5), "p90": pick(0.9), "p99": pick(0.99), "max": s[-1] / 1e3}


def torque_ok(t, u_max):
    """Contract conformance, finite values, the input bound (as the Rust plant checks)."""
    if t.contract_version != CONTRACT_VERSION or t.flags & ~TorqueFlags.KNOWN or t._reserved:
        return "contract"
    if Verdict.cause(t.verdict) > Verdict.MAX_CAUSE or t.verdict & ~(Verdict.CAUSE_MASK | Verdict.FALLBACK):
        return "contract"
    if not all(math.isfinite(v) for v in t.u):
        return "nan"
    if math.hypot(t.u[0], t.u[1]) > u_max * (1 + 1e-9):
        return "out_of_range"
    return None


def await_answer(link, run_id, seq, timeout_s, counts):
    """The answer to (run_id, seq), skipping stale ones, or None after timeout_s."""
    deadline = mono_now_ns() + int(timeout_s * 1e9)
    while True:
        r = link.wait_torque(max(0.0, (deadline - mono_now_ns()) / 1e9))
        if r.kind != "received":
            return r.kind, None
        t = r.sample
        if t.plant_run_id != run_id or t.answers_seq != seq:
            counts["stale"] += 1
            continue
        return "received", t


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--prefix", default="labmate")
    ap.add_argument("--iceoryx2-root", default=None)
    ap.add_argument("--duration", type=float, default=model.DURATION_S)
    ap.add_argument("--mass-scale", type=float, default=1.0)
    ap.add_argument("--inertia-scale", type=float, default=1.0)
    ap.add_argument("--controller-timeout-s", type=float, default=10.0)
    ap.add_argument("--answer-timeout-s", type=float, default=2.0, help="lockstep: longest wait for one answer")
    ap.add_argument("--mode", choices=["lockstep", "realtime"], default="lockstep")
    ap.add_argument("--time-scale", type=float, default=1.0, help="realtime: run this many times faster")
    ap.add_argument("--progress", action="store_true", help="print 'step k' after every period")
    ap.add_argument("--out", default=None, help="JSON summary file")
    a = ap.parse_args(argv)

    steps = max(0, math.ceil(a.duration / model.PERIOD_S - 1e-9))
    realtime = a.mode == "realtime"
    period_ns = int(model.PERIOD_S / a.time_scale * 1e9)
    margin_ns = period_ns // 10
    g = model.gains(a.mass_scale, a.inertia_scale)
    run_id = new_run_id()
    z = list(model.INITIAL_STATE)
    u = [0.0, 0.0]
    counts = {"answered": 0, "held": 0, "stale": 0, "nan": 0, "out_of_range": 0, "contract": 0,
              "open_loop": 0, "skipped": 0, "overruns": 0, "safe_state_periods": 0}
    rtts, max_u, settle, end = [], 0.0, None, "completed"
    missing, safe, pending = 0, False, 0
    base = 0 if realtime else StateFlags.LOCKSTEP

    def advance(k, u_applied):
        nonlocal z, settle
        err = model.position_error(z, k * model.PERIOD_S)
        settle = (k * model.PERIOD_S if settle is None else settle) if err < 0.05 else None
        z = model.integrate_zoh(g, z, u_applied)

    with PlantLink(a.prefix, a.iceoryx2_root) as link:
        if not link.wait_for_controller(a.controller_timeout_s):
            print("python_plant: no controller", file=sys.stderr)
            return 3
        # a present controller may still be setting up its loop (contract.md, 4.3)
        t0 = mono_now_ns() + max(period_ns, 50_000_000)
        k = 0
        while k <= steps:
            final = k == steps
            if realtime and not final:
                start = t0 + k * period_ns
                now = mono_now_ns()
                if now < start:
                    time.sleep((start - now) / 1e9)
                now = mono_now_ns()
                behind = (now - t0) // period_ns
                if behind > k:  # woke up after the next period began: skip, never burst
                    counts["overruns"] += 1
                    while k < min(behind, steps):
                        counts["skipped"] += 1
                        missing += 1
                        advance(k, [0.0, 0.0] if safe else u)
                        k += 1
                    pending |= StateFlags.OVERRUN | StateFlags.HOLD_APPLIED
                    continue
            safe = safe or missing >= 3
            flags = base | pending | (StateFlags.SAFE_STATE if safe else 0) | (StateFlags.FINAL if final else 0)
            sent = link.publish_state(StateSample.make(run_id, k, k * model.PERIOD_S, z, flags))
            if final:
                wait_s = a.controller_timeout_s
            elif realtime:
                wait_s = max(0.0, (t0 + (k + 1) * period_ns - margin_ns - mono_now_ns()) / 1e9)
            else:
                wait_s = a.answer_timeout_s
            kind, t = await_answer(link, run_id, k, wait_s, counts)
            if final:
                break
            why = None if t is None else torque_ok(t, model.U_MAX)
            pending = 0
            if t is not None and why is None and Verdict.is_closed_loop(t.verdict):
                rtts.append(mono_now_ns() - sent)
                u = [t.u[0], t.u[1]]
                counts["answered"] += 1
                max_u = max(max_u, math.hypot(*u))
                missing, safe = 0, False
            else:
                if why:
                    counts[why] += 1
                elif t is not None:
                    counts["open_loop"] += 1
                counts["held"] += 1
                missing += 1
                pending = StateFlags.HOLD_APPLIED
                if kind == "peer_gone":
                    end = "controller_lost"
                    break
            counts["safe_state_periods"] += int(safe)
            advance(k, [0.0, 0.0] if safe else u)
            if a.progress:
                print(f"step {k}", flush=True)
            k += 1
    summary = {"outcome": end, "mode": a.mode, "steps": steps, "plant_run_id": f"{run_id:#018x}", **counts,
               "max_input_norm": max_u, "settle_time_s": settle,
               "final_position_error_m": model.position_error(z, steps * model.PERIOD_S),
               "round_trip_us": percentiles(rtts)}
    text = json.dumps(summary, indent=2)
    if a.out:
        with open(a.out, "w") as f:
            f.write(text + "\n")
    print(text)
    return 0 if end == "completed" else 4


if __name__ == "__main__":
    sys.exit(main())
