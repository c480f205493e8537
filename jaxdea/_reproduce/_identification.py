"""The campaigns on the rig, the staged identification and its comparison with the truth.

Also Table 2 (validation) and the figures of the fits.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._campaigns import conditions, run_campaigns, write_campaigns
from .._identify import (
    STOP_DECREMENT,
    AbstractOptimiser,
    Minimum,
    default_start,
    experiment_from_record,
    fit_creep_order,
    fit_stage,
    joint_starts,
    reduced_truth,
    replay,
    replay_substeps,
    validation_rmse,
)
from .._model import Tube
from .._params import TubeParams, params_to_dict
from .._plot import plot_fits
from ._settings import PAPER_TABLE2

CAMPAIGNS = ("theta1", "theta2", "validation")


def _n_records(s, campaigns=CAMPAIGNS) -> int:
    return sum(len(conditions(c, quick=s.quick_campaigns)) for c in campaigns)


def _campaign_runs(rig, seed, s, ramp: bool):
    """The campaigns' runs on the rig: the Θ1 ramp (`ramp`), which the first fit needs
    alone, or the others; each with the key of its place among all of them."""
    n_ramp = _n_records(s, ("theta1",))
    return run_campaigns(rig, CAMPAIGNS, seed, quick=s.quick_campaigns,
                         only=range(n_ramp) if ramp else range(n_ramp, _n_records(s)))


def _write_campaigns(runs, rig, seed, out_dir, overwrite):
    write_campaigns(os.path.join(out_dir, "records"), runs, rig, seed=seed, tube_source="Table 1",
                    overwrite=overwrite, figures=False)


def _campaigns_message(s, seed) -> str:
    return f"campaigns on the virtual rig: {_n_records(s)} records (Θ1 ramp, Θ2 steps, validation), seed {seed}"


def _fitted(recs) -> list:
    return [r for r in recs if not r.metadata["campaign"].startswith("validation")]


def _stage_inputs(recs, s):
    """What every stage of the fits is given: the records fitted, the start, the options
    and the parameters held."""
    fit_recs = _fitted(recs)
    start = default_start()
    # the prior of every stage is the start (fit_stage's prior_sigma, one e-fold), not the previous
    # stage's result: a prior that followed the chain let Θ1, fitted with the start's creep, take K1
    # towards 0, where its log-coordinate gradient vanishes
    kw = dict(max_steps=s.max_steps, progress=None, jacobian=s.jacobian, prior=start)
    # K1 (the longitudinal spring, ~0.1 % of the load) is not determined by these experiments and
    # trades against the Yeoh constants (tests/test_identify.py): it is held at its start value
    fix_k1 = ("K1",) if s.hold_k1 else ()
    return fit_recs, start, kw, fix_k1


class _AtTheStart(AbstractOptimiser):
    """An optimiser that stays where it starts: a fit with it compiles the stage's
    residual-and-Jacobian program, evaluates it at the start and moves nothing."""

    def minimise(self, res, jac, theta0, *, max_steps, tol=STOP_DECREMENT, history=None, progress=None, label="fit"):
        return Minimum(jnp.asarray(theta0), 0, "stayed at the start")


def _compile_fits_ahead(recs, s):
    """The joint refinement's programs, compiled from the start while the staged fits run:
    a program depends on the records' shapes and the tubes' structure, not on the values
    the earlier stages find, so the joint refinement then finds its programs compiled.
    Fits nothing."""
    fit_recs, _, kw, fix_k1 = _stage_inputs(recs, s)
    n0 = min(s.orders)
    fit_creep_order(fit_recs, default_start(n0), orders=s.orders, stage="joint", starts={n0: default_start(n0)},
                    fixed=fix_k1, coordinates=s.joint_coordinates,
                    **{**kw, "optimizer": _AtTheStart(), "max_steps": s.joint_steps})


def _identification(ramp_recs, more: Callable[[], list], truth: TubeParams, s, say):
    """The staged fits: Θ1 on `ramp_recs`, then the others on all records, `more()` giving
    the rest (it may wait for them)."""
    fit_recs, start, kw, fix_k1 = _stage_inputs(ramp_recs, s)
    t0 = time.perf_counter()
    say("identification Θ1 = [K1, C1, C2, C3] on the slow ramp (Yeoh through Cα, Cβ, Cγ"
        + ("; K1 held at its start value)" if s.hold_k1 else ")"))
    f1 = fit_stage("theta1", fit_recs, start, fixed=fix_k1, coordinates=s.theta1_coordinates, **kw)
    tube = Tube(f1.params, start.geometry)
    fit_recs = _fitted(ramp_recs + more())
    say(f"identification Θ2 = [η0, k_j, η_j, εr] for n = {', '.join(map(str, s.orders))} creep branches")
    order = fit_creep_order(fit_recs, tube, orders=s.orders, **kw)
    tube = Tube(order.best.params, start.geometry)
    if s.rho_stage:
        say(f"identification ρ = [ρ_s, ρ_p] on the current (n = {order.chosen} chosen by BIC)")
        f3 = fit_stage("rho", fit_recs, tube, **kw)
        tube = Tube(f3.params, start.geometry)
    # the order is chosen again on the joint refinement, where the elastic constants move
    # too: the staged Θ2 sees the ramp's creep lag through Θ1's constants (the start's creep)
    starts = joint_starts(order, tube)
    say(f"joint refinement of all parameters on all records (radius and current), n = "
        f"{', '.join(map(str, s.orders))} creep branches")
    joint = fit_creep_order(fit_recs, next(iter(starts.values())), orders=s.orders, stage="joint",
                            starts=starts, fixed=fix_k1, coordinates=s.joint_coordinates,
                            **{**kw, "max_steps": s.joint_steps,
                               "progress": lambda m: say(m) if "branch(es)" in m else None})
    f4 = joint.best
    tube = Tube(f4.params, start.geometry)
    est = params_to_dict(tube.params)
    rows, undetermined = _parameter_rows(truth, tube.params, f4, fix_k1)
    tau_true = np.asarray(truth.eta) / np.asarray(truth.k)
    tau_est = np.asarray(tube.params.eta) / np.asarray(tube.params.k)
    return tube, {
        "jacobian": s.jacobian,
        "start": params_to_dict(start.params),
        "estimate": est,
        "parameters": rows,
        "creep": {"orders": joint.summary(), "chosen_branches": joint.chosen, "theta2_orders": order.summary(),
                  "time_constants_true_s": sorted(tau_true.tolist()),
                  "time_constants_estimated_s": sorted(tau_est.tolist()),
                  "k_estimated": np.asarray(tube.params.k).tolist(),
                  "eta_estimated": np.asarray(tube.params.eta).tolist()},
        "stages": [f1.summary(), order.best.summary()] + ([f3.summary()] if s.rho_stage else [])
        + [f.summary() for f in joint.fits.values()],
        "undetermined": undetermined,
        "seconds": time.perf_counter() - t0,
    }


def _parameter_rows(truth: TubeParams, params: TubeParams, fit, held) -> tuple[dict, list]:
    """Each identified parameter against the truth (a creep branch and η0 against the truth
    as a model of the fitted order sees it), with its relative standard error from `fit`,
    and the parameters the records do not determine."""
    est = params_to_dict(params)
    true = params_to_dict(truth)
    scalar = ("K1", "C1", "C2", "C3", "eps_r", "rho_s", "rho_p", "eta0")
    stds = dict(fit.summary()["relative_std_error"])
    stds.update(_yeoh_relative_std(fit))
    undetermined = sorted(set(fit.unidentifiable) - {"Ca", "Cb", "Cg"}
                          | {k for k in ("C1", "C2", "C3") if not stds.get(k, np.inf) < 0.1})
    # the truth as a model with the fitted number of branches sees it (a 0.67 ms branch is a
    # dashpot at 1 kHz; branches of near-equal τ add), for the comparison of η0 and the branches
    red = reduced_truth(truth, params)
    rows = {}
    for k in scalar:
        std = stds.get(k)
        ref = red["eta0"] if k == "eta0" else true[k]
        rel = float(est[k] / ref - 1)
        rows[k] = {"truth": true[k], "estimate": est[k], "relative_error": rel, "table1": true[k],
                   "relative_std_error": std, "held": k in held,
                   "determined": k not in undetermined and k not in held}
        if k == "eta0" and red["folded_into_eta0"]:
            rows[k]["equivalent_truth"] = ref
            rows[k]["relative_error_to_truth"] = float(est[k] / true[k] - 1)
            rows[k]["note"] = ("compared with η0 + η of the true branches faster than the 1 ms sample interval "
                               f"(branch {', '.join(str(i + 1) for i in red['folded_into_eta0'])}), which act "
                               "as dashpots")
    for name in ("k", "eta"):
        for j, v in enumerate(np.asarray(getattr(params, name))):
            lab = f"{name}{j + 1}"
            ref = float(red[name][j])
            std = stds.get(lab)
            rows[lab] = {"truth": ref, "estimate": float(v),
                         "relative_error": float(v / ref - 1) if np.isfinite(ref) else None,
                         "relative_std_error": std, "held": False,
                         "determined": bool(lab not in undetermined and np.isfinite(ref)),
                         "equivalent_truth": ref, "tau_spread": float(red["tau_spread"][j]),
                         "note": ("true branches " + "+".join(str(i + 1) for i in red["groups"][j])
                                  + " (k and η summed)")}
    return rows, undetermined


def _yeoh_relative_std(fit) -> dict:
    """Relative standard errors of C1, C2, C3 from the covariance of log Cα, log Cβ, log Cγ
    (delta method through C1 = Cβ² + Cγ, C2 = −2CαCβ, C3 = Cα²)."""
    from .._params import abc_to_yeoh

    labs = list(fit.labels)
    if not all(n in labs for n in ("Ca", "Cb", "Cg")):
        return {}
    idx = [labs.index(n) for n in ("Ca", "Cb", "Cg")]
    std = np.asarray(fit.std)[idx]
    if not np.all(np.isfinite(std)):
        return {k: float("inf") for k in ("C1", "C2", "C3")}
    cov = np.asarray(fit.correlation)[np.ix_(idx, idx)] * np.outer(std, std)
    logs = jnp.asarray(np.asarray(fit.theta)[idx])
    J = np.asarray(jax.jacfwd(lambda lg: jnp.stack(abc_to_yeoh(*jnp.exp(lg))))(logs))
    C = np.asarray(jnp.stack(abc_to_yeoh(*jnp.exp(logs))))
    cov_c = J @ cov @ J.T
    return {k: float(np.sqrt(max(cov_c[i, i], 0.0)) / abs(C[i])) for i, k in enumerate(("C1", "C2", "C3"))}


def _table2(tube, truth_tube, recs, rig):
    val = [r for r in recs if r.metadata["campaign"].startswith("validation")]
    ours = validation_rmse(tube, val)
    true = validation_rmse(truth_tube, val)
    rows = []
    for a, b in zip(ours, true):
        rows.append({"condition": a["record"], "rmse_radius_m": a["rmse_radius_m"],
                     "rmse_radius_true_model_m": b["rmse_radius_m"], "rmse_current_A": a.get("rmse_current_A"),
                     "rmse_current_true_model_A": b.get("rmse_current_A"),
                     "paper_rmse_radius_m": PAPER_TABLE2.get(a["record"])})
    return {"rows": rows, "radius_noise_m": float(rig.radius_sensor.noise),
            "current_noise_A": float(rig.current_sensor.noise)}


def _fit_figure(path, tube, recs, title, current=False, window=None):
    """Each record measured against the identified model's replay, radius or current,
    over `window` [s] (default: the whole record)."""
    panels = []
    for rec in recs:
        e = experiment_from_record(rec, fit_rate=None)
        R, i = eqx.filter_jit(replay)(tube, e, replay_substeps(e.ts))
        y, sim, unit, sc = ((rec.current, i, "current i [mA]", 1e3) if current else
                            (rec.radius, R, "radius R [cm]", 1e2))
        t = np.asarray(rec.time)
        sel = slice(None) if window is None else (t >= window[0]) & (t <= window[1])
        panels.append({"t": t[sel], "measured": np.asarray(y)[sel] * sc, "model": np.asarray(sim)[sel] * sc,
                       "ylabel": unit, "title": rec.metadata.get("condition", "")})
    plot_fits(path, panels, title, overwrite=True, dpi=110)


def _of(recs, campaign: str) -> list:
    return [r for r in recs if r.metadata["campaign"].startswith(campaign)]


def _identification_figures(figure, model, recs):
    th2 = _of(recs, "theta2")
    _fit_figure(figure("fig05"), model, _of(recs, "theta1"), "Θ1: slow pressure ramp, u = 0 (cf. Fig. 5b)")
    _fit_figure(figure("fig06"), model, th2, "Θ2: voltage steps, syringe blocked (cf. Fig. 6b)")
    _fit_figure(figure("fig07"), model, th2, "ρ: current over the first second (cf. Fig. 7)", current=True,
                window=(0.0, 1.0))
