# SPDX-License-Identifier: BSD-3-Clause
"""``flexbase-bench [--json] [--quick]``: where the 3 kHz budget goes, measured in one run on one machine.

Figures (all from this run, on this machine; the JSON has exactly these keys):

- ``kernel_floor_us``: the median time of one call each of pinocchio's computeAllTerms,
  computeCoriolisMatrix, computeJointJacobiansTimeVariation, updateFramePlacements and one
  getFrameJacobian of the end-effector frame, on the same model: what any law's cycle
  cannot avoid; ``kernel_floor_p99_us`` the same calls' p99, how far the machine's own noise
  stretches that fixed work at the tail;
- ``laws``: per law, one full controller cycle (ControllerCore.step: mode, law, guard)
  timed over >= 20,000 states of a real closed-loop trajectory (the release scenario, run
  first and replayed), p50 / p99 / max, the p99's ratio to the floor, and the share of cycles
  slowed by 10 us or more beyond the median (``slowed_share``);
- ``estimator``: one marker update (add_measurement + estimate) p50 / p99 on that trajectory, the arm's
  CoM fed every cycle as in a run; ``estimator_compiled_imm``: the same with the estimator's
  ``imm_backend: compiled`` (the IMM's steps in numba instead of filterpy's IMMEstimator);
- ``loop``: the controller node at 3 kHz for 30 s (10 s with --quick) beside the sim bridge
  (realtime pacing), the estimator and the recorder, all on this machine: achieved rate,
  p99 of |period - 333.3 us|, fraction of missed deadlines, CPU use of each process, and what the
  nodes counted meanwhile (``system_figures``: the controller's cycles per mode, the estimator's
  answers per marker, the bridge's real-time factor). The controller's loop runs as LOOP_SETTINGS,
  the estimator's as ESTIMATOR_LOOP_SETTINGS;
- ``lockstep_rtf``: real-time factor of the whole loop over DDS with lockstep pacing while it steps
  (the sim bridge's step rate over 3 kHz; the processes' start-up left out);
- ``offline_rtf``: real-time factor of the offline experiment, bags written, measured in a new
  process (as ``flexbase-experiment`` starts) from the start of its worker processes;
- ``loop_floor``: the machine's own floor, measured in the same run: the controller's deadline loop
  with an empty cycle and nothing beside it (rate, period jitter p99, missed fraction), against
  which the ``loop`` figures are judged;
- ``machine``: the CPU model and the number of cores that produced the figures, and its ``interruptions``:
  how often and for how long it takes the CPU from a thread that only reads the clock (2 s on the
  controller's CPU right after the laws' cycles, ``machine_interruptions``), with the cycle length above
  which they set a cycle's p99.

``--compare-loops`` runs only the loop figure, once per loop mode; ``--loop-floor`` runs the
controller's deadline loop with an empty cycle and nothing beside it: what the machine itself
allows any 3 kHz loop; ``--interruptions`` only the machine's interruptions (10 s);
``--offline-parts`` only where one step of the offline loop goes (``offline_step_parts``).

Shared machines are noisy: compare ratios and percentiles from one run, not absolute
numbers across runs.
"""

from __future__ import annotations

import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin

from flexbase_control.core.laws.params import LAW_NAMES
from flexbase_control.study.processes import (
    EXPERIMENT_CPU_DMA_LATENCY_US,
    DiagnosticsListener,
    NodeSystem,
    ros_environment,
    status_named,
)

_LOCAL = pin.ReferenceFrame.LOCAL
#: the rate of the control loop and of a lockstep bridge's steps in the scenarios
CONTROL_RATE_HZ = 3000.0


def kernel_floor_us(model_file: str = "miro_linear_guide.xml", repeats: int = 20000) -> float:
    """Median of the five pinocchio calls every cycle needs, in microseconds."""
    return kernel_floor_percentiles(model_file, repeats)[0]


def kernel_floor_percentiles(model_file: str = "miro_linear_guide.xml", repeats: int = 20000) -> tuple[float, float]:
    """Median and p99 of the five pinocchio calls every cycle needs, in microseconds: the p99 over the median is
    how much this machine's own noise stretches a fixed amount of work at the tail, beside the laws' p99."""
    from flexbase_control.core.model import RobotModel

    robot = RobotModel(model_file)
    model, data = robot.model, robot.create_data()
    rng = np.random.default_rng(0)
    q = np.concatenate([np.zeros(robot.nb), rng.uniform(robot.lower_limits, robot.upper_limits) * 0.5])
    v = rng.normal(size=robot.nv) * 0.3
    frame = robot.ee_frame_id
    samples = np.empty(repeats)
    clock = time.perf_counter_ns
    for i in range(repeats):
        t0 = clock()
        pin.computeAllTerms(model, data, q, v)
        pin.computeCoriolisMatrix(model, data, q, v)
        pin.computeJointJacobiansTimeVariation(model, data, q, v)
        pin.updateFramePlacements(model, data)
        pin.getFrameJacobian(model, data, frame, _LOCAL)
        samples[i] = clock() - t0
    return float(np.median(samples) / 1e3), float(np.percentile(samples, 99) / 1e3)


def _trajectory(scenario_name: str, cycles: int) -> tuple[list[tuple], np.ndarray]:
    """(t, q_m, dq_m, BaseInput, markers) of a real closed loop (PA, estimated state) to replay, and the
    camera marker's position at b = 0."""
    from flexbase_control.study.experiment import OfflineLoop, Scenario

    loop = OfflineLoop(Scenario.load(scenario_name), "pa", state_source="estimated")
    states = []
    for _ in range(cycles):
        rec = loop.step()
        states.append((rec.t_s, rec.q_m, rec.dq_m, rec.base, rec.markers))
    return states, loop.plant.marker_origin


#: a cycle at least this much longer than its median was slowed by something outside it: twice the shortest gap
#: counted as one of the machine's interruptions (INTERRUPTION_THRESHOLD_US)
SLOWED_BY_US = 10.0


def law_cycle_times(states: list[tuple], scenario_name: str) -> dict[str, dict[str, float]]:
    """Per law: ControllerCore.step times (us) over the replayed states, p50 / p99 / max, and the share of cycles
    longer than their median by SLOWED_BY_US or more (``slowed_share``; to read beside the machine's
    interruptions, which slow a share of about their rate times the cycle's length)."""
    from flexbase_control.core.controller import ControllerCore
    from flexbase_control.core.stiffness import stiffness_from_config
    from flexbase_control.study.experiment import Scenario

    scenario = Scenario.load(scenario_name)
    robot = scenario.robot_model()
    stiffness = stiffness_from_config(scenario.stiffness_config, robot.nb)
    clock = time.perf_counter_ns
    out = {}
    for law in LAW_NAMES:
        params = {**scenario.controller, "law": law, "enable.mode": "always"}
        core = ControllerCore(robot, stiffness, params, rate_hz=3000.0)
        samples = np.empty(len(states))
        for i, (t, q_m, dq_m, base, _) in enumerate(states):
            t0 = clock()
            core.step(t, q_m, dq_m, base)
            samples[i] = clock() - t0
        samples /= 1e3
        out[law] = {"p50_us": float(np.percentile(samples, 50)), "p99_us": float(np.percentile(samples, 99)),
                    "max_us": float(samples.max()), "slowed_share": slowed_share(samples)}
    return out


def slowed_share(samples_us: np.ndarray) -> float:
    """The share of the cycles (times in us) longer than their median by SLOWED_BY_US or more."""
    return float(np.mean(samples_us >= np.median(samples_us) + SLOWED_BY_US))


def estimator_update_times(states: list[tuple], scenario_name: str, marker_origin: np.ndarray,
                           imm_backend: str | None = None) -> dict[str, float]:
    """add_measurement + estimate per marker (us) on the trajectory's markers (with the scenario's filter, or
    its IMM run by ``imm_backend``).

    The arm's CoM is fed every cycle, untimed, as the offline loop and the estimator node feed it, so that
    the timed update interpolates a moving arm's input as it does in a run.
    """
    from flexbase_control.core.coordinates import ArmCom
    from flexbase_control.core.stiffness import stiffness_from_config
    from flexbase_control.study.experiment import Scenario, build_estimator

    scenario = Scenario.load(scenario_name)
    if imm_backend is not None:
        scenario.estimator = {**scenario.estimator, "imm_backend": imm_backend}
    robot = scenario.robot_model()
    estimator = build_estimator(scenario, robot, stiffness_from_config(scenario.stiffness_config, robot.nb))
    arm_com = ArmCom(robot)
    origin = marker_origin
    S = robot.base_axes
    clock = time.perf_counter_ns
    samples = []
    for t, q_m, dq_m, _, markers in states:
        r, r_dot = arm_com(q_m, dq_m)
        estimator.set_arm_com(t, r, r_dot)
        for meas in markers:
            t0 = clock()
            estimator.add_measurement(meas.stamp_s, S.T @ (meas.position - origin), now_s=t)
            estimator.estimate(t)
            samples.append(clock() - t0)
    samples = np.array(samples) / 1e3
    return {"p50_us": float(np.percentile(samples, 50)), "p99_us": float(np.percentile(samples, 99))}


def offline_rtf(duration_s: float) -> float:
    """Simulated seconds per wall second of flexbase-experiment --transport offline (bags written), all laws,
    one worker process per core (``--jobs`` = the number of cores)."""
    from flexbase_control.core.controller import compile_kernels
    from flexbase_control.study.executor import open_executor
    from flexbase_control.study.experiment import run_offline_task

    compile_kernels()  # loading the compiled kernels is start-up, as the local executor does before forking
    with tempfile.TemporaryDirectory() as tmp:
        wall0 = time.perf_counter()
        with open_executor(os.cpu_count() or 1) as workers:
            results = workers.map(run_offline_task, [("release", (), law, Path(tmp), duration_s, "estimated")
                                                  for law in LAW_NAMES])
        return sum(r.simulated_s for r in results) / (time.perf_counter() - wall0)


#: what offline_step_parts times: each part's calls on the loop's own objects (attribute paths from the loop)
OFFLINE_STEP_PARTS = {
    "estimator": ("estimator.add_measurement", "estimator.estimate"),
    "plant": ("plant.set_torque", "plant.step"),
    "controller": ("core.step",),
    "arm CoM to the estimator": ("arm_com", "estimator.set_arm_com"),
    "camera": ("camera.observe",),
    "divergence check": ("diverged",),
}


def offline_step_parts(duration_s: float, law: str = "pa") -> dict[str, Any]:
    """Where one step of the offline loop goes: the release scenario, estimated state, one process.

    A first run drives the loop (experiment.drive) with each part of OFFLINE_STEP_PARTS wrapped in a
    timer (time.perf_counter, well under a microsecond per call) and nothing recorded: µs per step of
    each part, of the step's own code beside them ("rest": reading the plant's state, the records),
    and of the whole step. A second run of the same length writes the bag as flexbase-experiment does
    (experiment.run_offline, nothing wrapped): µs per step with the bag, and the bag's share of it.
    """
    from collections import Counter

    from flexbase_control.core.controller import compile_kernels
    from flexbase_control.study.experiment import OfflineLoop, Scenario, drive, frozen_collector, run_offline

    compile_kernels()
    scenario = Scenario.load("release")
    loop = OfflineLoop(scenario, law, state_source="estimated")
    spent: Counter[str] = Counter()

    def timed(part: str, call):
        def wrapper(*args, **kwargs):
            start = time.perf_counter()
            try:
                return call(*args, **kwargs)
            finally:
                spent[part] += time.perf_counter() - start
        return wrapper

    for part, paths in OFFLINE_STEP_PARTS.items():
        for path in paths:
            *owners, name = path.split(".")
            owner = loop
            for attribute in owners:
                owner = getattr(owner, attribute)
            setattr(owner, name, timed(part, getattr(owner, name)))
    with frozen_collector():
        start = time.perf_counter()
        drive(loop, duration_s, lambda _k, _record: None)
        wall = time.perf_counter() - start
    steps = max(1, round(loop.plant.time_s * loop.rate_hz))
    with tempfile.TemporaryDirectory() as tmp:
        with_bag = run_offline(Scenario.load("release"), law, Path(tmp), duration_s=duration_s)
    with_bag_us = with_bag.wall_s / max(1, round(with_bag.simulated_s * loop.rate_hz)) * 1e6
    parts = {part: spent[part] / steps * 1e6 for part in OFFLINE_STEP_PARTS}
    step_us = wall / steps * 1e6
    parts["rest"] = step_us - sum(parts.values())
    return {"law": law, "steps": steps, "parts_us_per_step": parts, "step_us": step_us,
            "with_bag_us_per_step": with_bag_us, "bag_share": max(0.0, 1.0 - step_us / with_bag_us),
            "machine": machine_figures()}


def offline_rtf_fresh(duration_s: float) -> float:
    """``offline_rtf`` measured in a new Python process, as ``flexbase-experiment`` starts: what this process
    loaded before (rclpy for the loop figures, which makes workers spawn instead of fork) changes nothing."""
    code = "import sys; from flexbase_control.study.bench import offline_rtf; print(offline_rtf(float(sys.argv[1])))"
    done = subprocess.run([sys.executable, "-c", code, str(duration_s)], capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise RuntimeError(f"offline real-time factor: the run failed:\n{done.stderr.strip()}")
    return float(done.stdout.strip().splitlines()[-1])


# ---------------------------------------------------------------------------------------------- over DDS

def _cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process, s (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _ros_system(duration_s: float, pacing: str, out: Path, controller_params: dict | None = None,
                estimator_params: dict | None = None) -> dict[str, Any]:
    """Run the four nodes on the release scenario (parameters of the controller and the estimator added); the
    controller's whole-run loop figures and CPU use."""
    import yaml

    from flexbase_control.study.experiment import Scenario
    from flexbase_control.study.ros_runs import run_parameters

    scenario = Scenario.load("release")
    run = run_parameters("pa", out / "bag", duration_s, pacing)
    run["controller"]["ros__parameters"].update({"diagnostics_period_s": 0.5, **(controller_params or {})})
    if estimator_params:
        run.setdefault("estimator", {}).setdefault("ros__parameters", {}).update(estimator_params)
    run_file = out / "run.yaml"
    run_file.write_text(yaml.safe_dump(run))
    env = ros_environment(None if "ROS_DOMAIN_ID" in os.environ else 150 - os.getpid() % 40)
    # listening before the nodes start: on a loaded machine a listener created after their bring-up was not yet
    # matched with every node's /diagnostics when a short run ended, and lost their statuses
    listener = DiagnosticsListener(env)
    try:
        return _run_system([*scenario.files, run_file], out, env, duration_s, listener)
    finally:
        listener.close()


def _run_system(param_files: list, out: Path, env: dict[str, str], duration_s: float,
                listener: DiagnosticsListener) -> dict[str, Any]:
    """The nodes' run of _ros_system, with the statuses the listener received."""
    diagnostics: dict[str, dict[str, str]] = {}
    with NodeSystem(param_files, out, env) as system:
        procs = system.processes
        cpu0 = {name: _cpu_seconds(p.pid) for name, p in procs.items()}
        wall0 = time.monotonic()
        cpu_seconds = dict(cpu0)
        cpu_wall = dict.fromkeys(procs, wall0)

        def sample() -> None:
            listener.spin(0.2, diagnostics)
            for name, p in procs.items():  # sampled while they run: a process that ended takes its figures along
                try:
                    cpu_seconds[name], cpu_wall[name] = _cpu_seconds(p.pid), time.monotonic()
                except (FileNotFoundError, ProcessLookupError):
                    pass

        system.wait_for_bridge(60 + 40 * duration_s, while_waiting=sample)
        wall = time.monotonic() - wall0
        cpu = {name: 100.0 * (cpu_seconds[name] - cpu0[name]) / max(cpu_wall[name] - wall0, 1e-9) for name in procs}
        listener.spin(0.6, diagnostics)
    return {"diagnostics": diagnostics, "cpu_percent": cpu, "wall_s": wall}


#: how the benchmark runs the controller's loop: its own thread with absolute deadlines, pinned to the
#: last CPU at SCHED_FIFO priority where permitted (the node falls back to normal scheduling with a
#: warning where not), idle CPUs polling while it runs (as the experiments' controller, ros_runs.run_parameters);
#: `flexbase-bench --compare-loops` compares this with the rclpy timer
LOOP_SETTINGS = {"mode": "thread", "cpu": -1, "realtime_priority": 50,
                 "cpu_dma_latency_us": EXPERIMENT_CPU_DMA_LATENCY_US}

#: how the benchmark runs the estimator's marker loop beside it: pinned to the first CPU at a SCHED_FIFO priority
#: below the controller's (as on a robot); at normal priority, on two cores, it took several markers per wake-up
#: and PA fell back to CI in a third of the cycles (docs/performance.md)
ESTIMATOR_LOOP_SETTINGS = {"cpu": 0, "realtime_priority": 40}


def _last_cpu() -> int:
    """The CPU a benchmarked loop is pinned to (the last one), or -1 (no pinning) on a single core."""
    count = os.cpu_count() or 1
    return count - 1 if count > 1 else -1


def loop_figures(duration_s: float, loop: dict[str, Any] | None = None,
                 estimator_params: dict | None = None) -> dict[str, Any]:
    """The controller node at 3 kHz beside the realtime sim bridge, estimator (ESTIMATOR_LOOP_SETTINGS, its
    parameters added) and recorder."""
    settings = dict(loop or LOOP_SETTINGS)
    if settings.get("cpu") == -1 and settings.get("mode") == "thread":
        settings["cpu"] = _last_cpu()
    estimator_loop = dict(ESTIMATOR_LOOP_SETTINGS, cpu=ESTIMATOR_LOOP_SETTINGS["cpu"] if _last_cpu() > 0 else -1)
    estimator = {"loop": estimator_loop, **(estimator_params or {})}
    with tempfile.TemporaryDirectory() as tmp:
        result = _ros_system(duration_s, "realtime", Path(tmp), {"loop": settings}, estimator)
    loop = status_named(result["diagnostics"], "control loop")
    if not loop:
        raise RuntimeError("no diagnostics from the controller's control loop")
    return {"rate_hz": float(loop["rate_hz_run"]), "period_jitter_p99_us": float(loop["period_jitter_p99_us_run"]),
            "missed_ratio": float(loop["missed_ratio_run"]), "cpu_percent": result["cpu_percent"],
            **system_figures(result["diagnostics"])}


def system_figures(diagnostics: dict[str, dict[str, str]]) -> dict[str, Any]:
    """What the realtime system did while the loop was timed, from the nodes' last diagnostics.

    ``mode_shares``: the controller's cycles in each mode (``run``: the law under test; ``fallback``: CI
    holding the pose because the base estimate was stale or lost; a loop that keeps its deadlines while
    the law does not run is no figure of the law). ``estimates_per_marker``: the estimator's answers to
    markers per marker the bridge published (1 when it keeps up; below 1 when it takes several markers per
    wake-up). ``bridge_real_time_factor``: the bridge's steps per second over the run / 3000.
    """
    loop = status_named(diagnostics, "control loop")
    estimator = status_named(diagnostics, "base estimator")
    bridge = status_named(diagnostics, "sim_bridge")
    counts = {key.removeprefix("cycles_in_"): int(value) for key, value in loop.items() if key.startswith("cycles_in_")}
    total = sum(counts.values())
    if not counts or total <= 0 or not estimator or not bridge:
        raise RuntimeError("the controller's, estimator's or sim bridge's diagnostics lack the run's counts")
    markers = int(bridge["markers_published"])
    answers = int(estimator["published"]) - int(estimator["published_idle"])
    return {"mode_shares": {mode: count / total for mode, count in counts.items()},
            "estimates_per_marker": answers / markers if markers else 0.0,
            "bridge_real_time_factor": float(bridge["rate_hz_run"]) / CONTROL_RATE_HZ}


def loop_floor(duration_s: float) -> dict[str, float]:
    """The controller's deadline loop (realtime.run_at_rate) with an empty cycle, no ROS, nothing beside it.

    What this machine allows any 3 kHz loop: its wake-up latency and the time the hypervisor takes the
    CPU away. Same tuning as ``loop_figures`` (pinned to the last CPU at SCHED_FIFO where permitted).
    """
    import threading

    from flexbase_control.core.realtime import CpuLatencyRequest, RateStats, run_at_rate, tune_thread

    stats = RateStats(1.0 / CONTROL_RATE_HZ)
    latency = CpuLatencyRequest()
    warnings: list[str] = latency.hold(LOOP_SETTINGS["cpu_dma_latency_us"])

    def body() -> None:
        warnings.extend(tune_thread(_last_cpu(), LOOP_SETTINGS["realtime_priority"]))
        end = time.monotonic() + duration_s
        run_at_rate(1.0 / CONTROL_RATE_HZ, lambda: None, lambda: time.monotonic() < end, stats)

    thread = threading.Thread(target=body, name="loop-floor")
    try:
        thread.start()
        thread.join()
    finally:
        latency.release()
    for warning in warnings:
        print(f"flexbase-bench: {warning}", file=sys.stderr)
    run = stats.run_summary()
    return {"rate_hz": run["rate_hz_run"], "period_jitter_p99_us": run["period_jitter_p99_us_run"],
            "missed_ratio": run["missed_ratio_run"]}


#: a gap longer than this between two readings of the clock, by a thread that does nothing else, is the machine
#: taking the CPU away: such a thread reads the clock every 0.2 us or so, and on the 2-core AMD EPYC VM of
#: docs/performance.md its gaps fall into two groups, 1-5 us and 8-100 us, with few in between
INTERRUPTION_THRESHOLD_US = 5.0


def spin_gaps(duration_s: float, threshold_us: float = INTERRUPTION_THRESHOLD_US,
              clock: Any = time.perf_counter_ns) -> tuple[np.ndarray, float]:
    """Read ``clock`` (ns) back to back for ``duration_s``: the gaps between readings longer than ``threshold_us``
    (us) and the seconds the reading lasted."""
    threshold_ns, gaps = threshold_us * 1e3, []
    first = last = clock()
    end = first + duration_s * 1e9
    while last < end:
        now = clock()
        if now - last > threshold_ns:
            gaps.append(now - last)
        last = now
    return np.asarray(gaps, dtype=float) / 1e3, (last - first) / 1e9


def interruption_figures(gaps_us: np.ndarray, elapsed_s: float) -> dict[str, float | None]:
    """How often and how long the machine took the CPU from a spinning thread (``spin_gaps``'s result).

    ``cycle_hit_in_1_percent_us`` is the cycle length that one in a hundred cycles sees interrupted at this
    rate: a cycle longer than it has its p99 set by the machine's interruptions, whatever it computes (None when
    the thread was never interrupted).
    """
    if elapsed_s <= 0:
        raise ValueError(f"elapsed_s: expected a positive duration, got {elapsed_s}")
    per_s = len(gaps_us) / elapsed_s
    some = len(gaps_us) > 0
    return {"per_s": per_s,
            "p50_us": float(np.percentile(gaps_us, 50)) if some else 0.0,
            "p99_us": float(np.percentile(gaps_us, 99)) if some else 0.0,
            "lost_ratio": float(gaps_us.sum()) / 1e6 / elapsed_s,
            "cycle_hit_in_1_percent_us": 1e6 * 0.01 / per_s if some else None}


def machine_interruptions(duration_s: float) -> dict[str, float | None]:
    """``interruption_figures`` of a thread pinned to the CPU the controller's loop runs on (the last), at normal
    priority: a SCHED_FIFO thread that never sleeps would meet the kernel's throttling of real-time threads
    instead of the machine's own interruptions."""
    import threading

    from flexbase_control.core.realtime import tune_thread

    result: list[tuple[np.ndarray, float]] = []

    def body() -> None:
        for warning in tune_thread(_last_cpu(), 0):
            print(f"flexbase-bench: {warning}", file=sys.stderr)
        result.append(spin_gaps(duration_s))

    thread = threading.Thread(target=body, name="interruptions")
    thread.start()
    thread.join()
    if not result:
        raise RuntimeError("the interruptions' measuring thread ended without a result (its error is above)")
    return interruption_figures(*result[0])


def lockstep_rtf(duration_s: float) -> float:
    """Simulated seconds per wall second of the closed loop over DDS with lockstep pacing, while it steps.

    The sim bridge's whole-run step rate over the control rate: the start-up of the four
    processes (imports, discovery, several seconds) is not part of the loop and is left out.
    """
    with tempfile.TemporaryDirectory() as tmp:
        result = _ros_system(duration_s, "lockstep", Path(tmp))
    bridge = status_named(result["diagnostics"], "sim_bridge")
    if "rate_hz_run" not in bridge:
        raise RuntimeError("no whole-run step rate in the sim bridge's diagnostics")
    return float(bridge["rate_hz_run"]) / CONTROL_RATE_HZ


def run(quick: bool = False) -> dict[str, Any]:
    """Every figure of the benchmark, in the JSON shape of docs/performance.md."""
    cycles = 20_000 if quick else 30_000
    floor, floor_p99 = kernel_floor_percentiles()
    states, marker_origin = _trajectory("release", cycles)
    laws = law_cycle_times(states, "release")
    for figures in laws.values():
        figures["ratio_to_floor"] = figures["p99_us"] / floor
    # right after the laws' cycles, so that the two meet the machine in the same state
    interruptions = machine_interruptions(2.0)
    duration = 10.0 if quick else 30.0
    return {
        "kernel_floor_us": floor,
        "kernel_floor_p99_us": floor_p99,
        "laws": laws,
        "estimator": estimator_update_times(states, "release", marker_origin),
        "estimator_compiled_imm": estimator_update_times(states, "release", marker_origin, "compiled"),
        "loop": loop_figures(duration),
        "loop_floor": loop_floor(duration),
        "lockstep_rtf": lockstep_rtf(3.0 if quick else 10.0),
        "offline_rtf": offline_rtf_fresh(1.0 if quick else 3.0),
        "machine": {**machine_figures(), "interruptions": interruptions},
    }


def machine_figures() -> dict[str, Any]:
    """The CPU model and core count of this machine, as the JSON gives them beside every figure."""
    return {"cpu": cpu_model(), "cores": os.cpu_count() or 1}


def cpu_model() -> str:
    """The CPU's model name (Linux /proc/cpuinfo), or the platform's processor string."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def machine() -> str:
    """A one-line description of this machine."""
    return (f"{os.cpu_count()} cores, {cpu_model()}, {platform.system()} {platform.release()}, "
            f"Python {platform.python_version()}")


def _floor_tail(figures: dict[str, Any]) -> str:
    """The floor's own p99 where the figures have it (runs before it was measured do not)."""
    p99 = figures.get("kernel_floor_p99_us")
    return "" if p99 is None else f" (its own p99 {p99:.1f} us, {p99 / figures['kernel_floor_us']:.2f} x)"


def _interruptions_row(interruptions: dict[str, Any]) -> str:
    """The table's row of the machine's interruptions (``machine_interruptions``)."""
    i, limit = interruptions, interruptions["cycle_hit_in_1_percent_us"]
    tail = "" if limit is None else f" (they set the p99 of any cycle longer than {limit:.0f} us)"
    return (f"| machine's interruptions of a spinning thread: rate, p50 / p99, time lost | {i['per_s']:.0f} /s, "
            f"{i['p50_us']:.0f} / {i['p99_us']:.0f} us, {100 * i['lost_ratio']:.2f} %{tail} |")


def render(figures: dict[str, Any]) -> str:
    """The benchmark as a Markdown table."""
    lines = [f"machine: {machine()}", "", "| figure | value |", "|---|---|",
             f"| kernel floor | {figures['kernel_floor_us']:.1f} us{_floor_tail(figures)} |"]
    for law, f in figures["laws"].items():
        lines.append(f"| {law.upper()} cycle p50 / p99 / max | {f['p50_us']:.1f} / {f['p99_us']:.1f} / "
                     f"{f['max_us']:.1f} us ({f['ratio_to_floor']:.1f} x floor at p99; "
                     f"{100 * f['slowed_share']:.2f} % of cycles slowed by 10 us or more) |")
    e = figures["estimator"]
    lines.append(f"| estimator update p50 / p99 | {e['p50_us']:.1f} / {e['p99_us']:.1f} us |")
    e = figures.get("estimator_compiled_imm")
    if e is not None:
        lines.append(f"| estimator update, `imm_backend: compiled`, p50 / p99 | {e['p50_us']:.1f} / "
                     f"{e['p99_us']:.1f} us |")
    loop, floor = figures["loop"], figures["loop_floor"]
    cpu = ", ".join(f"{k} {v:.0f} %" for k, v in loop["cpu_percent"].items())
    shares = " / ".join(f"{100 * loop['mode_shares'].get(mode, 0.0):.1f}"
                        for mode in ("run", "fallback", "hold", "safe"))
    lines += [f"| loop rate | {loop['rate_hz']:.1f} Hz |",
              f"| loop period jitter p99 | {loop['period_jitter_p99_us']:.0f} us |",
              f"| loop missed deadlines | {100 * loop['missed_ratio']:.3f} % |",
              f"| machine's loop floor (empty cycle): rate, jitter p99, missed | "
              f"{floor['rate_hz']:.1f} Hz, {floor['period_jitter_p99_us']:.0f} us, "
              f"{100 * floor['missed_ratio']:.3f} % |",
              _interruptions_row(figures["machine"]["interruptions"]),
              f"| CPU per process | {cpu} |",
              f"| loop: cycles in run / fallback / hold / safe | {shares} % |",
              f"| loop: estimates published per marker | {loop['estimates_per_marker']:.2f} |",
              f"| loop: sim bridge real-time factor | {loop['bridge_real_time_factor']:.2f} |",
              f"| lockstep real-time factor | {figures['lockstep_rtf']:.2f} |",
              f"| offline real-time factor (bags written) | {figures['offline_rtf']:.2f} |"]
    return "\n".join(lines)


