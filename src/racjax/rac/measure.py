"""The RAC measure (eq. 22) and the positive-realness tests of section III.

``w_i(q) = lambda_min(R_i + R_i^T) <= 0``, with equality exactly on the robust arm
configuration of mode i (R_i symmetric positive semi-definite). Units of R_i: m/N.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp

from .._typing import JointVector, PerMode
from ..model.robot import Robot
from ..util import smallmat
from .modal import ModalMethod, Modes, modal_analysis, run_after


def _safe_norm(x: jax.Array) -> jax.Array:
    sq = jnp.sum(x * x, axis=-1)
    positive = sq > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, sq, 1.0)), 0.0)


@jax.jit
def rank_one_measure(c: jax.Array, b: jax.Array) -> jax.Array:
    """lambda_min(R + R^T) for R = -c b^T, c and b (..., 3) -> (...): cancellation-free.

    ``w = -(c.b) - |c||b| <= 0``; where ``c.b < 0`` (near the RAC, w -> 0) the two terms cancel,
    so there the exact equivalent ``w = -|c x b|^2 / (|c||b| - c.b)`` is used. Its relative
    error is ~eps / sin(angle(-c, b)), the conditioning of w itself (the plain formula's is
    ~eps / angle^2). For exactly anti-parallel c, b (R symmetric PSD) w is 0 up to
    ~eps^2 |c||b| (an FMA-contracted cross product may leave a rounding residue). c and b are
    scaled by their largest component first, so tiny or huge residues neither underflow nor
    overflow. Both branches use safe denominators so reverse-mode gradients stay finite.
    """
    sc = jnp.max(jnp.abs(c), axis=-1, keepdims=True)
    sb = jnp.max(jnp.abs(b), axis=-1, keepdims=True)
    c = c / jnp.where(sc > 0, sc, 1.0)
    b = b / jnp.where(sb > 0, sb, 1.0)
    cb = jnp.sum(c * b, axis=-1)
    norms = _safe_norm(c) * _safe_norm(b)
    cross2 = jnp.sum(jnp.cross(c, b) ** 2, axis=-1)
    near = cb < 0
    den = jnp.where(near, norms - cb, 1.0)
    return (sc * sb)[..., 0] * jnp.where(near, -cross2 / den, -cb - norms)


@jax.jit
def measure_from_residue(residue: jax.Array) -> jax.Array:
    """Eq. 22 literally, lambda_min(R + R^T), for residues (..., 3, 3) of any rank.

    The 3 x 3 symmetric eigenvalues come from cyclic Jacobi
    (:func:`~racjax.util.smallmat.eigvalsh`; ~eps |R| accurate like LAPACK's, but plain jnp: no
    LAPACK call under vmap/grad)."""
    return smallmat.eigvalsh(residue + jnp.swapaxes(residue, -1, -2))[..., 0]


@jax.jit
def measure_from_modes(modes: Modes) -> jax.Array:
    """(m,) RAC measure from a :class:`~racjax.rac.modal.Modes` (rank-one form when available).

    Modes with rank-one factors (the reduced route) use :func:`rank_one_measure`; the others
    (``c`` NaN: the state-space route) the literal :func:`measure_from_residue`.
    """
    has_factors = ~jnp.any(jnp.isnan(modes.c), axis=-1)
    w_rank_one = rank_one_measure(modes.c, modes.b)
    # The literal branch sees zeros where it is not used (or the residue is NaN): its Jacobi
    # rotations then stay at the guarded t = 0 and their gradients finite, so the discarded
    # branch cannot send NaN into jax.grad of the rank-one one.
    unused = has_factors[..., None, None] | jnp.isnan(modes.residues)
    w_literal = measure_from_residue(jnp.where(unused, 0.0, modes.residues))
    w = jnp.where(has_factors, w_rank_one, w_literal)
    return jnp.where(modes.singular, jnp.nan, w)


def measure_from_factors(modes: Modes) -> jax.Array:
    """(m,) RAC measure of reduced-route :class:`~racjax.rac.modal.Modes` from their rank-one
    factors alone (:func:`rank_one_measure`; NaN where singular). Equal to
    :func:`measure_from_modes` for such modes, without its literal branch (which would
    otherwise be compiled and, under ``jax.grad``, differentiated for nothing)."""
    return jnp.where(modes.singular, jnp.nan, rank_one_measure(modes.c, modes.b))


@partial(jax.jit, static_argnames=("method",))
def rac_measure(robot: Robot, q: JointVector, method: ModalMethod = "reduced") -> PerMode:
    """RAC measure w_i(q) of eq. 22 for each vibration mode, shape (m,), m/N.

    Modes are ordered by natural frequency. NaN at singular configurations (see
    :func:`racjax.modal_analysis`). Differentiable with ``jax.grad`` away from real
    singularities (``method="reduced"``, the default).
    """
    modes = modal_analysis(robot, q, method=method)
    return measure_from_factors(modes) if method == "reduced" else measure_from_modes(modes)


class PositiveRealness(NamedTuple):
    """The conditions of the theorem of section III.A, per mode (m,) and overall ().

    symmetric: R_i = R_i^T (to ``tol`` relative to |R_i|).
    positive_diagonal: every diagonal element kappa^i_jj > 0.
    positive_real: all modes satisfy both, i.e. G(s) is positive real.
    """

    symmetric: jax.Array
    positive_diagonal: jax.Array
    positive_real: jax.Array


@jax.jit
def positive_real_conditions(residues: jax.Array, tol: float = 1e-9) -> PositiveRealness:
    """Test the theorem's conditions 1 and 2 on residues (m, 3, 3)."""
    scale = jnp.max(jnp.abs(residues), axis=(-1, -2))
    asym = jnp.max(jnp.abs(residues - jnp.swapaxes(residues, -1, -2)), axis=(-1, -2))
    symmetric = asym <= tol * scale
    positive_diagonal = jnp.all(jnp.diagonal(residues, axis1=-2, axis2=-1) > 0, axis=-1)
    return PositiveRealness(symmetric, positive_diagonal, jnp.all(symmetric & positive_diagonal))


class PassivityIndex(NamedTuple):
    """lambda_min(G(jw) + G^T(-jw)) on a frequency grid (Definitions 1 and 2).

    per_mode: (F, m) for G_i(s) of eq. 20 (Definition 1).
    total: (F,) for the whole G(s) = s P(s) (Definition 2).
    """

    per_mode: jax.Array
    total: jax.Array


@jax.jit
def passivity_index(modes: Modes, frequencies: jax.Array) -> PassivityIndex:
    """Hermitian-part minimum eigenvalue of G(jw) at frequencies (F,) rad/s (non-zero).

    G(jw) + G^T(-jw) is the Hermitian part 2 He G(jw) since G has real coefficients; units
    m/(N s). A configuration is a RAC for mode i when ``per_mode[:, i]`` is 0 at every
    frequency. For a rank-one R_i = -c b^T and zeta_i > 0, ``per_mode[:, i] <= 0`` everywhere
    and its minimum over all frequencies is exactly ``w_i / (2 zeta_i omega_i)``, reached at
    w = omega_i: G_i(jw) = R_i / (2 zeta_i omega_i + j beta(w)) and the minimum eigenvalue is
    decreasing in Re of that factor (checked in tests/test_measure.py). The rigid term R_0 / s
    is skew-Hermitian on the imaginary axis and does not contribute to ``total``.
    """
    s = 1j * jnp.asarray(frequencies)[:, None]
    den = s**2 + 2.0 * modes.zeta * modes.omega * s + modes.omega**2  # (F, m)
    G_i = (s / den)[..., None, None] * modes.residues  # (F, m, 3, 3)
    herm = lambda G: G + jnp.conj(jnp.swapaxes(G, -1, -2))
    per_mode = jnp.linalg.eigvalsh(herm(G_i))[..., 0]
    G = jnp.sum(G_i, axis=1) + modes.rigid_residue / s[..., None]
    # one batched LAPACK call after the other (the jaxlib CPU deadlock of modal.run_after)
    total = jnp.linalg.eigvalsh(herm(run_after(G, per_mode)))[..., 0]
    return PassivityIndex(per_mode, total)
