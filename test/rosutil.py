# SPDX-License-Identifier: BSD-3-Clause
"""Helpers for tests that run ROS 2 nodes as processes over DDS, isolated on localhost and their own domain."""

from __future__ import annotations

import contextlib
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import rclpy
from rclpy.executors import SingleThreadedExecutor

from flexbase_control.core.realtime import Deadlines
from flexbase_control.paths import config_dir
from flexbase_control.study.processes import stop_process

BIN = Path(sys.executable).parent
_next_domain = [0]


#: the domains handed out, above those the fixed-domain runs use (conftest's ros_env, study.processes: 1..100);
#: Linux allows up to 232 with the default port base for a handful of participants per domain
FRESH_DOMAINS = range(101, 231)


#: the environment of a node process that talks over UDP on the loopback only, no Fast DDS shared memory
#: (config/fastdds_udp_localhost.xml). FASTDDS_BUILTIN_TRANSPORTS=UDPv4 alone does nothing under the
#: LOCALHOST discovery range the tests use: rmw_fastrtps then installs shared memory and UDP itself
#: (test_transports.py checks both)
UDP_ONLY = {"ROS_AUTOMATIC_DISCOVERY_RANGE": "SYSTEM_DEFAULT",
            "FASTRTPS_DEFAULT_PROFILES_FILE": str(config_dir() / "fastdds_udp_localhost.xml")}


def _cpu_pressure_s() -> float | None:
    """Seconds, since boot, in which some runnable task waited for a CPU (Linux PSI); None where not available."""
    try:
        with open("/proc/pressure/cpu") as f:
            some = f.readline().split()
        return int(some[-1].removeprefix("total=")) * 1e-6
    except (OSError, ValueError, IndexError):
        return None


def _steal_s() -> float:
    """Seconds, since boot, in which the hypervisor ran something else on this VM's CPUs (summed over CPUs)."""
    try:
        with open("/proc/stat") as f:
            fields = f.readline().split()
        return int(fields[8]) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return 0.0


class _Baseline:
    """The machine's counters when the current test began (set by conftest's autouse fixture)."""

    wall_s = time.monotonic()
    pressure_s = _cpu_pressure_s()
    steal_s = _steal_s()


def mark_test_start() -> None:
    """Take the counters machine_busy() compares with: called at the start of every test."""
    _Baseline.wall_s, _Baseline.pressure_s, _Baseline.steal_s = time.monotonic(), _cpu_pressure_s(), _steal_s()


#: CPU pressure over the test so far, as a share of its wall time, beyond which the machine counts as busy: a
#: node test on a quiet 2-core machine shows about 3 % (test_joint_states.py, 2026-12-24, AMD EPYC); two busy
#: processes beside stress-ng --cpu 1 on the same machine, about half
BUSY_PRESSURE_SHARE = 0.15
#: stolen CPU time over the test so far beyond which the machine counts as held up: a 0.1 s stall of the VM
#: refuses inputs as stale, so 50 ms of it (summed over the CPUs) is already a machine not the test's own
BUSY_STEAL_S = 0.05


def machine_busy() -> bool:
    """Whether other work held this machine up during the current test: timing bounds then only warn.

    Three signs, any one enough: the 1-minute load average fills the cores; tasks waited for a CPU for more
    than BUSY_PRESSURE_SHARE of the test's time so far (PSI, which sees a hog within seconds where the load
    average lags by a minute); or the hypervisor took more than BUSY_STEAL_S from this VM during the test (a
    stall of the whole VM, which neither of the others shows).
    """
    if os.getloadavg()[0] > (os.cpu_count() or 1) - 0.5:
        return True
    elapsed = max(time.monotonic() - _Baseline.wall_s, 1e-3)
    pressure = _cpu_pressure_s()
    if pressure is not None and _Baseline.pressure_s is not None \
            and pressure - _Baseline.pressure_s > BUSY_PRESSURE_SHARE * elapsed:
        return True
    return _steal_s() - _Baseline.steal_s > BUSY_STEAL_S


#: a Fast DDS participant's own shared-memory segment and its companion file (not the ports' files, which every
#: participant on a port shares and Fast DDS reuses)
_PARTICIPANT_SEGMENT = re.compile(r"fastrtps_[0-9a-f]{16}")


def _mapped_files(but_pid: int | None = None) -> set[str]:
    """Every file some process on this machine (but ``but_pid``) has mapped now (from /proc/*/maps)."""
    mapped: set[str] = set()
    for maps in Path("/proc").glob("[0-9]*/maps"):
        if maps.parent.name == str(but_pid):
            continue
        try:
            lines = maps.read_text().splitlines()
        except OSError:  # the process ended meanwhile, or is not ours to read
            continue
        mapped.update(parts[5] for parts in (line.split(maxsplit=5) for line in lines) if len(parts) == 6)
    return mapped


def shm_segments(shm: Path = Path("/dev/shm")) -> set[str]:
    """The names of the Fast DDS participants' segments in ``shm`` now."""
    return {entry.name for entry in shm.glob("fastrtps_*") if _PARTICIPANT_SEGMENT.fullmatch(entry.name)}


def remove_dead_shm_segments(present_before: set[str], shm: Path = Path("/dev/shm"),
                             ending_pid: int | None = None) -> list[str]:
    """Remove the participants' segments that appeared since ``present_before`` and that no process maps any
    more, but ``ending_pid``, with their companion files; the names removed.

    A node killed with SIGKILL (the fault and recorder tests) leaves its segment behind, about 0.5 MB of
    memory each: a suite run left some 15. A segment no process maps belongs to a participant that is gone;
    one that was there before the run is left to whoever made it. The test process, which calls this as it
    ends (``ending_pid``), still maps the killed nodes' segments it received from: Fast DDS keeps them
    mapped until the process exits. Removing a name another process no longer needs frees its memory once
    that last mapping goes.
    """
    mapped = _mapped_files(ending_pid)
    removed = []
    for name in sorted(shm_segments(shm) - present_before):
        segment = shm / name
        if str(segment) in mapped:
            continue
        for path in (segment, shm / f"{name}_el"):
            with contextlib.suppress(FileNotFoundError):
                path.unlink()
        removed.append(name)
    return removed


def fresh_domain_id() -> int:
    """A ROS_DOMAIN_ID of this test process's own, not used before in this process while the range lasts.

    A participant killed with SIGKILL leaves Fast DDS shared-memory state of its domain behind; a later test
    on the same domain may then receive nothing (eProsima/Fast-DDS#5053), so domains are not reused early.
    """
    _next_domain[0] += 1
    return FRESH_DOMAINS[(os.getpid() * 7 + _next_domain[0]) % len(FRESH_DOMAINS)]


def ros_env(domain_id: int, **extra: str) -> dict[str, str]:
    """Environment of a node process: localhost-only discovery, the given domain."""
    env = dict(os.environ)
    env.update(ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", ROS_DOMAIN_ID=str(domain_id), PYTHONUNBUFFERED="1")
    env.pop("ROS_STATIC_PEERS", None)
    env.update(extra)
    return env


@contextlib.contextmanager
def node_process(executable: str, args: Sequence[str], domain_id: int, log_path: Path,
                 **env: str) -> Iterator[subprocess.Popen]:
    """Run ``executable`` (a console script of this package) with args; SIGINT and wait on exit."""
    log = open(log_path, "w")
    proc = subprocess.Popen([str(BIN / executable), *args], env=ros_env(domain_id, **env), stdout=log,
                            stderr=subprocess.STDOUT, start_new_session=True)
    try:
        yield proc
    finally:
        stop(proc)
        log.close()


def stop(proc: subprocess.Popen, sig: int = signal.SIGINT, timeout_s: float = 10.0) -> int | None:
    """Send ``sig`` and wait; SIGKILL if it does not end in time. The exit code (the package's own stop)."""
    return stop_process(proc, sig, timeout_s)


@contextlib.contextmanager
def test_context(domain_id: int) -> Iterator[rclpy.context.Context]:
    """An rclpy context of the test process itself on ``domain_id`` (localhost discovery)."""
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    context = rclpy.context.Context()
    rclpy.init(context=context, domain_id=domain_id, signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    try:
        yield context
    finally:
        rclpy.try_shutdown(context=context)


def spin_until(node, condition: Callable[[], bool], timeout_s: float, executor=None) -> bool:
    """Spin ``node`` until condition() holds or timeout_s passes; whether it held."""
    executor = executor or SingleThreadedExecutor(context=node.context)
    executor.add_node(node)
    deadline = time.monotonic() + timeout_s
    try:
        while time.monotonic() < deadline:
            if condition():
                return True
            executor.spin_once(timeout_sec=0.01)
        return condition()
    finally:
        executor.remove_node(node)


def paced_ticks(period_s: float, duration_s: float) -> Iterator[None]:
    """Once per period for duration_s on absolute deadlines (core.realtime.Deadlines): a harness's publishing.

    A stall of more than 10 ms starts the schedule afresh (no burst to catch up). The end lies half a period
    short of duration_s: summing the period lands within round-off of it, which ran one tick more (or less)
    than duration_s / period_s in most calls.
    """
    schedule = Deadlines(period_s, stall_s=0.01)
    end = schedule.deadline + duration_s - 0.5 * period_s
    while True:
        schedule.sleep_until_due()  # a stall moves the deadline: checked after it
        if schedule.deadline >= end:
            return
        yield
        schedule.finish(time.monotonic())


def run_until(run: Callable[[float], None], condition: Callable[[], bool], limit_s: float,
              chunk_s: float = 0.05) -> bool:
    """Call run(chunk_s) (a harness publishing and collecting) until condition() holds (True) or limit_s passes."""
    deadline = time.monotonic() + limit_s
    while time.monotonic() < deadline:
        run(chunk_s)
        if condition():
            return True
    return False


# ---------------------------------------------------------------------------- broken messages
def truncated(raw: bytes) -> bytes:
    """The first half of a message: a header that promises more than follows."""
    return raw[: len(raw) // 2]


#: a message of zero length: the CDR encapsulation header and nothing after it (an empty payload, b"",
#: never reaches another process: Fast DDS drops it, which the row empty_payload shows)
ZERO_LENGTH = b"\x00\x01\x00\x00"


def big_endian(raw: bytes) -> bytes:
    """The same bytes under a big-endian CDR encapsulation header."""
    return b"\x00\x00\x00\x00" + raw[4:]
