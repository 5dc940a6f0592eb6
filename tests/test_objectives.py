"""Mode-priority objectives (m > 1) behave as documented in racjax.rac.objectives."""

import numpy as np
import pytest

from racjax.rac.objectives import Objective, as_objective, select, ties

# Candidates (P = 4, m = 2): w_1 is the lowest-frequency mode.
W = np.array(
    [
        [-1.0e-3, -5.0e-1],  # best w_1 by a hair
        [-1.0e-3 - 1e-12, -1.0e-2],  # w_1 within tol of the best, much better w_2
        [-2.0e-2, -1.0e-4],  # best w_2, poor w_1
        [-5.0e-3, -5.0e-3],
    ]
)  # best minimum over modes


def test_lexicographic_is_default_and_uses_tolerance():
    assert as_objective(None) == Objective("lexicographic")
    # Within tol on w_1, the tie is broken by w_2 (lowest frequency first).
    assert int(select(Objective(tol=1e-9), W)) == 1
    # With tol = 0 the highest w_1 wins outright.
    assert int(select(Objective(tol=0.0), W)) == 0
    # Primary scalar ascended by the optimisers: w_1.
    np.testing.assert_array_equal(np.asarray(Objective().primary(W)), W[:, 0])


def test_weighted_and_min():
    assert int(select(Objective("weighted"), W)) == 3  # sum: -1e-2 beats -1.1e-2 and others
    assert int(select(Objective("weighted", weights=(0.0, 1.0)), W)) == 2
    assert int(select(Objective("weighted", weights=(1.0, 0.0)), W)) == 0
    assert int(select(Objective("min"), W)) == 3
    np.testing.assert_allclose(np.asarray(Objective("min").primary(W)), W.min(axis=1))
    np.testing.assert_allclose(
        np.asarray(Objective("weighted", weights=(2.0, 1.0)).primary(W)), 2 * W[:, 0] + W[:, 1]
    )


def test_nan_and_validity_rank_last():
    w = W.copy()
    w[1, 1] = np.nan
    assert int(select(Objective(), w)) == 0
    valid = np.array([False, True, True, True])
    assert int(select(Objective(), W, valid)) == 1
    assert int(select(Objective("min"), W, valid)) == 3


def test_batched_select_and_ties():
    Wb = np.stack([W, W[::-1]])
    np.testing.assert_array_equal(np.asarray(select(Objective(), Wb)), [1, 2])
    assert bool(ties(Objective(), W[0], W[0] + 1e-13, tol=1e-12))
    assert not bool(ties(Objective(), W[0], W[1], tol=1e-12))
    assert bool(ties(Objective("min"), W[0], W[1], tol=1.0))


def test_bad_objectives():
    with pytest.raises(ValueError, match="kind"):
        Objective("max")
    with pytest.raises(ValueError, match="tol"):
        Objective(tol=-1.0)
    with pytest.raises(ValueError, match="length"):
        Objective("weighted", weights=(1.0, 2.0, 3.0)).primary(W)
    with pytest.raises(ValueError, match="objective"):
        as_objective(3)
