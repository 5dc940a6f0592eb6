"""Shape-annotated array types of the public API (jaxtyping).

Dimension names used throughout racjax:

* ``N``: joints of the chain (passive + active), ``m``: passive joints (= vibration modes);
* ``T``: tips of a batch, ``K``: arm angles, ``3``: a world-frame 3-vector; ``2*N``: the
  state (qd, q - q_d) of eqs. 8-10.

``Float[Array, "3 N"]`` reads "a float array of shape (3, N)"; under a type checker it is a
``jax.Array``. ``tests/test_shapes.py`` evaluates the annotated kernels with ``jax.eval_shape``
on robots of several sizes and checks every annotated shape.
"""

from __future__ import annotations

from jaxtyping import Array, Bool, Complex, Float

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
#: (3, 3) rotation matrix (world from a body frame)
Rotation = Float[Array, "3 3"]
#: () complex scalar (a complex frequency s, rad/s)
ComplexScalar = Complex[Array, ""]
#: (3, 3) complex tip transfer matrix P(s), m/N
TransferMatrix = Complex[Array, "3 3"]
#: (2N, 2N) state matrix A of eq. 8, state x = (qd, q - q_d)
StateMatrix = Float[Array, "2*N 2*N"]
#: (2N, 3) input matrix B of eq. 9
InputMatrix = Float[Array, "2*N 3"]
#: (3, 2N) output matrix C of eq. 10
OutputMatrix = Float[Array, "3 2*N"]

__all__ = [
    "ComplexScalar",
    "Flag",
    "InputMatrix",
    "JointMatrix",
    "JointVector",
    "OutputMatrix",
    "PerMode",
    "Point",
    "Rotation",
    "Scalar",
    "StateMatrix",
    "StickFigure",
    "TipJacobian",
    "TransferMatrix",
]
