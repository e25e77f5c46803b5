"""TF on the keys zenoh-bridge-ros2dds maps to ``/tf`` and ``/tf_static``; ``/tf_static`` latched.

Real Zenoh on loopback (multicast scouting off), sessions closed in ``finally``.
"""

from __future__ import annotations

import threading
import time

import numpy as np

from oralscan.drivers import bus, protocol
from oralscan.drivers.protocol import Keys
from oralscan.runtime.cli import free_port


def _static_msg() -> object:
    T = np.eye(4)
    T[:3, 3] = [0.1, 0.2, 0.3]
    return protocol.tf_message([(1_000, "world", "base", T), (1_000, "flange", "scanner", np.eye(4))])


def test_tf_keys_are_the_bridge_names_of_slash_tf_and_tf_static():
    for ns in ("oralscan", "lab/cell_2"):
        keys = Keys(ns)
        # zenoh-bridge-ros2dds: a ROS topic's key is its name without the leading '/'
        assert keys.tf == "tf" and Keys.topic(keys.tf) == "/tf"
        assert keys.tf_static == "tf_static" and Keys.topic(keys.tf_static) == "/tf_static"
        assert keys.typename(keys.tf_static) == protocol.TF_MESSAGE


def test_static_tf_published_once_reaches_late_joiners():
    port = free_port()
    pub_session = bus.open_session(listen=[bus.endpoint(port)])
    late = None
    latched = None
    adv_sub = None
    try:
        latched = bus.LatchedPublisher(pub_session, "tf_static", protocol.TF_MESSAGE)
        sent = latched.put(_static_msg())
        assert latched.sent == 1
        # a session that joins after the only put
        late = bus.open_session(connect=[bus.endpoint(port)])
        assert bus.wait_for_peers(late, 1, timeout_s=10.0)
        got: list[bus.Received] = []
        deadline = time.monotonic() + 10.0
        while not got and time.monotonic() < deadline:        # the queryable, as a querying bridge
            bus.fetch_latched(late, "tf_static", protocol.TF_MESSAGE, got.append, timeout_s=2.0)
        assert len(got) == 1 and got[0].payload == sent
        items = protocol.tf_transforms(got[0].decode())
        assert [(p, c) for _, p, c, _ in items] == [("world", "base"), ("flange", "scanner")]
        np.testing.assert_allclose(items[0][3][:3, 3], [0.1, 0.2, 0.3])
        # the advanced publisher's cache, as zenoh-bridge-ros2dds's advanced subscriber with history
        history: list[bus.Received] = []
        arrived = threading.Event()

        def on_sample(r: bus.Received) -> None:
            history.append(r)
            arrived.set()
        adv_sub = bus.subscribe_latched(late, "tf_static", protocol.TF_MESSAGE, on_sample)
        assert arrived.wait(10.0)
        assert history[0].payload == sent
    finally:
        if adv_sub is not None:
            adv_sub.undeclare()
        if latched is not None:
            latched.close()
        if late is not None:
            late.close()
        pub_session.close()


def test_a_subscriber_declared_before_the_publisher_connects_still_gets_the_static_tf():
    """The live view's case: it subscribes, then the runtime comes up and publishes once."""
    port = free_port()
    view = bus.open_session(listen=[bus.endpoint(port)])
    runtime = None
    latched = None
    sub = None
    try:
        got: list[bus.Received] = []
        arrived = threading.Event()

        def on_sample(r: bus.Received) -> None:
            got.append(r)
            arrived.set()
        sub = bus.subscribe_latched(view, "tf_static", protocol.TF_MESSAGE, on_sample)
        runtime = bus.open_session(connect=[bus.endpoint(port)])
        latched = bus.LatchedPublisher(runtime, "tf_static", protocol.TF_MESSAGE)
        sent = latched.put(_static_msg())        # perhaps before the sessions have met
        assert arrived.wait(10.0)
        assert got[0].payload == sent
    finally:
        if sub is not None:
            sub.undeclare()
        if latched is not None:
            latched.close()
        if runtime is not None:
            runtime.close()
        view.close()
