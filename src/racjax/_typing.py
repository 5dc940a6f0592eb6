"""Shape-annotated array types of the public API (jaxtyping).

Dimension names used throughout racjax:

* ``N``: joints of the chain (passive + active), ``m``: passive joints (= vibration modes);
* ``T``: tips of a batch, ``K``: arm angles, ``3``: a world-frame 3-vector.

``Float[Array, "3 N"]`` reads "a float array of shape (3, N)"; under a type checker it is a
``jax.Array``. ``tests/test_shapes.py`` evaluates the annotated kernels with ``jax.eval_shape``
on robots of several sizes and checks every annotated shape.
"""

from __future__ import annotations

from jaxtyping import Array, Bool, Float

#: (N,) joint vector q (rad, or m for prismatic joints), chain order
JointVector = Float[Array, "N"]
#: (3,) world-frame point or vector (m)
Point = Float[Array, "3"]
#: () scalar
Scalar = Float[Array, ""]
#: () bool
Flag = Bool[Array, ""]
#: (3, N) tip Jacobian, m/rad
TipJacobian = Float[Array, "3 N"]
#: (N, N) joint-space matrix (inertia, kg m^2)
JointMatrix = Float[Array, "N N"]
#: (m,) one value per vibration mode
PerMode = Float[Array, "m"]
#: (N + 1, 3) joint origins then the tip, m
StickFigure = Float[Array, "N+1 3"]

__all__ = [
    "Flag",
    "JointMatrix",
    "JointVector",
    "PerMode",
    "Point",
    "Scalar",
    "StickFigure",
    "TipJacobian",
]
