"""The Rust `plant` with the Python controller example: the loop runs, and the plant's
watchdog catches a Python controller that stalls and one that is killed."""

import signal

from conftest import EXAMPLES, PYTHON, read_json, unique_prefix

WATCHDOG_S = 0.5
# scheduling noise on a loaded 2-core machine (as testkit::DETECT_SLACK_MS)
SLACK_MS = 500.0


def plant_cmd(binaries, prefix, out, *extra):
    return [binaries / "plant", "--prefix", prefix, "--out", out, "--lockstep-watchdog-s", str(WATCHDOG_S), *extra]


def controller_cmd(prefix, table, *extra):
    return [PYTHON, EXAMPLES / "python_controller.py", "--prefix", prefix, "--table", table, "--progress", *extra]


def test_python_controller_drives_the_rust_plant(binaries, procs, table, tmp_path):
    prefix = unique_prefix("pyc")
    plant = procs("plant", plant_cmd(binaries, prefix, tmp_path / "plant"))
    ctl = procs("controller", controller_cmd(prefix, table))
    assert ctl.finish(60) == 0, ctl.describe()
    assert plant.finish(60) == 0, plant.describe()
    s = read_json(tmp_path / "plant" / "summary.json")
    assert s["outcome"] == "completed" and s["answered"] == 200 and s["final_answered"]
    assert s["rejected_torques"] == 0 and s["faults"]["watchdog_trips"] == 0
    assert len(s["faults"]["controller_runs"]) == 1
    # the fixed gain brings the robot onto the circle (from 2.5 m off at the start)
    assert s["final_position_error_m"] < 0.1
    print(f"rust plant <-> python controller round trip (us): {s['round_trip_us']}")


def test_the_plant_watchdog_catches_a_stalled_python_controller(binaries, procs, table, tmp_path):
    prefix = unique_prefix("stall")
    plant = procs("plant", plant_cmd(binaries, prefix, tmp_path / "plant", "--duration", "4"))
    ctl = procs("controller", controller_cmd(prefix, table, "--stall-at-step", "10", "--stall-s", "2"))
    assert ctl.finish(60) == 0, ctl.describe()
    assert plant.finish(60) == 0, plant.describe()
    s = read_json(tmp_path / "plant" / "summary.json")
    f = s["faults"]
    assert s["outcome"] == "completed"
    assert f["watchdog_trips"] == 1 and f["safe_state_exits"] == 1 and not f["in_safe_state_at_end"]
    entry = next(e for e in f["events"] if e["kind"] == "safe_state_entry")
    assert entry["cause"] == "lockstep_timeout" and entry["seq"] == 10
    assert WATCHDOG_S * 1e3 <= f["max_detect_ms"] <= WATCHDOG_S * 1e3 + SLACK_MS
    assert f["safe_state_steps"] >= 1
    # the answer to sample 10 came after the plant had moved on: skipped for a newer one or
    # discarded as stale, never applied
    assert s["stale_torques"] + f["superseded_torques"] >= 1


def test_the_plant_watchdog_catches_a_killed_python_controller(binaries, procs, table, tmp_path):
    # realtime (wall-clock periods of 0.1 s), so the kill lands mid-run: W = 3 periods without
    # a valid torque trip the watchdog
    prefix = unique_prefix("kill")
    plant = procs("plant", plant_cmd(binaries, prefix, tmp_path / "plant", "--mode", "realtime", "--duration", "20",
                                     "--controller-timeout-s", "2"))
    ctl = procs("controller", controller_cmd(prefix, table))
    assert ctl.wait_for_output("step 10\n", 30), ctl.describe()
    ctl.p.send_signal(signal.SIGKILL)
    ctl.finish(10)
    assert plant.finish(60) == 4, plant.describe()  # 4: the controller was lost
    s = read_json(tmp_path / "plant" / "summary.json")
    f = s["faults"]
    assert s["outcome"] == "controller_lost"
    assert f["watchdog_trips"] == 1 and f["in_safe_state_at_end"]
    assert f["controller_lost"] == 1
    entry = next(e for e in f["events"] if e["kind"] == "safe_state_entry")
    assert entry["cause"] in ("missing_periods", "controller_gone")
    assert 10 <= entry["seq"] < 190
    assert f["max_detect_ms"] <= s["watchdog_periods"] * s["period_s"] * 1e3 + SLACK_MS
