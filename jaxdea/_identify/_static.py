"""The static start of Θ1: the force balance of the ramps solved for the Yeoh constants."""

from __future__ import annotations

from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._model import Tube
from .._params import TubeParams
from ._experiment import Experiment

_STATIC_NAMES = ("K1", "C1", "C2", "C3")


@eqx.filter_jit
def _static_basis(start: Tube, r):
    """At each r: ∂P/∂(K1, C1, C2, C3) of the static pressure (exact: P is linear in them)
    and ∂P/∂r, at `start`'s values."""
    q0 = jnp.stack([jnp.asarray(getattr(start.params, nm), jnp.float64) for nm in _STATIC_NAMES])

    def pressure(q, r):
        params = eqx.tree_at(lambda p: [getattr(p, nm) for nm in _STATIC_NAMES], start.params, list(q))
        tube = Tube(params, start.geometry)
        return jax.grad(tube.elastic_energy)(r) / tube.surface(r)

    basis = jax.vmap(jax.jacfwd(pressure), in_axes=(None, 0))(q0, r)
    stiffness = jax.vmap(jax.grad(pressure, argnums=1), in_axes=(None, 0))(q0, r)
    return basis, stiffness


def creep_lag_force(radius, ts, params: TubeParams) -> np.ndarray:
    """The force the dashpots carry when the tube follows `radius` [m] at `ts`: η0 ṙ plus
    each branch's k_j d_j, with ḋ_j = ṙ − (k_j/η_j) d_j from rest, integrated exactly for
    ṙ held over each sample interval. ṙ comes from the radius smoothed over about 50 ms
    (Savitzky–Golay), so a sensor's noise does not enter as a force."""
    import scipy.signal

    t, R = np.asarray(ts, float), np.asarray(radius, float)
    dt = np.diff(t)
    n = int(round(0.05 / float(np.median(dt)))) | 1
    if 5 <= n < R.size:
        R = scipy.signal.savgol_filter(R, n, 2, mode="interp")
    rdot = np.gradient(R, t)
    force = float(params.eta0) * rdot
    for k, eta in zip(np.asarray(params.k, float), np.asarray(params.eta, float)):
        tau = eta / k
        a = np.exp(-dt / tau)
        gain = tau * (1 - a) * rdot[:-1]
        d = np.zeros_like(R)
        for j in range(dt.size):  # d_{j+1} = a_j d_j + τ(1 − a_j) ṙ_j
            d[j + 1] = a[j] * d[j] + gain[j]
        force += k * d
    return force


def static_start(exps: Sequence[Experiment], start: Tube, *, sigma_radius: float = 1e-6,
                 creep_lag: bool = True) -> TubeParams | None:
    """The Yeoh constants from the force balance of slow ramps at u = 0.

    At rest the pressure that holds radius R is $P = \\partial_r H_{mr}(r) / S(r)$
    (`prestretch_pressure`), and $H_{mr} = K_1 l^2 + V_{ol}(C_1 I + C_2 I^2 + C_3 I^3)$ is
    linear in $(K_1, C_1, C_2, C_3)$: so is $P$. On a ramp the dashpots carry a force too,
    which lags behind the static balance (`creep_lag_force` of `start`'s creep). With
    `creep_lag`, that force enters with one unknown scale $s$: its shape is set by
    `start`'s time constants, its size is fitted. One weighted linear least-squares solve
    over the records' samples — each pressure residual divided by the local stiffness
    $\\partial P/\\partial R$ of `start` and by `sigma_radius`, so that it reads as a radius
    error in sensor units — gives $C_1, C_2, C_3$ (and $s$), with no simulation and no
    iteration. $K_1$ is held at `start`'s value: its spring carries a small part of the
    load, which the Yeoh constants take up. This is a start for the dynamic fit, not its
    result. The basis is the derivative of `Tube.elastic_energy` in the constants.

    Returns the parameters with the fitted Yeoh constants and, with `creep_lag`, every
    stiffness and viscosity of the creep scaled by $s$ (its time constants kept; a fitted
    $s \\le 0$, records at rest, is dropped and the balance solved alone); None when the
    solution leaves the cone where W > 0 (then the dynamic fit starts from `start`)."""
    K1 = float(start.params.K1)
    rows, rhs = [], []
    for e in exps:
        r = jnp.asarray(e.radius) - start.geometry.r0
        basis, stiffness = _static_basis(start, r)
        w = np.where(np.asarray(e.radius_mask), 1.0, 0.0) / (sigma_radius * np.abs(np.asarray(stiffness)))
        if e.samples is not None:
            w = w * np.sqrt(np.asarray(e.samples))
        cols = [np.asarray(basis)[:, 1:]]
        if creep_lag:
            area = np.asarray(jax.vmap(start.surface)(r))
            cols.append((creep_lag_force(e.radius, e.ts, start.params) / area)[:, None])
        rows.append(np.concatenate(cols, axis=1) * w[:, None])
        rhs.append((np.asarray(e.pressure) - np.asarray(basis)[:, 0] * K1) * w)
    A, b = np.concatenate(rows), np.concatenate(rhs)
    if not (np.all(np.isfinite(A)) and np.all(np.isfinite(b))):
        return None
    col = np.linalg.norm(A, axis=0)
    col = np.where(col > 0, col, 1.0)
    sol = np.linalg.lstsq(A / col, b, rcond=None)[0] / col
    scale = float(sol[3]) if creep_lag else 1.0
    if not scale > 0:  # no lag in these records (points at rest): the balance alone
        sol, scale = np.linalg.lstsq(A[:, :3] / col[:3], b, rcond=None)[0] / col[:3], 1.0
    C1, C2, C3 = (float(v) for v in sol[:3])
    if not (C3 > 0 and C2 < 0 and C1 > C2 * C2 / (4 * C3)):
        return None
    p = start.params
    return eqx.tree_at(lambda p: [p.C1, p.C2, p.C3, p.eta0, p.k, p.eta], p,
                       [jnp.asarray(v, jnp.float64) for v in (C1, C2, C3)]
                       + [scale * jnp.asarray(p.eta0), scale * jnp.asarray(p.k), scale * jnp.asarray(p.eta)])
