"""The closed loop, in continuous time and on the rig, and a step's metrics.

`simulate_closed_loop` runs a law in continuous time; `SampledController` and
`run_on_rig` run a law and an observer at the rig's rate.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .._errors import ControlError
from .._inputs import as_input
from .._integrate import rosenbrock_integrate
from .._law import AbstractLaw
from .._misc import is_traced
from .._model import Tube
from .._observe import AbstractObserver
from .._rig import AbstractController, Measurement, VirtualRig, check_start
from .._rodas import rodas_solve
from .._statics import equilibrium


class ClosedLoopRun(eqx.Module):
    """A closed-loop run sampled at `ts`: true `states`, `radius`, `reference`, applied
    `voltage`, amplifier `current`, the plant's `pressure`, and for IDA-PBC the shaped
    energy `H_d` (NaN otherwise). Rig runs add the measured radius and the estimates."""

    ts: Float[Array, " n"]
    states: Float[Array, "n state"]
    radius: Float[Array, " n"]
    reference: Float[Array, " n"]
    voltage: Float[Array, " n"]
    current: Float[Array, " n"]
    pressure: Float[Array, " n"]
    H_d: Float[Array, " n"]
    measured_radius: Float[Array, " n"] | None = None
    estimates: Float[Array, "n state"] | None = None
    tripped: Array | None = None


def _check_law(controller) -> None:
    if not isinstance(controller, AbstractLaw):
        raise ControlError(f"the controller must be a control law (an AbstractLaw such as IDAPBC or PID), got "
                           f"{type(controller).__name__}")


def _samples(duration, rate) -> int:
    """The samples of a loop of `duration` [s] at `rate` [Hz], both ends included."""
    checked = []
    for name, value, unit in (("duration", duration, "s"), ("rate", rate, "Hz")):
        try:
            checked.append(float(value))
        except (TypeError, ValueError):
            raise ControlError(f"{name} = {value!r} must be a number of {unit}") from None
        if not (np.isfinite(checked[-1]) and checked[-1] > 0):
            raise ControlError(f"{name} = {value!r} {unit} must be finite and > 0")
    return int(round(checked[0] * checked[1])) + 1


def simulate_closed_loop(plant: Tube, controller: AbstractLaw, pressure, duration: float, *, rate: float = 1000.0,
                         substeps: int = 2, x0=None, u_limits=None, method: str = "rodas4",
                         voltage_disturbance=None, rtol: float | None = None,
                         freeze_jacobian: bool = False) -> ClosedLoopRun:
    """Continuous-time closed loop (the controller inside the vector field; the paper's
    simulations, Figs. 10–14), integrated by fixed-step RODAS4 (`substeps` per output
    sample at `rate`), differentiable and vmappable. With `rtol` (e.g. 1e-7) it is
    integrated by the adaptive RODAS4 of `simulate` instead (rtol = atol on the scaled
    states, landing on the reference's kinks, saved at the samples by dense output):
    several times fewer steps for a settling loop, exact forward-mode derivatives.

    `x0` defaults to the plant's equilibrium at `pressure(0)` with u = 0; `u_limits`
    optionally clips the voltage, e.g. `(0, 10e3)`. `voltage_disturbance` [V] (number
    or input) is added to the controller's voltage before the plant — a matched
    disturbance such as an amplifier offset (Remark 8); `voltage` reports what the
    plant receives. `freeze_jacobian`: the fixed-step scheme's cheap, biased tangent
    (`rosenbrock_step`).
    """
    pressure = as_input(pressure)
    n = _samples(duration, rate)
    _check_law(controller)
    if not is_traced(controller):
        controller.check_reachable(jnp.linspace(0.0, duration, 64))
    dist = None if voltage_disturbance is None else as_input(voltage_disturbance)
    # the start's check on the host for concrete arguments: a compiled check calls back to
    # the host, and JAX does not keep such a program in its persistent cache
    concrete = not is_traced((plant, controller, pressure, x0, u_limits, dist))
    run = _closed_loop(plant, controller, pressure, n, 1.0 / rate, substeps, x0, u_limits, method, dist,
                       freeze_jacobian=freeze_jacobian, rtol=rtol, check=not concrete)
    if concrete and x0 is None:
        check_start(plant, pressure, jnp.zeros(()), run.states)
    return run


@eqx.filter_jit
def _closed_loop(plant, controller, pressure, n, dt, substeps, x0, u_limits, method, dist=None,
                 freeze_jacobian=False, rtol=None, check=True):
    if x0 is None:
        x0 = equilibrium(plant, pressure(0.0), 0.0, check=check)
    s = plant.state_scale()
    N = plant.n_state
    aux0 = controller.aux0(plant.radius(x0))

    def volt(x, aux, t):
        R = plant.radius(x)
        u, daux = controller(x, R, aux, t), controller.aux_rate(x, R, aux, t)
        if u_limits is not None:
            u = jnp.clip(u, u_limits[0], u_limits[1])
        return (u if dist is None else u + dist(t)), daux

    def rhs(t, z, _):
        x, aux = z[:N] * s, z[N:]
        u, daux = volt(x, aux, t)
        return jnp.concatenate([plant.vector_field(x, pressure(t), u) / s, daux])

    def step(z, k):
        t = k * dt
        z_next = rosenbrock_integrate(rhs, t, z, dt / substeps, substeps, None, method, freeze_jacobian)
        return z_next, z

    z0 = jnp.concatenate([x0 / s, aux0])
    ts = jnp.arange(n) * dt
    if rtol is None:
        _, zs = jax.lax.scan(step, z0, jnp.arange(n))
    else:
        stops = jnp.sort(jnp.concatenate([controller.reference.breakpoints(), pressure.breakpoints()]
                                         + ([] if dist is None else [dist.breakpoints()])))
        zs, stats = rodas_solve(rhs, z0, ts, None, stops=stops, rtol=rtol, atol=rtol, max_steps=max(100_000, 20 * n))
        # a loop that ran out of steps or blew up ends in NaN (the callers' stability test)
        zs = jnp.where(stats.code == 0, zs, jnp.nan)
    xs = zs[:, :N] * s[None, :]
    us = jax.vmap(lambda z, t: volt(z[:N] * s, z[N:], t)[0])(zs, ts)
    Hd = jax.vmap(lambda x, t: controller.closed_loop_energy(x, t, plant))(xs, ts)
    return ClosedLoopRun(ts=ts, states=xs, radius=jax.vmap(plant.radius)(xs),
                         reference=jax.vmap(controller.reference)(ts), voltage=us,
                         current=jax.vmap(plant.current)(xs, us), pressure=jax.vmap(pressure)(ts), H_d=Hd)


class SampledController(AbstractController):
    """A controller on the rig at its sample rate: IDA-PBC or PID, fed by an observer
    (`Luenberger`, or the nonlinear `EKF`) or, with `observer=None`, by the true state
    (an ideal observer, which no real rig has; for comparison).

    **Arguments:**

    - `law`: any control law (`AbstractLaw`): `IDAPBC`, `PID`, ...
    - `observer`: `Luenberger`, `EKF` or None.
    - `pressure_feedforward`: IDA-PBC only — use the *measured* pressure, low-passed
      with time constant `pressure_filter` [s] (default 5 ms: a shorter one follows a
      step more closely and lets more of the sensor's noise into the voltage), in
      $Q^*(r^*, P(t))$ and in the observer's prediction, instead of the law's assumed
      pressure; with `pressure_rate` (default) also the rate at which that moves the
      target charge, $u \\mathrel{+}= R_s(r)\\,\\partial Q^*/\\partial P\\,\\dot P_f$ (the
      law alone lets the charge lag $Q^*$ by about $\\delta C_Q$ = 28 ms). An
      observer's pressure-offset estimate (`EKF`) is always added.
    """

    law: AbstractLaw
    observer: AbstractObserver | None
    pressure_feedforward: bool = eqx.field(static=True, default=False)
    pressure_filter: float = eqx.field(static=True, default=0.005)
    pressure_rate: bool = eqx.field(static=True, default=True)

    def __check_init__(self):
        _check_law(self.law)
        if self.pressure_feedforward and not self.law.measured_pressure:
            raise ControlError(f"pressure feed-forward needs a law that uses a measured pressure (IDA-PBC, through "
                               f"its Q*(r*, P)); {type(self.law).__name__} does not (the PID's feed-forward is its "
                               "static voltage: PID(feedforward=True))")
        if not self.pressure_filter > 0:
            raise ControlError(f"pressure_filter = {self.pressure_filter} s must be > 0")

    def init(self, rig: VirtualRig, y0: Measurement):
        ostate = self.observer.start(y0) if self.observer is not None else jnp.zeros(0)
        aux = self.law.aux0(y0.radius)
        # the estimate lives in the controller's model, which may have fewer creep branches than the plant
        x_hat = self.observer.estimate(ostate) if self.observer is not None else y0.true_state
        return ostate, aux, x_hat, jnp.asarray(y0.pressure, jnp.float64)

    def _pressure(self, P_f, t):
        return P_f if self.pressure_feedforward else self.law.pressure(t)

    def __call__(self, state, y: Measurement, rig: VirtualRig):
        ostate, aux, _, P_f = state
        dP_dt = jnp.zeros(())
        if self.pressure_feedforward:
            dP_dt = (y.pressure - P_f) / (self.pressure_filter + rig.dt)  # the filter's own rate
            P_f = P_f + rig.dt * dP_dt
        P_assumed = self._pressure(P_f, y.t)
        if self.observer is not None:
            ostate = self.observer.update(ostate, y)
            x_hat = self.observer.estimate(ostate)
            P_ctrl = P_assumed + self.observer.pressure_offset(ostate)
        else:
            x_hat, P_ctrl = y.true_state, P_assumed
        u = self.law(x_hat, y.radius, aux, y.t, P_ctrl)
        if self.pressure_feedforward and self.pressure_rate:
            u = u + self.law.pressure_rate_voltage(x_hat, y.t, P_ctrl, dP_dt)
        aux = aux + rig.dt * self.law.aux_rate(x_hat, y.radius, aux, y.t, P_ctrl)
        command = u / rig.amplifier.gain
        if self.observer is not None:
            u_applied = rig.amplifier(command, y.voltage_prev, rig.dt)
            ostate = self.observer.advance(ostate, u_applied, P_assumed)
        return (ostate, aux, x_hat, P_f), command


def run_on_rig(rig: VirtualRig, controller: SampledController, pressure, duration: float, *, key=None,
               blocked: bool = False, x0=None) -> ClosedLoopRun:
    """The sampled-data loop through the virtual rig (the paper's section 5 experiments):
    1 kHz, zero-order hold, amplifier range, sensor noise, breakdown guard, the observer
    in the loop. The integrator never steps across a sample instant."""
    n = _samples(duration, rig.sample_rate)
    pressure = as_input(pressure)
    concrete = not is_traced((rig, controller, pressure, key, x0))
    run = _rig_loop(rig, n, controller, pressure, blocked, key, x0, not concrete)
    if concrete and x0 is None:
        check_start(rig.tube, pressure, jnp.zeros(()), run.states)
    return run


@eqx.filter_jit
def _rig_loop(rig: VirtualRig, n: int, controller: SampledController, pressure, blocked: bool, key, x0,
              check: bool = True):
    """The rig's run and, along it, the law's reference and shaped energy: one compiled
    program per loop (computed outside it, the energy's few dozen operations would each be
    compiled on their own for every new horizon)."""
    run = rig.run(n, controller, pressure, blocked=blocked, key=key, x0=x0, check=check)
    law = controller.law
    xs_hat = run.controller_states[2]
    Hd = jax.vmap(lambda x, t: law.closed_loop_energy(x, t, rig.tube))(run.states, run.ts)
    return ClosedLoopRun(ts=run.ts, states=run.states, radius=run.true_radius,
                         reference=jax.vmap(law.reference)(run.ts), voltage=run.voltage,
                         current=run.current, pressure=run.true_pressure, H_d=Hd,
                         measured_radius=run.radius, estimates=xs_hat, tripped=run.tripped)


def step_metrics(run: ClosedLoopRun, *, band: float = 0.02, tail: float = 0.1) -> dict:
    """Rise time (10 → 90 % of the step), settling time (into ±`band` of the step around the final target, for good; NaN
    if not within the run — the creep residue of Remark 6 can keep IDA-PBC just outside
    a 2 % band for seconds), overshoot [% of the step], steady-state error (mean
    |R − R*| over the last `tail` of the run) [m], peak voltage [V], and `stable`: the
    run stays finite and ends near its target, calm (over the tail: within 25 % of the
    step of it, peak-to-peak under 10 % of the step)."""
    ts, R, ref = (np.asarray(a) for a in (run.ts, run.radius, run.reference))
    step = ref[-1] - ref[0]
    scale = abs(step) if step != 0 else 1e-3
    err = R - ref[-1]
    tol = band * scale
    outside = np.flatnonzero(np.abs(err) > tol)
    settled = bool(outside.size == 0 or outside[-1] < len(ts) - 1)
    settling = float(ts[outside[-1] + 1] - ts[0]) if outside.size and settled else (0.0 if settled else float("nan"))
    k = max(2, int(tail * len(ts)))
    finite = bool(np.all(np.isfinite(R)))
    if not finite:
        nan = float("nan")
        return {"rise_time_s": nan, "settling_time_s": nan, "overshoot_percent": nan, "steady_state_error_m": nan,
                "peak_voltage_V": float(np.nanmax(np.abs(np.asarray(run.voltage)))), "stable": False}
    over = float(max(0.0, np.max((R - ref[-1]) * np.sign(step))) / abs(step) * 100) if step != 0 else 0.0
    tail_err = np.abs(R[-k:] - ref[-k:])
    calm = float(np.ptp(R[-k:])) < 0.1 * scale
    progress = (R - ref[0]) / step if step != 0 else np.ones_like(R)
    t10 = ts[np.argmax(progress >= 0.1)] if np.any(progress >= 0.1) else np.nan
    t90 = ts[np.argmax(progress >= 0.9)] if np.any(progress >= 0.9) else np.nan
    return {
        "rise_time_s": float(t90 - t10),
        "settling_time_s": settling,
        "overshoot_percent": over,
        "steady_state_error_m": float(np.mean(tail_err)),
        "peak_voltage_V": float(np.max(np.abs(np.asarray(run.voltage)))),
        "stable": bool(calm and not (run.tripped is not None and np.any(np.asarray(run.tripped)))),
    }
