"""Argument checks of the batched API: one rule per kind of argument, shared by
:func:`racjax.measure_on_grid` and :func:`racjax.best_arm_angle`.

Each check returns the argument in the form the kernels take or raises one ``ValueError`` that
names the argument and the value, before anything is compiled: a wrong shape is never
reshaped into something else, a count is an integer in range, a tolerance a finite positive
number. Non-finite tips and arm angles are not errors (the kernels return ``valid`` False
there).
"""

from __future__ import annotations

import math
import numbers
from typing import SupportsFloat, cast

import numpy as np
from numpy.typing import ArrayLike, DTypeLike


def tip_array(tips: ArrayLike, dtype: DTypeLike, name: str = "tips") -> np.ndarray:
    """(T, 3) array of ``dtype`` from tips (T, 3) m, or (3,) for one tip (then T = 1).

    Anything else ((3, T), (2, 6), (T, 3, 1), a scalar) is refused, not reshaped.
    """
    try:
        array = np.asarray(tips, dtype=dtype)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be numbers of shape (T, 3) or (3,)") from None
    if array.shape == (3,):
        return array[None, :]
    if array.ndim != 2 or array.shape[1] != 3:
        raise ValueError(f"{name} must have shape (T, 3) or (3,), got {array.shape}")
    return array


def arm_angle_array(arm_angles: ArrayLike, name: str = "arm_angles") -> np.ndarray:
    """(K,) float64 array from arm angles (K,) rad, or a scalar for one angle (then K = 1)."""
    try:
        array = np.asarray(arm_angles, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be numbers of shape (K,) or ()") from None
    if array.ndim > 1:
        raise ValueError(f"{name} must have shape (K,) or (), got {array.shape}")
    return array.reshape(-1)


def count(value: object, name: str, minimum: int) -> int:
    """``value`` as an int >= ``minimum`` (an integer type: 2.0, 2.5 and True are refused)."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    if value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value}")
    return int(value)


def tolerance(value: object, name: str, *, zero_ok: bool = False) -> float:
    """``value`` as a finite float > 0 (>= 0 with ``zero_ok``)."""
    bound = ">= 0" if zero_ok else "> 0"
    try:
        if isinstance(value, (str, bytes, bool)):
            raise TypeError
        number = float(cast(SupportsFloat, value))  # what float() refuses raises TypeError
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a finite number {bound}, got {value!r}") from None
    if not math.isfinite(number) or number < 0 or (number == 0 and not zero_ok):
        raise ValueError(f"{name} must be a finite number {bound}, got {value!r}")
    return number
