"""``racjax map --refine``: per-tile summaries from the arm-angle resolver.

The runner's ``summarise`` hook: each tile's tips go through
:func:`racjax.redundancy.resolver.best_arm_angle` (refined optimum, second peak and, with limits,
the best feasible configuration) instead of the reduction over the K grid angles.
"""

from __future__ import annotations

import numpy as np

from ..batch.route import route_of
from ..ik.arm_angle import wrap_arm_angle
from ..model.robot import Robot
from ..rac.objectives import as_objective
from ..redundancy.resolver import best_arm_angle
from .mapfile import ChunkSummary


def make_refine_summary(limits=None, objective: str = "lexicographic"):
    """A ``summarise(robot, tips, arm_angles, result)`` for racjax.maps.runner: best and worst from
    :func:`best_arm_angle` (refined; arm angles reported in the map's [0, 2 pi) convention),
    the second peak, and with ``limits`` the best feasible configuration."""

    def summarise(robot: Robot, tips, arm_angles, result):
        res = best_arm_angle(
            robot, np.asarray(tips), limits=limits, objective=as_objective(objective)
        )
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
        if route_of(robot).kind.general:  # the branch of the best configuration
            fields["best_branch"] = np.where(ok, res.branch, np.nan).astype(res.measure.dtype)
        return ChunkSummary(**fields)

    return summarise
