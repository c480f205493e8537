"""The tuning's costs: cost (30) on a scenario's loop, the gains of a controller, and their gradients.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp

from .._control import IDAPBC, PID, SmoothStep, simulate_closed_loop
from .._inputs import Constant
from .._misc import is_traced
from .._model import Tube
from .._statics import equilibrium, prestretch_pressure


def tracking_cost(ts, radius, reference, voltage, *, eps: float = 1e-9):
    """Cost (30): ITAE of the radius (in units of 0.1 mm) plus the voltage-rate energy
    (in units of 1e8 V²/s²), trapezoidal, |e| smoothed by `eps` [m]."""
    dt = ts[1:] - ts[:-1]
    e = jnp.sqrt((radius - reference) ** 2 + eps**2) / 1e-4
    te = ts * e
    itae = jnp.sum(0.5 * (te[1:] + te[:-1]) * dt)
    du = (voltage[1:] - voltage[:-1]) / dt
    rate = jnp.sum(du**2 * dt) / 1e8
    return itae + rate


@dataclasses.dataclass(frozen=True)
class Scenario:
    """A closed-loop scenario of the paper: plant, controller model, reference, horizon."""

    prestretch: float = 0.0185
    target: float = 0.0195
    rise: float = 0.3
    duration: float = 3.0
    rate: float = 1000.0
    substeps: int = 2

    def __post_init__(self):
        # a scenario is a static argument of the compiled loops: round away the last bits of
        # unit conversions (1.85 * 0.01 != 0.0185) so that equal scenarios compile once
        for f in ("prestretch", "target", "rise", "duration", "rate"):
            object.__setattr__(self, f, round(float(getattr(self, f)), 12))


def idapbc_gains(values: dict, model: Tube, reference, pressure):
    """The paper's tuning: IDA-PBC with trainable `C_Q` [F] and `delta` [Ω]."""
    return IDAPBC(model, reference, pressure, C_Q=values["C_Q"], delta=values["delta"])


def controller_cost(log_values, names: tuple, make_controller: Callable, plant: Tube, model: Tube,
                    scenario: Scenario, pressure=None, *, freeze_jacobian: bool = False, check: bool = True):
    """Cost (30) of the continuous closed loop with the controller
    `make_controller(dict(zip(names, exp(log_values))), model, reference, pressure)`
    (any positive parameters a user marks trainable: IDA-PBC gains, PID gains, ...);
    differentiable in them and in the plant. `freeze_jacobian`: the cheap tangent of
    `rosenbrock_step` (the same value; its derivative is biased, less so on longer
    horizons: docs/tuning-robustness.md). `check=False` leaves out the
    check that the plant has an equilibrium at the start (the cost is then NaN), for a
    caller that checks it on the host (`check_loop_start`): a compiled program with a
    check in it calls back to the host, and JAX does not keep such a program in its
    persistent compilation cache."""
    P = prestretch_pressure(plant, scenario.prestretch) if pressure is None else pressure
    ref = SmoothStep(scenario.prestretch, scenario.target, 0.0, scenario.rise)
    ctl = make_controller(dict(zip(names, jnp.exp(log_values))), model, ref, P)
    x0 = None if check else equilibrium(plant, P, 0.0, check=False)
    run = simulate_closed_loop(plant, ctl, Constant(P), scenario.duration, rate=scenario.rate,
                               substeps=scenario.substeps, x0=x0, freeze_jacobian=freeze_jacobian)
    return tracking_cost(run.ts, run.radius, run.reference, run.voltage)


def check_loop_start(plant: Tube, scenario: Scenario, pressure=None) -> None:
    """Raise `StaticsError` (naming the pressure) where the plant has no equilibrium at the
    loop's start: at `pressure`, default the pressure that holds it at the scenario's
    pre-stretch."""
    P = prestretch_pressure(plant, scenario.prestretch) if pressure is None else pressure
    equilibrium(plant, P, 0.0)


def loop_cost(log_gains, plant: Tube, model: Tube, scenario: Scenario, pressure=None, *,
              freeze_jacobian: bool = False):
    """Cost (30) of the IDA-PBC loop with gains `exp(log_gains) = (C_Q, δ)`."""
    return controller_cost(log_gains, ("C_Q", "delta"), idapbc_gains, plant, model, scenario, pressure,
                           freeze_jacobian=freeze_jacobian)


@eqx.filter_jit
def _cost_jit(log_values, names, make_controller, plant, model, scenario):
    """`controller_cost` without the start's check in the program (`check_loop_start`
    on the host instead)."""
    return controller_cost(log_values, names, make_controller, plant, model, scenario, check=False)


def _cost_and_grad(log_values, names, make_controller, plant, model, scenario, check: bool = True):
    """Value and gradient in one forward-mode pass (few parameters: forward mode carries
    all tangents at once and compiles several times faster than reverse mode through
    the scan), with the frozen-Jacobian tangent (no higher derivatives of H)."""

    def value(lv):
        v = controller_cost(lv, names, make_controller, plant, model, scenario, freeze_jacobian=True, check=check)
        return v, v

    g, v = jax.jacfwd(value, has_aux=True)(log_values)
    return v, g


@eqx.filter_jit
def _cost_and_grad_jit(log_values, names, make_controller, plant, model, scenario):
    """`_cost_and_grad` without the start's check in the program, as `_cost_jit`."""
    return _cost_and_grad(log_values, names, make_controller, plant, model, scenario, check=False)


def cost(log_values, plant: Tube, model: Tube | None = None, scenario: Scenario = Scenario(), *,
         names: Sequence[str] = ("C_Q", "delta"), controller: Callable = idapbc_gains):
    """The tuner's cost (30) at the log values, the very program `tune` runs (compiled
    once per scenario and controller, and shared with it)."""
    model = plant if model is None else model
    args = (jnp.asarray(log_values, jnp.float64), tuple(names), controller, plant, model, scenario)
    if is_traced(args):  # under the caller's jit or vmap the start is checked in the program
        return controller_cost(*args)
    value = _cost_jit(*args)
    if not bool(jnp.isfinite(value)):
        check_loop_start(plant, scenario)  # a start without equilibrium is named; an unstable loop stays NaN
    return value


def cost_and_gradient(log_values, plant: Tube, model: Tube | None = None, scenario: Scenario = Scenario(), *,
                      names: Sequence[str] = ("C_Q", "delta"), controller: Callable = idapbc_gains):
    """The tuner's cost (30) and its fast (frozen-Jacobian) gradient in the log values,
    one forward-mode pass, compiled once per scenario and controller."""
    model = plant if model is None else model
    args = (jnp.asarray(log_values, jnp.float64), tuple(names), controller, plant, model, scenario)
    if is_traced(args):
        return _cost_and_grad(*args)
    value, grad = _cost_and_grad_jit(*args)
    if not bool(jnp.isfinite(value)):
        check_loop_start(plant, scenario)
    return value, grad


def pid_gains(values: dict, model: Tube, reference, pressure):
    """PID with trainable `kp` [V/m], `ki` [V/(m s)], `kd` [V s/m] (limits 0–10 kV, the
    rig's), e.g. `tune(controller=pid_gains, start={"kp": 3e6, "ki": 9e7, "kd": 3e3})`."""
    return PID(values["kp"], values["ki"], values["kd"], reference)
