"""Simulation of the open-loop tube.

Numerics (tested in `tests/test_simulate.py`, timed in `benchmarks/bench_simulate.py`):

- States are scaled to O(1) (`Tube.state_scale`): $r$ in mm, $p$ in 1e-4 kg·m/s,
  $d_j$ in 0.1 mm, $Q$ in 0.1 mC; tolerances apply to the scaled states.
- The system is stiff (0.67 ms creep branch, $\\eta_0/m \\approx$ 4000 1/s, 9 ms RC,
  4 s creep): an L-stable method. The default is jaxdea's adaptive RODAS4
  (`jaxdea._rodas`: no Newton iteration, one factorisation per step, the whole solve
  one compiled kernel) at rtol = atol = 1e-6 on the scaled states; diffrax's ESDIRKs
  (`"kvaerno3"` … `"kvaerno5"`, their default rtol = atol = 1e-7) stay as options.
- The integrator is made to stop at every kink of the inputs (`breakpoints`), e.g. the
  start and end of the 20 ms voltage ramp, and on either side of every jump.
- For batches (vmap over many tubes) adaptive steps run in lock-step until the
  slowest member finishes; `SolverOptions(dt=...)` gives fixed steps instead, whose
  cost does not depend on the members.
"""

from __future__ import annotations

import dataclasses

import diffrax
import equinox as eqx
import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array, Float, Int

from ._errors import ParameterError, SimulationError
from ._inputs import AbstractInput, as_input
from ._misc import is_traced
from ._model import Tube
from ._rodas import MESSAGES as _RODAS_MESSAGES
from ._rodas import rodas_solve
from ._statics import equilibrium

_SOLVERS = {
    "rodas4": None,  # jaxdea's own (`jaxdea._rodas`)
    "kvaerno3": diffrax.Kvaerno3,
    "kvaerno4": diffrax.Kvaerno4,
    "kvaerno5": diffrax.Kvaerno5,
    "implicit_euler": diffrax.ImplicitEuler,
}
_ENERGY_SCALE = 1e-2  # J


class SolverOptions(eqx.Module):
    """How to integrate.

    **Arguments:**

    - `method`: `"rodas4"` (default: jaxdea's adaptive Rosenbrock solver), or one of
      diffrax's `"kvaerno3"`, `"kvaerno4"`, `"kvaerno5"`, `"implicit_euler"`.
    - `rtol`, `atol`: tolerances of the step-size controller on the scaled states
      (default 1e-6 for `"rodas4"`, 1e-7 for diffrax's methods).
    - `dt`: if given, fixed steps of this size [s] instead of adaptive ones.
    - `max_steps`: the most steps before the solve fails with `SimulationError`.
    - `adjoint`: how derivatives are taken. `"reverse"` (default): `jax.grad`/`vjp`
      work, served by exact forward sensitivities (see `_solve_reverse`); `"forward"`:
      `jax.jvp`/`jacfwd` (e.g. for Levenberg–Marquardt); `"checkpoint"`: diffrax's
      own reverse mode through the solver steps, which disagrees with finite differences
      by percents on this model.
    """

    method: str = eqx.field(static=True, default="rodas4")
    rtol: float = eqx.field(static=True, default=None)
    atol: float = eqx.field(static=True, default=None)
    dt: float | None = eqx.field(static=True, default=None)
    max_steps: int = eqx.field(static=True, default=100_000)
    adjoint: str = eqx.field(static=True, default="reverse")

    def __post_init__(self):
        default = 1e-6 if self.method == "rodas4" else 1e-7
        if self.rtol is None:
            self.rtol = default
        if self.atol is None:
            self.atol = default

    def __check_init__(self):
        if self.method not in _SOLVERS:
            raise ParameterError(f"unknown solver method {self.method!r}; choose from {sorted(_SOLVERS)}")
        if self.adjoint not in ("reverse", "forward", "checkpoint"):
            raise ParameterError(f"adjoint must be 'reverse', 'forward' or 'checkpoint', got {self.adjoint!r}")
        if self.dt is not None and not self.dt > 0:
            raise ParameterError(f"fixed step dt = {self.dt} s must be > 0")
        if not (isinstance(self.max_steps, (int, np.integer)) and self.max_steps >= 1):
            raise ParameterError(f"max_steps = {self.max_steps!r} must be an integer >= 1")
        if not (self.rtol > 0 and self.atol > 0):
            raise ParameterError(f"tolerances must be > 0, got rtol={self.rtol}, atol={self.atol}")

    def controller(self, t0, t1, n_fixed, breakpoints, jumps):
        if self.dt is not None:
            # fixed steps on the grid t0 + k dt (choose dt so that it divides the
            # inputs' breakpoints, e.g. 1 ms for a 20 ms ramp or a 1 kHz record)
            return diffrax.StepTo(ts=jnp.linspace(t0, t1, n_fixed + 1))
        base = diffrax.PIDController(rtol=self.rtol, atol=self.atol)
        if breakpoints.shape[0] == 0 and jumps.shape[0] == 0:
            return base
        return diffrax.ClipStepSizeController(base, step_ts=breakpoints if breakpoints.shape[0] else None,
                                              jump_ts=jumps if jumps.shape[0] else None)

    def solver(self):
        cls = _SOLVERS[self.method]
        if self.dt is None:
            return cls()
        # fixed steps: the Newton iteration needs its own tolerances
        root = optx.Newton(rtol=self.rtol, atol=self.atol, norm=optx.rms_norm)
        return cls(root_finder=root, root_find_max_steps=20)

    def diffrax_adjoint(self):
        if self.adjoint in ("forward", "reverse"):
            return diffrax.ForwardMode()
        return diffrax.RecursiveCheckpointAdjoint()


class Trajectory(eqx.Module):
    """A simulated run, sampled at `ts`.

    `states[i]` is $x(t_i)$; `radius` is $R = r + r_0$, `current` the amplifier
    current, `pressure`/`voltage` the inputs. With `energy=True` the run also carries
    the energy balance: `hamiltonian` $H(x(t_i))$, the energy supplied through the
    pressure port (`work_pressure`) and the voltage port (`work_voltage`) and the energy
    dissipated (`dissipated`), integrated from `ts[0]`.
    """

    ts: Float[Array, " times"]
    states: Float[Array, "times state"]
    radius: Float[Array, " times"]
    current: Float[Array, " times"]
    pressure: Float[Array, " times"]
    voltage: Float[Array, " times"]
    num_steps: Int[Array, ""]
    num_rejected: Int[Array, ""]
    hamiltonian: Float[Array, " times"] | None = None
    work_pressure: Float[Array, " times"] | None = None
    work_voltage: Float[Array, " times"] | None = None
    dissipated: Float[Array, " times"] | None = None


def _energy_rates(tube: Tube, x, P, u):
    yP, yu = tube.passive_outputs(x)
    return jnp.stack([yP * P, yu * u, tube.dissipated_power(x)])


def simulate(
    tube: Tube,
    pressure: AbstractInput | float,
    voltage: AbstractInput | float,
    ts,
    x0=None,
    *,
    options: SolverOptions = SolverOptions(),
    energy: bool = False,
) -> Trajectory:
    """Integrate the tube from `ts[0]` to `ts[-1]` and save at `ts`.

    **Arguments:**

    - `tube`: the `Tube` (parameters and geometry).
    - `pressure`, `voltage`: inputs (`AbstractInput`s or numbers) in Pa and V.
    - `ts`: increasing save times [s].
    - `x0`: initial state; default the equilibrium at the inputs' values at `ts[0]`.
    - `options`: `SolverOptions`.
    - `energy`: also carry $H$ along the run and integrate the port works and the
      dissipation (the energy balance).

    **Returns:** a `Trajectory`. Raises `SimulationError` if the solver fails (out of
    steps, non-finite states); under `jax.jit`/`vmap` the same check is an
    `eqx.error_if`.
    """
    if not jax.config.jax_enable_x64:
        raise RuntimeError("jaxdea needs float64: jax_enable_x64 was switched off after importing "
                           "jaxdea; call jax.config.update('jax_enable_x64', True)")
    pressure, voltage = as_input(pressure), as_input(voltage)
    if not is_traced(ts):
        ts = np.asarray(ts, dtype=np.float64)
    _check_ts(ts)
    if x0 is not None:
        x0 = jnp.asarray(x0, jnp.float64)
        if x0.shape != (tube.n_state,):
            raise ParameterError(f"x0 has shape {x0.shape}, but this tube has {tube.n_state} states "
                                 f"[r, p, d_1..d_{tube.n_branches}, Q]")
    n_fixed = None
    if options.dt is not None:
        if is_traced(ts):
            raise ParameterError("fixed-step simulation needs concrete save times ts (close over them "
                                 "instead of passing them through jit)")
        ts_np = np.asarray(ts)
        span = float(ts_np[-1] - ts_np[0])
        n_fixed = max(1, int(np.ceil(span / options.dt - 1e-9)))
        if n_fixed + 1 > options.max_steps:
            raise SimulationError(f"fixed step dt={options.dt} s over {span} s needs {n_fixed} steps, "
                                  f"more than max_steps={options.max_steps}")
    # without x0 the starting equilibrium is found inside the compiled run; when there is
    # none (traced arguments aside), it is looked for again to raise a StaticsError
    concrete = not is_traced((tube, pressure, voltage, ts))
    if is_traced(tube.params):  # the checks of TubeParams cannot see traced values: check them in the run
        tube = eqx.tree_at(lambda t: t.params, tube,
                           eqx.error_if(tube.params, tube.params.out_of_range(), _OUT_OF_RANGE))
    traj, status = _simulate(tube, pressure, voltage, ts, x0, options, energy, n_fixed, not concrete)
    if is_traced(status):
        failed = (status[0] != 0) | (status[1] >= 0)
        states = eqx.error_if(traj.states, failed, _failure_message(options))
        return eqx.tree_at(lambda t: t.states, traj, states)
    code, first_bad, out_of_range = (int(v) for v in np.asarray(status))  # one transfer from the device
    if out_of_range:
        tube.params.__check_init__()  # a tube built around the checks (eqx.tree_at): name the value
    if x0 is None and first_bad == 0:
        t0 = jnp.asarray(ts[0])
        equilibrium(tube, pressure(t0), voltage(t0))  # raises StaticsError with the details
    if code != 0:
        raise SimulationError(_failure_message(options, _FAILURES[code]))
    if first_bad >= 0:
        raise SimulationError(
            f"jaxdea.simulate: the state became non-finite at t = {float(traj.ts[first_bad]):.6g} s "
            f"(save index {first_bad}); " + _failure_message(options))
    return traj


_OUT_OF_RANGE = ("jaxdea.simulate: a tube parameter is out of range: K1, eta0, k, eta, eps_r, rho_s and rho_p "
                 "must be finite and > 0, C1, C2, C3 finite")


def _check_ts(ts):
    if np.ndim(ts) != 1 or ts.shape[0] < 2:
        raise ParameterError(f"ts must be a 1-d array of at least two save times, got shape {np.shape(ts)}")
    if not is_traced(ts):
        t = np.asarray(ts)
        if not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
            raise ParameterError("ts must be finite and strictly increasing")


_MAX_REVERSE_INPUT_SIZE = 256


def _solve(tube, pressure, voltage, ts, x0, options, energy, n_fixed, check_start=True):
    """The solve: returns the scaled saved states and (failure code, steps, rejected)."""
    if x0 is None:
        x0 = equilibrium(tube, pressure(ts[0]), voltage(ts[0]), check=check_start)
    scale = tube.state_scale()
    n = tube.n_state

    def rhs(t, z, args):
        tube, pressure, voltage = args
        x = z[:n] * scale
        P, u = pressure(t), voltage(t)
        dz = tube.vector_field(x, P, u) / scale
        if energy:
            dz = jnp.concatenate([dz, _energy_rates(tube, x, P, u) / _ENERGY_SCALE])
        return dz

    z0 = x0 / scale
    if energy:
        z0 = jnp.concatenate([z0, jnp.zeros(3)])
    breakpoints = jnp.sort(jnp.concatenate([pressure.breakpoints(), voltage.breakpoints()]))
    breakpoints = jax.lax.stop_gradient(breakpoints)
    jumps = jax.lax.stop_gradient(jnp.sort(jnp.concatenate([pressure.jumps(), voltage.jumps()])))
    if options.method == "rodas4":
        stops = jnp.concatenate([breakpoints, jumps])
        order = jnp.argsort(stops)
        is_jump = jnp.concatenate([jnp.zeros(breakpoints.shape, bool), jnp.ones(jumps.shape, bool)])
        ys, stats = rodas_solve(rhs, z0, ts, (tube, pressure, voltage), stops=stops[order],
                                jump_at_stop=is_jump[order], rtol=options.rtol, atol=options.atol,
                                max_steps=options.max_steps, dt=options.dt)
        return ys, (stats.code, stats.num_steps, stats.num_rejected)
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(rhs),
        options.solver(),
        t0=ts[0],
        t1=ts[-1],
        dt0=None,
        y0=z0,
        args=(tube, pressure, voltage),
        saveat=diffrax.SaveAt(ts=ts),
        stepsize_controller=options.controller(ts[0], ts[-1], n_fixed, breakpoints, jumps),
        adjoint=options.diffrax_adjoint(),
        max_steps=options.max_steps,
        throw=False,
    )
    code = jnp.where(sol.result._value == diffrax.RESULTS.successful._value, 0,
                     jnp.where(sol.result._value == diffrax.RESULTS.max_steps_reached._value, 1, 3))
    info = (code, sol.stats["num_steps"], sol.stats["num_rejected_steps"])
    return sol.ys, info


def _solve_reverse(tube, pressure, voltage, ts, x0, options, energy, n_fixed, check_start=True):
    """`_solve` with a reverse-mode rule computed from forward sensitivities.

    Reverse-mode autodiff through diffrax's implicit Runge–Kutta steps disagrees with
    finite differences by percents on this model, while forward mode agrees with them.
    With a few dozen parameters the full forward Jacobian is cheap, so `jax.grad` is
    served by it: exact, and vmap-able.
    """
    dyn, static = eqx.partition((tube, pressure, voltage, x0), eqx.is_inexact_array)
    # long sampled inputs (a replayed record) are data here: their gradient would
    # cost one tangent per sample (use adjoint="forward" for it)
    tube_dyn, p_dyn, v_dyn, x0_dyn = dyn
    input_size = sum(x.size for x in jax.tree_util.tree_leaves((p_dyn, v_dyn)))
    if input_size > _MAX_REVERSE_INPUT_SIZE:
        data = (p_dyn, v_dyn)
        dyn = (tube_dyn, None, None, x0_dyn)
    else:
        data = (None, None)
    flat, unravel = jax.flatten_util.ravel_pytree(dyn)
    fwd_options = dataclasses.replace(options, adjoint="forward")

    def run(flat, data, ts, opts):
        tube_d, p_d, v_d, x0_d = unravel(flat)
        if p_d is None:
            p_d, v_d = data
        tube_c, p_c, v_c, x0_c = eqx.combine((tube_d, p_d, v_d, x0_d), static)
        return _solve(tube_c, p_c, v_c, ts, x0_c, opts, energy, n_fixed, check_start)

    @jax.custom_vjp
    def ys_of(flat, data, ts):
        return run(flat, data, ts, fwd_options)

    def fwd(flat, data, ts):
        # one solve carries the primal (unbatched) and all tangent directions (batched)
        def tangent(v):
            return jax.jvp(lambda f: run(f, data, ts, fwd_options), (flat,), (v,), has_aux=True)

        eye = jnp.eye(flat.size, dtype=flat.dtype)
        ys, jac, info = jax.vmap(tangent, out_axes=(None, -1, None))(eye)
        return (ys, info), (jac, data, ts)

    def bwd(res, cotangents):
        jac, data, ts = res
        g_ys = cotangents[0]
        g_flat = jnp.tensordot(g_ys, jac, axes=g_ys.ndim)
        return g_flat, jax.tree_util.tree_map(jnp.zeros_like, data), jnp.zeros_like(ts)

    ys_of.defvjp(fwd, bwd)
    return ys_of(flat, data, ts)


@eqx.filter_jit
def _simulate(tube, pressure, voltage, ts, x0, options, energy, n_fixed, check_start=True):
    ts = jnp.asarray(ts, jnp.float64)
    solve = _solve_reverse if options.adjoint == "reverse" else _solve
    zs, (result, num_steps, num_rejected) = solve(tube, pressure, voltage, ts, x0, options, energy, n_fixed,
                                                  check_start)
    scale = tube.state_scale()
    n = tube.n_state
    xs = zs[:, :n] * scale[None, :]
    Ps = jax.vmap(pressure)(ts)
    us = jax.vmap(voltage)(ts)
    extra = {}
    if energy:
        W = zs[:, n:] * _ENERGY_SCALE
        extra = dict(hamiltonian=jax.vmap(tube.hamiltonian)(xs), work_pressure=W[:, 0], work_voltage=W[:, 1],
                     dissipated=W[:, 2])
    traj = Trajectory(
        ts=ts,
        states=xs,
        radius=jax.vmap(tube.radius)(xs),
        current=jax.vmap(tube.current)(xs, us),
        pressure=Ps,
        voltage=us,
        num_steps=num_steps,
        num_rejected=num_rejected,
        **extra,
    )
    # the solver's code, and the first save index with a non-finite state (-1: none).
    # jaxdea's RODAS4 accepts only finite steps, so after it only the start can be bad
    if options.method == "rodas4":
        first_bad = jnp.where(jnp.all(jnp.isfinite(xs[0])), -1, 0)
    else:
        finite = jnp.all(jnp.isfinite(xs), axis=1)
        first_bad = jnp.where(jnp.all(finite), -1, jnp.argmin(finite))
    # and whether a parameter is out of range (a tube built around TubeParams' checks)
    return traj, jnp.stack([jnp.asarray(result, jnp.int32), first_bad.astype(jnp.int32),
                            tube.params.out_of_range().astype(jnp.int32)])


def _failure_message(options, code=None) -> str:
    what = "failed" if code is None else f"failed ({code})"
    return (
        f"jaxdea.simulate: the ODE solver {what}. Allowed: max_steps={options.max_steps}, "
        f"method={options.method}, rtol={options.rtol}, atol={options.atol}, dt={options.dt}. "
        "Raise max_steps, loosen the tolerances, or check the inputs (a voltage beyond "
        "pull-in drives the tube unstable)."
    )


_FAILURES = {**_RODAS_MESSAGES, 3: "the diffrax solver reported a failure"}
