"""A lean fixed-step stiff integrator for sampled-data runs.

The rig and the sampled closed loop hold the voltage constant between sample instants
(zero-order hold), so the integrator must stop at every sample: a fixed grid aligned
with the samples, `substeps` steps per sample. On such a grid an adaptive solver buys
nothing, and under `vmap` its cost would hinge on the slowest member (SPEC §8).

The methods are L-stable, stiffly accurate Rosenbrock methods (Hairer & Wanner,
*Solving ODEs II*, §IV.7; tableaus as in Sandu et al., Atmos. Environ. 31, 1997):
RODAS3 (4 stages, order 3) and RODAS4 (6 stages, order 4). Per step: one Jacobian by forward mode, one LU factorisation
and one linear solve per stage — no Newton iteration, so the cost per step is fixed,
vmap runs members in lock-step without waiting for a slowest one, and `jax.grad`
through it is the exact derivative of the discrete scheme.

Their orders are checked in `tests/test_integrate.py`; their accuracy on the tube at
the rig's 1 kHz grid against the adaptive `simulate` is in `tests/test_rig.py`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
import numpy as np

from ._linalg import growth, linear_solver, lu_factor, select_factors, with_no_swaps


class Tableau(NamedTuple):
    """Rosenbrock coefficients in the form $G K_i = F(t + \\alpha_i h, Y_i) +
    \\sum_j C_{ij}/h\\, K_j + h\\gamma_i F_t$, $G = 1/(h\\gamma) - J$,
    $Y_i = y + \\sum_j A_{ij} K_j$, $y_1 = y + \\sum_i M_i K_i$."""

    A: np.ndarray
    C: np.ndarray
    M: np.ndarray
    alpha: np.ndarray
    gamma_i: np.ndarray
    gamma: float


def _lower(n, entries):
    out = np.zeros((n, n))
    k = 0
    for i in range(1, n):
        for j in range(i):
            out[i, j] = entries[k]
            k += 1
    return out


TABLEAUS = {
    "rodas3": Tableau(
        A=_lower(4, [0.0, 2.0, 0.0, 2.0, 0.0, 1.0]),
        C=_lower(4, [4.0, 1.0, -1.0, 1.0, -1.0, -8.0 / 3.0]),
        M=np.array([2.0, 0.0, 1.0, 1.0]), alpha=np.array([0.0, 0.0, 1.0, 1.0]),
        gamma_i=np.array([0.5, 1.5, 0.0, 0.0]), gamma=0.5),
    "rodas4": Tableau(
        A=_lower(6, [1.544, 0.9466785280815826, 0.2557011698983284, 3.314825187068521,
                     2.896124015972201, 0.9986419139977817, 1.221224509226641, 6.019134481288629,
                     12.53708332932087, -0.687886036105895, 1.221224509226641, 6.019134481288629,
                     12.53708332932087, -0.687886036105895, 1.0]),
        C=_lower(6, [-5.6688, -2.430093356833875, -0.2063599157091915, -0.1073529058151375,
                     -9.594562251023355, -20.47028614809616, 7.496443313967647, -10.24680431464352,
                     -33.99990352819905, 11.7089089320616, 8.083246795921522, -7.981132988064893,
                     -31.52159432874371, 16.31930543123136, -6.058818238834054]),
        M=np.array([1.221224509226641, 6.019134481288629, 12.53708332932087, -0.687886036105895,
                    1.0, 1.0]),
        alpha=np.array([0.0, 0.386, 0.21, 0.63, 1.0, 1.0]),
        gamma_i=np.array([0.25, -0.1043, 0.1035, -0.0362, 0.0, 0.0]), gamma=0.25),
}


def rosenbrock_step(f: Callable, t, z, h, args, method: str = "rodas4", freeze_jacobian: bool = False,
                    linalg: str = "unrolled"):
    """One Rosenbrock step of $\\dot z = f(t, z, \\text{args})$ from `t` with step `h`.

    With `freeze_jacobian`, derivatives *through* the step treat the Jacobian as a
    constant — in the iteration matrix, in $f_t$, and in the stages, whose tangents
    are taken through the step-start $J$ ($\\delta F_i = J\\,\\delta Y_i +
    \\partial_p F\\,\\delta p$): the values are unchanged (to round-off), and a
    forward-mode tangent becomes a linearly implicit (W-method) discretisation of
    the sensitivity equations that needs no second derivatives of `f` and traces only
    the parameters' path through it. On the tube's closed loop the gradient's bias is
    small and grows as the horizon shortens (`tests/test_tuning.py`); near a
    stationary point it is of the size of the gradient itself, so an optimiser must
    correct it (`jaxdea._tuning._quasi_newton` does so by central differences).
    """
    z1, _, _ = rosenbrock_stages(f, t, z, h, args, TABLEAUS[method], freeze_jacobian, linalg)
    return z1


def _lapack_solver(A):
    lu = jsl.lu_factor(A)
    return lambda b: jsl.lu_solve(lu, b), jnp.asarray(True)


def _pivoted_solver(A):
    return linear_solver(A), jnp.asarray(True)


# the largest growth an unpivoted factorisation may have (its rounding errors then stay
# below about 1e-9 of the matrix's entries, far below the step's own error)
MAX_GROWTH = 1e6


def _unpivoted_factors(A0):
    """The factors of `A0` without row exchanges, and whether their growth is sound."""
    lu = lu_factor(A0, pivot=False)
    rho = growth(lu, A0)
    return lu, jnp.isfinite(rho) & (rho <= MAX_GROWTH)


def _unpivoted_solver(A):
    lu, sound = _unpivoted_factors(jax.lax.stop_gradient(A))
    return linear_solver(A, lu=lu), sound


def _checked_solver(A):
    """Unpivoted, and pivoted instead where the growth check fails (a `lax.cond`: the
    pivoted factorisation runs only then; under `vmap` with a batched matrix both run)."""
    A0 = jax.lax.stop_gradient(A)
    lu, sound = _unpivoted_factors(A0)
    lu = select_factors(sound, with_no_swaps(lu), lambda: lu_factor(A0, pivot=True))
    return linear_solver(A, lu=lu), jnp.asarray(True)


LINALG = {"unrolled": _checked_solver, "pivoted": _pivoted_solver, "unpivoted": _unpivoted_solver,
          "lapack": _lapack_solver}


def rosenbrock_stages(f: Callable, t, z, h, args, tab: Tableau, freeze_jacobian: bool = False,
                      linalg: str = "unrolled"):
    """One Rosenbrock step with tableau `tab`; returns the new state, the list of
    stage increments $K_i$ (for an embedded error estimate or dense output), and
    whether the step's linear algebra was sound.

    `linalg="unrolled"` (default): `jaxdea._linalg`'s written-out LU, no LAPACK call, so
    that a loop of steps compiles to one XLA:CPU kernel — the fast choice for runs. It
    factorises without row exchanges, whose selects would be a quarter of a step's work,
    and falls back to partial pivoting where the elimination's growth
    (`jaxdea._linalg.growth`) exceeds `MAX_GROWTH`. Forward derivatives (`jvp`,
    `jacfwd`: the identification's Jacobians) go through it too. `"pivoted"`: partial
    pivoting always. `"unpivoted"`: no row exchanges and no fallback; the step reports
    itself unsound instead, for an adaptive solver to reject it (a shorter step makes
    $1/(h\\gamma) - J$ diagonally dominant).
    `"lapack"`: `jax.scipy.linalg`'s LU, whose *reverse-mode* derivatives compile
    several times faster in long loops (a heartbeat differentiated by `grad`), where
    compilation rather than the run dominates.
    """
    n_stages = tab.M.shape[0]
    n = z.shape[0]
    t = jnp.asarray(t, z.dtype)
    f0, jvp_z = jax.linearize(lambda zz: f(t, zz, args), z)
    J = jax.vmap(jvp_z, out_axes=-1)(jnp.eye(n, dtype=z.dtype))
    # the right derivative in t: inputs may kink at the step start (a ramp begins)
    ft = jax.jvp(lambda tt: f(tt, z, args), (t + 1e-9 * h,), (jnp.ones_like(t),))[1]
    if freeze_jacobian:
        J, ft = jax.lax.stop_gradient(J), jax.lax.stop_gradient(ft)
    solve, sound = LINALG[linalg](jnp.eye(n, dtype=z.dtype) / (h * tab.gamma) - J)
    if STAGE_LOOP and _all_stage_points_distinct(tab):
        ks = _stages_in_a_loop(f, t, z, h, args, tab, freeze_jacobian, f0, J, ft, solve)
        z1 = z + sum(tab.M[i] * ks[i] for i in range(n_stages) if tab.M[i] != 0.0)
        return z1, ks, sound
    ks = []
    for i in range(n_stages):
        if i == 0:
            fi = f0
        elif _new_stage_point(tab, i):
            zi = z + sum(tab.A[i, j] * ks[j] for j in range(i) if tab.A[i, j] != 0.0)
            if freeze_jacobian:
                # the stage's tangent through the step-start Jacobian (the value is
                # unchanged: the added term is J·0); only the parameters' path is traced
                zc = jax.lax.stop_gradient(zi)
                # an elementwise product, not a dot: a dot would leave the loop's kernel
                fi = f(t + tab.alpha[i] * h, zc, args) + jnp.sum(J * (zi - zc)[None, :], axis=1)
            else:
                fi = f(t + tab.alpha[i] * h, zi, args)
        # else: the stage point equals the previous one; reuse its evaluation
        rhs = fi + sum(tab.C[i, j] / h * ks[j] for j in range(i) if tab.C[i, j] != 0.0)
        if tab.gamma_i[i] != 0.0:
            rhs = rhs + h * tab.gamma_i[i] * ft
        ks.append(solve(rhs))
    z1 = z + sum(tab.M[i] * ks[i] for i in range(n_stages) if tab.M[i] != 0.0)
    return z1, ks, sound


# trace the stages after the first once, as a loop, instead of writing each out: the
# compiled program is smaller and compiles faster (a stage is an evaluation of f and a
# solve), and the arithmetic is the same, in the same order
STAGE_LOOP = True


def _new_stage_point(tab: Tableau, i: int) -> bool:
    """Whether stage `i` evaluates f at another point than stage `i - 1`."""
    return bool(np.any(tab.A[i, :i] != tab.A[i - 1, : i - 1].tolist() + [0.0]) or tab.alpha[i] != tab.alpha[i - 1])


def _all_stage_points_distinct(tab: Tableau) -> bool:
    """Whether every stage evaluates f at a new point (no stage reuses the one before)."""
    return all(_new_stage_point(tab, i) for i in range(1, tab.M.shape[0]))


def _stages_in_a_loop(f, t, z, h, args, tab: Tableau, freeze_jacobian, f0, J, ft, solve):
    """Stages 2..s of `rosenbrock_stages` as a `lax.fori_loop` over the tableau's rows.
    The sums run over every column in order; the columns not yet reached hold zeros,
    whose products add exactly nothing, so each stage does the written-out one's
    arithmetic in the same order (results agree to round-off: XLA may fuse a product and
    a sum into one operation in one program and not in the other)."""
    s = tab.M.shape[0]
    A, C = jnp.asarray(tab.A), jnp.asarray(tab.C)
    alpha, gamma_i = jnp.asarray(tab.alpha), jnp.asarray(tab.gamma_i)
    rhs0 = f0 + h * tab.gamma_i[0] * ft if tab.gamma_i[0] != 0.0 else f0
    K = jnp.zeros((s,) + z.shape, z.dtype).at[0].set(solve(rhs0))

    def stage(i, K):
        a, c = A[i], C[i]
        step = a[0] * K[0]
        for j in range(1, s - 1):
            step = step + a[j] * K[j]
        zi = z + step
        ti = t + alpha[i] * h
        if freeze_jacobian:
            zc = jax.lax.stop_gradient(zi)
            fi = f(ti, zc, args) + jnp.sum(J * (zi - zc)[None, :], axis=1)
        else:
            fi = f(ti, zi, args)
        mix = c[0] / h * K[0]
        for j in range(1, s - 1):
            mix = mix + c[j] / h * K[j]
        rhs = fi + mix + h * gamma_i[i] * ft
        return K.at[i].set(solve(rhs))

    K = jax.lax.fori_loop(1, s, stage, K)
    return [K[i] for i in range(s)]


def rosenbrock_integrate(f: Callable, t0, z0, h, n_steps: int, args, method: str = "rodas4",
                         freeze_jacobian: bool = False, linalg: str = "unrolled"):
    """`n_steps` steps of size `h` from `(t0, z0)`; returns z at `t0 + n_steps h`."""

    def body(i, z):
        return rosenbrock_step(f, t0 + i * h, z, h, args, method, freeze_jacobian, linalg)

    return jax.lax.fori_loop(0, n_steps, body, z0)
