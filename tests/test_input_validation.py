"""What the Python API and the URDF reader refuse, and how (issue 21): one clear ValueError
naming the argument or element, never a silent reshape, leniency or NaN result marked valid.

The URDF number parser is checked against a regular expression of the XML Schema xs:double
grammar written here (ASCII digits only), by hypothesis; the argument checks of
measure_on_grid / best_arm_angle run before anything is compiled; the IK kernels against
non-finite inputs.
"""

from __future__ import annotations

import math
import re
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import racjax
from racjax.batch.arguments import arm_angle_array, count, tip_array, tolerance
from racjax.ik import general as gik
from racjax.model.tree import parse_numbers

# -- URDF numbers ------------------------------------------------------------------------------
#: xs:double of a finite number (XML Schema 1.0 part 2, 3.2.5), written out independently
DECIMAL = r"[+-]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][+-]?[0-9]+)?"
#: one number with optional XML whitespace around it (attribute values are whitespace-collapsed)
ONE_NUMBER = re.compile(rf"[ \t\r\n]*({DECIMAL})[ \t\r\n]*", re.ASCII)


def oracle_one(text: str) -> float | None:
    """The value of ``text`` as one finite xs:double, or None when it is not one."""
    match = ONE_NUMBER.fullmatch(text)
    if match is None:
        return None
    value = float(match.group(1))
    return value if math.isfinite(value) else None


@pytest.mark.parametrize(
    "text, values",
    [
        ("1", [1.0]),
        ("+1.5", [1.5]),
        ("-.5", [-0.5]),
        ("5.", [5.0]),
        ("1e-3", [1e-3]),
        ("-2.5E+2", [-250.0]),
        ("007", [7.0]),
        (" 1\t2\n3\r ", [1.0, 2.0, 3.0]),
    ],
)
def test_xml_numbers_read(text, values):
    got = parse_numbers(text, len(values), "x")
    assert got.dtype == np.float64
    np.testing.assert_array_equal(got, values)


@pytest.mark.parametrize(
    "text",
    # Python's float() reads the first eight (as 10, 3, 1, 1, inf, nan, inf, inf)
    [
        "1_0",
        "٣",
        "１",
        "1\u00a0",
        "inf",
        "nan",
        "Infinity",
        "+inf",
        "0x10",
        "1e",
        ".",
        "+",
        "1.2.3",
        "1,5",
        "e3",
    ],
)
def test_python_float_leniencies_refused(text):
    with pytest.raises(ValueError, match=r"^mass: '.*' in '.*' is not a number \(URDF numbers"):
        parse_numbers(text, 1, "mass")


@pytest.mark.parametrize("text", ["INF", "-INF", "+INF", "NaN", "1e400", "-1e309"])
def test_xml_special_values_and_overflow_are_not_finite(text):
    # INF / NaN are xs:double spellings, but no URDF number may be infinite or NaN
    with pytest.raises(ValueError, match=r"^mass: expected 1 finite numbers"):
        parse_numbers(text, 1, "mass")


def test_number_count_and_non_ascii_space():
    with pytest.raises(ValueError, match=r"xyz: expected 3 numbers, got 2 in '1 2'"):
        parse_numbers("1 2", 3, "xyz")
    # U+2003 (em space) is not XML whitespace: "1\u20032" is one malformed token, not two numbers
    with pytest.raises(ValueError, match="is not a number"):
        parse_numbers("0 1\u20032", 3, "xyz")


ALPHABET = "0123456789+-.eE _\t\n\u00a0٣１infINFNaxX,"


@settings(max_examples=600, deadline=None)
@given(st.text(alphabet=ALPHABET, max_size=10))
def test_parser_accepts_exactly_the_grammar(text):
    expected = oracle_one(text)
    if expected is None:
        with pytest.raises(ValueError):
            parse_numbers(text, 1, "v")
    else:
        assert parse_numbers(text, 1, "v")[0] == expected


@settings(max_examples=150, deadline=None)
@given(
    st.lists(st.from_regex(re.compile(DECIMAL, re.ASCII), fullmatch=True), min_size=1, max_size=4)
)
def test_parser_reads_every_grammar_number(tokens):
    values = [float(t) for t in tokens]
    text = " ".join(tokens)
    if all(math.isfinite(v) for v in values):
        np.testing.assert_array_equal(parse_numbers(text, len(tokens), "v"), values)
    else:
        with pytest.raises(ValueError, match="finite"):
            parse_numbers(text, len(tokens), "v")


# -- measure_on_grid / best_arm_angle arguments ------------------------------------------------
def test_tip_array_shapes():
    np.testing.assert_array_equal(tip_array([1, 2, 3], np.float64), [[1.0, 2.0, 3.0]])
    assert tip_array(np.zeros((0, 3)), np.float64).shape == (0, 3)
    assert tip_array(np.zeros((3, 3)), np.float32).dtype == np.float32
    for shape in [(3, 5), (2, 6), (6,), (5, 3, 1), (), (1, 1, 3)]:
        with pytest.raises(ValueError, match=r"^tips must have shape \(T, 3\) or \(3,\), got"):
            tip_array(np.zeros(shape), np.float64)
    with pytest.raises(ValueError, match=r"^tips must be numbers"):
        tip_array([[1, 2, "x"]], np.float64)
    np.testing.assert_array_equal(arm_angle_array(0.5), [0.5])
    with pytest.raises(
        ValueError, match=r"^arm_angles must have shape \(K,\) or \(\), got \(2, 3\)"
    ):
        arm_angle_array(np.zeros((2, 3)))


@pytest.mark.parametrize("value", [0, -5, 2.5, 2.0, True, "8", None])
def test_count_refuses(value):
    with pytest.raises(ValueError, match=r"^chunk must be"):
        count(value, "chunk", 1)


@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf, 0.0, -1e-3, "1e-9", None, True])
def test_tolerance_refuses(value):
    with pytest.raises(ValueError, match=r"^xtol must be a finite number > 0"):
        tolerance(value, "xtol")


def test_counts_and_tolerances_pass_through():
    assert count(np.int64(8), "chunk", 1) == 8 and type(count(np.int64(8), "chunk", 1)) is int
    assert count(0, "fast_iter", 0) == 0
    assert tolerance(np.float32(1e-3), "xtol") == pytest.approx(1e-3)
    assert tolerance(0, "tie_tol", zero_ok=True) == 0.0


@pytest.mark.parametrize(
    "tips, match",
    [
        (np.zeros((3, 5)), r"tips must have shape \(T, 3\) or \(3,\), got \(3, 5\)"),
        (np.zeros((2, 6)), r"got \(2, 6\)"),
    ],
)
def test_measure_on_grid_refuses_transposed_tips(paper, tips, match):
    # both were reshaped into (5, 3) / (4, 3) tips before: wrong measures, no error
    with pytest.raises(ValueError, match=match):
        racjax.measure_on_grid(paper, tips, [0.1, 0.2])


@pytest.mark.parametrize("chunk", [0, -5, 2.5])
def test_measure_on_grid_refuses_bad_chunk(paper, chunk):
    with pytest.raises(ValueError, match=r"^chunk must be"):
        racjax.measure_on_grid(paper, np.zeros((4, 3)), [0.1], chunk=chunk)


def test_measure_on_grid_refuses_matrix_of_arm_angles(paper):
    with pytest.raises(ValueError, match=r"arm_angles must have shape \(K,\) or \(\)"):
        racjax.measure_on_grid(paper, np.zeros((4, 3)), np.zeros((2, 3)))


@pytest.mark.parametrize(
    "option, match",
    [
        ({"chunk": 0}, "^chunk must be >= 1, got 0"),
        ({"chunk": -5}, "^chunk must be >= 1, got -5"),
        ({"chunk": 64.0}, "^chunk must be an integer >= 1"),
        ({"xtol": np.nan}, "^xtol must be a finite number > 0, got nan"),
        ({"xtol": np.inf}, "^xtol must be a finite number > 0"),
        ({"xtol": 0.0}, "^xtol must be a finite number > 0"),
        ({"xtol": -1e-9}, "^xtol must be a finite number > 0"),
        ({"tie_tol": np.nan}, "^tie_tol must be a finite number >= 0"),
        ({"num_bracket": 2}, "^num_bracket must be >= 3"),
        ({"num_bracket": 24.5}, "^num_bracket must be an integer"),
        ({"num_peaks": 0}, "^num_peaks must be >= 1"),
        ({"num_troughs": 0}, "^num_troughs must be >= 1"),
        ({"fast_iter": -1}, "^fast_iter must be >= 0"),
        ({"max_iter": -1}, "^max_iter must be >= 0"),
        ({"num_boundaries": -1}, "^num_boundaries must be >= 0"),
    ],
)
def test_best_arm_angle_refuses_bad_options_before_any_work(paper, option, match):
    start = time.perf_counter()
    with pytest.raises(ValueError, match=match):
        racjax.best_arm_angle(paper, np.zeros((4, 3)), **option)
    assert time.perf_counter() - start < 2.0  # xtol=nan ran 60 iterations for 19.6 s before


@pytest.mark.parametrize("shape", [(3, 5), (2, 6), (12,)])
def test_best_arm_angle_refuses_bad_tips(paper, shape):
    with pytest.raises(ValueError, match=r"^tips must have shape \(T, 3\) or \(3,\)"):
        racjax.best_arm_angle(paper, np.zeros(shape))


# -- non-finite inputs of the IK kernels -------------------------------------------------------
TIP = np.array([0.2, 0.4, -0.2])
BAD = [np.nan, np.inf, -np.inf]


def test_arm_angle_ik_invalid_for_non_finite_psi_or_tip(paper):
    psis = jnp.asarray([0.3, *BAD, 0.3, 0.3, 0.3])
    tips = jnp.asarray([TIP, TIP, TIP, TIP, [np.nan, 0.4, -0.2], [0.2, np.inf, -0.2], TIP])
    tips = tips.at[6, 2].set(-np.inf)
    q, valid = jax.jit(jax.vmap(racjax.arm_angle_ik, in_axes=(None, 0, 0)))(paper, tips, psis)
    np.testing.assert_array_equal(valid, [True] + [False] * 6)  # before: True for NaN / inf psi
    assert np.all(np.isfinite(q[0])) and np.all(np.isnan(q[1:]))
    # the finite case is a real solution: forward kinematics returns the tip
    np.testing.assert_allclose(racjax.tip_position(paper, q[0]), TIP, atol=1e-12)


def test_general_ik_not_converged_for_non_finite_psi_or_tip(paper):
    q_exact, ok = racjax.arm_angle_ik(paper, TIP, 0.3)
    assert ok
    active = np.asarray(paper.active_index)
    start = jnp.asarray(np.asarray(q_exact)[active])  # the solution itself: converges at once
    psis = jnp.asarray([0.3, *BAD, 0.3, 0.3])
    tips = jnp.asarray([TIP, TIP, TIP, TIP, [np.nan, 0.4, -0.2], [np.inf, 0.4, -0.2]])
    solve = jax.jit(jax.vmap(lambda t, p: gik.solve(paper, t, p, start, 2)))
    qa, converged = solve(tips, psis)
    np.testing.assert_array_equal(converged, [True] + [False] * 5)
    np.testing.assert_allclose(qa[0], start, atol=1e-9)


@pytest.mark.slow
def test_general_route_grid_invalid_for_non_finite_inputs(paper):
    # the general route's kernel compiles for tens of seconds: slow tier
    tips = np.array([TIP, [np.nan, 0.4, -0.2], [0.2, 0.4, np.inf]])
    res = racjax.measure_on_grid(paper, tips, [0.3, *BAD], method="general")
    expected = np.zeros((3, 4), bool)
    expected[0, 0] = True
    np.testing.assert_array_equal(res.valid, expected)
    assert np.isnan(res.measure[~expected]).all()
    ref = racjax.measure_on_grid(paper, TIP, [0.3], method="generic")
    np.testing.assert_allclose(res.measure[0, 0], ref.measure[0, 0], rtol=1e-9)
