"""The general route's best RAC per tip on TALOS, confirmed by Pinocchio + the literal state
space and no worse than multi-start SciPy SLSQP on the oracle (slow: minutes of compilation).

SLSQP: variables the four active joints, equality constraint tip(q) = r_d by Pinocchio's
forward kinematics, objective the lowest-frequency mode's measure w_0 by eqs. 8-17 literally
(conftest ``oracle``), from many starts; with URDF limits the active joints' bounds.
"""

import jax.numpy as jnp
import numpy as np
import pytest
from conftest import perturbed
from scipy.optimize import minimize
from test_general_arm import literal_arm_angle, needs_data, talos, talos_pin, tip_of

import racjax
from racjax.batch import general as bg
from racjax.ik import general as gik

pytestmark = [pytest.mark.slow, needs_data]

#: configurations whose tips have the whole arm-angle circle (or most of it) reachable
Q_TIPS = np.array([[0.3, 0.5, -0.4, -0.9], [-0.5, 0.9, 0.6, -1.2], [0.1, 1.3, -0.8, -0.7]])
#: racjax's best may fall short of the optimiser's by this much (m/N; the measures are ~1e-3)
W_TOL = 2e-6


def oracle_w(robot, ref, oracle, q):
    _, M, J = ref.tip_M_J(np.asarray(q))
    p = list(robot.passive_index)
    _, _, R, _ = oracle.literal_modes(
        M, J, p, np.asarray(robot.stiffness), np.asarray(robot.damping)
    )
    return np.array([np.linalg.eigvalsh(x + x.T)[0] for x in R])


def slsqp_best(robot, ref, oracle, tip, bounds=None, starts=24, seed=0):
    rng = np.random.default_rng(seed)
    rest = np.asarray(robot.rest_configuration())
    active = list(robot.active_index)

    def full(x):
        q = rest.copy()
        q[active] = x
        return q

    best = -np.inf
    for _ in range(starts):
        x0 = rng.uniform(-np.pi, np.pi, 4)
        if bounds is not None:
            lo, hi = (np.where(np.isfinite(b), b, s) for b, s in zip(bounds, (-np.pi, np.pi)))
            x0 = rng.uniform(lo, hi)

        def objective(x):
            try:
                w0 = oracle_w(robot, ref, oracle, full(x))[0]
            except (ValueError, np.linalg.LinAlgError):  # singular: steer away
                return 1e6
            return -w0 * 1e3 if np.isfinite(w0) else 1e6

        res = minimize(
            objective,
            x0,
            method="SLSQP",
            constraints={"type": "eq", "fun": lambda x: ref.tip_M_J(full(x))[0] - tip},
            bounds=None if bounds is None else list(zip(*bounds)),
            options={"maxiter": 200, "ftol": 1e-12},
        )
        if res.success and np.max(np.abs(ref.tip_M_J(full(res.x))[0] - tip)) < 1e-8:
            best = max(best, -res.fun / 1e3)
    return best


@pytest.fixture(scope="module")
def setup():
    robot = talos()
    tips = np.array([tip_of(robot, q) for q in Q_TIPS])
    return robot, talos_pin(robot), tips


def test_general_route_equals_the_analytic_one_on_the_paper_robot(paper):
    rng = np.random.default_rng(5)
    qa = rng.uniform(-1, 1, (3, 4))
    tips = np.array([tip_of(paper, q) for q in qa])
    psi = np.linspace(0, 2 * np.pi, 12, endpoint=False)
    a = racjax.measure_on_grid(paper, tips, psi, method="generic")
    b = racjax.measure_on_grid(paper, tips, psi, method="general")
    assert np.array_equal(a.valid, b.valid) and a.valid.mean() > 0.5
    np.testing.assert_allclose(b.measure, a.measure, rtol=1e-9, atol=1e-13)


def test_best_over_branches_is_found(setup):
    """Two branches of TALOS's self-motion give different measures; the general best_arm_angle
    is at least the best of a dense sweep of every branch separately."""
    robot, _, tips = setup
    psi = jnp.linspace(0, 2 * np.pi, 360, endpoint=False)
    tables = bg.tables(robot, jnp.asarray(tips))
    import jax

    ev = jax.vmap(lambda tb: jax.vmap(lambda p: bg.evaluate_branches(robot, tb, p))(psi))(tables)
    w = np.asarray(ev.measure[..., 0])  # (T, K, B)
    per_branch = np.nanmax(np.where(np.isnan(w), -np.inf, w), axis=1)  # (T, B)
    best = racjax.best_arm_angle(robot, tips)
    distinct_best = 0
    for t in range(len(tips)):
        found = per_branch[t][np.isfinite(per_branch[t])]
        assert found.size >= 2
        distinct_best += np.ptp(found) > 1e-5
        assert best.measure[t] >= found.max() - W_TOL
    assert distinct_best >= 1  # the branches matter on at least one tip


@pytest.mark.parametrize("limits", [None, "urdf"])
def test_best_confirmed_by_oracle_and_no_worse_than_slsqp(setup, oracle, limits):
    robot, ref, tips = setup
    res = racjax.best_arm_angle(robot, tips, limits=limits)
    if limits is None:
        q, w, psi, ok = res.q, res.mode_measure, res.arm_angle, res.valid
        bounds = None
    else:
        q, psi, ok = res.best_feasible_q, res.best_feasible_arm_angle, res.best_feasible_valid
        w = None
        active = list(robot.active_index)
        bounds = (np.asarray(robot.lower)[active], np.asarray(robot.upper)[active])
    assert np.all(ok)
    for t, tip in enumerate(tips):
        w_ref = oracle_w(robot, ref, oracle, q[t])
        measure = res.measure[t] if limits is None else res.best_feasible_measure[t]
        np.testing.assert_allclose(measure, w_ref[0], rtol=1e-8, atol=1e-12)
        if w is not None:
            np.testing.assert_allclose(w[t], w_ref, rtol=1e-8, atol=1e-12)
        psi_ref, tip_ref = literal_arm_angle(ref, robot, q[t], "arm_left_4_joint")
        np.testing.assert_allclose(tip_ref, tip, atol=1e-9)
        assert abs(np.angle(np.exp(1j * (psi_ref - psi[t])))) < 1e-8
        if bounds is not None:
            qa = q[t][list(robot.active_index)]
            assert np.all(qa >= bounds[0] - 1e-12) and np.all(qa <= bounds[1] + 1e-12)
        assert measure >= slsqp_best(robot, ref, oracle, tip, bounds) - W_TOL


def test_arm_angle_of_the_general_q_is_the_requested_one(setup):
    robot, _, tips = setup
    psi = np.array([0.5, 2.0, 4.0])
    ev = bg.grid_chunk(robot, jnp.asarray(tips), jnp.asarray(psi))
    for t in range(len(tips)):
        for k in range(len(psi)):
            if ev.valid[t, k]:
                got = float(gik.arm_angle_of(robot, ev.q[t, k]))
                assert abs(np.angle(np.exp(1j * (got - psi[k])))) < 1e-8


def test_design_gradient_against_re_optimised_differences():
    """optimal_measure_grad on a general arm (envelope theorem + the implicit IK) against
    central differences of best_arm_angle's w* re-optimised (arm angle and branch) for each
    perturbed robot; the same with the optima passed in (the best branch at those angles)."""
    robot = talos()
    tips = np.array([tip_of(robot, q) for q in Q_TIPS[:2]])
    out = racjax.optimal_measure_grad(robot, tips, reduce="none")
    best = racjax.best_arm_angle(robot, tips)
    np.testing.assert_allclose(np.asarray(out.measure), best.measure, rtol=1e-12)
    given = racjax.optimal_measure_grad(robot, tips, best.arm_angle, reduce="none")
    np.testing.assert_allclose(np.asarray(given.measure), best.measure, rtol=1e-12)
    for leaf, index, h in [
        ("link_mass", (5,), 1e-4),
        ("origin_xyz", (5, 2), 1e-5),
        ("equilibrium", (1,), 1e-5),
        ("stiffness", (0,), 1.0),
    ]:
        res = [racjax.best_arm_angle(perturbed(robot, leaf, index, d), tips) for d in (h, -h)]
        # w* is the envelope of two nearly tied peaks at the first tip (gap 6e-7 m/N, on
        # different branches): a larger step switches peaks and the difference straddles the kink
        for r in res:
            np.testing.assert_array_equal(r.branch, best.branch, err_msg=leaf)
            assert np.all(np.abs(np.angle(np.exp(1j * (r.arm_angle - best.arm_angle)))) < 1e-2)
        fd = (res[0].measure - res[1].measure) / (2 * h)
        for g in (out.grad, given.grad):
            analytic = np.asarray(getattr(g, leaf))[(slice(None), *index)]
            assert np.all(np.abs(fd) > 1e-9), (leaf, fd)
            np.testing.assert_allclose(analytic, fd, rtol=1e-4, err_msg=f"{leaf}{index}")
    with pytest.raises(ValueError, match="mode 0"):
        racjax.optimal_measure_grad(robot, tips, mode=1)
    with pytest.raises(ValueError, match="fused kernel"):
        racjax.optimal_measure_grad(robot, tips, route="fast")
