"""The free-joint route (racjax.batch.free_joint) of best_arm_angle and measure_on_grid.

Checks: against a dense reference (every branch label of the closed-form IK at thousands of
free-joint samples, each measured) neither the best nor the worst is beaten by more than 1e-9
relative; the reported configuration reaches the tip at the reported arm angle (racjax's
forward kinematics and the general IK's arm-angle definition) on the reported branch label;
with URDF limits the best feasible configuration is inside the limits (modulo 2 pi) and never
better than the unlimited best; the route equals or beats the multi-start route
(``method="general-multistart"``) at every tested tip; maps: every (tip, psi) configuration
reaches the tip at psi and the best is at least the multi-start route's; on the paper arm the
general route equals the analytic one.
"""

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_decomposed_ik import load, needs_data, random_tips

import racjax
from racjax.batch import free_joint as route
from racjax.batch import general as bg
from racjax.batch.chunks import pad_rows
from racjax.ik import free_joint as fj
from racjax.ik import general as gik
from racjax.ik.arm_angle import angle_difference
from racjax.model.limits import urdf_limits

REL = 1e-9


@partial(jax.jit, static_argnames="samples")
def _dense_one(robot, st, tip, samples):
    """(best (), worst ()) of one tip (3,): the robot and its free-joint setup are arguments, so
    one compiled program serves a robot with and without limits (the same shapes)."""
    periodic = st.span >= 2 * np.pi
    xs = st.x0 + st.span * jnp.arange(samples) / jnp.where(periodic, samples, samples - 1)
    q, g, _ = jax.vmap(lambda x: route._labels_at(st, tip, x))(xs)
    m = route.measure_configurations(robot, q, g >= 0)
    f = jnp.where(m.valid, m.measure[..., 0], jnp.nan)
    return jnp.nanmax(f), jnp.nanmin(f)


#: dense references already computed in this session, by robot, limits, tips and samples
#: (the parametrised cases share the unlimited one)
_DENSE: dict = {}


def dense_reference(robot, tips, limited, samples):
    """(best (T,), worst (T,)) mode-0 measure over every label at ``samples`` free-joint
    angles (its range, as the route samples it), NaN where nothing is valid."""
    tips = np.asarray(tips)
    leaves, treedef = jax.tree_util.tree_flatten(robot)
    key = (
        str(treedef),
        tuple(np.asarray(x).tobytes() for x in leaves),
        limited,
        samples,
        tips.tobytes(),
    )
    if key not in _DENSE:
        st = route.setup(robot, fj.find_decomposition(robot).value, limited)
        out = [_dense_one(robot, st, jnp.asarray(t), samples) for t in tips]
        _DENSE[key] = tuple(np.array([float(o[i]) for o in out]) for i in (0, 1))
    return _DENSE[key]


def check_against_dense(robot, res, tips, limited, samples):
    best, worst = dense_reference(robot, tips, limited, samples)
    ours = res.best_feasible_measure if limited else res.measure
    has = np.isfinite(best)
    assert np.array_equal(has, np.isfinite(ours))
    scale = np.abs(best[has])
    assert np.all(best[has] - ours[has] <= REL * scale), np.max((best[has] - ours[has]) / scale)
    if not limited:
        assert np.all(res.worst_measure[has] - worst[has] <= REL * np.abs(worst[has]))
    return has.sum()


def check_configurations(robot, res, tips, q_field="q", psi_field="arm_angle", ok_field="valid"):
    ok = getattr(res, ok_field)
    q = np.nan_to_num(getattr(res, q_field)[ok])
    tip = np.asarray(jax.vmap(lambda x: racjax.tip_position(robot, x))(jnp.asarray(q)))
    assert np.max(np.linalg.norm(tip - tips[ok], axis=1)) < 1e-10
    psi = np.asarray(jax.vmap(lambda x: gik.arm_angle_of(robot, x))(jnp.asarray(q)))
    assert np.max(np.abs(angle_difference(psi - getattr(res, psi_field)[ok]))) < 1e-8


@pytest.fixture(scope="module")
def talos_case():
    robot = load("talos")
    tips, _ = random_tips(robot, 4, seed=21)
    return robot, tips, racjax.best_arm_angle(robot, tips)


@needs_data
def test_best_on_every_branch_curve_against_a_dense_reference(talos_case):
    robot, tips, res = talos_case
    assert check_against_dense(robot, res, tips, False, 4000) == 4
    check_configurations(robot, res, tips)
    assert np.all(res.second_measure[res.second_valid] <= res.measure[res.second_valid])
    assert np.all(res.worst_measure[res.valid] <= res.measure[res.valid])
    # the branch label is the closed-form IK's: its solution at q's free joint is q
    dec = fj.find_decomposition(robot).value
    geo = fj.geometry(robot, dec)
    qa = res.q[:, list(dec.active)]
    sol = jax.vmap(lambda t, x: fj.solve(geo, t, x))(jnp.asarray(tips), jnp.asarray(qa[:, 0]))
    mine = np.asarray(sol.q)[np.arange(4), res.branch]
    assert np.max(np.abs(angle_difference(mine - qa))) < 1e-9


def _first_rows(result, n):
    """The result (a NamedTuple of per-tip arrays) of the first n tips."""
    return type(result)(*(np.asarray(x)[:n] for x in result))


#: the slow tier's dense comparison: tips per robot and free-joint samples of the reference
#: (256 tips x 2e4 samples ran over 15 min per case on this 2-core machine: a measurement for a
#: script, not a test)
DENSE_TIPS, DENSE_SAMPLES = 64, 4000


@needs_data
@pytest.mark.slow
@pytest.mark.parametrize(
    "case",
    [
        "talos",
        pytest.param(
            "tiago",
            marks=pytest.mark.xfail(
                reason="known miss (docs/general-arms.md): 1 of 64 TIAGo tips (seed 22, tip 11) "
                "has its best 28 % below the dense reference (-5.90e-3 against -4.60e-3 m/N); "
                "the multi-start route gives the same -5.90e-3",
                strict=False,
            ),
        ),
    ],
)
@pytest.mark.parametrize(
    "limits",
    [
        None,
        pytest.param(
            "urdf",
            marks=pytest.mark.xfail(
                reason="known miss (docs/general-arms.md): a feasible peak between a sample and "
                "a nearby fold, with another maximum in the same interval, is not refined "
                "(TALOS, seed 22: 1 of 32 tips, best feasible 0.19 % below the dense reference)",
                strict=False,
            ),
        ),
    ],
)
def test_dense_reference_many_tips(case, limits):
    robot = load(case)
    tips, _ = random_tips(robot, DENSE_TIPS, seed=22)
    res = racjax.best_arm_angle(robot, tips, limits=limits)
    assert check_against_dense(robot, res, tips, False, DENSE_SAMPLES) > DENSE_TIPS // 2
    check_configurations(robot, res, tips)
    if limits:
        lim = urdf_limits(robot)
        bounded = robot.replace(lower=lim.lower, upper=lim.upper)
        check_against_dense(bounded, res, tips, True, DENSE_SAMPLES)
        check_configurations(robot, res, tips, "best_feasible_q", "best_feasible_arm_angle",
                             "best_feasible_valid")  # fmt: skip
        dec = fj.find_decomposition(robot).value
        ok = res.best_feasible_valid
        assert route.within_limits_mod_2pi(
            robot, dec, bounded.lower, bounded.upper, res.best_feasible_q[ok]
        ).all()
        assert np.all(res.best_feasible_measure[ok] <= res.measure[ok] + 1e-15)


@needs_data
@pytest.mark.slow
@pytest.mark.parametrize(
    "case",
    [
        "talos",
        pytest.param(
            "tiago",
            marks=pytest.mark.xfail(
                reason="known regression (docs/general-arms.md): 1 of 32 TIAGo tips (seed 23) "
                "has its best 1.1 % below the multi-start route's (-2.624e-2 against "
                "-2.596e-2 m/N); the other 31 equal it to 2.6e-10 relative",
                strict=False,
            ),
        ),
    ],
)
def test_equals_or_beats_the_multistart_route(case):
    robot = load(case)
    tips, _ = random_tips(robot, 32, seed=23)
    # the route on a batch of DENSE_TIPS rows (the tips, then the last repeated), as in the dense
    # comparison above, so that its compiled program serves here too; each tip's result is
    # computed on its own (vmapped), the padded rows are dropped
    new = _first_rows(racjax.best_arm_angle(robot, pad_rows(tips, DENSE_TIPS)), len(tips))
    old = racjax.best_arm_angle(robot, tips, method="general-multistart")
    assert np.array_equal(new.valid, old.valid)
    ok = new.valid
    assert np.all(new.measure[ok] >= old.measure[ok] - REL * np.abs(old.measure[ok]))


@needs_data
@pytest.mark.slow
def test_map_configurations_reach_the_tip_at_each_arm_angle():
    robot = load("talos")
    tips, _ = random_tips(robot, 4, seed=24)
    psi = np.linspace(0.0, 2 * np.pi, 12, endpoint=False)
    dec = fj.find_decomposition(robot).value
    w, _, valid, branch, q = route.grid_measure(robot, dec, tips, psi)
    assert valid.sum() > 20 and np.all((branch >= 0) == valid)
    tip = np.asarray(jax.vmap(lambda x: racjax.tip_position(robot, x))(jnp.asarray(q[valid])))
    assert np.max(np.linalg.norm(tip - np.repeat(tips[:, None], 12, 1)[valid], axis=1)) < 1e-10
    got = np.asarray(jax.vmap(lambda x: gik.arm_angle_of(robot, x))(jnp.asarray(q[valid])))
    assert np.max(np.abs(angle_difference(got - np.broadcast_to(psi, valid.shape)[valid]))) < 1e-8
    grid = racjax.measure_on_grid(robot, tips, psi, method="free-joint")  # the dispatch
    np.testing.assert_array_equal(grid.measure, w)


@needs_data
@pytest.mark.slow
@pytest.mark.xfail(
    reason="known regression, why measure_on_grid keeps the multi-start route by default "
    "(docs/general-arms.md): on these 32 TALOS tips x 36 angles the free-joint route loses 3 "
    "(tip, psi) pairs the multi-start route finds and is 128 % lower at one",
    strict=False,
)
def test_map_equals_or_beats_the_multistart_route():
    robot = load("talos")
    tips, _ = random_tips(robot, 32, seed=25)
    psi = np.linspace(0.0, 2 * np.pi, 36, endpoint=False)
    new = racjax.measure_on_grid(robot, tips, psi, method="free-joint")
    old = bg.grid_chunk(robot, jnp.asarray(tips), jnp.asarray(psi))
    old_ok = np.asarray(old.valid)
    assert np.all(new.valid[old_ok])
    w_new, w_old = new.measure[..., 0][old_ok], np.asarray(old.measure)[..., 0][old_ok]
    assert np.all(w_new >= w_old - REL * np.abs(w_old))


@pytest.mark.slow
def test_paper_arm_general_route_equals_the_analytic_one(paper):
    rng = np.random.default_rng(26)
    qa = rng.uniform(-1.0, 1.0, (16, 4))
    qa[:, 3] = rng.uniform(0.5, 2.5, 16)
    tips = np.asarray(
        jax.vmap(lambda x: racjax.tip_position(paper, gik.with_active(paper, x)))(jnp.asarray(qa))
    )
    general = racjax.best_arm_angle(paper, tips, method="general")
    analytic = racjax.best_arm_angle(paper, tips)
    np.testing.assert_allclose(general.measure, analytic.measure, rtol=1e-9)


# -- the staged route's pieces against their single-configuration references ---------------


@needs_data
def test_measure_blocks_equal_the_reference(monkeypatch):
    """The structure-of-arrays kernel in blocks (several, the last one padded) equals the
    vmapped single-configuration measure: the same valid mask, w and omega to 1e-12 of max."""
    monkeypatch.setattr(route, "MEASURE_BLOCK", 64)
    robot = load("talos")
    rng = np.random.default_rng(3)
    q = rng.uniform(-np.pi, np.pi, (150, 4))
    ok = rng.random(150) > 0.2
    w, omega, valid = route.measure_blocks(robot, q, ok)
    ref = jax.jit(lambda a, b: route.measure_configurations(robot, a, b))(
        jnp.asarray(q), jnp.asarray(ok)
    )
    assert np.array_equal(valid, np.asarray(ref.valid)) and not valid[~ok].any()
    assert valid.sum() > 100
    for got, want in ((w, ref.measure), (omega, ref.omega)):
        want = np.asarray(want)
        assert np.array_equal(np.isnan(got), np.isnan(want))
        assert np.nanmax(np.abs(got - want)) <= 1e-12 * np.nanmax(np.abs(want))


@needs_data
@pytest.mark.slow
@pytest.mark.parametrize("limited", [False, True])
def test_chunk_curves_equal_the_single_tip_reference(monkeypatch, limited):
    """The three-stage curves (samples, only the slots in use located, in several blocks;
    assembled) equal :func:`tip_curves` of every tip."""
    monkeypatch.setattr(route, "LOCATE_BLOCK", 4)
    robot = load("talos")
    tips, _ = random_tips(robot, 6, seed=5)
    dec = fj.find_decomposition(robot).value
    st = route.setup(robot, dec, limited)
    ref = jax.jit(jax.vmap(lambda t: route.tip_curves(robot, dec, st, t)))(jnp.asarray(tips))
    got = route.chunk_curves(robot, jnp.asarray(tips), dec=dec, limited=limited)
    assert int(np.sum(np.asarray(got.odd_ok))) > 4  # more than one block of slots
    for name, a, b in zip(route.Curves._fields, got, ref, strict=True):
        a, b = np.asarray(a), np.asarray(b)
        if a.dtype == bool or a.dtype.kind == "i":
            assert np.array_equal(a, b), name
        elif name in ("q", "psi"):
            # samples to rounding; an arc end at a fold, where q ~ sqrt(x - x_fold), to the
            # sqrt of the located angle's 1e-12 rad
            d = np.abs(angle_difference(a - b))
            assert np.max(d[:, :, ::2]) <= 1e-12 and np.max(d[:, :, 1::2]) <= 1e-5, name
        else:
            assert np.max(np.abs(a - b)) <= 1e-12, name
