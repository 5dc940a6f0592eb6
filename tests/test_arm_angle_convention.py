"""The one arm-angle convention: wrap_arm_angle into [0, 2 pi), angle_difference into
[-pi, pi], both on NumPy and JAX (jit) arrays; arm_angle_of reports in [0, 2 pi)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

import racjax
from racjax.ik.arm_angle import ARM_ANGLE_CONVENTION, angle_difference, wrap_arm_angle
from racjax.maps import lookup, mapfile

TWO_PI = 2 * np.pi


def test_wrap_arm_angle_numpy_and_jax():
    x = np.array([-7.0, -np.pi, -1e-18, 0.0, 1.0, np.pi, TWO_PI - 1e-15, TWO_PI, 9.5, np.nan])
    for got in (wrap_arm_angle(x), np.asarray(jax.jit(wrap_arm_angle)(jnp.asarray(x)))):
        ok = np.isfinite(x)
        assert np.all((got[ok] >= 0) & (got[ok] < TWO_PI)) and np.isnan(got[-1])
        # the same point of the circle
        np.testing.assert_allclose(np.cos(got[ok]), np.cos(x[ok]), atol=1e-15)
        np.testing.assert_allclose(np.sin(got[ok]), np.sin(x[ok]), atol=1e-15)
        assert got[2] == 0.0 and got[7] == 0.0  # a tiny negative angle and 2 pi are 0
    inside = np.array([0.0, 1e-300, 0.5, np.pi, 6.0, TWO_PI - 1e-15])
    np.testing.assert_array_equal(wrap_arm_angle(inside), inside)  # bit for bit


def test_angle_difference_is_signed_and_short():
    a = np.array([0.1, TWO_PI - 0.1, 3.0, -3.0])
    b = np.array([TWO_PI - 0.1, 0.1, -3.0, 3.0])
    d = angle_difference(a - b)
    np.testing.assert_allclose(d, [0.2, -0.2, 6.0 - TWO_PI, TWO_PI - 6.0], atol=1e-14)
    small = np.array([1e-12, -0.5, 3.0])
    np.testing.assert_array_equal(angle_difference(small), small)
    np.testing.assert_array_equal(np.asarray(angle_difference(jnp.asarray(small))), small)


def test_one_convention_string_and_arm_angle_of(paper):
    assert mapfile.ARM_ANGLE_CONVENTION is ARM_ANGLE_CONVENTION
    assert lookup.ARM_ANGLE_CONVENTION is ARM_ANGLE_CONVENTION
    assert "[0, 2 pi)" in ARM_ANGLE_CONVENTION
    tip = jnp.array([0.2, 0.4, -0.2])
    psis = jnp.array([-3.0, -0.5, 0.25, 4.0, 8.0])
    q = jax.vmap(lambda p: racjax.arm_angle_ik(paper, tip, p)[0])(psis)
    back = np.asarray(jax.vmap(lambda x: racjax.arm_angle_of(paper, x))(q))
    assert np.all((back >= 0) & (back < TWO_PI))
    np.testing.assert_allclose(back, np.mod(np.asarray(psis), TWO_PI), atol=1e-9)
