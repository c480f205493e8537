"""The Fisher information of a campaign.

At a tube, the Fisher information of a campaign is the
Gauss–Newton matrix its records would give the identification, $F = \\sum_e J_e^T J_e$
plus the priors of the nuisances: $J_e$ holds the forward-mode sensitivities of experiment
$e$'s replayed radius (and current, and any added sensor) to the fit coordinates of the
identification (`Layout`: log parameters, log Cα, Cβ, Cγ) and to the nuisances the
identification estimates with them (a blocked syringe's pressure level and law slope; a
prescribed syringe's pressure curve, its knot values, which the identification fits to
the pressure sensor's samples), each row weighted by its sensor's noise. The replay is the identification's
(`replay_states`, exact RODAS4 sensitivities); a row of the replay's grid stands for the
samples of the rig's rate it covers, so its weight is $\\sqrt{f_s/f_{grid}}/\\sigma$.
The current rows are those the identification fits: one second from the first sample
with the voltage on. The covariance of the parameters is $F^{-1}$ (its parameter block),
taken to the physical parameters (K1, C1, C2, C3, ...) by the delta method: the
standard errors of their logarithms are their relative errors.
"""

from __future__ import annotations

import collections
import dataclasses
import math
import re
import threading
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._errors import ParameterError
from .._identify import STAGE_PARAMS, Experiment, Layout, replay_states
from .._inputs import SmoothKnots
from .._model import Tube
from .._params import TubeParams
from .._rig import VirtualRig
from ..constants import P_ATM
from ._campaign import KNOTS, PHYSICAL, DesignedExperiment


class Sensors(eqx.Module):
    """The rig's sensors as the information weighs them: the noise of one sample at the
    experiment's sample rate. `axial_force` [N]: a load cell on the longitudinal springs
    (their tension $2 K_1 l$), which the paper's rig does not have; `inf` (default) leaves
    it out. The noises are arrays, so campaigns with other sensors share compilations."""

    radius: jax.Array = eqx.field(default=1e-6, converter=lambda x: jnp.asarray(x, jnp.float64))
    current: jax.Array = eqx.field(default=2e-6, converter=lambda x: jnp.asarray(x, jnp.float64))
    pressure: jax.Array = eqx.field(default=13.3, converter=lambda x: jnp.asarray(x, jnp.float64))
    axial_force: jax.Array = eqx.field(default=math.inf, converter=lambda x: jnp.asarray(x, jnp.float64))

    def __check_init__(self):
        for name in ("radius", "current", "pressure", "axial_force"):
            v = float(getattr(self, name))
            if not v > 0:
                raise ParameterError(f"sensor noise {name} = {v:g} must be > 0 (inf: no such sensor)")

    @classmethod
    def of_rig(cls, rig: VirtualRig, axial_force: float = math.inf) -> Sensors:
        return cls(rig.radius_sensor.noise, rig.current_sensor.noise, rig.pressure_sensor.noise, axial_force)


@dataclasses.dataclass
class Information:
    """The Fisher information of a campaign, in square-root form: for each experiment an
    upper-triangular factor $R_e$ with $R_e^T R_e = J_e^T J_e$ + its nuisances' priors,
    over the fit coordinates `labels[:n_params]` and its own nuisances (a blocked
    syringe's pressure level and law slope, a prescribed one's pressure knots); and the map
    `to_physical` [P, p] from the fit coordinates to the logs of the `physical`
    parameters. The covariance is formed from the stacked factors by QR, never from
    $J^TJ$, whose condition number is the square of theirs."""

    factors: dict
    labels: list[str]
    n_params: int
    physical: list[str]
    to_physical: np.ndarray

    def rows(self, leave_out: str | None = None) -> np.ndarray:
        """The stacked factors over [θ, each experiment's nuisances]; `leave_out`: without
        that experiment's records (its nuisances then pinned)."""
        widths = [R.shape[1] - self.n_params for R in self.factors.values()]
        out = []
        for (nm, R), off in zip(self.factors.items(), np.cumsum([0] + widths[:-1])):
            if nm == leave_out:
                m = R.shape[1] - self.n_params
                R = np.zeros_like(R)
                R[-m:, -m:] = np.eye(m)
            out.append(np.asarray(_placed(jnp.asarray(R), self.n_params, int(off), sum(widths))))
        return np.concatenate(out)

    def matrix(self, leave_out: str | None = None) -> np.ndarray:
        """F over [θ, each experiment's nuisances]."""
        A = self.rows(leave_out)
        return A.T @ A

    def covariance(self, leave_out: str | None = None) -> np.ndarray:
        """The covariance of the logs of the physical parameters (delta method)."""
        return np.asarray(_physical_covariance(jnp.asarray(self.rows(leave_out)), self.n_params,
                                               jnp.asarray(self.to_physical)))

    def relative_std(self, leave_out: str | None = None) -> dict:
        """Predicted relative standard error of every physical parameter."""
        sd = np.sqrt(np.maximum(np.diag(self.covariance(leave_out)), 0.0))
        return dict(zip(self.physical, (float(v) for v in sd)))


def _placed(R, p: int, offset: int, n_nuisances: int):
    """An experiment's factor in the campaign's columns [θ, the experiments' nuisances]:
    its own nuisances from column p + `offset`, of `n_nuisances` in all."""
    idx = jnp.asarray(list(range(p)) + list(range(p + offset, p + offset + R.shape[1] - p)))
    return jnp.zeros((R.shape[0], p + n_nuisances)).at[:, idx].set(R)


def _physical_labels(params: TubeParams, names: Sequence[str]) -> list[str]:
    n = params.n_branches
    yeoh = {"Ca", "Cb", "Cg"} & set(names)
    out = []
    for nm in PHYSICAL:
        fitted = nm in names or (nm in ("C1", "C2", "C3") and yeoh)
        if fitted:
            out += [f"{nm}{j + 1}" for j in range(n)] if nm in ("k", "eta") else [nm]
    return out


def _physical_logs(params: TubeParams, labels: Sequence[str]):
    """The logs of the physical parameters `labels`: scalars by name (η0 is `eta0`), the
    creep branches' `k1`, `eta1`, ... by branch."""
    vals = []
    for lab in labels:
        branch = re.fullmatch(r"(k|eta)([1-9][0-9]*)", lab)
        vals.append(getattr(params, branch[1])[int(branch[2]) - 1] if branch else getattr(params, lab))
    return jnp.log(jnp.abs(jnp.stack(vals)))


# a weak prior on every fit coordinate (log units: a factor e^10 either way) keeps a
# campaign's covariance finite and smooth where its records leave a parameter undetermined
# (a creep branch a campaign cannot separate); where the records say anything, its
# information is negligible beside theirs
PRIOR_STD = 10.0


def _physical_covariance(rows, n_params: int, D):
    """$D (A^T A)^{-1}_{pp} D^T$ for the stacked rows $A$ and the weak prior's
    (`PRIOR_STD`): the columns scaled to unit norm, then QR and triangular solves."""
    prior = jnp.zeros((n_params, rows.shape[1])).at[:, :n_params].set(jnp.eye(n_params) / PRIOR_STD)
    A = jnp.concatenate([rows, prior])
    c = jnp.sqrt(jnp.sum(A * A, axis=0))
    R = jnp.linalg.qr(A / c[None, :], mode="r")
    Rinv = jax.scipy.linalg.solve_triangular(R, jnp.eye(R.shape[0]), lower=False)
    cov = (Rinv @ Rinv.T / jnp.outer(c, c))[:n_params, :n_params]
    return D @ cov @ D.T


def _gas_law(tube: Tube, rig: VirtualRig, P_block, r_block):
    """The blocked syringe's law as the replay takes it, $1/(P + P_{atm}) = a + bV$."""
    Va, Pa = rig.air_volume, rig.atmospheric_pressure
    b = 1.0 / ((P_block + Pa) * Va)
    V_b = tube.swept_volume(r_block)
    return jnp.stack([(Va - V_b) * b, b, Pa, V_b])


class _Problem(eqx.Module):
    """What the information of one experiment needs beside its inputs."""

    tube: Tube
    layout: Layout = eqx.field(static=True)
    sensors: Sensors
    rig: VirtualRig
    substeps: int = eqx.field(static=True, default=2)


class _Inputs(eqx.Module):
    """A `DesignedExperiment` as arrays (its knots padded beyond its end), so that
    experiments of one syringe and grid share a compilation."""

    pressure_times: jax.Array
    pressure: jax.Array
    voltage_times: jax.Array
    voltage: jax.Array
    duration: jax.Array
    sample_rate: jax.Array
    smooth: jax.Array
    current: jax.Array  # whether the identification fits its current (a theta2 record)
    n_pressure_knots: jax.Array  # the pressure knots before the padding
    blocked: bool = eqx.field(static=True)
    n_grid: int = eqx.field(static=True)
    # a grid of the rig's own samples: the voltage is held between them, as the rig holds
    # it (a coarser grid interpolates the commanded curve)
    zoh: bool = eqx.field(static=True, default=False)


def _pad(times, values, duration):
    k = times.shape[0]
    m = -(-k // KNOTS) * KNOTS - k
    extra = duration + 1.0 + jnp.arange(m, dtype=jnp.float64)
    return jnp.concatenate([times, extra]), jnp.concatenate([values, jnp.full((m,), values[-1])])


def _inputs(exp: DesignedExperiment, pressure=None, voltage=None) -> _Inputs:
    """`exp`'s arrays, with its pressure or voltage knots replaced (a design's)."""
    d = jnp.asarray(exp.duration, jnp.float64)
    pt, pv = _pad(exp.pressure_times, exp.pressure if pressure is None else pressure, d)
    vt, vv = _pad(exp.voltage_times, exp.voltage if voltage is None else voltage, d)
    return _Inputs(pt, pv, vt, vv, d, jnp.asarray(exp.sample_rate, jnp.float64), jnp.asarray(exp.smooth),
                   jnp.asarray(exp.campaign.startswith("theta2")), jnp.asarray(exp.pressure_times.shape[0]),
                   exp.blocked, exp.grid_points, exp.grid_points == exp.n_samples)


def _n_nuisances(exp: DesignedExperiment) -> int:
    """A blocked syringe's pressure level and law slope; a prescribed one's knot values
    (padded, as its knots)."""
    return 2 if exp.blocked else -(-exp.pressure_times.shape[0] // KNOTS) * KNOTS


def _corrected(inp: _Inputs, delta) -> _Inputs:
    """A prescribed syringe's pressure knots moved by `delta`, one per knot before the
    padding; the padding follows the last knot, so the curve stays held after it."""
    j = jnp.minimum(jnp.arange(inp.pressure.shape[0]), inp.n_pressure_knots - 1)
    return eqx.tree_at(lambda i: i.pressure, inp, inp.pressure + delta[j])


def _signals(inp: _Inputs, ts):
    """Pressure and voltage at the times `ts`."""
    def at(times, values):
        smooth = jax.vmap(SmoothKnots(times, values))(ts)
        return jnp.where(inp.smooth, smooth, jnp.interp(ts, times, values))

    return at(inp.pressure_times, inp.pressure), at(inp.voltage_times, inp.voltage)


def _states(theta, nuisance, inp: _Inputs, prob: _Problem):
    """The replay of the experiment at the grid, on the tube of fit coordinates `theta`,
    with its nuisances (a blocked syringe's pressure level and slope, a prescribed one's
    knot corrections); and the grid, the voltage and the mask of the current's rows."""
    from .._statics import equilibrium

    base = prob.tube
    tube = Tube(prob.layout.from_theta(theta, base.params), base.geometry)
    ts = jnp.linspace(0.0, inp.duration, inp.n_grid)
    n = inp.n_grid
    P, u = _signals(inp if inp.blocked else _corrected(inp, nuisance), ts)
    zeros = jnp.zeros(n)
    on = u > 1.0
    t_on = jnp.where(jnp.any(on), ts[jnp.argmax(on)], jnp.inf)
    cmask = inp.current & (ts >= t_on) & (ts <= t_on + 1.0)
    if inp.blocked:
        P0 = inp.pressure[0]
        r_b = jax.lax.stop_gradient(equilibrium(base, P0, 0.0, check=False)[0])
        gas = jax.lax.stop_gradient(_gas_law(base, prob.rig, P0, r_b))
        e = Experiment(ts, jnp.full(n, P0), u, zeros, zeros, jnp.ones(n, bool), cmask, inp.zoh, gas, True)
        # the slope is corrected about the nominal run's mean swept volume, as the fit
        # corrects it about its record's: there the regression's level and slope are
        # independent, which their priors assume (the law itself does not change)
        nominal = jax.lax.stop_gradient(replay_states(base, e, prob.substeps))
        e = dataclasses.replace(e, gas=gas.at[3].set(jnp.mean(jax.vmap(base.swept_volume)(nominal[:, 0]))))
        xs = replay_states(tube, e, prob.substeps, pressure_offset=nuisance[0], pressure_slope=nuisance[1])
    else:
        e = Experiment(ts, P, u, zeros, zeros, jnp.ones(n, bool), cmask, inp.zoh)
        xs = replay_states(tube, e, prob.substeps)
    return tube, xs, ts, u, cmask


def _rows(theta, nuisance, inp: _Inputs, prob: _Problem):
    """The noise-weighted outputs at the grid: the experiment's rows of J, by `jacfwd`."""
    tube, xs, ts, u, cmask = _states(theta, nuisance, inp, prob)
    return _weighted(tube, xs, u, cmask, inp, prob)


def _weighted(tube, xs, u, cmask, inp: _Inputs, prob: _Problem):
    """Radius, current (where fitted) and the springs' tension over their noises; a row
    stands for the samples of the rig's rate it covers."""
    w = jnp.sqrt(inp.sample_rate * inp.duration / (inp.n_grid - 1))
    s = prob.sensors
    tension = jax.vmap(lambda x: 2.0 * tube.params.K1 * tube.kinematics(x[0]).l)(xs)
    return jnp.concatenate([w * jax.vmap(tube.radius)(xs) / s.radius,
                            jnp.where(cmask, w * jax.vmap(tube.current)(xs, u) / s.current, 0.0),
                            w * tension / s.axial_force])


PRIOR_NODES = 2001  # quadrature nodes of a prescribed pressure curve's information


def _nuisance_rows(inp: _Inputs, prob: _Problem, xs):
    """The pressure sensor's information on an experiment's nuisances, as a square factor.
    A blocked syringe: its level (the mean of its samples, σ_P/√N) and its relative law
    slope (the regression of $1/(P + P_{atm})$ on the swept volume along the nominal run's
    states `xs`). A prescribed syringe: the least-squares fit of its knot values to the
    pressure samples, $B^T B/σ_P^2$ for the curve's basis $B$ at the rig's samples (a
    quadrature over the duration); a padded knot, which moves nothing, gets unit
    information."""
    n = inp.duration * inp.sample_rate + 1.0
    if inp.blocked:
        level = prob.sensors.pressure / jnp.sqrt(n)
        V = jax.lax.stop_gradient(jax.vmap(prob.tube.swept_volume)(xs[:, 0]))
        # σ_b / b = σ_y / (b √(N var V)), σ_y = σ_P/(P + P_atm)², b = 1/((P_b + P_atm) V_a)
        slope = (prob.sensors.pressure * prob.rig.air_volume / (inp.pressure[0] + P_ATM)
                 / jnp.sqrt(n * jnp.var(V) + 1e-300))
        return jnp.diag(jnp.stack([1.0 / level, 1.0 / slope]))
    k = inp.pressure.shape[0]
    tq = jnp.linspace(0.0, inp.duration, PRIOR_NODES)
    wq = jnp.full(PRIOR_NODES, 1.0).at[jnp.array([0, -1])].set(0.5) * (n / (PRIOR_NODES - 1))
    B = jax.jacfwd(lambda dl: _signals(_corrected(inp, dl), tq)[0])(jnp.zeros(k))
    G = (B * wq[:, None]).T @ B / prob.sensors.pressure**2
    G = G + jnp.diag((jnp.arange(k) >= inp.n_pressure_knots).astype(G.dtype))
    return jnp.linalg.cholesky(G).T


def _jacobian(inp: _Inputs, prob: _Problem):
    """J of the experiment's rows over [θ, its nuisances] at the tube, and the nominal
    replay (tube, states, grid, voltage)."""
    theta0 = prob.layout.to_theta(prob.tube.params)
    m = 2 if inp.blocked else inp.pressure.shape[0]

    def rows(v):
        tube, xs, ts, u, cmask = _states(v[:-m], v[-m:], inp, prob)
        return _weighted(tube, xs, u, cmask, inp, prob), (tube, xs, ts, u)

    return jax.jacfwd(rows, has_aux=True)(jnp.concatenate([theta0, jnp.zeros(m)]))


def _block(inp: _Inputs, prob: _Problem):
    """An experiment's rows A ($A^TA = J^TJ$ + its nuisances' priors, over the fit
    coordinates and its nuisances), and the nominal replay."""
    J, (tube, xs, ts, u) = _jacobian(inp, prob)
    prior = _nuisance_rows(inp, prob, xs)
    m = prior.shape[0]
    rows = jnp.zeros((m, J.shape[1])).at[:, -m:].set(prior)
    return jnp.concatenate([J, rows]), (tube, xs, ts, u)


@eqx.filter_jit
def _block_jit(inp: _Inputs, prob: _Problem):
    """The experiment's factor R ($R^TR = A^TA$) by QR. (Its derivative is not needed: a
    record that leaves a column blank makes R singular, and the design differentiates the
    rows instead.)"""
    return jnp.linalg.qr(_block(inp, prob)[0], mode="r")


# the factors of the experiments most recently computed, by their content: a design
# computes its fixed experiments' factors for the problem and again for the result's
# information, and a command asks for the same experiments at the same tubes several
# times (the design, each tube of its prior, the paper's campaigns)
FACTORS_KEPT = 256
_factors: collections.OrderedDict = collections.OrderedDict()
_factors_lock = threading.Lock()


def _content_key(tree):
    """A key that changes with any array value, shape or dtype and any static field of
    `tree`."""
    arrays, static = eqx.partition(tree, eqx.is_array)
    leaves, treedef = jax.tree_util.tree_flatten(arrays)
    values = tuple((a.dtype.str, a.shape, a.tobytes()) for a in (np.asarray(x) for x in leaves))
    return treedef, values, static


def _factor(inp: _Inputs, prob: _Problem) -> np.ndarray:
    """`_block_jit`'s factor as a read-only host array, computed once per content of
    the experiment and the problem (the last `FACTORS_KEPT` of them are kept)."""
    key = _content_key((inp, prob))
    with _factors_lock:
        R = _factors.get(key)
        if R is not None:
            _factors.move_to_end(key)
            return R
    R = np.asarray(_block_jit(inp, prob))
    R.setflags(write=False)
    with _factors_lock:
        _factors[key] = R
        while len(_factors) > FACTORS_KEPT:
            _factors.popitem(last=False)
    return R


def fisher_information(tube: Tube, campaign: Sequence[DesignedExperiment], *,
                       params: Sequence[str] = STAGE_PARAMS["joint"], sensors: Sensors | None = None,
                       rig: VirtualRig | None = None, substeps: int = 2) -> Information:
    """The Fisher information of `campaign` at `tube` for the fit coordinates of `params`
    (the identification's stage names: default the joint stage's), with the pressure
    levels (and a blocked syringe's slopes) as nuisances. See the module docstring.
    An experiment asked for again at the same tube, sensors, rig and parameters is not
    computed again: the last `FACTORS_KEPT` experiments' factors are kept."""
    prob = _problem(tube, params, sensors, rig, substeps)
    names = [e.name for e in campaign]
    if len(set(names)) != len(names):
        raise ParameterError(f"the experiments' names must differ: {names}")
    factors = {e.name: _factor(_inputs(e), prob) for e in campaign}
    return _information(prob, factors, {e.name for e in campaign if e.blocked})


def _problem(tube, params, sensors, rig, substeps) -> _Problem:
    rig = VirtualRig(tube=tube) if rig is None else rig
    sensors = Sensors.of_rig(rig) if sensors is None else sensors
    return _Problem(tube, Layout(tuple(params), tube.n_branches), sensors, rig, substeps)


def _to_physical(prob: _Problem, phys: Sequence[str]) -> np.ndarray:
    """The Jacobian of the logs of the physical parameters `phys` in the fit coordinates."""
    layout, params = prob.layout, prob.tube.params
    theta0 = layout.to_theta(params)
    return np.asarray(jax.jacfwd(lambda th: _physical_logs(layout.from_theta(th, params), phys))(theta0))


def _information(prob: _Problem, factors: dict, blocked: set) -> Information:
    phys = _physical_labels(prob.tube.params, prob.layout.names)
    p = prob.layout.size()
    labels = prob.layout.labels + [
        lab for nm, R in factors.items()
        for lab in ([f"P-level {nm}", f"slope {nm}"] if R.shape[1] - p == 2 and nm in blocked
                    else [f"P-knot{j + 1} {nm}" for j in range(R.shape[1] - p)])]
    return Information(factors, labels, prob.layout.size(), phys, _to_physical(prob, phys))
