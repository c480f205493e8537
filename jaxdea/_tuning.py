"""Differentiable controller tuning (cost (30), Fig. 12) and vectorised robustness
studies (Fig. 14, Monte Carlo), sharded over all JAX devices.

Cost (30) of SPEC §5 on the closed loop sampled at `ts`:
$f = \\int_0^{t_f} t\\,|r - r^*|/10^{-4}\\,dt + \\int_0^{t_f} |\\dot u|^2/10^8\\,dt$.
For gradients $|e|$ is smoothed to $\\sqrt{e^2 + \\epsilon^2}$ with $\\epsilon$ = 1 nm
(a change of the ITAE term below $t_f^2\\epsilon/2\\cdot10^4$, i.e. < 1e-4 for
t_f = 3 s) and $\\dot u$ is the first difference of the 1 kHz samples (the control of
the continuous loop is smooth; on the rig it is what the amplifier sees); both
integrals use the trapezoidal rule.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._control import IDAPBC, PAPER_CQ, PAPER_DELTA, SmoothStep, _closed_loop
from ._errors import ParameterError
from ._inputs import Constant
from ._model import Tube
from ._params import TubeParams
from ._statics import equilibrium, prestretch_pressure

SWEEP_PARAMS = ("K1", "C1", "C2", "C3", "eps_r", "rho_s", "rho_p")
BREAKDOWN_FIELD = 80e6


def cost30(ts, radius, reference, voltage, *, eps: float = 1e-9):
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


def loop_cost(log_gains, plant: Tube, model: Tube, scenario: Scenario, pressure=None):
    """Cost (30) of the IDA-PBC loop with gains `exp(log_gains) = (C_Q, δ)`;
    differentiable in the gains and in the plant."""
    P = prestretch_pressure(plant, scenario.prestretch) if pressure is None else pressure
    ref = SmoothStep(scenario.prestretch, scenario.target, 0.0, scenario.rise)
    ctl = IDAPBC(model, ref, P, C_Q=jnp.exp(log_gains[0]), delta=jnp.exp(log_gains[1]))
    n = int(round(scenario.duration * scenario.rate)) + 1
    run = _closed_loop(plant, ctl, Constant(P), n, 1.0 / scenario.rate, scenario.substeps, None, None, "rodas4")
    return cost30(run.ts, run.radius, run.reference, run.voltage)


_cost_jit = eqx.filter_jit(loop_cost)


@eqx.filter_jit
def _cost_and_grad_jit(log_gains, plant, model, scenario):
    # two gains: forward mode (one pass carrying both tangents) compiles several times
    # faster than reverse mode through the scan and gives the same exact gradient
    return loop_cost(log_gains, plant, model, scenario), jax.jacfwd(loop_cost)(log_gains, plant, model, scenario)


@dataclasses.dataclass
class TuneResult:
    method: str
    C_Q: float
    delta: float
    cost: float
    history: list[dict]  # per iteration: cost, C_Q, delta, evaluations (forward-run equivalents)
    forward_evaluations: float
    seconds: float
    gradient_cost_ratio: float | None = None


def tune(scenario: Scenario = Scenario(), *, plant: Tube | None = None, model: Tube | None = None,
         start=(PAPER_CQ * 3, PAPER_DELTA * 3), method: str = "gradient", steps: int = 60,
         learning_rate: float = 0.1, tol: float = 1e-6, progress: Callable[[str], None] | None = None) -> TuneResult:
    """Tune (C_Q, δ) on cost (30): `"gradient"` (optax Adam on log C_Q, log δ, exact
    gradients by forward mode through the fixed-step closed loop) or `"nelder-mead"`
    (scipy, the paper's method) from the same start. Evaluations are counted in
    forward-run equivalents (a gradient counts as its measured cost)."""
    import optax

    plant = Tube() if plant is None else plant
    model = plant if model is None else model
    if not (start[0] > 0 and start[1] > 0):
        raise ParameterError(f"start C_Q = {start[0]}, delta = {start[1]} must both be > 0")
    x0 = jnp.log(jnp.asarray(start, jnp.float64))
    # module-level compiled functions: a second tuning of the same scenario (the other
    # method, another start) reuses the compilation
    f = lambda lg: _cost_jit(lg, plant, model, scenario)  # noqa: E731
    vg = lambda lg: _cost_and_grad_jit(lg, plant, model, scenario)  # noqa: E731
    # measured cost of a gradient in forward runs (after compilation)
    f(x0).block_until_ready()
    vg(x0)[0].block_until_ready()
    t = time.perf_counter()
    for _ in range(3):
        f(x0).block_until_ready()
    t_f = (time.perf_counter() - t) / 3
    t = time.perf_counter()
    for _ in range(3):
        vg(x0)[0].block_until_ready()
    ratio = (time.perf_counter() - t) / 3 / t_f
    history = []
    t0 = time.perf_counter()
    if method == "gradient":
        opt = optax.adam(learning_rate)
        state = opt.init(x0)
        x, evals = x0, 0.0
        best = (np.inf, x0)
        for k in range(steps):
            v, g = vg(x)
            evals += ratio
            v = float(v)
            history.append({"iteration": k, "cost": v, "C_Q": float(jnp.exp(x[0])), "delta": float(jnp.exp(x[1])),
                            "evaluations": evals})
            if v < best[0]:
                best = (v, x)
            if progress and k % 5 == 0:
                progress(f"gradient step {k}: cost {v:.6g}, C_Q {float(jnp.exp(x[0])):.4g} F, "
                         f"delta {float(jnp.exp(x[1])):.4g} Ohm")
            if k > 5 and abs(history[-2]["cost"] - v) < tol * v and float(jnp.max(jnp.abs(g))) < 1e-2 * v:
                break
            upd, state = opt.update(g, state)
            x = optax.apply_updates(x, upd)
        cost, xb = best
        return TuneResult("gradient", float(jnp.exp(xb[0])), float(jnp.exp(xb[1])), cost, history, evals,
                          time.perf_counter() - t0, ratio)
    if method == "nelder-mead":
        import scipy.optimize

        count = [0]

        def fun(z):
            v = float(f(jnp.asarray(z)))
            count[0] += 1
            history.append({"iteration": count[0], "cost": v, "C_Q": float(np.exp(z[0])), "delta": float(np.exp(z[1])),
                            "evaluations": float(count[0])})
            if progress and count[0] % 10 == 0:
                progress(f"Nelder-Mead evaluation {count[0]}: cost {v:.6g}")
            return v

        out = scipy.optimize.minimize(fun, np.asarray(x0), method="Nelder-Mead",
                                      options={"maxfev": steps * 4, "xatol": 1e-4, "fatol": tol})
        return TuneResult("nelder-mead", float(np.exp(out.x[0])), float(np.exp(out.x[1])), float(out.fun), history,
                          float(count[0]), time.perf_counter() - t0, ratio)
    raise ParameterError(f"unknown tuning method {method!r}; choose 'gradient' or 'nelder-mead'")


# --- robustness ------------------------------------------------------------------------


def _scale_params(params: TubeParams, factors: dict) -> TubeParams:
    return dataclasses.replace(params, **{k: getattr(params, k) * v for k, v in factors.items()})


def loop_metrics(plant: Tube, model: Tube, scenario: Scenario, C_Q, delta, *, keep_pressure: bool = False,
                 nominal_pressure=None):
    """Metrics of one IDA-PBC loop as JAX scalars (vmap-able): steady-state error [m]
    (mean |R − R*| over the last 10 %), overshoot [m], peak voltage [V], peak field
    [V/m], stable (finite and calm tail), cost (30)."""
    # the controller keeps the identified values, the pressure it was designed for included
    P_ctl = prestretch_pressure(model, scenario.prestretch) if nominal_pressure is None else nominal_pressure
    # default: the rig sets the pre-stretch by the measured radius, each plant its own pressure
    P = jnp.where(keep_pressure, P_ctl, prestretch_pressure(plant, scenario.prestretch))
    ref = SmoothStep(scenario.prestretch, scenario.target, 0.0, scenario.rise)
    ctl = IDAPBC(model, ref, P_ctl, C_Q=C_Q, delta=delta)
    n = int(round(scenario.duration * scenario.rate)) + 1
    x0 = equilibrium(plant, P, 0.0, check=False)
    run = _closed_loop(plant, ctl, Constant(P), n, 1.0 / scenario.rate, scenario.substeps, x0, None, "rodas4")
    k = max(2, n // 10)
    err = run.radius - scenario.target
    tail = err[-k:]
    field = run.voltage / jax.vmap(lambda x: plant.kinematics(x[0]).ha)(run.states)
    finite = jnp.all(jnp.isfinite(run.radius))
    step = abs(scenario.target - scenario.prestretch)
    return {
        "steady_state_error_m": jnp.mean(jnp.abs(tail)),
        "overshoot_m": jnp.maximum(jnp.max(err), 0.0),
        "peak_voltage_V": jnp.max(jnp.abs(run.voltage)),
        "peak_field_V_per_m": jnp.max(jnp.abs(field)),
        "stable": finite & (jnp.max(tail) - jnp.min(tail) < 0.1 * step),
        "start_radius_m": run.radius[0],
        "cost": cost30(run.ts, run.radius, run.reference, run.voltage),
    }


@eqx.filter_jit
def _vmapped(member, batch, args):
    return jax.vmap(lambda b: member(b, *args))(batch)


def _sharded_vmap(member, batch, args, *, shard: bool = True):
    """`vmap(member)(batch, *args)` (one compilation per member and shapes), with the
    batch axis sharded over all devices (padded to a multiple of the device count).
    Equal to the unsharded result to round-off."""
    n = jax.tree_util.tree_leaves(batch)[0].shape[0]
    devices = jax.devices()
    if not shard or len(devices) == 1:
        return _vmapped(member, batch, args)
    pad = (-n) % len(devices)
    padded = jax.tree_util.tree_map(lambda a: jnp.concatenate([a, jnp.repeat(a[-1:], pad, axis=0)]), batch)
    mesh = jax.sharding.Mesh(np.array(devices), ("batch",))
    sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("batch"))
    out = _vmapped(member, jax.device_put(padded, sharding), args)
    return jax.tree_util.tree_map(lambda a: a[:n], out)


def _scaled_member(factors, model, params, scenario, C_Q, delta, keep, P_nom):
    plant = Tube(_scale_params(model.params, dict(zip(params, factors))), model.geometry)
    return loop_metrics(plant, model, scenario, C_Q, delta, keep_pressure=keep, nominal_pressure=P_nom)


def fig14_sweep(model: Tube | None = None, scenario: Scenario = Scenario(), *, spread: float = 0.1,
                C_Q=PAPER_CQ, delta=PAPER_DELTA, keep_pressure: bool = False, params: Sequence[str] = SWEEP_PARAMS,
                shard: bool = True) -> dict:
    """Fig. 14: each of `params` of the plant at −spread and +spread (the controller
    keeps the nominal values), all 2·len(params) loops in one vmapped call."""
    model = Tube() if model is None else model
    factors = np.ones((2 * len(params), len(params)))
    for j in range(len(params)):
        factors[2 * j, j], factors[2 * j + 1, j] = 1 - spread, 1 + spread
    factors = np.vstack([factors, np.ones(len(params))])  # the last member is the nominal plant
    P_nom = prestretch_pressure(model, scenario.prestretch)
    args = (model, tuple(params), scenario, C_Q, delta, jnp.asarray(keep_pressure), P_nom)
    both = _sharded_vmap(_scaled_member, jnp.asarray(factors), args, shard=shard)
    out = jax.tree_util.tree_map(lambda a: a[:-1], both)
    nominal = jax.tree_util.tree_map(lambda a: a[-1], both)
    labels = [f"{p} {sign}{spread * 100:g}%" for p in params for sign in ("-", "+")]
    return {"labels": labels, "metrics": jax.tree_util.tree_map(np.asarray, out),
            "nominal": jax.tree_util.tree_map(np.asarray, nominal), "keep_pressure": bool(keep_pressure)}


def monte_carlo(n: int, key, model: Tube | None = None, scenario: Scenario = Scenario(), *, spread: float = 0.1,
                C_Q=PAPER_CQ, delta=PAPER_DELTA, params: Sequence[str] = SWEEP_PARAMS, keep_pressure: bool = False,
                shard: bool = True, chunk: int = 2500):
    """N joint perturbations (each parameter uniform in ±spread), in vmapped chunks of
    `chunk` loops (each sharded over the devices). Returns the factors and metrics."""
    model = Tube() if model is None else model
    factors = np.asarray(jax.random.uniform(key, (n, len(params)), minval=1 - spread, maxval=1 + spread))
    P_nom = prestretch_pressure(model, scenario.prestretch)

    args = (model, tuple(params), scenario, C_Q, delta, jnp.asarray(keep_pressure), P_nom)
    outs = []
    for i in range(0, n, chunk):
        outs.append(jax.tree_util.tree_map(np.asarray, _sharded_vmap(_scaled_member, jnp.asarray(factors[i:i + chunk]),
                                                                     args, shard=shard)))
    metrics = {k: np.concatenate([o[k] for o in outs]) for k in outs[0]}
    return factors, metrics


def sensitivities(model: Tube | None = None, scenario: Scenario = Scenario(), *, C_Q=PAPER_CQ, delta=PAPER_DELTA,
                  params: Sequence[str] = SWEEP_PARAMS) -> dict:
    """d(metric)/d(log parameter) of the plant at the nominal point, by forward mode:
    a cheap cross-check of the sweep (a 10 % change moves a metric by ~0.1 × this)."""
    model = Tube() if model is None else model

    def metrics(logf):
        plant = Tube(_scale_params(model.params, dict(zip(params, jnp.exp(logf)))), model.geometry)
        m = loop_metrics(plant, model, scenario, C_Q, delta)
        return jnp.stack([m["steady_state_error_m"], m["peak_voltage_V"], m["cost"]])

    J = np.asarray(jax.jit(jax.jacfwd(metrics))(jnp.zeros(len(params))))
    return {"params": list(params), "metrics": ["steady_state_error_m", "peak_voltage_V", "cost"],
            "d_metric_d_log_param": J.tolist()}
