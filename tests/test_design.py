"""Design gradients of the optimal measure (envelope theorem) against re-optimised finite
differences, and the optimum search against a dense brute-force sweep."""

from __future__ import annotations

import jax
import numpy as np
import pytest

import racjax
from racjax.design import objective_on_pairs, optimal_measure, optimal_measure_grad

# tips whose best peak is well separated from any second peak (checked below)
TIPS = np.array([[0.2, 0.4, -0.2], [0.24, 0.36, -0.16], [0.16, 0.42, -0.24]])

# (leaf, index, step h): forearm mass and CoM, upper-arm CoM and length, forearm length,
# an inertia entry, the torso mass; stiffness and damping (w is independent of both for m = 1:
# R_1 = -(J_p - G) G^T / S)
LEAVES = [
    ("link_mass", (4,), 1e-4), ("link_com", (4, 2), 1e-5), ("link_com", (3, 2), 1e-5),
    ("origin_xyz", (4, 2), 1e-5), ("tip_xyz", (2,), 1e-5), ("link_inertia", (4, 0, 0), 1e-5),
    ("link_mass", (0,), 1e-4), ("stiffness", (0,), 1.0), ("damping", (0,), 1e-3),
]


@pytest.fixture(scope="module")
def optimum(paper):
    return optimal_measure(paper, TIPS, method="sweep")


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
    w = objective_on_pairs(paper, pairs, np.concatenate([optimum.arm_angle + delta,
                                                         optimum.arm_angle - delta]))
    slope = (w[:3] - w[3:]) / (2 * delta)
    assert np.all(np.abs(slope) < 1e-7)


def _perturbed(robot, leaf, index, delta):
    return robot.replace(**{leaf: getattr(robot, leaf).at[index].add(delta)})


def test_envelope_gradient_against_reoptimised_finite_differences(paper, optimum):
    out = optimal_measure_grad(paper, TIPS, optimum.arm_angle)
    np.testing.assert_allclose(float(out.measure), optimum.measure.mean(), rtol=1e-14)
    for leaf, index, h in LEAVES:
        plus = optimal_measure(_perturbed(paper, leaf, index, h), TIPS, method="sweep").measure.mean()
        minus = optimal_measure(_perturbed(paper, leaf, index, -h), TIPS, method="sweep").measure.mean()
        fd = (plus - minus) / (2 * h)
        analytic = float(np.asarray(getattr(out.grad, leaf))[index])
        if leaf in ("stiffness", "damping"):
            assert analytic == 0.0 and abs(fd) < 1e-12, (leaf, analytic, fd)
        else:
            assert abs(analytic) > 1e-6, (leaf, analytic)
            np.testing.assert_allclose(analytic, fd, rtol=1e-5, err_msg=f"{leaf}{index}")


def test_per_tip_and_mean_agree(paper, optimum):
    mean = optimal_measure_grad(paper, TIPS, optimum.arm_angle)
    per = optimal_measure_grad(paper, TIPS, optimum.arm_angle, reduce="none")
    assert per.measure.shape == (3,) and per.grad.link_mass.shape == (3, paper.num_joints)
    np.testing.assert_allclose(np.asarray(per.measure), optimum.measure, rtol=1e-14)
    for a, b in zip(jax.tree_util.tree_leaves(mean.grad), jax.tree_util.tree_leaves(per.grad)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b).mean(axis=0), rtol=1e-12,
                                   atol=1e-300)
    # resolving inside gives the same result as passing the optimum
    inside = optimal_measure_grad(paper, TIPS[:1], reduce="none", method="sweep")
    np.testing.assert_allclose(np.asarray(inside.grad.link_com)[0],
                               np.asarray(per.grad.link_com)[0], rtol=1e-6)
    assert inside.grad.joint_names == paper.joint_names  # a Robot-shaped pytree


def test_bad_input(paper):
    with pytest.raises(ValueError, match="reduce"):
        optimal_measure_grad(paper, TIPS, np.zeros(3), reduce="sum")
    with pytest.raises(ValueError, match="mode"):
        optimal_measure_grad(paper, TIPS, np.zeros(3), mode=1)
    with pytest.raises(ValueError, match="entries"):
        optimal_measure_grad(paper, TIPS, np.zeros(2))
    with pytest.raises(ValueError, match=r"tips \[1\]"):
        optimal_measure_grad(paper, [[0.2, 0.4, -0.2], [2.0, 0.0, 0.0]], np.zeros(2))
