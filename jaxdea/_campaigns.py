"""The paper's experimental campaigns (section 3, SPEC §4) on the virtual rig.

- Θ1 (`theta1`): slow pressure ramp at u = 0, quasi-static; radius only matters.
- Θ2 (`theta2`): the syringe blocked at the pre-stretch pressure (R = 1.85 cm), then a
  voltage "step" with a 20 ms rise to 4 kV and to 5 kV; fast deformation, then creep.
  Its current over the first second is the ρ campaign.
- validation (`validation`): the Table 2 conditions, (P, u) = (120, 4), (100, 5),
  (100, 4), (80, 5), (80, 4) mmHg/kV, blocked syringe, 20 ms rise.

Each campaign returns `CampaignRecord`s: the record (SPEC §7), the rig's run (with the
truth no real rig gives) and a summary for the manifest.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ._errors import JaxdeaError, OverwriteError, ParameterError
from ._inputs import Constant, Ramp, rate_limited_step
from ._misc import check_output_folder, is_incomplete, mark_complete, mark_incomplete, write_text
from ._model import Tube
from ._params import TubeParams, params_to_dict
from ._records import Record, write_record
from ._rig import OpenLoop, RigRun, VirtualRig
from ._statics import prestretch_pressure
from .units import MMHG

CAMPAIGNS = ("theta1", "theta2", "validation")
PRESTRETCH_RADIUS = 0.0185  # m, the paper's pre-stretch R = 1.85 cm
VALIDATION_CONDITIONS = ((120.0, 4.0), (100.0, 5.0), (100.0, 4.0), (80.0, 5.0), (80.0, 4.0))  # mmHg, kV
# the paper's Fig. 8, along its Θ2 runs
PAPER_FIG8 = {"C_nF": (17.3, 20.4), "Rs_kOhm": (495.5, 505.7)}


@dataclasses.dataclass(frozen=True)
class Condition:
    """One experiment of a campaign."""

    name: str
    campaign: str
    pressure_Pa: float  # constant pressure, or the ramp's end for theta1
    voltage_V: float
    duration_s: float
    blocked: bool
    sample_rate_hz: float = 1000.0
    t_on_s: float = 0.5
    rise_s: float = 20e-3

    def describe(self) -> dict:
        return dataclasses.asdict(self)


@dataclasses.dataclass
class CampaignRecord:
    condition: Condition
    record: Record
    run: RigRun
    summary: dict


def perturbed_tube(key, spread: float, tube: Tube | None = None) -> Tube:
    """A second tube "of the same fabrication": every identifiable parameter of `tube`
    (default Table 1) multiplied by a factor drawn uniformly in [1 − spread, 1 + spread]."""
    if not 0 <= spread < 1:
        raise ParameterError(f"spread = {spread} must be in [0, 1) (e.g. 0.1 for ±10 %)")
    tube = Tube() if tube is None else tube
    leaves, treedef = jax.tree_util.tree_flatten(tube.params)
    keys = jax.random.split(key, len(leaves))
    new = [leaf * jax.random.uniform(k, jnp.shape(leaf), minval=1 - spread, maxval=1 + spread)
           for leaf, k in zip(leaves, keys)]
    params = jax.tree_util.tree_unflatten(treedef, new)
    params = TubeParams(params.K1, params.C1, params.C2, params.C3, params.eta0, params.k, params.eta,
                        params.eps_r, params.rho_s, params.rho_p)  # re-run the checks
    return Tube(params, tube.geometry)


def conditions(campaign: str, *, quick: bool = False) -> list[Condition]:
    """The experiments of a campaign (`quick`: shorter runs, for tests and first looks)."""
    if campaign == "theta1":
        return [Condition("theta1-ramp", "theta1", 125.0 * MMHG, 0.0, 20.0 if quick else 120.0,
                          blocked=False, sample_rate_hz=100.0)]
    if campaign == "theta2":
        dur = 3.0 if quick else 10.0
        return [Condition(f"theta2-{kv:g}kV", "theta2", float("nan"), kv * 1e3, dur, blocked=True)
                for kv in (4.0, 5.0)]
    if campaign == "validation":
        dur = 3.0 if quick else 5.0
        return [Condition(f"validation-{p:g}mmHg-{kv:g}kV", "validation", p * MMHG, kv * 1e3, dur, blocked=True)
                for p, kv in VALIDATION_CONDITIONS]
    raise JaxdeaError(f"unknown campaign {campaign!r}; choose from {', '.join(CAMPAIGNS)} or 'all'")


def _rig_for(rig: VirtualRig, cond: Condition) -> VirtualRig:
    if cond.sample_rate_hz == rig.sample_rate:
        return rig
    # keep the integrator step near 1 ms whatever the sample rate
    substeps = max(1, int(round(rig.substeps * rig.sample_rate / cond.sample_rate_hz)))
    return dataclasses.replace(rig, sample_rate=cond.sample_rate_hz, substeps=substeps)


def run_condition(rig: VirtualRig, cond: Condition, key, *, tube_name: str = "virtual",
                  seed: int | None = None) -> CampaignRecord:
    """Run one condition on the rig and turn it into a record."""
    rig = _rig_for(rig, cond)
    n = int(round(cond.duration_s * cond.sample_rate_hz)) + 1
    if cond.campaign == "theta1":
        pressure = Ramp(0.0, cond.duration_s, 0.0, cond.pressure_Pa)
        controller = OpenLoop(Constant(0.0))
    else:
        P = cond.pressure_Pa
        if not np.isfinite(P):  # pre-stretch to R = 1.85 cm
            P = float(prestretch_pressure(rig.tube, PRESTRETCH_RADIUS))
            cond = dataclasses.replace(cond, pressure_Pa=P)
        pressure = Constant(P)
        controller = OpenLoop(rate_limited_step(cond.voltage_V, cond.t_on_s, cond.rise_s))
    run = rig.run(n, controller, pressure, blocked=cond.blocked, key=key)
    return record_of_run(rig, cond, run, tube_name=tube_name, seed=seed)


def record_of_run(rig: VirtualRig, cond: Condition, run: RigRun, *, tube_name: str = "virtual",
                  seed: int | None = None, metadata: dict[str, str] | None = None) -> CampaignRecord:
    """A rig's run of `cond` as a record (SPEC §7), with its summary for the manifest;
    `metadata`: more lines for the record (a designed experiment's input knots)."""
    run = jax.tree_util.tree_map(np.asarray, run)
    summary = summarise(rig, run)
    if summary["non_finite"]:
        raise JaxdeaError(f"{cond.name}: the rig's run became non-finite (a voltage beyond pull-in?)")
    meta = {
        "campaign": cond.campaign if cond.campaign != "theta2" else "theta2-step",
        "condition": cond.name,
        "sample_rate_hz": f"{cond.sample_rate_hz:g}",
        "tube": tube_name,
        "source": "jaxdea virtual rig",
        "voltage_hold": "zoh",
        "syringe": "blocked" if cond.blocked else "prescribed",
    }
    if seed is not None:
        meta["seed"] = str(seed)
    meta.update(metadata or {})
    if summary["breakdown_trips"]:
        meta["breakdown_guard"] = f"tripped at t = {summary['breakdown_time_s']:.6g} s"
    columns = {
        "time_s": run.ts, "pressure_Pa": run.pressure, "voltage_V": run.voltage,
        "radius_m": run.radius, "current_A": run.current, "command_V": run.command,
    }
    return CampaignRecord(cond, Record(columns=columns, metadata=meta), run, summary)


def summarise(rig: VirtualRig, run: RigRun) -> dict:
    """Ranges along a run: C(r), R_s(r), pressure, radius; breakdown events."""
    tube = rig.tube
    r = jnp.asarray(run.states[:, 0])
    C = np.asarray(jax.vmap(tube.capacitance)(r))
    Rs = np.asarray(jax.vmap(tube.series_resistance)(r))
    Rp = np.asarray(jax.vmap(tube.parallel_resistance)(r))
    trips = np.flatnonzero(run.tripped)
    ha = np.asarray(jax.vmap(lambda q: tube.kinematics(q).ha)(r))
    return {
        "non_finite": bool(not np.all(np.isfinite(run.states))),
        "C_nF": [float(C.min() * 1e9), float(C.max() * 1e9)],
        "Rs_kOhm": [float(Rs.min() / 1e3), float(Rs.max() / 1e3)],
        "Rp_TOhm": [float(Rp.min() / 1e12), float(Rp.max() / 1e12)],
        "pressure_mmHg": [float(run.true_pressure.min() / MMHG), float(run.true_pressure.max() / MMHG)],
        "radius_cm": [float(run.true_radius.min() * 100), float(run.true_radius.max() * 100)],
        "peak_field_V_per_um": float(np.max(np.abs(run.voltage) / ha) / 1e6),
        "breakdown_trips": int(trips.size > 0),
        "breakdown_time_s": float(run.ts[trips[0]]) if trips.size else None,
    }


def run_campaigns(rig: VirtualRig, campaigns: Sequence[str], seed: int = 0, *, quick: bool = False,
                  tube_name: str = "virtual", progress=None, only: Sequence[int] | None = None) -> list[CampaignRecord]:
    """Run campaigns; record `i` of the whole list uses `fold_in(key(seed), i)`. `only`:
    the places in that list to run (each still with its own key), e.g. to run some
    records beside others."""
    out = []
    base = jax.random.key(seed)
    conds = [c for name in campaigns for c in conditions(name, quick=quick)]
    for i, cond in enumerate(conds):
        if only is not None and i not in only:
            continue
        if progress:
            progress(f"[{i + 1}/{len(conds)}] {cond.name}: {cond.duration_s:g} s at {cond.sample_rate_hz:g} Hz")
        out.append(run_condition(rig, cond, jax.random.fold_in(base, i), tube_name=tube_name, seed=seed))
    return out


def rig_config(rig: VirtualRig) -> dict:
    def sensor(s):
        return {"noise": float(s.noise), "offset": float(s.offset), "resolution": float(s.resolution)}

    a = rig.amplifier
    return {
        "sample_rate_hz": rig.sample_rate, "substeps": rig.substeps, "method": rig.method,
        "amplifier": {"gain": float(a.gain), "u_min_V": float(a.u_min), "u_max_V": float(a.u_max),
                      "slew_rate_V_per_s": float(a.slew_rate)},
        "radius_sensor_m": sensor(rig.radius_sensor), "pressure_sensor_Pa": sensor(rig.pressure_sensor),
        "current_sensor_A": sensor(rig.current_sensor),
        "air_volume_m3": float(rig.air_volume), "atmospheric_pressure_Pa": float(rig.atmospheric_pressure),
        "breakdown_field_V_per_m": float(rig.breakdown_field),
    }


def _output_names(conds: Sequence[Condition], figures: bool = True) -> list[str]:
    names = [f"{c.name}.csv" for c in conds] + ["manifest.json"]
    return names + ([f"{c.name}.png" for c in conds] if figures else [])


def check_outputs(out_dir: str, conds: Sequence[Condition], *, overwrite: bool = False, figures: bool = True) -> None:
    """Refuse early (before any run) when `out_dir` cannot hold the outputs or already
    holds one of the files (unless they are those of a write that did not finish)."""
    check_output_folder(out_dir)
    if overwrite or not os.path.isdir(out_dir) or is_incomplete(out_dir):
        return
    existing = [n for n in _output_names(conds, figures) if os.path.exists(os.path.join(out_dir, n))]
    if existing:
        raise OverwriteError(f"{out_dir}: {', '.join(existing)} exist(s); refusing to overwrite (use --force)")


def write_campaigns(out_dir: str, results: Sequence[CampaignRecord], rig: VirtualRig, *, seed: int,
                    tube_source: str, spread: float = 0.0, overwrite: bool = False, figures: bool = True) -> str:
    """Write records, PNGs and `manifest.json` into `out_dir`; returns the manifest path.
    Refuses to replace any existing file unless `overwrite` (other files are left alone).
    The folder is marked incomplete (`jaxdea._misc.INCOMPLETE`) until the manifest, the
    last file, is written: an interrupted write is replaced by the next one."""
    from ._plot import plot_record

    check_outputs(out_dir, [r.condition for r in results], overwrite=overwrite, figures=figures)
    os.makedirs(out_dir, exist_ok=True)
    overwrite = overwrite or is_incomplete(out_dir)
    mark_incomplete(out_dir, "jaxdea rig")
    entries = []
    for r in results:
        path = os.path.join(out_dir, f"{r.condition.name}.csv")
        write_record(path, r.record, overwrite=overwrite)
        if figures:
            plot_record(r.record, os.path.join(out_dir, f"{r.condition.name}.png"), r.condition.name,
                        overwrite=overwrite)
        entry = {"file": os.path.basename(path), "condition": r.condition.describe(),
                 "n_samples": int(r.record.time.size), **{k: v for k, v in r.summary.items() if k != "non_finite"}}
        if r.condition.campaign == "theta2":
            entry["paper_fig8"] = PAPER_FIG8
        entries.append(entry)
    manifest = {
        "jaxdea_manifest": 1,
        "seed": seed,
        "tube": {"source": tube_source, "spread": spread, "params": params_to_dict(rig.tube.params)},
        "rig": rig_config(rig),
        "records": entries,
    }
    path = os.path.join(out_dir, "manifest.json")
    write_text(path, json.dumps(manifest, indent=2, allow_nan=False) + "\n", overwrite=overwrite)
    mark_complete(out_dir)
    return path
