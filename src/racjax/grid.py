"""Batched evaluation of the RAC measure over tips x arm angles: the one place that vmaps.

``measure_on_grid(robot, tips, arm_angles)`` evaluates every (tip, arm angle) pair through the
arm-angle IK and the modal analysis, in chunks of tips so that memory does not grow with the
grid.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .arm_angle import arm_angle_ik
from .measure import measure_from_modes
from .modal import modal_analysis
from .model import Robot


class GridResult(NamedTuple):
    """Measure over a (T tips, K arm angles) grid.

    measure: (T, K, m) RAC measure per mode, m/N; NaN where unreachable or singular.
    omega: (T, K, m) natural frequencies, rad/s; NaN where unreachable or singular.
    valid: (T, K) bool, reachable and non-singular.
    """

    measure: np.ndarray
    omega: np.ndarray
    valid: np.ndarray


def evaluate(robot: Robot, tip: jax.Array, psi: jax.Array):
    """Single (tip (3,), psi ()) -> (measure (m,), omega (m,), valid ()) via IK + modes."""
    q, reachable = arm_angle_ik(robot, tip, psi)
    modes = modal_analysis(robot, jnp.where(reachable, q, robot.rest_configuration()))
    w = measure_from_modes(modes)
    valid = reachable & ~modes.singular
    return jnp.where(valid, w, jnp.nan), jnp.where(valid, modes.omega, jnp.nan), valid


@partial(jax.jit, static_argnames=())
def _grid_chunk(robot: Robot, tips: jax.Array, arm_angles: jax.Array):
    per_angle = jax.vmap(evaluate, in_axes=(None, None, 0))
    return jax.vmap(per_angle, in_axes=(None, 0, None))(robot, tips, arm_angles)


def measure_on_grid(robot: Robot, tips, arm_angles, chunk: int = 4096) -> GridResult:
    """RAC measure for every tip (T, 3) m times every arm angle (K,) rad.

    Args:
        robot: a model with an arm-angle IK (``robot.arm_joints``).
        tips: (T, 3) desired tip positions, m.
        arm_angles: (K,) arm angles, rad.
        chunk: tips per jitted call (the last chunk is padded so one compilation serves all).

    Returns:
        :class:`GridResult` with arrays of shape (T, K, m), (T, K, m) and (T, K).
    """
    tips = np.asarray(tips, dtype=robot.dtype).reshape(-1, 3)
    arm_angles = jnp.asarray(arm_angles, dtype=robot.dtype).reshape(-1)
    T = tips.shape[0]
    chunk = max(1, min(chunk, T))
    outs = []
    for start in range(0, T, chunk):
        block = tips[start:start + chunk]
        pad = chunk - block.shape[0]
        if pad:
            block = np.concatenate([block, np.repeat(block[-1:], pad, axis=0)])
        w, om, ok = _grid_chunk(robot, jnp.asarray(block), arm_angles)
        outs.append(tuple(np.asarray(x)[: chunk - pad] for x in (w, om, ok)))
    w, om, ok = (np.concatenate([o[i] for o in outs]) for i in range(3))
    return GridResult(w, om, ok)
