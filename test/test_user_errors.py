# SPDX-License-Identifier: BSD-3-Clause
"""Every mistake a user makes ends in one line naming it, with exit code 2; nothing is silently ignored or lost.

One table: each case gives the command, the parameter file it is given (if any), the expected
exit code and a phrase its last line must contain. The command lines run in this process (the
checks come before anything starts, on either transport); the nodes run as processes, as
``ros2 run`` starts them. For a misspelling, the case also shows that nothing was simulated: no
bag, no metrics, no ``--out`` at all, or a node that never started.
"""

from __future__ import annotations

import json
import signal
import subprocess
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import pytest
import rclpy
from rosutil import BIN, fresh_domain_id, ros_env

from flexbase_control.cli import analyze, experiment, reproduce, sweep
from flexbase_control.cli.errors import DEBUG_ENV
from flexbase_control.study import wording

COMMANDS: dict[str, Callable[[list[str]], int]] = {
    "flexbase-experiment": experiment.main, "flexbase-sweep": sweep.main, "flexbase-reproduce": reproduce.main,
    "flexbase-analyze": analyze.main,
}
NODES = ("controller", "estimator", "sim_bridge", "recorder")

GAIN_TYPO = "controller:\n  ros__parameters:\n    pa:\n      kp_s_per_kgg: 0.001\n"
ESTIMATOR_TYPO = "estimator:\n  ros__parameters:\n    measurement_std_mm: 0.001\n"
BRIDGE_TYPO = "sim_bridge:\n  ros__parameters:\n    camera:\n      noise_std_mm: 0.001\n"
WILDCARD_TYPO = "/**:\n  ros__parameters:\n    model_fle: miro_linear_guide.xml\n"
SECTION_TYPO = "controler:\n  ros__parameters:\n    law: ci\n"
URDF_NO_ROTOR = "controller:\n  ros__parameters:\n    model_file: miro_linear_guide.urdf\n"
RELEASE = ["--scenario", "release", "--laws", "pa", "--duration", "0.6", "--out", "{out}", "--config", "{file}"]
SWEEP = ["--law", "pa", "--param", "pa.kp_s_per_kg", "--values", "0,0.001", "--duration", "0.6", "--jobs", "1",
         "--out", "{out}", "--config", "{file}"]
REPRODUCE = ["--quick", "--laws", "pa", "--jobs", "1", "--out", "{out}", "--config", "{file}"]


@dataclass(frozen=True)
class Case:
    """A command, the parameter file it gets ({file} in argv), its exit code and a phrase of its last line."""

    name: str
    command: str
    argv: list[str]
    code: int
    phrase: str
    file: str = ""
    #: a misspelling (or another mistake found before running): show that nothing was simulated
    nothing_run: bool = True
    #: prepare the case's directory (an earlier run, a bag to break); gets the case's tmp_path
    setup: Callable[[Path], None] | None = field(default=None, compare=False)
    #: environment variables of the run
    env: Mapping[str, str] = field(default_factory=dict)
    #: the stack is shown too (--debug, FLEXBASE_DEBUG)
    stack: bool = False


def _earlier_run(tmp: Path) -> None:
    """An --out that holds another law's run."""
    (tmp / "out" / "ci" / "bag").mkdir(parents=True)
    (tmp / "out" / "ci" / "bag" / "metadata.yaml").write_text("rosbag2_bagfile_information: {}\n")
    (tmp / "out" / "metrics.json").write_text('{"ci": {}}\n')


def _some_output(tmp: Path) -> None:
    (tmp / "out").mkdir()
    (tmp / "out" / "earlier.png").write_bytes(b"")


def _not_a_bag(tmp: Path) -> None:
    (tmp / "folder").mkdir()
    (tmp / "folder" / "notes.txt").write_text("not a bag\n")


def _killed_bag(tmp: Path) -> None:
    """A killed recorder's folder: its MCAP file, no metadata.yaml."""
    (tmp / "folder").mkdir()
    (tmp / "folder" / "folder_0.mcap").write_bytes(b"\x89MCAP0\r\n" + bytes(100))


def _truncated_bag(tmp: Path) -> None:
    """A closed bag whose MCAP file lost its end."""
    _killed_bag(tmp)
    (tmp / "folder" / "metadata.yaml").write_text(
        "rosbag2_bagfile_information:\n  version: 9\n  storage_identifier: mcap\n"
        "  relative_file_paths: [folder_0.mcap]\n  duration: {nanoseconds: 0}\n"
        "  starting_time: {nanoseconds_since_epoch: 0}\n  message_count: 0\n  topics_with_message_count: []\n"
        "  compression_format: ''\n  compression_mode: ''\n  files: []\n  custom_data: {}\n  ros_distro: jazzy\n")


def _a_file(tmp: Path) -> None:
    """A bag (as far as its folder shows) and a file where --out's parent should be."""
    _truncated_bag(tmp)
    (tmp / "a_file").write_text("x\n")


CASES = [
    # 1. a misspelled parameter is refused, offline and over ROS, by every command and every node
    Case("estimator parameter, offline", "flexbase-experiment", RELEASE, 2, "did you mean `measurement_std_m`?",
         ESTIMATOR_TYPO),
    Case("sim_bridge parameter, offline", "flexbase-experiment", RELEASE, 2, "did you mean `camera.noise_std_m`?",
         BRIDGE_TYPO),
    Case("/** parameter, offline", "flexbase-experiment", RELEASE, 2, "did you mean `model_file`?", WILDCARD_TYPO),
    Case("section controler, offline", "flexbase-experiment", RELEASE, 2, "did you mean `controller`?", SECTION_TYPO),
    Case("gain, offline", "flexbase-experiment", RELEASE, 2, "did you mean `pa.kp_s_per_kg`?", GAIN_TYPO),
    Case("gain, over ROS", "flexbase-experiment", [*RELEASE, "--transport", "ros"], 2,
         "did you mean `pa.kp_s_per_kg`?", GAIN_TYPO),
    Case("gain, sweep", "flexbase-sweep", SWEEP, 2, "did you mean `pa.kp_s_per_kg`?", GAIN_TYPO),
    Case("gain, reproduce", "flexbase-reproduce", REPRODUCE, 2, "did you mean `pa.kp_s_per_kg`?", GAIN_TYPO),
    Case("estimator parameter, reproduce", "flexbase-reproduce", REPRODUCE, 2, "did you mean `measurement_std_m`?",
         ESTIMATOR_TYPO),
    Case("URDF without its rotor inertia, offline", "flexbase-experiment", RELEASE, 2,
         "controller: robot.rotor_inertia_kgm2: a URDF cannot hold rotor inertia", URDF_NO_ROTOR),
    Case("controller node, URDF without its rotor inertia", "controller", ["-p", "model_file:=miro_linear_guide.urdf"],
         2, "cannot start: robot.rotor_inertia_kgm2: a URDF cannot hold rotor inertia"),
    Case("estimator node, an elbow the URDF lacks", "estimator", [], 2,
         "cannot start: robot.elbow_joint: elbow joint 'joint03' is not an arm joint (did you mean 'joint3'?)",
         "estimator:\n  ros__parameters:\n    model_file: miro_flexbase_3d.urdf\n    robot:\n"
         "      elbow_joint: joint03\n      rotor_inertia_kgm2: [0.05, 0.05, 0.03, 0.03, 0.02, 0.01, 0.01]\n"),
    Case("controller node, gain", "controller", [], 2, "cannot start: pa.kp_s_per_kgg: not a parameter of the "
         "controller (did you mean `pa.kp_s_per_kg`?)", GAIN_TYPO),
    Case("estimator node, its parameter", "estimator", [], 2, "did you mean `measurement_std_m`?", ESTIMATOR_TYPO),
    Case("sim_bridge node, its parameter", "sim_bridge", [], 2, "did you mean `camera.noise_std_m`?", BRIDGE_TYPO),
    Case("recorder node, /** parameter no node has", "recorder", [], 2, "model_fle (in /**): not a parameter of any "
         "flexbase_control node (did you mean `model_file`?)", WILDCARD_TYPO),
    Case("controller node, section controler", "controller", [], 2, "section `controler`: no node has this name "
         "(did you mean `controller`?)", SECTION_TYPO),
    Case("allow_unknown_parameters: a warning, and the run goes on", "flexbase-experiment", [*RELEASE, "--no-report"],
         0, "pa.kp_s_per_kgg: not a parameter of the controller (did you mean `pa.kp_s_per_kg`?) (ignored: "
         "allow_unknown_parameters is true)", GAIN_TYPO + "    allow_unknown_parameters: true\n", nothing_run=False),
    # 2. a user's error ends in one line, not a traceback
    Case("gain is a string", "flexbase-experiment", RELEASE, 2, "pa.kp_s_per_kg: expected a number, got 'fast'",
         "controller:\n  ros__parameters:\n    pa:\n      kp_s_per_kg: fast\n"),
    Case("gain is negative", "flexbase-experiment", RELEASE, 2, "pa.kp_s_per_kg: must be >= 0",
         "controller:\n  ros__parameters:\n    pa:\n      kp_s_per_kg: -0.001\n"),
    Case("integer for a double", "flexbase-experiment", RELEASE, 2, "stiffness.k_n_per_m: expected a number with a "
         "decimal point", "/**:\n  ros__parameters:\n    stiffness:\n      k_n_per_m: 2260\n"),
    Case("analyze a folder that is not a bag", "flexbase-analyze", ["{tmp}/folder", "--out", "{out}"], 2,
         "not a rosbag2 bag", setup=_not_a_bag),
    Case("analyze a killed recorder's folder", "flexbase-analyze", ["{tmp}/folder", "--out", "{out}"], 2,
         "run `flexbase-recover-bag", setup=_killed_bag),
    Case("analyze a truncated bag", "flexbase-analyze", ["{tmp}/folder", "--out", "{out}"], 2,
         "flexbase-recover-bag", setup=_truncated_bag),
    Case("analyze --out under a file: refused before any metric", "flexbase-analyze",
         ["{tmp}/folder", "--out", "{tmp}/a_file/out"], 2, "--out: cannot create {tmp}/a_file/out", setup=_a_file),
    Case("--debug shows the stack too", "flexbase-experiment", [*RELEASE, "--debug"], 2,
         "did you mean `pa.kp_s_per_kg`?", GAIN_TYPO, stack=True),
    Case(f"{DEBUG_ENV}=1 shows the stack too", "flexbase-sweep", SWEEP, 2, "did you mean `pa.kp_s_per_kg`?",
         GAIN_TYPO, env={DEBUG_ENV: "1"}, stack=True),
    Case("node --params-file missing", "controller", ["--params-file", "{tmp}/missing.yaml"], 2,
         "--params-file {tmp}/missing.yaml: no such file"),
    Case("node --params-file broken", "estimator", [], 2, "not valid YAML at line 4",
         "estimator:\n  ros__parameters:\n    kind: [model\n"),
    # 3. a run that cannot succeed does not start
    Case("duration before the disturbance", "flexbase-experiment",
         ["--scenario", "disturbance", "--laws", "pa", "--duration", "2", "--out", "{out}"], 2,
         "--duration: 2 s ends before the disturbance starts at 5 s"),
    Case("state truth over ROS", "flexbase-experiment",
         ["--scenario", "release", "--transport", "ros", "--state", "truth", "--out", "{out}"], 2,
         "--state truth works with --transport offline only"),
    Case("reproduce --write-docs into a folder that is no checkout", "flexbase-reproduce",
         ["--laws", "pa", "--out", "{out}", "--write-docs", "{tmp}"], 2, "is not a flexbase_control repository"),
    # 4. nothing lost: an --out that holds results is refused before anything runs
    Case("experiment into another law's run", "flexbase-experiment",
         ["--scenario", "release", "--laws", "pa", "--duration", "0.6", "--out", "{out}"], 2,
         "give --overwrite to replace it, --resume to keep its laws", setup=_earlier_run),
    Case("sweep into an earlier --out", "flexbase-sweep",
         ["--law", "pa", "--param", "pa.kp_s_per_kg", "--values", "0", "--duration", "0.6", "--out", "{out}"], 2,
         "give --overwrite", setup=_some_output),
    # 5. one vocabulary: a negative value reaches the gain's own check
    Case("sweep --values -1,0.1", "flexbase-sweep",
         ["--law", "pa", "--param", "pa.kp_s_per_kg", "--values", "-1,0.1", "--out", "{out}"], 2,
         "pa.kp_s_per_kg: must be >= 0"),
]


def _run_command(case: Case, argv: list[str], capsys) -> tuple[int, str, str]:
    try:
        code = COMMANDS[case.command](argv)
    except SystemExit as exc:  # argparse's refusal of an option
        code = exc.code
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def _run_node(case: Case, argv: list[str], tmp: Path) -> tuple[int, str, str]:
    args = ["--ros-args", *argv]
    if case.file:
        args += ["--params-file", str(tmp / "params.yaml")]
    if case.command == "recorder":
        args += ["-p", f"output_dir:={tmp / 'bag'}"]
    proc = subprocess.Popen([str(BIN / case.command), *args], env=ros_env(fresh_domain_id()), cwd=tmp,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    out, err = proc.communicate(timeout=120)
    return proc.returncode, out, err


@pytest.mark.parametrize("case", CASES, ids=lambda c: c.name)
def test_every_mistake_ends_in_one_line_naming_it(case, tmp_path, capsys, monkeypatch):
    if case.setup is not None:
        case.setup(tmp_path)
    if case.file:
        (tmp_path / "params.yaml").write_text(case.file)
    for name, value in case.env.items():
        monkeypatch.setenv(name, value)
    monkeypatch.chdir(tmp_path)  # a command that wrote beside its --out would write here
    out = tmp_path / "out"
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    argv = [a.format(out=out, file=tmp_path / "params.yaml", tmp=tmp_path) for a in case.argv]
    if case.command in NODES:
        code, stdout, stderr = _run_node(case, argv, tmp_path)
    else:
        code, stdout, stderr = _run_command(case, argv, capsys)
    assert code == case.code, f"exit code {code}\n{stdout}\n{stderr}"
    phrase = case.phrase.format(tmp=tmp_path)
    assert ("Traceback" in stderr) == case.stack, stderr
    if case.code == 0:
        assert phrase in stderr, stderr
        return
    last = stderr.strip().splitlines()[-1]
    assert phrase in last, f"{phrase!r} not in the last line {last!r}\n{stderr}"
    assert last.startswith(f"{case.command}: error: " if case.command not in NODES else "[FATAL] cannot start: "), last
    if case.nothing_run:
        # nothing was simulated or written: the directory is as the case left it (no --out, no bag, no metrics)
        assert sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*")) == before, "something was written"


def test_a_node_takes_a_shared_parameter_that_another_node_declares(tmp_path):
    """/** is read by every node: the estimator starts with the controller's law in it (some node declares it)."""
    (tmp_path / "params.yaml").write_text("/**:\n  ros__parameters:\n    law: ci\n")
    proc = subprocess.Popen([str(BIN / "estimator"), "--ros-args", "--params-file", str(tmp_path / "params.yaml")],
                            env=ros_env(fresh_domain_id()), cwd=tmp_path, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    lines = []
    try:
        for line in proc.stdout:  # the first INFO line says it runs; a refusal ends the process instead
            lines.append(line)
            if "publishing" in line or "cannot start" in line:
                break
    finally:
        proc.send_signal(signal.SIGINT)
        proc.communicate(timeout=30)
    assert "publishing" in lines[-1], "".join(lines)


def test_a_bug_shows_its_stack_and_asks_to_be_reported(tmp_path, capsys, monkeypatch):
    def broken(*_args, **_kwargs):
        raise ZeroDivisionError("a bug")

    _truncated_bag(tmp_path)
    monkeypatch.setattr(analyze, "load_run", broken)
    assert analyze.main([str(tmp_path / "folder"), "--out", str(tmp_path / "out")]) == 1
    err = capsys.readouterr().err
    assert "Traceback" in err and "ZeroDivisionError" in err and "please report it" in err.splitlines()[-1]


def test_resume_keeps_the_laws_done_and_overwrite_replaces_the_run(tmp_path, capsys):
    out = tmp_path / "out"
    run = ["--scenario", "release", "--duration", "0.6", "--out", str(out), "--no-report"]
    assert experiment.main([*run, "--laws", "pa"]) == 0
    bag_before = sorted((out / "pa" / "bag").iterdir())
    (out / "lvd").mkdir()  # a law begun and killed: no closed bag, so it is run again
    assert experiment.main([*run, "--laws", "pa,lvd", "--resume"]) == 0
    printed = capsys.readouterr().out
    assert "[pa] kept from the earlier run" in printed and "running it again" in printed
    assert sorted((out / "pa" / "bag").iterdir()) == bag_before
    assert set(json.loads((out / "metrics.json").read_text())) == {"pa", "lvd"}
    assert experiment.main([*run, "--laws", "ci", "--overwrite"]) == 0
    assert set(json.loads((out / "metrics.json").read_text())) == {"ci"}
    assert not (out / "pa").exists() and not (out / "lvd").exists()
    assert experiment.main([*run, "--scenario", "disturbance", "--duration", "5.5", "--laws", "pa", "--resume"]) == 2
    assert "is a run of the release scenario" in capsys.readouterr().err


def test_results_are_worded_alike_in_every_command():
    from flexbase_control.study.sweep import _progress_line

    assert wording.settling(None) == "not settled" and wording.settling(1.88149) == "1.881 s"
    assert wording.millimetres(0.075) == "75.00 mm" and wording.ratio(0.4123) == "0.41"
    point = {"value": 0.001, "base_settling_time_s": None, "base_rms_deflection_m": 0.01, "max_effort_ratio": 0.3}
    assert "settling not settled, RMS deflection 10.00 mm, peak effort ratio 0.30" in _progress_line("pa", "x", point)
    line = wording.metrics_line({"base_settling_time_s": 2.500391671903431, "base_peak_deflection_m": 0.075})
    assert line.startswith("settling 2.500 s, peak deflection 75.00 mm")


class _KeptLog:
    """A logger stand-in that keeps the lines it is given."""

    def __init__(self):
        self.lines: list[str] = []

    def info(self, text: str, **_kw) -> None:
        self.lines.append(text)


def test_the_waiting_notice_says_each_input_once():
    from types import SimpleNamespace

    from flexbase_control.ros.common import WaitingNotice

    log = _KeptLog()
    notice = WaitingNotice(SimpleNamespace(get_logger=lambda: log), "nothing until it comes")
    for waiting in ("/clock", "/clock", "/a, /b", "/a, /b", "", "", "/b", "/b"):
        assert notice.note(waiting) == waiting
    assert log.lines == ["waiting for the first message on /clock: nothing until it comes",
                         "waiting for the first message on /a, /b: nothing until it comes",
                         "waiting for the first message on /b: nothing until it comes"]


@pytest.mark.parametrize("which", ["controller", "estimator", "sim_bridge"])
def test_a_node_started_alone_says_on_diagnostics_what_it_waits_for(which):
    """Started with nothing else running, each node names on /diagnostics the input it waits for."""
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.executors import SingleThreadedExecutor
    from rosutil import test_context

    from flexbase_control.ros.common import QOS_RELIABLE, TOPIC_DIAGNOSTICS
    from flexbase_control.ros.controller import ControllerNode
    from flexbase_control.ros.estimator import EstimatorNode
    from flexbase_control.topics import TOPIC_EFFORT_COMMANDS, TOPIC_JOINT_STATES, TOPIC_MARKER_POSE
    from sim_bridge.node import SimBridge

    factory, status_name, expected, message = {
        "controller": (ControllerNode, "controller: control loop", TOPIC_JOINT_STATES,
                       f"waiting for {TOPIC_JOINT_STATES}: no torques published yet"),
        "estimator": (EstimatorNode, "estimator: base estimator", f"{TOPIC_MARKER_POSE}, {TOPIC_JOINT_STATES}",
                      f"waiting for {TOPIC_MARKER_POSE}, {TOPIC_JOINT_STATES}: no base estimate yet"),
        "sim_bridge": (SimBridge, "sim_bridge", TOPIC_EFFORT_COMMANDS, "waiting for the first command"),
    }[which]
    with test_context(fresh_domain_id()) as context:
        node = factory(context=context)
        listener = rclpy.create_node("diagnostics_listener", context=context)
        seen = []
        listener.create_subscription(DiagnosticArray, TOPIC_DIAGNOSTICS,
                                     lambda msg: seen.extend(s for s in msg.status if s.name == status_name),
                                     QOS_RELIABLE)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        executor.add_node(listener)
        try:
            deadline = time.monotonic() + 60.0
            while not seen and time.monotonic() < deadline:
                executor.spin_once(timeout_sec=0.05)
            assert seen, f"no /diagnostics from {which} within 60 s"
            values = {kv.key: kv.value for kv in seen[-1].values}
            assert values["waiting_for"] == expected
            assert message in seen[-1].message
            assert node.waiting_for() == expected
        finally:
            executor.shutdown()
            node.close()
            node.destroy_node()
            listener.destroy_node()
