"""Bad state samples sent from Python reach `controller run`, which rejects each before its
solver, answers it as open loop (verdict BAD_STATE) or not at all (repeats), and counts it by
cause in its summary."""

import math

import labmate_rig as lr
from labmate_rig import StateFlags, StateSample, Verdict, TorqueFlags

from conftest import controller_run, read_json, unique_prefix

Z0 = [4.0, 2.0, -math.pi / 3, 0.0, 0.0]


def send(link, s, stamp=True):
    if stamp:
        link.publish_state(s)
    else:
        link.publish_raw(s)


def answer(link, s, timeout_s=5.0):
    """The answer to ``s`` (same seq and run), or None when none comes within timeout_s."""
    while True:
        r = link.wait_torque(timeout_s)
        if r.kind != "received":
            return None
        if r.sample.plant_run_id == s.plant_run_id and r.sample.answers_seq == s.seq:
            return r.sample


def test_bad_samples_are_rejected_and_counted_by_cause(binaries, procs, tmp_path):
    prefix = unique_prefix("bad")
    ctl = procs("controller", controller_run(binaries, prefix, tmp_path / "ctl", "--state-timeout-s", "5"))
    run = lr.new_run_id()
    flags = StateFlags.LOCKSTEP
    with lr.PlantLink(prefix) as link:
        assert link.wait_for_controller(10), ctl.describe()

        def state(seq, z=Z0, **kw):
            s = StateSample.make(run, seq, seq * 0.1, z, flags)
            for k, v in kw.items():
                setattr(s, k, v)
            return s

        good = state(0)
        send(link, good)
        a = answer(link, good)
        assert a is not None and a.verdict == Verdict.ON_TIME and math.isfinite(a.gamma)

        # answered open loop: the previous command (FALLBACK), then from the third rejected
        # state in a row (safety.watchdog_periods) the safe-state command
        bad = [
            state(1, z=[math.nan] + Z0[1:]),           # nan
            state(2, z=[1000.0] + Z0[1:]),             # out_of_range (|x| > max_position_m)
            state(3, contract_version=2),              # contract
            state(4, flags=flags | (1 << 30)),         # contract (unknown flag)
            state(5, plant_time_s=0.1),                # out_of_range: the time went back
            state(6, z=Z0[:2] + [1e18] + Z0[3:]),      # out_of_range: a heading no double resolves
            state(7, plant_time_s=1e9),                # out_of_range: a time far ahead of seq x T
        ]
        for i, s in enumerate(bad):
            send(link, s)
            a = answer(link, s)
            assert a is not None, f"bad sample {s.seq} not answered"
            assert Verdict.cause(a.verdict) == Verdict.BAD_STATE, a.verdict
            if i < 2:
                assert a.verdict & Verdict.FALLBACK and not a.flags & TorqueFlags.SAFE_COMMAND
            else:
                assert a.flags & TorqueFlags.SAFE_COMMAND and not a.verdict & Verdict.FALLBACK
        # stale: send_mono_ns 0, and a stamp 10 s after the arrival (no time of this host's clock)
        for s in (state(8), state(9, send_mono_ns=lr.mono_now_ns() + 10_000_000_000)):
            send(link, s, stamp=False)
            a = answer(link, s)
            assert a is not None and Verdict.cause(a.verdict) == Verdict.BAD_STATE

        good = state(10)
        send(link, good)
        a = answer(link, good)
        assert a is not None and a.verdict == Verdict.ON_TIME
        # not answered at all: a repeat, a step back, a state of another run from this publisher.
        # Each must be read before the next replaces it (newest wins): the controller names the
        # last two on stderr; a repeat it passes over in silence, so that one gets 2 s.
        unanswered = [(state(10), None), (state(3), "not answering state 3"),
                      (StateSample.make(lr.new_run_id(), 11, 1.1, Z0, flags), "ignoring a state of plant run")]
        for s, said in unanswered:
            send(link, s)
            if said is not None:
                assert ctl.wait_for_output(said, 60, stream="stderr"), ctl.describe()
            assert answer(link, s, timeout_s=0.5 if said else 2.0) is None, f"seq {s.seq} was answered"
        final = state(11, flags=flags | StateFlags.FINAL)
        send(link, final)
        a = answer(link, final)
        assert a is not None and a.flags & TorqueFlags.FINAL
    assert ctl.finish(30) == 0, ctl.describe()
    s = read_json(tmp_path / "ctl" / "summary.json")
    assert s["faults"]["rejected_samples"] == {
        "nan": 1, "out_of_range": 4, "sequence": 2, "stale": 2, "contract": 2, "foreign_run": 1}
    assert s["answered"] == 2
    assert s["open_loop_answers"] == 9
    assert s["safe_state_commands"] == 7
    assert s["duplicate_samples"] == 2
    causes = [e["cause"] for e in s["faults"]["events"] if e["kind"] == "state_rejected"]
    assert causes == ["nan", "out_of_range", "contract", "contract", "out_of_range", "out_of_range",
                      "out_of_range", "stale", "stale", "sequence", "sequence", "foreign_run"]
    # the controller names the fields it read (at most once a second: the first rejection)
    err = ctl.stderr()
    assert "state 1 of plant run" in err and "rejected (nan)" in err and "plant_time_s" in err, err
