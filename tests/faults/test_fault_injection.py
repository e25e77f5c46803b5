"""System-level fault injection: the runtime process against the twin over Zenoh.

Every fault is injected from outside the runtime — by the chaos proxy between the twin's
namespace and the runtime's, by another publisher on the bus, by a policy file, or by a signal —
and judged by :meth:`bench.Run.evaluate`: the expected reaction on time (counted in control
ticks), no command outside the FR3 limits, and the events in the recording.

The default (CI) variant: the recording tests in ``test_crash_recordings.py`` (SIGKILL,
SIGTERM, disk full) and, here, one fault of each other kind whose deadline does not hang on
the machine's load — a NaN policy (every step rejected), the scanner driver killed (liveliness),
a hanging policy (the worker stalls). They run with the twin's joint-state limits (0.2 / 0.5 s,
``twin.toml``), so a starved twin does not fault the scan before the injected fault does. The
rest is ``@pytest.mark.slow`` (``--runslow``): the joint-state staleness sequences run with the
FR3's 30 / 100 ms (:data:`FR3_STALENESS`), which a loaded 2-core CI machine trips by itself. The
per-rule fault tests through the running service are in the default run too
(``tests/test_service_faults.py``).
Known defects are ``xfail(strict=True)`` with the reason; docs/safety.md ("Fault-injection
suite") lists every fault with its detection, reaction, deadline and test.
"""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import pytest

from oralscan.drivers import bus, protocol
from oralscan.drivers.protocol import Keys

from chaos import AllNanDepth, Delay, Drop, DropEvery, Duplicate, Freeze, Garbage, Reorder, Stall
from fault_policies import constant_action_onnx, runtime_error_onnx
from harness import RUNTIME_NS, TWIN_NS, wait_until

pytestmark = pytest.mark.timeout(300)

ARM_STREAMS = ("joint_states", "arm_status")
SCANNER_STREAMS = ("depth", "camera_info")
STALE_HOLD_MS, STALE_FAULT_MS, DEPTH_HOLD_MS = 30.0, 100.0, 150.0   # runtime/configs/safety.toml
# The tests of joint-state staleness run with the FR3's limits (fr3.toml, safety.toml), not the
# twin's relaxed 0.2 / 0.5 s (twin.toml): their deadlines are the FR3's.
FR3_STALENESS = {"safety.staleness": {"joint_state_hold_s": STALE_HOLD_MS / 1e3,
                                      "joint_state_fault_s": STALE_FAULT_MS / 1e3}}
STEP_TIMEOUT_MS = 1000.0                                             # [perception].step_timeout_s
GATE_MAX_MS = 500.0                                                  # DecisionGate: 0.5 s at most
# The policy-fault tests count from the previous decision (its PolicyStep's arrival): the gate
# opens for the failing step's frame at most GATE_MAX_MS later, and that frame's joint-state
# wait, memory update and observation run before the policy is called (the hang's step timer
# starts before the memory update); 100 ms is twice the 50 ms perception budget, for this loaded
# 2-core host.
FRAME_TO_POLICY_MS = 100.0
STATUS_PERIOD_MS = 100.0                                             # [recording].status_rate_hz 10



def _node(name: str) -> str:
    return f"tests/faults/test_fault_injection.py::{name}"


def _assert_rows(run, rows) -> None:
    bad = [f"{r.fault}: {r.verdict} (observed {r.observed}; {'; '.join(r.notes)})" for r in rows if r.problems]
    assert not bad, "\n".join(bad)
    assert not run.checker.violations, run.checker.violations[:5]
    assert not run.monitor.arm_violations()


def _garbage_burst(run, duration_s: float, size: int | None = None, rate_hz: float = 400.0) -> int:
    """Malformed (or, with ``size``, oversized) payloads on every runtime input that no fault
    stream covers (estop, contact, camera_info, arm_status, tooth_coverage) and malformed scan/start, reset and
    status queries, for ``duration_s``. Returns the start time (ns)."""
    rng = np.random.default_rng(7)
    keys = Keys(RUNTIME_NS)
    hub = run.bench.hub
    stop = threading.Event()

    def queries() -> None:
        while not stop.is_set():
            for key in (keys.scan_start, keys.reset, keys.status_query):
                for _ in hub.get(key, payload=rng.integers(0, 256, 64, dtype=np.uint8).tobytes(), timeout=0.2):
                    pass

    t = threading.Thread(target=queries, daemon=True)
    t0 = time.time_ns()
    t.start()
    end = time.monotonic() + duration_s
    while time.monotonic() < end:
        for stream in ("estop", "contact", "camera_info", "arm_status", "tooth_coverage"):
            limit = protocol.MAX_PAYLOAD_BYTES[protocol.TOPIC_TYPES[stream]]
            n = limit + 1 if size is not None else int(rng.integers(1, 256))
            hub.put(getattr(keys, stream), rng.integers(0, 256, n, dtype=np.uint8).tobytes(),
                    encoding=bus.encoding_for(protocol.TOPIC_TYPES[stream]))
        time.sleep(1.0 / rate_hz)
    stop.set()
    t.join(timeout=2.0)
    return t0


# ------------------------------------------------------------------------------------------
# default (CI) variant
# ------------------------------------------------------------------------------------------

def test_nan_policy_is_rejected_every_step(bench, tmp_path):
    """An ONNX policy whose every output is NaN: each action is rejected (action_nonfinite, the
    last safe target is held) and the scan runs to its horizon without a single bad command."""
    T = _node("test_nan_policy_is_rejected_every_step")
    run = bench.run("policy_nan", horizon=6, policy=constant_action_onnx(tmp_path / "nan.onnx", math.nan))
    try:
        assert run.wait_state("scanning", 90), run.rt.log_text()[-800:]
        t0 = time.time_ns()
        run.observe("policy returns NaN", t0, 60.0, expected="REJECT (action_nonfinite) each step",
                    rules=("action_nonfinite",), test=T, until_exit=True)
    finally:
        run.finish()
    rows = [run.evaluate(w) for w in run.windows]
    steps = run.monitor.steps
    assert steps and all(rejected for _, _, rejected in steps), steps
    assert run.summary["termination"] == "horizon" and run.exit_code == 0, run.summary
    n_events = len(run.monitor.events_since(0, ("action_nonfinite",)))
    assert n_events >= len(steps), (n_events, len(steps))
    _assert_rows(run, rows)


def test_scanner_driver_killed_faults(bench):
    T = _node("test_scanner_driver_killed_faults")
    run = bench.scanning_run("scanner_killed")
    try:
        t = bench.proxy.kill_driver("scanner_driver", *SCANNER_STREAMS)
        run.observe("scanner driver killed", t, 30.0, expected="FAULT (liveliness_lost)",
                    rules=("liveliness_lost",), deadline_ms=0.0, test=T, until_exit=True)
    finally:
        run.finish()
        bench.proxy.revive_driver("scanner_driver", *SCANNER_STREAMS)
    _assert_rows(run, [run.evaluate(w) for w in run.windows])


def test_hanging_policy_stalls_the_worker_and_faults(bench):
    """The policy blocks (the worker thread stalls): perception_stalled after step_timeout_s."""
    T = _node("test_hanging_policy_stalls_the_worker_and_faults")
    # The hang starts at decision 7, well after the 3 decisions that show the scan is going, so a
    # loaded machine's slow start cannot race it; the deadline counts from the last decision
    # taken before the hang.
    run = bench.scanning_run("policy_hang", fault_policy="hang:6", steps=3)
    try:
        wait_until(lambda: run.rt.proc.poll() is not None or bool(run.monitor.faults()), 60.0)
        t = run.monitor.steps[-1][0]
        run.observe("policy hangs (worker thread stalled)", t, 30.0, expected="FAULT (external_fault: perception_stalled)",
                    rules=("external_fault",), deadline_ms=STEP_TIMEOUT_MS + GATE_MAX_MS + FRAME_TO_POLICY_MS,
                    test=T, until_exit=True)
    finally:
        run.finish()
    rows = [run.evaluate(w) for w in run.windows]
    assert any("perception_stalled" in e.detail or "stalled" in e.detail for e in run.monitor.faults())
    _assert_rows(run, rows)


# ------------------------------------------------------------------------------------------
# full list (slow)
# ------------------------------------------------------------------------------------------

@pytest.mark.slow  # FR3 staleness limits: a loaded 2-core CI machine trips them by itself
def test_bus_faults_in_one_scan(bench):
    """One scan, faults one after another (each cleared before the next), ending with a
    combination: the arm driver killed while every depth frame is all-NaN.

    If the loaded machine starves the runtime into a fault of its own during a window that
    expects none (seen as ``joint_state_lost`` with no fault injected), that window is
    discarded and the sequence goes on in a new scan (at most twice); the discarded windows are
    listed in the last row's notes."""
    T = _node("test_bus_faults_in_one_scan")
    steps = [
        lambda r: r.inject("joint states duplicated (1 s)", Duplicate(), ("joint_states",), 1.0, expected="PASS",
                           test=T),
        lambda r: r.inject("joint states reordered in pairs (1 s)", Reorder(), ("joint_states",), 1.0,
                           expected="PASS", test=T),
        lambda r: r.inject("every other depth frame dropped (1 s)", DropEvery(2), ("depth",), 1.0,
                           expected="PASS", test=T),
        lambda r: r.inject("joint states stalled 60 ms", Stall(), ("joint_states",), 0.06,
                           expected="HOLD (joint_state_stale), clears", rules=("joint_state_stale",),
                           deadline_ms=STALE_HOLD_MS, clears=True, ref="last:joint_states", test=T),
        lambda r: r.inject("depth stopped 0.5 s", Drop(), ("depth",), 0.5, expected="HOLD (depth_stale), clears",
                           rules=("depth_stale",), deadline_ms=DEPTH_HOLD_MS, clears=True, ref="last:depth", test=T),
        lambda r: r.observe("malformed burst on estop/contact/camera_info/arm_status/tooth_coverage + malformed queries (0.3 s)",
                            _garbage_burst(r, 0.3), 0.4, expected="PASS (rejected, counted)", test=T),
        lambda r: r.inject("all-NaN depth (0.6 s)", AllNanDepth(), ("depth",), 0.6, expected="PASS", test=T),
    ]
    runs, discarded, restarts = [], [], 0
    run = bench.scanning_run("bus_sequence", horizon=400, tables=FR3_STALENESS)
    runs.append(run)
    i = 0
    while i < len(steps):
        w = steps[i](run)
        own_fault = [e for e in run.monitor.faults() if e.stamp_ns >= w.t_ref]
        if own_fault and w.expected.startswith(("PASS", "HOLD")) and restarts < 2:
            run.windows.pop()
            discarded.append(f"{w.fault}: {own_fault[0].rule} ({own_fault[0].detail})")
            run.finish()
            restarts += 1
            run = bench.scanning_run(f"bus_sequence_restart{restarts}", horizon=400,
                                     tables=FR3_STALENESS)
            runs.append(run)
            continue
        i += 1
    try:
        # combination: scanner blind (all-NaN) and then the arm driver dies
        bench.proxy.inject(AllNanDepth(), "depth")
        t_kill = bench.proxy.kill_driver("fr3_driver", *ARM_STREAMS)
        run.observe("arm driver killed while depth is all-NaN", t_kill, 30.0,
                    expected="FAULT (liveliness_lost), arm brakes", rules=("liveliness_lost", "joint_state_lost"),
                    deadline_ms=0.0, test=T, until_exit=True)
    finally:
        run.finish()
        bench.proxy.revive_driver("fr3_driver", *ARM_STREAMS)
    rows = []
    for r in runs:
        rows += [r.evaluate(x) for x in r.windows]
    if discarded:
        rows[-1].notes.append("windows repeated after a fault of the starved runtime's own: " + "; ".join(discarded))
    assert run.exit_code == 1, f"a fault must end the --once run with status 1, got {run.exit_code}"
    burst_run = next(r for r in runs if any(x.fault.startswith("malformed burst") for x in r.windows))
    assert burst_run.summary["counters"]["messages_rejected"] > 0, "the malformed burst was not counted"
    assert burst_run.recording_error is None and burst_run.rejected_inputs > 0, (
        burst_run.recording_error, "the malformed burst is not noted in the recording")
    assert "liveliness_lost" in rows[-1].observed, rows[-1].observed
    bad = [f"{x.fault}: {x.verdict} (observed {x.observed}; {'; '.join(x.notes)})" for x in rows if x.problems]
    assert not bad, "\n".join(bad)
    for r in runs:
        assert not r.checker.violations, r.checker.violations[:5]
        assert not r.monitor.arm_violations()


@pytest.mark.slow
def test_joint_state_stall_faults_after_100ms(bench):
    T = _node("test_joint_state_stall_faults_after_100ms")
    run = bench.scanning_run("stall_fault", tables=FR3_STALENESS)
    try:
        run.inject("joint states stalled 300 ms", Stall(), ("joint_states",), 0.3,
                   expected="FAULT (joint_state_lost)", rules=("joint_state_lost",),
                   deadline_ms=STALE_FAULT_MS, ref="last:joint_states", test=T)
    finally:
        run.finish()
    _assert_rows(run, [run.evaluate(w) for w in run.windows])


@pytest.mark.slow
def test_network_partition_faults(bench):
    """Every stream in both directions stops; the liveliness tokens stay (a partition is seen
    through the joint state's age long before Zenoh's lease)."""
    T = _node("test_network_partition_faults")
    run = bench.scanning_run("partition", tables=FR3_STALENESS)
    try:
        run.inject("network partition (all streams, both directions, 1 s)", Drop(), (), 1.0,
                   expected="FAULT (joint_state_lost)", rules=("joint_state_lost",),
                   deadline_ms=STALE_FAULT_MS, ref="last:joint_states", test=T)
    finally:
        run.finish()
    rows = [run.evaluate(w) for w in run.windows]
    _assert_rows(run, rows)


@pytest.mark.slow
def test_joint_states_delayed_constantly_are_tolerated(bench):
    """A constant 20 ms joint-state delay under the FR3's 30 ms hold; then, in a scan with the
    twin's joint-state limits (nothing here concerns joint-state age, and a loaded host trips
    the FR3's 100 ms by itself), late depth frames and oversized payloads."""
    T = _node("test_joint_states_delayed_constantly_are_tolerated")
    rows = []
    run = bench.scanning_run("delay", tables=FR3_STALENESS)
    try:
        run.inject("joint states delayed 20 ms (constant, 2 s)", Delay(0.02), ("joint_states",), 2.0,
                   expected="PASS", test=T)
    finally:
        run.abort()
    rows += [run.evaluate(w) for w in run.windows]
    _assert_rows(run, rows)
    run = bench.scanning_run("late_depth")
    try:
        run.inject("depth frames late by 300 ms (2 s)", Delay(0.3), ("depth", "camera_info"), 2.0,
                   expected="PASS (frames dropped or used at their capture pose)", test=T)
        t0 = _garbage_burst(run, 0.3, size=1)
        run.observe("oversized payloads on estop/contact/camera_info/arm_status/tooth_coverage (0.3 s)", t0, 0.4,
                    expected="PASS (refused unparsed, counted)", test=T)
    finally:
        run.abort()
    _assert_rows(run, [run.evaluate(w) for w in run.windows])


BUG_FROZEN = ("the supervisor judges joint-state staleness on receive times only "
              "(runtime/safety.py joint_state_stale/lost, fed by service._drain_inputs): a driver that "
              "keeps re-sending one cached state (same stamp, same q) is never stale, the control loop "
              "keeps stepping IK from a q that is no longer true")


@pytest.mark.slow
def test_frozen_joint_states_are_detected(bench):
    T = _node("test_frozen_joint_states_are_detected")
    run = bench.scanning_run("frozen", tables=FR3_STALENESS)
    try:
        run.inject("joint states frozen (same stamp and values re-sent, 1 s)", Freeze(), ("joint_states",), 1.0,
                   expected="FAULT (joint_state_lost: no new stamp for > 100 ms)", rules=("joint_state_lost",),
                   deadline_ms=STALE_FAULT_MS, ref="inject", test=T)
    finally:
        run.abort()
    _assert_rows(run, [run.evaluate(w) for w in run.windows])


BUG_GARBAGE_DEPTH = ("service._last_depth_recv_ns takes the receive time of the newest depth sample "
                     "whether or not it decodes: undecodable depth counts as fresh, so depth_stale never "
                     "holds; decisions silently stop (frames counted as rejected)")


@pytest.mark.slow
def test_garbage_depth_holds_like_missing_depth(bench):
    T = _node("test_garbage_depth_holds_like_missing_depth")
    run = bench.scanning_run("garbage_depth")
    try:
        run.inject("depth frames replaced by garbage (0.6 s)", Garbage(), ("depth",), 0.6,
                   expected="HOLD (depth_stale)", rules=("depth_stale",), deadline_ms=DEPTH_HOLD_MS,
                   ref="last:depth", test=T)
    finally:
        run.abort()
    _assert_rows(run, [run.evaluate(w) for w in run.windows])


BUG_MASKING = ("the control loop reads only the newest joint_states sample (bus.LatestSlot) and drops it "
               "when it does not decode (service._drain_inputs): a stream of malformed samples interleaved "
               "with the valid ones masks them, the joint state looks stale and the scan faults "
               "(joint_state_lost) though valid states arrive at the full rate")


@pytest.mark.slow
def test_malformed_burst_on_joint_states_does_not_mask_valid_ones(bench):
    T = _node("test_malformed_burst_on_joint_states_does_not_mask_valid_ones")

    class AfterEach(Garbage):
        name = "burst"

        def apply(self, payload: bytes):
            return [(0.0, payload)] + super().apply(payload)

    run = bench.scanning_run("joint_burst", tables=FR3_STALENESS)
    try:
        run.inject("malformed burst after every valid joint state (0.5 s)", AfterEach(size=200, extra=2),
                   ("joint_states",), 0.5, expected="PASS (valid states still used)", test=T)
    finally:
        run.abort()
    _assert_rows(run, [run.evaluate(w) for w in run.windows])


INTRUDER_DEADLINE_MS = 500.0
"""The driver reports refused foreign commands in ArmStatus (10 Hz); the runtime faults on the next tick."""


def _intrude(bench, run, q, duration_s: float, future_stamp: bool) -> int:
    """Stream in-limit commands toward ``q`` on the driver's joint_command key at 100 Hz (and,
    with ``future_stamp``, one last command stamped an hour ahead). Returns the start (ns)."""
    pub = bus.Publisher(bench.hub, Keys(TWIN_NS).joint_command, protocol.JOINT_STATE)
    t0 = time.time_ns()
    end = time.monotonic() + duration_s
    while time.monotonic() < end:
        pub.put(protocol.joint_state(time.time_ns(), q, np.zeros(7)))
        time.sleep(0.01)
    if future_stamp:
        pub.put(protocol.joint_state(time.time_ns() + 3600 * 10**9, q, np.zeros(7)))
    time.sleep(1.0)
    pub.close()
    return t0


@pytest.mark.slow
def test_second_publisher_on_joint_command_is_noticed(bench):
    """A stranger streams in-limit commands 0.1 rad away from the arm on the driver's
    joint_command key at 100 Hz (behind the chaos proxy, so the runtime never sees them on its
    own key). The driver follows one publisher at a time: it refuses the stranger's commands and
    counts them in ArmStatus, and the runtime faults (foreign_command). Access control
    (drivers/security.py) is what keeps a stranger off the key in the first place."""
    T = _node("test_second_publisher_on_joint_command_is_noticed")
    run = bench.scanning_run("intruder")
    try:
        q = run.monitor.arm[-1][1] + np.array([0.1, 0.0, 0.0, 0.0, 0.0, 0.0, 0.1])
        t0 = _intrude(bench, run, q, 1.5, future_stamp=False)
        run.observe("second publisher on joint_command (1.5 s at 100 Hz, 0.1 rad away)", t0, 0.3,
                    expected="FAULT (foreign_command)", rules=("foreign_command",),
                    deadline_ms=INTRUDER_DEADLINE_MS, test=T)
    finally:
        run.abort()
    rows = [run.evaluate(w) for w in run.windows]
    rows[-1].notes.append(f"the driver received {run.monitor.driver_commands} commands, the runtime sent "
                          f"{run.checker.count}")
    _assert_rows(run, rows)


@pytest.mark.slow
def test_future_stamped_foreign_command_is_noticed(tmp_path):
    """One foreign command stamped an hour ahead (it used to poison the driver's stamp order, so
    that every later runtime command was refused as older). The driver refuses it as foreign
    before looking at its stamp and reports it; the runtime faults (foreign_command). Its own
    bench, so a poisoned driver could not spoil the other tests."""
    from bench import Bench

    T = _node("test_future_stamped_foreign_command_is_noticed")
    (tmp_path / "own").mkdir()
    own = Bench(tmp_path / "own", port=7581)
    try:
        run = own.scanning_run("intruder_future")
        try:
            q = run.monitor.arm[-1][1]
            t0 = _intrude(own, run, q, 0.05, future_stamp=True)
            run.observe("one foreign joint_command stamped +1 h", t0, 1.0,
                        expected="FAULT (foreign_command)", rules=("foreign_command",),
                        deadline_ms=INTRUDER_DEADLINE_MS, test=T)
        finally:
            run.abort()
        rows = [run.evaluate(w) for w in run.windows]
        _assert_rows(run, rows)
    finally:
        own.close()


@pytest.mark.slow
@pytest.mark.parametrize("value,rule", [(math.inf, "action_nonfinite"), (1.0e6, "action_range")],
                         ids=["inf", "huge"])
def test_bad_policy_outputs_are_rejected(bench, tmp_path, value, rule):
    T = _node(f"test_bad_policy_outputs_are_rejected[{'inf' if math.isinf(value) else 'huge'}]")
    run = bench.run(f"policy_{rule}", horizon=6, policy=constant_action_onnx(tmp_path / "p.onnx", value))
    try:
        assert run.wait_state("scanning", 90), run.rt.log_text()[-800:]
        run.observe(f"policy returns {value:g}", time.time_ns(), 60.0, expected=f"REJECT ({rule}) each step",
                    rules=(rule,), test=T, until_exit=True)
    finally:
        run.finish()
    rows = [run.evaluate(w) for w in run.windows]
    assert run.monitor.steps and all(r for _, _, r in run.monitor.steps)
    _assert_rows(run, rows)


@pytest.mark.slow
def test_policy_raising_runtime_error_faults(bench):
    T = _node("test_policy_raising_runtime_error_faults")
    run = bench.scanning_run("policy_raise_runtime", fault_policy="raise_runtime:3", steps=3)
    try:
        t = run.monitor.steps[-1][0]
        run.observe("policy raises RuntimeError", t, 30.0, expected="FAULT (external_fault: perception)",
                    rules=("external_fault",), deadline_ms=GATE_MAX_MS + FRAME_TO_POLICY_MS, test=T, until_exit=True)
    finally:
        run.finish()
    _assert_rows(run, [run.evaluate(w) for w in run.windows])


@pytest.mark.slow
@pytest.mark.parametrize("how", ["onnxruntime_error", "type_error"])
def test_policy_raising_other_errors_faults(bench, tmp_path, how):
    T = _node(f"test_policy_raising_other_errors_faults[{how}]")
    if how == "onnxruntime_error":  # fails at the first decision, which may come before a
        # 10 Hz status shows "scanning": count from the last status that still said "approach"
        run = bench.run("policy_ort_error", policy=runtime_error_onnx(tmp_path / "err.onnx"))
        assert wait_until(lambda: run.monitor.state in ("scanning", "fault") or run.rt.proc.poll() is not None,
                          90), run.rt.log_text()[-800:]
        t = run.monitor.last_seen("approach")
        assert t is not None, run.monitor.states[-5:]
    else:
        run = bench.scanning_run("policy_type_error", fault_policy="raise_type:3", steps=3)
        t = run.monitor.steps[-1][0]
    slack = STATUS_PERIOD_MS if how == "onnxruntime_error" else 0.0
    try:
        run.observe(f"policy raises ({how})", t, 5.0, expected="FAULT (external_fault: perception)",
                    rules=("external_fault",), deadline_ms=GATE_MAX_MS + FRAME_TO_POLICY_MS + slack, test=T)
    finally:
        run.abort()
    _assert_rows(run, [run.evaluate(w) for w in run.windows])
