"""The weighted residuals of a set of experiments in the fit coordinates, with the nuisances
(pressure offsets and slopes, ramp-pressure corrections), batched by record length."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._errors import JaxdeaError
from .._misc import map_batch
from .._model import Tube
from ._coordinates import Layout
from ._experiment import Experiment
from ._replay import replay, replay_substeps

# --- residuals ------------------------------------------------------------------------


def _groups(exps: Sequence[Experiment]):
    """Experiments stacked by (length, hold) for `map_batch`."""
    groups: dict = {}
    for e in exps:
        m = 0 if e.pressure_basis is None else int(e.pressure_basis.shape[1])
        groups.setdefault((e.ts.shape[0], e.zoh, e.closed_syringe, m), []).append(e)
    return [jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *g) for g in groups.values()], [
        g for g in groups.values()]


def n_pressure_offsets(groups) -> int:
    """How many blocked-syringe records (one fitted pressure level each) the groups hold."""
    return sum(int(g.ts.shape[0]) for g in groups if g.closed_syringe)


def n_ramp_coefficients(groups) -> int:
    """How many polynomial pressure-input coefficients (`Experiment.pressure_basis`) the groups hold."""
    return sum(int(g.ts.shape[0]) * int(g.pressure_basis.shape[-1]) for g in groups if g.pressure_basis is not None)


def _weighted_residuals(theta, groups, subs, layout, base, signals, sigma_radius, sigma_current, freeze_jacobian,
                        nuisances=()):
    # θ = [the layout's parameters, then the nuisance parameters `nuisances` names, each kind
    # in group order: "offsets" one pressure level [Pa] per blocked-syringe record, "slopes"
    # one relative slope correction per such record (with "offsets"), "ramp" m corrections [Pa]
    # of the polynomial coefficients per smoothed pressure input]; a kind left out is held
    n_p = layout.size()
    tube = Tube(layout.from_theta(theta[:n_p], base.params), base.geometry)
    ok = layout.feasible(theta[:n_p], base.params)
    n_c = n_pressure_offsets(groups)
    n_off = n_c if "offsets" in nuisances else 0
    n_sl = n_c if "offsets" in nuisances and "slopes" in nuisances else 0
    n_r = n_ramp_coefficients(groups) if "ramp" in nuisances else 0
    extra = theta.shape[0] - n_p  # static
    if extra != n_off + n_sl + n_r:
        raise JaxdeaError(f"theta has {extra} entries beyond the {n_p} parameters; expected {n_off + n_sl + n_r} "
                          f"({n_off} pressure levels, {n_sl} slopes, {n_r} ramp coefficients)")
    offsets = theta[n_p:n_p + n_off] if n_off else None
    slopes = theta[n_p + n_off:n_p + n_off + n_sl] if n_sl else None
    ramp = theta[n_p + n_off + n_sl:] if n_r else None
    out = []
    i0 = j0 = 0
    for g, sub in zip(groups, subs):
        m = int(g.ts.shape[0])
        dP, ds = jnp.zeros(m), jnp.zeros(m)
        if g.closed_syringe and offsets is not None:
            dP = offsets[i0:i0 + m]
            if slopes is not None:
                ds = slopes[i0:i0 + m]
            i0 += m
        dc = None
        if ramp is not None and g.pressure_basis is not None:  # only smoothed inputs have one
            k = int(g.pressure_basis.shape[-1])
            dc = ramp[j0:j0 + m * k].reshape(m, k)
            j0 += m * k
            g = dataclasses.replace(g, pressure=g.pressure + jnp.einsum("rnk,rk->rn", g.pressure_basis, dc))
        R, i = map_batch(lambda a: replay(tube, a[0], sub, "rodas4", freeze_jacobian, a[1], a[2]), (g, dP, ds))
        w = 1.0 if g.samples is None else jnp.sqrt(g.samples)
        if "radius" in signals:
            out.append(jnp.where(g.radius_mask, w * (R - g.radius) / sigma_radius, 0.0).ravel())
        if "current" in signals:
            out.append(jnp.where(g.current_mask, w * (i - g.current) / sigma_current, 0.0).ravel())
        if g.closed_syringe and offsets is not None:  # the pressure sensor's information on the law
            out.append(dP / g.level_std)
            if slopes is not None:
                out.append(ds / g.slope_std)
        if dc is not None:  # ... and on the ramp's polynomial
            out.append(jnp.einsum("rjk,rk->rj", g.pressure_info, dc).ravel())
    # outside the cone (W > 0, K1 > 0) the residuals are NaN: the optimisers reject such a step
    return jnp.where(ok, jnp.concatenate(out), jnp.nan)


def _objective(theta, groups, subs, layout, base, signals, sigma_radius, sigma_current, freeze_jacobian, centre,
               prior_sigma, nuisances=()):
    r = _weighted_residuals(theta, groups, subs, layout, base, signals, sigma_radius, sigma_current, freeze_jacobian,
                            nuisances)
    return r if prior_sigma is None else jnp.concatenate([r, (theta[:centre.shape[0]] - centre) / prior_sigma])


# module level, with the records as arguments: a fit of other records of the same shapes
# (another tube measured with the same protocol, a bootstrap) reuses the compilation
_objective_jit = eqx.filter_jit(_objective)


@eqx.filter_jit
def _objective_jacobian_jit(theta, groups, subs, layout, base, signals, sigma_radius, sigma_current, freeze_jacobian,
                            centre, prior_sigma, nuisances=()):
    return jax.jacfwd(_objective)(theta, groups, subs, layout, base, signals, sigma_radius, sigma_current,
                                  freeze_jacobian, centre, prior_sigma, nuisances)


@eqx.filter_jit
def _objective_and_jacobian_jit(theta, groups, subs, layout, base, signals, sigma_radius, sigma_current,
                                freeze_jacobian, centre, prior_sigma, nuisances=()):
    """The residuals and their forward-mode Jacobian from one program (the residuals are
    the primal of the Jacobian's pass)."""

    def f(th):
        r = _objective(th, groups, subs, layout, base, signals, sigma_radius, sigma_current, freeze_jacobian, centre,
                       prior_sigma, nuisances)
        return r, r

    J, r = jax.jacfwd(f, has_aux=True)(theta)
    return r, J


class _Objective(eqx.Module):
    """A stage's weighted residuals (with the weak prior's rows) as a callable pytree: the
    records' arrays are its leaves, so a loop compiled over it (`OptimistixLM`) is reused by
    a fit of other records of the same shapes, as `_objective_jit` is."""

    groups: tuple
    subs: tuple
    layout: Layout
    base: Tube
    signals: tuple
    sigma_radius: float
    sigma_current: float
    freeze_jacobian: bool
    centre: jnp.ndarray
    prior_sigma: float | None
    nuisances: tuple

    def _args(self):
        return (self.groups, self.subs, self.layout, self.base, self.signals, self.sigma_radius, self.sigma_current)

    def __call__(self, theta, _=None):
        return _objective_jit(theta, *self._args(), False, self.centre, self.prior_sigma, self.nuisances)

    def jacobian(self, theta, _=None):
        return _objective_jacobian_jit(theta, *self._args(), self.freeze_jacobian, self.centre, self.prior_sigma,
                                       self.nuisances)

    def with_jacobian(self, theta):
        """The residuals and their Jacobian at `theta`, from one compiled program."""
        return _objective_and_jacobian_jit(theta, *self._args(), self.freeze_jacobian, self.centre,
                                           self.prior_sigma, self.nuisances)


class _SharedEvaluation:
    """A stage's residual and Jacobian as the host optimisers call them, both from the
    objective's one residual-and-Jacobian program: each point's pair is computed once and
    kept until another point is asked for. A least-squares optimiser asks for the Jacobian
    at the point whose residuals it has just accepted, so an accepted step costs one pass,
    and the stage compiles one program where separate residual and Jacobian functions
    would compile two. Traced calls (a gradient, a compiled loop) go to the objective's own
    residual program."""

    def __init__(self, objective: _Objective):
        self.objective = objective
        self._at, self._pair = None, None

    def _both(self, theta):
        th = np.asarray(theta, np.float64)
        key = (th.shape, th.tobytes())
        if key != self._at:
            r, J = self.objective.with_jacobian(jnp.asarray(th))
            self._at, self._pair = key, (r, J)
        return self._pair

    def residual(self, theta, _=None):
        if isinstance(theta, jax.core.Tracer):
            return self.objective(theta)
        return self._both(theta)[0]

    def jacobian(self, theta, _=None):
        if isinstance(theta, jax.core.Tracer):
            return self.objective.jacobian(theta)
        return self._both(theta)[1]


def make_residuals(exps: Sequence[Experiment], layout: Layout, base: Tube, signals: Sequence[str], *,
                   sigma_radius: float = 1e-6, sigma_current: float = 2e-6, max_step: float = 1e-3,
                   freeze_jacobian: bool = False, pressure_offsets: bool = False,
                   pressure_slopes: bool = False, ramp_pressure: bool = False) -> Callable:
    """θ ↦ the weighted residual vector over all experiments (masked samples are 0).
    `freeze_jacobian`: its forward-mode Jacobian through the frozen-Jacobian tangent of
    the integrator (the same residuals; a slightly inexact, several times cheaper
    Jacobian). `pressure_offsets`: θ ends with one pressure level [Pa] per
    blocked-syringe record (`residuals.n_offsets` of them), each with a residual row
    offset / its standard error (the pressure sensor's information on it).
    `pressure_slopes` (with `pressure_offsets`): then one relative correction of the law's
    slope per such record, with the regression's standard error as its row.
    `ramp_pressure`: then, per record with a polynomial pressure input
    (`Experiment.pressure_basis`, the smoothed Θ1 ramp), corrections [Pa] of its
    coefficients (`residuals.n_ramp` in all), with the pressure sensor's information on them
    as rows (`pressure_info`)."""
    if pressure_slopes and not pressure_offsets:
        raise JaxdeaError("pressure_slopes=True needs pressure_offsets=True (θ holds the levels before the slopes)")
    stacked, members = _groups(exps)
    subs = tuple(max(replay_substeps(e.ts, max_step, e.samples is not None) for e in m) for m in members)
    nuisances = _nuisances(pressure_offsets, pressure_slopes, ramp_pressure)

    def residuals(theta, _=None):
        return _weighted_residuals(theta, stacked, subs, layout, base, tuple(signals), sigma_radius, sigma_current,
                                   freeze_jacobian, nuisances)

    # which entries are measured samples (the others are 0 whatever θ): for the bootstrap
    masks = []
    for g in stacked:
        if "radius" in signals:
            masks.append(np.asarray(g.radius_mask, bool).ravel())
        if "current" in signals:
            masks.append(np.asarray(g.current_mask, bool).ravel())
        if g.closed_syringe and pressure_offsets:
            masks.append(np.ones(int(g.ts.shape[0]) * (2 if pressure_slopes else 1), bool))
        if ramp_pressure and g.pressure_basis is not None:
            masks.append(np.ones(int(np.prod(g.pressure_basis.shape[::2])), bool))
    residuals.mask = np.concatenate(masks)
    residuals.groups, residuals.members, residuals.subs, residuals.nuisances = stacked, members, subs, nuisances
    residuals.n_offsets = n_pressure_offsets(stacked) if pressure_offsets else 0
    residuals.n_slopes = residuals.n_offsets if pressure_slopes else 0
    residuals.n_ramp = n_ramp_coefficients(stacked) if ramp_pressure else 0
    return residuals


def _nuisances(pressure_offsets: bool, pressure_slopes: bool, ramp_pressure: bool) -> tuple:
    return (("offsets",) if pressure_offsets else ()) + (("slopes",) if pressure_offsets and pressure_slopes else ()) \
        + (("ramp",) if ramp_pressure else ())
