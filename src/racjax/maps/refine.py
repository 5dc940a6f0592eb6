"""``racjax map --refine``: per-tile summaries from the arm-angle resolver.

The runner's ``summarise`` hook: each tile's tips go through
:func:`racjax.redundancy.resolver.best_arm_angle` (refined optimum, second peak and, with limits,
the best feasible configuration) instead of the reduction over the K grid angles.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ..ik.arm_angle import wrap_arm_angle
from ..model.limits import resolve_limits
from ..model.robot import Robot
from ..redundancy.resolver import best_arm_angle
from .mapfile import XYZ_VARIABLES

#: extra (x, y, z) variables a refined map holds: name -> (units, long_name)
REFINED_VARIABLES = {
    "second_arm_angle": (
        "rad",
        "arm angle of the second robustness peak (refined), in [0, 2 pi); NaN: no second peak",
    ),
    "second_measure": (
        "m/N",
        "objective at the second robustness peak (refined); NaN: no second peak",
    ),
    "ambiguous": ("1", "1 where best and second peak are equal within the tie tolerance"),
}
#: extra variables of a refined map with joint limits
FEASIBLE_VARIABLES = {
    "best_within_limits": ("1", "1 where the best configuration is inside the joint limits"),
    "best_feasible_arm_angle": (
        "rad",
        "arm angle of the best configuration inside the limits, in [0, 2 pi); NaN: none found",
    ),
    "best_feasible_measure": (
        "m/N",
        "objective of the best configuration inside the limits; NaN: none found",
    ),
}


def _summary_type(name: str, extra: dict, doc: str):
    """A NamedTuple of (T, ...) arrays: the map's per-tip fields (mapfile.XYZ_VARIABLES, the
    fields of racjax.maps.summaries.ChunkSummary) followed by ``extra``'s names."""
    # the fields come from XYZ_VARIABLES at import: a functional NamedTuple mypy cannot check
    cls = NamedTuple(name, [(n, np.ndarray) for n in (*XYZ_VARIABLES, *extra)])  # type: ignore[misc]
    cls.__doc__ = doc
    return cls


RefinedSummary = _summary_type(
    "RefinedSummary",
    REFINED_VARIABLES,
    "The mapper's per-tip fields (racjax.maps.summaries.ChunkSummary) refined by best_arm_angle, "
    "plus the second peak.",
)
RefinedFeasibleSummary = _summary_type(
    "RefinedFeasibleSummary",
    {**REFINED_VARIABLES, **FEASIBLE_VARIABLES},
    "RefinedSummary plus the best configuration within the joint limits.",
)


def refine_description(robot: Robot, limits=None, objective: str = "lexicographic") -> dict:
    """JSON-able identity of a --refine job (part of the map's job fingerprint)."""
    lim = resolve_limits(robot, limits)
    return {
        "resolver": "arm-angle",
        "objective": objective,
        "limits": None
        if lim is None
        else [
            [v if np.isfinite(v) else None for v in np.asarray(b).tolist()]
            for b in (lim.lower, lim.upper)
        ],
    }


_TYPES: dict = {}


def _refined_type(extra: tuple[str, ...]):
    """The summary NamedTuple of a refined map with extra field names ``extra`` (cached)."""
    if extra not in _TYPES:
        names = dict.fromkeys(extra, ("", ""))
        _TYPES[extra] = _summary_type(
            "RefinedSummary", names, "RefinedSummary with the fields " + ", ".join(extra)
        )
    return _TYPES[extra]


def refined_variable_names(limits_given: bool) -> dict:
    """{name: (units, long_name)} of the datasets a refined map adds."""
    return {**REFINED_VARIABLES, **(FEASIBLE_VARIABLES if limits_given else {})}


def make_refine_summary(limits=None, objective: str = "lexicographic"):
    """A ``summarise(robot, tips, arm_angles, result)`` for racjax.maps.runner: best and worst from
    :func:`best_arm_angle` (refined; arm angles reported in the map's [0, 2 pi) convention),
    the second peak, and with ``limits`` the best feasible configuration."""

    def summarise(robot: Robot, tips, arm_angles, result):
        res = best_arm_angle(robot, np.asarray(tips), limits=limits, objective=objective)
        to_map = wrap_arm_angle  # already in [0, 2 pi): NaN stays NaN
        ok = res.valid
        fields = {
            "best_arm_angle": to_map(res.arm_angle),
            "best_measure": res.measure,
            "worst_arm_angle": to_map(res.worst_arm_angle),
            "worst_measure": res.worst_measure,
            "best_joint_angles": res.q,
            "best_natural_frequency": res.natural_frequency,
            "reachable": ok.astype(np.uint8),
            "second_arm_angle": to_map(res.second_arm_angle),
            "second_measure": res.second_measure,
            "ambiguous": res.ambiguous.astype(res.measure.dtype),
        }
        if limits is not None:
            fields |= {
                "best_within_limits": np.where(ok, res.best_within_limits, np.nan),
                "best_feasible_arm_angle": to_map(res.best_feasible_arm_angle),
                "best_feasible_measure": res.best_feasible_measure,
            }
        from .spec import is_general_arm

        if not is_general_arm(robot):
            cls = RefinedFeasibleSummary if limits is not None else RefinedSummary
            return cls(**fields)
        # general arm: the branch of the best configuration (the map's GENERAL_VARIABLES)
        fields["best_branch"] = np.where(ok, res.branch, np.nan).astype(res.measure.dtype)
        return _refined_type(tuple(fields)[len(XYZ_VARIABLES) :])(**fields)

    return summarise
