# SPDX-License-Identifier: BSD-3-Clause
"""rosbag2 writing and reading: round trip, Jazzy types and metadata, foreign bags, speed."""

from __future__ import annotations

import time

import numpy as np
import pytest
import yaml
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from flexbase_control.bag import BagError, BagWriter, bag_custom_data, read_bag
from flexbase_control.bag.writer import WRITE_BATCH
from flexbase_control.topics import (
    TOPIC_BASE_TRUTH,
    TOPIC_EFFORT_COMMANDS,
    TOPIC_JOINT_STATES,
    TOPIC_MARKER_POSE,
    TOPIC_MOMENTUM,
)

JAZZY = get_typestore(Stores.ROS2_JAZZY)
NAMES = [f"joint{i}" for i in range(1, 8)]
RNG = np.random.default_rng(7)


def _sample_run(path, custom=None, k=40):
    """Write k samples of every contract topic with random content; return what was written."""
    written = {"t": np.arange(k) * 1e-3 + 0.25, "q": RNG.normal(size=(k, 7)), "dq": RNG.normal(size=(k, 7)),
               "tau_js": RNG.normal(size=(k, 7)), "tau": RNG.normal(size=(k, 7)),
               "b": RNG.normal(size=(k, 3)), "db": RNG.normal(size=(k, 3)),
               "p": RNG.normal(size=(k, 3)), "pdot": RNG.normal(size=(k, 3)),
               "pddot": RNG.normal(size=(k, 3)),
               "cov": RNG.normal(size=(k, 6, 6)), "marker": RNG.normal(size=(k, 3))}
    quat = RNG.normal(size=(k, 4))
    written["quat"] = quat / np.linalg.norm(quat, axis=1, keepdims=True)
    with BagWriter(path, custom_data=custom) as bag:
        for i, t in enumerate(written["t"]):
            bag.joint_state(t, NAMES, written["q"][i], written["dq"][i], written["tau_js"][i])
            bag.effort_command(t, written["tau"][i])
            bag.odometry(TOPIC_BASE_TRUTH, t, written["b"][i], written["db"][i],
                         pose_covariance=written["cov"][i], twist_covariance=2 * written["cov"][i])
            bag.odometry(TOPIC_MOMENTUM, t, written["p"][i], written["pdot"][i], angular=written["pddot"][i],
                         child_frame_id="momentum")
            bag.marker_pose(t, written["marker"][i], written["quat"][i])
    return written


def test_round_trip_returns_what_was_written(tmp_path):
    w = _sample_run(tmp_path / "run")
    data = read_bag(tmp_path / "run")
    assert set(data) == {TOPIC_JOINT_STATES, TOPIC_EFFORT_COMMANDS, TOPIC_BASE_TRUTH, TOPIC_MOMENTUM,
                         TOPIC_MARKER_POSE}
    js = data[TOPIC_JOINT_STATES]
    assert js.msgtype == "sensor_msgs/msg/JointState"
    assert list(js["names"]) == NAMES
    np.testing.assert_array_equal(js["position"], w["q"])
    np.testing.assert_array_equal(js["velocity"], w["dq"])
    np.testing.assert_array_equal(js["effort"], w["tau_js"])
    np.testing.assert_array_equal(data[TOPIC_EFFORT_COMMANDS]["data"], w["tau"])
    truth = data[TOPIC_BASE_TRUTH]
    np.testing.assert_array_equal(truth["position"], w["b"])
    np.testing.assert_array_equal(truth["velocity"], w["db"])
    np.testing.assert_array_equal(truth["pose_covariance"], w["cov"])
    np.testing.assert_array_equal(truth["twist_covariance"], 2 * w["cov"])
    np.testing.assert_array_equal(truth["orientation"], np.tile([0, 0, 0, 1.0], (len(w["t"]), 1)))
    assert (truth.frame_id, truth.child_frame_id) == ("world", "base")
    momentum = data[TOPIC_MOMENTUM]
    np.testing.assert_array_equal(momentum["position"], w["p"])
    np.testing.assert_array_equal(momentum["velocity"], w["pdot"])
    np.testing.assert_array_equal(momentum["angular"], w["pddot"])
    assert momentum.child_frame_id == "momentum"
    marker = data[TOPIC_MARKER_POSE]
    np.testing.assert_array_equal(marker["position"], w["marker"])
    np.testing.assert_allclose(marker["orientation"], w["quat"], rtol=0, atol=1e-15)
    for topic in data.values():
        # header stamp and log time are both the simulation time, to the nanosecond
        np.testing.assert_allclose(topic.t_s, w["t"], rtol=0, atol=1e-9)
        np.testing.assert_array_equal(topic.t_s, topic.bag_t_s)


def test_metadata_says_mcap_jazzy_version_custom_data_and_qos(tmp_path):
    custom = {"law": "pa", "b_rest_m": "[-0.0799]"}
    _sample_run(tmp_path / "run", custom=custom, k=3)
    meta = yaml.safe_load((tmp_path / "run" / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["storage_identifier"] == "mcap"
    assert meta["version"] == 9
    assert meta["custom_data"] == custom
    assert bag_custom_data(tmp_path / "run") == custom
    assert meta["message_count"] == 15
    topics = {t["topic_metadata"]["name"]: t for t in meta["topics_with_message_count"]}
    for entry in topics.values():
        meta_t = entry["topic_metadata"]
        # the Jazzy type hash: ros2 bag play on Jazzy checks it against its own message definitions
        assert meta_t["type_description_hash"] == JAZZY.hash_rihs01(meta_t["type"])
        (qos,) = meta_t["offered_qos_profiles"]
        assert (qos["reliability"], qos["history"], qos["depth"], qos["durability"]) == \
               ("best_effort", "keep_last", 1, "volatile")
    assert topics[TOPIC_MOMENTUM]["topic_metadata"]["type"] == "nav_msgs/msg/Odometry"
    assert (tmp_path / "run" / meta["relative_file_paths"][0]).suffix == ".mcap"


def test_anyreader_opens_the_bag_with_its_embedded_jazzy_definitions(tmp_path):
    w = _sample_run(tmp_path / "run", k=5)
    with AnyReader([tmp_path / "run"]) as reader:  # no default typestore: the definitions are in the bag
        conns = {c.topic: c for c in reader.connections}
        for conn in conns.values():
            assert conn.msgdef.data == JAZZY.generate_msgdef(conn.msgtype, ros_version=2)[0]
        got = [reader.deserialize(raw, c.msgtype)
               for c, _, raw in reader.messages(connections=[conns[TOPIC_JOINT_STATES]])]
    assert [m.name for m in got] == [NAMES] * 5
    np.testing.assert_array_equal(np.array([m.position for m in got]), w["q"])
    assert got[2].header.stamp.sec == 0 and got[2].header.stamp.nanosec == 252_000_000


def test_write_serialized_and_topics_registered_lazily(tmp_path):
    msgtype = "diagnostic_msgs/msg/DiagnosticArray"
    types = JAZZY.types
    msg = types[msgtype](header=types["std_msgs/msg/Header"](
        stamp=types["builtin_interfaces/msg/Time"](sec=3, nanosec=5), frame_id=""), status=[])
    with BagWriter(tmp_path / "raw") as bag:
        bag.write_serialized("/diagnostics", msgtype, 3_000_000_005, JAZZY.serialize_cdr(msg, msgtype))
        bag.write_serialized("/diagnostics", msgtype, 4_000_000_000, JAZZY.serialize_cdr(msg, msgtype))
    data = read_bag(tmp_path / "raw")
    assert list(data) == ["/diagnostics"]
    np.testing.assert_allclose(data["/diagnostics"].bag_t_s, [3.000000005, 4.0], rtol=0, atol=1e-12)
    assert data["/diagnostics"].fields == {}


def test_batched_and_raw_messages_all_arrive_in_the_order_written(tmp_path):
    """Typed messages go to rosbags in batches: none may be lost at a batch edge or at close, and a raw
    message written between typed ones must not overtake the typed ones batched before it."""
    msgtype = "diagnostic_msgs/msg/DiagnosticArray"
    types = JAZZY.types
    count = 2 * WRITE_BATCH + WRITE_BATCH // 2
    raw_at = {WRITE_BATCH - 1, WRITE_BATCH, 1700}
    order = []
    with BagWriter(tmp_path / "run") as bag:
        for i in range(count):
            t_s = 1e-3 * i
            bag.joint_state(t_s, NAMES, np.full(7, float(i)), None, None)
            order.append(("joint", i))
            if i in raw_at:
                msg = types[msgtype](header=types["std_msgs/msg/Header"](
                    stamp=types["builtin_interfaces/msg/Time"](sec=0, nanosec=i), frame_id=str(i)), status=[])
                bag.write_serialized("/diagnostics", msgtype, round(t_s * 1e9), JAZZY.serialize_cdr(msg, msgtype))
                order.append(("raw", i))
    with AnyReader([tmp_path / "run"]) as reader:
        got = []
        for conn, _, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            got.append(("raw", int(msg.header.frame_id)) if conn.topic == "/diagnostics"
                       else ("joint", int(msg.position[0])))
    assert got == order
    metadata = yaml.safe_load((tmp_path / "run" / "metadata.yaml").read_text())
    assert metadata["rosbag2_bagfile_information"]["message_count"] == count + len(raw_at)


def test_a_failed_run_writes_no_complete_bag_even_with_messages_batched(tmp_path):
    with pytest.raises(RuntimeError), BagWriter(tmp_path / "run") as bag:
        for i in range(WRITE_BATCH + 10):
            bag.joint_state(1e-3 * i, NAMES, np.zeros(7), None, None)
        raise RuntimeError("the run failed")
    assert not (tmp_path / "run" / "metadata.yaml").exists()


def test_bad_input_is_refused_with_the_parameter_named(tmp_path):
    (tmp_path / "exists").mkdir()
    with pytest.raises(BagError, match="path"):
        BagWriter(tmp_path / "exists")
    with pytest.raises(BagError, match="custom_data"):
        BagWriter(tmp_path / "c", custom_data={"b_rest_m": [0.1]})
    with BagWriter(tmp_path / "b") as bag:
        with pytest.raises(BagError, match="position"):
            bag.joint_state(0.0, NAMES, np.zeros(6), None, None)
        with pytest.raises(BagError, match="t_s"):
            bag.effort_command(-1.0, np.zeros(7))
        with pytest.raises(BagError, match="pose_covariance"):
            bag.odometry(TOPIC_BASE_TRUTH, 0.0, np.zeros(3), np.zeros(3), pose_covariance=np.eye(3))
        with pytest.raises(BagError, match="quaternion_xyzw"):
            bag.marker_pose(0.0, np.zeros(3), (0, 0, 0, 2.0))
        bag.effort_command(0.0, np.zeros(7))
        with pytest.raises(BagError, match="registered as"):
            bag.write_serialized(TOPIC_EFFORT_COMMANDS, "sensor_msgs/msg/JointState", 1, b"")
    with pytest.raises(BagError, match="does not exist"):
        read_bag(tmp_path / "nothing")
    # an exception inside the block leaves no bag that looks complete
    with pytest.raises(RuntimeError), BagWriter(tmp_path / "failed") as bag:
        bag.effort_command(0.0, np.zeros(7))
        raise RuntimeError("run failed")
    assert not (tmp_path / "failed" / "metadata.yaml").exists()


def test_reads_a_foreign_sqlite3_bag_matching_joints_by_name(tmp_path):
    """A bag as ros2 bag record leaves it on a real robot: sqlite3, wall-clock stamps that differ from
    the log times, joints in another order and sometimes an extra gripper joint on /joint_states."""
    JointState = JAZZY.types["sensor_msgs/msg/JointState"]
    Header, Time = JAZZY.types["std_msgs/msg/Header"], JAZZY.types["builtin_interfaces/msg/Time"]
    msgtype = JointState.__msgtype__
    epoch = 1_700_000_000
    order = [6, 5, 4, 3, 2, 1, 0]
    q = RNG.normal(size=(6, 7))
    with Writer(tmp_path / "robot", version=8, storage_plugin=StoragePlugin.SQLITE3) as writer:
        conn = writer.add_connection(TOPIC_JOINT_STATES, msgtype, typestore=JAZZY)
        for i in range(6):
            names = [NAMES[j] for j in order]
            pos = q[i, order]
            if i % 2:
                names, pos = [*names, "gripper"], np.append(pos, 0.04)
            msg = JointState(header=Header(stamp=Time(sec=epoch + i, nanosec=500), frame_id=""),
                             name=names, position=pos, velocity=np.empty(0), effort=np.empty(0))
            writer.write(conn, (epoch + i) * 1_000_000_000 + 2_000_000, JAZZY.serialize_cdr(msg, msgtype))
    js = read_bag(tmp_path / "robot")[TOPIC_JOINT_STATES]
    assert list(js["names"]) == [NAMES[j] for j in order] + ["gripper"]
    by_name = {name: js["position"][:, j] for j, name in enumerate(js["names"])}
    np.testing.assert_array_equal(np.column_stack([by_name[n] for n in NAMES]), q)
    np.testing.assert_array_equal(np.isnan(by_name["gripper"]), [True, False] * 3)
    assert np.isnan(js["velocity"]).all()
    np.testing.assert_allclose(js.t_s - epoch, np.arange(6) + 500e-9, rtol=0, atol=1e-6)
    np.testing.assert_allclose(js.bag_t_s - js.t_s, 2e-3 - 500e-9, rtol=0, atol=1e-6)


def test_reading_60k_joint_states_is_fast(tmp_path):
    n = 60_000  # 20 s at 3 kHz
    q = np.linspace(0.0, 1.0, n)
    with BagWriter(tmp_path / "long") as bag:
        for i in range(n):
            bag.joint_state(i / 3000.0, NAMES, np.full(7, q[i]), np.zeros(7), np.zeros(7))
    start = time.perf_counter()
    js = read_bag(tmp_path / "long", [TOPIC_JOINT_STATES])[TOPIC_JOINT_STATES]
    elapsed = time.perf_counter() - start
    print(f"read {n} joint states in {elapsed:.2f} s")
    assert js["position"].shape == (n, 7)
    np.testing.assert_array_equal(js["position"][:, 3], q)
    assert elapsed < 10.0, f"reading {n} joint states took {elapsed:.1f} s"


def test_patched_templates_serialise_exactly_like_rosbags(tmp_path):
    """The fast writer patches numbers into a serialised template: the bytes must equal rosbags' own."""
    from flexbase_control.bag import BagWriter, jazzy_typestore
    from flexbase_control.bag.messages import FLOAT64_MULTI_ARRAY, JOINT_STATE, ODOMETRY, POSE_STAMPED
    from flexbase_control.topics import TOPIC_EFFORT_COMMANDS, TOPIC_JOINT_STATES, TOPIC_MARKER_POSE

    store = jazzy_typestore()
    types = store.types
    rng = np.random.default_rng(3)
    captured = []
    with BagWriter(tmp_path / "bag") as writer:
        writer._write_raw = lambda topic, msgtype, t_ns, data: captured.append((topic, msgtype, t_ns, data))
        for _ in range(20):
            t = float(rng.uniform(0, 5e4))
            q, dq, tau = rng.normal(size=(3, 7))
            writer.joint_state(t, [f"joint{i}" for i in range(1, 8)], q, dq, tau)
            writer.effort_command(t, tau)
            cov = rng.normal(size=(6, 6))
            writer.odometry("/flexbase/base_state", t, q[:3], dq[:3], angular=tau[:3], pose_covariance=cov,
                            twist_covariance=cov.T, frame_id="world", child_frame_id="base")
            quat = rng.normal(size=4)
            writer.marker_pose(t, q[3:6], quat / np.linalg.norm(quat), log_time_s=t + 0.001)
            t_ns = round(t * 1e9)
            stamp = types["builtin_interfaces/msg/Time"](sec=t_ns // 10**9, nanosec=t_ns % 10**9)
            header = lambda frame, stamp=stamp: types["std_msgs/msg/Header"](stamp=stamp, frame_id=frame)  # noqa: E731
            expected = [
                (TOPIC_JOINT_STATES, JOINT_STATE, types[JOINT_STATE](
                    header=header(""), name=[f"joint{i}" for i in range(1, 8)], position=q, velocity=dq, effort=tau)),
                (TOPIC_EFFORT_COMMANDS, FLOAT64_MULTI_ARRAY, types[FLOAT64_MULTI_ARRAY](
                    layout=types["std_msgs/msg/MultiArrayLayout"](dim=[], data_offset=0), data=tau)),
            ]
            point = types["geometry_msgs/msg/Point"]
            vec = types["geometry_msgs/msg/Vector3"]
            quat_t = types["geometry_msgs/msg/Quaternion"]
            odom = types[ODOMETRY](
                header=header("world"), child_frame_id="base",
                pose=types["geometry_msgs/msg/PoseWithCovariance"](
                    pose=types["geometry_msgs/msg/Pose"](position=point(x=q[0], y=q[1], z=q[2]),
                                                         orientation=quat_t(x=0.0, y=0.0, z=0.0, w=1.0)),
                    covariance=cov.reshape(36)),
                twist=types["geometry_msgs/msg/TwistWithCovariance"](
                    twist=types["geometry_msgs/msg/Twist"](linear=vec(x=dq[0], y=dq[1], z=dq[2]),
                                                           angular=vec(x=tau[0], y=tau[1], z=tau[2])),
                    covariance=cov.T.reshape(36)))
            expected.append(("/flexbase/base_state", ODOMETRY, odom))
            qn = quat / np.linalg.norm(quat)
            pose = types[POSE_STAMPED](header=header("world"), pose=types["geometry_msgs/msg/Pose"](
                position=point(x=q[3], y=q[4], z=q[5]), orientation=quat_t(x=qn[0], y=qn[1], z=qn[2], w=qn[3])))
            expected.append((TOPIC_MARKER_POSE, POSE_STAMPED, pose))
            got = captured[-4:]
            for (topic, msgtype, msg), (g_topic, g_type, _g_ns, g_data) in zip(expected, got, strict=True):
                assert (g_topic, g_type) == (topic, msgtype)
                assert g_data == bytes(store.serialize_cdr(msg, msgtype)), topic
            assert got[-1][2] == round((t + 0.001) * 1e9)  # the marker is logged when it arrived
