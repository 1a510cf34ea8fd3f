"""The Python payloads and constants equal the C header; the links refuse services opened with
other settings than the contract's."""

import ctypes
import subprocess

import iceoryx2 as iox
import pytest

import labmate_rig as lr
from labmate_rig import contract
from labmate_rig.link import iceoryx2_config

from conftest import ROOT, unique_prefix


def header_table(tmp_path):
    exe = tmp_path / "layout"
    cc = subprocess.run(["cc", "-std=c11", "-Wall", "-Werror", "-I", ROOT / "shared/include",
                         ROOT / "shared/tests/contract_layout.c", "-o", exe], capture_output=True, text=True)
    assert cc.returncode == 0, cc.stderr
    lines = subprocess.run([exe], capture_output=True, text=True, check=True).stdout.splitlines()
    return dict(line.split(" ", 1) for line in lines)


def python_table():
    t = {}
    for name, cls in (("StateSample", lr.StateSample), ("TorqueSample", lr.TorqueSample)):
        t[f"{name}.size"] = str(ctypes.sizeof(cls))
        t[f"{name}.align"] = str(ctypes.alignment(cls))
        for f, _ in cls._fields_:
            d = getattr(cls, f)
            t[f"{name}.{f}.offset"] = str(d.offset)
            t[f"{name}.{f}.size"] = str(d.size)
    numbers = {
        "CONTRACT_VERSION": contract.CONTRACT_VERSION, "MAX_PREFIX_LEN": contract.MAX_PREFIX_LEN,
        "STATE_HISTORY": contract.STATE_HISTORY, "TORQUE_HISTORY": contract.TORQUE_HISTORY,
        "SUBSCRIBER_BUFFER": contract.SUBSCRIBER_BUFFER,
        "SUBSCRIBER_MAX_BORROWED": contract.SUBSCRIBER_MAX_BORROWED,
        "MAX_PUBLISHERS": contract.MAX_PUBLISHERS, "MAX_SUBSCRIBERS": contract.MAX_SUBSCRIBERS,
        "SAFE_OVERFLOW": int(contract.SAFE_OVERFLOW), "MAX_EVENT_PORTS": contract.MAX_EVENT_PORTS,
        "PUBSUB_MAX_NODES": contract.PUBSUB_MAX_NODES, "EVENT_MAX_NODES": contract.EVENT_MAX_NODES,
        "EV_DATA": contract.EV_DATA, "EV_PEER_JOINED": contract.EV_PEER_JOINED,
        "EV_PEER_LEFT": contract.EV_PEER_LEFT, "EV_PEER_DEAD": contract.EV_PEER_DEAD,
    }
    for group, cls in (("STATE", lr.StateFlags), ("TORQUE", lr.TorqueFlags)):
        for k, v in vars(cls).items():
            if k.isupper():
                numbers[f"{group}_{'FLAGS_KNOWN' if k == 'KNOWN' else k}"] = v
    for k, v in vars(lr.Verdict).items():
        if k.isupper():
            numbers[f"VERDICT_{k}"] = v
    for k, v in numbers.items():
        t[f"LABMATE_{k}"] = str(v)
    for k in ("STATE_TYPE_NAME", "TORQUE_TYPE_NAME", "DEFAULT_PREFIX", "STATE_SERVICE_SUFFIX",
              "TORQUE_SERVICE_SUFFIX", "STATE_READY_SERVICE_SUFFIX", "TORQUE_READY_SERVICE_SUFFIX"):
        t[f"LABMATE_{k}"] = f'"{getattr(contract, k)}"'
    return t


def test_python_payloads_and_constants_equal_the_c_header(tmp_path):
    c, py = header_table(tmp_path), python_table()
    assert sorted(set(c) - set(py)) == [], "in the header, not in labmate_rig"
    assert sorted(set(py) - set(c)) == [], "in labmate_rig, not in the header"
    assert {k: py[k] for k in c if py[k] != c[k]} == {}
    assert lr.iceoryx2_prefix("run-7") == "lm5_run-7_"
    with pytest.raises(ValueError):
        lr.validate_prefix("a/b")


def _foreign_state_service(prefix, **changed):
    """Creates the state service first, with one setting other than the contract's."""
    node = iox.NodeBuilder.new().config(iceoryx2_config(prefix)).create(iox.ServiceType.Ipc)
    b = (node.service_builder(iox.ServiceName.new(prefix + lr.STATE_SERVICE_SUFFIX)).publish_subscribe(lr.StateSample)
         .history_size(changed.get("history", 1)).subscriber_max_buffer_size(4).subscriber_max_borrowed_samples(2)
         .enable_safe_overflow(True).max_publishers(changed.get("publishers", 1)).max_subscribers(4))
    return node, b.create()


@pytest.mark.parametrize("changed,setting", [({"publishers": 2}, "max_publishers"), ({"history": 3}, "history_size")])
def test_links_refuse_services_with_other_settings(changed, setting, binaries, procs, tmp_path):
    prefix = unique_prefix("qos")
    node, service = _foreign_state_service(prefix, **changed)
    with pytest.raises(lr.ContractSettingsError, match=setting):
        lr.PlantLink(prefix)
    # the Rust plant refuses the same service as bad input (exit 2), naming the setting
    p = procs("plant", [binaries / "plant", "--prefix", prefix, "--out", tmp_path / "plant", "--duration", "1"])
    assert p.finish(30) == 2, p.describe()
    assert setting in p.stderr()
    del service, node
