"""``oralscan-eval --jobs N`` on Ray: the same rows as the in-process run, progress per decision
step from the Ray workers, a failing episode named in the error, no Ray process left behind, and
the runtime service never importing Ray.

Every run that starts Ray is a subprocess in its own session, killed by process group on a
timeout, so nothing Ray starts can outlive a test or hang it. Asserts behaviour, never timing.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from oralscan.policy_models import eval as ev

TIMEOUT_S = 240.0       # generous bound for a subprocess (Ray start + 2 tiny episodes on a loaded host)

# The subprocess runs the CLI (``main``) with an EvalProgress that also logs every call, in
# arrival order, to calls.json, and writes a line per report (min_interval_s 0).
DRIVER = """
import json, sys
from pathlib import Path
from oralscan.policy_models import eval as ev

calls = []

class Logged(ev.EvalProgress):
    def __init__(self, total, horizon):
        super().__init__(total, horizon, min_interval_s=0.0)
    def on_step(self, index, step, horizon, c_bar):
        calls.append(["step", index, step])
        super().on_step(index, step, horizon, c_bar)
    def on_episode(self, index, note):
        calls.append(["episode", index])
        super().on_episode(index, note)

ev.EvalProgress = Logged
out = Path(sys.argv[1])
rc = ev.main(sys.argv[2:] + ["--out", str(out)])
out.mkdir(parents=True, exist_ok=True)
(out / "calls.json").write_text(json.dumps(calls))
sys.exit(rc)
"""

ARGV = ["--policy", "hold", "--jaws", "held-out", "--episodes", "2", "--horizon", "2",
        "--reference-spacing", "0.002"]

TIMING_KEYS = {"policy_ms_median", "policy_ms_p95", "policy_ms_max", "wall_time_s"}


def _group_gone(pgid: int, within_s: float = 30.0) -> bool:
    """True once no process of group ``pgid`` is left (Ray's own processes share the group)."""
    deadline = time.monotonic() + within_s
    while time.monotonic() < deadline:
        try:
            os.killpg(pgid, 0)
        except ProcessLookupError:
            return True
        time.sleep(0.2)
    return False


def _kill_group(proc: subprocess.Popen) -> None:
    """SIGKILL whatever is left of ``proc``'s process group and reap ``proc``."""
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    proc.wait(timeout=10)


def _run_driver(out: Path, argv: list[str]) -> tuple[int, str, bool]:
    """(exit status, stderr, whether its process group was gone soon after) of the driver."""
    err_path = out.parent / f"{out.name}.err"
    with open(err_path, "w") as err:
        proc = subprocess.Popen([sys.executable, "-c", DRIVER, str(out), *argv], stdin=subprocess.DEVNULL,
                                stdout=subprocess.DEVNULL, stderr=err, start_new_session=True)
    try:
        rc = proc.wait(timeout=TIMEOUT_S)
        gone = _group_gone(proc.pid)
    finally:
        _kill_group(proc)
    return rc, err_path.read_text(), gone


def test_two_ray_workers_give_the_serial_rows_and_report_every_step(tmp_path):
    assert ev.main(ARGV + ["--jobs", "1", "--quiet", "--out", str(tmp_path / "serial")]) == 0
    rc, err, gone = _run_driver(tmp_path / "ray", ARGV + ["--jobs", "2"])
    assert rc == 0, err
    assert gone, "a Ray process outlived oralscan-eval"
    serial = json.loads((tmp_path / "serial" / "report.json").read_text())
    ray = json.loads((tmp_path / "ray" / "report.json").read_text())
    assert ray["jobs"] == 2 and serial["jobs"] == 1
    assert len(ray["episodes"]) == len(serial["episodes"]) == 2
    for a, b in zip(serial["episodes"], ray["episodes"]):
        assert {k: v for k, v in a.items() if k not in TIMING_KEYS} == \
            {k: v for k, v in b.items() if k not in TIMING_KEYS}
    assert ray["aggregate"]["hold"]["avg_cov"] == serial["aggregate"]["hold"]["avg_cov"]
    # every decision step of every episode reached the progress line from its worker, in order,
    # before the episode's row
    calls = [tuple(c) for c in json.loads((tmp_path / "ray" / "calls.json").read_text())]
    steps = {r["episode"]: r["executed_steps"] for r in ray["episodes"]}
    for index in range(2):
        mine = [c for c in calls if c[1] == index]
        assert mine == [("step", index, s) for s in range(1, steps[index] + 1)] + [("episode", index)]
    assert "step 1/2" in err and "2/2 episodes" in err


def test_a_failing_episode_in_a_ray_worker_is_named_and_ray_shuts_down(tmp_path):
    jaws = tmp_path / "jaws"
    jaws.mkdir()
    (jaws / "broken_lower.obj").write_text("not an obj\n")
    rc, err, gone = _run_driver(tmp_path / "ray", ["--policy", "hold", "--jaws", str(jaws), "--episodes", "2",
                                                   "--horizon", "2", "--jobs", "2"])
    assert rc == 1, err
    assert gone, "a Ray process outlived the failed oralscan-eval"
    lines = [line for line in err.splitlines() if line.startswith("oralscan-eval: ")]
    assert len(lines) == 1, err
    assert "of policy 'hold' (jaw broken_lower, noise seed " in lines[0]
    assert lines[0].startswith(("oralscan-eval: episode 0 ", "oralscan-eval: episode 1 "))
    assert "failed in a Ray worker: Teeth3DSError" in lines[0] and "empty mesh" in lines[0]


def test_sigterm_during_a_ray_run_ends_it_and_leaves_no_ray_process(tmp_path):
    err_path = tmp_path / "eval.err"
    with open(err_path, "w") as err:
        proc = subprocess.Popen([sys.executable, "-m", "oralscan.policy_models.eval", "--policy", "hold", "--episodes", "2",
                                 "--horizon", "40", "--reference-spacing", "0.002", "--jobs", "2",
                                 "--out", str(tmp_path / "out")],
                                stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=err, start_new_session=True)
    try:
        deadline = time.monotonic() + TIMEOUT_S
        while "step 1/40" not in err_path.read_text() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.2)
        assert proc.poll() is None, err_path.read_text()
        assert "step 1/40" in err_path.read_text(), "no decision step within the bound"
        os.kill(proc.pid, signal.SIGTERM)            # the command only, as systemd or a shell would
        rc = proc.wait(timeout=120)
        gone = _group_gone(proc.pid)
    finally:
        _kill_group(proc)
    assert rc != 0
    assert gone, "a Ray process outlived the terminated oralscan-eval"
    assert not (tmp_path / "out" / "report.json").exists()


def test_the_runtime_service_never_imports_ray(tmp_path):
    code = ("import sys, json\nimport oralscan.runtime.service, oralscan.runtime.cli\n"
            "print(json.dumps(sorted(m for m in sys.modules if m == 'ray' or m.startswith('ray.'))))")
    out = tmp_path / "modules.json"
    with open(out, "w") as f:
        proc = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.DEVNULL, stdout=f,
                                stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        rc = proc.wait(timeout=120)
    finally:
        _kill_group(proc)
    assert rc == 0
    assert json.loads(out.read_text()) == []
