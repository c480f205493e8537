"""Batches of perturbed plants in one compiled call: the one-at-a-time ±10 % sweep, Monte Carlo and the sensitivities.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._control import IDAPBC, SmoothStep, simulate_closed_loop
from .._inputs import Constant
from .._misc import map_batch
from .._model import Tube
from .._params import TubeParams
from .._statics import equilibrium, prestretch_pressure
from ..constants import PAPER_CQ, PAPER_DELTA
from ._costs import Scenario, tracking_cost

SWEEP_PARAMS = ("K1", "C1", "C2", "C3", "eps_r", "rho_s", "rho_p")


# the sweeps' loops: adaptive RODAS4 at this tolerance on the scaled states (its metrics
# agree with the fixed 0.5 ms steps' well below a nanometre; `benchmarks/bench_sweep.py`)
SWEEP_RTOL = 1e-7


def _scale_params(params: TubeParams, factors: dict) -> TubeParams:
    return dataclasses.replace(params, **{k: getattr(params, k) * v for k, v in factors.items()})


def loop_metrics(plant: Tube, model: Tube, scenario: Scenario, C_Q, delta, *, keep_pressure: bool = False,
                 nominal_pressure=None, rtol: float | None = SWEEP_RTOL):
    """Metrics of one IDA-PBC loop as JAX scalars (vmap-able): steady-state error [m]
    (mean |R − R*| over the last 10 %), overshoot [m], peak voltage [V], peak field
    [V/m], stable (finite and calm tail), cost (30).

    The loop is integrated by the adaptive RODAS4 at `rtol` (`simulate_closed_loop`);
    `rtol=None` gives the scenario's fixed steps instead."""
    # the controller keeps the identified values, the pressure it was designed for included
    P_ctl = prestretch_pressure(model, scenario.prestretch) if nominal_pressure is None else nominal_pressure
    # default: the rig sets the pre-stretch by the measured radius, each plant its own pressure
    P = jnp.where(keep_pressure, P_ctl, prestretch_pressure(plant, scenario.prestretch))
    ref = SmoothStep(scenario.prestretch, scenario.target, 0.0, scenario.rise)
    ctl = IDAPBC(model, ref, P_ctl, C_Q=C_Q, delta=delta)
    x0 = equilibrium(plant, P, 0.0, check=False)
    run = simulate_closed_loop(plant, ctl, Constant(P), scenario.duration, rate=scenario.rate,
                               substeps=scenario.substeps, x0=x0, rtol=rtol)
    n = run.ts.shape[0]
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
        "cost": tracking_cost(run.ts, run.radius, run.reference, run.voltage),
    }


def _members(member, batch, args):
    return map_batch(lambda b: member(b, *args), batch)


@eqx.filter_jit
def _vmapped(member, batch, args):
    return _members(member, batch, args)


def _sharded_vmap(member, batch, args, *, shard: bool = True):
    """`member(b, *args)` for every `b` of `batch` (one compilation per member and
    shapes), the batch axis split over all devices (padded to a multiple of the device
    count); on each device the members run as `batch_mode` says. Equal to the unsharded
    result to round-off.

    Multi-host (after `jax.distributed.initialize()`): `jax.devices()` are then the
    devices of every process; each process builds the same batch (same seed) and puts
    only its own shards (`make_array_from_callback`), and the metrics are gathered to
    every process at the end."""
    n = jax.tree_util.tree_leaves(batch)[0].shape[0]
    devices = jax.devices()
    if not shard or len(devices) == 1:
        return _vmapped(member, batch, args)
    pad = (-n) % len(devices)
    padded = jax.tree_util.tree_map(lambda a: np.concatenate([np.asarray(a),
                                                              np.repeat(np.asarray(a)[-1:], pad, axis=0)]),
                                    batch)
    mesh = jax.sharding.Mesh(np.array(devices), ("batch",))
    spec = jax.sharding.PartitionSpec("batch")
    sharding = jax.sharding.NamedSharding(mesh, spec)
    placed = jax.tree_util.tree_map(lambda a: jax.make_array_from_callback(a.shape, sharding, lambda idx: a[idx]),
                                    padded)
    out = _sharded(member, placed, args, mesh)
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        out = multihost_utils.process_allgather(out, tiled=True)
    return jax.tree_util.tree_map(lambda a: a[:n], out)


@eqx.filter_jit
def _sharded(member, batch, args, mesh):
    spec = jax.sharding.PartitionSpec("batch")
    # check_vma=False: the Jacobian is built from a replicated identity (linearize + vmap)
    local = jax.shard_map(lambda b: _members(member, b, args), mesh=mesh, in_specs=spec, out_specs=spec,
                          check_vma=False)
    return local(batch)


def _scaled_member(factors, model, params, scenario, C_Q, delta, keep, P_nom, rtol=SWEEP_RTOL):
    plant = Tube(_scale_params(model.params, dict(zip(params, factors))), model.geometry)
    return loop_metrics(plant, model, scenario, C_Q, delta, keep_pressure=keep, nominal_pressure=P_nom, rtol=rtol)


def one_at_a_time_sweep(model: Tube | None = None, scenario: Scenario = Scenario(), *, spread: float = 0.1,
                C_Q=PAPER_CQ, delta=PAPER_DELTA, keep_pressure: bool = False, params: Sequence[str] = SWEEP_PARAMS,
                shard: bool = True, rtol: float | None = SWEEP_RTOL) -> dict:
    """Fig. 14: each of `params` of the plant at −spread and +spread (the controller
    keeps the nominal values), all 2·len(params) loops in one compiled call (see
    `batch_mode`; `rtol` as in `loop_metrics`)."""
    model = Tube() if model is None else model
    factors = np.ones((2 * len(params), len(params)))
    for j in range(len(params)):
        factors[2 * j, j], factors[2 * j + 1, j] = 1 - spread, 1 + spread
    factors = np.vstack([factors, np.ones(len(params))])  # the last member is the nominal plant
    P_nom = prestretch_pressure(model, scenario.prestretch)
    args = (model, tuple(params), scenario, C_Q, delta, jnp.asarray(keep_pressure), P_nom, rtol)
    both = _sharded_vmap(_scaled_member, jnp.asarray(factors), args, shard=shard)
    out = jax.tree_util.tree_map(lambda a: a[:-1], both)
    nominal = jax.tree_util.tree_map(lambda a: a[-1], both)
    labels = [f"{p} {sign}{spread * 100:g}%" for p in params for sign in ("-", "+")]
    return {"labels": labels, "metrics": jax.tree_util.tree_map(np.asarray, out),
            "nominal": jax.tree_util.tree_map(np.asarray, nominal), "keep_pressure": bool(keep_pressure)}


def monte_carlo(n: int, key, model: Tube | None = None, scenario: Scenario = Scenario(), *, spread: float = 0.1,
                C_Q=PAPER_CQ, delta=PAPER_DELTA, params: Sequence[str] = SWEEP_PARAMS, keep_pressure: bool = False,
                shard: bool = True, chunk: int = 2500, progress: Callable[[str], None] | None = None,
                rtol: float | None = SWEEP_RTOL):
    """N joint perturbations (each parameter uniform in ±spread), in compiled chunks of
    `chunk` loops (each sharded over the devices, see `batch_mode`; `progress` hears of
    each chunk; `rtol` as in `loop_metrics`). Returns the factors and metrics."""
    model = Tube() if model is None else model
    factors = np.asarray(jax.random.uniform(key, (n, len(params)), minval=1 - spread, maxval=1 + spread))
    P_nom = prestretch_pressure(model, scenario.prestretch)

    args = (model, tuple(params), scenario, C_Q, delta, jnp.asarray(keep_pressure), P_nom, rtol)
    outs = []
    t0 = time.perf_counter()
    for i in range(0, n, chunk):
        outs.append(jax.tree_util.tree_map(np.asarray, _sharded_vmap(_scaled_member, jnp.asarray(factors[i:i + chunk]),
                                                                     args, shard=shard)))
        if progress:
            done = min(n, i + chunk)
            progress(f"Monte Carlo: {done}/{n} loops, {time.perf_counter() - t0:.0f} s")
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
