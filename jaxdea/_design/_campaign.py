"""A campaign, its files and its runs on the virtual rig.

A campaign is a tuple of `DesignedExperiment`s: knots of a smooth pressure curve
(`SmoothKnots`; with the syringe prescribed, or a pre-load at which it is blocked) and of a
smooth voltage curve, a duration and the sample rate. `free` says which knots a design may
move; the paper's campaigns are campaigns too (`paper_campaign`), with nothing free.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._campaigns import PRESTRETCH_RADIUS, Condition
from .._errors import JaxdeaError, ParameterError
from .._inputs import AbstractInput, PiecewiseLinear, SmoothKnots
from .._model import Tube
from .._rig import VirtualRig
from ..constants import MMHG

# the physical parameters the standard errors are given for, in this order
PHYSICAL = ("K1", "C1", "C2", "C3", "eta0", "k", "eta", "eps_r", "rho_s", "rho_p")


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
            "syringe": "blocked" if self.blocked else "prescribed",
            "interpolation": "smooth" if self.smooth else "linear",
            "sample_rate_hz": self.sample_rate, "grid_points": self.grid_points, "free": list(self.free),
            "pressure_knots": {"t_s": np.asarray(self.pressure_times).tolist(),
                               "P_Pa": np.asarray(self.pressure).tolist()},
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
    from .._misc import write_text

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
    from .._statics import prestretch_pressure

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


KNOTS = 8  # knots are padded to a multiple of this, so that campaigns share compiled programs


def run_design_on_rig(rig: VirtualRig, campaign: Sequence[DesignedExperiment], seed: int = 0, *,
               tube_name: str = "virtual", progress: Callable[[str], None] | None = None) -> list:
    """Run a campaign on the virtual rig: one `CampaignRecord` per experiment, record `i`
    with the sensor noise of `fold_in(key(seed), i)` (as `run_campaigns`), labelled with
    its `campaign` so that `identify` knows what it is. A prescribed syringe's record
    names its pressure knots' times (`pressure_knots_s`, `pressure_interpolation`), so
    that the identification fits the commanded curve to the pressure samples. A run whose
    breakdown guard tripped says so in its summary and metadata, as the paper's campaigns
    do."""
    from .._campaigns import _rig_for, record_of_run
    from .._rig import OpenLoop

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
