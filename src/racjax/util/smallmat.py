"""Small dense linear algebra unrolled into scalar jnp arithmetic: no LAPACK custom calls.

Why: ``jnp.linalg`` lowers to LAPACK (CPU) or cuSOLVER (GPU) custom calls. Under ``jax.vmap``
jaxlib's CPU backend runs a batch of them through its ParallelBatchMap, which was seen to
deadlock (0 % CPU forever) in ``jax.vmap(jax.grad(racjax.rac_measure))``; and for 2 x 2 to
8 x 8 matrices a batched custom call is slower than fused element-wise code anyway. Every
routine here is a fixed sequence of +, *, /, sqrt and ``jnp.where`` on the matrix entries,
unrolled by Python loops over the (static) size, so XLA fuses it and ``jax.grad`` /
``jax.vmap`` differentiate and batch it like any other arithmetic.

Matrices are nested Python lists ("rows"): ``A[i][j]`` is an array (any shape, the same for all
entries: a scalar per configuration under ``vmap``, or a (B,) batch in the structure-of-arrays
fast kernel) or a Python float. :func:`rows` and :func:`from_rows` convert from and to
``(..., n, k)`` arrays. Sizes are meant to be small (n <= ~10): the traced program grows
like n^3.

NaN safety: where a formula divides by a quantity that can vanish (a rotation of a Jacobi
sweep on an already diagonal pair, a double eigenvalue) the denominator is replaced by 1 inside
a ``jnp.where`` whose other branch is taken there, and square roots of zero are avoided
(:func:`safe_sqrt`), so that reverse-mode gradients stay finite (the derivative of sqrt at 0
is infinite and 0 * inf = NaN would leak through the discarded branch).
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

#: cyclic Jacobi sweeps of :func:`jacobi_eigh` and :func:`jacobi_singular_values`. Jacobi
#: converges quadratically once the off-diagonal part is small; for the 3 x 3 and m x m
#: problems here 5 sweeps reach full float64 accuracy on random matrices (checked in
#: tests/test_lapack_free.py against numpy.linalg with margin: 8).
JACOBI_SWEEPS = 8


def rows(A: jax.Array) -> list[list[jax.Array]]:
    """(..., n, k) array -> n x k nested list of (...) arrays."""
    return [[A[..., i, j] for j in range(A.shape[-1])] for i in range(A.shape[-2])]


def from_rows(R) -> jax.Array:
    """n x k nested list of equally shaped arrays -> (..., n, k) array."""
    return jnp.stack([jnp.stack([jnp.asarray(x) for x in row], -1) for row in R], -2)


def safe_sqrt(x: jax.Array) -> jax.Array:
    """sqrt(x) for x >= 0 with a finite gradient at x = 0 (the gradient there is 0)."""
    positive = x > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, x, 1.0)), 0.0)


# -- LDL^T of a symmetric positive definite matrix -------------------------------------------
def ldl(M) -> tuple[list, list]:
    """LDL^T factorisation of a symmetric n x n ``M`` (rows; only the lower triangle is read).

    Returns (L, D): L unit lower triangular as rows (``L[i][j]`` for j < i; the unit diagonal
    and the upper triangle are not stored, ``None``), D the n pivots. No pivoting and no square
    root: for a symmetric positive definite M every pivot is positive and
    ``min(D) >= lambda_min(M)``; a non-positive or NaN pivot means M is not (numerically)
    positive definite. ``L D^1/2`` is the Cholesky factor.
    """
    n = len(M)
    L: list[list[Any]] = [[None] * n for _ in range(n)]
    D: list[Any] = [None] * n
    for j in range(n):
        D[j] = M[j][j] - sum(L[j][p] * L[j][p] * D[p] for p in range(j))
        for i in range(j + 1, n):
            L[i][j] = (M[i][j] - sum(L[i][p] * L[j][p] * D[p] for p in range(j))) / D[j]
    return L, D


def unit_lower_solve(L, B) -> list:
    """Y = L^-1 B by forward substitution: L unit lower triangular rows (as from :func:`ldl`),
    B an n x k nested list; returns n x k rows."""
    n, k = len(L), len(B[0])
    Y: list[list[Any]] = [[None] * k for _ in range(n)]
    for c in range(k):
        for i in range(n):
            Y[i][c] = B[i][c] - sum(L[i][p] * Y[p][c] for p in range(i))
    return Y


def ldl_solve(L, D, B) -> list:
    """X = M^-1 B for M = L D L^T (:func:`ldl`): forward, diagonal and backward substitution.
    B, X: n x k nested lists."""
    n, k = len(L), len(B[0])
    X: list[list[Any]] = [[None] * k for _ in range(n)]
    for c in range(k):
        y: list[Any] = [None] * n
        for i in range(n):
            y[i] = B[i][c] - sum(L[i][p] * y[p] for p in range(i))
        z = [y[i] / D[i] for i in range(n)]
        for i in reversed(range(n)):
            z[i] = z[i] - sum(L[p][i] * z[p] for p in range(i + 1, n))
        for i in range(n):
            X[i][c] = z[i]
    return X


def spd_solve(A: jax.Array, b: jax.Array) -> jax.Array:
    """x (n,) with A x = b for a small symmetric positive-definite A (n, n) and b (n,): the
    unrolled :func:`ldl` and :func:`ldl_solve` (no LAPACK call)."""
    n = A.shape[0]
    L, D = ldl(rows(A))
    x = ldl_solve(L, D, [[b[i]] for i in range(n)])
    return jnp.stack([x[i][0] for i in range(n)])


# -- symmetric eigenproblems -------------------------------------------------------------------
def eigh2(p, r, q):
    """Eigen-decomposition of the symmetric [[p, r], [r, q]] without LAPACK or trigonometry.

    Returns ([mu_hi, mu_lo], [u_hi, u_lo]) with unit eigenvectors u = (u_0, u_1); the
    eigenvector of mu_hi is taken from the better conditioned of (mu_hi - q, r) and
    (r, mu_hi - p); a (numerically) double eigenvalue gets the coordinate axes.
    """
    half = 0.5 * (p - q)
    dlt = safe_sqrt(half * half + r * r)  # safe: a double eigenvalue keeps finite gradients
    mean = 0.5 * (p + q)
    mu_hi = mean + dlt
    mu_lo = jnp.where(mu_hi != 0, (p * q - r * r) / jnp.where(mu_hi != 0, mu_hi, 1.0), mean - dlt)
    first = half >= 0
    x = jnp.where(first, half + dlt, r)
    y = jnp.where(first, r, dlt - half)
    norm = safe_sqrt(x * x + y * y)
    degenerate = norm <= 1e-300
    inv = 1.0 / jnp.where(degenerate, 1.0, norm)
    x = jnp.where(degenerate, 1.0, x * inv)
    y = jnp.where(degenerate, 0.0, y * inv)
    return [mu_hi, mu_lo], [(x, y), (-y, x)]


def _rotation(app, aqq, apq):
    """(c, s) of the Jacobi rotation that annihilates apq of [[app, apq], [apq, aqq]].

    t = tan(theta) = sign(d) 2 apq / (|d| + sqrt(d^2 + 4 apq^2)), d = aqq - app (Golub & Van
    Loan, Algorithm 8.5.1, written without dividing by apq): |t| <= 1, and t = 0 (no rotation)
    for an already diagonal pair, also when d = 0 (the denominator is then guarded).
    """
    d = aqq - app
    sgn = jnp.where(d >= 0, 1.0, -1.0)
    den = jnp.abs(d) + safe_sqrt(d * d + 4.0 * apq * apq)
    t = sgn * 2.0 * apq / jnp.where(den > 0, den, 1.0)
    c = 1.0 / jnp.sqrt(1.0 + t * t)
    return c, t * c, t


def jacobi_eigh(A: jax.Array, sweeps: int = JACOBI_SWEEPS, vectors: bool = True):
    """Eigenvalues (ascending) and eigenvectors of symmetric (..., n, n) arrays by cyclic
    Jacobi rotations: a fixed number of sweeps (``lax.scan``; differentiable, batchable, no
    data-dependent loop), each applying the n (n - 1) / 2 rotations of :func:`_rotation` as
    small matrix products ``A <- J^T A J``, ``V <- V J``.

    Returns (lam (..., n) ascending, V (..., n, n) with unit eigenvectors as columns, or None
    when ``vectors`` is False). Accuracy ~eps * max |lam| in each eigenvalue, as LAPACK's
    syevd. Gradients are those of the converged rotations; like any eigen-solver's they are
    ill-conditioned at (near) double eigenvalues. (Matrix products rather than the same
    rotations written entry by entry: XLA compiles the entry-wise form of the eigenvectors,
    differentiated, in minutes instead of seconds.)
    """
    n = A.shape[-1]
    A = 0.5 * (A + jnp.swapaxes(A, -1, -2))
    # Work on A / max|A_ij| (squares of tiny or huge entries neither underflow nor overflow in
    # the rotations) and scale the eigenvalues back.
    scale = jnp.max(jnp.abs(A), axis=(-1, -2))
    scale = jnp.where(scale == 0, 1.0, scale)
    A = A / scale[..., None, None]
    eye = jnp.eye(n, dtype=A.dtype)
    V = jnp.broadcast_to(eye, A.shape)
    pairs = [(p, q) for p in range(n - 1) for q in range(p + 1, n)]
    diag, skew = {}, {}
    for p, q in pairs:
        diag[p, q] = jnp.asarray(np.diag([float(i in (p, q)) for i in range(n)]), A.dtype)
        k = np.zeros((n, n))
        k[p, q], k[q, p] = 1.0, -1.0
        skew[p, q] = jnp.asarray(k, A.dtype)

    def sweep(carry, _):
        A, V = carry
        for p, q in pairs:
            c, s, _t = _rotation(A[..., p, p], A[..., q, q], A[..., p, q])
            J = eye + (c - 1.0)[..., None, None] * diag[p, q] + s[..., None, None] * skew[p, q]
            A = jnp.swapaxes(J, -1, -2) @ A @ J
            if vectors:
                V = V @ J
        return (A, V), None

    (A, V), _ = jax.lax.scan(sweep, (A, V), None, length=sweeps)
    lam = jnp.diagonal(A, axis1=-2, axis2=-1)
    order = jnp.argsort(lam, axis=-1)
    lam = jnp.take_along_axis(lam, order, axis=-1) * scale[..., None]
    if not vectors:
        return lam, None
    return lam, jnp.take_along_axis(V, order[..., None, :], axis=-1)


def eigvalsh(A: jax.Array, sweeps: int = JACOBI_SWEEPS) -> jax.Array:
    """Eigenvalues (..., n) ascending of symmetric arrays (..., n, n): a LAPACK-free
    ``jnp.linalg.eigvalsh`` for small n (:func:`jacobi_eigh`)."""
    return jacobi_eigh(A, sweeps, vectors=False)[0]


def _max_abs(entries) -> jax.Array:
    """max |x| over a list of arrays (elementwise), 1 where that is 0 (NaN stays NaN)."""
    m = functools.reduce(jnp.maximum, [jnp.abs(jnp.asarray(x)) for x in entries])
    return jnp.where(m == 0, 1.0, m)


def jacobi_singular_values(cols, sweeps: int = JACOBI_SWEEPS) -> jax.Array:
    """Singular values (..., k), ascending, of the matrix whose k columns are ``cols`` (each a
    list of n entries) by one-sided (Hestenes) Jacobi: rotate pairs of columns until
    orthogonal; the singular values are then the column norms. Each singular value is accurate to
    ~eps * sigma_max, as from an SVD (LAPACK gesdd); the square roots of the eigenvalues of
    the Gram matrix would only be accurate to ~sqrt(eps) * sigma_max, which hides the ratio
    sigma_min / sigma_max below ~1e-8 (float64), ~3e-4 (float32) that the rank tests of
    :func:`racjax.rac.modal.singularity_flag` must resolve.
    """
    scale = _max_abs([x for col in cols for x in col])  # as in jacobi_eigh
    cols = [[x / scale for x in col] for col in cols]
    k = len(cols)
    dot = lambda x, y: sum(a * b for a, b in zip(x, y))
    for _ in range(sweeps):
        for p in range(k - 1):
            for q in range(p + 1, k):
                c, s, _t = _rotation(
                    dot(cols[p], cols[p]), dot(cols[q], cols[q]), dot(cols[p], cols[q])
                )
                yp, yq = cols[p], cols[q]
                cols[p] = [c * a - s * b for a, b in zip(yp, yq)]
                cols[q] = [s * a + c * b for a, b in zip(yp, yq)]
    return jnp.sort(
        jnp.stack([safe_sqrt(jnp.asarray(dot(col, col))) * scale for col in cols], -1), axis=-1
    )
