"""Replaying an `Experiment` through the model: the start at rest, the fixed-step RODAS4 run, the
validation error and the fit figure."""

from __future__ import annotations

import math
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._integrate import rosenbrock_integrate
from .._model import Tube
from .._records import Record
from .._statics import equilibrium
from ._experiment import Experiment, experiment_from_record

SETTLE_NEWTON = 5  # Newton steps to a closed syringe's starting pressure (from the first sample's noise)


def replay_substeps(ts, max_step: float = 1e-3, decimated: bool = False) -> int:
    """RODAS4 steps per sample interval for replaying a record: at most `max_step` per
    step, except that slow records (sampled at 200 Hz or slower: the Θ1 ramp) and records
    fitted as block means where they are slow (`decimated`) take one L-stable step per
    interval, at most 10 ms."""
    slow = decimated or float(np.median(np.diff(np.asarray(ts)))) > 5e-3
    return substeps_for(ts, max(max_step, 1e-2) if slow else max_step)


def substeps_for(ts, max_step: float = 1e-3) -> int:
    """Integrator steps per sample interval so that no step exceeds `max_step`."""
    dt_max = float(np.max(np.diff(np.asarray(ts))))
    return max(1, int(math.ceil(dt_max / max_step - 1e-9)))


def replay(tube: Tube, exp: Experiment, substeps: int = 1, method: str = "rodas4", freeze_jacobian: bool = False,
           pressure_offset=0.0, pressure_slope=0.0):
    """Simulate `exp` on `tube` (see `replay_states`): (radius, current) at the record's
    sample times."""
    xs = replay_states(tube, exp, substeps, method, freeze_jacobian, pressure_offset, pressure_slope)
    return jax.vmap(tube.radius)(xs), jax.vmap(tube.current)(xs, exp.voltage)


def replay_states(tube: Tube, exp: Experiment, substeps: int = 1, method: str = "rodas4",
                  freeze_jacobian: bool = False, pressure_offset=0.0, pressure_slope=0.0):
    """Simulate `exp` on `tube` with `substeps` RODAS4 steps per sample interval: the
    states at the record's sample times. `freeze_jacobian`: the cheap
    forward-mode tangent of `rosenbrock_step` (the same values). `pressure_offset` [Pa]:
    added to a closed syringe's gas law (the level the fits estimate per record);
    `pressure_slope`: the law's slope b scaled by 1 + this, about the record's mean swept
    volume (so level and slope do not trade)."""
    ts = exp.ts
    n = ts.shape[0]
    s = tube.state_scale()
    if exp.closed_syringe:
        a, b, p_atm, v_mean = exp.gas[0], exp.gas[1], exp.gas[2], exp.gas[3]

        def gas(r):
            return 1.0 / (a + b * v_mean + b * (1.0 + pressure_slope) * (tube.swept_volume(r) - v_mean)) - p_atm \
                + pressure_offset

        # the start: at rest on the gas law, the root of g(P) = gas(r_eq(P)) - P, by Newton's
        # method on P from the measured first pressure. The plain iteration P ← gas(r_eq(P))
        # contracts only by the syringe's stiffness times the tube's compliance, slowly at
        # the pre-stretch, so what it leaves would follow the first sample's noise and start
        # a transient the creep branches would fit. In a loop, so that the equilibrium (the
        # largest piece of this program) is traced and compiled once
        def settle(_, carry):
            P, _x = carry
            x, dx = jax.jvp(lambda P: equilibrium(tube, P, exp.voltage[0], check=False), (P,), (jnp.ones_like(P),))
            g, dg = jax.jvp(gas, (x[0],), (dx[0],))
            return P + (g - P) / (1.0 - dg), x

        P_start = jnp.asarray(exp.pressure[0] + pressure_offset, jnp.float64)
        x_start = jnp.zeros(tube.n_state, jnp.float64)
        _, x0 = jax.lax.fori_loop(0, SETTLE_NEWTON, settle, (P_start, x_start))
    else:
        x0 = equilibrium(tube, exp.pressure[0], exp.voltage[0], check=False)

    def rhs(t, z, seg):
        t0, t1, P0, P1, u0, u1 = seg
        w = (t - t0) / (t1 - t0)
        P = gas(z[0] * s[0]) if exp.closed_syringe else P0 + (P1 - P0) * w
        u = u0 if exp.zoh else u0 + (u1 - u0) * w
        return tube.vector_field(z * s, P, u) / s

    def step(z, k):
        seg = (ts[k], ts[k + 1], exp.pressure[k], exp.pressure[k + 1], exp.voltage[k], exp.voltage[k + 1])
        h = (ts[k + 1] - ts[k]) / substeps
        z1 = rosenbrock_integrate(rhs, ts[k], z, h, substeps, seg, method, freeze_jacobian)
        return z1, z1

    _, zs = jax.lax.scan(step, x0 / s, jnp.arange(n - 1))
    return jnp.concatenate([x0[None, :], zs * s[None, :]])


def validation_rmse(tube: Tube, records: Sequence[Record], *, max_step: float = 1e-3) -> list[dict]:
    """RMSE of radius and current per record (the paper's Table 2)."""
    out = []
    for rec in records:
        e = experiment_from_record(rec, fit_rate=None)
        R, i = eqx.filter_jit(replay)(tube, e, replay_substeps(e.ts, max_step))
        row = {"record": rec.metadata.get("condition") or rec.path or "record",
               "rmse_radius_m": float(jnp.sqrt(jnp.mean((R - e.radius) ** 2)))}
        if rec.has("current_A"):
            row["rmse_current_A"] = float(jnp.sqrt(jnp.mean((i - e.current) ** 2)))
        out.append(row)
    return out


def plot_fit(tube: Tube, record: Record, path: str, *, overwrite: bool = False) -> None:
    """Measured against simulated radius (and current) of one record (cf. Figs. 5b, 6b, 7, 9)."""
    from .._misc import check_overwrite
    from .._plot import plot_fits

    check_overwrite(path, overwrite)
    e = experiment_from_record(record, fit_rate=None)
    R, i = eqx.filter_jit(replay)(tube, e, replay_substeps(e.ts))
    panels = [{"t": record.time, "measured": record.radius * 100, "model": np.asarray(R) * 100,
               "ylabel": "radius R [cm]", "title": record.metadata.get("condition", record.path or "record")}]
    if record.has("current_A"):
        panels.append({"t": record.time, "measured": record.current * 1e3, "model": np.asarray(i) * 1e3,
                       "ylabel": "current i [mA]"})
    plot_fits(path, panels, sharex=True, overwrite=overwrite)
