"""A Python plant against `controller run --solver ipm` in lockstep: the paper's scenario is
tracked, and a plant written from docs/contract.md alone (no labmate_rig) does the same."""

import ast
import subprocess

from conftest import EXAMPLES, PYTHON, U_MAX, controller_run, read_json, unique_prefix
from pathlib import Path

SPEC_PLANT = Path(__file__).with_name("spec_plant.py")
SETTLE_BEFORE_S = 12.0


def offline_gamma0(binaries, tmp_path):
    """gamma at step 0 of the Rust single-process run (same solver, nominal plant)."""
    out = tmp_path / "offline"
    r = subprocess.run([binaries / "controller", "offline", "--solver", "ipm", "--duration", "1",
                        "--mass-scale", "1", "--inertia-scale", "1", "--out", out], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    return read_json(out / "summary.json")["cases"][0]["gamma0"]


def check_controller_tracked(summary):
    assert summary["outcome"] == "completed"
    assert summary["mode"] == "lockstep"
    assert summary["answered"] == 200
    tr = summary["tracking"]
    assert tr["settle_time_s"] is not None and tr["settle_time_s"] < SETTLE_BEFORE_S, tr
    assert tr["max_input_norm"] <= U_MAX * (1 + 1e-9)
    assert summary["torques_above_umax"] == 0
    assert summary["faults"]["rejected_samples"] == {k: 0 for k in summary["faults"]["rejected_samples"]}
    return tr


def test_python_plant_tracks_the_paper_scenario(binaries, procs, tmp_path):
    prefix = unique_prefix("plant")
    ctl = procs("controller", controller_run(binaries, prefix, tmp_path / "ctl"))
    plant = procs("plant", [PYTHON, EXAMPLES / "python_plant.py", "--prefix", prefix, "--out", tmp_path / "plant.json"])
    assert plant.finish(120) == 0, plant.describe()
    assert ctl.finish(60) == 0, ctl.describe()
    tr = check_controller_tracked(read_json(tmp_path / "ctl" / "summary.json"))
    p = read_json(tmp_path / "plant.json")
    assert p["answered"] == 200 and p["held"] == 0 and p["stale"] == 0
    assert p["max_input_norm"] <= U_MAX * (1 + 1e-9)
    assert p["settle_time_s"] is not None and p["settle_time_s"] < SETTLE_BEFORE_S
    assert p["final_position_error_m"] < 0.05
    # gamma0 depends only on z(0): the Python plant's first sample must reach the solver intact
    assert abs(tr["gamma0"] - offline_gamma0(binaries, tmp_path)) <= 1e-9
    print(f"python plant round trip (us, with the ipm solve): {p['round_trip_us']}")


def test_a_plant_written_from_the_spec_alone_tracks_the_paper_scenario(binaries, procs, tmp_path):
    tree = ast.parse(SPEC_PLANT.read_text())
    imported = {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    imported |= {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
    assert imported == {"ctypes", "math", "os", "sys", "time", "iceoryx2"}, imported
    prefix = unique_prefix("spec")
    ctl = procs("controller", controller_run(binaries, prefix, tmp_path / "ctl"))
    plant = procs("spec_plant", [PYTHON, SPEC_PLANT, prefix])
    assert plant.finish(120) == 0, plant.describe()
    assert ctl.finish(60) == 0, ctl.describe()
    assert "answered 200" in plant.stdout()
    check_controller_tracked(read_json(tmp_path / "ctl" / "summary.json"))


def test_python_plant_in_realtime_accounts_for_every_period(binaries, procs, tmp_path):
    # wall-clock periods of 25 ms (time scale 4): whatever the machine's load, every period is
    # answered, held or skipped, and the controller answers within its realtime budget
    prefix = unique_prefix("rtp")
    ctl = procs("controller", controller_run(binaries, prefix, tmp_path / "ctl"))
    plant = procs("plant", [PYTHON, EXAMPLES / "python_plant.py", "--prefix", prefix, "--mode", "realtime",
                            "--time-scale", "4", "--out", tmp_path / "plant.json"])
    assert plant.finish(120) == 0, plant.describe()
    assert ctl.finish(60) == 0, ctl.describe()
    p = read_json(tmp_path / "plant.json")
    assert p["mode"] == "realtime" and p["outcome"] == "completed"
    assert p["answered"] + p["held"] + p["skipped"] == 200
    assert p["answered"] >= 100, p
    assert p["max_input_norm"] <= U_MAX * (1 + 1e-9)
    s = read_json(tmp_path / "ctl" / "summary.json")
    assert s["mode"] == "realtime" and s["outcome"] == "completed"
    assert s["solve_budget_ms"] is not None
    assert s["torques_above_umax"] == 0
    # the controller answered every sample it got, the plant applied the in-time ones
    assert s["answered"] >= p["answered"]


def test_a_rig_publishing_every_other_period_is_reported_unchecked_by_the_assurance(binaries, procs, tmp_path):
    # no two consecutive sequence numbers: the run-time assurance has no transition to check,
    # raises nothing, and says so (summary and event) instead of staying silent
    prefix = unique_prefix("every2")
    ctl = procs("controller", controller_run(binaries, prefix, tmp_path / "ctl"))
    plant = procs("spec_plant", [PYTHON, SPEC_PLANT, prefix, "20", "2"])
    assert plant.finish(120) == 0, plant.describe()
    assert ctl.finish(60) == 0, ctl.describe()
    assert "answered 100" in plant.stdout()
    s = read_json(tmp_path / "ctl" / "summary.json")
    a = s["tracking"]["assurance"]
    # samples 0, 2, ..., 198 (the final one, 200, is acknowledged, not a control step)
    assert (a["observed_samples"], a["transitions"], a["checked_steps"]) == (100, 0, 0), a
    assert a["unchecked_stretches"] == 1 and a["longest_unchecked_samples"] >= 199, a
    assert a["outside_design_events"] == 0, a
    kinds = [e["kind"] for e in s["faults"]["events"]]
    assert kinds.count("assurance_unchecked") == 1, kinds
    assert "without a transition to check" in ctl.stderr(), ctl.describe()
