"""Batched projected ascent on the self-motion set: every (tip, start) of a call in one program.

The engine behind :func:`racjax.resolve_redundancy` (``step="newton"``, the default, or
``step="gradient"``). It solves the problem of :mod:`racjax.redundancy.projected` (maximise the
objective f(q) over {q : r(q) = r_d} inside box limits, active joints only) for K = T x S
(tip, start) problems with a fixed number L of *lanes* inside one ``jax.lax.while_loop``:

* every lane holds one problem; one loop iteration evaluates each lane's trial point once (f,
  the modes, grad f and, for Newton, the Hessian), accepts or rejects it, proposes the next
  trial and returns it onto the tip; a lane whose problem is finished writes its result and
  loads the next unsolved problem (a work queue). So a problem that needs 100 iterations
  delays no other: the loop runs about sum(iterations) / L + max(iterations) times, not
  max(iterations) times over all K problems;
* the shapes are fixed by (T, S, L) alone: one compilation per job shape (the map pads its
  tiles to one T), kept by JAX's persistent compilation cache.

One trial per iteration, with a trust radius instead of an inner line search (under ``vmap`` an
inner loop would run as long as the slowest lane's):

1. At the current point x (on the tip): g = grad f, J the tip Jacobian of the active joints; a
   joint at a bound that g pushes outward is fixed (active set, re-projected twice) and
   d = P g the projected gradient, P the orthogonal projector onto the null space of the free
   joints' Jacobian; |d| is the stationarity measure (converged: |d| <= gtol).
2. Newton (``step="newton"``): H = Hess f - sum_k lambda_k Hess r_k, the Hessian of the
   Lagrangian with the tip multipliers lambda = (J_f J_f^T)^-1 J_f g (the curvature of f along
   the self-motion set), reduced to the null space, A = P (-H) P; with its eigenpairs
   (mu_i, v_i) the step is p = sum_i v_i (v_i . d) / max(mu_i, |d| / (1 rad)): Newton where
   f is concave along the set, a gradient step of length <= 1 rad along directions of
   non-negative curvature (so p is an ascent direction, g . p > 0), and a Levenberg-Marquardt
   regularisation |d| that keeps the steps bounded at degenerate maxima (arm7: the optimal
   set has dimension 2 inside the 4-D self-motion set) while they become pure Newton steps
   near convergence. Gradient (``step="gradient"``): p = alpha d with the Barzilai-Borwein
   alpha of the previous step (s.s / s.y, s the last step, y the change of -d).
3. p is scaled to the trust radius (|p| <= delta), clipped to the box and returned onto the
   tip by ``return_iters`` Gauss-Newton steps (dq = J_f^+ (r_d - r(q))). The next iteration
   accepts the trial when its tip residual is <= ``residual_tol`` and it passes the Armijo
   test f(trial) >= f(x) + c g . p with f(trial) > f(x); then delta grows (up to
   :data:`MAX_RADIUS`), else delta is halved. ``max_backtracks`` consecutive rejections, or
   ``max_iter`` trials, end a problem (unconverged unless |d| <= gtol).
4. A problem whose objective reaches 0 to ``RAC_RTOL`` of its start's |f| is converged
   at once: every w_i <= 0, so that is the global maximum (the RAC). It is often a kink of
   w (a residue factor vanishes, w ~ -|c|) where |d| stays ~1e-2 and no ``gtol`` is met;
   on arm7 about 7 % of random starts end there. Without this test they ran ~130
   iterations each, until their trust radius collapsed, and were reported unconverged.

Every accepted step increases f, so each result is no worse than its start (returned onto
the tip first by ``START_RETURN_ITERS`` Gauss-Newton steps).
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp

from ..model.robot import Robot
from ..rac.measure import rac_measure
from ..rac.objectives import Objective, select
from ..rbd.kinematics import tip_jacobian, tip_position

#: first and largest trust radius, rad (2-norm of the step in the active joints)
FIRST_RADIUS = 0.5
MAX_RADIUS = 1.0
#: a start whose tip error after its return exceeds this (m) is given up at once (out of reach)
GIVE_UP_RESIDUAL = 1e-3
#: an objective within this fraction of its start's |f| of 0 has reached the RAC, its global
#: maximum (:meth:`_Kernel.at_upper_bound`): the problem is converged
RAC_RTOL = 1e-12
#: default number of lanes (problems in flight); fewer when a call has fewer problems
DEFAULT_LANES = 64


def _inv3(A: jax.Array) -> jax.Array:
    """Inverse of a 3 x 3 matrix by its adjugate (elementwise: no LAPACK call in the lanes)."""
    a, b, c = A[0, 0], A[0, 1], A[0, 2]
    d, e, f = A[1, 0], A[1, 1], A[1, 2]
    g, h, i = A[2, 0], A[2, 1], A[2, 2]
    adj = jnp.stack(
        [
            jnp.stack([e * i - f * h, c * h - b * i, b * f - c * e]),
            jnp.stack([f * g - d * i, a * i - c * g, c * d - a * f]),
            jnp.stack([d * h - e * g, b * g - a * h, a * e - b * d]),
        ]
    )
    det = a * adj[0, 0] + b * adj[1, 0] + c * adj[2, 0]
    return adj / det


def _pinv(J: jax.Array, free: jax.Array) -> jax.Array:
    """J_f^+ (n, 3) for the free columns of J (3, n) (fixed columns zeroed), damped 1e-14."""
    Jf = J * free[None, :]
    return Jf.T @ _inv3(Jf @ Jf.T + 1e-14 * jnp.eye(3, dtype=J.dtype))


class _Point(NamedTuple):
    """What a lane knows about an evaluated point (n active joints, m modes)."""

    x: jax.Array  # (n,) active joint angles, rad
    f: jax.Array  # () objective (-inf where NaN)
    w: jax.Array  # (m,) per-mode measure
    g: jax.Array  # (n,) grad f (zeros where not finite)
    d: jax.Array  # (n,) projected gradient
    free: jax.Array  # (n,) bool, joints not held at a bound
    V: jax.Array  # (n, n) eigenvectors of the reduced Hessian (Newton; else identity)
    mu: jax.Array  # (n,) its eigenvalues of -H (Newton; else zeros)
    res: jax.Array  # () tip error |r(x) - r_d|, m


class _Kernel:
    """The per-lane functions of one (robot, objective, limits, step) problem family."""

    def __init__(self, robot: Robot, objective: Objective, lower, upper, newton: bool):
        self.robot, self.objective, self.newton = robot, objective, newton
        self.a_idx = jnp.asarray(robot.active_index)
        self.q_rest = robot.rest_configuration()
        self.lo, self.hi = lower[self.a_idx], upper[self.a_idx]

    def full(self, x):
        return self.q_rest.at[self.a_idx].set(x)

    def at_upper_bound(self, f, f0):
        """(L,) True where the objective f has reached its global maximum 0 (the RAC) to
        :data:`RAC_RTOL` of the start's |f0|: every w_i <= 0, so 0 is the largest value of the
        lexicographic and minimum objectives and of a weighted one with weights >= 0 (never
        for other weights). The RAC is often a kink of w (a residue factor vanishes, w ~ -|c|),
        where the projected gradient stays finite and no ``gtol`` is met."""
        if not self.objective.bounded_by_zero():
            return jnp.zeros(f.shape, bool)
        return f >= -RAC_RTOL * jnp.abs(f0)

    def primary(self, x):
        w = rac_measure(self.robot, self.full(x))
        return self.objective.primary(w), w

    def jac(self, x):
        return tip_jacobian(self.robot, self.full(x))[:, self.a_idx]

    def tip(self, x):
        return tip_position(self.robot, self.full(x))

    def gn_return(self, x, tip, free, iters):
        """``iters`` Gauss-Newton steps onto r(x) = tip, steps capped at 0.5 rad, clipped."""

        def step(_, y):
            dq = _pinv(self.jac(y), free) @ (tip - self.tip(y))
            dq = dq * jnp.minimum(1.0, 0.5 / jnp.maximum(jnp.linalg.norm(dq), 1e-300))
            return jnp.clip(y + dq, self.lo, self.hi)

        return jax.lax.fori_loop(0, iters, step, x)

    def evaluate(self, x, tip) -> _Point:
        """f, modes, gradient, active set, projected gradient (and Newton's eigenpairs) at x."""
        n = x.shape[0]
        if self.newton:
            grad = jax.grad(self.primary, has_aux=True)
            g, hvp, w = jax.linearize(grad, x, has_aux=True)
        else:
            g, w = jax.grad(self.primary, has_aux=True)(x)
        fx = self.objective.primary(w)
        f = jnp.where(jnp.isnan(fx), -jnp.inf, fx)
        g = jnp.where(jnp.isfinite(g), g, 0.0)
        J = self.jac(x)
        at_lo, at_hi = x <= self.lo, x >= self.hi
        free = jnp.ones(n, bool)
        for _ in range(3):  # active set: fix joints at a bound that d pushes outward
            Jp = _pinv(J, free)
            d = (g - Jp @ (J @ (g * free))) * free
            free = free & ~((at_lo & (d < 0)) | (at_hi & (d > 0)))
        Jp = _pinv(J, free)
        d = (g - Jp @ (J @ (g * free))) * free
        res = jnp.linalg.norm(tip - self.tip(x))
        if not self.newton:
            return _Point(x, f, w, g, d, free, jnp.eye(n, dtype=x.dtype), jnp.zeros_like(x), res)
        eye = jnp.eye(n, dtype=x.dtype)
        Ff = free.astype(x.dtype)
        P = Ff[:, None] * (eye - Jp @ (J * Ff[None, :])) * Ff[None, :]
        P = 0.5 * (P + P.T)
        lam = Jp.T @ g  # tip multipliers (3,)
        H_f = jax.vmap(hvp)(eye)  # (n, n) Hessian of f (rows: H e_i)
        H_r = jax.hessian(lambda y: lam @ self.tip(y))(x)
        A = P @ (H_r - H_f) @ P
        A = 0.5 * (A + A.T)
        # the complement of the null space gets a large eigenvalue: no step along it
        big = 1.0 + jnp.sum(jnp.abs(A))
        A = jnp.where(jnp.isfinite(A), A, 0.0) + big * (eye - P)
        mu, V = jnp.linalg.eigh(A)
        return _Point(x, f, w, g, d, free, V, mu, res)

    def propose(self, pt: _Point, alpha):
        """Unscaled step from ``pt``: Newton (module docstring, 2.) or alpha * d."""
        if not self.newton:
            return alpha * pt.d
        floor = jnp.maximum(jnp.linalg.norm(pt.d), 1e-300)
        coef = (pt.V.T @ pt.d) / jnp.maximum(pt.mu, floor)
        return (pt.V @ coef) * pt.free


class LaneResult(NamedTuple):
    """Per-problem results (K problems, n active joints, m modes)."""

    x: jax.Array  # (K, n)
    f: jax.Array  # (K,)
    w: jax.Array  # (K, m)
    converged: jax.Array  # (K,) bool
    iterations: jax.Array  # (K,) int
    residual: jax.Array  # (K,)
    projected_gradient: jax.Array  # (K,)
    start_f: jax.Array  # (K,)


def _select_tree(mask, a, b):
    return jax.tree_util.tree_map(
        lambda u, v: jnp.where(mask.reshape(mask.shape + (1,) * (u.ndim - mask.ndim)), u, v), a, b
    )


def solve_problems(
    kern: _Kernel,
    tips: jax.Array,
    x0: jax.Array,
    *,
    lanes: int,
    gtol: jax.Array,
    residual_tol: jax.Array,
    armijo: jax.Array,
    max_iter: int,
    return_iters: int,
    max_backtracks: int,
    start_return_iters: int,
) -> LaneResult:
    """Solve K problems (tips (K, 3) m, starts x0 (K, n) rad, already clipped) in ``lanes``
    lanes (traceable; call inside jit)."""
    K, n = x0.shape
    L = min(lanes, K)
    dtype = x0.dtype
    all_free = jnp.ones(n, bool)
    starts = jax.vmap(lambda x, t: kern.gn_return(x, t, all_free, start_return_iters))(x0, tips)
    m = kern.robot.num_passive

    def empty(shape, value, dt=dtype):
        return jnp.full(shape, value, dt)

    out = LaneResult(
        empty((K, n), jnp.nan),
        empty((K,), -jnp.inf),
        empty((K, m), jnp.nan),
        empty((K,), False, bool),
        empty((K,), 0, jnp.int32),
        empty((K,), jnp.nan),
        empty((K,), jnp.nan),
        empty((K,), -jnp.inf),
    )
    evaluate = jax.vmap(kern.evaluate)
    propose = jax.vmap(kern.propose)
    idx0 = jnp.arange(L, dtype=jnp.int32)
    # placeholder of the right shapes: the first iteration accepts the starts unconditionally
    shapes = jax.eval_shape(evaluate, starts[:L], tips[:L])
    pt0 = jax.tree_util.tree_map(lambda a: jnp.zeros(a.shape, a.dtype), shapes)
    lane = {
        "idx": idx0,  # problem of each lane (-1: none left)
        "pt": pt0,  # the current (accepted) point
        "trial": starts[:L],  # the point evaluated next
        "fresh": jnp.ones(L, bool),  # trial is a start: accepted unconditionally
        "p": jnp.zeros((L, n), dtype),  # the step that led to trial
        "radius": jnp.full(L, FIRST_RADIUS, dtype),
        "alpha": jnp.ones(L, dtype),  # gradient steps: Barzilai-Borwein length
        "rejects": jnp.zeros(L, jnp.int32),
        "it": jnp.zeros(L, jnp.int32),
        "f0": jnp.full(L, -jnp.inf, dtype),
    }

    def cond(state):
        return jnp.any(state[0]["idx"] >= 0)

    def body(state):
        s, nxt, out = state
        tip = tips[jnp.maximum(s["idx"], 0)]
        new = evaluate(s["trial"], tip)
        old = s["pt"]
        gain = jnp.einsum("li,li->l", old.g, s["p"])
        better = (new.f >= old.f + armijo * gain) & (new.f > old.f) & (new.res <= residual_tol)
        acc = s["fresh"] | better
        pt = _select_tree(acc, new, old)
        f0 = jnp.where(s["fresh"], new.f, s["f0"])
        it = jnp.where(s["fresh"], 0, s["it"] + 1)
        step = jnp.linalg.norm(s["p"], axis=1)
        radius = jnp.where(
            s["fresh"],
            FIRST_RADIUS,
            jnp.where(
                better, jnp.minimum(MAX_RADIUS, jnp.maximum(s["radius"], 2 * step)), step / 2
            ),
        )
        rejects = jnp.where(acc, 0, s["rejects"] + 1)
        # Barzilai-Borwein length for gradient steps (ascent: y = -(d_new - d_old))
        sx, y = new.x - old.x, old.d - new.d
        sy = jnp.einsum("li,li->l", sx, y)
        bb = jnp.where(
            sy > 0, jnp.einsum("li,li->l", sx, sx) / jnp.where(sy > 0, sy, 1.0), 2 * s["alpha"]
        )
        alpha = jnp.where(s["fresh"], 1.0, jnp.where(better, jnp.clip(bb, 1e-4, 1e4), s["alpha"]))
        pgn = jnp.linalg.norm(pt.d, axis=1)
        optimal = (pgn <= gtol) | kern.at_upper_bound(pt.f, f0)
        converged = optimal & (pt.res <= residual_tol) & jnp.isfinite(pt.f)
        hopeless = s["fresh"] & ~(new.res <= GIVE_UP_RESIDUAL)
        finished = converged | hopeless | (rejects >= max_backtracks) | (it >= max_iter)
        finished = finished | (s["fresh"] & optimal)  # stationary or optimal start (or NaN)
        done = finished & (s["idx"] >= 0)
        # write finished problems (index K: dropped)
        widx = jnp.where(done, s["idx"], K)
        inside = jnp.all((pt.x >= kern.lo) & (pt.x <= kern.hi), axis=1)
        vals = LaneResult(pt.x, pt.f, pt.w, converged & inside, it, pt.res, pgn, f0)
        out = jax.tree_util.tree_map(lambda o, v: o.at[widx].set(v, mode="drop"), out, vals)
        # load the next problems into finished lanes
        rank = jnp.cumsum(done, dtype=jnp.int32) - 1
        cand = nxt + rank
        load = done & (cand < K)
        idx = jnp.where(done, jnp.where(load, cand, -1), s["idx"])
        nxt = nxt + jnp.sum(done, dtype=jnp.int32)
        # next trial: a start for loaded lanes, else a step from the current point
        p = propose(pt, alpha)
        size = jnp.linalg.norm(p, axis=1)
        p = p * jnp.minimum(1.0, radius / jnp.maximum(size, 1e-300))[:, None]
        tip_next = tips[jnp.maximum(idx, 0)]
        moved = jax.vmap(lambda x, t, fr: kern.gn_return(x, t, fr, return_iters))(
            jnp.clip(pt.x + p, kern.lo, kern.hi), tip_next, pt.free
        )
        trial = jnp.where(load[:, None], starts[jnp.maximum(idx, 0)], moved)
        s = {
            "idx": idx,
            "pt": pt,
            "trial": trial,
            "fresh": load,
            "p": jnp.where(load[:, None], 0.0, p),
            "radius": radius,
            "alpha": alpha,
            "rejects": jnp.where(load, 0, rejects),
            "it": it,
            "f0": f0,
        }
        return s, nxt, out

    state = (lane, jnp.asarray(L, jnp.int32), out)
    _, _, out = jax.lax.while_loop(cond, body, state)
    return out


@partial(
    jax.jit,
    static_argnames=(
        "objective",
        "newton",
        "lanes",
        "max_iter",
        "return_iters",
        "max_backtracks",
        "start_return_iters",
    ),
)
def solve_batch(
    robot: Robot,
    tips: jax.Array,
    q0: jax.Array,
    lower: jax.Array,
    upper: jax.Array,
    gtol: jax.Array,
    residual_tol: jax.Array,
    armijo: jax.Array,
    *,
    objective: Objective,
    newton: bool,
    lanes: int,
    max_iter: int,
    return_iters: int,
    max_backtracks: int,
    start_return_iters: int,
) -> tuple[jax.Array, ...]:
    """tips (T, 3), q0 (T, S, N) -> the fields of :class:`~racjax.RedundancyResult` (jax)."""
    T, S, N = q0.shape
    kern = _Kernel(robot, objective, lower, upper, newton)
    x0 = jnp.clip(q0[..., kern.a_idx], kern.lo, kern.hi).reshape(T * S, -1)
    out = solve_problems(
        kern,
        jnp.repeat(tips, S, axis=0),
        x0,
        lanes=lanes,
        gtol=gtol,
        residual_tol=residual_tol,
        armijo=armijo,
        max_iter=max_iter,
        return_iters=return_iters,
        max_backtracks=max_backtracks,
        start_return_iters=start_return_iters,
    )
    q = jax.vmap(kern.full)(out.x).reshape(T, S, N)
    fq = out.f.reshape(T, S)
    w = out.w.reshape(T, S, -1)
    conv = out.converged.reshape(T, S)
    ok = conv & jnp.isfinite(fq)
    pick = select(objective, w, ok)
    pick = jnp.where(jnp.any(ok, axis=1), pick, jnp.argmax(fq, axis=1))

    def take(a):
        a = a.reshape((T, S) + a.shape[1:])
        return jnp.take_along_axis(a, pick.reshape((-1,) + (1,) * (a.ndim - 1)), axis=1)[:, 0]

    return (
        take(q.reshape(T * S, N)),
        take(out.f),
        take(out.w),
        take(out.converged),
        take(out.iterations),
        take(out.residual),
        take(out.projected_gradient),
        take(out.start_f),
        pick,
        q,
        fq,
        conv,
        out.iterations.reshape(T, S),
    )
