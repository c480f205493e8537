"""Small dense linear algebra written out in plain `jnp` operations.

A Rosenbrock step solves one small system (7–12 unknowns) per stage with one
factorisation per step. `jax.scipy.linalg.lu_factor`/`lu_solve` lower to LAPACK
custom calls on the CPU, and a loop that contains a custom call is never compiled by
XLA:CPU into a single kernel: every operation of the loop body is then dispatched on
its own, which costs more than the arithmetic. Here the factorisation is unrolled at
trace time, so a time loop built on it stays one kernel; under `vmap` every entry
becomes a vector over the batch.

Without row exchanges (the Rosenbrock steps' fast path) the elimination is written out
over the matrix entries (Doolittle). With partial pivoting it works on whole rows, in a
loop over the columns: per column an `argmax`, a row exchange by masks and a rank-one
update, a few array operations instead of the cubic number of scalar selects that
exchanging entries one by one would take, traced once for all columns, so the pivoted
fallback adds little to a program's size and compile time.
The solves apply the row exchanges as one gather by the permutation.

`lu_factor` and `lu_solve` follow the meaning of their `jax.scipy.linalg` namesakes:
`lu_solve(lu_factor(A), b)` solves $A x = b$.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp


class LU(NamedTuple):
    """The factors of a row-permuted matrix $P A = L U$, held entry by entry.

    `a[i][j]` holds $L_{ij}$ below the diagonal (unit diagonal implied) and $U_{ij}$
    on and above it; `inv_diag[k]` is $1/U_{kk}$; `order` is $P$ as indices (row `i`
    of $P A$ is row `order[i]` of $A$) and `inverse` its inverse permutation, both
    `None` where no rows were exchanged.
    """

    a: list
    inv_diag: list
    order: jax.Array | None
    inverse: jax.Array | None


def lu_factor(A, pivot: bool = True) -> LU:
    """LU factorisation with partial pivoting of a small square matrix `A` (shape
    `(n, n)`, `n` static). With `pivot=False` no rows are exchanged."""
    n = A.shape[0]
    if A.shape != (n, n):
        raise ValueError(f"lu_factor needs a square matrix, got shape {A.shape}")
    if pivot:
        return _pivoted_factors(A)
    a = [[A[i, j] for j in range(n)] for i in range(n)]
    inv_diag = [None] * n
    for k in range(n):
        inv_diag[k] = 1.0 / a[k][k]
        for i in range(k + 1, n):
            factor = a[i][k] * inv_diag[k]
            a[i][k] = factor
            for j in range(k + 1, n):
                a[i][j] = a[i][j] - factor * a[k][j]
    return LU(a, inv_diag, None, None)


def _pivoted_factors(A) -> LU:
    """Partial pivoting on whole rows, in one `lax.fori_loop` over the columns: column
    `k`'s pivot row `p` (the first largest |a_ik| for i >= k) is exchanged with row `k`
    by masks, then the rows below are eliminated by one rank-one update. The loop's body
    is traced and compiled once, not once per column: under `vmap` both branches of the
    fallback's `lax.cond` run, so its size counts in every batched program."""
    n = A.shape[0]
    rows = jnp.arange(n)

    def column(k, carry):
        A, order = carry  # row i of the permuted matrix is row order[i] of A
        p = jnp.argmax(jnp.where(rows >= k, jnp.abs(A[:, k]), -1.0))
        at_k, at_p = rows == k, rows == p
        row_p = jnp.sum(jnp.where(at_p[:, None], A, 0.0), axis=0)  # p differs across a batch: no gather
        A = jnp.where(at_k[:, None], row_p, jnp.where(at_p[:, None], A[k], A))
        order = jnp.where(at_k, jnp.sum(jnp.where(at_p, order, 0)), jnp.where(at_p, order[k], order))
        after = rows > k  # the rows below the pivot, and the columns right of it
        factors = jnp.where(after, A[:, k] / A[k, k], 0.0)
        A = A - factors[:, None] * jnp.where(after, A[k], 0.0)[None, :]
        A = jnp.where(at_k[None, :] & after[:, None], factors[:, None], A)
        return A, order

    A, order = jax.lax.fori_loop(0, n, column, (A, rows))
    a = [[A[i, j] for j in range(n)] for i in range(n)]
    inverse = jnp.sum(jnp.where(order[None, :] == rows[:, None], rows[None, :], 0), axis=1)
    return LU(a, [1.0 / a[k][k] for k in range(n)], order, inverse)


def with_no_swaps(lu: LU) -> LU:
    """An unpivoted factorisation in the layout of a pivoted one (the identity
    permutation), so that the two can be the branches of one `lax.cond`."""
    rows = jnp.arange(len(lu.inv_diag))
    return LU(lu.a, lu.inv_diag, rows, rows)


def select_factors(use_first, first: LU, second) -> LU:
    """`first` where `use_first`, else the factors `second()` computes: a `lax.cond`, so
    that `second` runs only when needed. Both have the layout of a pivoted factorisation
    (a permutation)."""
    return LU(*jax.lax.cond(use_first, lambda: tuple(first), lambda: tuple(second())))


def _permuted(order, b):
    return b if order is None else b[order]


def lu_solve(lu: LU, b):
    """Solve $A x = b$ for a vector `b` of shape `(n,)` with the factors of `lu_factor`."""
    n = len(lu.inv_diag)
    b = _permuted(lu.order, b)
    y = [b[i] for i in range(n)]
    for i in range(n):
        for j in range(i):
            y[i] = y[i] - lu.a[i][j] * y[j]
    x = [None] * n
    for i in reversed(range(n)):
        s = y[i]
        for j in range(i + 1, n):
            s = s - lu.a[i][j] * x[j]
        x[i] = s * lu.inv_diag[i]
    return jnp.stack(x)


def lu_solve_transpose(lu: LU, b):
    """Solve $A^T x = b$ with the factors of $A$ from `lu_factor`."""
    n = len(lu.inv_diag)
    # A^T = U^T L^T P: solve U^T w = b, then L^T v = w, then x = P^T v
    w = [None] * n
    for i in range(n):
        s = b[i]
        for j in range(i):
            s = s - lu.a[j][i] * w[j]
        w[i] = s * lu.inv_diag[i]
    v = [None] * n
    for i in reversed(range(n)):
        s = w[i]
        for j in range(i + 1, n):
            s = s - lu.a[j][i] * v[j]
        v[i] = s
    return _permuted(lu.inverse, jnp.stack(v))


def _matvec(A, x):
    # a reduction over whole rows, not a dot (which would leave the loop's kernel) and not
    # a written-out sum: `custom_linear_solve` traces this for every solve, though only
    # the derivatives evaluate it
    return jnp.sum(A * x[None, :], axis=1)


def growth(lu: LU, A):
    """$\\max|L| \\max|U| / \\max|A|$: the factor by which the elimination can have
    amplified the rounding errors of `A` (Wilkinson's growth factor, with the
    multipliers). Partial pivoting keeps it below $2^{n-1}$; without pivoting it is
    unbounded and must be checked."""
    n = len(lu.inv_diag)
    big_l = max_entry([jnp.abs(lu.a[i][j]) for i in range(n) for j in range(i)] or [jnp.zeros((), A.dtype)])
    big_u = max_entry([jnp.abs(lu.a[i][j]) for i in range(n) for j in range(i, n)])
    big_a = jnp.max(jnp.abs(A))
    return jnp.maximum(big_l, 1.0) * big_u / big_a


def max_entry(values):
    """The largest of a list of scalars, as a chain of elementwise maxima."""
    out = values[0]
    for v in values[1:]:
        out = jnp.maximum(out, v)
    return out


def linear_solver(A, pivot: bool = True, lu: LU | None = None):
    """`solve(b)` $= A^{-1} b$ for repeated right-hand sides, differentiable in `A` and `b`.

    The factorisation is computed once, outside the derivative; derivatives go through
    `jax.lax.custom_linear_solve` ($\\delta x = A^{-1}(\\delta b - \\delta A\\,x)$, the
    transpose solve for reverse mode), so a tangent costs a matrix-vector product and one
    more pair of triangular solves with the same factors, not a differentiated
    elimination. `lu`: the factors of `A` when they are already at hand.
    """
    if lu is None:
        lu = lu_factor(jax.lax.stop_gradient(A), pivot)

    def solve(b):
        return jax.lax.custom_linear_solve(
            lambda x: _matvec(A, x), b, lambda _, r: lu_solve(lu, r),
            transpose_solve=lambda _, r: lu_solve_transpose(lu, r))

    return solve
