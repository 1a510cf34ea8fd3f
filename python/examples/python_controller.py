#!/usr/bin/env python3
"""A simple controller in Python against the Rust `plant`: a fixed gain F = Y Q^-1 from the
largest ellipsoid of a `controller table` file (its ellipsoid contains the paper's initial
error), u = u_d + F e with e the tracking error in the reference's frame (the `reference-frame`
formulation; on the paper's circle u_d = 0), clipped to ||u|| <= u_max.

    target/release/controller table --out table.json
    target/release/plant --prefix demo --out out/plant &
    python/.venv/bin/python python/examples/python_controller.py --prefix demo --table table.json

Answers every state (the FINAL one with flag FINAL, then exits). --stall-at-step / --stall-s
make it stop answering for a while (a watchdog test).
"""

import argparse
import json
import math
import sys
import time

from labmate_rig import (ControllerLink, StateFlags, TorqueFlags, TorqueSample, Verdict,
                         CONTRACT_VERSION, mono_now_ns, new_run_id, model)


def solve(a, b):
    """x with a x = b (Gaussian elimination with partial pivoting; a is n x n, b a list)."""
    n = len(a)
    m = [list(map(float, a[i])) + [float(b[i])] for i in range(n)]
    for col in range(n):
        p = max(range(col, n), key=lambda r: abs(m[r][col]))
        m[col], m[p] = m[p], m[col]
        for r in range(col + 1, n):
            f = m[r][col] / m[col][col]
            for j in range(col, n + 1):
                m[r][j] -= f * m[col][j]
    x = [0.0] * n
    for i in reversed(range(n)):
        x[i] = (m[i][n] - sum(m[i][j] * x[j] for j in range(i + 1, n))) / m[i][i]
    return x


def gain_from_table(path):
    """F = Y Q^-1 of the table's largest ellipsoid (Q symmetric: row i of F solves Q f = y_i)."""
    with open(path) as f:
        table = json.load(f)
    if table.get("format") != "labmate-ellipsoid-table":
        raise SystemExit(f"--table {path}: not a `controller table` file")
    e = max(table["entries"], key=lambda e: e["scale"])
    return [solve(e["q"], row) for row in e["y"]]


def control(gain, t, z, u_max):
    zd = model.circle_reference(t)
    e = [z[i] - zd[i] for i in range(5)]
    e[2] = model.wrap_angle(e[2])
    s, c = math.sin(zd[2]), math.cos(zd[2])
    em = [c * e[0] + s * e[1], -s * e[0] + c * e[1], e[2], e[3], e[4]]
    u = [sum(f * x for f, x in zip(row, em)) for row in gain]
    n = math.hypot(*u)
    if n > u_max:
        return [v * u_max / n for v in u], True
    return u, False


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--prefix", default="labmate")
    ap.add_argument("--iceoryx2-root", default=None)
    ap.add_argument("--table", required=True, help="a `controller table` JSON file")
    ap.add_argument("--plant-timeout-s", type=float, default=10.0)
    ap.add_argument("--state-timeout-s", type=float, default=2.0)
    ap.add_argument("--stall-at-step", type=int, default=None)
    ap.add_argument("--stall-s", type=float, default=0.0)
    ap.add_argument("--progress", action="store_true", help="print 'step k' after every answer")
    a = ap.parse_args(argv)
    gain = gain_from_table(a.table)
    run_id = new_run_id()
    answered, end = 0, "completed"
    with ControllerLink(a.prefix, a.iceoryx2_root) as link:
        if not link.wait_for_plant(a.plant_timeout_s):
            print("python_controller: no plant", file=sys.stderr)
            return 3
        last_seq = {}
        while True:
            r = link.wait_state(a.state_timeout_s)
            if r.kind != "received":
                end = "plant_lost"
                break
            s, recv = r.sample, mono_now_ns()
            if s.contract_version != CONTRACT_VERSION or s.seq <= last_seq.get(s.plant_run_id, -1):
                continue
            last_seq[s.plant_run_id] = s.seq
            if s.flags & StateFlags.FINAL:
                t = TorqueSample.answering(s, run_id, [0.0, 0.0], Verdict.NO_GAIN, TorqueFlags.FINAL)
                t.recv_mono_ns = recv
                link.publish_torque(t)
                break
            if a.stall_at_step is not None and s.seq == a.stall_at_step:
                time.sleep(a.stall_s)
            z = list(s.z)
            if all(math.isfinite(v) for v in z):
                u, clipped = control(gain, s.plant_time_s, z, model.U_MAX)
                t = TorqueSample.answering(s, run_id, u, Verdict.ON_TIME, TorqueFlags.SATURATED if clipped else 0)
            else:
                t = TorqueSample.answering(s, run_id, [0.0, 0.0], Verdict.BAD_STATE)
            t.recv_mono_ns = recv
            t.step_ns = mono_now_ns() - recv
            link.publish_torque(t)
            answered += 1
            if a.progress:
                print(f"step {s.seq}", flush=True)
    print(json.dumps({"outcome": end, "answered": answered, "controller_run_id": f"{run_id:#018x}"}))
    return 0 if end == "completed" else 4


if __name__ == "__main__":
    sys.exit(main())
