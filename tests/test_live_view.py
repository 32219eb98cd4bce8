"""The live view end to end in one process: a plant's /joint_states and /clock, the
leg_description node (URDF, TF) and the live_view node's Foxglove WebSocket server, read
by a WebSocket client speaking the Foxglove protocol as the Foxglove app does.

The client decodes what it receives with the schema the server advertised (rosbags'
parser and CDR decoder, not the stack's), so a viewer needs nothing but the server.
ROS domain ids 160–164 are this file's.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from rclpy.node import Node
from rclpy.parameter import Parameter
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from leg_description import names
from leg_description.kinematics import JointTree
from leg_description.names import ROBOT_DESCRIPTION
from leg_description.node import LegDescriptionNode
from leg_description.urdf import leg_urdf
from live_view.forwarder import FORWARDED
from live_view.node import LiveViewNode
from recorder.msgdefs import full_definition
from stack_common import contract as c
from stack_common.node_main import make_executor
from stack_common.plant_endpoints import create_plant_publishers
from stack_contract.samples import clock_cdr, joint_state_cdr
from tests.foxglove_client import FoxgloveClient
from tests.ros_helpers import ros_context
from tests.waiting import wait_for

N_SAMPLES = 120
# The channels carry the resolved names (the root namespace here).
JOINT_STATES, CLOCK, DESCRIPTION, TF, TF_STATIC = (c.resolve(t) for t in (
    c.JOINT_STATES, c.CLOCK, ROBOT_DESCRIPTION, names.TF, names.TF_STATIC))


class Spinner:
    """The nodes spin in a thread while the test thread plays plant and Foxglove client."""

    def __init__(self, context, *nodes) -> None:
        self.executor = make_executor(context)
        for node in nodes:
            self.executor.add_node(node)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        while not self._stop.is_set():
            self.executor.spin_once(timeout_sec=0.02)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)


def decoder(channel: dict):
    """A CDR decoder built from the advertised schema alone."""
    assert channel["encoding"] == "cdr" and channel["schemaEncoding"] == "ros2msg"
    store = get_typestore(Stores.EMPTY)
    store.register(get_types_from_msg(channel["schema"], channel["schemaName"]))
    return lambda payload: store.deserialize_cdr(payload, channel["schemaName"])


@pytest.fixture(scope="module")
def live():
    rng = np.random.default_rng(17)
    states = [np.concatenate([rng.uniform([-0.05, 0.9, 0.0], [0.05, 1.8, 1.2]), rng.normal(size=3)])
              for _ in range(N_SAMPLES)]
    with ros_context(160) as context:
        plant = Node("plant_under_test", context=context)
        pub_state, _, pub_clock, _ = create_plant_publishers(plant)
        description = LegDescriptionNode(context=context, parameter_overrides=[
            Parameter("publish_frequency", value=1000.0)])
        view = LiveViewNode(context=context, parameter_overrides=[Parameter("port", value=0),
                                                                  Parameter("max_rate_hz", value=0.0)])
        spinner = Spinner(context, plant, description, view)
        try:
            client = FoxgloveClient(view.url)
            client.subscribe(JOINT_STATES, CLOCK, TF, TF_STATIC, DESCRIPTION)
            # The latched URDF is re-sent on subscribing: once it is here, so are the subscriptions.
            assert client.pump_until(lambda: client.count(DESCRIPTION) >= 1, 10.0)
            assert wait_for(lambda: pub_state.get_subscription_count() == 2)
            published = []
            for k, state in enumerate(states):
                data = joint_state_cdr(k, 1000.0, state, np.zeros(3))
                published.append(data)
                pub_clock.publish(clock_cdr(k, 1000.0))
                pub_state.publish(data)
                assert client.pump_until(lambda k=k: client.count(JOINT_STATES) == k + 1, 10.0), k
            assert client.pump_until(lambda: client.count(TF) >= N_SAMPLES, 10.0)
            # /clock and /joint_states are two subscriptions of the server: the time of the
            # last /clock may follow the last state, so wait for it too.
            last_time = (N_SAMPLES - 1) * 10**6
            assert client.pump_until(lambda: last_time in client.received.times, 10.0)
            late = FoxgloveClient(view.url)  # a viewer that connects mid-trial
            late.subscribe(DESCRIPTION, TF_STATIC)
            late.pump_until(lambda: late.count(DESCRIPTION) and late.count(TF_STATIC), 10.0)
            yield client, late, published, states, view
            client.close()
            late.close()
        finally:
            spinner.stop()
            for node in (plant, description, view):
                node.destroy_node()


def test_every_topic_is_advertised_as_cdr_with_its_ros2msg_schema(live):
    client = live[0]
    for topic in FORWARDED:
        name = "/" + topic.topic.lstrip("/")
        channel = client.received.channels[name]
        assert channel["encoding"] == "cdr"
        assert channel["schemaName"] == topic.type_name
        assert channel["schemaEncoding"] == "ros2msg"
        assert channel["schema"] == full_definition(topic.type_name)


def test_joint_states_arrive_unchanged_and_decode_from_the_advertised_schema(live):
    client, _, published, states, _ = live
    received = client.received.messages[JOINT_STATES]
    assert [payload for _, payload in received] == published  # the CDR bytes, as sent
    decode = decoder(client.received.channels[JOINT_STATES])
    for k, ((log_time, payload), state) in enumerate(zip(received, states, strict=True)):
        msg = decode(payload)
        assert list(msg.name) == list(c.JOINT_NAMES)
        np.testing.assert_array_equal(msg.position, state[:3])
        np.testing.assert_array_equal(msg.velocity, state[3:])
        assert msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec == k * 10**6
        assert log_time == k * 10**6  # logged at the stack's sim time (/clock, sent just before)


def test_server_time_follows_the_clock(live):
    times = live[0].received.times
    assert times == sorted(times) and times[-1] == (N_SAMPLES - 1) * 10**6


def test_the_urdf_arrives_on_robot_description(live):
    client, late, *_ = live
    for viewer in (client, late):
        decode = decoder(viewer.received.channels[DESCRIPTION])
        assert decode(viewer.received.messages[DESCRIPTION][-1][1]).data == leg_urdf()


def test_tf_places_the_leg_at_each_joint_state(live):
    client, _, _, states, _ = live
    decode = decoder(client.received.channels[TF])
    tree = JointTree(leg_urdf())
    by_stamp = {}
    for _, payload in client.received.messages[TF]:
        msg = decode(payload)
        stamp = msg.transforms[0].header.stamp
        by_stamp[stamp.sec * 10**9 + stamp.nanosec] = msg.transforms
    assert sorted(by_stamp) == [k * 10**6 for k in range(N_SAMPLES)]
    for k, state in enumerate(states):
        expected = tree.transforms(state[:3])
        got = by_stamp[k * 10**6]
        assert [(t.header.frame_id, t.child_frame_id) for t in got] == [(e.parent, e.child) for e in expected]
        for t, e in zip(got, expected, strict=True):
            v, r = t.transform.translation, t.transform.rotation
            np.testing.assert_allclose([v.x, v.y, v.z], e.translation, rtol=0, atol=1e-12)
            np.testing.assert_allclose([r.x, r.y, r.z, r.w], e.rotation, rtol=0, atol=1e-12)


def test_static_tf_hangs_the_grf_frame_on_the_tree(live):
    late = live[1]
    msg = decoder(late.received.channels[TF_STATIC])(late.received.messages[TF_STATIC][-1][1])
    frames = {(t.header.frame_id, t.child_frame_id) for t in msg.transforms}
    assert ("base_link", c.GRF_FRAME) in frames and ("shank_link", "foot_sole") in frames


# --- the shipped layout (no ROS) ------------------------------------------------------------

def _plotted_paths(node) -> list[str]:
    if isinstance(node, dict):
        found = [node["value"]] if node.get("panelType") is None and "value" in node else []
        return found + [p for v in node.values() for p in _plotted_paths(v)]
    if isinstance(node, list):
        return [p for v in node for p in _plotted_paths(v)]
    return []


def _field_exists(store, type_name: str, fields: list[str]) -> bool:
    """Walk ``a.b[0].c`` through the message definitions; True if it ends on a number."""
    from rosbags.typesys.store import Nodetype

    for segment in fields:
        name = segment.split("[")[0]
        entries = dict(store.get_msgdef(type_name).fields)
        if name not in entries:
            return False
        kind, detail = entries[name]
        if kind in (Nodetype.SEQUENCE, Nodetype.ARRAY):
            if "[" not in segment:
                return False
            kind, detail = detail[0]
        if kind == Nodetype.NAME:
            type_name = detail
        elif kind == Nodetype.BASE:
            return segment is fields[-1] and detail[0].startswith(("float", "int", "uint"))
    return False


def test_the_shipped_layout_is_generated_and_plots_fields_that_exist():
    import json

    from live_view.layout import layout_json
    from prosthesis_core.data_files import data_file

    text = data_file("foxglove/prosthesis_leg.json").read_text()
    assert text == layout_json()
    paths = _plotted_paths(json.loads(text))
    assert len(paths) == 11
    types = {("/" + t.topic.lstrip("/")): t.type_name for t in FORWARDED}
    for path in paths:
        topic = max((t for t in types if path.startswith(t + ".")), key=len)
        channel = {"schemaName": types[topic], "schema": full_definition(types[topic]),
                   "encoding": "cdr", "schemaEncoding": "ros2msg"}
        store = get_typestore(Stores.EMPTY)
        store.register(get_types_from_msg(channel["schema"], channel["schemaName"]))
        assert _field_exists(store, types[topic], path[len(topic) + 1:].split(".")), path
    layout = json.loads(text)["content"]
    panels = {item["content"].get("panelType") for item in layout["items"]}
    assert "ThreeDee" in panels
    urdf_layer = next(iter(layout["items"][0]["content"]["config"]["layers"].values()))
    assert urdf_layer["sourceType"] == "topic" and urdf_layer["topic"] == DESCRIPTION


def test_with_start_on_clock_the_observers_are_no_readers_before_the_trial_runs():
    """launch.sh's observers must not stand in for a reader any node waits for at start-up:
    they read the streams only once /clock has moved past sample 0's time."""
    with ros_context(162) as context:
        plant = Node("plant_under_test", context=context)
        pub_state, pub_grf, pub_clock, _ = create_plant_publishers(plant)
        start = [Parameter("start_on_clock", value=True)]
        description = LegDescriptionNode(context=context, parameter_overrides=start)
        view = LiveViewNode(context=context, parameter_overrides=[*start, Parameter("port", value=0)])
        spinner = Spinner(context, plant, description, view)
        try:
            assert wait_for(lambda: pub_clock.get_subscription_count() == 2)  # both wait on /clock
            time.sleep(0.5)  # discovery has had time to match anything there is
            assert pub_state.get_subscription_count() == 0 and pub_grf.get_subscription_count() == 0
            pub_clock.publish(clock_cdr(0, 1000.0))  # sample 0: the controller may still wait for readers
            assert wait_for(lambda: view.forwarder.forwarded[CLOCK] == 1)
            time.sleep(0.5)
            assert pub_state.get_subscription_count() == 0 and pub_grf.get_subscription_count() == 0
            pub_clock.publish(clock_cdr(10, 1000.0))  # sample 0 was answered: the trial runs
            assert wait_for(lambda: pub_state.get_subscription_count() == 2
                            and pub_grf.get_subscription_count() == 1)
        finally:
            spinner.stop()
            for node in (plant, description, view):
                node.destroy_node()


def test_by_default_each_stream_is_taken_at_max_rate_the_newest_message_each_time():
    """No Python per message: the reader keeps its newest, a 50 Hz timer takes it."""
    with ros_context(163) as context:
        plant = Node("plant_under_test", context=context)
        pub_state, _, pub_clock, _ = create_plant_publishers(plant)
        view = LiveViewNode(context=context, parameter_overrides=[Parameter("port", value=0),
                                                                  Parameter("max_rate_hz", value=50.0)])
        spinner = Spinner(context, plant, view)
        try:
            client = FoxgloveClient(view.url)
            client.subscribe(JOINT_STATES)
            assert wait_for(lambda: pub_state.get_subscription_count() == 1)
            time.sleep(0.3)
            published = {}
            started = time.monotonic()
            for k in range(1000):  # 1 kHz for about a second
                published[k] = joint_state_cdr(k, 1000.0, np.full(6, k * 1e-3), np.zeros(3))
                pub_clock.publish(clock_cdr(k, 1000.0))
                pub_state.publish(published[k])
                time.sleep(max(0.0, started + (k + 1) * 1e-3 - time.monotonic()))
            elapsed = time.monotonic() - started
            client.pump_until(lambda: False, 0.5)
            got = [payload for _, payload in client.received.messages.get(JOINT_STATES, [])]
            ks = [k for payload in got for k, sent in published.items() if sent == payload]
            assert len(ks) == len(got)  # each one of the published messages, unchanged
            assert ks == sorted(set(ks))  # newer each time
            assert 10 <= len(ks) <= 50 * elapsed + 5, (len(ks), elapsed)
            client.close()
        finally:
            spinner.stop()
            for node in (plant, view):
                node.destroy_node()


def test_in_a_namespace_the_live_view_forwards_that_legs_topics():
    """One live view per leg: its channels are its namespace's topics, its time that leg's clock."""
    with ros_context(164, ["--ros-args", "-r", "__ns:=/leg1"]) as context:
        plant = Node("plant_under_test", context=context)
        pub_state, _, pub_clock, _ = create_plant_publishers(plant)
        view = LiveViewNode(context=context, parameter_overrides=[Parameter("port", value=0),
                                                                  Parameter("max_rate_hz", value=0.0)])
        spinner = Spinner(context, plant, view)
        try:
            assert pub_state.topic_name == "/leg1/joint_states"
            client = FoxgloveClient(view.url)
            expected = {"/leg1/" + t.topic for t in FORWARDED}
            assert client.pump_until(lambda: set(client.received.channels) == expected, 10.0), \
                sorted(client.received.channels)
            client.subscribe("/leg1/joint_states")
            assert wait_for(lambda: pub_state.get_subscription_count() == 1)
            data = joint_state_cdr(5, 1000.0, np.zeros(6), np.zeros(3))

            def forwarded() -> bool:
                # The writer can see the view's reader before that reader knows the writer (the
                # two sides of discovery): one message alone went to nobody once. The same
                # sample again until it is through.
                pub_clock.publish(clock_cdr(5, 1000.0))
                pub_state.publish(data)
                return client.pump_until(lambda: client.count("/leg1/joint_states") >= 1, 0.1)

            assert wait_for(forwarded)
            assert client.received.messages["/leg1/joint_states"][0][1] == data
            assert view.forwarder.time_ns == 5_000_000
            client.close()
        finally:
            spinner.stop()
            for node in (plant, view):
                node.destroy_node()
