"""Zenoh bus plumbing over real loopback sessions (ports 7420–7426), plus the hand-over buffers."""

import subprocess
import sys
import textwrap
import threading
import time

import numpy as np
import pytest
import zenoh

from oralscan.drivers import bus
from oralscan.drivers import protocol as p
from oralscan.drivers.protocol import ProtocolError

KEYS = p.Keys("oralscan_test")


def _wait(predicate, timeout_s=5.0):
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.005)
    return True


@pytest.fixture
def pair(request):
    port = request.param if hasattr(request, "param") else 7421
    a = bus.open_session(listen=[bus.endpoint(port)])
    b = bus.open_session(connect=[bus.endpoint(port)])
    try:
        assert bus.wait_for_peers(b, 1, 15.0) and bus.wait_for_peers(a, 1, 15.0)
        yield a, b
    finally:
        b.close()
        a.close()


def _publish_until_received(pub, warmup, msgs, ring, timeout_s=15.0):
    """Subscriber declaration propagates asynchronously: resend ``warmup`` until it arrives, then
    send ``msgs``; returns what arrived, warm-up copies removed."""
    assert _wait(lambda: (pub.put(warmup), len(ring) > 0)[1], timeout_s)
    warm = p.encode(pub.typename, warmup)
    for m in msgs:
        pub.put(m)
    got = []
    assert _wait(lambda: (got.extend(r for r in ring.drain() if r.payload != warm), len(got) >= len(msgs))[1],
                 timeout_s)
    return got


def test_two_sessions_exchange_joint_states(pair):
    a, b = pair
    ring = bus.RingBuffer(100)
    bus.subscribe(a, KEYS.joint_states, p.JOINT_STATE, ring.put)
    # block: every one of the 20 must arrive, even when a loaded host lets the send queue fill
    # (the default DROP would rightly shed samples then)
    pub = bus.Publisher(b, KEYS.joint_states, p.JOINT_STATE, block=True)
    rng = np.random.default_rng(0)
    sent = [p.joint_state(1000 + i, rng.uniform(-1, 1, 7), rng.uniform(-1, 1, 7)) for i in range(20)]
    got = _publish_until_received(pub, p.joint_state(1, np.zeros(7), np.zeros(7)), sent, ring)
    assert [r.key for r in got] == [KEYS.joint_states] * 20
    assert all(r.schema == p.JOINT_STATE for r in got)
    for msg, rec in zip(sent, got):
        assert rec.payload == p.encode(p.JOINT_STATE, msg)
        stamp, q, dq = p.joint_state_arrays(rec.decode())
        assert stamp == p.stamp_ns(msg) and np.array_equal(q, msg.position) and np.array_equal(dq, msg.velocity)


def test_wrong_schema_on_the_wire_is_refused(pair):
    a, b = pair
    slot = bus.LatestSlot()
    bus.subscribe(a, KEYS.joint_states, p.JOINT_STATE, slot.put)
    payload = p.encode(p.JOINT_STATE, p.joint_state(1, np.zeros(7), np.zeros(7)))
    for encoding in (bus.encoding_for(p.IMAGE), zenoh.Encoding.ZENOH_BYTES):
        seq = slot.seq
        assert _wait(lambda: (b.put(KEYS.joint_states, payload, encoding=encoding), slot.seq > seq)[1])
        _, rec = slot.get()
        with pytest.raises(ProtocolError, match="schema"):
            rec.decode()


def test_liveliness_appears_and_disappears():
    port = 7422
    with bus.open_session(listen=[bus.endpoint(port)]) as a:
        changes = []
        watcher = bus.LivelinessWatcher(a, KEYS, on_change=lambda n, up: changes.append((n, up)))
        with bus.open_session(connect=[bus.endpoint(port)]) as b:
            token = bus.declare_alive(b, KEYS, "scanner_driver")
            assert watcher.wait("scanner_driver", True, 5.0)
            assert watcher.nodes() == {"scanner_driver"}
            token.undeclare()
            assert watcher.wait("scanner_driver", False, 5.0)
            assert watcher.lost_count("scanner_driver") == 1
            token = bus.declare_alive(b, KEYS, "scanner_driver")  # dropping a token undeclares it
            assert watcher.wait("scanner_driver", True, 5.0)
        # the holder's session closed: its token goes with it
        assert watcher.wait("scanner_driver", False, 5.0)
        assert watcher.lost_count("scanner_driver") == 2
        assert changes == [("scanner_driver", True), ("scanner_driver", False)] * 2
        # a watcher declared later sees tokens that already exist (history)
        token = bus.declare_alive(a, KEYS, "runtime")
        late = bus.LivelinessWatcher(a, KEYS)
        assert late.wait("runtime", True, 5.0)
        late.close()
        watcher.close()
        token.undeclare()


def test_query_reply_round_trip():
    port = 7423
    with bus.open_session(listen=[bus.endpoint(port)]) as a, \
            bus.open_session(connect=[bus.endpoint(port)]) as b:
        assert bus.wait_for_peers(b)
        requests = []

        def on_query(query):
            requests.append(p.decode(p.STRING, query.payload.to_bytes(),
                                     p.schema_from_encoding(query.encoding)).data)
            bus.reply(query, KEYS.status_query, p.RUNTIME_STATUS, p.make(p.RUNTIME_STATUS, state=2, step_index=5))

        a.declare_queryable(KEYS.status_query, on_query)
        a.declare_queryable(KEYS.reset, lambda q: q.reply_err(b"fault still present"))
        assert _wait(lambda: len(bus.request(b, KEYS.status_query, p.RUNTIME_STATUS,
                                             p.make(p.STRING, data="{}"), timeout_s=0.5)) == 1)
        replies = bus.request(b, KEYS.status_query, p.RUNTIME_STATUS, p.make(p.STRING, data='{"x": 1}'))
        assert [(r.state, r.step_index) for r in replies] == [(2, 5)]
        assert requests[-1] == '{"x": 1}'
        with pytest.raises(ProtocolError, match="fault still present"):
            bus.request(b, KEYS.reset, p.RUNTIME_STATUS)


def test_process_exits_after_sessions_close(tmp_path):
    """Two sessions in a fresh interpreter exchange a JointState and the process exits (no hang)."""
    script = textwrap.dedent(f"""
        import time, numpy as np
        from oralscan.drivers import bus, protocol as p
        keys = p.Keys("oralscan_exit")
        with bus.open_session(listen=[bus.endpoint(7424)]) as a, \\
                bus.open_session(connect=[bus.endpoint(7424)]) as b:
            slot = bus.LatestSlot()
            bus.subscribe(a, keys.joint_states, p.JOINT_STATE, slot.put)
            pub = bus.Publisher(b, keys.joint_states, p.JOINT_STATE)
            bus.declare_alive(b, keys, "x")
            deadline = time.monotonic() + 10
            while slot.seq == 0 and time.monotonic() < deadline:
                pub.put(p.joint_state(7, np.ones(7), np.zeros(7)))
                time.sleep(0.01)
            print("received", p.joint_state_arrays(slot.get()[1].decode())[0])
    """)
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "received 7" in out.stdout


def test_open_session_rejects_bad_arguments():
    with pytest.raises(ValueError, match="endpoint"):
        bus.open_session(listen=["127.0.0.1:7425"])
    with pytest.raises(ValueError, match="mode"):
        bus.open_session(mode="server")
    with pytest.raises(ValueError, match="port"):
        bus.endpoint(70000)


def test_ring_buffer_drops_oldest_and_counts():
    notified = []
    ring = bus.RingBuffer(3, notify=lambda: notified.append(1))
    for i in range(5):
        ring.put(i)
    assert ring.dropped == 2 and ring.received == 5 and len(notified) == 5
    assert ring.drain() == [2, 3, 4] and ring.pop() is None
    with pytest.raises(ValueError):
        bus.RingBuffer(0)


def test_buffers_are_thread_safe():
    ring = bus.RingBuffer(50)
    slot = bus.LatestSlot()
    per_thread = 5000

    def produce(tid):
        for i in range(per_thread):
            ring.put((tid, i))
            slot.put((tid, i))

    consumed = []
    stop = threading.Event()

    def consume():
        while not stop.is_set() or len(ring):
            consumed.extend(ring.drain())

    threads = [threading.Thread(target=produce, args=(t,)) for t in range(4)]
    consumer = threading.Thread(target=consume)
    consumer.start()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    stop.set()
    consumer.join()
    assert ring.received == 4 * per_thread
    assert len(consumed) + ring.dropped == 4 * per_thread
    for tid in range(4):  # per-producer order survives
        seq = [i for t, i in consumed if t == tid]
        assert seq == sorted(seq)
    assert slot.seq == 4 * per_thread and slot.get_newer(slot.seq) is None
    assert slot.get_newer(0)[1][1] == per_thread - 1
