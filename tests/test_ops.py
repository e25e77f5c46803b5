"""Operations: the programs fail with one clear line, and the twin child never outlives the runtime.

* ``oralscan-ctl`` with nothing listening at its endpoint, or a malformed endpoint: one line on
  stderr naming the endpoint, exit 2, no traceback (the operator's e-stop tool).
* ``oralscan-runtime --robot twin`` whose ``--listen`` port is taken: a line naming the
  endpoint, exit 2, no traceback, and the twin child it had started is gone.
* ``oralscan-runtime --robot twin`` killed with SIGKILL once its twin is up: the twin ends too
  (``--parent-pid``: Linux PR_SET_PDEATHSIG), instead of running on as an orphan.

Every subprocess runs in its own session and is killed by process group when the test ends;
output goes to files, never to pipes a grandchild could hold open.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from oralscan.drivers import bus
from oralscan.drivers.protocol import Keys
from oralscan.runtime import ctl
from oralscan.runtime.cli import free_port

pytestmark = pytest.mark.skipif(sys.platform != "linux", reason="PR_SET_PDEATHSIG and /proc are Linux")


def _own_lines(err: str) -> list[str]:
    """stderr without the interpreter's own start-up noise (a .pth file it cannot process)."""
    out, skipping = [], False
    for line in err.splitlines():
        if line.startswith("Error processing line"):
            skipping = True
        elif skipping and line.startswith("Remainder of file ignored"):
            skipping = False
        elif not skipping and line.strip():
            out.append(line)
    return out


def _group(pgid: int) -> list[tuple[int, str]]:
    """(pid, command line) of every live process in process group ``pgid`` (from /proc)."""
    out = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
            cmd = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue  # it ended while we looked
        if int(fields[2]) == pgid and fields[0] != "Z":
            out.append((int(entry.name), cmd))
    return out


def _wait(pred, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.1)
    return bool(pred())


def _kill_group(proc: subprocess.Popen) -> None:
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    try:
        proc.wait(timeout=10.0)
    except subprocess.TimeoutExpired:
        pass


def _runtime(tmp_path: Path, *extra: str) -> tuple[subprocess.Popen, Path]:
    err = tmp_path / "runtime.err"
    proc = subprocess.Popen(
        [sys.executable, "-m", "oralscan.runtime.cli", "--robot", "twin", "--once", "--quiet",
         "--runs", str(tmp_path / "runs"), *extra],
        stdin=subprocess.DEVNULL, stdout=open(tmp_path / "runtime.out", "w"), stderr=open(err, "w"),
        start_new_session=True)
    return proc, err


# ----------------------------------------------------------------------------- oralscan-ctl

@pytest.mark.parametrize("endpoint", [bus.endpoint(free_port()), "127.0.0.1:7447", "tcp/127.0.0.1:notaport"],
                         ids=["nothing-listens", "no-protocol", "bad-port"])
def test_ctl_names_the_endpoint_and_exits_2_when_it_cannot_reach_the_bus(endpoint, capsys):
    for command in (["status"], ["estop"]):
        rc = ctl.main(["--connect", endpoint, "--timeout", "1", *command])
        err = capsys.readouterr().err
        assert rc == 2
        lines = err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("oralscan-ctl: cannot reach the runtime at ")
        assert endpoint in lines[0] and "Traceback" not in err


# ----------------------------------------------------------------------------- the runtime's twin child

def test_a_taken_listen_port_is_one_line_exit_2_and_leaves_no_twin(tmp_path):
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        endpoint = bus.endpoint(taken.getsockname()[1])
        proc, err = _runtime(tmp_path, "--listen", endpoint)
        try:
            rc = proc.wait(timeout=120.0)
            lines = _own_lines(err.read_text())
            assert rc == 2, lines
            assert not any("Traceback" in line for line in lines), lines
            assert lines and lines[-1].startswith("oralscan-runtime: ") and endpoint in lines[-1], lines
            assert "Address already in use" in lines[-1]
            assert _wait(lambda: not _group(proc.pid), 20.0), f"left behind: {_group(proc.pid)}"
        finally:
            _kill_group(proc)


def test_the_twin_ends_when_the_runtime_is_killed(tmp_path):
    port = free_port()
    proc, err = _runtime(tmp_path, "--listen", bus.endpoint(port))
    probe = None
    try:
        probe = bus.open_session(connect=[bus.endpoint(port)], mode="client") if _wait(
            lambda: proc.poll() is not None or _listening(port), 90.0) and proc.poll() is None else None
        assert probe is not None, f"the runtime did not come up: {_own_lines(err.read_text())}"
        watcher = bus.LivelinessWatcher(probe, Keys())
        try:
            assert watcher.wait("fr3_driver", True, timeout_s=120.0), "the twin's driver did not come up"
        finally:
            watcher.close()
        twins = [pid for pid, cmd in _group(proc.pid) if "oralscan.sim_twin.node" in cmd]
        assert len(twins) == 1, _group(proc.pid)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10.0)
        assert _wait(lambda: not _group(proc.pid), 30.0), f"orphaned: {_group(proc.pid)}"
    finally:
        if probe is not None:
            probe.close()
        _kill_group(proc)


def _listening(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.settimeout(0.2)
        return s.connect_ex(("127.0.0.1", port)) == 0
