# SPDX-License-Identifier: BSD-3-Clause
"""The recorder node loses nothing on SIGINT/SIGTERM, little and a known amount on SIGKILL, and refuses bad starts.

The node runs as a process over DDS (localhost, a domain of its own); a publisher thread in the
test process sends /joint_states at 3 kHz and /flexbase/sim/base_truth at 1 kHz with a sequence
number in each message and counts what it sent, so the bag can be checked against the sender.
recover_bag is checked without ROS against bags cut at every kind of place a kill can leave them.
"""

from __future__ import annotations

import errno
import itertools
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import yaml
from builtin_interfaces.msg import Time as TimeMsg
from geometry_msgs.msg import Pose
from nav_msgs.msg import Odometry
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.serialization import serialize_message
from rosbags.highlevel import AnyReader
from rosgraph_msgs.msg import Clock
from rosutil import fresh_domain_id, ros_env, stop
from rosutil import test_context as ros_context
from sensor_msgs.msg import JointState
from std_msgs.msg import String

from flexbase_control.bag import BagError, bag_custom_data, jazzy_typestore, qos_profile, read_bag
from flexbase_control.bag.live import LiveBag
from flexbase_control.bag.messages import FLOAT64_MULTI_ARRAY, JOINT_STATE, ODOMETRY
from flexbase_control.bag.recovery import recover_bag
from flexbase_control.cli.recover_bag import main as recover_main
from flexbase_control.ros.common import NodeStartError
from flexbase_control.ros.recorder import (
    CONTRACT_TOPIC_TYPES,
    DDS_LOST_KEY,
    DIAGNOSTIC_ARRAY,
    Recorder,
)
from flexbase_control.topics import TOPIC_BASE_TRUTH, TOPIC_JOINT_STATES

JS_RATE_HZ = 3000.0
EXTRA_TOPIC = "/flexbase/test/note"
STRING = "std_msgs/msg/String"
RECORDER = [sys.executable, "-m", "flexbase_control.ros.recorder", "--ros-args"]


class SeqPublisher(threading.Thread):
    """Publishes numbered /joint_states at 3 kHz, base truth at 1 kHz and a note at 10 Hz; counts each."""

    def __init__(self, context):
        super().__init__(daemon=True)
        self.node = Node("seq_publisher", context=context)
        best_effort = QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT)
        self.js_pub = self.node.create_publisher(JointState, TOPIC_JOINT_STATES, best_effort)
        self.odom_pub = self.node.create_publisher(Odometry, TOPIC_BASE_TRUTH, best_effort)
        self.note_pub = self.node.create_publisher(String, EXTRA_TOPIC, 10)
        self.js_count = self.odom_count = 0
        self._halt = threading.Event()

    def matched(self) -> bool:
        return all(p.get_subscription_count() > 0 for p in (self.js_pub, self.odom_pub, self.note_pub))

    def run(self) -> None:
        js = JointState(name=[f"joint{i}" for i in range(1, 8)], position=[0.0] * 7, velocity=[0.1] * 7,
                        effort=[0.2] * 7)
        odom = Odometry(child_frame_id="base")
        odom.pose.pose = Pose()
        period = 1.0 / JS_RATE_HZ
        start = time.perf_counter()
        k = 0
        while not self._halt.is_set():
            ahead = start + k * period - time.perf_counter()
            if ahead > 0:
                time.sleep(ahead)
                continue
            js.position[0] = float(k)
            self.js_pub.publish(js)
            self.js_count = k + 1
            if k % 3 == 0:
                odom.pose.pose.position.x = float(k // 3)
                self.odom_pub.publish(odom)
                self.odom_count = k // 3 + 1
            if k % 300 == 0:
                self.note_pub.publish(String(data=str(k // 300)))
            k += 1

    def finish(self) -> None:
        self._halt.set()
        self.join(5)
        self.node.destroy_node()


@dataclass
class Run:
    bag: Path
    returncode: int
    js_at_match: int
    js_at_signal: int
    odom_at_signal: int
    wall_start_s: float
    wall_end_s: float
    log: str
    seed: int


def record(tmp_path: Path, sig: int, *params: str, delay_s: float | None = None) -> Run:
    """Start the recorder, publish, send ``sig`` at a random moment 0.8..2 s after it subscribed (or delay_s)."""
    seed = int.from_bytes(os.urandom(4), "little")
    if delay_s is None:
        delay_s = random.Random(seed).uniform(0.8, 2.0)
    domain = fresh_domain_id()
    bag = tmp_path / "bag"
    log_path = tmp_path / "recorder.log"
    topics = "[" + ",".join([*CONTRACT_TOPIC_TYPES, EXTRA_TOPIC]) + "]"
    args = [*RECORDER, "-p", f"output_dir:={bag}", "-p", f"topics:={topics}",
            "-p", "custom_data:=['scenario=recorder_test','seed=7']", *params]
    wall_start = time.time()
    with ros_context(domain) as context, open(log_path, "w") as log:
        publisher = SeqPublisher(context)
        proc = subprocess.Popen(args, env=ros_env(domain), stdout=log, stderr=subprocess.STDOUT,
                                start_new_session=True)
        try:
            publisher.start()
            deadline = time.monotonic() + 20.0
            while not publisher.matched() and time.monotonic() < deadline and proc.poll() is None:
                time.sleep(0.01)
            assert publisher.matched(), f"the recorder did not subscribe: {log_path.read_text()}"
            js_at_match = publisher.js_count
            time.sleep(delay_s)
            js_at_signal, odom_at_signal = publisher.js_count, publisher.odom_count
            proc.send_signal(sig)
            returncode = proc.wait(15)
        finally:
            stop(proc)
            publisher.finish()
    return Run(bag, returncode, js_at_match, js_at_signal, odom_at_signal, wall_start, time.time(),
               log_path.read_text(), seed)


def sequence(data, field: str, column: int) -> np.ndarray:
    return data.fields[field][:, column]


def dds_lost(bag: Path) -> dict[str, int]:
    """What the recorder says DDS lost before delivering it, per topic (kept in the bag's custom_data)."""
    return json.loads(bag_custom_data(bag)[DDS_LOST_KEY])


def assert_no_gaps(seq: np.ndarray, topic: str, run: Run) -> None:
    """Every message from the first recorded one on is in the bag, except those DDS reported lost."""
    assert seq.size, f"{topic}: nothing recorded (seed {run.seed})\n{run.log}"
    steps = np.diff(seq)
    assert np.all(steps >= 1), f"{topic}: messages repeated or out of order (seed {run.seed})"
    missing = int(np.sum(steps - 1))
    lost = dds_lost(run.bag).get(topic, 0)
    gaps = np.nonzero(steps != 1)[0][:10]
    if missing or lost:
        print(f"\n{topic}: {missing} messages missing inside the recording, {lost} reported lost by DDS")
    # a stalled recorder process (a shared machine) overflows the DDS transport: those losses are
    # reported; anything missing beyond them would be the recorder's fault
    assert missing <= lost, (f"{topic}: {steps[gaps] - 1} messages missing before numbers {seq[gaps + 1]}, "
                             f"DDS reported {lost} lost (seed {run.seed})")


def diagnostics_values(bag: Path) -> list[dict[str, str]]:
    """The recorder's own /diagnostics statuses, recorded in its bag."""
    out = []
    with AnyReader([bag]) as reader:
        conns = [c for c in reader.connections if c.topic == "/diagnostics"]
        if not conns:
            return out  # (messages(connections=[]) would be every topic's)
        for conn, _, raw in reader.messages(connections=conns):
            for st in reader.deserialize(raw, conn.msgtype).status:
                if st.name == "recorder: bag":
                    out.append({kv.key: kv.value for kv in st.values})
    return out


# ---------------------------------------------------------------------------------------------
# the node, as a process


@pytest.mark.ros
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_stop_signal_leaves_a_bag_with_every_message_up_to_the_signal(tmp_path, sig):
    run = record(tmp_path, sig)
    assert run.returncode == 0, run.log

    data = read_bag(run.bag)
    js = sequence(data[TOPIC_JOINT_STATES], "position", 0)
    odom = sequence(data[TOPIC_BASE_TRUTH], "position", 0)
    assert_no_gaps(js, TOPIC_JOINT_STATES, run)
    assert_no_gaps(odom, TOPIC_BASE_TRUTH, run)
    # recording starts once DDS matched the subscription; allow 0.5 s for the reader side
    assert js[0] <= run.js_at_match + 0.5 * JS_RATE_HZ + dds_lost(run.bag).get(TOPIC_JOINT_STATES, 0)
    # every message published before the signal (last one: js_at_signal - 1) is there; the issue
    # allows the last 100 ms
    js_in_flight = (run.js_at_signal - 1) - js[-1]
    odom_in_flight = (run.odom_at_signal - 1) - odom[-1]
    print(f"\n{signal.Signals(sig).name}: {js.size} joint states recorded, published before the signal "
          f"{run.js_at_signal}, missing at the end {max(0, int(js_in_flight))} (seed {run.seed})")
    assert js_in_flight <= 0.1 * JS_RATE_HZ, f"seed {run.seed}"
    assert odom_in_flight <= 0.1 * JS_RATE_HZ / 3, f"seed {run.seed}"

    # log time = receive time on the (wall) node clock, in arrival order
    log_t = data[TOPIC_JOINT_STATES].bag_t_s
    assert np.all(np.diff(log_t) >= 0)
    assert run.wall_start_s <= log_t[0] and log_t[-1] <= run.wall_end_s

    meta = yaml.safe_load((run.bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["version"] == 9 and meta["storage_identifier"] == "mcap"
    types = {t["topic_metadata"]["name"]: t["topic_metadata"]["type"] for t in meta["topics_with_message_count"]}
    counts = {t["topic_metadata"]["name"]: t["message_count"] for t in meta["topics_with_message_count"]}
    assert types[TOPIC_JOINT_STATES] == JOINT_STATE and types[TOPIC_BASE_TRUTH] == ODOMETRY
    assert types["/diagnostics"] == DIAGNOSTIC_ARRAY
    assert types[EXTRA_TOPIC] == STRING, "a topic outside the contract gets its type from the graph"
    assert counts[TOPIC_JOINT_STATES] == js.size and counts[TOPIC_BASE_TRUTH] == odom.size
    assert meta["custom_data"] == {"scenario": "recorder_test", "seed": "7", DDS_LOST_KEY: meta["custom_data"][
        DDS_LOST_KEY]}
    store = jazzy_typestore()
    for entry in meta["topics_with_message_count"]:
        topic_meta = entry["topic_metadata"]
        assert topic_meta["type_description_hash"] == store.hash_rihs01(topic_meta["type"])

    with AnyReader([run.bag]) as reader:
        assert {c.topic: c.msgtype for c in reader.connections} == types
        assert reader.message_count == meta["message_count"]
        note = [c for c in reader.connections if c.topic == EXTRA_TOPIC]
        texts = [reader.deserialize(raw, STRING).data for _, _, raw in reader.messages(connections=note)]
    assert texts == [str(i) for i in range(int(texts[0]), int(texts[0]) + len(texts))]

    statuses = diagnostics_values(run.bag)
    assert statuses, "the recorder publishes its diagnostics (and records them)"
    last = statuses[-1]
    assert last["path"] == str(run.bag)
    assert 0 < int(last[f"{TOPIC_JOINT_STATES} messages"]) <= js.size
    assert int(last["write_failures"]) == 0
    print("recorder process CPU per message (us, per 1 s window):", [s["process_cpu_per_message_us"] for s in statuses])


@pytest.mark.ros
def test_a_bag_stopped_at_once_ends_with_the_recorders_last_status(tmp_path):
    """Stopped 0.2 s after it subscribed, before its first 1 Hz status: the bag still holds its own last
    status, published after the signal, with the counts of everything recorded up to the signal."""
    run = record(tmp_path, signal.SIGINT, delay_s=0.2)
    assert run.returncode == 0, run.log
    js = sequence(read_bag(run.bag)[TOPIC_JOINT_STATES], "position", 0)
    statuses = diagnostics_values(run.bag)
    assert statuses, "no status of the recorder in its bag"
    last = statuses[-1]
    recorded_by_signal = (run.js_at_signal - 1) - js[0] + 1
    counted = int(last[f"{TOPIC_JOINT_STATES} messages"])
    # (the same 100 ms in flight as the stop test allows)
    assert recorded_by_signal - 0.1 * JS_RATE_HZ <= counted <= js.size, (counted, recorded_by_signal, js.size)
    assert last["path"] == str(run.bag) and int(last["write_failures"]) == 0


def _log_time(log: str, text: str) -> float | None:
    """The wall time of the first log line holding text (the recorder's log), or None."""
    for line in log.splitlines():
        if text in line:
            return float(line.split("] [", 2)[1].split("]", 1)[0])
    return None


@pytest.mark.ros
def test_match_wait_holds_activation_until_every_topic_has_a_publisher(tmp_path):
    """match_wait_s: recording starts once every topic has a matched publisher, or after it, naming those without."""
    unpublished = "/flexbase_test/unpublished"
    published = [TOPIC_JOINT_STATES, TOPIC_BASE_TRUTH, EXTRA_TOPIC]
    domain = fresh_domain_id()
    logs = {}
    with ros_context(domain) as context:
        publisher = SeqPublisher(context)
        publisher.start()
        try:
            for case, topics, wait_s in (("all_published", published, 60.0),
                                         ("one_unpublished", [*published, unpublished], 3.0)):
                log_path = tmp_path / f"{case}.log"
                args = [*RECORDER, "-p", f"output_dir:={tmp_path / case}", "-p", f"topics:=[{','.join(topics)}]",
                        "-p", f"match_wait_s:={wait_s}"]
                with open(log_path, "w") as log:
                    proc = subprocess.Popen(args, env=ros_env(domain), stdout=log, stderr=subprocess.STDOUT,
                                            start_new_session=True)
                    try:
                        deadline = time.monotonic() + 90.0
                        while "recording " not in log_path.read_text() and time.monotonic() < deadline:
                            assert proc.poll() is None, log_path.read_text()
                            time.sleep(0.05)
                    finally:
                        stop(proc)
                logs[case] = log_path.read_text()
        finally:
            publisher.finish()
    # every topic had a publisher: no warning, and the recording began (discovery alone took the time)
    assert "recording 3 topics" in logs["all_published"] and "match_wait_s" not in logs["all_published"]
    # one never gets one: the bag opens after the whole wait, the warning names it
    one = logs["one_unpublished"]
    warning = next(line for line in one.splitlines() if "match_wait_s: no publisher matched" in line)
    assert unpublished in warning, warning
    waited = _log_time(one, "recording 4 topics") - _log_time(one, "configured")
    assert waited >= 3.0, one


@pytest.mark.ros
def test_sigkill_loses_at_most_the_last_flush_interval_and_recover_bag_makes_it_open(tmp_path):
    flush_s = 0.25
    run = record(tmp_path, signal.SIGKILL, "-p", f"flush_interval_s:={flush_s}")
    assert run.returncode == -signal.SIGKILL
    with pytest.raises(BagError):
        read_bag(run.bag)  # a killed MCAP file has no summary: not readable as it is

    assert recover_bag(run.bag) == run.bag
    data = read_bag(run.bag)
    js = sequence(data[TOPIC_JOINT_STATES], "position", 0)
    odom = sequence(data[TOPIC_BASE_TRUTH], "position", 0)
    assert_no_gaps(js, TOPIC_JOINT_STATES, run)
    assert_no_gaps(odom, TOPIC_BASE_TRUTH, run)
    lost = (run.js_at_signal - 1) - js[-1]
    print(f"\nSIGKILL with flush_interval_s={flush_s}: {js.size} joint states recovered, lost the last "
          f"{int(lost)} ({lost / JS_RATE_HZ * 1e3:.0f} ms) (seed {run.seed})")
    # the documented bound: what arrived since the last completed flush (one interval) plus the
    # flush timer's lateness and transit, given 0.25 s here on a loaded shared machine
    assert lost <= (flush_s + 0.25) * JS_RATE_HZ, f"seed {run.seed}"
    with AnyReader([run.bag]) as reader:
        counts = {c.topic: c.msgcount for c in reader.connections}
    assert counts[TOPIC_JOINT_STATES] == js.size
    assert bag_custom_data(run.bag)["scenario"] == "recorder_test"


# ---------------------------------------------------------------------------------------------
# refusals at start


def _unwritable_parent(tmp_path: Path) -> Path:
    if os.geteuid() == 0:
        return Path("/proc/flexbase_recorder_test/bag")  # not even root can create directories in /proc
    locked = tmp_path / "locked"
    locked.mkdir(mode=0o500)
    return locked / "bag"


@pytest.mark.ros
@pytest.mark.parametrize("case", ["exists", "parent_is_file", "unwritable", "free_space", "custom_data",
                                  "flush_interval_s", "topics_empty", "topics_invalid", "queue_depth"])
def test_the_node_refuses_to_start_with_a_message_naming_the_parameter(tmp_path, case):
    bag = tmp_path / "bag"
    overrides: dict[str, object] = {"output_dir": str(bag)}
    expected = "output_dir"
    if case == "exists":
        bag.mkdir()
    elif case == "parent_is_file":
        (tmp_path / "file").write_text("x")
        bag = tmp_path / "file" / "bag"
        overrides["output_dir"] = str(bag)
    elif case == "unwritable":
        bag = _unwritable_parent(tmp_path)
        overrides["output_dir"] = str(bag)
    elif case == "free_space":
        overrides["min_free_space_mb"] = 10**12  # an exabyte
        expected = "min_free_space_mb"
    elif case == "custom_data":
        overrides["custom_data"] = ["scenario=release", "no equals sign"]
        expected = "custom_data"
    elif case == "flush_interval_s":
        overrides["flush_interval_s"] = 0.0
        expected = "flush_interval_s"
    elif case == "topics_empty":
        overrides["topics"] = None  # what `-p topics:=[]` gives
        expected = "topics"
    elif case == "topics_invalid":
        overrides["topics"] = ["/joint_states", "/bad topic"]
        expected = "topics"
    elif case == "queue_depth":
        overrides["queue_depth"] = 0
        expected = "queue_depth"
    params = [Parameter(name, value=value) for name, value in overrides.items()]
    existed = bag.exists()
    with ros_context(fresh_domain_id()) as context, pytest.raises(NodeStartError, match=expected):
        Recorder(context=context, parameter_overrides=params)
    assert bag.exists() == existed, "a refused start leaves no bag directory behind"


@pytest.mark.ros
def test_a_refused_start_exits_with_code_2_and_says_why(tmp_path):
    bag = tmp_path / "bag"
    bag.mkdir()
    result = subprocess.run([*RECORDER, "-p", f"output_dir:={bag}"], env=ros_env(fresh_domain_id()),
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 2
    assert "output_dir" in result.stderr and "exists" in result.stderr
    assert list(bag.iterdir()) == []


def _joint_state_cdr(k: int) -> bytes:
    msg = JointState(name=["joint1"], position=[float(k)], velocity=[0.0], effort=[0.0])
    return serialize_message(msg)


def _subscription_callback(node: Node, topic: str):
    """What the recording loop does with one message of ``topic`` taken now."""
    write = node._topics[topic].write
    return lambda raw: write(raw, node.get_clock().now().nanoseconds)


@pytest.mark.ros
def test_a_disk_filling_up_or_a_failing_write_stops_recording_and_leaves_a_readable_bag(tmp_path, monkeypatch):
    with ros_context(fresh_domain_id()) as context:
        node = Recorder(context=context, parameter_overrides=[Parameter("output_dir", value=str(tmp_path / "full")),
                                                              Parameter("min_free_space_mb", value=1)])
        on_joint_state = _subscription_callback(node, TOPIC_JOINT_STATES)
        for k in range(10):
            on_joint_state(_joint_state_cdr(k))
        monkeypatch.setattr(Recorder, "_free_space_mb", staticmethod(lambda path: 0.5))
        flush = next(t for t in node.timers if t.timer_period_ns == 500_000_000)
        flush.callback()
        assert "min_free_space_mb" in node.failed
        on_joint_state(_joint_state_cdr(10))
        assert node.dropped == 1
        node.close()
        monkeypatch.undo()

        node = Recorder(context=context, parameter_overrides=[Parameter("output_dir", value=str(tmp_path / "eio"))])
        on_joint_state = _subscription_callback(node, TOPIC_JOINT_STATES)
        on_joint_state(_joint_state_cdr(0))

        def broken_write(*args):
            raise OSError(errno.ENOSPC, "No space left on device")

        monkeypatch.setattr(node.bag, "write", broken_write)
        on_joint_state(_joint_state_cdr(1))
        assert "No space left" in node.failed and node.write_failures == 1
        monkeypatch.undo()
        node.close()
    positions = read_bag(tmp_path / "full")[TOPIC_JOINT_STATES].fields["position"][:, 0]
    assert positions.tolist() == list(range(10)), "the bag is complete up to the stop"
    assert len(read_bag(tmp_path / "eio")[TOPIC_JOINT_STATES]) == 1


@pytest.mark.ros
def test_log_time_is_the_node_clock_which_is_simulation_time_under_use_sim_time(tmp_path):
    sim_ns = 42 * 1_000_000_000 + 5
    with ros_context(fresh_domain_id()) as context:
        node = Recorder(context=context, parameter_overrides=[Parameter("output_dir", value=str(tmp_path / "sim")),
                                                              Parameter("use_sim_time", value=True)])
        clock_node = Node("sim_clock", context=context)
        clock_pub = clock_node.create_publisher(Clock, "/clock", 10)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        executor.add_node(clock_node)
        deadline = time.monotonic() + 10.0
        while node.get_clock().now().nanoseconds != sim_ns and time.monotonic() < deadline:
            clock_pub.publish(Clock(clock=TimeMsg(sec=42, nanosec=5)))
            executor.spin_once(timeout_sec=0.05)
        assert node.get_clock().now().nanoseconds == sim_ns
        _subscription_callback(node, TOPIC_JOINT_STATES)(_joint_state_cdr(0))
        executor.shutdown()
        node.close()
        clock_node.destroy_node()
    with AnyReader([tmp_path / "sim"]) as reader:
        times = [t for c, t, _ in reader.messages() if c.topic == TOPIC_JOINT_STATES]
    assert times == [sim_ns]


# ---------------------------------------------------------------------------------------------
# recover_bag, without ROS


@dataclass
class Flushed:
    """The file after one flush: its size, the messages written so far, the last chunk's index size."""

    size: int
    messages: int
    index_bytes: int


def write_flushed_bag(path: Path, *, compress: bool, chunks: int = 6, seed: int = 1):
    """A LiveBag with two topics flushed ``chunks`` times; the messages and the file size after each flush."""
    rng = np.random.default_rng(seed)
    store = jazzy_typestore()
    array = store.types[FLOAT64_MULTI_ARRAY]
    layout = store.types["std_msgs/msg/MultiArrayLayout"]
    bag = LiveBag(path, custom_data={"scenario": "cut"}, compress=compress)
    bag.open()
    conns = {"/a": bag.add_topic("/a", FLOAT64_MULTI_ARRAY, [qos_profile()]),
             "/b": bag.add_topic("/b", FLOAT64_MULTI_ARRAY, [qos_profile(reliable=True, depth=10)])}
    messages, flushed = [], []
    t_ns = 1_000_000_000
    for _ in range(chunks):
        per_topic = {"/a": 0, "/b": 0}
        for _ in range(int(rng.integers(20, 60))):
            topic = "/a" if rng.random() < 0.7 else "/b"
            raw = store.serialize_cdr(array(layout=layout(dim=[], data_offset=0),
                                            data=rng.normal(size=int(rng.integers(1, 8)))), FLOAT64_MULTI_ARRAY)
            t_ns += int(rng.integers(1, 400_000))
            bag.write(conns[topic], t_ns, raw)
            messages.append((topic, t_ns, bytes(raw)))
            per_topic[topic] += 1
        bag.flush()
        # MCAP spec: a message index record is opcode + length + channel id + array length + 16 per entry
        index = sum(15 + 16 * n for n in per_topic.values() if n)
        flushed.append(Flushed(os.path.getsize(path / f"{path.name}.mcap"), len(messages), index))
    return bag, messages, flushed


def bag_messages(path: Path) -> list[tuple[str, int, bytes]]:
    with AnyReader([path]) as reader:
        return [(c.topic, t, bytes(raw)) for c, t, raw in reader.messages()]


def cut_copy(source: Path, target: Path, size: int) -> Path:
    """A copy of bag ``source`` whose MCAP file ends after ``size`` bytes."""
    shutil.copytree(source, target)
    with open(target / f"{source.name}.mcap", "r+b") as f:
        f.truncate(size)
    return target


@pytest.mark.parametrize("compress", [False, True], ids=["plain", "zstd"])
def test_recover_bag_keeps_exactly_the_complete_chunks_wherever_the_file_was_cut(tmp_path, compress):
    bag, messages, flushed = write_flushed_bag(tmp_path / "live", compress=compress)
    # a kill leaves the file as it was at some moment: cut it at every kind of place after each flush
    cuts = []
    for before, after in itertools.pairwise(flushed):
        chunk_end = after.size - after.index_bytes
        cuts += [(before.size, before.messages), (before.size + 1, before.messages),
                 ((before.size + chunk_end) // 2, before.messages), (chunk_end - 1, before.messages),
                 (chunk_end, after.messages), (chunk_end + 20, after.messages), (after.size - 1, after.messages)]
    for i, (size, expected) in enumerate(cuts):
        cut = cut_copy(tmp_path / "live", tmp_path / f"cut{i}", size)
        assert recover_bag(cut) == cut
        assert bag_messages(cut) == messages[:expected], f"cut at {size} bytes"
        info = yaml.safe_load((cut / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
        assert info["message_count"] == expected and info["custom_data"] == {"scenario": "cut"}
        assert len(read_bag(cut).get("/a", [])) == sum(1 for m in messages[:expected] if m[0] == "/a")
    bag.close()


def test_recover_bag_restores_a_lost_summary_and_leaves_complete_bags_alone(tmp_path, capsys):
    bag, messages, _ = write_flushed_bag(tmp_path / "live", compress=False)
    bag.close()
    complete = (tmp_path / "live" / "live.mcap").read_bytes()
    assert bag_messages(tmp_path / "live") == messages
    # recovering a complete bag changes nothing
    assert recover_bag(tmp_path / "live") == tmp_path / "live"
    assert (tmp_path / "live" / "live.mcap").read_bytes() == complete
    # a kill during close leaves the summary half written; a lost metadata.yaml is rebuilt too
    cut = cut_copy(tmp_path / "live", tmp_path / "cut", len(complete) - 30)
    (cut / "metadata.yaml").unlink()
    assert recover_main([str(cut)]) == 0
    assert str(cut) in capsys.readouterr().out
    assert bag_messages(cut) == messages
    with AnyReader([tmp_path / "live"]) as original, AnyReader([cut]) as recovered:
        assert [(c.topic, c.msgtype, c.msgcount, c.ext) for c in recovered.connections] == [
            (c.topic, c.msgtype, c.msgcount, c.ext) for c in original.connections]
        assert (recovered.start_time, recovered.end_time) == (original.start_time, original.end_time)


def test_recover_bag_refuses_what_is_not_a_bag(tmp_path):
    with pytest.raises(BagError, match="does not exist"):
        recover_bag(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(BagError, match=r"exactly one \.mcap"):
        recover_bag(tmp_path / "empty")
    (tmp_path / "text").mkdir()
    (tmp_path / "text" / "text.mcap").write_text("not an mcap file")
    with pytest.raises(BagError, match="not an MCAP file"):
        recover_bag(tmp_path / "text")
    assert recover_main([str(tmp_path / "text")]) == 1
