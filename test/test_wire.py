# SPDX-License-Identifier: BSD-3-Clause
"""The raw CDR readers and writers of the nodes agree with rclpy's own (de)serialisation."""

from __future__ import annotations

import numpy as np
import pytest
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Odometry
from rclpy.serialization import deserialize_message, serialize_message
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from flexbase_control.ros.common import s_to_stamp
from flexbase_control.ros.wire import (
    Float64ArrayWriter,
    JointStateInput,
    JointStateWire,
    PoseStampedInput,
    WireError,
    read_clock,
    read_float64_array,
    read_odometry,
)

RNG = np.random.default_rng(9)


@pytest.mark.parametrize("frame", ["", "w", "world", "base_link_frame"])
@pytest.mark.parametrize("names", [["joint1"], [f"joint{i}" for i in range(1, 8)], ["a", "bb", "ccc", "dddd"], []])
def test_joint_state_reader(frame, names):
    reader = JointStateWire()
    for velocity_count in (len(names), 0):
        msg = JointState(name=names, position=RNG.normal(size=len(names)).tolist(),
                         velocity=RNG.normal(size=velocity_count).tolist(), effort=RNG.normal(size=len(names)).tolist())
        msg.header.stamp = s_to_stamp(1234.567891)
        msg.header.frame_id = frame
        stamp, got_names, pos, vel, eff = reader.read(serialize_message(msg))
        assert stamp == pytest.approx(1234.567891, abs=1e-9)
        assert got_names == names
        np.testing.assert_array_equal(pos, msg.position)
        np.testing.assert_array_equal(vel, msg.velocity)
        np.testing.assert_array_equal(eff, msg.effort)
    # an input keeps what it read when the same reader reads the next message
    first = JointStateInput(reader, serialize_message(msg))
    other = JointState(name=["x"], position=[1.0], velocity=[2.0])
    other.header.frame_id = "other"
    JointStateInput(reader, serialize_message(other))
    assert (first.frame_id, first.name, first.stamp_s) == (frame, names, stamp)
    np.testing.assert_array_equal(first.position, msg.position)
    np.testing.assert_array_equal(first.velocity, msg.velocity)
    with pytest.raises(WireError):
        JointStateInput(reader, bytes(serialize_message(msg))[:20])


@pytest.mark.parametrize(("frame", "child"), [("world", "base"), ("", ""), ("w", "momentum"), ("odom_frame", "x")])
def test_odometry_reader(frame, child):
    msg = Odometry()
    msg.header.stamp = s_to_stamp(42.000000005)
    msg.header.frame_id, msg.child_frame_id = frame, child
    values = RNG.normal(size=13)
    p, o = msg.pose.pose.position, msg.pose.pose.orientation
    p.x, p.y, p.z, o.x, o.y, o.z, o.w = map(float, values[:7])
    lin, ang = msg.twist.twist.linear, msg.twist.twist.angular
    lin.x, lin.y, lin.z, ang.x, ang.y, ang.z = map(float, values[7:])
    msg.pose.covariance = RNG.normal(size=36).tolist()
    msg.twist.covariance = RNG.normal(size=36).tolist()
    fields = read_odometry(serialize_message(msg))
    assert fields.stamp_s == pytest.approx(42.000000005, abs=1e-12)
    assert (fields.frame_id, fields.child_frame_id) == (frame, child)
    np.testing.assert_array_equal(np.concatenate([fields.position, fields.orientation]), values[:7])
    np.testing.assert_array_equal(np.concatenate([fields.linear, fields.angular]), values[7:])
    np.testing.assert_array_equal(fields.pose_covariance, msg.pose.covariance)
    np.testing.assert_array_equal(fields.twist_covariance, msg.twist.covariance)


def test_pose_stamped_and_clock_readers():
    msg = PoseStamped()
    msg.header.stamp = s_to_stamp(7.25)
    msg.header.frame_id = "world"
    msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = 1.0, -2.0, 3.5
    msg.pose.orientation.w = 1.0
    for frame in ("", "w", "world", "camera_marker_frame"):
        msg.header.frame_id = frame
        pose = PoseStampedInput(serialize_message(msg))
        assert (pose.error, pose.stamp_s, pose.stamp_ns, pose.frame_id) == ("", 7.25, 7_250_000_000, frame)
        assert pose.position == (1.0, -2.0, 3.5) and pose.orientation == (0.0, 0.0, 0.0, 1.0)
    raw = bytes(serialize_message(msg))
    for broken in (raw[: len(raw) // 2], raw[:-1], b"\x00\x01\x00\x00", b"\x00\x00\x00\x00" + raw[4:], b""):
        pose = PoseStampedInput(broken)
        assert pose.error.startswith("not a PoseStamped") and pose.stamp_ns == -1, broken
    clock = Clock()
    clock.clock = s_to_stamp(99.000333)
    assert read_clock(serialize_message(clock)) == pytest.approx(99.000333, abs=1e-9)


@pytest.mark.parametrize("dims", [[], [("joints", 7, 7)], [("a", 2, 6), ("bcdef", 3, 3)]])
def test_float64_array_reader(dims):
    msg = Float64MultiArray(data=RNG.normal(size=7).tolist())
    msg.layout.dim = [MultiArrayDimension(label=label, size=size, stride=stride) for label, size, stride in dims]
    msg.layout.data_offset = 3
    np.testing.assert_array_equal(read_float64_array(serialize_message(msg)), msg.data)


@pytest.mark.parametrize("label", ["joints", "j", "abc", "four"])
def test_float64_array_writer_is_what_rclpy_reads(label):
    writer = Float64ArrayWriter(7, label)
    values = RNG.normal(size=7)
    msg = deserialize_message(writer.write(values), Float64MultiArray)
    np.testing.assert_array_equal(msg.data, values)
    assert [(d.label, d.size, d.stride) for d in msg.layout.dim] == [(label, 7, 7)]


@pytest.mark.parametrize("raw", [b"", b"\x00\x01\x00\x00", b"\x01\x00\x00\x00" + bytes(40),
                                 b"\x00\x01\x00\x00" + bytes(9)])
def test_garbage_is_refused_not_crashed_on(raw):
    with pytest.raises(WireError):
        JointStateWire().read(raw)
    with pytest.raises(WireError):
        read_odometry(raw)


def test_truncated_messages_are_refused():
    # ends with a double, so the serialised message has no trailing padding: every cut loses content
    msg = JointState(name=["joint1", "joint2"], position=[1.0, 2.0], velocity=[0.0, 0.0], effort=[5.0, 6.0])
    raw = serialize_message(msg)
    assert raw[-8:] == np.float64(6.0).tobytes()
    for cut in range(4, len(raw)):
        try:
            JointStateWire().read(raw[:cut])
        except WireError:
            continue
        raise AssertionError(f"a message cut at {cut} bytes was read")


def test_patched_messages_serialise_like_rclpy():
    from flexbase_control.bag.template import sentinels
    from flexbase_control.ros.wire import PatchedMessage

    names = [f"joint{i}" for i in range(1, 8)]
    template = JointState(name=names, position=sentinels("position", 7).tolist(),
                          velocity=sentinels("velocity", 7).tolist(), effort=sentinels("effort", 7).tolist())
    patched = PatchedMessage(template, {"position": 7, "velocity": 7, "effort": 7})
    odom_template = Odometry()
    odom_template.header.frame_id, odom_template.child_frame_id = "world", "base"
    p = sentinels("position", 3)
    odom_template.pose.pose.position.x, odom_template.pose.pose.position.y, odom_template.pose.pose.position.z = p
    v = sentinels("linear", 3)
    odom_template.twist.twist.linear.x, odom_template.twist.twist.linear.y, odom_template.twist.twist.linear.z = v
    odom = PatchedMessage(odom_template, {"position": 3, "linear": 3})
    for _ in range(10):
        t = float(RNG.uniform(0, 1e5))
        q, dq, tau = RNG.normal(size=(3, 7))
        expected = JointState(name=names, position=q.tolist(), velocity=dq.tolist(), effort=tau.tolist())
        expected.header.stamp = s_to_stamp(t)
        # (compared as messages: rclpy leaves the alignment padding of its own output uninitialised)
        assert deserialize_message(patched.render(t, position=q, velocity=dq, effort=tau), JointState) == expected
        msg = Odometry()
        msg.header.stamp = s_to_stamp(t)
        msg.header.frame_id, msg.child_frame_id = "world", "base"
        msg.pose.pose.position.x, msg.pose.pose.position.y, msg.pose.pose.position.z = q[:3]
        msg.twist.twist.linear.x, msg.twist.twist.linear.y, msg.twist.twist.linear.z = dq[:3]
        assert deserialize_message(odom.render(t, position=q[:3], linear=dq[:3]), Odometry) == msg
