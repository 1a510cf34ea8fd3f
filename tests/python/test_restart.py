"""`kill -9` of the Python plant: `controller run` reports the plant lost and resumes with a
restarted one (a new plant run id, sequence numbers from 0 again)."""

import signal

from conftest import EXAMPLES, PYTHON, controller_run, read_json, unique_prefix


def test_controller_resumes_with_a_restarted_python_plant(binaries, procs, tmp_path):
    prefix = unique_prefix("rst")
    ctl = procs("controller", controller_run(binaries, prefix, tmp_path / "ctl", "--state-timeout-s", "1",
                                             "--plant-timeout-s", "20"))
    # long enough (600 periods) that the kill lands mid-run
    first = procs("plant1", [PYTHON, EXAMPLES / "python_plant.py", "--prefix", prefix, "--progress", "--duration", "60"])
    assert first.wait_for_output("step 30\n", 60), first.describe()
    first.p.send_signal(signal.SIGKILL)
    first.finish(10)
    assert ctl.wait_for_output("plant lost", 20, stream="stderr"), ctl.describe()
    second = procs("plant2", [PYTHON, EXAMPLES / "python_plant.py", "--prefix", prefix, "--duration", "3",
                              "--out", tmp_path / "plant2.json"])
    assert second.finish(60) == 0, second.describe()
    assert ctl.finish(30) == 0, ctl.describe()
    s = read_json(tmp_path / "ctl" / "summary.json")
    assert s["outcome"] == "completed"
    assert s["faults"]["plant_lost"] == 1
    assert s["faults"]["reconnects"] == 1
    assert s["plant_runs_seen"] == 2
    kinds = [e["kind"] for e in s["faults"]["events"]]
    assert kinds.index("plant_lost") < len(kinds) - 1 - kinds[::-1].index("new_plant_run")
    assert read_json(tmp_path / "plant2.json")["answered"] == 30
    assert s["answered"] >= 31 + 30
