"""The design of a campaign by gradient, within the rig's limits.

The criterion on chosen target parameters — `"A"`: the log of the
sum of their relative variances; `"D"`: the log determinant of their covariance; `"E"`:
the log of its largest eigenvalue — is differentiable in the knots: the gradient is the
forward-mode derivative of $F$ (a derivative of sensitivities, so the replay's start, an
equilibrium, carries exact second derivatives). The knots live in boxes (pressure in
$[0, m_P P_{lim}]$, $P_{lim}$ the limit point's pressure under a prescribed syringe;
voltage in the amplifier's range) through a logistic map, and two constraints along every
designed experiment are held by a log barrier: the peak field $u/h_a$ (a soft maximum)
below `DesignLimits.max_field`, and the voltage below `DesignLimits.pull_in_margin` of the
pull-in voltage at the same pressure (prescribed syringe: a blocked one is stiffer, so
this is conservative). From several starts (seeded), optax's Adam explores criterion +
barrier and L-BFGS with a backtracking line search converges from where Adam stopped (the
criterion has several local optima, and L-BFGS alone stops in the nearest); a step that
leaves the feasible set or blows up is refused, and the step is halved. `design_campaign`
returns the best design and the history of every start.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from .._errors import ParameterError
from .._identify import STAGE_PARAMS
from .._misc import map_batch, strong_types
from .._model import Tube
from .._rig import VirtualRig
from .._statics import _checked_root, _root, prestretch_pressure, pull_in
from ..constants import BREAKDOWN_FIELD, MMHG
from ._campaign import DesignedExperiment, total_duration
from ._information import (
    Information,
    Sensors,
    _block,
    _factor,
    _Inputs,
    _inputs,
    _n_nuisances,
    _physical_covariance,
    _physical_labels,
    _placed,
    _Problem,
    _problem,
    _signals,
    _to_physical,
    fisher_information,
)

CRITERIA = ("A", "D", "E")


@dataclasses.dataclass(frozen=True)
class DesignLimits:
    """What a designed experiment must respect (see the module docstring).

    - `pressure_fraction`: the pressure's upper bound, a fraction of the limit point's
      pressure (prescribed syringe, u = 0).
    - `max_voltage` [V]: the amplifier's range.
    - `max_field` [V/m]: the peak field $u/h_a$ (default 0.9 × 80 V/µm).
    - `pull_in_margin`: the voltage at most this fraction of the pull-in voltage at the
      same pressure.
    - `sharpness`: the soft maximum's temperature, in units of each limit.
    - `barrier`: the log barrier's weight.
    """

    pressure_fraction: float = 0.95
    max_voltage: float = 10e3
    max_field: float = 0.9 * BREAKDOWN_FIELD
    pull_in_margin: float = 0.9
    sharpness: float = 2e-3
    barrier: float = 1e-2

    def __post_init__(self):
        for name in ("pressure_fraction", "pull_in_margin"):
            v = getattr(self, name)
            if not 0 < v < 1:
                raise ParameterError(f"{name} = {v} must be in (0, 1)")
        if not 0 < self.max_field <= BREAKDOWN_FIELD:
            raise ParameterError(f"max_field = {self.max_field / 1e6:g} V/um must be in (0, "
                                 f"{BREAKDOWN_FIELD / 1e6:g}] V/um, the film's breakdown field")
        if not 0 < self.max_voltage <= 10e3:
            raise ParameterError(f"max_voltage = {self.max_voltage:g} V must be in (0, 10000] V (the amplifier)")


def limit_point(tube: Tube):
    """The limit point of the tube under a prescribed pressure at u = 0: the radius [m]
    and the pressure [Pa] of the pressure–radius curve's maximum."""
    r0 = tube.geometry.r0
    lo, hi = 1e-4, 1.5 * r0
    r = _checked_root(*_limit_root(tube, lo, hi), lo, hi, "limit point of the pressure-radius curve")
    return float(r + r0), float(prestretch_pressure(tube, r + r0))


@jax.jit
def _limit_root(tube: Tube, lo, hi):
    """The displacement on [lo, hi] where the pressure–radius curve's slope changes sign."""
    r0 = tube.geometry.r0
    return _root(jax.grad(lambda r: prestretch_pressure(tube, r + r0)), lo, hi)


def _pull_in_table(tube: Tube, P_max: float, n: int = 49):
    P = jnp.linspace(0.0, P_max, n)
    u = _pull_in_voltages(tube, P)
    missing = np.flatnonzero(~np.isfinite(np.asarray(u)))
    if missing.size:
        pull_in(tube, P[missing[0]])  # raises StaticsError, naming the pressure
    return P, u


@eqx.filter_jit
def _pull_in_voltages(tube: Tube, P):
    """The pull-in voltage at each pressure of `P` (NaN where there is none: checked on the
    host): one compiled program for every tube of the same structure (the tube an
    argument, not a constant of the program)."""
    return jax.vmap(lambda p: pull_in(tube, p, check=False).voltage)(P)


class _Design(eqx.Module):
    """The fixed part of a design problem: what the objective closes over. The tubes the
    criterion is averaged over (one: the nominal; several: a prior sample) are stacked
    along a leading axis, with what depends on them: the factors of the experiments that
    are not designed, the map to the physical parameters and the pull-in tables."""

    prob: _Problem  # the nominal tube's: sensors, rig, layout
    tubes: Tube
    fixed: jax.Array  # [tube, ...] the stacked factors of the experiments that are not designed
    to_physical: jax.Array  # [tube, P, p]
    targets: jax.Array  # indices into the physical parameters
    free: tuple  # DesignedExperiment per free slot
    slots: tuple[int, ...] = eqx.field(static=True)
    widths: tuple[int, ...] = eqx.field(static=True)  # every experiment's nuisances, in campaign order
    criterion: str = eqx.field(static=True)
    P_max: jax.Array
    u_max: jax.Array
    pull_in_P: jax.Array  # [tube, n]
    pull_in_u: jax.Array  # [tube, n]
    limits: DesignLimits = eqx.field(static=True)


def _stack(trees: Sequence):
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *trees)


def _offsets(widths: Sequence[int]) -> tuple[int, ...]:
    return tuple(int(x) for x in np.cumsum([0] + list(widths[:-1])))


def _fixed_rows(factors: dict, p: int, widths: Sequence[int]):
    """The factors of the experiments that are not free (`{slot: R}`), stacked in the
    campaign's columns (`widths`: every experiment's nuisances, in order) and reduced by
    QR to one square factor."""
    off = _offsets(widths)
    rows = [_placed(jnp.asarray(R), p, off[i], sum(widths)) for i, R in factors.items()]
    return jnp.linalg.qr(jnp.concatenate(rows), mode="r")


def _knots(z, d: _Design):
    """The free experiments' knots from the unconstrained design vector: pressure in
    [0, P_max], voltage in [0, u_max] after a first knot at 0 V."""
    out, i = [], 0
    for e in d.free:
        P, u = e.pressure, e.voltage
        if "pressure" in e.free:
            k = 1 if e.blocked else P.shape[0]
            P = P.at[:k].set(d.P_max * jax.nn.sigmoid(z[i:i + k]))
            i += k
        if "voltage" in e.free:
            k = u.shape[0] - 1
            u = u.at[1:].set(d.u_max * jax.nn.sigmoid(z[i:i + k]))
            i += k
        out.append((P, u))
    return out


def _unconstrained(campaign_free, P_max: float, u_max: float):
    def logit(x):
        x = np.clip(x, 1e-6, 1 - 1e-6)
        return np.log(x / (1 - x))

    z = []
    for e in campaign_free:
        if "pressure" in e.free:
            z.append(logit(np.asarray(e.pressure[:1] if e.blocked else e.pressure) / P_max))
        if "voltage" in e.free:
            z.append(logit(np.asarray(e.voltage[1:]) / u_max))
    return jnp.asarray(np.concatenate(z))


def _criterion_of(cov, targets, kind: str):
    C = cov[jnp.ix_(targets, targets)]
    if kind == "A":
        return jnp.log(jnp.trace(C))
    if kind == "D":
        return jnp.linalg.slogdet(C)[1]
    return jnp.log(jnp.linalg.eigvalsh(C)[-1])


def _free_block(inp: _Inputs, prob: _Problem, pull_P, pull_u, limits: DesignLimits):
    """A designed experiment's rows (its J and its nuisances' priors) and its
    constraints' soft peaks (field, pull-in), in units of their limits."""
    B, (tube, xs, ts, u) = _block(inp, prob)
    ha = jax.vmap(lambda x: tube.kinematics(x[0]).ha)(xs)
    P, _ = _signals(inp, ts)
    field = u / ha / limits.max_field
    pull = u / (limits.pull_in_margin * jnp.interp(P, pull_P, pull_u))
    tau = limits.sharpness
    return B, jnp.stack([tau * jax.nn.logsumexp(field / tau), tau * jax.nn.logsumexp(pull / tau)])


def _at_tube(inputs, d: _Design, tube, fixed, to_physical, pull_P, pull_u):
    """The criterion and the constraints' soft peaks of the free experiments' `inputs` at
    one tube."""
    prob = eqx.tree_at(lambda q: q.tube, d.prob, tube)
    p = prob.layout.size()
    # experiments of one syringe and grid are replayed together (one trace, `map_batch`)
    groups: dict = {}
    for i, inp in enumerate(inputs):
        groups.setdefault((inp.blocked, inp.n_grid), []).append(i)
    blocks, peaks = [None] * len(inputs), [None] * len(inputs)
    for members in groups.values():
        B, pk = map_batch(lambda inp: _free_block(inp, prob, pull_P, pull_u, d.limits),
                          _stack([inputs[i] for i in members]))
        for j, i in enumerate(members):
            blocks[i], peaks[i] = B[j], pk[j]
    off = _offsets(d.widths)
    rows = jnp.concatenate([fixed] + [_placed(B, p, off[i], sum(d.widths)) for B, i in zip(blocks, d.slots)])
    crit = _criterion_of(_physical_covariance(rows, p, to_physical), d.targets, d.criterion)
    return crit, jnp.concatenate(peaks)


def _objective(z, d: _Design):
    """criterion + barrier (+∞ outside the feasible set), the criterion and the
    constraints' soft peaks. Over several tubes, the criterion is their mean and each
    peak their largest: every tube stays within the limits."""
    inputs = [_inputs(e, P, u) for e, (P, u) in zip(d.free, _knots(z, d))]
    crits, peaks = map_batch(lambda at: _at_tube(inputs, d, *at),
                             (d.tubes, d.fixed, d.to_physical, d.pull_in_P, d.pull_in_u))
    crit, peaks = jnp.mean(crits), jnp.max(peaks, axis=0)
    ok = jnp.all(peaks < 1.0) & jnp.all(jnp.isfinite(crits))
    barrier = -d.limits.barrier * jnp.sum(jnp.log(jnp.where(ok, 1.0 - peaks, 1.0)))
    return jnp.where(ok, crit + barrier, jnp.inf), (crit, peaks)


@eqx.filter_jit
def _value_and_grad(z, d: _Design):
    def f(z):
        value, aux = _objective(z, d)
        return value, (value, aux)

    g, (value, aux) = jax.jacfwd(f, has_aux=True)(z)
    return value, g, aux


@dataclasses.dataclass
class DesignResult:
    """A designed campaign: its experiments, its information at the nominal tube and the
    paper's, the criterion's history per start, the constraints' peaks (in units of their
    limits, the largest over the tubes) and, for a Bayesian design, its information at
    each tube of the prior."""

    campaign: tuple
    information: Information
    reference: Information | None
    targets: list[str]
    criterion: str
    history: list[list[float]]
    peaks: list[float]
    seconds: float
    prior_information: list[Information] | None = None

    def summary(self) -> dict:
        ours = self.information.relative_std()
        out = {
            "targets": self.targets, "criterion": self.criterion, "seconds": self.seconds,
            "total_duration_s": total_duration(self.campaign),
            "relative_std_error": ours,
            "constraint_peaks": dict(zip(
                [f"{kind} {e.name}" for e in self.campaign if e.free for kind in ("field", "pull-in")], self.peaks)),
            "information_per_experiment": {
                nm: {"targets_relative_std_without_it": {t: without[t] for t in self.targets}}
                for nm, without in ((nm, self.information.relative_std(nm)) for nm in self.information.factors)},
            "history": self.history,
        }
        if self.reference is not None:
            out["paper_relative_std_error"] = self.reference.relative_std()
        if self.prior_information:
            per_tube = [info.relative_std() for info in self.prior_information]
            out["prior_relative_std_error"] = {
                k: {"mean": float(np.mean([r[k] for r in per_tube])),
                    "largest": float(np.max([r[k] for r in per_tube]))} for k in per_tube[0]}
            out["prior_tubes"] = len(per_tube)
        return out


def _adam(z, at_z, d: _Design, steps: int, learning_rate: float, say):
    """optax's Adam from `z` (`at_z`: its value, gradient and constraints' peaks); a step
    that leaves the feasible set or blows up is refused and the step size halved. Returns
    the last point, the same three there and the objective's history."""
    value, g, peaks = at_z
    lr = learning_rate
    opt = optax.adam(lr)
    state = opt.init(z)
    trace = [float(value)]
    for k in range(steps):
        updates, new_state = opt.update(g, state, z)
        z_new = optax.apply_updates(z, updates)
        v_new, g_new, (_, p_new) = _value_and_grad(z_new, d)
        if np.isfinite(float(v_new)):
            z, value, g, state, peaks = z_new, v_new, g_new, new_state, p_new
        else:  # outside the feasible set or blown up: refuse the step, halve the step size
            lr *= 0.5
            opt = optax.adam(lr)
            state = opt.init(z)
        trace.append(float(value))
        if (k + 1) % 10 == 0:
            say(f"step {k + 1}/{steps}: objective {float(value):.4f}")
    return z, (value, g, peaks), trace


def _lbfgs(z, at_z, d: _Design, steps: int, say, *, memory: int = 10, halvings: int = 20, tol: float = 1e-7):
    """L-BFGS from `z` (`at_z`: its value, gradient and constraints' peaks) with a
    backtracking line search, every trial one value-and-gradient pass
    (`jaxdea._tuning.backtracking_lbfgs`). Returns the last point, the same three there and
    the objective's history."""
    from .._tuning import backtracking_lbfgs

    def vg(z):
        v, g, (_, peaks) = _value_and_grad(z, d)
        return v, g, peaks

    def on_step(k, value, _z):
        if (k + 1) % 10 == 0:
            say(f"iteration {k + 1}/{steps}: objective {value:.4f}")

    z, at_z, trace, _, reason = backtracking_lbfgs(vg, z, at_z, steps, memory=memory, halvings=halvings, tol=tol,
                                                   on_step=on_step)
    if reason.startswith("iteration"):
        say(reason)
    return z, at_z, trace


def _from_starts(z0, d: _Design, starts: int, steps: int, polish: int, learning_rate: float, seed: int,
                 progress):
    """`steps` Adam steps, then at most `polish` L-BFGS iterations, from `z0` and from
    `starts - 1` starts perturbed from it, drawn from `seed`. Returns the best point, its
    constraints' peaks and each start's objective history."""
    key = jax.random.key(seed)
    best, best_value, best_peaks, history = z0, np.inf, None, []
    for s in range(starts):
        def say(msg, s=s):
            if progress:
                progress(f"start {s + 1}/{starts}, {msg}")

        z = z0 if s == 0 else z0 + 0.5 * jax.random.normal(jax.random.fold_in(key, s), z0.shape)
        value, g, (_, peaks) = _value_and_grad(z, d)
        tries = 0
        while not np.isfinite(float(value)) and tries < 8:
            z = 0.5 * (z + z0)  # pull a perturbed start back towards the feasible one
            value, g, (_, peaks) = _value_and_grad(z, d)
            tries += 1
        z, at_z, trace = _adam(z, (value, g, peaks), d, steps, learning_rate, lambda m: say("Adam " + m))
        if polish:
            z, at_z, more = _lbfgs(z, at_z, d, polish, lambda m: say("L-BFGS " + m))
            trace += more[1:]
        history.append(trace)
        value, _, peaks = at_z
        if float(value) < best_value:
            best, best_value, best_peaks = z, float(value), peaks
    return best, best_peaks, history


def _design_problem(tube: Tube, campaign: tuple, targets: Sequence[str], *, criterion: str, params: Sequence[str],
                    limits: DesignLimits, prob: _Problem, design_grid: int, prior: Sequence[Tube] | None, say):
    """The design problem (`_Design`) of `campaign`'s free experiments, on their coarse
    grids, over `tube` or the tubes of `prior`; and the free experiments' indices."""
    if criterion not in CRITERIA:
        raise ParameterError(f"criterion {criterion!r}: choose from {', '.join(CRITERIA)}")
    phys = _physical_labels(tube.params, prob.layout.names)
    missing = [t for t in targets if t not in phys]
    if missing or not targets:
        raise ParameterError(f"targets {missing or list(targets)} are not among the fitted parameters {phys}")
    free_idx = [i for i, e in enumerate(campaign) if e.free]
    if not free_idx:
        raise ParameterError("no experiment of the campaign has free knots (DesignedExperiment.free)")
    tubes = [tube] if prior is None else list(prior)
    if not tubes or any(t.n_branches != tube.n_branches for t in tubes):
        raise ParameterError(f"prior: give at least one tube, each with the nominal tube's {tube.n_branches} "
                             "creep branches")
    P_lim = min(limit_point(t)[1] for t in tubes)
    P_max = limits.pressure_fraction * P_lim
    for e in campaign:
        P_top, u_top = float(np.max(np.asarray(e.pressure))), float(np.max(np.asarray(e.voltage)))
        if P_top > P_max or u_top > limits.max_voltage:
            raise ParameterError(f"experiment {e.name!r} starts outside the boxes: pressure up to {P_top / MMHG:.1f} "
                                 f"mmHg (at most {P_max / MMHG:.1f}), voltage up to {u_top:.0f} V "
                                 f"(at most {limits.max_voltage:.0f})")
    lowest = " (the lowest of the prior)" if prior is not None else ""
    fixed_names = ", ".join(campaign[i].name for i in range(len(campaign)) if i not in free_idx) or "none"
    say(f"limit point {P_lim / MMHG:.1f} mmHg{lowest}: pressures up to {P_max / MMHG:.1f} mmHg; information of "
        f"the fixed experiments ({fixed_names})")
    p = prob.layout.size()
    widths = tuple(_n_nuisances(e) for e in campaign)
    at = [eqx.tree_at(lambda q: q.tube, prob, t) for t in tubes]
    fixed = jnp.stack([_fixed_rows({i: _factor(_inputs(e), a) for i, e in enumerate(campaign) if i not in free_idx},
                                   p, widths) for a in at])
    pull = [_pull_in_table(t, P_max) for t in tubes]
    coarse = tuple(dataclasses.replace(campaign[i], grid_points=design_grid) for i in free_idx)
    to_physical = jnp.asarray(np.stack([_to_physical(a, phys) for a in at]))
    d = _Design(_problem(tube, params, prob.sensors, prob.rig, 1), _stack(tubes), fixed, to_physical,
                jnp.asarray([phys.index(t) for t in targets]), coarse, tuple(free_idx), widths, criterion,
                jnp.asarray(P_max), jnp.asarray(limits.max_voltage),
                jnp.stack([P for P, _ in pull]), jnp.stack([u for _, u in pull]), limits)
    # the CLI's and the library's paths give the same program (the objective is the
    # largest compilation of a design)
    return strong_types(d), free_idx


def design_campaign(tube: Tube, campaign: Sequence[DesignedExperiment], targets: Sequence[str], *,
                    criterion: str = "A", params: Sequence[str] = STAGE_PARAMS["joint"],
                    limits: DesignLimits | None = None, sensors: Sensors | None = None,
                    rig: VirtualRig | None = None, steps: int = 100, polish: int = 100, starts: int = 3,
                    learning_rate: float = 0.2, seed: int = 0, design_grid: int = 121, substeps: int = 2,
                    prior: Sequence[Tube] | None = None,
                    progress: Callable[[str], None] | None = None) -> DesignResult:
    """Move the free knots of `campaign` (see `design_layout`) to minimise `criterion` on
    the relative variances of `targets` (physical names, e.g. `["K1", "C3"]`) at `tube`,
    within `limits`; `starts` starts (the campaign's own, then perturbed ones drawn from
    `seed`), each `steps` steps of optax's Adam at `learning_rate`, which explores, then at
    most `polish` iterations of L-BFGS with a backtracking line search, which converges;
    on replays of `design_grid` points (one RODAS4 step each) per designed experiment.
    The result's information is then computed on each experiment's own grid with
    `substeps` steps per interval.

    `prior`: tubes to average the criterion over instead of `tube` alone (a Bayesian
    design, e.g. `perturbed_tube` draws); the limits then hold for every one of them,
    and the result carries the information at each (`DesignResult.prior_information`)."""
    t_start = time.perf_counter()
    limits = DesignLimits() if limits is None else limits
    if steps < 0 or polish < 0 or starts < 1:
        raise ParameterError(f"steps = {steps} and polish = {polish} must be >= 0, starts = {starts} >= 1")
    say = progress or (lambda _msg: None)
    campaign = tuple(campaign)
    prob = _problem(tube, params, sensors, rig, substeps)
    d, free_idx = _design_problem(tube, campaign, targets, criterion=criterion, params=params, limits=limits,
                                  prob=prob, design_grid=design_grid, prior=prior, say=say)
    z0 = strong_types(_unconstrained(d.free, float(d.P_max), limits.max_voltage))
    best, best_peaks, history = _from_starts(z0, d, starts, steps, polish, learning_rate, seed, progress)
    out = list(campaign)
    for i, (P, u) in zip(free_idx, _knots(best, d)):
        out[i] = dataclasses.replace(campaign[i], pressure=P, voltage=u)
    out = tuple(out)
    say("information of the designed campaign on the experiments' own grids")
    info = fisher_information(tube, out, params=params, sensors=prob.sensors, rig=prob.rig, substeps=substeps)
    prior_info = None
    if prior is not None:
        say(f"information of the designed campaign at each of the {len(prior)} tubes of the prior")
        prior_info = [fisher_information(t, out, params=params, sensors=prob.sensors, rig=prob.rig, substeps=substeps)
                      for t in prior]
    return DesignResult(out, info, None, list(targets), criterion, history, [float(x) for x in np.asarray(best_peaks)],
                        time.perf_counter() - t_start, prior_info)
