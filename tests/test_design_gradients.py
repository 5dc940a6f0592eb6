"""Design gradients of the optimal measure (envelope theorem) against re-optimised finite
differences, and the optimum search against a dense brute-force sweep."""

from __future__ import annotations

import jax
import numpy as np
import pytest
from conftest import perturbed

import racjax
from racjax.design import objective_on_pairs, optimal_measure, optimal_measure_grad

# tips whose best peak is well separated from any second peak (checked below)
TIPS = np.array([[0.2, 0.4, -0.2], [0.24, 0.36, -0.16], [0.16, 0.42, -0.24]])

# (leaf, index, step h): forearm mass and CoM, upper-arm CoM and length, forearm length,
# an inertia entry, the torso mass; stiffness and damping (w is independent of both for m = 1:
# R_1 = -(J_p - G) G^T / S)
LEAVES = [
    ("link_mass", (4,), 1e-4),
    ("link_com", (4, 2), 1e-5),
    ("link_com", (3, 2), 1e-5),
    ("origin_xyz", (4, 2), 1e-5),
    ("tip_xyz", (2,), 1e-5),
    ("link_inertia", (4, 0, 0), 1e-5),
    ("link_mass", (0,), 1e-4),
    ("stiffness", (0,), 1.0),
    ("damping", (0,), 1e-3),
]


@pytest.fixture(scope="module")
def optimum(paper):
    return optimal_measure(paper, TIPS, method="sweep")


@pytest.mark.slow
def test_optimum_against_dense_sweep(paper, optimum):
    assert np.all(optimum.valid)
    # every tip here has a well-separated best peak (envelope theorem applies)
    gap = optimum.measure - np.nan_to_num(optimum.second_measure, nan=-np.inf)
    assert np.all(gap > 1e-3)
    psi = np.linspace(-np.pi, np.pi, 3600, endpoint=False)
    dense = racjax.measure_on_grid(paper, TIPS, psi).measure[..., 0]
    best = np.nanargmax(dense, axis=1)
    rows = np.arange(len(TIPS))
    assert np.all(dense[rows, best] <= optimum.measure + 1e-15)
    # the sampled maximum is below w* by at most the parabola over half a sample step
    step = psi[1] - psi[0]
    curvature = (dense[rows, best + 1] - 2 * dense[rows, best] + dense[rows, best - 1]) / step**2
    assert np.all(optimum.measure - dense[rows, best] <= 0.5 * np.abs(curvature) * (step / 2) ** 2)
    assert np.all(np.abs(np.angle(np.exp(1j * (psi[best] - optimum.arm_angle)))) < 1e-3)
    # stationary: d w / d psi = 0 at psi* (central difference, O(delta^2) = 1e-12 error)
    delta = 1e-6
    pairs = np.concatenate([TIPS, TIPS])
    w = objective_on_pairs(
        paper, pairs, np.concatenate([optimum.arm_angle + delta, optimum.arm_angle - delta])
    )
    slope = (w[:3] - w[3:]) / (2 * delta)
    assert np.all(np.abs(slope) < 1e-7)


@pytest.mark.slow
def test_optimum_arm_angles_in_zero_two_pi(paper, optimum):
    """Both routes report psi* (and the second peak) in [0, 2 pi), on the same circle point
    with the same measure."""
    via_resolver = optimal_measure(paper, TIPS)
    for r in (optimum, via_resolver):
        for a in (r.arm_angle, r.second_arm_angle):
            ok = np.isfinite(a)
            assert np.all((a[ok] >= 0) & (a[ok] < 2 * np.pi))
    # the same search on the same measure (a finer bracket): the same optimum, to rounding
    d = np.angle(np.exp(1j * (optimum.arm_angle - via_resolver.arm_angle)))
    assert np.all(np.abs(d) < 1e-9)
    np.testing.assert_allclose(optimum.measure, via_resolver.measure, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(
        np.isfinite(optimum.second_measure), np.isfinite(via_resolver.second_measure)
    )
    ok = np.isfinite(optimum.second_measure)
    np.testing.assert_allclose(
        optimum.second_measure[ok], via_resolver.second_measure[ok], rtol=0, atol=1e-15
    )


@pytest.mark.slow
def test_envelope_gradient_against_reoptimised_finite_differences(paper, optimum):
    out = optimal_measure_grad(paper, TIPS, optimum.arm_angle)
    np.testing.assert_allclose(float(out.measure), optimum.measure.mean(), rtol=1e-14)
    for leaf, index, h in LEAVES:
        plus = optimal_measure(
            perturbed(paper, leaf, index, h), TIPS, method="sweep"
        ).measure.mean()
        minus = optimal_measure(
            perturbed(paper, leaf, index, -h), TIPS, method="sweep"
        ).measure.mean()
        fd = (plus - minus) / (2 * h)
        analytic = float(np.asarray(getattr(out.grad, leaf))[index])
        if leaf in ("stiffness", "damping"):
            assert analytic == 0.0 and abs(fd) < 1e-12, (leaf, analytic, fd)
        else:
            assert abs(analytic) > 1e-6, (leaf, analytic)
            np.testing.assert_allclose(analytic, fd, rtol=1e-5, err_msg=f"{leaf}{index}")


@pytest.mark.slow
def test_envelope_gradient_with_two_passive_joints(base2):
    """m = 2 (the paper's arm on a waist + tilt base): the gradient of the lowest mode's
    optimal measure against re-optimised central differences. Unlike m = 1, w_1 depends on
    the stiffness ratio, so the stiffness gradients are non-zero."""
    shoulder = np.asarray(racjax.shoulder_frame(base2)[0])
    tips = shoulder + np.array([[0.05, 0.3, -0.15]])
    opt = optimal_measure(base2, tips, method="sweep")
    assert opt.valid.all()
    assert np.all(opt.measure - np.nan_to_num(opt.second_measure, nan=-np.inf) > 1e-4)
    out = optimal_measure_grad(base2, tips, opt.arm_angle)
    for leaf, index, h in [
        ("link_mass", (5,), 1e-4),
        ("link_com", (4, 2), 1e-5),
        ("stiffness", (1,), 10.0),
        ("equilibrium", (1,), 1e-5),
    ]:
        plus = optimal_measure(perturbed(base2, leaf, index, h), tips, method="sweep").measure
        minus = optimal_measure(perturbed(base2, leaf, index, -h), tips, method="sweep").measure
        fd = float((plus - minus).mean() / (2 * h))
        analytic = float(np.asarray(getattr(out.grad, leaf))[index])
        assert abs(analytic) > 1e-12, (leaf, analytic)
        np.testing.assert_allclose(analytic, fd, rtol=1e-4, err_msg=f"{leaf}{index}")


@pytest.mark.slow
def test_per_tip_and_mean_agree(paper, optimum):
    mean = optimal_measure_grad(paper, TIPS, optimum.arm_angle)
    per = optimal_measure_grad(paper, TIPS, optimum.arm_angle, reduce="none")
    assert per.measure.shape == (3,) and per.grad.link_mass.shape == (3, paper.num_joints)
    # generic route (per) vs the resolver's fused kernel (optimum): two factorisations, equal to
    # rounding; w = -2.6e-4 m/N at the first tip is small against |c||b| (measured 1.7e-14)
    np.testing.assert_allclose(np.asarray(per.measure), optimum.measure, rtol=1e-13)
    for a, b in zip(jax.tree_util.tree_leaves(mean.grad), jax.tree_util.tree_leaves(per.grad)):
        np.testing.assert_allclose(
            np.asarray(a), np.asarray(b).mean(axis=0), rtol=1e-12, atol=1e-300
        )
    # The fused kernel's reverse pass gives the generic route's gradient, except for the
    # parameters its structure fixes (fast_kernel module docstring): the mass and inertia of
    # the massless shoulder gimbal links (1, 2) and the offsets of the 2nd and 3rd shoulder
    # axes (joints 2, 3: the axes meet in one point). It never reads them, so its derivative
    # there is 0. The generic route (the default) has the gimbal links' derivative; the axis
    # offsets are not seen by the arm-angle IK either (design module docstring).
    fast = optimal_measure_grad(paper, TIPS, optimum.arm_angle, reduce="none", route="fast")
    np.testing.assert_allclose(np.asarray(fast.measure), np.asarray(per.measure), rtol=1e-12)
    fixed = {"link_mass": [1, 2], "link_inertia": [1, 2], "origin_xyz": [2, 3]}
    for name in ("link_mass", "link_com", "link_inertia", "origin_xyz", "tip_xyz"):
        a, b = np.asarray(getattr(fast.grad, name)), np.asarray(getattr(per.grad, name))
        if name in fixed:
            idx = fixed[name]
            assert np.all(a[:, idx] == 0) and np.all(np.abs(b[:, idx]).max(0) > 1e-6), name
            a, b = np.delete(a, idx, axis=1), np.delete(b, idx, axis=1)
        if name == "link_inertia":  # symmetric tensor: only the symmetric part is defined
            a, b = (0.5 * (x + np.swapaxes(x, -1, -2)) for x in (a, b))
        np.testing.assert_allclose(a, b, rtol=1e-8, atol=1e-10 * np.abs(b).max(), err_msg=name)
    # resolving inside gives the same result as passing the optimum
    inside = optimal_measure_grad(paper, TIPS[:1], reduce="none", method="sweep")
    np.testing.assert_allclose(
        np.asarray(inside.grad.link_com)[0], np.asarray(per.grad.link_com)[0], rtol=1e-6
    )
    assert inside.grad.joint_names == paper.joint_names  # a Robot-shaped pytree


@pytest.mark.slow
def test_bad_input(paper):
    with pytest.raises(ValueError, match="reduce"):
        optimal_measure_grad(paper, TIPS, np.zeros(3), reduce="sum")
    with pytest.raises(ValueError, match="mode"):
        optimal_measure_grad(paper, TIPS, np.zeros(3), mode=1)
    with pytest.raises(ValueError, match="entries"):
        optimal_measure_grad(paper, TIPS, np.zeros(2))
    with pytest.raises(ValueError, match=r"tips \[1\]"):
        optimal_measure_grad(paper, [[0.2, 0.4, -0.2], [2.0, 0.0, 0.0]], np.zeros(2))
