"""The tuning's plants and limits, and each plant's loop and its terms.

A batch of perturbed plants, the rig's limits, and per plant the loop's cost and the
soft peaks of its constrained quantities.

**Constraints.** On every plant of the batch and at every sample of the run:

- the electric field $u/h_a \\le$ `Limits.max_field` (default 0.9 × the film's 80 V/µm);
- the commanded voltage $\\le$ `Limits.max_voltage` (the amplifier's 10 kV; a command
  below 0 V is clipped by the amplifier to 0 V, which is safe, and is not constrained);
- optionally the slew rate $|\\Delta u|/\\Delta t \\le$ `Limits.slew_rate` and the
  overshoot $R - R^* \\le$ `Limits.max_overshoot`.

**Loops.** `loop="rig"` (default): the virtual rig at 1 kHz — zero-order hold, the
amplifier's range, the sensors' noise drawn from a fixed key (so that the objective is
deterministic; their rounding to the resolution is left out, as it would make the
objective piecewise constant), the breakdown guard — with the controller fed by an observer
(`"luenberger"`, the paper's, designed at the target; `"ekf"`; or `None`, the true
state). `loop="continuous"`: the controller inside the vector field (the paper's
simulations, `Tuning` of Fig. 12). The continuous loop cannot see the sampling: its
optimum drives the shaped charge dynamics ($\\delta C_Q$) down towards the 1 ms sample
period, where the sampled loop rings and trips the guard.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._control import SampledController, SmoothStep, simulate_closed_loop
from .._errors import ParameterError
from .._inputs import Constant
from .._model import Tube
from .._observe import EKF, Luenberger
from .._rig import VirtualRig
from .._statics import equilibrium, prestretch_pressure
from .._tuning import SWEEP_PARAMS, _scale_params, tracking_cost
from ..constants import BREAKDOWN_FIELD

# the barrier's weights, in units of the start's cost statistic, one L-BFGS run each
BARRIER_WEIGHTS = (1e-2, 1e-3, 1e-4)


OBSERVERS = ("luenberger", "ekf", None)


LOOPS = ("rig", "continuous")


class Limits(eqx.Module):
    """What a tuned loop must respect on every plant at every sample.

    - `max_field` [V/m]: the peak electric field $u/h_a$ (default 0.9 × 80 V/µm).
    - `max_voltage` [V]: the peak commanded voltage (default the amplifier's 10 kV).
    - `slew_rate` [V/s]: the peak $|\\Delta u|/\\Delta t$ (None: not constrained).
    - `max_overshoot` [m]: the peak of $R - R^*$ (None: not constrained).
    - `sharpness`: the soft maximum's temperature, in units of each limit.

    The values are arrays (a problem with other limits reuses its compilation); which
    limits are present is part of the problem's structure.
    """

    max_field: jax.Array
    max_voltage: jax.Array
    slew_rate: jax.Array | None
    max_overshoot: jax.Array | None
    sharpness: jax.Array

    def __init__(self, max_field=0.9 * BREAKDOWN_FIELD, max_voltage=10e3, slew_rate=None, max_overshoot=None,
                 sharpness=1e-3):
        for name, v in (("max_field", max_field), ("max_voltage", max_voltage), ("slew_rate", slew_rate),
                        ("max_overshoot", max_overshoot), ("sharpness", sharpness)):
            if v is not None and not (np.isfinite(v) and v > 0):
                raise ParameterError(f"limit {name} = {v} must be finite and > 0")
        if max_field > BREAKDOWN_FIELD:
            raise ParameterError(f"max_field = {max_field / 1e6:g} V/um is above the film's breakdown field "
                                 f"{BREAKDOWN_FIELD / 1e6:g} V/um")
        f64 = lambda v: None if v is None else jnp.asarray(v, jnp.float64)  # noqa: E731
        self.max_field, self.max_voltage = f64(max_field), f64(max_voltage)
        self.slew_rate, self.max_overshoot, self.sharpness = f64(slew_rate), f64(max_overshoot), f64(sharpness)

    @property
    def names(self) -> tuple:
        return ("field", "voltage") + (("slew",) if self.slew_rate is not None else ()) + \
            (("overshoot",) if self.max_overshoot is not None else ())

    def as_dict(self) -> dict:
        return {k: None if getattr(self, k) is None else float(getattr(self, k))
                for k in ("max_field", "max_voltage", "slew_rate", "max_overshoot", "sharpness")}


@dataclasses.dataclass(frozen=True)
class PlantSet:
    """The plants a controller is tuned or checked on: each row of `factors` scales the
    model's parameters `params` (the controller keeps the model's values). Each plant is
    pre-stretched to the scenario's radius by its own pressure, as on the rig."""

    factors: np.ndarray
    params: tuple = SWEEP_PARAMS
    label: str = "nominal"

    @classmethod
    def nominal(cls) -> PlantSet:
        return cls(np.ones((1, len(SWEEP_PARAMS))))

    @classmethod
    def corners(cls, spread: float = 0.1, params: Sequence[str] = SWEEP_PARAMS) -> PlantSet:
        """The ±spread set of Fig. 14: each parameter alone at −spread and +spread, and
        the nominal plant."""
        _check_spread(spread)
        f = np.ones((2 * len(params) + 1, len(params)))
        for j in range(len(params)):
            f[2 * j, j], f[2 * j + 1, j] = 1 - spread, 1 + spread
        return cls(f, tuple(params), f"±{spread * 100:g} % one at a time")

    @classmethod
    def monte_carlo(cls, n: int, seed: int, spread: float = 0.1, params: Sequence[str] = SWEEP_PARAMS) -> PlantSet:
        """`n` plants, each parameter uniform in ±spread, drawn from `seed`."""
        _check_spread(spread)
        if not (isinstance(n, int) and n >= 1):
            raise ParameterError(f"samples = {n!r} must be an integer >= 1")
        f = np.asarray(jax.random.uniform(jax.random.key(seed), (n, len(params)), minval=1 - spread,
                                          maxval=1 + spread))
        return cls(f, tuple(params), f"±{spread * 100:g} % Monte Carlo, {n} plants, seed {seed}")

    def __len__(self) -> int:
        return self.factors.shape[0]


def _check_spread(spread):
    if not (0 <= spread < 1):
        raise ParameterError(f"spread = {spread} must be in [0, 1)")


def _soft_max(x, tau):
    """$\\tau\\log\\sum e^{x/\\tau}$: smooth, never below max(x), at most τ log n above it."""
    return tau * jax.nn.logsumexp(x / tau)


def _run_member(factor, log_values, names, make_controller, model, params, scenario, target, loop, observer, noise,
                key, rounding=False):
    """One plant's closed loop to `target` [m] (in place of the scenario's, so that it can be
    traced): (ts, true radius, reference, applied voltage, commanded voltage, active
    thickness, tripped)."""
    plant = Tube(_scale_params(model.params, dict(zip(params, factor))), model.geometry)
    P_ctl = prestretch_pressure(model, scenario.prestretch)
    P = prestretch_pressure(plant, scenario.prestretch)
    ref = SmoothStep(scenario.prestretch, target, 0.0, scenario.rise)
    law = make_controller(dict(zip(names, jnp.exp(log_values))), model, ref, P_ctl)
    n = int(round(scenario.duration * scenario.rate)) + 1
    x0 = equilibrium(plant, P, 0.0, check=False)
    if loop == "continuous":
        run = simulate_closed_loop(plant, law, Constant(P), scenario.duration, rate=scenario.rate,
                                   substeps=scenario.substeps, x0=x0)
        ts, R, u, xs = run.ts, run.radius, run.voltage, run.states
        u_cmd, tripped = u, jnp.zeros((), bool)
    else:
        rig = VirtualRig(tube=plant, sample_rate=scenario.rate)
        # the sensors' rounding as a traced switch: one compiled program with and without it
        keep = jnp.asarray(rounding, jnp.float64)
        rig = eqx.tree_at(lambda r: (r.radius_sensor.resolution, r.pressure_sensor.resolution,
                                     r.current_sensor.resolution), rig,
                          (keep * rig.radius_sensor.resolution, keep * rig.pressure_sensor.resolution,
                           keep * rig.current_sensor.resolution))
        rig = rig if noise else rig.noiseless()
        # the target's reachability on the model is checked on the host (`_target_apart`)
        obs = (Luenberger.design(model, target, P_ctl, rig.dt, check=False) if observer == "luenberger"
               else EKF.design(model, rig.dt) if observer == "ekf" else None)
        run = rig.run(n, SampledController(law, obs), Constant(P), key=key, x0=x0)
        ts, R, u, xs = run.ts, run.true_radius, run.voltage, run.states
        u_cmd, tripped = run.command * rig.amplifier.gain, jnp.any(run.tripped)
    ha = jax.vmap(lambda x: plant.kinematics(x[0]).ha)(xs)
    return ts, R, jax.vmap(ref)(ts), u, u_cmd, ha, tripped


def _member_terms(factor, log_values, names, make_controller, model, params, scenario, target, loop, observer, noise,
                  key, limits: Limits, rounding=False):
    """Cost (30), the soft and the true peaks of each constraint in units of its limit,
    the guard's trip, and the step's metrics of one plant's loop to `target` [m]."""
    ts, R, ref, u, u_cmd, ha, tripped = _run_member(factor, log_values, names, make_controller, model, params,
                                                    scenario, target, loop, observer, noise, key, rounding)
    u_amp = jnp.clip(u_cmd, 0.0, limits.max_voltage)
    ratios = {"field": u_amp / ha / limits.max_field, "voltage": u_cmd / limits.max_voltage}
    if limits.slew_rate is not None:
        du = (u[1:] - u[:-1]) / (ts[1:] - ts[:-1])
        ratios["slew"] = jnp.sqrt(du**2 + (1e-3 * limits.slew_rate) ** 2) / limits.slew_rate
    if limits.max_overshoot is not None:
        ratios["overshoot"] = (R - target) / limits.max_overshoot
    soft = jnp.stack([_soft_max(ratios[c], limits.sharpness) for c in limits.names])
    peak = jnp.stack([jnp.max(ratios[c]) for c in limits.names])
    cost = tracking_cost(ts, R, ref, u)
    k = max(2, ts.shape[0] // 10)
    tail = R[-k:] - target
    step = jnp.abs(target - scenario.prestretch)
    stable = (jnp.all(jnp.isfinite(R)) & ~tripped & (jnp.max(tail) - jnp.min(tail) < 0.1 * step)
              & (jnp.max(jnp.abs(tail)) < 0.25 * step))
    metrics = {"cost": cost, "steady_state_error_m": jnp.mean(jnp.abs(tail)),
               "overshoot_m": jnp.maximum(jnp.max(R - target), 0.0),
               "peak_field_V_per_m": jnp.max(u_amp / ha), "peak_voltage_V": jnp.max(u_cmd),
               "tripped": tripped, "stable": stable}
    return cost, soft, peak, tripped, metrics


def statistic(costs, kind: str = "mean"):
    """The batch's cost statistic: `"mean"`, `"quantile:q"` (e.g. `"quantile:0.95"`) or
    `"cvar:a"` (the mean of the worst 1 − a of the plants, e.g. `"cvar:0.9"`)."""
    name, _, arg = kind.partition(":")
    if name == "mean":
        return jnp.mean(costs)
    q = float(arg)
    if name == "quantile":
        return jnp.quantile(costs, q)
    k = max(1, int(np.ceil((1 - q) * costs.shape[0])))
    return jnp.mean(jnp.sort(costs)[-k:])


def _check_statistic(kind: str):
    name, _, arg = kind.partition(":")
    ok = name == "mean" and not arg
    if name in ("quantile", "cvar"):
        try:
            ok = 0 <= float(arg) < 1 or (name == "quantile" and float(arg) == 1)
        except ValueError:
            ok = False
    if not ok:
        raise ParameterError(f"statistic {kind!r}: choose 'mean', 'quantile:q' (0 <= q <= 1) or 'cvar:a' "
                             "(0 <= a < 1)")
