"""Optimal experiment design: the campaign whose records pin down chosen parameters.

**The information of a campaign.** At a tube, the Fisher information of a campaign is the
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

**A campaign** is a tuple of `DesignedExperiment`s: knots of a smooth pressure curve
(`SmoothKnots`; with the syringe prescribed, or a pre-load at which it is blocked) and of a
smooth voltage curve, a duration and the sample rate. `free` says which knots a design may
move; the paper's campaigns are campaigns too (`paper_campaign`), with nothing free.

**Design by gradient.** The criterion on chosen target parameters — `"A"`: the log of the
sum of their relative variances; `"D"`: the log determinant of their covariance; `"E"`:
the log of its largest eigenvalue — is differentiable in the knots: the gradient is the
forward-mode derivative of $F$ (a derivative of sensitivities, so the replay's start, an
equilibrium, carries exact second derivatives). The knots live in boxes (pressure in
$[0, m_P P_{lim}]$, $P_{lim}$ the limit point's pressure under a prescribed syringe;
voltage in the amplifier's range) through a logistic map, and two constraints along every
designed experiment are held by a log barrier: the peak field $u/h_a$ (a soft maximum)
below `DesignLimits.max_field`, and the voltage below `DesignLimits.pull_in_margin` of the
pull-in voltage at the same pressure (prescribed syringe: a blocked one is stiffer, so
this is conservative). optax's Adam minimises criterion + barrier from several starts
(seeded); a step that leaves the feasible set or blows up is refused and the step size
halved. `design_campaign` returns the best design and the history of every start.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import time
from collections.abc import Callable, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from ._campaigns import PRESTRETCH_RADIUS, Condition
from ._errors import JaxdeaError, ParameterError
from ._identify import STAGE_PARAMS, Experiment, Layout, replay_states
from ._inputs import AbstractInput, PiecewiseLinear, SmoothKnots
from ._model import Tube
from ._params import TubeParams
from ._rig import VirtualRig
from ._statics import _first_root, pull_in
from .constants import BREAKDOWN_FIELD, MMHG, P_ATM

# the physical parameters the standard errors are given for, in this order
PHYSICAL = ("K1", "C1", "C2", "C3", "eta0", "k", "eta", "eps_r", "rho_s", "rho_p")
CRITERIA = ("A", "D", "E")


# --- a campaign ------------------------------------------------------------------


class DesignedExperiment(eqx.Module):
    """One experiment of a campaign.

    - `pressure_times`, `pressure` [s, Pa]: knots of the syringe's pressure; with
      `blocked`, only the first counts: the syringe is blocked at it at t = 0 and the
      trapped air sets the pressure from then on.
    - `voltage_times`, `voltage` [s, V]: knots of the amplifier's voltage.
    - `smooth`: the knots are joined by `SmoothKnots` (a designed experiment), else
      linearly (`PiecewiseLinear`: the paper's ramp and rate-limited steps).
    - `campaign`: the label its record carries, which tells the identification what it is
      (`theta1...`: a pressure ramp at u = 0; `theta2...`: with voltage).
    - `free`: which knots a design may move (`"pressure"`, `"voltage"`).
    - `grid_points`: the replay's grid for its information, over the duration (fine
      enough for the inputs: 1 ms for 20 ms rises, a tenth of a second or so for smooth
      knots seconds apart). Experiments with the same grid and syringe share one
      compiled program.
    """

    name: str = eqx.field(static=True)
    campaign: str = eqx.field(static=True)
    duration: float = eqx.field(static=True)
    pressure_times: jax.Array
    pressure: jax.Array
    voltage_times: jax.Array
    voltage: jax.Array
    blocked: bool = eqx.field(static=True, default=False)
    smooth: bool = eqx.field(static=True, default=True)
    free: tuple[str, ...] = eqx.field(static=True, default=())
    grid_points: int = eqx.field(static=True, default=601)
    sample_rate: float = eqx.field(static=True, default=1000.0)

    def __check_init__(self):
        if not (math.isfinite(self.duration) and self.duration > 0):
            raise ParameterError(f"experiment {self.name!r}: duration {self.duration} s must be > 0")
        for what, t, v in (("pressure", self.pressure_times, self.pressure),
                           ("voltage", self.voltage_times, self.voltage)):
            if np.shape(t) != np.shape(v) or np.ndim(t) != 1 or np.shape(t)[0] < 1:
                raise ParameterError(f"experiment {self.name!r}: the {what} knots need 1-d times and values of one "
                                     f"length, got shapes {np.shape(t)} and {np.shape(v)}")
        bad = [f for f in self.free if f not in ("pressure", "voltage")]
        if bad:
            raise ParameterError(f"experiment {self.name!r}: free = {bad}; choose from 'pressure', 'voltage'")
        if not self.campaign.startswith(("theta1", "theta2")):
            raise ParameterError(f"experiment {self.name!r}: campaign {self.campaign!r} must start with 'theta1' "
                                 "(a ramp at u = 0) or 'theta2' (with voltage)")

    def _input(self, times, values) -> AbstractInput:
        return (SmoothKnots if self.smooth else PiecewiseLinear)(times, values)

    def pressure_input(self) -> AbstractInput:
        return self._input(self.pressure_times, self.pressure)

    def voltage_input(self) -> AbstractInput:
        return self._input(self.voltage_times, self.voltage)

    def condition(self) -> Condition:
        """The experiment as a rig `Condition` (its manifest entry): the peak pressure and
        voltage of its knots."""
        return Condition(self.name, self.campaign, float(np.max(np.asarray(self.pressure))),
                         float(np.max(np.asarray(self.voltage))), self.duration, self.blocked, self.sample_rate)

    @property
    def n_samples(self) -> int:
        return int(round(self.duration * self.sample_rate)) + 1


    def describe(self) -> dict:
        return {
            "name": self.name, "campaign": self.campaign, "duration_s": self.duration,
            "syringe": "blocked" if self.blocked else "prescribed", "interpolation": "smooth" if self.smooth else "linear",
            "sample_rate_hz": self.sample_rate, "grid_points": self.grid_points, "free": list(self.free),
            "pressure_knots": {"t_s": np.asarray(self.pressure_times).tolist(), "P_Pa": np.asarray(self.pressure).tolist()},
            "voltage_knots": {"t_s": np.asarray(self.voltage_times).tolist(), "u_V": np.asarray(self.voltage).tolist()},
        }


def experiment_from_dict(d: dict) -> DesignedExperiment:
    """The inverse of `DesignedExperiment.describe` (a campaign file's entry)."""
    try:
        pk, vk = d["pressure_knots"], d["voltage_knots"]
        return DesignedExperiment(
            str(d["name"]), str(d["campaign"]), float(d["duration_s"]),
            jnp.asarray(pk["t_s"], jnp.float64), jnp.asarray(pk["P_Pa"], jnp.float64),
            jnp.asarray(vk["t_s"], jnp.float64), jnp.asarray(vk["u_V"], jnp.float64),
            blocked={"blocked": True, "prescribed": False}[d.get("syringe", "prescribed")],
            smooth={"smooth": True, "linear": False}[d.get("interpolation", "smooth")],
            free=tuple(d.get("free", ())), grid_points=int(d.get("grid_points", 601)),
            sample_rate=float(d.get("sample_rate_hz", 1000.0)))
    except (KeyError, TypeError, ValueError) as e:
        raise JaxdeaError(f"a campaign entry {str(d)[:120]}... is malformed ({type(e).__name__}: {e}); "
                          "it needs name, campaign, duration_s, pressure_knots {t_s, P_Pa}, voltage_knots {t_s, u_V}, "
                          "syringe (prescribed|blocked), interpolation (smooth|linear)") from None


def write_campaign(path: str, campaign: Sequence[DesignedExperiment], extra: dict | None = None, *,
                   overwrite: bool = False) -> None:
    """A campaign as JSON (`jaxdea rig design FILE` runs it)."""
    from ._misc import write_text

    doc = {"jaxdea_campaign": 1, "total_duration_s": total_duration(campaign),
           "experiments": [e.describe() for e in campaign], **(extra or {})}
    write_text(path, json.dumps(doc, indent=2, allow_nan=False) + "\n", overwrite=overwrite)


def read_campaign(path: str) -> tuple[DesignedExperiment, ...]:
    """A campaign file written by `write_campaign` (`jaxdea design`)."""
    if not os.path.isfile(path):
        raise JaxdeaError(f"{path}: no such campaign file (`jaxdea design --out DIR` writes DIR/campaign.json)")
    try:
        with open(path) as f:
            doc = json.load(f)
    except json.JSONDecodeError as e:
        raise JaxdeaError(f"{path}: not a campaign file (JSON error at line {e.lineno}: {e.msg})") from None
    if not isinstance(doc, dict) or "experiments" not in doc or not doc["experiments"]:
        raise JaxdeaError(f"{path}: not a campaign file (no 'experiments' list; `jaxdea design` writes one)")
    return tuple(experiment_from_dict(d) for d in doc["experiments"])


def total_duration(campaign: Sequence[DesignedExperiment]) -> float:
    return float(sum(e.duration for e in campaign))


def paper_campaign(tube: Tube | None = None, *, ramp_s: float = 120.0, step_s: float = 10.0) -> tuple:
    """The paper's Θ1 and Θ2 campaigns (the virtual rig's `theta1`, `theta2`): a linear
    pressure ramp 0 → 125 mmHg at u = 0, then the syringe blocked at the 1.85 cm
    pre-stretch with 4 kV and 5 kV steps of 20 ms rise at 0.5 s."""
    from ._statics import prestretch_pressure

    tube = Tube() if tube is None else tube
    P_pre = float(prestretch_pressure(tube, PRESTRETCH_RADIUS))
    ramp = DesignedExperiment("theta1-ramp", "theta1", ramp_s, jnp.array([0.0, ramp_s]),
                              jnp.array([0.0, 125.0 * MMHG]), jnp.array([0.0]), jnp.array([0.0]),
                              smooth=False, sample_rate=100.0)
    steps = [DesignedExperiment(f"theta2-{kv:g}kV", "theta2-step", step_s, jnp.array([0.0]), jnp.array([P_pre]),
                                jnp.array([0.0, 0.5, 0.52, step_s]), jnp.array([0.0, 0.0, kv * 1e3, kv * 1e3]),
                                blocked=True, smooth=False, grid_points=int(step_s * 1000) + 1)
             for kv in (4.0, 5.0)]
    return (ramp, *steps)


def design_layout(budget: float, tube: Tube | None = None, *, step_s: float = 10.0, knots: int = 7) -> tuple:
    """The default campaign to design within `budget` seconds: the paper's two Θ2 steps
    (fixed: the creep and the electrical parameters' information), then the rest of the
    budget in two designed experiments — a pressure curve at u = 0 (60 %) and a pressure
    curve with a voltage curve, syringe prescribed (40 %) — each with `knots` knots of
    each curve, started at modest values inside every limit."""
    rest = budget - 2 * step_s
    if not rest >= 20.0:
        raise ParameterError(f"budget {budget:g} s leaves {rest:g} s beside the two {step_s:g} s steps; "
                             f"give at least {2 * step_s + 20:g} s")
    _, *steps = paper_campaign(tube, step_s=step_s)
    d1 = round(0.6 * rest, 6)
    d2 = round(rest - d1, 6)
    t1, t2 = jnp.linspace(0.0, d1, knots), jnp.linspace(0.0, d2, knots)
    ramp = DesignedExperiment("design-ramp", "theta1-design", d1, t1, jnp.linspace(0.0, 100.0 * MMHG, knots),
                              jnp.array([0.0]), jnp.array([0.0]), free=("pressure",))
    loaded = DesignedExperiment("design-loaded", "theta2-design", d2, t2, jnp.full((knots,), 80.0 * MMHG),
                                t2, jnp.linspace(0.0, 2e3, knots).at[0].set(0.0), free=("pressure", "voltage"))
    return (ramp, loaded, *steps)


# --- the information -------------------------------------------------------------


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


KNOTS = 8  # knots are padded to a multiple of this, so that campaigns share compiled programs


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
    from ._statics import equilibrium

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


def fisher_information(tube: Tube, campaign: Sequence[DesignedExperiment], *,
                       params: Sequence[str] = STAGE_PARAMS["joint"], sensors: Sensors | None = None,
                       rig: VirtualRig | None = None, substeps: int = 2) -> Information:
    """The Fisher information of `campaign` at `tube` for the fit coordinates of `params`
    (the identification's stage names: default the joint stage's), with the pressure
    levels (and a blocked syringe's slopes) as nuisances. See the module docstring."""
    prob = _problem(tube, params, sensors, rig, substeps)
    names = [e.name for e in campaign]
    if len(set(names)) != len(names):
        raise ParameterError(f"the experiments' names must differ: {names}")
    factors = {e.name: np.asarray(_block_jit(_inputs(e), prob)) for e in campaign}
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


# --- the design ------------------------------------------------------------------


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
    from ._statics import prestretch_pressure

    r0 = tube.geometry.r0
    slope = jax.grad(lambda r: prestretch_pressure(tube, r + r0))
    r = _first_root(slope, 1e-4, 1.5 * r0, "limit point of the pressure-radius curve")
    return float(r + r0), float(prestretch_pressure(tube, r + r0))


def _pull_in_table(tube: Tube, P_max: float, n: int = 49):
    P = jnp.linspace(0.0, P_max, n)
    return P, jax.jit(jax.vmap(lambda p: pull_in(tube, p).voltage))(P)


class _Design(eqx.Module):
    """The fixed part of a design problem: what the objective closes over."""

    prob: _Problem
    fixed: jax.Array  # the stacked factors of the experiments that are not designed
    to_physical: jax.Array
    targets: jax.Array  # indices into the physical parameters
    free: tuple  # DesignedExperiment per free slot
    slots: tuple[int, ...] = eqx.field(static=True)
    widths: tuple[int, ...] = eqx.field(static=True)  # every experiment's nuisances, in campaign order
    criterion: str = eqx.field(static=True)
    P_max: jax.Array
    u_max: jax.Array
    pull_in_P: jax.Array
    pull_in_u: jax.Array
    limits: DesignLimits = eqx.field(static=True)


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


def _free_block(inp: _Inputs, d: _Design):
    """A designed experiment's rows (its J and its nuisances' priors) and its
    constraints' soft peaks (field, pull-in), in units of their limits."""
    B, (tube, xs, ts, u) = _block(inp, d.prob)
    ha = jax.vmap(lambda x: tube.kinematics(x[0]).ha)(xs)
    P, _ = _signals(inp, ts)
    field = u / ha / d.limits.max_field
    pull = u / (d.limits.pull_in_margin * jnp.interp(P, d.pull_in_P, d.pull_in_u))
    tau = d.limits.sharpness
    return B, jnp.stack([tau * jax.nn.logsumexp(field / tau), tau * jax.nn.logsumexp(pull / tau)])


def _objective(z, d: _Design):
    """criterion + barrier (+∞ outside the feasible set), the criterion and the
    constraints' soft peaks."""
    p = d.prob.layout.size()
    inputs = [_inputs(e, P, u) for e, (P, u) in zip(d.free, _knots(z, d))]
    # experiments of one syringe and grid are replayed together (one trace, vmapped)
    groups: dict = {}
    for i, inp in enumerate(inputs):
        groups.setdefault((inp.blocked, inp.n_grid), []).append(i)
    blocks, peaks = [None] * len(inputs), [None] * len(inputs)
    for members in groups.values():
        stacked = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *[inputs[i] for i in members])
        B, pk = jax.vmap(lambda inp: _free_block(inp, d))(stacked)
        for j, i in enumerate(members):
            blocks[i], peaks[i] = B[j], pk[j]
    off = _offsets(d.widths)
    rows = jnp.concatenate([d.fixed] + [_placed(B, p, off[i], sum(d.widths)) for B, i in zip(blocks, d.slots)])
    crit = _criterion_of(_physical_covariance(rows, p, d.to_physical), d.targets, d.criterion)
    peaks = jnp.concatenate(peaks)
    ok = jnp.all(peaks < 1.0) & jnp.isfinite(crit)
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
    """A designed campaign: its experiments, its information and the paper's, the
    criterion's history per start, and the constraints' peaks (in units of their limits)."""

    campaign: tuple
    information: Information
    reference: Information | None
    targets: list[str]
    criterion: str
    history: list[list[float]]
    peaks: list[float]
    seconds: float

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
        return out


def design_campaign(tube: Tube, campaign: Sequence[DesignedExperiment], targets: Sequence[str], *,
                    criterion: str = "A", params: Sequence[str] = STAGE_PARAMS["joint"],
                    limits: DesignLimits | None = None, sensors: Sensors | None = None,
                    rig: VirtualRig | None = None, steps: int = 60, starts: int = 3, learning_rate: float = 0.2,
                    seed: int = 0, design_grid: int = 121, substeps: int = 2,
                    progress: Callable[[str], None] | None = None) -> DesignResult:
    """Move the free knots of `campaign` (see `design_layout`) to minimise `criterion` on
    the relative variances of `targets` (physical names, e.g. `["K1", "C3"]`) at `tube`,
    within `limits`; `starts` starts (the campaign's own, then perturbed ones drawn from
    `seed`), `steps` Adam steps each, on replays of `design_grid` points (one RODAS4 step
    each) per designed experiment. The result's information is then computed on each
    experiment's own grid with `substeps` steps per interval."""
    t_start = time.perf_counter()
    limits = DesignLimits() if limits is None else limits
    if criterion not in CRITERIA:
        raise ParameterError(f"criterion {criterion!r}: choose from {', '.join(CRITERIA)}")
    prob = _problem(tube, params, sensors, rig, substeps)
    phys = _physical_labels(tube.params, prob.layout.names)
    missing = [t for t in targets if t not in phys]
    if missing or not targets:
        raise ParameterError(f"targets {missing or list(targets)} are not among the fitted parameters {phys}")
    say = progress or (lambda _msg: None)
    campaign = tuple(campaign)
    free_idx = [i for i, e in enumerate(campaign) if e.free]
    if not free_idx:
        raise ParameterError("no experiment of the campaign has free knots (DesignedExperiment.free)")
    _, P_lim = limit_point(tube)
    P_max = limits.pressure_fraction * P_lim
    for e in campaign:
        P_top, u_top = float(np.max(np.asarray(e.pressure))), float(np.max(np.asarray(e.voltage)))
        if P_top > P_max or u_top > limits.max_voltage:
            raise ParameterError(f"experiment {e.name!r} starts outside the boxes: pressure up to {P_top / MMHG:.1f} "
                                 f"mmHg (at most {P_max / MMHG:.1f}), voltage up to {u_top:.0f} V "
                                 f"(at most {limits.max_voltage:.0f})")
    say(f"limit point {P_lim / MMHG:.1f} mmHg: pressures up to {P_max / MMHG:.1f} mmHg; information of the fixed "
        f"experiments ({', '.join(campaign[i].name for i in range(len(campaign)) if i not in free_idx) or 'none'})")
    p = prob.layout.size()
    widths = tuple(_n_nuisances(e) for e in campaign)
    fixed = _fixed_rows({i: _block_jit(_inputs(e), prob) for i, e in enumerate(campaign) if i not in free_idx}, p,
                        widths)
    pull_P, pull_u = _pull_in_table(tube, P_max)
    coarse = tuple(dataclasses.replace(campaign[i], grid_points=design_grid) for i in free_idx)
    coarse_prob = _problem(tube, params, prob.sensors, prob.rig, 1)
    d = _Design(coarse_prob, fixed, jnp.asarray(_to_physical(prob, phys)), jnp.asarray([phys.index(t) for t in targets]),
                coarse, tuple(free_idx), widths, criterion, jnp.asarray(P_max), jnp.asarray(limits.max_voltage),
                pull_P, pull_u, limits)
    z0 = _unconstrained(coarse, P_max, limits.max_voltage)
    key = jax.random.key(seed)
    best, best_value, best_peaks, history = z0, np.inf, None, []
    for s in range(starts):
        z = z0 if s == 0 else z0 + 0.5 * jax.random.normal(jax.random.fold_in(key, s), z0.shape)
        value, g, (_, peaks) = _value_and_grad(z, d)
        tries = 0
        while not np.isfinite(float(value)) and tries < 8:  # pull a perturbed start back towards the feasible one
            z = 0.5 * (z + z0)
            value, g, (_, peaks) = _value_and_grad(z, d)
            tries += 1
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
            if progress and (k + 1) % 10 == 0:
                say(f"start {s + 1}/{starts}, step {k + 1}/{steps}: objective {float(value):.4f}")
        history.append(trace)
        if float(value) < best_value:
            best, best_value, best_peaks = z, float(value), peaks
    knots = _knots(best, d)
    out = list(campaign)
    for i, (P, u) in zip(free_idx, knots):
        out[i] = dataclasses.replace(campaign[i], pressure=P, voltage=u)
    out = tuple(out)
    say("information of the designed campaign on the experiments' own grids")
    info = fisher_information(tube, out, params=params, sensors=prob.sensors, rig=prob.rig, substeps=substeps)
    return DesignResult(out, info, None, list(targets), criterion, history, [float(x) for x in np.asarray(best_peaks)],
                        time.perf_counter() - t_start)


# --- on the rig --------------------------------------------------------------------


def run_design_on_rig(rig: VirtualRig, campaign: Sequence[DesignedExperiment], seed: int = 0, *,
               tube_name: str = "virtual", progress: Callable[[str], None] | None = None) -> list:
    """Run a campaign on the virtual rig: one `CampaignRecord` per experiment, record `i`
    with the sensor noise of `fold_in(key(seed), i)` (as `run_campaigns`), labelled with
    its `campaign` so that `identify` knows what it is. A prescribed syringe's record
    names its pressure knots' times (`pressure_knots_s`, `pressure_interpolation`), so
    that the identification fits the commanded curve to the pressure samples. A run whose
    breakdown guard tripped says so in its summary and metadata, as the paper's campaigns
    do."""
    from ._campaigns import _rig_for, record_of_run
    from ._rig import OpenLoop

    base = jax.random.key(seed)
    out = []
    for i, e in enumerate(campaign):
        cond = e.condition()
        if progress:
            progress(f"[{i + 1}/{len(campaign)}] {e.name}: {e.duration:g} s at {e.sample_rate:g} Hz")
        r = _rig_for(rig, cond)
        run = r.run(e.n_samples, OpenLoop(e.voltage_input()), e.pressure_input(), blocked=e.blocked,
                    key=jax.random.fold_in(base, i))
        meta = None if e.blocked else {
            "pressure_knots_s": ",".join(f"{float(t):.9g}" for t in np.asarray(e.pressure_times)),
            "pressure_interpolation": "smooth" if e.smooth else "linear"}
        out.append(record_of_run(r, cond, run, tube_name=tube_name, seed=seed, metadata=meta))
    return out
