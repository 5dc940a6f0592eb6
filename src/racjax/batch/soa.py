"""Structure-of-arrays kernel of the RAC measure for a batch of configurations of any chain
with four active joints (the general arm-angle route's measure stage).

:func:`measure_batch` computes, for configurations given by their four active joints (the
passive joints at equilibrium), what the general route takes from
:func:`racjax.modal_analysis` + :func:`racjax.rac.measure.measure_from_factors`: the RAC
measure w per mode (m/N), the natural frequencies omega (rad/s) and the singular flag of
:func:`racjax.rac.modal.singularity_flag`. It equals the single-configuration reference
functions to ~1e-14 of max|w| with identical NaN masks (tests/test_soa.py: TALOS, G1,
TIAGo, the paper robot, near-singular configurations included). The reference functions stay
the definition and the ``jax.grad`` API: derivatives of :func:`measure_batch` (with respect to
the configurations or the robot's leaves) are those of the reference, by a ``custom_jvp``.

How it is built (why it is ~10x faster than ``jit(vmap(...))`` of the reference on XLA:CPU):

1. Batch axis last: every scalar of the 3 x 3 / N x N algebra is a (C,) array of lanes and
   every product is written out element-wise (:mod:`racjax.util.smallmat`'s nested lists).
   When the robot's leaves are concrete (not traced), they are Python floats while the
   kernel is traced, so products with 0, 1 and -1 (joint axes, identity rotations, the prefix
   of the chain before the first active joint, passive joints at equilibrium) vanish at trace
   time ("folded"); with traced leaves (the robot an argument of a jitted caller) the same
   code runs on 0-d arrays (every product kept, same results).
2. Stored intermediates: XLA:CPU copies cheap element-wise producers into every consumer
   fusion, so a deep scalar graph is recomputed many times over (measured on TALOS without
   the stores: 1540 multiplies traced, 6559 after optimisation; with them 2114). Each joint's
   rotation and
   position, each link's world inertia, the composite bodies, M, J and the factorisation are
   divided by a runtime vector of ones (:func:`_stored`; XLA never duplicates a divide), which
   makes XLA store them once (tests/test_soa.py counts the optimised program's multiplies).
3. ``lax.map`` over chunks of :data:`CHUNK` lanes keeps the stored intermediates in cache.
4. The singular test: the mass test (LDL^T pivots of M_aa) is computed in every lane, as in
   the reference; the Jacobian test (one-sided Jacobi singular values of D^-1/2 L^-1 J_v^T)
   only in chunks with a lane that a cheap proof does not clear (``lax.cond``): with
   lambda_1 <= lambda_2 <= lambda_3 the eigenvalues of R_0 = J_v M_aa^-1 J_v^T (the squared
   singular values), det(R_0) / tr(R_0)^3 <= lambda_1 / lambda_3, so ``4 det / tr^3 >``
   :func:`proof_threshold` (float64: 1e-10, i.e. lambda_1 / lambda_3 > 25 x the test's
   threshold 1e-12, far above the rounding of det) proves the lane regular. Modes: closed
   form for m <= 2, :func:`racjax.util.smallmat.jacobi_eigh` on the stacked m x m problem
   beyond (as the reference).

The mass matrix comes from composite bodies (the CRBA in the world frame): for joints k <= j,
``M_kj = S_k . f_j`` with f_j the momentum of the bodies beyond joint j moving with joint j at
unit rate (force ``L_j = mu_j a_j x (g_j - p_j)``, moment about their centre of mass
``I_j a_j``), taken about joint k's origin; equal to the reference's sum over links of
``m Jc^T Jc + Jw^T I Jw`` to rounding.
"""

from __future__ import annotations

import functools
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import DTypeLike

from ..model.robot import Robot
from ..model.structure import general_arm_joints
from ..rac.measure import measure_from_factors
from ..rac.modal import modal_analysis, singularity_thresholds
from ..util import smallmat
from ..util.lanes import add as _add
from ..util.lanes import const as _const
from ..util.lanes import cos as _cos
from ..util.lanes import cross as _cross
from ..util.lanes import dot as _dot
from ..util.lanes import matmul as _matmul
from ..util.lanes import matvec as _matvec
from ..util.lanes import mul as _mul
from ..util.lanes import neg as _neg
from ..util.lanes import sin as _sin
from ..util.lanes import sub as _sub
from ..util.lanes import total as _sum
from ..util.lanes import vadd as _vadd
from ..util.lanes import vscale as _vscale
from ..util.lanes import vsub as _vsub

#: lanes per ``lax.map`` step (the stored intermediates of one chunk stay in L2)
CHUNK = 1024


def _stored(x, ones):
    """x (a scalar or nested tuples/lists of them) with every lane array divided by the
    runtime vector ``ones``: XLA stores a divide's result instead of recomputing its
    producers in every consumer (module docstring, 2.). Constants are returned as they are."""
    if isinstance(x, (tuple, list)):
        return type(x)(_stored(v, ones) for v in x)
    if _const(x) or x is None or jnp.ndim(x) == 0:
        return x
    return x / ones


# ------------------------------------------------------------------------------------------
# the robot's constants


class _Constants(NamedTuple):
    """The robot's leaves as nested tuples of scalars: Python floats (concrete robot: folded)
    or 0-d arrays (traced robot); see :func:`_constants`."""

    origin_xyz: Any  #: N x 3
    origin_rot: Any  #: N x 3 x 3
    axis: Any  #: N x 3
    link_mass: Any  #: N
    link_com: Any  #: N x 3
    link_inertia: Any  #: N x 3 x 3
    tip_xyz: Any  #: 3
    stiffness: Any  #: m
    equilibrium: Any  #: m
    folded: bool


def is_concrete(robot: Robot) -> bool:
    """True when every numeric leaf of ``robot`` is a concrete value (not traced by
    ``jit``/``grad``/``vmap``): the kernel then folds them in as constants."""
    return not any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(robot))


def _constants(robot: Robot) -> _Constants:
    folded = is_concrete(robot)

    def nest(x):
        if folded:
            return np.asarray(x, np.float64).tolist()  # nested lists of Python floats

        def go(a):
            return [go(a[i]) for i in range(a.shape[0])] if a.ndim else a

        return go(x)

    def tup(x):
        return tuple(tup(v) for v in x) if isinstance(x, list) else x

    get = lambda name: tup(nest(getattr(robot, name)))
    return _Constants(
        get("origin_xyz"),
        get("origin_rot"),
        get("axis"),
        get("link_mass"),
        get("link_com"),
        get("link_inertia"),
        get("tip_xyz"),
        get("stiffness"),
        get("equilibrium"),
        folded,
    )


def proof_threshold(dtype: DTypeLike) -> float:
    """Lower bound on ``4 det(R_0) / tr(R_0)^3`` that proves a lane regular (Jacobian test):
    the larger of 100 x the test's threshold on lambda_min / lambda_max of R_0 (``jac_min^2``;
    with the factor 4, a 25x margin) and 1000 eps, far above the rounding of
    det(R_0) / tr(R_0)^3 (a few eps). float64: 1e-10; float32: 1.2e-4."""
    _, jac_min = singularity_thresholds(dtype)
    return max(100.0 * jac_min**2, 1000.0 * float(jnp.finfo(dtype).eps))


# ------------------------------------------------------------------------------------------
# the kernel on one chunk of lanes


def _rotation(axis, c, s):
    """Rot(axis, q) = c I + s [a]_x + (1 - c) a a^T, entries folded (axis constant or 0-d)."""
    skew = (
        (0.0, _neg(axis[2]), axis[1]),
        (axis[2], 0.0, _neg(axis[0])),
        (_neg(axis[1]), axis[0], 0.0),
    )
    one_c = _sub(1.0, c)
    return tuple(
        tuple(
            _add(
                _add(_mul(c, 1.0 if i == j else 0.0), _mul(s, skew[i][j])),
                _mul(one_c, _mul(axis[i], axis[j])),
            )
            for j in range(3)
        )
        for i in range(3)
    )


def _frames(k: _Constants, structure, qa, ones):
    """World rotation R_i, origin p_i, axis a_i of every joint frame and the tip position."""
    N, active, passive, prismatic = structure
    R: Any = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
    p: Any = (0.0, 0.0, 0.0)
    frames = []
    for i in range(N):
        p = _vadd(p, _matvec(R, k.origin_xyz[i]))
        q = qa[active.index(i)] if i in active else k.equilibrium[passive.index(i)]
        P = _matmul(R, k.origin_rot[i])
        if prismatic[i]:
            R = P
            p = _stored(_vadd(p, _vscale(q, _matvec(R, k.axis[i]))), ones)
        else:
            c, s = _stored((_cos(q), _sin(q)), ones)
            R = _stored(_matmul(P, _rotation(k.axis[i], c, s)), ones)
            p = _stored(p, ones)
        frames.append((R, p, _stored(_matvec(R, k.axis[i]), ones)))
    R, p, _ = frames[-1]
    tip = _stored(_vadd(p, _matvec(R, k.tip_xyz)), ones)
    return frames, tip


def _world_inertia(R, inertia):
    """R I R^T (3 x 3, symmetric) of a link's inertia I about its centre of mass."""
    T = _matmul(R, inertia)
    W = [[None] * 3 for _ in range(3)]
    for i in range(3):
        for j in range(i, 3):
            W[i][j] = W[j][i] = _dot(T[i], R[j])
    return tuple(tuple(r) for r in W)


def _mass_matrix(k: _Constants, structure, frames, ones):
    """N x N joint-space inertia M by composite bodies (module docstring)."""
    N, _, _, prismatic = structure
    # composite body beyond joint j: (mass, centre of mass g, inertia about g), tip to root
    composite: list[Any] = [None] * N
    body = None
    for i in reversed(range(N)):
        R, p, _ = frames[i]
        mass = k.link_mass[i]
        com = _vadd(p, _matvec(R, k.link_com[i]))
        inertia = _world_inertia(R, k.link_inertia[i])
        link = (mass, com, inertia)
        body = link if body is None else _combine(link, body, folded=k.folded)
        body = _stored(body, ones)
        composite[i] = body
    M = [[None] * N for _ in range(N)]
    for j in range(N):
        mu, g, inertia = composite[j]
        _, p_j, a_j = frames[j]
        if prismatic[j]:
            force = _vscale(mu, a_j)
            moment_g: Any = (0.0, 0.0, 0.0)
        else:
            force = _vscale(mu, _cross(a_j, _vsub(g, p_j)))
            moment_g = _matvec(inertia, a_j)
        force, moment_g = _stored((force, moment_g), ones)
        for kk in range(j + 1):
            _, p_k, a_k = frames[kk]
            if prismatic[kk]:
                M[kk][j] = _dot(a_k, force)
            else:
                moment = _vadd(moment_g, _cross(_vsub(g, p_k), force))
                M[kk][j] = _dot(a_k, moment)
            M[j][kk] = M[kk][j]
    return _stored(M, ones)


def _combine(x, y, folded: bool):
    """The composite of two bodies (mass, centre of mass, inertia about it)."""
    m1, g1, I1 = x
    m2, g2, I2 = y
    mu = _add(m1, m2)
    if folded:
        if mu == 0.0:
            return (
                0.0,
                g2,
                tuple(tuple(_add(a, b) for a, b in zip(r1, r2)) for r1, r2 in zip(I1, I2)),
            )
        f1, f2, red = m1 / mu, m2 / mu, m1 * m2 / mu
    else:
        safe = jnp.where(mu > 0, mu, 1.0)
        f1, f2, red = m1 / safe, jnp.where(mu > 0, m2 / safe, 1.0), m1 * m2 / safe
    g = _vadd(_vscale(f1, g1), _vscale(f2, g2))
    d = _vsub(g1, g2)
    d2 = _dot(d, d)
    inertia = tuple(
        tuple(
            _add(
                _add(I1[i][j], I2[i][j]),
                _mul(red, _sub(d2 if i == j else 0.0, _mul(d[i], d[j]))),
            )
            for j in range(3)
        )
        for i in range(3)
    )
    return (mu, g, inertia)


def _tip_jacobian(structure, frames, tip):
    """3 x N tip Jacobian as columns (N lists of 3)."""
    N, _, _, prismatic = structure
    cols = []
    for j in range(N):
        _, p, a = frames[j]
        cols.append(a if prismatic[j] else _cross(a, _vsub(tip, p)))
    return cols


def _chunk(k: _Constants, structure, qa, keep, exact_everywhere: bool = False):
    """(w (m, C), omega (m, C), singular (C,)) of one chunk: qa 4 x (C,) active joints, keep
    (C,) bool the lanes whose result is wanted (the others may skip the exact test)."""
    _, active, passive, _ = structure
    m = len(passive)
    dtype = qa[0].dtype
    ones = jnp.where(jnp.isnan(qa[0]), jnp.nan, jnp.ones_like(qa[0]))  # runtime ones (2.)
    frames, tip = _frames(k, structure, qa, ones)
    M = _mass_matrix(k, structure, frames, ones)
    Jcols = _tip_jacobian(structure, frames, tip)
    M_aa = [[M[i][j] for j in active] for i in active]
    M_ap = [[M[i][j] for j in passive] for i in active]
    M_pp = [[M[i][j] for j in passive] for i in passive]
    J_v = [Jcols[j] for j in active]  # J_v^T rows (4 x 3)
    J_p = [Jcols[j] for j in passive]  # J_p^T rows (m x 3)
    n = len(active)
    # mass test, as racjax.rac.modal.singularity_flag
    mass_min, jac_min = singularity_thresholds(dtype)
    L, D = smallmat.ldl(M_aa)
    L, D = _stored((L, D), ones)
    diag_max = functools.reduce(jnp.maximum, [M_aa[i][i] for i in range(n)])
    piv_min = functools.reduce(jnp.minimum, D)
    bad_m = ~(piv_min > mass_min * diag_max)
    # Y = D^-1/2 L^-1 [M_ap, J_v^T]: every product below is a Gram matrix (as the reference)
    rhs = [list(M_ap[i]) + list(J_v[i]) for i in range(n)]
    Z = smallmat.unit_lower_solve(L, rhs)
    isd = [1.0 / jnp.sqrt(D[i]) for i in range(n)]
    Y = _stored([[_mul(z, isd[i]) for z in Z[i]] for i in range(n)], ones)
    Y_p = [row[:m] for row in Y]
    Y_v = [row[m:] for row in Y]
    col = lambda A, c: [A[i][c] for i in range(n)]
    G = [[_dot(col(Y_v, r), col(Y_p, j)) for j in range(m)] for r in range(3)]  # (3, m)
    S = [[_sub(M_pp[i][j], _dot(col(Y_p, i), col(Y_p, j))) for j in range(m)] for i in range(m)]
    G, S = _stored((G, S), ones)
    R0 = [[_dot(col(Y_v, i), col(Y_v, j)) for j in range(3)] for i in range(3)]
    # cheap proof of regularity (module docstring, 4.)
    tr = R0[0][0] + R0[1][1] + R0[2][2]
    det = (
        R0[0][0] * (R0[1][1] * R0[2][2] - R0[1][2] * R0[1][2])
        - R0[0][1] * (R0[0][1] * R0[2][2] - R0[1][2] * R0[0][2])
        + R0[0][2] * (R0[0][1] * R0[1][2] - R0[1][1] * R0[0][2])
    )
    proven = (4.0 * det > proof_threshold(dtype) * tr * tr * tr) | ~keep | bad_m

    def jacobian_test(_):  # racjax.rac.modal.singularity_flag's, unit pivots where bad_m
        unit = [jnp.where(bad_m, 1.0, d) for d in D]
        cols = [[Z[i][m + c] / jnp.sqrt(unit[i]) for i in range(n)] for c in range(3)]
        sv = smallmat.jacobi_singular_values(cols)
        return ~(sv[..., 0] > jac_min * sv[..., -1])

    if exact_everywhere:
        bad_j = jacobian_test(None)
    else:
        bad_j = jax.lax.cond(
            jnp.all(proven),
            lambda _: jnp.zeros_like(bad_m),
            lambda _: jacobian_test(None) & ~proven,
            None,
        )
    singular = bad_m | bad_j
    # modes: K phi = omega^2 S phi, phi^T S phi = 1 (as racjax.rac.modal.reduced_modes)
    kp = k.stiffness
    if m == 1:
        s = S[0][0]
        omega = [jnp.sqrt(_mul(kp[0], 1.0 / s))]
        phi = [[1.0 / jnp.sqrt(s)]]
    else:
        k_isqrt = [1.0 / math.sqrt(x) if _const(x) else 1.0 / jnp.sqrt(x) for x in kp]
        Ssym = [[_mul(_mul(k_isqrt[i], k_isqrt[j]), S[i][j]) for j in range(m)] for i in range(m)]
        if m == 2:
            mu, U = smallmat.eigh2(Ssym[0][0], Ssym[0][1], Ssym[1][1])
            V = [[U[0][0], U[1][0]], [U[0][1], U[1][1]]]  # V[p][i]: component p of mode i
        else:
            lam, Vm = smallmat.jacobi_eigh(jnp.stack([jnp.stack(r, -1) for r in Ssym], -2))
            mu = [lam[..., m - 1 - i] for i in range(m)]
            V = [[Vm[..., p, m - 1 - i] for i in range(m)] for p in range(m)]
        omega = [1.0 / jnp.sqrt(x) for x in mu]
        phi = [[_mul(k_isqrt[p], V[p][i] * omega[i]) for i in range(m)] for p in range(m)]
    w_modes = []
    for i in range(m):
        b = tuple(_sum([_mul(G[r][p], phi[p][i]) for p in range(m)]) for r in range(3))
        Jpphi = tuple(_sum([_mul(J_p[p][r], phi[p][i]) for p in range(m)]) for r in range(3))
        c, b = _stored((_vsub(Jpphi, b), b), ones)
        w_modes.append(_rank_one(c, b))
    nan = jnp.asarray(jnp.nan, dtype)
    bad = singular | ~keep
    w = jnp.stack([jnp.where(bad, nan, x) for x in w_modes])
    return w, jnp.stack([jnp.where(bad, nan, x) for x in omega]), singular


def _rank_one(c, b):
    """lambda_min(R + R^T) for R = -c b^T, cancellation-free (as
    :func:`racjax.rac.measure.rank_one_measure`, without its scaling against under/overflow)."""
    cb = _dot(c, b)
    norms = jnp.sqrt(_dot(c, c) * _dot(b, b))
    cx = _cross(c, b)
    near = cb < 0
    return jnp.where(near, -_dot(cx, cx) / jnp.where(near, norms - cb, 1.0), -cb - norms)


# ------------------------------------------------------------------------------------------
# public entry points


class Measures(NamedTuple):
    """The measure of a batch of B configurations (m vibration modes).

    w: (B, m) RAC measure per mode, m/N, modes by ascending natural frequency (NaN where not
    valid). omega: (B, m) natural frequencies, rad/s (NaN where not valid). valid: (B,) bool,
    wanted (``keep``) and not singular (:func:`racjax.rac.modal.singularity_flag`).
    """

    w: jax.Array
    omega: jax.Array
    valid: jax.Array


def _structure(robot: Robot):
    active, _ = general_arm_joints(robot).get(f"robot {robot.name!r} has no four active joints")
    return robot.num_joints, tuple(active), tuple(robot.passive_index), robot.prismatic


def measure_lanes(
    robot: Robot,
    q_active: jax.Array,
    keep: jax.Array | None = None,
    chunk: int = CHUNK,
    exact_everywhere: bool = False,
    constants: _Constants | None = None,
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The kernel, batch axis last and not differentiable (:func:`measure_batch` is).

    Args:
        robot: the model (concrete leaves are folded in, traced ones are used as they are).
        q_active: (4, B) active joints, rad (m for prismatic ones), chain order; the passive
            joints are at ``robot.equilibrium``.
        keep: (B,) bool, the lanes whose result is wanted (default all); the others come back
            NaN and not valid, and never trigger the exact singular test.
        chunk: lanes per ``lax.map`` step.
        exact_everywhere: run the exact Jacobian test in every chunk (tests: the proof's
            flags must equal it).
        constants: the robot's constants as taken by :func:`_constants` (default: from
            ``robot`` now).

    Returns:
        (w (m, B) m/N, omega (m, B) rad/s, singular (B,) bool); w and omega NaN where singular
        or not kept.
    """
    structure = _structure(robot)
    k = _constants(robot) if constants is None else constants
    dtype = robot.dtype
    q = jnp.asarray(q_active, dtype)
    B = q.shape[1]
    keep = jnp.ones(B, bool) if keep is None else jnp.asarray(keep, bool)
    C = max(1, min(chunk, B))
    n_chunks = -(-B // C)
    pad = n_chunks * C - B
    if pad:
        q = jnp.pad(q, ((0, 0), (0, pad)), mode="edge")
        keep = jnp.pad(keep, (0, pad))
    xs = (jnp.moveaxis(q.reshape(4, n_chunks, C), 1, 0), keep.reshape(n_chunks, C))
    one = lambda x: _chunk(k, structure, [x[0][i] for i in range(4)], x[1], exact_everywhere)
    w, omega, singular = jax.lax.map(one, xs)  # (n, m, C), (n, m, C), (n, C)
    m = w.shape[1]
    flat = lambda a: jnp.moveaxis(a, 1, 0).reshape(m, n_chunks * C)[:, :B]
    return flat(w), flat(omega), singular.reshape(-1)[:B]


def reference_batch(robot: Robot, q_active: jax.Array, keep: jax.Array) -> Measures:
    """:class:`Measures` of q_active (B, 4) by ``vmap`` of the single-configuration reference
    (:func:`racjax.modal_analysis` + :func:`racjax.rac.measure.measure_from_factors`, at the
    rest configuration where not ``keep``, as the general route's reference stage)."""
    active = jnp.asarray(_structure(robot)[1])

    def one(a, wanted):
        q = robot.rest_configuration().at[active].set(jnp.where(wanted, a, 0.0))
        modes = modal_analysis(robot, q)
        valid = wanted & ~modes.singular
        nan = jnp.asarray(jnp.nan, robot.dtype)
        w = jnp.where(valid, measure_from_factors(modes), nan)
        return Measures(w, jnp.where(valid, modes.omega, nan), valid)

    return jax.vmap(one)(q_active, keep)


def _measure(chunk: int, robot: Robot, q_active: jax.Array, keep: jax.Array) -> Measures:
    # a concrete robot's constants are taken here, outside the custom_jvp (which traces its
    # differentiable arguments, the robot included): that is what lets them fold
    folded = _constants(robot) if is_concrete(robot) else None
    return _measure_rule(chunk, folded, robot, q_active, keep)


@functools.partial(jax.custom_jvp, nondiff_argnums=(0, 1))
def _measure_rule(chunk, folded, robot, q_active, keep) -> Measures:
    w, omega, singular = measure_lanes(robot, q_active.T, keep, chunk, constants=folded)
    return Measures(w.T, omega.T, keep & ~singular)


@_measure_rule.defjvp
def _measure_jvp(chunk, folded, primals, tangents):
    robot, q_active, keep = primals
    d_robot, d_q, _ = tangents
    ref = lambda r, q: reference_batch(r, q, keep)
    return jax.jvp(ref, (robot, q_active), (d_robot, d_q))


def measure_batch(
    robot: Robot, q_active: jax.Array, keep: jax.Array | None = None, chunk: int = CHUNK
) -> Measures:
    """RAC measure, natural frequencies and validity of a batch of configurations.

    Args:
        robot: a chain with four active joints (:func:`racjax.model.structure.general_arm_joints`),
            revolute or prismatic; the passive joints at ``robot.equilibrium``.
        q_active: (B, 4) active joints, rad (m for prismatic ones), chain order.
        keep: (B,) bool, the lanes whose result is wanted (default all: e.g. the converged IK
            solutions); the others come back NaN, not valid, at no extra cost.
        chunk: lanes per ``lax.map`` step.

    Returns:
        :class:`Measures` (w (B, m) m/N, omega (B, m) rad/s, valid (B,)), equal to
        :func:`reference_batch` to ~1e-14 of max|w| with the same valid mask.

    Traceable (use it inside your jitted programs). Called outside ``jit`` with a concrete
    robot it runs a compiled program specialised to that robot's leaves (cached by their
    values). ``jax.grad``/``jax.jvp`` with respect to ``q_active`` or the robot's leaves give
    the reference's derivatives (a ``custom_jvp``).
    """
    q = jnp.asarray(q_active, robot.dtype)
    if q.ndim != 2 or q.shape[1] != 4:
        raise ValueError(f"q_active must have shape (B, 4), got {q.shape}")
    keep = jnp.ones(q.shape[0], bool) if keep is None else jnp.asarray(keep, bool)
    if keep.shape != q.shape[:1]:
        raise ValueError(f"keep must have shape ({q.shape[0]},), got {keep.shape}")
    if (
        is_concrete(robot)
        and not isinstance(q, jax.core.Tracer)
        and not isinstance(keep, jax.core.Tracer)
    ):
        return _compiled(_robot_key(robot), robot, chunk)(q, keep)
    return _measure(chunk, robot, q, keep)


#: leaves the kernel does not read: robots that differ only there share a compiled program
_UNUSED_LEAVES = ("lower", "upper")


def _robot_key(robot: Robot):
    leaves = tuple(
        (name, str(x.dtype), x.shape, x.tobytes())
        for name, x in robot.numpy().items()
        if name not in _UNUSED_LEAVES
    )
    return jax.tree_util.tree_structure(robot), leaves  # the treedef holds the static metadata


_COMPILED: dict = {}


def _compiled(key, robot: Robot, chunk: int):
    """A jitted :func:`measure_batch` with ``robot``'s leaves folded in (cached by value)."""
    if (key, chunk) not in _COMPILED:
        if len(_COMPILED) >= 16:
            _COMPILED.pop(next(iter(_COMPILED)))
        _COMPILED[key, chunk] = jax.jit(lambda q, keep: _measure(chunk, robot, q, keep))
    return _COMPILED[key, chunk]
