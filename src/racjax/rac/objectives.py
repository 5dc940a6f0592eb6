"""Mode priority for m > 1 vibration modes: how the per-mode RAC measures w (m,) are ranked.

Section IV of the paper: when not every mode can be made robust, "the priority of modes with
lower natural frequencies should be set higher". Modes are always ordered by natural frequency,
ascending (:func:`racjax.modal_analysis`), so ``w[..., 0]`` is the lowest-frequency mode.

Three objectives (``Objective(kind=...)``):

``"lexicographic"`` (default, lowest frequency first, tolerance ``tol`` in m/N)
    Candidates are compared on w_1 (lowest frequency); candidates whose w_1 lie within ``tol``
    of the best w_1 survive and are compared on w_2, and so on; among the final survivors the
    highest w_1 wins. Continuous optimisers (Newton on the arm angle, projected gradient) ascend
    the *primary* scalar w_1; the lower-priority modes decide between the local optima they
    find (bracket peaks, multiple starts). For m = 1 this is plain maximisation of w.
``"weighted"``
    The scalar ``sum_i weights_i w_i`` (weights default to all ones; give e.g. (1, 0.1) to
    favour the lowest mode). Ascended and compared as a scalar.
``"min"``
    The scalar ``min_i w_i`` (the least robust mode). Ascended and compared as a scalar; it is
    non-smooth where two modes cross, so the resolvers' safeguarded steps matter there.

NaN measures (unreachable or singular configurations) rank below every finite value.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, TypeAlias

import jax
import jax.numpy as jnp

#: the names of the three objectives (module docstring)
ObjectiveKind: TypeAlias = Literal["lexicographic", "weighted", "min"]
KINDS: tuple[ObjectiveKind, ...] = ("lexicographic", "weighted", "min")

#: default tolerance of the lexicographic comparison and of ties, m/N
DEFAULT_TOL = 1e-9


@dataclass(frozen=True)
class Objective:
    """A mode-priority rule (module docstring). Hashable: usable as a static jit argument.

    Attributes:
        kind: "lexicographic" (default), "weighted" or "min".
        weights: per-mode weights of "weighted" (length m), None for all ones.
        tol: lexicographic tolerance, m/N (two measures within ``tol`` count as equal).
    """

    kind: str = "lexicographic"
    weights: tuple[float, ...] | None = None
    tol: float = DEFAULT_TOL

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"objective kind must be one of {KINDS}, got {self.kind!r}")
        if not self.tol >= 0:
            raise ValueError(f"objective tol must be >= 0, got {self.tol!r}")
        if self.weights is not None:
            object.__setattr__(self, "weights", tuple(float(x) for x in self.weights))

    def bounded_by_zero(self) -> bool:
        """True when :meth:`primary` is <= 0 for every measure (each w_i <= 0), so that 0 (all
        the modes it weighs at their RAC) is its global maximum: lexicographic, minimum, and
        weighted with weights >= 0."""
        if self.kind == "weighted" and self.weights is not None:
            return all(x >= 0 for x in self.weights)
        return True

    def primary(self, w: jax.Array) -> jax.Array:
        """The scalar that continuous optimisers ascend: w (..., m) -> (...)."""
        w = jnp.asarray(w)
        if self.kind == "lexicographic":
            return w[..., 0]
        if self.kind == "weighted":
            m = w.shape[-1]
            weights = (
                jnp.ones(m, w.dtype) if self.weights is None else jnp.asarray(self.weights, w.dtype)
            )
            if weights.shape != (m,):
                raise ValueError(
                    f"objective weights must have length m = {m}, got shape {weights.shape}"
                )
            return w @ weights
        return jnp.min(w, axis=-1)


def as_objective(objective: Objective | str | None) -> Objective:
    """An :class:`Objective` from None (the default), a kind name (:data:`ObjectiveKind`; any
    other string is a ValueError) or an Objective."""
    if objective is None:
        return Objective()
    if isinstance(objective, Objective):
        return objective
    if isinstance(objective, str):
        return Objective(kind=objective)
    raise ValueError(f"objective must be an Objective, one of {KINDS} or None, got {objective!r}")


def _finite_or_neg_inf(x: jax.Array) -> jax.Array:
    return jnp.where(jnp.isnan(x), -jnp.inf, x)


def select(objective: Objective, w: jax.Array, valid: jax.Array | None = None) -> jax.Array:
    """Index of the best of P candidates under ``objective``.

    Args:
        objective: the ranking rule.
        w: (..., P, m) per-mode measures of the candidates, m/N.
        valid: (..., P) bool, candidates allowed to win (default: finite ones).

    Returns:
        (...,) int index into P (0 when no candidate is valid; check ``valid`` yourself).
    """
    w = jnp.asarray(w)
    ok = ~jnp.any(jnp.isnan(w), axis=-1)
    if valid is not None:
        ok = ok & valid
    primary = jnp.where(ok, _finite_or_neg_inf(objective.primary(w)), -jnp.inf)
    if objective.kind != "lexicographic":
        return jnp.argmax(primary, axis=-1)
    alive = ok
    for i in range(w.shape[-1]):
        wi = jnp.where(alive, w[..., i], -jnp.inf)
        top = jnp.max(wi, axis=-1, keepdims=True)
        alive = alive & (wi >= top - objective.tol)
    return jnp.argmax(jnp.where(alive, primary, -jnp.inf), axis=-1)


def ties(objective: Objective, a: jax.Array, b: jax.Array, tol: float | None = None) -> jax.Array:
    """True where candidates a, b (..., m) are equal under ``objective`` within ``tol``.

    Lexicographic: every mode within tol; weighted / min: the scalars within tol. ``tol``
    defaults to ``objective.tol``. NaN never ties.
    """
    tol = objective.tol if tol is None else tol
    if objective.kind == "lexicographic":
        return jnp.all(jnp.abs(jnp.asarray(a) - jnp.asarray(b)) <= tol, axis=-1)
    return jnp.abs(objective.primary(a) - objective.primary(b)) <= tol
