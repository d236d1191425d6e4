# SPDX-License-Identifier: BSD-3-Clause
"""The paper's claims about the four laws, each as a check on measured figures.

Each function takes the figures it needs (metrics, per-axis statistics, eigenvalues; never a
bag path) and returns a :class:`ClaimResult`: whether the claim holds here, the figures that
decide it and a sentence saying why. A claim that does not hold is reported as not held with
its figures; the thresholds that turn the paper's words into numbers are module constants,
stated in each result.

(a) Section V: LVD and PA damp the base better than CI and IVD (disturbance scenario).
(b) Section V: for LVD and PA the disturbance moves the base only along z.
(c) Section V: for LVD and PA the task error is mainly along z.
(d) Section VI: CI settles slowest and PA fastest after the release.
(e) Section V: IVD's gain is hard to tune because base and arm share a frequency band.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

#: (b) "only along z": the RMS base deflection off z is at most this fraction of the one along z
OFF_AXIS_BASE_TOLERANCE = 0.10
#: (c) "mainly along z": the RMS task position error off z is at most this fraction of the one along z
OFF_AXIS_TASK_TOLERANCE = 0.50
#: (e) "share a frequency band": an arm mode within this factor of the base frequency
SHARED_BAND_FACTOR = 2.0
#: (e) an IVD that adds less than this fraction of the ideal damper's decay rate D_b / (2 m) is not
#: doing what its design (separated bandwidths) promises
IVD_EFFICIENCY_MIN = 0.5

#: (d) settling times closer than this are a tie
SETTLING_RESOLUTION_S = 0.05

DAMPING_LAWS = ("lvd", "pa")
REFERENCE_LAWS = ("ci", "ivd")
PAPER_RELEASE_SETTLING_S = {"ci": 2.5, "ivd": 1.8, "lvd": 1.8, "pa": 1.5}


class ClaimInputError(ValueError):
    """Figures that do not allow a claim to be checked; the message names what is missing."""


@dataclass(frozen=True)
class ClaimResult:
    """The verdict on one claim: ``held``, the deciding ``figures`` and an ``explanation``."""

    claim: str
    statement: str
    held: bool
    figures: dict[str, Any] = field(default_factory=dict)
    explanation: str = ""

    def to_json(self) -> dict[str, Any]:
        """The result as a JSON-ready dict."""
        return {"claim": self.claim, "statement": self.statement, "held": self.held,
                "figures": self.figures, "explanation": self.explanation}


def _require(mapping: Mapping[str, Any], keys: Sequence[str], what: str) -> None:
    missing = [key for key in keys if key not in mapping]
    if missing:
        raise ClaimInputError(f"{what}: missing {', '.join(missing)}")


def _number(value: Any, what: str) -> float:
    if value is None or isinstance(value, bool):
        raise ClaimInputError(f"{what}: expected a number, got {value!r}")
    number = float(value)
    if math.isnan(number):
        raise ClaimInputError(f"{what}: is NaN")
    return number


def _fmt_mm(value: float) -> str:
    return f"{1e3 * value:.2f} mm"


# ---------------------------------------------------------------------------------------------
# (a)

def claim_a_base_damping(disturbance_metrics: Mapping[str, Mapping[str, Any]]) -> ClaimResult:
    """(a) LVD and PA damp the base better than CI and IVD under the disturbance of eq. (26).

    Held when both the peak and the RMS base deflection after the onset are smaller for each
    of LVD and PA than for each of CI and IVD (a diverged run counts as infinitely deflected).
    ``disturbance_metrics``: {law: metrics with base_peak_deflection_m, base_rms_deflection_m,
    diverged}.
    """
    laws = DAMPING_LAWS + REFERENCE_LAWS
    _require(disturbance_metrics, laws, "disturbance metrics")
    figures: dict[str, Any] = {}
    for law in laws:
        m = disturbance_metrics[law]
        diverged = bool(m.get("diverged"))
        figures[law] = {key: (math.inf if diverged else _number(m.get(key), f"{law}.{key}"))
                        for key in ("base_peak_deflection_m", "base_rms_deflection_m")}
        figures[law]["diverged"] = diverged
    verdicts = {}
    for key in ("base_peak_deflection_m", "base_rms_deflection_m"):
        worst_damping = max(figures[law][key] for law in DAMPING_LAWS)
        best_reference = min(figures[law][key] for law in REFERENCE_LAWS)
        verdicts[key] = worst_damping < best_reference
    held = all(verdicts.values())
    parts = [f"{law.upper()} peak {_fmt_mm(figures[law]['base_peak_deflection_m'])}, RMS "
             f"{_fmt_mm(figures[law]['base_rms_deflection_m'])}" for law in laws]
    failed = [key.replace("base_", "").replace("_m", "") for key, ok in verdicts.items() if not ok]
    explanation = "; ".join(parts) + (". Both LVD and PA deflect the base less than CI and IVD, in peak and RMS."
                                      if held else f". Not held on: {', '.join(failed)}.")
    return ClaimResult("a", "Section V: LVD and PA damp the base better than CI and IVD", held,
                       {"by_law": figures, "verdicts": verdicts}, explanation)


# ---------------------------------------------------------------------------------------------
# (b) and (c)

def _off_axis_ratio(values: Mapping[str, Any], on_axis: str, what: str) -> float:
    _require(values, [on_axis], what)
    along = abs(_number(values[on_axis], f"{what}.{on_axis}"))
    off = math.sqrt(sum(_number(v, f"{what}.{k}") ** 2 for k, v in values.items() if k != on_axis))
    if along == 0.0:
        return math.inf if off > 0 else 0.0
    return off / along


def _axis_verdict(ratios: Mapping[str, float], tolerance: float,
                  contrast_seen: str) -> tuple[bool, dict[str, bool], str, str]:
    """The shared verdict of (b) and (c) on off-axis ratios: (held, whether each reference law is off
    axis, the ratios as text, the explanation's last clause, ``contrast_seen`` when CI and IVD are)."""
    held = all(ratios[law] <= tolerance for law in DAMPING_LAWS)
    contrast = {law: ratios[law] > tolerance for law in REFERENCE_LAWS if law in ratios}
    text = ", ".join(f"{law.upper()} {ratios[law]:.3f}" for law in ratios)
    ending = (f"; {contrast_seen} (the paper's contrast holds)." if contrast and all(contrast.values())
              else "; the contrast with CI/IVD is not seen." if contrast else ".")
    return held, contrast, text, ending


def claim_b_base_along_z(base_axis_rms_m: Mapping[str, Mapping[str, float]], *, axis: str = "base_z",
                         tolerance: float = OFF_AXIS_BASE_TOLERANCE) -> ClaimResult:
    """(b) For LVD and PA the disturbance moves the base only along z.

    ``base_axis_rms_m``: {law: {base axis name: RMS deflection after the onset, m}}. Held when,
    for LVD and for PA, the RMS deflection off ``axis`` (root sum of squares of the other axes)
    is at most ``tolerance`` times the one along it. The other laws' ratios are reported for the
    paper's contrast ("not observable for the other approaches").
    """
    _require(base_axis_rms_m, DAMPING_LAWS, "per-axis base deflection")
    ratios = {law: _off_axis_ratio(values, axis, f"{law} base deflection") for law, values in base_axis_rms_m.items()}
    held, contrast, text, ending = _axis_verdict(ratios, tolerance, "CI and IVD do not")
    explanation = (f"off-axis / z RMS base deflection: {text} (threshold {tolerance:g}). "
                   + ("LVD and PA move the base essentially along z only" if held
                      else "the base of LVD or PA also moves off z by more than the threshold") + ending)
    return ClaimResult("b", "Section V: for LVD and PA the disturbance moves the base only along z", held,
                       {"off_axis_ratio": ratios, "tolerance": tolerance, "others_off_axis": contrast,
                        "by_law": {law: dict(v) for law, v in base_axis_rms_m.items()}}, explanation)


def claim_c_task_error_along_z(task_position_rms_m: Mapping[str, Mapping[str, float]], *, axis: str = "z_m",
                               tolerance: float = OFF_AXIS_TASK_TOLERANCE) -> ClaimResult:
    """(c) For LVD and PA the task error is mainly along z.

    ``task_position_rms_m``: {law: {"x_m", "y_m", "z_m": RMS task position error in the inertial
    frame after the onset (the paper's Fig. 6), m}}. Held when, for LVD and for PA, the RMS error
    off z is at most ``tolerance`` times the one along z.
    """
    _require(task_position_rms_m, DAMPING_LAWS, "task position error")
    ratios = {law: _off_axis_ratio(values, axis, f"{law} task error") for law, values in task_position_rms_m.items()}
    held, contrast, text, ending = _axis_verdict(ratios, tolerance, "for CI and IVD it is not")
    largest = {law: max(values, key=lambda k, v=values: abs(v[k])) for law, values in task_position_rms_m.items()}
    largest_text = ("z is the largest component for every law" if all(k == axis for k in largest.values())
                    else "largest component: " + ", ".join(f"{law.upper()} {k}" for law, k in largest.items()))
    explanation = (f"off-z / z RMS task position error (inertial frame): {text} (threshold {tolerance:g}; "
                   f"{largest_text}). "
                   + ("The task error of LVD and PA is mainly along z" if held
                      else "The task error of LVD or PA is not mainly along z") + ending)
    return ClaimResult("c", "Section V: for LVD and PA the task error is mainly along z", held,
                       {"off_axis_ratio": ratios, "tolerance": tolerance, "others_off_axis": contrast,
                        "largest_component": largest,
                        "by_law": {law: dict(v) for law, v in task_position_rms_m.items()}}, explanation)


# ---------------------------------------------------------------------------------------------
# (d)

def claim_d_release_order(settling_s: Mapping[str, float | None], *,
                          resolution_s: float = SETTLING_RESOLUTION_S) -> ClaimResult:
    """(d) After the release (Section VI), CI settles slowest and PA fastest.

    ``settling_s``: {law: settling time in the 2 % band, s, or None if not settled (counted as
    infinite)}. Held when CI's time exceeds every other law's by more than ``resolution_s`` and
    PA's is below every other law's by more than it: times closer than that are a tie (the
    settling time moves in steps of about half an oscillation period, as the last exit from the
    band jumps from one peak to the next).
    """
    _require(settling_s, ("ci", "ivd", "lvd", "pa"), "settling times")
    times = {law: (math.inf if value is None else _number(value, f"{law} settling time"))
             for law, value in settling_s.items()}

    def beats(a: float, b: float) -> bool:
        """a is later than b by more than the resolution (two unsettled runs tie)."""
        return (not math.isinf(b)) and (math.isinf(a) or a - b > resolution_s)

    ci_slowest = all(beats(times["ci"], t) for name, t in times.items() if name != "ci")
    pa_fastest = all(beats(t, times["pa"]) for name, t in times.items() if name != "pa")
    held = ci_slowest and pa_fastest
    order = sorted(times, key=lambda law: times[law])
    text = ", ".join(f"{law.upper()} {'not settled' if math.isinf(times[law]) else f'{times[law]:.3f} s'}"
                     for law in order)
    paper = ", ".join(f"{law.upper()} {'<' if law == 'pa' else '~'}{t:g} s"
                      for law, t in PAPER_RELEASE_SETTLING_S.items())
    slower = [law.upper() for law, t in times.items() if law != "ci" and not beats(times["ci"], t)]
    faster = [law.upper() for law, t in times.items() if law != "pa" and not beats(t, times["pa"])]
    ci_text = ("CI is the slowest" if ci_slowest
               else f"CI is not the slowest ({', '.join(slower)} as slow or slower)")
    pa_text = "PA is the fastest" if pa_fastest else f"PA is not the fastest ({', '.join(faster)} as fast or faster)"
    explanation = (f"fastest to slowest here: {text} (paper: {paper}; times within {resolution_s:g} s tie). "
                   f"{ci_text}, {pa_text}.")
    return ClaimResult("d", "Section VI: CI settles slowest and PA fastest", held,
                       {"settling_s": {law: (None if math.isinf(t) else t) for law, t in times.items()},
                        "order_fastest_first": order, "ci_slowest": ci_slowest, "pa_fastest": pa_fastest,
                        "resolution_s": resolution_s, "paper_settling_s": dict(PAPER_RELEASE_SETTLING_S)},
                       explanation)


# ---------------------------------------------------------------------------------------------
# (e)

def claim_e_ivd_tuning(d_b_values: Sequence[float], base_decay_rates_per_s: Sequence[float], *,
                       base_frequency_rad_s: float, arm_frequencies_rad_s: Sequence[float],
                       total_mass_kg: float, paper_d_b: float,
                       band_factor: float = SHARED_BAND_FACTOR,
                       efficiency_min: float = IVD_EFFICIENCY_MIN) -> ClaimResult:
    """(e) IVD's gain is hard to tune in Section V because base and arm share a frequency band.

    Inputs: the decay rate -Re(lambda) of IVD's slowest base mode for each D_b (the first value
    must be D_b = 0, where IVD is CI); the base frequency sqrt(k/m) and the arm's closed-loop
    mode frequencies on a locked base; the total mass m and the paper's D_b.

    With separated bandwidths the IVD term is a damper -D_b b_dot on the base, adding
    D_b / (2 m) to the decay rate; its efficiency is the achieved increase over that. Held when
    (shared band) an arm mode lies within ``band_factor`` of the base frequency, and (hard to
    tune) the decay rate does not grow monotonically with D_b, or the loop becomes unstable in
    the range, or the efficiency at the paper's D_b is below ``efficiency_min``.
    """
    d_b = np.asarray(d_b_values, dtype=float)
    decay = np.asarray(base_decay_rates_per_s, dtype=float)
    if d_b.ndim != 1 or d_b.shape != decay.shape or d_b.size < 2:
        raise ClaimInputError("d_b_values / base_decay_rates_per_s: expected two equally long lists of >= 2 values")
    if d_b[0] != 0.0 or np.any(np.diff(d_b) <= 0):
        raise ClaimInputError(f"d_b_values: must start at 0 and increase, got {d_b.tolist()}")
    if paper_d_b not in d_b:
        raise ClaimInputError(f"paper_d_b: {paper_d_b} must be one of d_b_values {d_b.tolist()}")
    if not (base_frequency_rad_s > 0 and total_mass_kg > 0):
        raise ClaimInputError("base_frequency_rad_s and total_mass_kg must be positive")
    arm = np.asarray(arm_frequencies_rad_s, dtype=float)
    arm = arm[arm > 0]
    if arm.size == 0:
        raise ClaimInputError("arm_frequencies_rad_s: need at least one positive arm mode frequency")
    closest = float(arm[np.argmin(np.abs(np.log(arm / base_frequency_rad_s)))])
    shared_band = abs(math.log(closest / base_frequency_rad_s)) <= math.log(band_factor)
    ideal = decay[0] + d_b / (2.0 * total_mass_kg)
    with np.errstate(divide="ignore", invalid="ignore"):
        efficiency = np.where(d_b > 0, (decay - decay[0]) / (d_b / (2.0 * total_mass_kg)), 1.0)
    paper_index = int(np.flatnonzero(d_b == paper_d_b)[0])
    paper_efficiency = float(efficiency[paper_index])
    unstable = d_b[decay <= 0.0]
    monotone = bool(np.all(np.diff(decay) > 0))
    hard = (not monotone) or unstable.size > 0 or paper_efficiency < efficiency_min
    held = shared_band and hard
    best = int(np.argmax(decay))
    reasons = []
    if not monotone:
        reasons.append(f"the base decay rate does not grow with D_b (largest {decay[best]:.3f} 1/s at "
                       f"D_b = {d_b[best]:g} N s/m)")
    if unstable.size:
        reasons.append(f"the base mode is unstable from D_b = {unstable[0]:g} N s/m")
    reasons.append(f"at the paper's D_b = {paper_d_b:g} N s/m the decay rate is {decay[paper_index]:.3f} 1/s against "
                   f"{ideal[paper_index]:.3f} 1/s for an ideal damper (efficiency {paper_efficiency:.2f})")
    explanation = (f"base {base_frequency_rad_s:.2f} rad/s, closest arm mode {closest:.2f} rad/s "
                   f"({'within' if shared_band else 'outside'} a factor {band_factor:g}); " + "; ".join(reasons) + ". "
                   + ("IVD is hard to tune here, as the paper says, and the shared band explains it." if held else
                      "The shared band is present but IVD tunes like a damper." if shared_band else
                      "Base and arm bands are separated here."))
    return ClaimResult("e", "Section V: IVD's gain is hard to tune because base and arm share a frequency band", held,
                       {"d_b_ns_per_m": d_b.tolist(), "base_decay_rate_per_s": decay.tolist(),
                        "ideal_decay_rate_per_s": ideal.tolist(), "efficiency": efficiency.tolist(),
                        "paper_d_b_ns_per_m": paper_d_b, "paper_efficiency": paper_efficiency,
                        "unstable_from_d_b": None if unstable.size == 0 else float(unstable[0]),
                        "monotone": monotone, "base_frequency_rad_s": base_frequency_rad_s,
                        "closest_arm_frequency_rad_s": closest, "shared_band": shared_band,
                        "hard_to_tune": hard}, explanation)
