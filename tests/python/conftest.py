"""Helpers of the Python process tests: the release binaries (built once per session), unique
iceoryx2 prefixes, processes that are always ended (only the ones a test started)."""

import itertools
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
EXAMPLES = ROOT / "python" / "examples"
PYTHON = sys.executable
U_MAX = 4.0
_counter = itertools.count()
# prefixes handed out during the current test (their iceoryx2 leftovers go at its end)
_prefixes = []


def bin_dir() -> Path:
    target = Path(os.environ.get("CARGO_TARGET_DIR", ROOT / "target"))
    return (target if target.is_absolute() else ROOT / target) / "release"


def unique_prefix(tag: str) -> str:
    """A prefix no other test or run uses: tag, pid, a counter, nanoseconds."""
    prefix = f"py{tag}{os.getpid()}x{next(_counter)}x{time.time_ns() % 1_000_000_000}"
    _prefixes.append(prefix)
    return prefix


class Proc:
    """A child process with its output in files; killed at teardown if still running."""

    def __init__(self, name, args, workdir: Path):
        self.name = name
        self.out_path = workdir / f"{name}.stdout"
        self.err_path = workdir / f"{name}.stderr"
        self._out = open(self.out_path, "wb")
        self._err = open(self.err_path, "wb")
        self.p = subprocess.Popen([str(a) for a in args], stdout=self._out, stderr=self._err,
                                  stdin=subprocess.DEVNULL, cwd=ROOT)

    @property
    def pid(self):
        return self.p.pid

    def stdout(self) -> str:
        return self.out_path.read_text(errors="replace")

    def stderr(self) -> str:
        return self.err_path.read_text(errors="replace")

    def wait_for_output(self, text: str, timeout_s: float, stream="stdout") -> bool:
        """Polls the output file until it contains ``text`` (or the process ended)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if text in (self.stdout() if stream == "stdout" else self.stderr()):
                return True
            if self.p.poll() is not None:
                return text in (self.stdout() if stream == "stdout" else self.stderr())
            time.sleep(0.02)
        return False

    def finish(self, timeout_s: float = 120.0) -> int:
        try:
            rc = self.p.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.kill()
            raise AssertionError(f"{self.name} did not end within {timeout_s} s:\n{self.stderr()[-3000:]}")
        self._out.close()
        self._err.close()
        return rc

    def kill(self):
        if self.p.poll() is None:
            self.p.send_signal(signal.SIGKILL)
            self.p.wait()

    def describe(self) -> str:
        return f"--- {self.name} stdout:\n{self.stdout()[-3000:]}\n--- {self.name} stderr:\n{self.stderr()[-3000:]}"


@pytest.fixture(scope="session")
def binaries():
    """Builds the release binaries once; returns their directory.

    The very build `testkit::build_once` makes under the README's test command (the bridge's
    `zenoh` feature included): after the Rust tests it finds everything built. Another package
    or feature set here would recompile much of the workspace (about two minutes)."""
    cargo = os.environ.get("CARGO", "cargo")
    out = subprocess.run([cargo, "build", "--release", "-p", "controller", "-p", "plant", "-p", "rehearse",
                          "-p", "recorder", "--bin", "controller", "--bin", "plant", "--bin", "rehearse",
                          "--bin", "recorder", "-p", "bridge", "--features", "bridge/zenoh"],
                         cwd=ROOT, capture_output=True, text=True)
    assert out.returncode == 0, f"cargo build failed:\n{out.stderr[-4000:]}"
    return bin_dir()


@pytest.fixture
def procs(tmp_path):
    """Starts processes for one test; any still running at its end is killed."""
    started = []

    def start(name, args):
        p = Proc(name, args, tmp_path)
        started.append(p)
        return p

    yield start
    for p in started:
        p.kill()
    # every process of the test has ended: remove what iceoryx2 leaves per prefix
    from labmate_rig.link import remove_leftovers
    for prefix in _prefixes:
        remove_leftovers(prefix)
    _prefixes.clear()


@pytest.fixture(scope="session")
def table(binaries, tmp_path_factory):
    """A `controller table` file of the paper's scenario (for the Python controller)."""
    path = tmp_path_factory.mktemp("table") / "table.json"
    out = subprocess.run([binaries / "controller", "table", "--out", path], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    return path


def read_json(path: Path):
    with open(path) as f:
        return json.load(f)


def controller_run(binaries, prefix, out, *extra):
    return [binaries / "controller", "run", "--solver", "ipm", "--prefix", prefix, "--out", out, *extra]
