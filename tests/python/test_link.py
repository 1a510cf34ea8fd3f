"""labmate_rig's links on their own: presence, a peer that leaves cleanly, one that is killed
(`controller run` under kill -9), the role lock."""

import signal
import time

import pytest

import labmate_rig as lr
from labmate_rig import StateFlags, StateSample

from conftest import controller_run, unique_prefix

Z0 = [4.0, 2.0, -1.0471975511965979, 0.0, 0.0]


def test_peer_presence_a_clean_leave_and_the_role_lock():
    prefix = unique_prefix("link")
    with lr.PlantLink(prefix) as plant:
        assert not plant.controller_present()
        assert not plant.wait_for_controller(0.2)
        with pytest.raises(lr.ContractSettingsError, match="taken"):
            lr.PlantLink(prefix)
        ctl = lr.ControllerLink(prefix)
        assert plant.wait_for_controller(5) and ctl.wait_for_plant(5)
        s = StateSample.make(lr.new_run_id(), 0, 0.0, Z0, StateFlags.LOCKSTEP)
        sent = plant.publish_state(s)
        r = ctl.wait_state(5)
        assert r.kind == "received" and r.sample.seq == 0 and r.sample.send_mono_ns == sent
        ctl.publish_torque(lr.TorqueSample.answering(r.sample, 7, [1.0, -1.0]))
        r = plant.wait_torque(5)
        assert r.kind == "received" and list(r.sample.u) == [1.0, -1.0] and r.sample.answers_seq == 0
        # nothing pending: a wait times out while the peer is there
        assert plant.wait_torque(0.05).kind == "timeout"
        ctl.close()
        start = time.monotonic()
        assert plant.wait_torque(5).kind == "peer_gone"
        assert time.monotonic() - start < 1.0, "a clean leave is announced at once (event 3)"
        assert not plant.controller_present()


def test_a_killed_peer_is_reported_gone(binaries, procs, tmp_path):
    prefix = unique_prefix("dead")
    ctl = procs("controller", controller_run(binaries, prefix, tmp_path / "ctl"))
    with lr.PlantLink(prefix) as plant:
        assert plant.wait_for_controller(10), ctl.describe()
        assert plant.controller_present()
        ctl.p.send_signal(signal.SIGKILL)
        ctl.finish(10)
        # nothing announces a kill: a wait that times out runs the dead-node clean-up
        deadline = time.monotonic() + 10
        kinds = []
        while time.monotonic() < deadline:
            kinds.append(plant.wait_torque(0.2).kind)
            if kinds[-1] == "peer_gone":
                break
        assert kinds[-1] == "peer_gone", kinds
        assert not plant.controller_present()


def test_the_leftovers_of_a_killed_process_are_removed(binaries, procs, tmp_path):
    # kill -9 leaves a dead node; once no node is alive, remove_leftovers clears it and the
    # prefix's management file, and nothing of the prefix is left in /dev/shm
    import os
    from labmate_rig.contract import iceoryx2_prefix
    from labmate_rig.link import remove_leftovers
    prefix = unique_prefix("left")
    ctl = procs("controller", controller_run(binaries, prefix, tmp_path / "ctl"))
    with lr.PlantLink(prefix) as plant:
        assert plant.wait_for_controller(10), ctl.describe()
    ctl.p.send_signal(signal.SIGKILL)
    ctl.finish(10)
    tag = iceoryx2_prefix(prefix)
    assert any(n.startswith(tag) for n in os.listdir("/dev/shm")), "the kill left nothing to remove"
    assert remove_leftovers(prefix)
    left = [n for n in os.listdir("/dev/shm") if n.startswith(tag)]
    assert not left, left
