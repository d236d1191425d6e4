# SPDX-License-Identifier: BSD-3-Clause
"""Run the paper's scenarios for several laws and record them as rosbag2 bags: ``flexbase-experiment``.

Two transports run the same law objects (flexbase_control.core.controller.ControllerCore):

- ``offline``: one process steps the MuJoCo plant at 3 kHz and calls the camera model, the
  estimator and the controller directly; deterministic and faster than real time;
- ``ros``: the sim bridge, estimator, controller and recorder nodes as separate processes over DDS.

Each law gets ``DIR/<law>/bag`` with the contract topics (README.md, "Topics"), stamped in
simulation time; ``DIR/metrics.json`` is then computed from the bags by flexbase_control.study.analysis.
"""

from __future__ import annotations

import gc
import json
import math
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from flexbase_control.bag import BagWriter
from flexbase_control.core.controller import BaseInput, ControllerCore
from flexbase_control.core.coordinates import ArmCom
from flexbase_control.core.estimation import BaseEstimator, EstimatorConfig
from flexbase_control.core.model import ModelError, RobotModel
from flexbase_control.core.stiffness import stiffness_from_config
from flexbase_control.paths import resolve_config, resolve_model
from flexbase_control.study.config import ConfigError, check_files, declared_parameters, node_parameters, section
from flexbase_control.topics import TOPIC_BASE_STATE, TOPIC_BASE_TRUTH, TOPIC_MOMENTUM
from sim_bridge.scenario import ScenarioError, scenario_camera, scenario_plant

SCENARIOS = ("release", "disturbance")
#: a run whose base leaves this envelope (m from the rest point) or whose joints spin faster
#: than this (rad/s) is stopped and reported as diverged
DIVERGED_BASE_M = 0.3
DIVERGED_JOINT_SPEED_RAD_S = 30.0


class ExperimentError(RuntimeError):
    """An experiment that could not be run, with the reason."""


@dataclass
class Scenario:
    """A scenario's parameters, per node, merged from its preset, its gains file and the user's files."""

    name: str
    files: list[Path]
    bridge: dict[str, Any]
    estimator: dict[str, Any]
    controller: dict[str, Any]
    experiment: dict[str, Any]
    #: what the files' check let pass with allow_unknown_parameters (flexbase_control.study.config.check_files)
    warnings: list[str] = field(default_factory=list)

    @classmethod
    def load(cls, name: str, extra_files: Sequence[str | Path] = ()) -> Scenario:
        """The preset ``config/scenario_<name>.yaml``, its gains file, then ``extra_files`` (later wins).

        Every file is checked as the nodes would check it (unknown sections and names, types,
        rules) and the robot models must load (the simulation's file, the controller's model with
        its ``robot.*`` parameters), before anything runs, on either transport.
        """
        if name not in SCENARIOS:
            raise ExperimentError(f"--scenario: unknown scenario {name!r} (known: {', '.join(SCENARIOS)})")
        try:
            preset = resolve_config(f"scenario_{name}.yaml")
            try:
                extra = [resolve_config(f) for f in extra_files]
            except FileNotFoundError as exc:
                raise ConfigError(f"--config: {exc}") from None
            experiment = node_parameters([preset, *extra], "experiment")
            gains = resolve_config(experiment.get("gains", "gains_table1.yaml"))
            files = [gains, preset, *extra]
            warnings = check_files(files)
            scenario = cls(name, files, *(declared_parameters(files, node)
                                          for node in ("sim_bridge", "estimator", "controller", "experiment")),
                           warnings)
            resolve_model(scenario.plant_model_file)
            try:  # the controller's and the estimator's model, as the nodes would load it
                scenario.robot_model()
            except ModelError as exc:
                raise ConfigError(f"controller: {exc}") from None
            return scenario
        except (ConfigError, FileNotFoundError) as exc:
            raise ExperimentError(str(exc)) from None

    @property
    def model_file(self) -> str:
        """The controller's robot model file (the simulation's unless the controller is given its own)."""
        return self.controller.get("model_file", self.bridge.get("model_file"))

    @property
    def plant_model_file(self) -> str:
        """The simulation's model file (MJCF): what the bags' task errors are measured on."""
        return self.bridge.get("model_file", self.model_file)

    def robot_model(self) -> RobotModel:
        """The robot model of the controller and the estimator: their ``model_file`` (or
        ``robot_description``) and ``robot.*`` parameters, as the nodes read them."""
        return RobotModel.from_parameters({**self.controller, "model_file": self.model_file})

    @property
    def stiffness_config(self) -> dict[str, Any]:
        """The plant's spring (the sim bridge's parameters), as its YAML mapping."""
        return section(self.bridge, "stiffness")

    @property
    def model_stiffness_config(self) -> dict[str, Any]:
        """The spring the controller and the estimator assume (theirs, else the plant's), as its YAML mapping.

        The same unless a study gives the plant another spring than the model's (a plant variant).
        """
        return section(self.controller, "stiffness") or self.stiffness_config

    @property
    def start_s(self) -> float:
        """When the excitation starts: the release of the base, or the start of the disturbance."""
        key = "release.time_s" if self.name == "release" else "disturbance.start_s"
        return float(self.bridge.get(key, 0.0))

    @property
    def start_event(self) -> str:
        """The scenario's excitation in words, for messages."""
        return "the release" if self.name == "release" else "the disturbance"

    def duration_s(self, override: float | None) -> float:
        """The run length: the command line's, else the preset's; it must reach past the excitation's start.

        The metrics are taken after the start (release or disturbance onset): a run that ends
        before it could only fail once simulated.
        """
        value = override if override is not None else self.experiment.get("duration_s", 10.0)
        if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
            raise ExperimentError(f"--duration: expected a positive number of seconds, got {value!r}")
        if value <= self.start_s:
            raise ExperimentError(f"--duration: {value:g} s ends before {self.start_event} starts at "
                                  f"{self.start_s:g} s; give more than {self.start_s:g} s")
        return float(value)


@dataclass
class RunResult:
    """What one law's run produced."""

    law: str
    bag: Path
    diverged: bool
    simulated_s: float
    wall_s: float
    notes: list[str] = field(default_factory=list)

    @property
    def real_time_factor(self) -> float:
        """Simulated seconds per wall-clock second."""
        return self.simulated_s / self.wall_s if self.wall_s > 0 else math.inf


def build_plant(scenario: Scenario):
    """The MuJoCo plant of a scenario, reset to its initial state with its events scheduled.

    Built by sim_bridge.scenario from the bridge's own parameters, so both transports simulate
    the same scenario.
    """
    params = {"initial.q_m_rad": scenario.controller.get("task.q_desired_rad"), **scenario.bridge,
              "rate_hz": float(scenario.controller.get("rate_hz", 3000.0))}
    try:
        return scenario_plant(params)
    except ScenarioError as exc:
        raise ExperimentError(str(exc)) from None


def build_estimator(scenario: Scenario, robot: RobotModel, stiffness):
    """The base-state estimator of a scenario, from the estimator node's parameters."""
    known = set(EstimatorConfig.__dataclass_fields__)
    config = EstimatorConfig.from_mapping({k: v for k, v in scenario.estimator.items() if k in known})
    return BaseEstimator(config, nb=robot.nb, m_b=robot.m_b, m_r=robot.m_r, weight=robot.weight_on_base(),
                         stiffness=stiffness)


def custom_data(scenario: Scenario, law: str, robot: RobotModel, b_rest: np.ndarray, transport: str,
                state_source: str, diverged: bool, core: ControllerCore | None = None) -> dict[str, str]:
    """The scenario facts an analysis needs, stored in the bag's metadata (string values, JSON arrays)."""
    facts = {
        "law": law, "scenario": scenario.name, "model_file": Path(scenario.plant_model_file).name,
        "controller_model": robot.source,
        "b_rest_m": json.dumps(b_rest.tolist()), "base_axes": json.dumps(robot.base_axes.tolist()),
        "q_desired_rad": json.dumps(list(map(float, scenario.controller.get("task.q_desired_rad")))),
        "effort_limits_nm": json.dumps(robot.effort_limits.tolist()), "t_start_s": repr(scenario.start_s),
        "diverged": "true" if diverged else "false", "stiffness": json.dumps(scenario.stiffness_config),
        "transport": transport, "state_source": state_source,
        "guide_viscous_ns_per_m": json.dumps(scenario.bridge.get("guide_viscous_ns_per_m")),
        "guide_stiction_n": json.dumps(scenario.bridge.get("guide_stiction_n")),
    }
    if core is not None:
        facts["gains"] = json.dumps(core.gains)
    return facts


@dataclass
class StepRecord:
    """What one control cycle of the offline loop saw and did (arrays are this cycle's own)."""

    t_s: float
    q_m: np.ndarray
    dq_m: np.ndarray
    b: np.ndarray
    db: np.ndarray
    tau: np.ndarray
    applied: np.ndarray
    base: BaseInput | None
    markers: list
    estimates: list
    mode: str


class OfflineLoop:
    """The closed loop of one law in one process: plant, camera, estimator and controller, at 3 kHz.

    ``state_source`` "estimated" feeds the controller from the estimator on the camera model,
    as on the real robot; "truth" from the simulator's true base state and momentum (with
    p_dot = F(b), p_ddot = -Hess psi(b) b_dot).  ``controller_params`` override the
    scenario's controller parameters (gains for a sweep, for example).
    """

    def __init__(self, scenario: Scenario, law: str, *, state_source: str = "estimated",
                 controller_params: dict[str, Any] | None = None):
        if state_source not in ("estimated", "truth"):
            raise ExperimentError(f"--state: expected truth or estimated, got {state_source!r}")
        self.scenario = scenario
        self.law = law
        self.state_source = state_source
        self.robot = robot = scenario.robot_model()
        # the controller's and the estimator's spring: a plant variant changes only the sim bridge's
        self.stiffness = stiffness_from_config(scenario.model_stiffness_config, robot.nb)
        self.plant = build_plant(scenario)
        self.rate_hz = float(scenario.controller.get("rate_hz", 3000.0))
        params = {**scenario.controller, **(controller_params or {}), "law": law}
        self.core = ControllerCore(robot, self.stiffness, params, rate_hz=self.rate_hz)
        self.estimator = build_estimator(scenario, robot, self.stiffness) if state_source == "estimated" else None
        self.camera = scenario_camera(scenario.bridge)
        self.arm_com = ArmCom(robot)
        self.base: BaseInput | None = None
        self.base_stamp_s = -math.inf

    def step(self) -> StepRecord:
        """Run one control cycle and advance the plant by one period."""
        plant, robot = self.plant, self.robot
        S = robot.base_axes
        t = plant.time_s
        q_m, dq_m = plant.q_m, plant.dq_m
        b_true, db_true = plant.b, plant.db
        estimator = self.estimator
        if estimator is not None:
            r, r_dot = self.arm_com(q_m, dq_m)
            estimator.set_arm_com(t, r, r_dot)
        markers = self.camera.observe(t, plant.marker_position())
        estimates = []
        if estimator is not None:
            for meas in markers:
                estimator.add_measurement(meas.stamp_s, S.T @ (meas.position - plant.marker_origin), now_s=t)
            if markers:
                est = estimator.estimate(t)
                estimates.append(est)
                self.base = BaseInput(est.b, est.b_dot, est.p, est.p_dot, est.p_ddot, est.health)
                self.base_stamp_s = t
        else:
            self.base = BaseInput(b_true, db_true, plant.momentum(),
                                  robot.weight_on_base() - self.stiffness.gradient(b_true),
                                  -self.stiffness.hessian(b_true) @ db_true)
            self.base_stamp_s = t
        tau = self.core.step(t, q_m, dq_m, self.base, joint_age_s=0.0, base_age_s=t - self.base_stamp_s)
        applied = plant.set_torque(tau)
        record = StepRecord(t, q_m, dq_m, b_true, db_true, tau, applied, self.base, markers, estimates,
                            self.core.mode)
        plant.step()
        return record

    def diverged(self) -> str | None:
        """Why the run left the sane envelope, or None."""
        plant = self.plant
        base_error = np.abs(plant.b - plant.b_rest).max()
        joint_speed = np.abs(plant.dq_m).max()
        # one test on the usual path: NaN fails both comparisons, so a non-finite state cannot slip through
        if base_error <= DIVERGED_BASE_M and joint_speed <= DIVERGED_JOINT_SPEED_RAD_S:
            return None
        if not (np.isfinite(base_error) and np.isfinite(joint_speed)):
            return "non-finite state"
        if base_error > DIVERGED_BASE_M:
            return f"|b - b_d| > {DIVERGED_BASE_M} m"
        return f"|q_dot| > {DIVERGED_JOINT_SPEED_RAD_S} rad/s"


@contextmanager
def frozen_collector() -> Iterator[None]:
    """The objects alive now (modules, models, the loop) left out of the garbage collector's passes meanwhile.

    A run allocates steadily, so the collector now and then walks every object of the process (scipy,
    rosbags, pinocchio and MuJoCo bring over 100,000: ~35 ms a pass on the benchmark's machine).
    Nothing frozen is lost: it is handed back to the collector when the block ends.
    """
    gc.freeze()
    try:
        yield
    finally:
        gc.unfreeze()


def drive(loop: OfflineLoop, duration_s: float, record: Callable[[int, StepRecord], None],
          progress: Callable[[float], None] | None = None) -> str | None:
    """Step the loop for ``duration_s``, handing each cycle to ``record(k, step)``: the one offline run loop.

    Stops early when the run leaves the sane envelope and returns why (None when it ran to the end).
    ``progress(t_s)`` is called once per simulated second.
    """
    every = round(loop.rate_hz)
    for k in range(round(duration_s * loop.rate_hz)):
        record(k, loop.step())
        reason = loop.diverged()
        if reason is not None:
            return reason
        if progress is not None and k and k % every == 0:
            progress(loop.plant.time_s)
    return None


def run_offline(scenario: Scenario, law: str, out_dir: Path, *, duration_s: float, state_source: str = "estimated",
                progress: Callable[[float], None] | None = None,
                controller_params: dict[str, Any] | None = None) -> RunResult:
    """One law through one scenario in a single process; the bag at ``out_dir/<law>/bag``."""
    loop = OfflineLoop(scenario, law, state_source=state_source, controller_params=controller_params)
    robot, plant = loop.robot, loop.plant
    S = robot.base_axes
    names = list(robot.arm_joint_names)
    truth_every = max(1, round(loop.rate_hz / 1000.0))
    bag_path = out_dir / law / "bag"
    bag_path.parent.mkdir(parents=True, exist_ok=True)
    if bag_path.exists():
        raise ExperimentError(f"{bag_path} exists: choose a new --out directory")
    diverged = False
    notes: list[str] = []
    wall0 = time.perf_counter()
    with frozen_collector(), BagWriter(bag_path) as bag:
        def record(k: int, rec: StepRecord) -> None:
            t = rec.t_s
            for meas in rec.markers:
                bag.marker_pose(meas.stamp_s, meas.position, log_time_s=t)
            for est in rec.estimates:
                bag.odometry(TOPIC_BASE_STATE, t, S @ est.b, S @ est.b_dot,
                             pose_covariance=_pose_cov(S, est.cov_b), twist_covariance=_pose_cov(S, est.cov_b_dot))
                bag.odometry(TOPIC_MOMENTUM, t, S @ est.p, S @ est.p_dot, angular=S @ est.p_ddot,
                             pose_covariance=_pose_cov(S, est.cov_p), twist_covariance=_pose_cov(S, est.cov_p_dot),
                             child_frame_id="momentum")
            if k % truth_every == 0:
                bag.odometry(TOPIC_BASE_TRUTH, t, S @ rec.b, S @ rec.db)
                if loop.estimator is None:
                    base = rec.base
                    bag.odometry(TOPIC_BASE_STATE, t, S @ base.b, S @ base.db)
                    bag.odometry(TOPIC_MOMENTUM, t, S @ base.p, S @ base.dp, angular=S @ base.ddp,
                                 child_frame_id="momentum")
            bag.joint_state(t, names, rec.q_m, rec.dq_m, rec.applied)
            bag.effort_command(t, rec.tau)

        reason = drive(loop, duration_s, record, progress)
        if reason is not None:
            diverged = True
            notes.append(f"stopped at t = {plant.time_s:.3f} s: the run left the sane envelope ({reason})")
        bag.set_custom_data(custom_data(scenario, law, robot, plant.b_rest, "offline", state_source, diverged,
                                        loop.core))
    wall = time.perf_counter() - wall0
    return RunResult(law, bag_path, diverged, plant.time_s, wall, notes)


def _pose_cov(S: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """A 6x6 pose/twist covariance with the nb x nb base block placed along the axes S."""
    out = np.zeros((6, 6))
    out[:3, :3] = S @ cov @ S.T
    return out


def closed_bags(out: Path, scenario: str) -> dict[str, Path]:
    """{law: bag} of the laws an earlier run left in ``out`` with a closed bag (metadata.yaml written).

    ExperimentError if one of them records another scenario: its metrics would be merged with
    the wrong ones.
    """
    from flexbase_control.bag import bag_custom_data
    from flexbase_control.core.laws.params import LAW_NAMES

    found = {}
    for law in LAW_NAMES:
        bag = Path(out) / law / "bag"
        if (bag / "metadata.yaml").is_file():
            recorded = bag_custom_data(bag).get("scenario")
            if recorded not in (None, scenario):
                raise ExperimentError(f"--resume: {bag} is a run of the {recorded} scenario, not of {scenario}: "
                                      "choose a new --out")
            found[law] = bag
    return found


def run_offline_task(task: tuple) -> RunResult:
    """One law of an offline experiment in a worker process (picklable arguments)."""
    scenario_name, configs, law, out, duration, state = task
    return run_offline(Scenario.load(scenario_name, configs), law, out, duration_s=duration, state_source=state)

