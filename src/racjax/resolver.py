"""Arm-angle redundancy resolution (eq. 23): the arm angle psi that maximises the RAC measure.

For each desired tip r_d the self-motion set of a shoulder-elbow arm is the circle of arm angles
psi (../shared/reference-model.md). :func:`best_arm_angle` finds, per tip,

* the best arm angle (the global maximum of the objective), its measure and configuration;
* the second robustness peak (the other local maximum: the paper's "second best configuration"
  to fall back on under joint limits) and whether the two are equal within ``tie_tol``
  (``ambiguous``: then either is right);
* the worst arm angle (global minimum);
* with joint limits: whether the best is feasible and the best feasible configuration.

Method, batched over tips (every step is a fused structure-of-arrays computation):

1. Bracket: the objective on K equally spaced arm angles (``num_bracket``); the local maxima
   of that periodic sequence (the ``num_peaks`` highest) and its minimum are kept.
2. Refinement: safeguarded Newton iteration for dF/dpsi = 0 inside the bracket
   [psi_k - h, psi_k + h] around each, started at the vertex of the parabola through the three
   grid values. First and second derivatives come from forward-mode automatic differentiation
   (nested ``jax.jvp``; for a scalar angle the same numbers as ``jax.grad`` / ``jax.hessian``,
   tests check that). A Newton step is taken only where F'' < 0 (a maximum; > 0 for the
   worst) and it lands strictly inside the current bracket, which shrinks with the sign of F';
   otherwise the step is a bisection. Stop when the step is below ``xtol`` (rad).
3. Selection of best / second among the refined peaks by the :mod:`racjax.objectives` rule.
4. Limits (:mod:`racjax.limits`): a configuration is feasible when either joint branch lies
   in the box. The best feasible configuration is the best of: the refined peaks that are
   feasible, the boundaries of the feasible arcs found on the bracket (located by bisection on
   the limit margin), and the best feasible bracket point. Feasible arcs narrower than the
   bracket spacing can be missed.

The measure comes from the fused kernel of :mod:`racjax.fast_kernel` (``method="fast"``, the
default when it applies) or from :func:`racjax.arm_angle_ik` + :func:`racjax.modal_analysis`
(``"generic"``); ``q`` always from :func:`racjax.arm_angle_ik` (canonical branch).
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import fast_kernel as fk
from .arm_angle import arm_angle_ik, other_branch
from .grid import evaluate, resolve_method
from .limits import JointLimits, limit_margin, resolve_limits
from .model import Robot
from .objectives import Objective, as_objective, select, ties

TWO_PI = 2.0 * np.pi
#: batch size of the second pass for tips that need more than ``fast_iter`` refinement steps
REPAIR_BATCH = 256
#: bracket width (rad) at which a bisection-only refinement counts as converged
BRACKET_TOL = 1e-12


class ArmAngleResult(NamedTuple):
    """Per-tip result of :func:`best_arm_angle` (NumPy arrays; T tips, m modes, N joints).

    Angles in rad, wrapped to (-pi, pi]; measures in m/N; NaN where not valid.

    arm_angle, measure: (T,) best arm angle and its objective value (for m = 1 the RAC measure).
    mode_measure, natural_frequency: (T, m) per-mode measure and omega (rad/s) at the best.
    q: (T, N) best configuration, canonical branch, passive joints at equilibrium.
    valid: (T,) a valid (reachable, non-singular) arm angle exists.
    converged: (T,) the Newton refinement of the best met ``xtol``.
    iterations: (T,) refinement steps taken (the most over the refined peaks and the worst).
    second_arm_angle, second_measure, second_mode_measure: the other local maximum (T,), (T,),
        (T, m); NaN where the objective has a single peak.
    second_valid: (T,) a second peak exists.
    ambiguous: (T,) best and second are equal within ``tie_tol`` (either is right).
    worst_arm_angle, worst_measure: (T,) global minimum.
    best_within_limits: (T,) the best configuration is feasible (True without limits).
    best_feasible_arm_angle, best_feasible_measure: (T,) best feasible; equal to the best
        without limits; NaN where no feasible arm angle was found.
    best_feasible_q: (T, N) its configuration (on a joint branch inside the limits).
    best_feasible_valid: (T,) a feasible arm angle was found.
    """

    arm_angle: np.ndarray
    measure: np.ndarray
    mode_measure: np.ndarray
    natural_frequency: np.ndarray
    q: np.ndarray
    valid: np.ndarray
    converged: np.ndarray
    iterations: np.ndarray
    second_arm_angle: np.ndarray
    second_measure: np.ndarray
    second_mode_measure: np.ndarray
    second_valid: np.ndarray
    ambiguous: np.ndarray
    worst_arm_angle: np.ndarray
    worst_measure: np.ndarray
    best_within_limits: np.ndarray
    best_feasible_arm_angle: np.ndarray
    best_feasible_measure: np.ndarray
    best_feasible_q: np.ndarray
    best_feasible_valid: np.ndarray


def _wrap(x: jax.Array) -> jax.Array:
    """Angle to (-pi, pi]."""
    return jnp.pi - jnp.mod(jnp.pi - x, TWO_PI)


# ------------------------------------------------------------------------------------------
# measure at per-tip arm angles psi (B, Q)


def _fast_coefficients(robot: Robot, k: dict, t: dict) -> dict:
    """Per-tip coefficients of c_j, b_j and S in (1, cos psi, sin psi) (fast kernel stages).

    The per-(tip, psi) inputs of :func:`racjax.fast_kernel.fast_chunk` are trigonometric
    polynomials of psi with per-tip coefficients; computing these once per tip keeps the
    Newton iterations at a few dozen flops per step.
    """
    m = robot.num_passive
    Ht, At, r_u = t["H"], t["A"], t["r_u"]
    IminusH = [[(1.0 if i == j else 0.0) - Ht[i][j] for j in range(3)] for i in range(3)]
    cs, bs, Vs, AVs = [], [], [], []
    for j in range(m):
        Vy = fk._rotating(t, fk._const_vec(k["V"][j]))
        Oy = fk._rotating(t, fk._const_vec(k["Omega"][j]))
        cs.append([fk._lin(IminusH, y) for y in Vy])
        bs.append([fk._add(fk._cross(oy, r_u), fk._lin(Ht, vy)) for oy, vy in zip(Oy, Vy)])
        Vs.append(Vy)
        AVs.append([fk._lin(At, y) for y in Vy])
    S = {}
    for i in range(m):
        for j in range(i, m):
            e = [[fk._dot(Vs[i][p], AVs[j][q]) for q in range(3)] for p in range(3)]
            S[i, j] = (k["M_pp_base"][i, j] + e[0][0], e[0][1] + e[1][0], e[0][2] + e[2][0],
                       e[1][1], e[2][2], e[1][2] + e[2][1])
    return {"c": cs, "b": bs, "S": S, "ok": t["ok"], "stiffness": k["stiffness"]}


def _fast_psi_stage(m: int, coef: dict, cp: jax.Array, sp: jax.Array):
    """Fused kernel at per-tip angles: cp, sp (B, Q) -> (w (B, Q, m), omega, good (B, Q)).

    The per-(tip, psi) stage of :func:`racjax.fast_kernel.fast_chunk` with angles that differ
    per tip (there they are shared by all tips); ``coef`` from :func:`_fast_coefficients`.
    """
    cs, bs = coef["c"], coef["b"]

    def expand(coef):
        y0, y1, y2 = coef
        return tuple(y0[i][:, None] + cp * y1[i][:, None] + sp * y2[i][:, None]
                     for i in range(3))

    c2, s2, csp = cp * cp, sp * sp, cp * sp
    S = [[None] * m for _ in range(m)]
    for i in range(m):
        for j in range(i, m):
            e0, e1, e2, e11, e22, e12 = (x[:, None] for x in coef["S"][i, j])
            S[i][j] = S[j][i] = e0 + cp * e1 + sp * e2 + c2 * e11 + s2 * e22 + csp * e12
    c_vec = [expand(cs[j]) for j in range(m)]
    b_vec = [expand(bs[j]) for j in range(m)]
    okk = coef["ok"][:, None]
    nan = jnp.asarray(jnp.nan, cp.dtype)
    if m == 1:
        Sv = S[0][0]
        good = okk & (Sv > 0)
        Ssafe = jnp.where(good, Sv, 1.0)
        w = fk._rank_one(c_vec[0], b_vec[0]) / Ssafe
        om = jnp.sqrt(coef["stiffness"][0] / Ssafe)
        return (jnp.where(good, w, nan)[..., None], jnp.where(good, om, nan)[..., None], good)
    kis = 1.0 / jnp.sqrt(coef["stiffness"])
    Smat = jnp.stack([jnp.stack([S[i][j] for j in range(m)], -1) for i in range(m)], -2)
    Ssym = kis[:, None] * Smat * kis[None, :]
    good = okk & jnp.all(jnp.isfinite(Ssym), axis=(-1, -2))
    Ssym = jnp.where(good[..., None, None], Ssym, jnp.eye(m, dtype=cp.dtype))
    mu, U = jnp.linalg.eigh(Ssym)
    mu, U = mu[..., ::-1], U[..., ::-1]
    good = good & (mu[..., -1] > 0)
    mu = jnp.where(good[..., None], mu, 1.0)
    phi = kis[:, None] * U / jnp.sqrt(mu)[..., None, :]
    ws = []
    for mode in range(m):
        cm = tuple(sum(c_vec[j][i] * phi[..., j, mode] for j in range(m)) for i in range(3))
        bm = tuple(sum(b_vec[j][i] * phi[..., j, mode] for j in range(m)) for i in range(3))
        ws.append(fk._rank_one(cm, bm))
    w = jnp.where(good[..., None], jnp.stack(ws, -1), nan)
    om = jnp.where(good[..., None], 1.0 / jnp.sqrt(mu), nan)
    return w, om, good


def _measure_fn(robot: Robot, tips: jax.Array, route: str):
    """A function psi (B, Q) -> (w (B, Q, m), omega (B, Q, m), good (B, Q)) for these tips."""
    if route == "fast":
        k = fk._robot_constants(robot)
        coef = _fast_coefficients(robot, k, fk._per_tip(k, tips))
        m = robot.num_passive
        return lambda psi: _fast_psi_stage(m, coef, jnp.cos(psi), jnp.sin(psi))
    per = jax.vmap(jax.vmap(evaluate, in_axes=(None, None, 0)), in_axes=(None, 0, 0))
    return lambda psi: per(robot, tips, psi)


def _derivatives(F, x: jax.Array, order: int = 2) -> tuple:
    """F(x) and its first ``order`` derivatives for an elementwise F (each output depends on
    its own x only), by nested forward-mode ``jax.jvp``."""
    ones = jnp.ones_like(x)
    def differentiate(f):
        return lambda y: jax.jvp(f, (y,), (ones,))[1]

    out = [F(x)]
    fun = F
    for _ in range(order):
        fun = differentiate(fun)
        out.append(fun(x))
    return tuple(out)


def _newton(F, x0, lo, hi, active, xtol: float, num_iter: int, early_exit: bool = False):
    """Safeguarded Halley / Newton for max F on [lo, hi] (module docstring), arrays (B, Q).

    ``num_iter`` iterations: a fixed fori_loop (no per-iteration reduction over the batch) or,
    with ``early_exit``, a while_loop that stops once every entry has converged. Entries that
    are not ``active`` or have converged stay put. An entry has converged after a
    step shorter than ``xtol`` (with cubic convergence its error is then far below xtol).
    Returns (x, converged, iterations per entry).
    """

    def body(_, state):
        x, lo, hi, done, n = state
        _, g, h, t = _derivatives(F, x, 3)
        rise = g > 0
        lo = jnp.where(rise, x, lo)
        hi = jnp.where(rise, hi, x)
        concave = h < 0
        h_safe = jnp.where(concave, h, -1.0)
        newton = -g / h_safe
        # Halley: the Newton step corrected for the curvature of F' (cubic convergence).
        den = 1.0 + 0.5 * newton * t / h_safe
        step = jnp.where(den > 0.5, newton / jnp.where(den > 0.5, den, 1.0), newton)
        xn = x + step
        use_step = concave & (xn >= lo) & (xn <= hi)
        finished = (use_step & (jnp.abs(step) <= xtol)) | (hi - lo <= BRACKET_TOL)
        xn = jnp.where(use_step, xn, 0.5 * (lo + hi))
        return (jnp.where(done, x, xn), lo, hi, done | finished,
                n + (~done).astype(jnp.int32))

    init = (x0, lo, hi, ~active, jnp.zeros(x0.shape, jnp.int32))
    if early_exit:
        def cond(state):
            return (jnp.max(state[4]) < num_iter) & ~jnp.all(state[3])

        x, lo, hi, done, n = jax.lax.while_loop(cond, lambda st: body(0, st), init)
    else:
        x, lo, hi, done, n = jax.lax.fori_loop(0, num_iter, body, init)
    return x, done & active, n


def _parabola_vertex(fm, f0, fp, h):
    """Offset (within (-h, h)) of the vertex of the parabola through (-h, fm), (0, f0), (h, fp)."""
    den = fm - 2.0 * f0 + fp
    off = 0.5 * h * (fm - fp) / jnp.where(den < 0, den, -1.0)
    ok = (den < 0) & jnp.isfinite(off)
    return jnp.where(ok, jnp.clip(off, -0.9 * h, 0.9 * h), 0.0)


def _feasibility(robot: Robot, limits: JointLimits, tips: jax.Array, psi: jax.Array):
    """Limit margin (B, Q) (best of the two joint branches) and the feasible branch's q."""
    ik = jax.vmap(jax.vmap(lambda tip, p: arm_angle_ik(robot, tip, p)[0], in_axes=(None, 0)),
                  in_axes=(0, 0))
    q = ik(tips, psi)
    q_other = jax.vmap(jax.vmap(lambda x: other_branch(robot, x)))(q)
    m1, m2 = limit_margin(limits, q), limit_margin(limits, q_other)
    margin = jnp.maximum(m1, m2)
    q_feasible = jnp.where((m1 >= m2)[..., None], q, q_other)
    return jnp.where(jnp.isnan(margin), -jnp.inf, margin), q_feasible


def _take(x, idx):
    """x (B, Q, ...) at per-row index idx (B,) -> (B, ...)."""
    return jnp.take_along_axis(x, idx.reshape(idx.shape + (1,) * (x.ndim - 1)), axis=1)[:, 0]


@partial(jax.jit, static_argnames=("route", "num_bracket", "num_peaks", "objective", "xtol",
                                   "num_iter", "tie_tol", "num_boundaries",
                                   "early_exit", "num_troughs"))
def _resolve_chunk(robot: Robot, tips: jax.Array, lower, upper, *, route: str,
                   num_bracket: int, num_peaks: int, objective: Objective, xtol: float,
                   num_iter: int, tie_tol: float, num_boundaries: int,
                   early_exit: bool = False, num_troughs: int = 4):
    dtype = robot.dtype
    B, K, P = tips.shape[0], num_bracket, min(num_peaks, num_bracket)
    NW = min(num_troughs, num_bracket)
    measure = _measure_fn(robot, tips, route)
    h = TWO_PI / K
    grid = jnp.broadcast_to(-jnp.pi + h * jnp.arange(K, dtype=dtype), (B, K))
    w_grid, om_grid, good_grid = measure(grid)
    f_grid = objective.primary(w_grid)
    f_grid = jnp.where(jnp.isnan(f_grid), -jnp.inf, f_grid)
    f_prev, f_next = jnp.roll(f_grid, 1, axis=1), jnp.roll(f_grid, -1, axis=1)
    is_peak = (f_grid >= f_prev) & (f_grid > f_next) & (f_grid > -jnp.inf)
    peak_val, peak_idx = jax.lax.top_k(jnp.where(is_peak, f_grid, -jnp.inf), P)
    peak_ok = peak_val > -jnp.inf
    is_trough = (f_grid <= f_prev) & (f_grid < f_next) & (f_grid > -jnp.inf)
    trough_val, trough_idx = jax.lax.top_k(jnp.where(is_trough, -f_grid, -jnp.inf), NW)
    trough_ok = trough_val > -jnp.inf
    idx = jnp.concatenate([peak_idx, trough_idx], axis=1)  # (B, P + NW)
    sign = jnp.concatenate([jnp.ones(P, dtype), -jnp.ones(NW, dtype)])
    fm = sign * _take_rows(f_grid, (idx - 1) % K)
    f0 = sign * _take_rows(f_grid, idx)
    fp = sign * _take_rows(f_grid, (idx + 1) % K)
    centre = _take_rows(grid, idx)
    x0 = centre + _parabola_vertex(fm, f0, fp, h)

    def F(psi):
        return sign * objective.primary(measure(psi)[0])

    active = jnp.concatenate([peak_ok, trough_ok], axis=1)
    x, conv, iters = _newton(F, x0, centre - h, centre + h, active, xtol, num_iter, early_exit)
    w_ref, om_ref, good_ref = measure(x)
    f_ref = sign * objective.primary(w_ref)
    # Keep the bracket point if the refinement did not improve on it (never worse than the grid).
    better = jnp.isfinite(f_ref) & (f_ref >= f0)
    x = jnp.where(better, x, centre)
    f_ref = jnp.where(better, f_ref, f0)
    w_c = jnp.take_along_axis(w_grid, idx[..., None], axis=1)
    om_c = jnp.take_along_axis(om_grid, idx[..., None], axis=1)
    good_c = _take_rows(good_grid, idx)
    w_ref = jnp.where(better[..., None], w_ref, w_c)
    om_ref = jnp.where(better[..., None], om_ref, om_c)
    good_ref = jnp.where(better, good_ref, good_c)
    psi = _wrap(x)
    # Peaks: drop refined duplicates (two bracket maxima that converged to the same point).
    pk_psi, pk_w, pk_ok = psi[:, :P], w_ref[:, :P], peak_ok & good_ref[:, :P]
    for a in range(1, P):
        for b in range(a):
            same = jnp.abs(_wrap(pk_psi[:, a] - pk_psi[:, b])) < 1e-6
            pk_ok = pk_ok.at[:, a].set(pk_ok[:, a] & ~(same & pk_ok[:, b]))
    i_best = select(objective, pk_w, pk_ok)
    tr_ok = trough_ok & good_ref[:, P:]
    i_worst = jnp.argmax(jnp.where(tr_ok, f_ref[:, P:], -jnp.inf), axis=1)
    worst_ok = _take(tr_ok, i_worst)
    best_ok = _take(pk_ok, i_best)
    rest_ok = pk_ok & (jnp.arange(P)[None, :] != i_best[:, None])
    i_second = select(objective, pk_w, rest_ok)
    second_ok = _take(rest_ok, i_second)
    nan = jnp.asarray(jnp.nan, dtype)
    w_best, w_second = _take(pk_w, i_best), _take(pk_w, i_second)
    out = {
        "arm_angle": jnp.where(best_ok, _take(pk_psi, i_best), nan),
        "mode_measure": jnp.where(best_ok[:, None], w_best, nan),
        "natural_frequency": jnp.where(best_ok[:, None], _take(om_ref[:, :P], i_best), nan),
        "valid": best_ok,
        "iterations": jnp.max(iters, axis=1),
        "unconverged": jnp.any(active & ~conv, axis=1),
        "converged": best_ok & _take(conv[:, :P] & better[:, :P], i_best),
        "second_arm_angle": jnp.where(second_ok, _take(pk_psi, i_second), nan),
        "second_mode_measure": jnp.where(second_ok[:, None], w_second, nan),
        "second_valid": second_ok,
        "ambiguous": second_ok & ties(objective, w_best, w_second, tie_tol),
        "worst_arm_angle": jnp.where(worst_ok, _take(psi[:, P:], i_worst), nan),
        "worst_measure": jnp.where(worst_ok, -_take(f_ref[:, P:], i_worst), nan),
    }
    out["measure"] = objective.primary(out["mode_measure"])
    out["second_measure"] = objective.primary(out["second_mode_measure"])
    ik = jax.vmap(lambda tip, p: arm_angle_ik(robot, tip, p)[0])
    out["q"] = jnp.where(best_ok[:, None], ik(tips, jnp.where(best_ok, out["arm_angle"], 0.0)),
                         nan)
    if lower is None:
        out["best_within_limits"] = jnp.ones(B, bool)
        for name in ("arm_angle", "measure", "q", "valid"):
            out["best_feasible_" + name] = out[name]
        return out
    limits = JointLimits(lower, upper)
    # Candidates: refined peaks, arc boundaries, the best feasible bracket point.
    marg_pk, q_pk = _feasibility(robot, limits, tips, pk_psi)
    marg_grid, _ = _feasibility(robot, limits, tips, grid)
    feas_grid = marg_grid >= 0
    change = feas_grid != jnp.roll(feas_grid, -1, axis=1)  # between k and k + 1
    score = jnp.maximum(f_grid, jnp.roll(f_grid, -1, axis=1))
    nb = min(num_boundaries, K)
    _, bidx = jax.lax.top_k(jnp.where(change, score, -jnp.inf), nb)
    b_ok = _take_rows(change, bidx)
    a_lo = _take_rows(grid, bidx)
    inside_lo = _take_rows(feas_grid, bidx)  # the feasible end is lo (else hi = lo + h)

    def bisect(_, ab):
        a, b = ab
        mid = 0.5 * (a + b)
        mf = _feasibility(robot, limits, tips, mid)[0] >= 0
        keep_a = mf == inside_lo  # mid on the same side as lo: move lo
        return jnp.where(keep_a, mid, a), jnp.where(keep_a, b, mid)

    lo_b, hi_b = jax.lax.fori_loop(0, 40, bisect, (a_lo, a_lo + h))
    b_psi = _wrap(jnp.where(inside_lo, lo_b, hi_b))  # the feasible end
    marg_b, q_b = _feasibility(robot, limits, tips, b_psi)
    w_b, _, good_b = measure(b_psi)
    g_idx = jnp.argmax(jnp.where(feas_grid, f_grid, -jnp.inf), axis=1)[:, None]
    g_psi = _take_rows(grid, g_idx)
    marg_g, q_g = _feasibility(robot, limits, tips, g_psi)
    w_g, _, good_g = measure(g_psi)
    cand_psi = jnp.concatenate([pk_psi, b_psi, _wrap(g_psi)], axis=1)
    cand_w = jnp.concatenate([pk_w, w_b, w_g], axis=1)
    cand_q = jnp.concatenate([q_pk, q_b, q_g], axis=1)
    cand_ok = jnp.concatenate([pk_ok & (marg_pk >= 0), b_ok & good_b & (marg_b >= 0),
                               good_g & (marg_g >= 0)], axis=1)
    i_f = select(objective, cand_w, cand_ok)
    f_ok = _take(cand_ok, i_f)
    out["best_within_limits"] = best_ok & _take(marg_pk >= 0, i_best)
    out["best_feasible_arm_angle"] = jnp.where(f_ok, _take(cand_psi, i_f), nan)
    out["best_feasible_measure"] = jnp.where(f_ok, objective.primary(_take(cand_w, i_f)), nan)
    out["best_feasible_q"] = jnp.where(f_ok[:, None], _take(cand_q, i_f), nan)
    out["best_feasible_valid"] = f_ok
    return out


def _take_rows(x, idx):
    """x (B, K) at indices idx (B, Q) -> (B, Q)."""
    return jnp.take_along_axis(x, idx, axis=1)


def best_arm_angle(robot: Robot, tips, *, num_bracket: int = 24, num_peaks: int = 4,
                   num_troughs: int = 4,
                   objective: Objective | str | None = None, limits=None,
                   tie_tol: float = 1e-12, xtol: float = 1e-7, fast_iter: int = 4,
                   max_iter: int = 60,
                   num_boundaries: int = 4, chunk: int = 8192,
                   method: str = "auto") -> ArmAngleResult:
    """Best, second-best and worst arm angle per tip, refined by Newton steps (eq. 23).

    Args:
        robot: a model with an arm-angle IK (``robot.arm_joints``).
        tips: (T, 3) desired tip positions, world frame, m.
        num_bracket: K, arm angles of the coarse bracket (peaks closer than ~2 pi / K may
            merge).
        num_peaks: local maxima of the bracket that are refined (>= 2 for a second peak; the
            measure has up to four peaks for tips above the shoulder).
        num_troughs: local minima of the bracket refined for the worst arm angle.
        objective: mode priority for m > 1 (:mod:`racjax.objectives`; default lexicographic,
            lowest frequency first).
        limits: None, ``"urdf"``, ``"human"`` or (lower, upper) (N,) rad
            (:func:`racjax.limits.resolve_limits`).
        tie_tol: best and second peak within this (m/N) are flagged ``ambiguous``.
        xtol: a refinement step shorter than this (rad) ends the iteration (the error after
            it is far smaller: Halley steps converge cubically).
        fast_iter: refinement iterations of the main pass (fixed loop).
        max_iter: iterations for the tips that did not converge in ``fast_iter``.
        num_boundaries: feasible-arc boundaries refined per tip (with limits).
        chunk: tips per jitted call (the last chunk is padded).
        method: ``"auto"``, ``"fast"`` or ``"generic"`` measure route (:mod:`racjax.grid`).

    Returns:
        :class:`ArmAngleResult` of NumPy arrays.
    """
    if len(robot.arm_joints) != 4:
        arm_angle_ik(robot, jnp.zeros(3), 0.0)  # raises the ValueError that says why
    if num_bracket < 3:
        raise ValueError(f"num_bracket must be >= 3, got {num_bracket}")
    if num_peaks < 1:
        raise ValueError(f"num_peaks must be >= 1, got {num_peaks}")
    objective = as_objective(objective)
    lim = resolve_limits(robot, limits)
    route = resolve_method(robot, method)
    tips = np.asarray(tips, dtype=robot.dtype)
    if tips.ndim != 2 or tips.shape[-1] != 3:
        raise ValueError(f"tips must have shape (T, 3), got {tips.shape}")
    T = tips.shape[0]
    chunk = max(1, min(chunk, 1 << max(0, (T - 1).bit_length())))
    lower = None if lim is None else lim.lower
    upper = None if lim is None else lim.upper
    kw = {"route": route, "num_bracket": int(num_bracket), "num_peaks": int(num_peaks),
          "num_troughs": max(1, int(num_troughs)), "objective": objective,
          "xtol": float(xtol), "tie_tol": float(tie_tol),
          "num_boundaries": int(num_boundaries)}

    def run(block: np.ndarray, size: int, num_iter: int, early_exit: bool = False) -> dict:
        n = block.shape[0]
        if n < size:
            block = np.concatenate([block, np.repeat(block[-1:], size - n, 0)])
        out = _resolve_chunk(robot, jnp.asarray(block), lower, upper, num_iter=num_iter,
                             early_exit=early_exit, **kw)
        return {k: np.array(v[:n]) for k, v in out.items()}

    parts = []
    for start in range(0, T, chunk):
        parts.append(run(tips[start:start + chunk], chunk, min(fast_iter, max_iter)))
    if not parts:
        parts.append(run(np.zeros((1, 3), robot.dtype), 1, 0))
        parts = [{k: v[:0] for k, v in parts[0].items()}]
    fields = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    # The few tips whose refinement needs more than ``fast_iter`` steps (bisection fallbacks)
    # are redone with ``max_iter`` (early exit) in batches, so that the main pass runs a short
    # fixed loop.
    rows = np.flatnonzero(fields["unconverged"])
    if rows.size and max_iter > fast_iter:
        size = min(chunk, REPAIR_BATCH)
        for r0 in range(0, rows.size, size):
            sub = rows[r0:r0 + size]
            redo = run(tips[sub], size, max_iter, early_exit=True)
            for k, values in fields.items():
                values[sub] = redo[k]
    return ArmAngleResult(**{name: fields[name] for name in ArmAngleResult._fields})


# ------------------------------------------------------------------------------------------
# racjax map --refine: post-processing of a map chunk (racjax.mapping's ``summarise`` hook)

#: extra (x, y, z) variables a refined map holds: name -> (units, long_name)
REFINED_VARIABLES = {
    "second_arm_angle": ("rad", "arm angle of the second robustness peak (refined)"),
    "second_measure": ("m/N", "objective at the second robustness peak (refined)"),
    "ambiguous": ("1", "1 where best and second peak are equal within the tie tolerance"),
}
#: extra variables of a refined map with joint limits
FEASIBLE_VARIABLES = {
    "best_within_limits": ("1", "1 where the best configuration is inside the joint limits"),
    "best_feasible_arm_angle": ("rad", "arm angle of the best configuration inside the limits"),
    "best_feasible_measure": ("m/N", "objective of the best configuration inside the limits"),
}


class RefinedSummary(NamedTuple):
    """The mapper's per-tip fields (racjax.mapping.ChunkSummary) refined by best_arm_angle,
    plus the second peak (and the best feasible configuration with limits, in ``extra``)."""

    best_arm_angle: np.ndarray
    best_measure: np.ndarray
    worst_arm_angle: np.ndarray
    worst_measure: np.ndarray
    best_joint_angles: np.ndarray
    best_natural_frequency: np.ndarray
    reachable: np.ndarray
    second_arm_angle: np.ndarray
    second_measure: np.ndarray
    ambiguous: np.ndarray


def refine_description(robot: Robot, limits=None) -> dict:
    """JSON-able identity of a --refine job (part of the map's job fingerprint)."""
    lim = resolve_limits(robot, limits)
    return {"resolver": "arm-angle", "objective": "lexicographic",
            "limits": None if lim is None else [
                [v if np.isfinite(v) else None for v in np.asarray(b).tolist()]
                for b in (lim.lower, lim.upper)]}


def refined_variable_names(limits_given: bool) -> dict:
    """{name: (units, long_name)} of the datasets a refined map adds."""
    return {**REFINED_VARIABLES, **(FEASIBLE_VARIABLES if limits_given else {})}


def make_refine_summary(limits=None):
    """A ``summarise(robot, tips, arm_angles, result)`` for racjax.mapping: best and worst from
    :func:`best_arm_angle` (refined; arm angles reported in the map's [0, 2 pi) convention),
    the second peak, and with ``limits`` the best feasible configuration."""

    def summarise(robot: Robot, tips, arm_angles, result):
        res = best_arm_angle(robot, np.asarray(tips), limits=limits)
        to_map = lambda a: np.mod(a, TWO_PI)  # NaN stays NaN
        ok = res.valid
        fields = {
            "best_arm_angle": to_map(res.arm_angle), "best_measure": res.measure,
            "worst_arm_angle": to_map(res.worst_arm_angle), "worst_measure": res.worst_measure,
            "best_joint_angles": res.q, "best_natural_frequency": res.natural_frequency,
            "reachable": ok.astype(np.uint8),
            "second_arm_angle": to_map(res.second_arm_angle),
            "second_measure": res.second_measure,
            "ambiguous": res.ambiguous.astype(res.measure.dtype),
        }
        if limits is not None:
            extra = {
                "best_within_limits": np.where(ok, res.best_within_limits, np.nan),
                "best_feasible_arm_angle": to_map(res.best_feasible_arm_angle),
                "best_feasible_measure": res.best_feasible_measure,
            }
            names = tuple(fields) + tuple(extra)
            return NamedTuple("RefinedFeasibleSummary",
                              [(n, np.ndarray) for n in names])(**fields, **extra)
        return RefinedSummary(**fields)

    return summarise
