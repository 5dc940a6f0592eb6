"""Regression: the extremes of the paper's Fig. 3 / Fig. 4 for r_d = [0.2, 0.4, -0.2].

Expected values come from an independent closed-form computation of the paper's example (the
reference model of the paper robot written out in docs/theory.md, evaluated outside racjax):
best / worst paper-theta4 3.55 / 6.26 rad (paper: 3.58 / 6.22), w_best -2.6e-4, w_worst
-0.148 m/N, base-mode omega ~297 / ~313 rad/s. The paper's theta4 is on the other shoulder
branch: paper theta4 = canonical theta4 + pi (mod 2 pi).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import racjax

TIP = jnp.array([0.2, 0.4, -0.2])
PSI = jnp.linspace(-np.pi, np.pi, 3601)  # 0.1 degree


def _sweep(robot):
    # One modal analysis per compiled program: independent batched LAPACK calls in one vmapped
    # program can deadlock jaxlib 0.10.2's CPU runtime (README "Troubleshooting").
    def one(psi):
        q, ok = racjax.arm_angle_ik(robot, TIP, psi)
        modes = racjax.modal_analysis(robot, q)
        return q, ok, racjax.measure_from_modes(modes)[0], modes.omega[0], modes.singular

    q, ok, w, omega, singular = jax.jit(jax.vmap(one))(PSI)
    other = jax.jit(jax.vmap(lambda x: racjax.other_branch(robot, x)))(q)
    w_other = jax.jit(jax.vmap(lambda x: racjax.rac_measure(robot, x)[0]))(other)
    return q, ok, w, omega, singular, w_other


@pytest.fixture(scope="module")
def sweep(paper):
    q, ok, w, omega, singular, w_other = (np.asarray(x) for x in _sweep(paper))
    assert ok.all() and not singular.any() and np.isfinite(w).all()
    best, worst = int(np.argmax(w)), int(np.argmin(w))
    return paper, q, w, omega, best, worst, w_other


def _paper_theta4(robot, q):
    other = np.asarray(racjax.other_branch(robot, jnp.asarray(q)))
    return float(np.mod(other[robot.arm_joints[2]], 2 * np.pi))


def test_paper_theta4_of_extremes(sweep):
    robot, q, _, _, best, worst, _ = sweep
    assert abs(_paper_theta4(robot, q[best]) - 3.55) <= 0.02
    assert abs(_paper_theta4(robot, q[worst]) - 6.26) <= 0.02
    # paper theta4 = canonical theta4 + pi (mod 2 pi)
    for k in (best, worst):
        np.testing.assert_allclose(
            _paper_theta4(robot, q[k]),
            np.mod(q[k][robot.arm_joints[2]] + np.pi, 2 * np.pi),
            atol=1e-12,
        )


def test_measure_of_extremes(sweep):
    _, _, w, _, best, worst, _ = sweep
    np.testing.assert_allclose(w[best], -2.6e-4, rtol=0.10)
    np.testing.assert_allclose(w[worst], -0.148, rtol=0.01)
    assert w[best] / w[worst] < 0.003  # "equals the upper limit zero" on the paper's plot


def test_natural_frequency_of_extremes(sweep):
    _, _, _, omega, best, worst, _ = sweep
    assert abs(omega[best] - 297.0) <= 1.0
    assert abs(omega[worst] - 313.0) <= 1.0


def test_tip_reached_along_sweep(sweep):
    robot, q, *_ = sweep
    tips = np.array([racjax.tip_position(robot, jnp.asarray(x)) for x in q[::600]])
    np.testing.assert_allclose(tips, np.broadcast_to(TIP, tips.shape), atol=1e-12)


def test_measure_same_on_both_branches(sweep):
    _, _, w, _, best, worst, w_other = sweep
    np.testing.assert_allclose(w_other, w, rtol=1e-9, atol=1e-15)
    assert w_other[best] > -3e-4 and w_other[worst] < -0.14


def _fake_case(t, tip_error, max_real=-1.0):
    from types import SimpleNamespace

    err = np.linalg.norm(tip_error, axis=1)
    return {"sim": SimpleNamespace(t=t, tip_error=tip_error), "error": err, "max_real": max_real}


def test_fig6_tells_coinciding_error_components_apart():
    """e_x exactly under e_y (the paper tip's case): distinct line styles and markers, the
    legend and a note say they coincide; components apart get no note."""
    from racjax.paper.figures import coinciding_components, fig6_error_best

    t = np.linspace(0.0, 1.0, 200)
    decay = np.exp(-5 * t)
    e_y = decay * 1e-3 + 1e-5 * np.sin(3 * t) ** 2 * (t > 0.5)  # 1 % of max |e| apart at most
    e = np.stack([decay * 1e-3, e_y, -0.5e-3 * decay * np.cos(9 * t)], axis=1)
    assert coinciding_components(1e3 * e) == [(0, 1)]
    assert coinciding_components(np.stack([decay, -decay, 0 * decay], 1)) == []
    res = {"cases": {"best": _fake_case(t, e)}, "best": {"theta4": 3.58}, "tip": [0.2, 0.4, -0.2]}
    fig = fig6_error_best(res)
    lines = fig.axes[0].get_lines()[:3]
    assert len({(ln.get_linestyle(), ln.get_marker()) for ln in lines}) == 3
    labels = [ln.get_label() for ln in lines]
    assert labels == ["e_x (≈ e_y)", "e_y (≈ e_x)", "e_z"]
    notes = [txt.get_text() for txt in fig.axes[0].texts]
    assert any("e_x and e_y lie within 0.01 mm of each other" in n for n in notes), notes


def test_fig11_names_both_angle_conventions(paper):
    """The title's θ4 (the paper's joint angle) and the panel's ψ (racjax's arm angle) are
    named as two conventions, the worst configuration given in both."""
    from types import SimpleNamespace

    from racjax.paper.figures import fig11_worst_long
    from racjax.paper.reproduce import configuration

    tip = np.array([0.2, 0.4, -0.2])
    worst = configuration(paper, tip, 4.702)
    q = np.tile(np.asarray(worst["q"]), (5, 1))
    sim = SimpleNamespace(t=np.linspace(0, 1, 5), q=q, tip_error=np.full((5, 3), 1e-4))
    res = {
        "long_run": sim,
        "robot": paper,
        "worst": worst,
        "tip": tip,
        "cases": {"worst": {"stable": False, "max_real": 0.3}},
    }
    fig = fig11_worst_long(res)
    title = fig.get_suptitle()
    assert f"θ4 = {worst['theta4']:.3f} rad (the paper's joint angle" in title
    assert f"= arm angle ψ = {worst['psi']:.3f} rad" in title and "ψ = 0: elbow lowest" in title
    start = [ln.get_label() for ln in fig.axes[1].get_lines() if "start" in ln.get_label()]
    assert start == [f"start ψ = {4.702:.3f} rad (arm angle, not θ4)"]
