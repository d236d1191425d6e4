# SPDX-License-Identifier: BSD-3-Clause
"""The URDF twin of an MJCF robot model: what ``flexbase_control/models/*.urdf`` are written from.

ROS describes a robot in URDF; MuJoCo reads MJCF. The shipped URDF files are written from the
shipped MJCF files by :func:`mjcf_to_urdf`, number for number (the MJCF's text is copied, not
re-printed), so that pinocchio builds the same model from either (test/test_model_urdf.py):

- a body with k joints becomes k joints in series, with k - 1 massless links between them
  (``<joint>_link``) and the body's inertia on the last; a body without joints hangs on a fixed joint;
- a site becomes a massless link on a fixed joint (``<site>_joint``), so the end-effector is a frame;
- hinge -> revolute, slide -> prismatic; ``range`` -> ``<limit lower upper>``, ``actuatorfrcrange``
  -> ``effort``, ``damping`` and ``frictionloss`` -> ``<dynamics damping friction>``.

What URDF cannot hold is written into the file's header comment instead: the rotor inertia
(MJCF ``armature``; the nodes take it from ``robot.rotor_inertia_kgm2``) and MuJoCo's options.
URDF needs a velocity limit on every joint, which the MJCF has not: the arm's are
:data:`VELOCITY_LIMITS_RAD_S`; the passive base's limits are placeholders (no drive: effort 0).
Only what the shipped models use is translated; anything else (rotated bodies or inertias, joints
away from their body's origin) is refused rather than approximated.

``python -m flexbase_control.core.mjcf_urdf --write`` rewrites the shipped URDF files; ``--check``
fails when one differs from what its MJCF gives.
"""

from __future__ import annotations

import argparse
import math
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

#: joint velocity limits of the shipped arm, rad/s: the KUKA LBR iiwa 14 R820 data sheet's
#: 85, 85, 100, 75, 130, 135, 135 deg/s (the arm's other numbers are scaled from that robot too).
#: URDF requires them; the laws do not read them.
VELOCITY_LIMITS_RAD_S = {f"joint{i + 1}": round(math.radians(deg), 6)
                         for i, deg in enumerate((85, 85, 100, 75, 130, 135, 135))}
#: the passive base's <limit>: URDF requires one on a prismatic joint, the MJCF's slide joints have none
#: (unlimited, undriven). Placeholders: the package reads none of them.
BASE_LIMIT = {"lower": "-1", "upper": "1", "effort": "0", "velocity": "0"}
_ROTATIONS = ("quat", "euler", "axisangle", "xyaxes", "zaxes")


class ConversionError(ValueError):
    """An MJCF construct this translation does not cover, named with its element."""


def _vec(text: str | None, default: str) -> str:
    """An MJCF vector as URDF writes it: its own numbers, separated by single spaces."""
    return " ".join((text or default).split())


def _no_rotation(elem: ET.Element, what: str) -> None:
    for attr in _ROTATIONS:
        if elem.get(attr) is not None:
            raise ConversionError(f"{what}: {attr}= is not translated (only world-aligned frames are)")


def _inertial(parent: ET.Element, body: ET.Element | None) -> None:
    """The body's <inertial> as URDF's (diagonal inertia about the CoM, frame aligned with the body)."""
    inertial = None if body is None else body.find("inertial")
    if inertial is None:
        return  # massless link: pinocchio gives it zero inertia
    name = body.get("name")
    _no_rotation(inertial, f"inertial of body {name!r}")
    if inertial.get("fullinertia") is not None or inertial.get("diaginertia") is None:
        raise ConversionError(f"inertial of body {name!r}: only diaginertia= is translated")
    ixx, iyy, izz = inertial.get("diaginertia").split()
    out = ET.SubElement(parent, "inertial")
    ET.SubElement(out, "origin", xyz=_vec(inertial.get("pos"), "0 0 0"), rpy="0 0 0")
    ET.SubElement(out, "mass", value=inertial.get("mass"))
    ET.SubElement(out, "inertia", ixx=ixx, ixy="0", ixz="0", iyy=iyy, iyz="0", izz=izz)


def _joint(robot: ET.Element, joint: ET.Element, parent: str, child: str, xyz: str) -> tuple[str, str]:
    """One MJCF joint as a URDF joint from ``parent`` to ``child``; (its name, its armature)."""
    name = joint.get("name")
    kind = joint.get("type", "hinge")
    if kind not in ("hinge", "slide"):
        raise ConversionError(f"joint {name!r}: type {kind!r} is not translated (hinge and slide are)")
    if any(float(x) != 0.0 for x in _vec(joint.get("pos"), "0 0 0").split()):
        raise ConversionError(f"joint {name!r}: pos= away from its body's origin is not translated")
    out = ET.SubElement(robot, "joint", name=name, type="revolute" if kind == "hinge" else "prismatic")
    ET.SubElement(out, "parent", link=parent)
    ET.SubElement(out, "child", link=child)
    ET.SubElement(out, "origin", xyz=xyz, rpy="0 0 0")
    ET.SubElement(out, "axis", xyz=_vec(joint.get("axis"), "0 0 1"))
    if kind == "hinge":
        if joint.get("range") is None or joint.get("actuatorfrcrange") is None:
            raise ConversionError(f"joint {name!r}: a hinge needs range= and actuatorfrcrange=")
        lower, upper = joint.get("range").split()
        effort = joint.get("actuatorfrcrange").split()[1]
        if name not in VELOCITY_LIMITS_RAD_S:
            raise ConversionError(f"joint {name!r}: no velocity limit known (VELOCITY_LIMITS_RAD_S)")
        ET.SubElement(out, "limit", lower=lower, upper=upper, effort=effort,
                      velocity=repr(VELOCITY_LIMITS_RAD_S[name]))
    else:
        ET.SubElement(out, "limit", **BASE_LIMIT)
    damping, friction = joint.get("damping"), joint.get("frictionloss")
    if damping is not None or friction is not None:
        ET.SubElement(out, "dynamics", damping=damping or "0", friction=friction or "0")
    return name, joint.get("armature", "0")


def _body(robot: ET.Element, body: ET.Element, parent: str, armature: list[tuple[str, str]]) -> None:
    """A body, its joints, its sites and (recursively) its children as URDF links and joints."""
    name = body.get("name")
    if not name:
        raise ConversionError("every body needs a name")
    _no_rotation(body, f"body {name!r}")
    xyz = _vec(body.get("pos"), "0 0 0")
    joints = body.findall("joint")
    if body.find("freejoint") is not None:
        raise ConversionError(f"body {name!r}: a free joint is not translated")
    if not joints:
        fixed = ET.SubElement(robot, "joint", name=f"{name}_joint", type="fixed")
        ET.SubElement(fixed, "parent", link=parent)
        ET.SubElement(fixed, "child", link=name)
        ET.SubElement(fixed, "origin", xyz=xyz, rpy="0 0 0")
    for i, joint in enumerate(joints):
        last = i == len(joints) - 1
        child = name if last else f"{joint.get('name')}_link"
        armature.append(_joint(robot, joint, parent, child, xyz if i == 0 else "0 0 0"))
        if not last:
            ET.SubElement(robot, "link", name=child)  # massless: the next joint of the same body starts here
        parent = child
    link = ET.SubElement(robot, "link", name=name)
    _inertial(link, body)
    for site in body.findall("site"):
        site_name = site.get("name")
        _no_rotation(site, f"site {site_name!r}")
        fixed = ET.SubElement(robot, "joint", name=f"{site_name}_joint", type="fixed")
        ET.SubElement(fixed, "parent", link=name)
        ET.SubElement(fixed, "child", link=site_name)
        ET.SubElement(fixed, "origin", xyz=_vec(site.get("pos"), "0 0 0"), rpy="0 0 0")
        ET.SubElement(robot, "link", name=site_name)
    for child in body.findall("body"):
        _body(robot, child, name, armature)


def mjcf_to_urdf(path: str | Path) -> str:
    """The URDF text of the MJCF robot model at ``path`` (see the module docstring for the rules)."""
    path = Path(path)
    root = ET.parse(path).getroot()
    compiler = root.find("compiler")
    if compiler is None or compiler.get("angle") != "radian":
        raise ConversionError(f"{path.name}: only <compiler angle=\"radian\"> models are translated")
    option = root.find("option")
    gravity = _vec(None if option is None else option.get("gravity"), "0 0 -9.81")
    if gravity != "0 0 -9.81":
        raise ConversionError(f"{path.name}: gravity {gravity} is not URDF's (and pinocchio's) 0 0 -9.81")
    model = root.get("model", path.stem)
    robot = ET.Element("robot", name=model)
    ET.SubElement(robot, "link", name="world")
    armature: list[tuple[str, str]] = []
    for body in root.find("worldbody").findall("body"):
        _body(robot, body, "world", armature)
    meta = {t.get("name"): t.get("data", "") for t in root.iter("text")}
    slides = {j.get("name") for j in root.iter("joint") if j.get("type") == "slide"}
    arm = [value for name, value in armature if name not in slides]
    header = (
        # no double hyphen in an XML comment: the command is named without its option
        f"\n  {model}: the URDF twin of {path.name}, written from it by flexbase_control.core.mjcf_urdf\n"
        "  (python -m, with its write option): edit the MJCF file, then rewrite this one.\n"
        "  Not in URDF, so given to the controller and the estimator as parameters:\n"
        f"    robot.rotor_inertia_kgm2: [{', '.join(arm)}]   # the MJCF's armature, kg m^2\n"
        f"    robot.ee_frame: {meta.get('flexbase_ee_site', '')}, robot.elbow_joint: "
        f"{meta.get('flexbase_elbow_joint', '')}   # the MJCF's metadata (these are the defaults for a URDF)\n"
        "  Gravity 0 0 -9.81 m/s^2 (pinocchio's default, as the MJCF's).  Velocity limits: KUKA LBR iiwa 14\n"
        "  data sheet; the base's <limit> is a placeholder (passive and unlimited in the MJCF).  No geometry:\n"
        "  the MJCF's geoms are visual only.\n  ")
    robot.insert(0, ET.Comment(header))
    ET.indent(robot, space="  ")
    return '<?xml version="1.0"?>\n' + ET.tostring(robot, encoding="unicode") + "\n"


def shipped_pairs() -> list[tuple[Path, Path]]:
    """(MJCF, URDF) of every shipped model."""
    from flexbase_control.paths import models_dir

    return [(mjcf, mjcf.with_suffix(".urdf")) for mjcf in sorted(models_dir().glob("*.xml"))]


def main(argv: list[str] | None = None) -> int:
    """``--write`` the shipped URDF files from their MJCF files, or ``--check`` that they are current."""
    parser = argparse.ArgumentParser(prog="python -m flexbase_control.core.mjcf_urdf",
                                     description=__doc__.split("\n")[0])
    group = parser.add_mutually_exclusive_group(required=True)
    group.add_argument("--write", action="store_true", help="rewrite flexbase_control/models/*.urdf")
    group.add_argument("--check", action="store_true", help="exit 1 when a URDF file is not what its MJCF gives")
    args = parser.parse_args(argv)
    stale = []
    for mjcf, urdf in shipped_pairs():
        text = mjcf_to_urdf(mjcf)
        if args.write:
            urdf.write_text(text)
            print(f"wrote {urdf}")
        elif not urdf.is_file() or urdf.read_text() != text:
            stale.append(urdf.name)
    if stale:
        print(f"not what their MJCF files give: {', '.join(stale)} (rewrite with --write)", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
