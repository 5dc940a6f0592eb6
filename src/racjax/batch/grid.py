"""Batched evaluation of the RAC measure over tips x arm angles: the one place that batches.

``measure_on_grid(robot, tips, arm_angles)`` evaluates every (tip, arm angle) pair through the
arm-angle IK and the modal analysis, in chunks of tips so that memory does not grow with the
grid. Two interchangeable routes (``method=``):

* ``"fast"``: the fused structure-of-arrays kernel of :mod:`racjax.batch.fast_kernel` for
  shoulder-elbow arms (passive joints before the shoulder, any m >= 1), which shares the IK and
  the factorisation of the active mass matrix across arm angles: tens of millions of
  evaluations per second on two CPU cores in float64.
* ``"generic"``: ``jax.vmap`` of :func:`racjax.arm_angle_ik` + :func:`racjax.modal_analysis`,
  the reference for any robot with an arm-angle IK; no LAPACK calls (its small factorisations
  are unrolled, :mod:`racjax.util.smallmat`).

* ``"general"``: :mod:`racjax.batch.general`, a numerical arm-angle IK (Newton steps, every IK
  branch, the best one) for any chain with four active joints, e.g. arms whose shoulder axes
  do not intersect; the measure is that of the best branch at each (tip, psi), the branches
  from the multi-start tables of :mod:`racjax.batch.general`.
* ``"free-joint"`` (opt-in): for a general arm with a closed-form free-joint decomposition
  (:mod:`racjax.ik.free_joint`), the branches from :mod:`racjax.batch.free_joint` (every
  configuration at the arm angle on every branch's curve): 5.4x faster on TALOS, but not yet
  the default: on 32 TALOS tips x 36 angles it lost 3 (tip, psi) pairs that the multi-start
  route finds and was 128 % lower at one (docs/general-arms.md).

``"auto"`` (default) takes the robot's route, decided once by
:func:`racjax.batch.route.route_of` (the options are mapped by
:meth:`racjax.batch.route.Route.kernel`): the general (multi-start) route for robots without
a spherical shoulder (no ``robot.arm_joints``) and otherwise the fast route whenever
:func:`racjax.batch.fast_kernel.fast_path_reason` allows it. Fast and generic agree to ~1e-13
relative (tests/test_grid.py) except for the singular flags:
the generic route also flags the Euler gimbal lock of the shoulder joints (a coordinate
artefact; the fast route returns the regular, continuous value there), and the two J_v
conditioning tests differ in a thin band at the workspace boundary
(see :mod:`racjax.batch.fast_kernel`).
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Literal, NamedTuple, TypeAlias

import jax
import jax.numpy as jnp
import numpy as np
from numpy.typing import ArrayLike

from ..ik.arm_angle import arm_angle_ik
from ..model.robot import Robot
from ..rac.measure import measure_from_factors
from ..rac.modal import modal_analysis
from .arguments import arm_angle_array, count, tip_array
from .chunks import call_rows, pad_rows
from .fast_kernel import fast_chunk_jit
from .free_joint import grid_measure as free_joint_grid
from .general import grid_chunk as general_chunk
from .route import Kernel, route_of

# -- the chunk budgets of racjax, in evaluations (tips x arm angles) per jitted call: tips per
# call :func:`tips_per_call`, a smaller batch padded to :func:`.chunks.call_rows` ---------------
#: the in-memory :func:`measure_on_grid` / :func:`measure_chunks` when ``chunk`` is not given
#: (any route; the full (T, K, m) results reach the host): large enough to amortise the call
#: overhead, small enough that a chunk's buffers stay at a few MB
GRID_CHUNK_EVALUATIONS = 1 << 18
#: ``racjax map`` on the fused fast route, where only per-tip results reach the host
#: (scripts/map_benchmark.py: 2**19 halves the per-chunk overhead of 2**17; the device buffers
#: are a few (P, K) arrays of 4 MB)
MAP_FAST_CHUNK_EVALUATIONS = 1 << 19
#: ``racjax map`` on the generic route (vmapped 5 x 5 LAPACK, ~1e5 evaluations/s) and with a
#: custom kernel (full (P, K, m) arrays on the host); --refine keeps the budget of the route
#: its sweep takes
MAP_CHUNK_EVALUATIONS = 1 << 17
#: ``racjax map`` on the general route (numerical IK per branch, :mod:`racjax.batch.general`):
#: small chunks, so the progress bar moves and an interrupted job loses little
MAP_GENERAL_CHUNK_EVALUATIONS = 1 << 12


def tips_per_call(evaluations: int, per_tip: int) -> int:
    """Tips per jitted call for a budget of ``evaluations`` and ``per_tip`` evaluations per tip
    (K arm angles): ``evaluations // per_tip``, at least 1."""
    return max(1, evaluations // max(per_tip, 1))


#: the ``method`` of :func:`measure_on_grid` / :func:`measure_chunks`, mapped to a kernel by
#: :meth:`racjax.batch.route.Route.kernel`
GridMethod: TypeAlias = Literal[
    "auto", "fast", "generic", "general", "general-multistart", "free-joint"
]


class GridResult(NamedTuple):
    """Measure over a (T tips, K arm angles) grid.

    measure: (T, K, m) RAC measure per mode, m/N; NaN where unreachable or singular.
    omega: (T, K, m) natural frequencies, rad/s, ascending; NaN where unreachable or singular.
    valid: (T, K) bool, reachable and non-singular.
    """

    measure: np.ndarray
    omega: np.ndarray
    valid: np.ndarray


def evaluate(robot: Robot, tip: jax.Array, psi: jax.Array):
    """Single (tip (3,), psi ()) -> (measure (m,), omega (m,), valid ()) via IK + modes."""
    q, reachable = arm_angle_ik(robot, tip, psi)
    modes = modal_analysis(robot, jnp.where(reachable, q, robot.rest_configuration()))
    w = measure_from_factors(modes)
    valid = reachable & ~modes.singular
    return jnp.where(valid, w, jnp.nan), jnp.where(valid, modes.omega, jnp.nan), valid


@jax.jit
def generic_chunk(robot: Robot, tips: jax.Array, arm_angles: jax.Array):
    """The generic route on one chunk: (w (T, K, m) m/N, omega (T, K, m) rad/s, valid (T, K))
    for tips (T, 3) m times arm angles (K,) rad, by :func:`evaluate` (NaN where invalid)."""
    per_angle = jax.vmap(evaluate, in_axes=(None, None, 0))
    return jax.vmap(per_angle, in_axes=(None, 0, None))(robot, tips, arm_angles)


def _chunk_size(T: int, K: int, chunk: int | None) -> int:
    if chunk is None:
        chunk = tips_per_call(GRID_CHUNK_EVALUATIONS, K)
    return call_rows(T, count(chunk, "chunk", 1))


def measure_chunks(
    robot: Robot,
    tips: ArrayLike,
    arm_angles: ArrayLike,
    chunk: int | None = None,
    *,
    method: GridMethod = "auto",
) -> Iterator[tuple[int, int, GridResult]]:
    """Yield ``(start, stop, GridResult)`` for consecutive blocks ``tips[start:stop]``.

    Same arguments as :func:`measure_on_grid`; memory is bounded by one chunk (plus one in
    flight: the next chunk is dispatched before the current one is handed out), so a caller that
    reduces or writes each block can map grids of any size.
    """
    dtype = robot.dtype
    tips = tip_array(tips, dtype)
    psi = arm_angle_array(arm_angles)
    route = route_of(robot)
    kernel = route.kernel(method)  # the free-joint route is opt-in: see the module docstring
    T, K = tips.shape[0], psi.shape[0]
    B = _chunk_size(T, K, chunk)
    if T == 0 or K == 0:
        return
    if kernel is Kernel.FAST:
        with np.errstate(invalid="ignore"):  # a non-finite psi: NaN, so valid is False there
            cos_psi, sin_psi = np.cos(psi), np.sin(psi)
        cos_psi, sin_psi = jnp.asarray(cos_psi, dtype), jnp.asarray(sin_psi, dtype)
        call = lambda block: fast_chunk_jit(robot, block, cos_psi, sin_psi)
    elif kernel is Kernel.FREE_JOINT:
        dec = route.decomposition
        assert dec is not None  # the free-joint kernel is only given where it decomposes
        call = lambda block: free_joint_grid(robot, dec, block, psi)[:3]
    elif kernel is Kernel.MULTISTART:
        psi_j = jnp.asarray(psi, dtype)
        call = lambda block: tuple(general_chunk(robot, block, psi_j))[:3]
    else:
        psi_j = jnp.asarray(psi, dtype)
        call = lambda block: generic_chunk(robot, block, psi_j)

    def dispatch(start: int):
        block = pad_rows(tips[start : start + B], B)
        return start, min(start + B, T), call(jnp.asarray(block))

    pending = dispatch(0)
    while pending is not None:
        start, stop, out = pending
        pending = dispatch(stop) if stop < T else None  # overlap: next chunk computes meanwhile
        n = stop - start
        yield start, stop, GridResult(*(np.asarray(x)[:n] for x in out))


def measure_on_grid(
    robot: Robot,
    tips: ArrayLike,
    arm_angles: ArrayLike,
    chunk: int | None = None,
    *,
    method: GridMethod = "auto",
) -> GridResult:
    """RAC measure for every tip (T, 3) m times every arm angle (K,) rad.

    Args:
        robot: a model with an arm-angle IK (``robot.arm_joints``); its dtype (float64 unless
            ``robot.astype``) is the precision of the computation.
        tips: (T, 3) desired tip positions, world frame, m; (3,) for one tip (T = 1). Other
            shapes are refused (:mod:`racjax.batch.arguments`), never reshaped.
        arm_angles: (K,) arm angles psi, rad (:func:`racjax.arm_angle_ik`); a scalar: K = 1.
            A non-finite tip or arm angle gives NaN and ``valid`` False there.
        chunk: tips per jitted call, an integer >= 1 (the last chunk is padded so one
            compilation serves all); default: about :data:`GRID_CHUNK_EVALUATIONS`
            evaluations per call.
        method: ``"auto"`` (fast kernel when it applies, else generic; general arms: the
            multi-start route), ``"fast"``, ``"generic"``, ``"general"`` (the multi-start
            route, also ``"general-multistart"``) or ``"free-joint"`` (module docstring;
            :data:`racjax.batch.route.METHODS`).

    Returns:
        :class:`GridResult` with arrays of shape (T, K, m), (T, K, m) and (T, K); NaN (and
        ``valid`` False) where the tip is unreachable or the configuration singular.

    Raises:
        ValueError: naming the argument, for a tips or arm_angles shape other than the above,
            a chunk that is not an integer >= 1, or a method that does not apply.
    """
    tips = tip_array(tips, robot.dtype)
    arm_angles = arm_angle_array(arm_angles)
    K = arm_angles.shape[0]
    T, m = tips.shape[0], robot.num_passive
    w = np.full((T, K, m), np.nan, robot.dtype)
    om = np.full((T, K, m), np.nan, robot.dtype)
    ok = np.zeros((T, K), bool)
    for start, stop, res in measure_chunks(robot, tips, arm_angles, chunk, method=method):
        w[start:stop], om[start:stop], ok[start:stop] = res
    return GridResult(w, om, ok)
