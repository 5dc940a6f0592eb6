"""Scalar algebra on lanes, with constant folding: the arithmetic of the structure-of-arrays
kernels (:mod:`racjax.batch.soa`, the closed-form IK of :mod:`racjax.ik.free_joint`).

A *scalar* is a Python float (a constant known when the kernel is traced) or an array: a lane
vector (C,), one value per configuration of a batch, or a 0-d traced constant. A vector is a
tuple of three scalars and a matrix a tuple of rows, so under ``jax.vmap`` or with lane arrays
every component is a lane vector (batch axis last), which XLA:CPU runs far faster than (B, 3)
arrays with their length-3 reductions. A product with the constant 0, 1 or -1 and a sum with
the constant 0 vanish at trace time ("folded": 0 times anything is 0); the other operations
are the plain ones, in a fixed order (a dot product: x0 y0 + x1 y1 + x2 y2).
"""

from __future__ import annotations

import functools
import math

import jax.numpy as jnp


def const(x) -> bool:
    """x is a constant (a Python float), folded at trace time."""
    return isinstance(x, float)


def mul(a, b):
    """a * b, folded where either is the constant 0, 1 or -1."""
    if const(a):
        if a == 0.0:
            return 0.0
        if a == 1.0:
            return b
        if a == -1.0:
            return neg(b)
        if const(b):
            return a * b
    if const(b):
        if b == 0.0:
            return 0.0
        if b == 1.0:
            return a
        if b == -1.0:
            return -a
    return a * b


def neg(a):
    """-a."""
    return -a


def add(a, b):
    """a + b, folded where either is the constant 0."""
    if const(a) and a == 0.0:
        return b
    if const(b) and b == 0.0:
        return a
    return a + b


def sub(a, b):
    """a - b, folded where either is the constant 0."""
    if const(b) and b == 0.0:
        return a
    if const(a) and a == 0.0:
        return neg(b)
    return a - b


def total(xs):
    """The sum of the scalars xs, left to right."""
    return functools.reduce(add, xs, 0.0)


def dot(x, y):
    """x . y of two vectors (tuples of scalars)."""
    return total([mul(a, b) for a, b in zip(x, y)])


def cross(x, y):
    """x x y of two 3-vectors."""
    return (
        sub(mul(x[1], y[2]), mul(x[2], y[1])),
        sub(mul(x[2], y[0]), mul(x[0], y[2])),
        sub(mul(x[0], y[1]), mul(x[1], y[0])),
    )


def vadd(x, y):
    """x + y, component by component."""
    return tuple(add(a, b) for a, b in zip(x, y))


def vsub(x, y):
    """x - y, component by component."""
    return tuple(sub(a, b) for a, b in zip(x, y))


def vscale(s, x):
    """s x of a scalar s and a vector x."""
    return tuple(mul(s, a) for a in x)


def matvec(A, x):
    """A x of a matrix (tuple of rows) and a vector."""
    return tuple(dot(row, x) for row in A)


def matmul(A, B):
    """A B of two matrices (tuples of rows)."""
    cols = list(zip(*B))
    return tuple(tuple(dot(row, col) for col in cols) for row in A)


def cos(x):
    """cos x (math.cos of a constant)."""
    return math.cos(x) if const(x) else jnp.cos(x)


def sin(x):
    """sin x (math.sin of a constant)."""
    return math.sin(x) if const(x) else jnp.sin(x)
