# SPDX-License-Identifier: BSD-3-Clause
"""Which Fast DDS transports a node process really uses, under the tests' LOCALHOST discovery range.

The fault tests run the nodes that are killed and restarted over UDP only (rosutil.UDP_ONLY,
config/fastdds_udp_localhost.xml; docs/safety.md). A process's transports show in its memory map:
Fast DDS's shared-memory transport maps its segment and ports from /dev/shm/fastrtps_*.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import pytest
import rclpy
from rosutil import UDP_ONLY, fresh_domain_id, ros_env
from rosutil import test_context as ros_context
from std_msgs.msg import String

pytestmark = pytest.mark.ros

TOPIC = "/flexbase_test/transport_probe"
#: a listener process: takes a few messages, then reports them and the Fast DDS shared memory it mapped
LISTENER = f"""
import json, time, rclpy
from std_msgs.msg import String
rclpy.init()
node = rclpy.create_node("transport_probe")
got = []
node.create_subscription(String, "{TOPIC}", lambda msg: got.append(msg.data), 10)
deadline = time.monotonic() + 60.0
while len(got) < 20 and time.monotonic() < deadline:
    rclpy.spin_once(node, timeout_sec=0.05)
shm = sorted({{line.split()[-1] for line in open("/proc/self/maps") if "/dev/shm/fastrtps" in line}})
print(json.dumps({{"received": len(got), "shm": shm}}))
"""


def _listen(domain: int, **env: str) -> dict:
    """Run the listener with that environment while this process (LOCALHOST, default transports) publishes."""
    with ros_context(domain) as context:
        node = rclpy.create_node("transport_talker", context=context)
        publisher = node.create_publisher(String, TOPIC, 10)
        listener = subprocess.Popen([sys.executable, "-c", LISTENER], env=ros_env(domain, **env),
                                    stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            while listener.poll() is None:
                publisher.publish(String(data="probe"))
                time.sleep(0.01)
            out, err = listener.communicate(timeout=10)
        finally:
            if listener.poll() is None:
                listener.kill()
            node.destroy_node()
    assert listener.returncode == 0, err
    return json.loads(out.strip().splitlines()[-1])


def test_the_udp_only_environment_maps_no_shared_memory_and_talks_to_localhost_nodes():
    report = _listen(fresh_domain_id(), **UDP_ONLY)
    assert report["received"] == 20, report
    assert report["shm"] == [], report


def test_fastdds_builtin_transports_alone_keeps_shared_memory_under_the_localhost_range():
    # what UDP_ONLY works around: rmw_fastrtps installs shared memory and UDP itself for LOCALHOST. The
    # default is checked too, so that a map without shared memory cannot pass for the check above by accident
    for env in ({}, {"FASTDDS_BUILTIN_TRANSPORTS": "UDPv4"}):
        report = _listen(fresh_domain_id(), **env)
        assert report["received"] == 20, (env, report)
        assert any("fastrtps_port" in path for path in report["shm"]), (env, report)


def test_the_suites_clean_up_removes_only_dead_segments_that_appeared_during_the_run(tmp_path):
    """conftest's clean-up at the end of a run: a segment that appeared during the run and that no process but the
    ending one maps goes, with its companion file; one mapped by another process, one there before the run and
    the ports' files stay."""
    import mmap

    from rosutil import remove_dead_shm_segments, shm_segments

    def segment(name: str) -> None:
        (tmp_path / name).write_bytes(b"\0" * 4096)
        (tmp_path / f"{name}_el").touch()

    segment("fastrtps_00000000000000aa")  # there before the run, dead
    (tmp_path / "fastrtps_port7411").write_bytes(b"\0" * 4096)
    before = shm_segments(tmp_path)
    assert before == {"fastrtps_00000000000000aa"}
    segment("fastrtps_00000000000000bb")  # a killed node's
    segment("fastrtps_00000000000000cc")  # a live participant's: this process maps it
    with open(tmp_path / "fastrtps_00000000000000cc", "r+b") as f, mmap.mmap(f.fileno(), 4096):
        assert remove_dead_shm_segments(before, tmp_path) == ["fastrtps_00000000000000bb"]
        segment("fastrtps_00000000000000dd")  # a killed node's that only the ending test process still maps
        with open(tmp_path / "fastrtps_00000000000000dd", "r+b") as g, mmap.mmap(g.fileno(), 4096):
            assert remove_dead_shm_segments(before, tmp_path, ending_pid=os.getpid() + 1) == []
            assert remove_dead_shm_segments(before, tmp_path, ending_pid=os.getpid()) == [
                "fastrtps_00000000000000cc", "fastrtps_00000000000000dd"]
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "fastrtps_00000000000000aa", "fastrtps_00000000000000aa_el", "fastrtps_port7411"]
