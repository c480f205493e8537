"""An adaptive Rosenbrock solver in one `lax.while_loop`: jaxdea's default integrator.

RODAS4 (Hairer & Wanner, *Solving ODEs II*, §IV.7) is L-stable and stiffly accurate; its
embedded third-order solution differs from the fourth-order one by the last stage
$K_6$, which is the error estimate. Around it:

- a PI step-size controller (Gustafsson's, Hairer–Wanner's constants) on the RMS norm
  of $K_6 / (a + r \\max(|z_n|, |z_{n+1}|))$;
- stops: the solver lands exactly on every kink of the inputs (`stops`); at a jump of an
  input (a zero-order hold) the step ends one rounding unit before it, so that no stage
  of the step sees the new value, and the next step starts on it;
- dense output: Hairer's third-order continuous extension of RODAS4, written at the save
  times as the steps pass them (no step is shortened to hit a save time);
- derivatives: the step sizes and the accept/reject decisions are taken outside the
  derivative (`stop_gradient`), so forward mode (`jax.jvp`, `jax.jacfwd`) gives the
  exact derivative of the discrete scheme that was run, with one pass;
- linear algebra: adaptive steps factorise $1/(h\\gamma) - J$ without row exchanges
  and reject a step whose elimination grew too much (`jaxdea._integrate.MAX_GROWTH`);
  the shorter step that follows is closer to diagonal dominance;
- failure: out of steps, or a step size that underflowed (a blow-up), comes back as a
  code that `simulate` turns into a `SimulationError`.

Every operation in the loop is plain `jnp` (the linear algebra is `jaxdea._linalg`),
so XLA:CPU compiles the whole solve as one kernel (see `jaxdea._xla`).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import ClassVar, NamedTuple

import diffrax
import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np

from ._integrate import TABLEAUS, rosenbrock_stages

# Hairer & Wanner's dense-output coefficients of RODAS4 for this tableau
# (`DENSE_1`, `DENSE_2` are the h2j, h3j of ODEX/RODAS and OrdinaryDiffEq's Rodas4):
# z(t + θh) = (1-θ) z0 + θ (z1 + (1-θ)(d1 + θ d2)),  d1 = Σ h2j K_j,  d2 = Σ h3j K_j.
DENSE_1 = np.array([10.12623508344586, -7.487995877610167, -34.80091861555747, -7.992771707568823,
                    1.025137723295662])
DENSE_2 = np.array([-0.6762803392801253, 6.087714651680015, 16.43084320892478, 24.76722511418386,
                    -6.594389125716872])

SAFETY = 0.9
BETA1 = 0.7 / 4  # PI controller: exponent of the current error ...
BETA2 = 0.4 / 4  # ... and of the previous accepted one
FACTOR_MIN, FACTOR_MAX = 0.2, 6.0

SUCCESS, MAX_STEPS, STEP_UNDERFLOW = 0, 1, 2
MESSAGES = {
    MAX_STEPS: "the maximum number of solver steps was reached",
    STEP_UNDERFLOW: "the step size fell below the rounding of the time (the solution blew up "
                    "or became non-finite)",
}


class Stats(NamedTuple):
    num_steps: jax.Array
    num_rejected: jax.Array
    code: jax.Array


def _rms(x):
    return jnp.sqrt(jnp.mean(x * x))


def _initial_step(f, t0, z0, args, span, rtol, atol):
    """Hairer's starting step: the first step changes z by about the tolerance."""
    f0 = f(t0, z0, args)
    scale = atol + rtol * jnp.abs(z0)
    d0, d1 = _rms(z0 / scale), _rms(f0 / scale)
    h = jnp.where((d0 > 1e-5) & (d1 > 1e-5), 0.01 * d0 / jnp.where(d1 > 0, d1, 1.0), 1e-6)
    h = jnp.where(jnp.isfinite(h), h, 1e-6)
    return jnp.clip(h, 1e-12 * span, span)


def rodas_solve(
    f: Callable,
    z0,
    ts,
    args,
    *,
    stops=None,
    jump_at_stop=None,
    rtol: float = 1e-6,
    atol: float = 1e-6,
    max_steps: int = 100_000,
    dt: float | None = None,
    h0: float | None = None,
) -> tuple[jax.Array, Stats]:
    """Integrate $\\dot z = f(t, z, \\text{args})$ from `ts[0]` to `ts[-1]` with
    adaptive RODAS4; returns the states at `ts` (shape `(len(ts), n)`) and `Stats`.

    **Arguments:**

    - `stops`: sorted times the solver must land on (kinks and jumps of the inputs);
      those outside `(ts[0], ts[-1])` are ignored.
    - `jump_at_stop`: booleans beside `stops`; True where the input itself jumps.
    - `rtol`, `atol`: tolerances on the states (scale the states to O(1)).
    - `max_steps`: the most step attempts, accepted or rejected.
    - `dt`: fixed steps of this size instead (still landing on the stops); every step
      is accepted.
    - `h0`: the first step; default Hairer's estimate.
    """
    tab = TABLEAUS["rodas4"]
    z0 = jnp.asarray(z0)
    dtype = z0.dtype
    ts = jnp.asarray(ts, dtype)
    n_save = ts.shape[0]
    if stops is None:
        stops = jnp.zeros((0,), dtype)
    stops = jax.lax.stop_gradient(jnp.asarray(stops, dtype))
    if jump_at_stop is None:
        jump_at_stop = jnp.zeros(stops.shape, bool)
    # a sentinel beyond the end, so the stop pointer never runs off the array
    stops = jnp.concatenate([stops, jnp.full((1,), jnp.inf, dtype)])
    jump_at_stop = jnp.concatenate([jnp.asarray(jump_at_stop, bool), jnp.zeros((1,), bool)])

    t0 = jax.lax.stop_gradient(ts[0])
    t1 = jax.lax.stop_gradient(ts[-1])
    t_save = jax.lax.stop_gradient(ts)
    span = t1 - t0
    fixed = dt is not None
    # adaptive steps factorise without row exchanges and reject a step whose elimination
    # grew too much; fixed steps cannot be rejected, so they fall back to pivoting
    linalg = "unrolled" if fixed else "unpivoted"
    if fixed:
        h_start = jnp.asarray(dt, dtype)
    elif h0 is not None:
        h_start = jnp.asarray(h0, dtype)
    else:
        h_start = jax.lax.stop_gradient(_initial_step(f, t0, jax.lax.stop_gradient(z0), args, span, rtol, atol))

    def save_passed(ys, j, t, h, z, z1, d1, d2, t_new):
        """Write the dense output at every save time in (t, t_new]."""

        def cond(c):
            j, _ = c
            return (j < n_save) & (t_save[jnp.minimum(j, n_save - 1)] <= t_new)

        def body(c):
            j, ys = c
            theta = jnp.clip((t_save[j] - t) / h, 0.0, 1.0)
            y = (1 - theta) * z + theta * (z1 + (1 - theta) * (d1 + theta * d2))
            return j + 1, jax.lax.dynamic_update_slice(ys, y[None, :], (j, 0))

        return jax.lax.while_loop(cond, body, (j, ys))

    class Carry(NamedTuple):
        t: jax.Array
        z: jax.Array
        h: jax.Array
        err_prev: jax.Array
        i_stop: jax.Array
        j_save: jax.Array
        ys: jax.Array
        n_acc: jax.Array
        n_rej: jax.Array
        code: jax.Array

    def cond(c: Carry):
        return (c.t < t1) & (c.code == SUCCESS)

    def body(c: Carry):
        t, z = c.t, c.z
        stop = stops[c.i_stop]
        jump = jump_at_stop[c.i_stop]
        end = jnp.minimum(stop, t1)
        remaining = end - t
        # land on the stop when it is within reach (or within 1 % past it)
        lands = c.h >= 0.99 * remaining
        h = jnp.where(lands, remaining, c.h)
        t_new = jnp.where(lands, end, t + h)
        # before a jump, the stages stay one rounding unit short of it
        h_eval = jnp.where(lands & jump & (end == stop), jnp.nextafter(end, t) - t, h)
        h_eval = jax.lax.stop_gradient(h_eval)
        z1, ks, sound = rosenbrock_stages(f, t, z, h_eval, args, tab, linalg=linalg)
        scale = atol + rtol * jnp.maximum(jnp.abs(z), jnp.abs(z1))
        err = jax.lax.stop_gradient(_rms(ks[-1] / scale))
        # an unsound factorisation is rejected like a blow-up: the step shrinks
        finite = jnp.isfinite(err) & jax.lax.stop_gradient(jnp.all(jnp.isfinite(z1))) & sound
        if fixed:
            accept = finite
        else:
            accept = finite & (err <= 1.0)
        err_safe = jnp.where(finite, jnp.maximum(err, 1e-10), 1e10)
        grow = jnp.clip(SAFETY * err_safe ** -BETA1 * c.err_prev ** BETA2, FACTOR_MIN, FACTOR_MAX)
        shrink = jnp.clip(SAFETY * err_safe ** -0.25, FACTOR_MIN, 1.0)
        if fixed:
            h_next = jnp.where(accept, jnp.asarray(dt, dtype), h * FACTOR_MIN)
        else:
            # a step shortened to land on a stop does not set the size of the next one
            h_ctrl = jnp.where(lands, jnp.maximum(h, c.h), h)
            h_next = jnp.where(accept, h_ctrl * grow, h * shrink)
        h_next = jax.lax.stop_gradient(h_next)
        d1 = sum(DENSE_1[j] * ks[j] for j in range(5))
        d2 = sum(DENSE_2[j] * ks[j] for j in range(5))
        j_save, ys = jax.lax.cond(
            accept, lambda: save_passed(c.ys, c.j_save, t, h, z, z1, d1, d2, t_new),
            lambda: (c.j_save, c.ys))
        t_next = jnp.where(accept, t_new, t)
        # past every stop reached (inputs often share their sample times)
        i_stop = jnp.where(accept & (t_new >= stop), jnp.searchsorted(stops, t_new, side="right"), c.i_stop)
        n_acc = c.n_acc + accept
        n_rej = c.n_rej + (~accept)
        code = jnp.where(n_acc + n_rej >= max_steps, MAX_STEPS, SUCCESS)
        tiny = h_next <= 4 * jnp.finfo(dtype).eps * jnp.maximum(jnp.abs(t), span)
        code = jnp.where(tiny | (~finite if fixed else False), STEP_UNDERFLOW, code)
        code = jnp.where(accept & (t_next >= t1), SUCCESS, code)
        return Carry(t_next, jnp.where(accept, z1, z), h_next,
                     jnp.where(accept, jnp.maximum(err_safe, 1e-4), c.err_prev), i_stop, j_save, ys,
                     n_acc, n_rej, code)

    i_stop0 = jnp.searchsorted(stops, t0, side="right")
    ys0 = jnp.zeros((n_save, z0.shape[0]), dtype).at[0].set(z0)
    carry = Carry(t0, z0, h_start, jnp.asarray(1.0, dtype), i_stop0, jnp.asarray(1), ys0,
                  jnp.asarray(0), jnp.asarray(0), jnp.asarray(SUCCESS))
    out = jax.lax.while_loop(cond, body, carry)
    return out.ys, Stats(out.n_acc, out.n_rej, out.code)


# --- the same method as a diffrax solver ------------------------------------------------


class Rodas4Interpolation(diffrax.AbstractLocalInterpolation):
    """RODAS4's continuous extension over one step, for diffrax's dense output."""

    t0: jax.Array
    t1: jax.Array
    y0: object
    y1: object
    d1: object
    d2: object

    def _at(self, t):
        theta = (t - self.t0) / jnp.where(self.t1 > self.t0, self.t1 - self.t0, 1.0)
        return jax.tree_util.tree_map(
            lambda y0, y1, d1, d2: (1 - theta) * y0 + theta * (y1 + (1 - theta) * (d1 + theta * d2)),
            self.y0, self.y1, self.d1, self.d2)

    def evaluate(self, t0, t1=None, left: bool = True):
        del left
        if t1 is None:
            return self._at(t0)
        return jax.tree_util.tree_map(lambda a, b: b - a, self._at(t0), self._at(t1))


class Rodas4(diffrax.AbstractAdaptiveSolver):
    """RODAS4 for `diffrax.diffeqsolve`: an L-stable, stiffly accurate Rosenbrock method
    of order 4 with an embedded order-3 error estimate and its third-order dense output,
    the method of jaxdea's own solver (`jaxdea._rodas.rodas_solve`).

    Rosenbrock methods need the Jacobian of the vector field, taken here by forward-mode
    autodiff of an `ODETerm`; each step costs one Jacobian, one LU factorisation
    (`jaxdea._linalg`) and six linear solves, with no Newton iteration. Use it with a
    `diffrax.PIDController` (e.g. `pcoeff=0.4, icoeff=0.3`, or the default I controller).

    ```python
    sol = diffrax.diffeqsolve(diffrax.ODETerm(f), jaxdea.Rodas4(), t0, t1, dt0=None, y0=y0,
                              stepsize_controller=diffrax.PIDController(rtol=1e-6, atol=1e-6))
    ```
    """

    term_structure: ClassVar = diffrax.AbstractTerm
    interpolation_cls: ClassVar = Rodas4Interpolation

    def order(self, terms):
        return 4

    def error_order(self, terms):
        return 3

    def init(self, terms, t0, t1, y0, args):
        return None

    def step(self, terms, t0, t1, y0, args, solver_state, made_jump):
        del solver_state, made_jump
        flat, unravel = jax.flatten_util.ravel_pytree(y0)

        def f(t, z, a):
            return jax.flatten_util.ravel_pytree(terms.vf(t, unravel(z), a))[0]

        h = t1 - t0
        z1, ks, _ = rosenbrock_stages(f, t0, flat, h, args, TABLEAUS["rodas4"])
        d1 = sum(DENSE_1[j] * ks[j] for j in range(5))
        d2 = sum(DENSE_2[j] * ks[j] for j in range(5))
        dense_info = dict(y0=y0, y1=unravel(z1), d1=unravel(d1), d2=unravel(d2))
        return unravel(z1), unravel(ks[-1]), dense_info, None, diffrax.RESULTS.successful

    def func(self, terms, t0, y0, args):
        return terms.vf(t0, y0, args)
