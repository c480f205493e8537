"""`jaxdea reproduce`: the paper's whole workflow on the virtual rig, one report.

In order: the Θ1/Θ2/validation campaigns on the rig (Table 1 tube, the rig's default
sensor noise) → staged identification from `default_start()` (Θ1, Θ2 with the
model-order loop, ρ) → Table 2 → the IDA-PBC certificates at 1.88 and 1.95 cm on the
identified model → tuning of C_Q, δ by gradient and by Nelder–Mead → the PID comparison
on the rig → the Fig. 14 robustness sweep → the observer-based loop on a second tube
(section 5). Everything the report says is measured in the run and written to
`results.json`; the figures are drawn from the same arrays.
"""

from __future__ import annotations

import base64
import dataclasses
import json
import math
import os
import time
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._campaigns import conditions, perturbed_tube, run_campaigns, write_campaigns
from ._control import (
    IDAPBC,
    PID,
    SampledController,
    SmoothStep,
    run_on_rig,
    simulate_closed_loop,
    step_metrics,
)
from ._deploy import PlantSet, check_summary, evaluate_gains, tune_deployable, tuning_problem
from ._errors import OverwriteError
from ._heart import heartbeat_study, plot_heartbeat
from ._identify import (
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
from ._misc import check_output_folder, is_incomplete, mark_complete, mark_incomplete, save_figure, write_text
from ._model import Tube
from ._observe import EKF, Luenberger
from ._params import TubeParams, params_to_dict, save_params
from ._plot import plot_runs, plot_sweep, plot_tuning_history
from ._rig import VirtualRig
from ._statics import prestretch_pressure
from ._tuning import Scenario, one_at_a_time_sweep, tune
from .constants import BREAKDOWN_FIELD, MMHG, PAPER_CQ, PAPER_DELTA

PRESTRETCH = 0.0185
TARGETS = (0.0188, 0.0195)
SECOND_TUBE_RADIUS = 0.01626
# the paper's Table 2 (radius RMSE [m] per validation condition; current RMSE [A] per voltage)
PAPER_TABLE2 = {"validation-120mmHg-4kV": 1.818e-6, "validation-100mmHg-5kV": 1.736e-6,
                "validation-100mmHg-4kV": 9.220e-6, "validation-80mmHg-5kV": 6.344e-5,
                "validation-80mmHg-4kV": 1.252e-6}
PAPER_TABLE2_CURRENT = {"5kV": 1.412e-7, "4kV": 4.335e-7}

FIGURES = {
    "fig05": "fig05_theta1.png", "fig06": "fig06_theta2.png", "fig07": "fig07_current.png",
    "fig09": "fig09_validation.png", "fig10": "fig10_idapbc.png", "fig11": "fig11_cq_delta.png",
    "fig12": "fig12_tuning.png", "fig13": "fig13_pid.png", "fig14": "fig14_robustness.png",
    "fig17": "fig17_observer.png", "fig17b": "fig17b_nonlinear_observer.png",
    "pressure": "pressure_step.png", "heartbeat": "heartbeat.png",
}
OUTPUTS = ("report.md", "report.html", "results.json", "identified.json", *FIGURES.values())


@dataclasses.dataclass(frozen=True)
class Settings:
    """How much of each study to run; `Settings.quick()` for CI and a first look."""

    quick_campaigns: bool = False
    orders: tuple[int, ...] = (1, 2)
    max_steps: int = 15
    joint_steps: int = 20  # per order: the joint refinement chooses the order (fit_creep_order(stage="joint"))
    rho_stage: bool = True  # the quick run leaves ρ to the joint refinement
    hold_k1: bool = False  # True holds K1 at its start value (the start is 20 % off)
    # the fits' coordinates for K1 and the Yeoh constants (fit_stage's `coordinates`). Θ1 in log
    # coordinates, as SPEC §4: with the start's creep the ramp's lag moves K1 along its valley in
    # linear ones. The joint refinement: log, then a linear polish, where log alone crawls along
    # the K1 valley
    theta1_coordinates: str = "log"
    joint_coordinates: str = "auto"
    # the fits' Jacobian through the integrator's frozen-Jacobian tangent: the same residuals and
    # optimum, no second derivatives of H; "exact" for the exact one
    jacobian: str = "frozen"
    loop_duration: float = 3.0  # Figs. 10, 11
    tune_duration: float = 3.0
    tune_steps: int = 50
    # tuning within the rig's limits on the rig loop: horizon, L-BFGS steps per barrier weight,
    # Monte Carlo plants of the robust tuning (0: nominal only) and of the fresh check
    deploy_duration: float = 3.0
    deploy_steps: int = 30
    deploy_batch: int = 16
    deploy_check: int = 1000
    pid_grid: tuple[tuple[float, float], ...] = tuple((kp, r) for kp in (3e6, 1e7, 3e7, 1e8)
                                                      for r in (0.0, 1e-3, 3e-3))
    rig_duration: float = 2.0  # Fig. 13
    sweep_duration: float = 1.0  # Fig. 14 (the paper's horizon)
    observer_steps: tuple[float, ...] = (0.2e-3, 0.3e-3, 0.4e-3, 0.5e-3)
    observer_duration: float = 4.0
    pressure_duration: float = 3.0  # the +10 mmHg step at 1.5 s
    heart_beats: int = 10
    heart_steps: int = 30  # 0: the hand-picked activation only (the quick run; tests/test_heart.py optimises)
    pressure_ekf: bool = True  # the pressure step also with the whole nonlinear loop

    @staticmethod
    def quick() -> Settings:
        return Settings(quick_campaigns=True, orders=(2,), max_steps=12, joint_steps=15, rho_stage=False, loop_duration=1.0, tune_duration=1.0,
                        tune_steps=30, deploy_duration=1.0, deploy_steps=8, deploy_batch=0, deploy_check=100,
                        pid_grid=((3e6, 1e-3), (3e7, 3e-3), (3e7, 0.0), (1e8, 1e-3)),
                        rig_duration=2.0, observer_steps=(0.2e-3, 0.5e-3), observer_duration=3.0,
                        pressure_duration=2.5, heart_steps=0, pressure_ekf=False)


def check_outputs(out_dir: str, overwrite: bool) -> None:
    """Refuse before anything runs if any file the run would write exists (unless
    `overwrite`, or the files are those of a run that did not finish); other files in
    `out_dir` are never touched."""
    check_output_folder(out_dir)
    if overwrite or not os.path.isdir(out_dir) or is_incomplete(out_dir):
        return
    existing = [n for n in OUTPUTS if os.path.exists(os.path.join(out_dir, n))]
    if os.path.isdir(os.path.join(out_dir, "records")):
        existing.append("records/")
    if existing:
        raise OverwriteError(f"{out_dir} already holds {', '.join(existing)} from an earlier run; refusing to "
                             "overwrite (add --force, or choose another --out)")


def _itae(run) -> float:
    t, e = np.asarray(run.ts), np.abs(np.asarray(run.radius) - np.asarray(run.reference))
    return float(np.sum(t * e) * (t[1] - t[0]))


def _member(tree, i):
    return jax.tree_util.tree_map(lambda a: a[i] if isinstance(a, jax.Array) and a.ndim > 0 else a, tree)


# --- the steps ---------------------------------------------------------------------------


def _campaigns(rig, seed, s, out_dir, overwrite, say):
    names = ["theta1", "theta2", "validation"]
    n = sum(len(conditions(c, quick=s.quick_campaigns)) for c in names)
    say(f"campaigns on the virtual rig: {n} records (Θ1 ramp, Θ2 steps, validation), seed {seed}")
    res = run_campaigns(rig, names, seed, quick=s.quick_campaigns)
    write_campaigns(os.path.join(out_dir, "records"), res, rig, seed=seed, tube_source="Table 1",
                    overwrite=overwrite, figures=False)
    return [r.record for r in res]


def _identification(recs, truth: TubeParams, s, say):
    fit_recs = [r for r in recs if not r.metadata["campaign"].startswith("validation")]
    start = default_start()
    # the prior of every stage is the start (fit_stage's prior_sigma, one e-fold), not the previous
    # stage's result: a prior that followed the chain let Θ1, fitted with the start's creep, take K1
    # towards 0, where its log-coordinate gradient vanishes
    kw = dict(max_steps=s.max_steps, progress=None, jacobian=s.jacobian, prior=start)
    # K1 (the longitudinal spring, ~0.1 % of the load) is not determined by these experiments and
    # trades against the Yeoh constants (tests/test_identify.py): it is held at its start value
    fix_k1 = ("K1",) if s.hold_k1 else ()
    t0 = time.perf_counter()
    say("identification Θ1 = [K1, C1, C2, C3] on the slow ramp (Yeoh through Cα, Cβ, Cγ"
        + ("; K1 held at its start value)" if s.hold_k1 else ")"))
    f1 = fit_stage("theta1", fit_recs, start, fixed=fix_k1, coordinates=s.theta1_coordinates, **kw)
    tube = Tube(f1.params, start.geometry)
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
    true = params_to_dict(truth)
    scalar = ("K1", "C1", "C2", "C3", "eps_r", "rho_s", "rho_p", "eta0")
    stds = dict(f4.summary()["relative_std_error"])
    stds.update(_yeoh_relative_std(f4))
    undetermined = sorted(set(f4.unidentifiable) - {"Ca", "Cb", "Cg"}
                          | {k for k in ("C1", "C2", "C3") if not stds.get(k, np.inf) < 0.1})
    # the truth as a model with the fitted number of branches sees it (a 0.67 ms branch is a
    # dashpot at 1 kHz; branches of near-equal τ add), for the comparison of η0 and the branches
    red = reduced_truth(truth, tube.params)
    rows = {}
    for k in scalar:
        std = stds.get(k)
        ref = red["eta0"] if k == "eta0" else true[k]
        rel = float(est[k] / ref - 1)
        rows[k] = {"truth": true[k], "estimate": est[k], "relative_error": rel, "table1": true[k],
                   "relative_std_error": std, "held": k in fix_k1,
                   "determined": k not in undetermined and k not in fix_k1}
        if k == "eta0" and red["folded_into_eta0"]:
            rows[k]["equivalent_truth"] = ref
            rows[k]["relative_error_to_truth"] = float(est[k] / true[k] - 1)
            rows[k]["note"] = ("compared with η0 + η of the true branches faster than the 1 ms sample interval "
                               f"(branch {', '.join(str(i + 1) for i in red['folded_into_eta0'])}), which act as dashpots")
    for name in ("k", "eta"):
        for j, v in enumerate(np.asarray(getattr(tube.params, name))):
            lab = f"{name}{j + 1}"
            ref = float(red[name][j])
            std = stds.get(lab)
            rows[lab] = {"truth": ref, "estimate": float(v), "relative_error": float(v / ref - 1) if np.isfinite(ref) else None,
                         "relative_std_error": std, "held": False,
                         "determined": bool(lab not in undetermined and np.isfinite(ref)),
                         "equivalent_truth": ref, "tau_spread": float(red["tau_spread"][j]),
                         "note": "true branches " + "+".join(str(i + 1) for i in red["groups"][j]) + " (k and η summed)"}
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
                  "k_estimated": np.asarray(tube.params.k).tolist(), "eta_estimated": np.asarray(tube.params.eta).tolist()},
        "stages": [f1.summary(), order.best.summary()] + ([f3.summary()] if s.rho_stage else [])
        + [f.summary() for f in joint.fits.values()],
        "undetermined": undetermined,
        "seconds": time.perf_counter() - t0,
    }


def _yeoh_relative_std(fit) -> dict:
    """Relative standard errors of C1, C2, C3 from the covariance of log Cα, log Cβ, log Cγ
    (delta method through C1 = Cβ² + Cγ, C2 = −2CαCβ, C3 = Cα²)."""
    from ._params import abc_to_yeoh

    labs = list(fit.labels)
    if not all(n in labs for n in ("Ca", "Cb", "Cg")):
        return {}
    idx = [labs.index(n) for n in ("Ca", "Cb", "Cg")]
    std = np.asarray(fit.std_log)[idx]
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


FIG11_SCALES = ((1.0, 1.0), (1 / 3, 1.0), (3.0, 1.0), (1.0, 1 / 3), (1.0, 3.0))


def _design_loops(model, P, s, C_Q=PAPER_CQ, delta=PAPER_DELTA):
    """Figs. 10 and 11 in one vmapped call: the loop to 1.88 and 1.95 cm at the given
    gains, and at 1.95 cm with C_Q and δ scaled by 1/3 and 3 (on the identified model,
    as the paper's figures are simulations of its model)."""
    cases = [(TARGETS[0], 1.0, 1.0)] + [(TARGETS[1], a, b) for a, b in FIG11_SCALES]
    batch_in = jnp.asarray([(R, C_Q * a, delta * b) for R, a, b in cases])
    for R in TARGETS:
        IDAPBC(model, SmoothStep(PRESTRETCH, R, 0.0, 0.3), P).check_reachable(jnp.linspace(0.0, s.loop_duration, 64))

    @eqx.filter_jit
    def runs(b):
        return jax.vmap(lambda c: simulate_closed_loop(
            model, IDAPBC(model, SmoothStep(PRESTRETCH, c[0], 0.0, 0.3), P, C_Q=c[1], delta=c[2]), P,
            s.loop_duration))(b)

    batch = runs(batch_in)
    ida, fig10 = {}, {}
    for i, R in ((0, TARGETS[0]), (1, TARGETS[1])):
        name = f"{R * 100:.2f}cm"
        run = _member(batch, i)
        m = step_metrics(run)
        Hd = np.asarray(run.H_d)
        after = Hd[int(0.3 * 1000) + 1:]
        ida[name] = {"certificate": IDAPBC(model, R, P, C_Q=C_Q, delta=delta).certificate(), "metrics": m,
                     "final_error_m": float(run.radius[-1] - R),
                     "H_d_decreasing_after_reference": bool(np.all(np.diff(after) <= 1e-12 * max(after[0], 1e-30)))}
        fig10[name] = run
    out = []
    for i, (a, b) in enumerate(FIG11_SCALES, start=1):
        m = step_metrics(_member(batch, i))
        out.append({"C_Q_scale": a, "delta_scale": b, "C_Q": float(batch_in[i, 1]), "delta": float(batch_in[i, 2]),
                    "rise_time_s": m["rise_time_s"], "peak_voltage_V": m["peak_voltage_V"],
                    "overshoot_percent": m["overshoot_percent"]})
    base = out[0]

    def slower(i):  # a rise that does not reach 90 % within the run counts as slower
        return bool(not out[i]["rise_time_s"] <= base["rise_time_s"])

    def lower(i):
        return bool(out[i]["peak_voltage_V"] < base["peak_voltage_V"])

    cq = {"runs": out, "larger_C_Q_slower": slower(2), "larger_C_Q_lower_peak": lower(2),
          "larger_delta_slower": slower(4), "larger_delta_lower_peak": lower(4)}
    fig11 = {f"C_Q×{a:.2g}, δ×{b:.2g}": _member(batch, i) for i, (a, b) in enumerate(FIG11_SCALES, start=1)}
    return ida, fig10, cq, fig11


def _tuning(model, s, say):
    sc = Scenario(prestretch=PRESTRETCH, target=TARGETS[1], duration=s.tune_duration)
    start = (PAPER_CQ * 3, PAPER_DELTA * 3)
    res = {}
    for method in ("gradient", "nelder-mead"):
        say(f"tuning C_Q, δ on cost (30) by {method} ({s.tune_duration:g} s horizon) from 3× the paper's values")
        res[method] = tune(sc, plant=model, model=model, start=start, method=method, steps=s.tune_steps)
    g, nm = res["gradient"], res["nelder-mead"]
    summary = {m: {"C_Q": r.C_Q, "delta": r.delta, "cost": r.cost, "forward_evaluations": r.forward_evaluations,
                   "seconds": r.seconds, "history": r.history} for m, r in res.items()}
    summary["gradient_cost_ratio"] = g.gradient_cost_ratio
    summary["scenario"] = dataclasses.asdict(sc)
    summary["start"] = {"C_Q": start[0], "delta": start[1]}
    # "as low": to the cost's round-off (both converge to 1e-12; the loop sums 1e3-1e4 samples)
    summary["gradient_reaches_nelder_mead"] = bool(g.cost <= nm.cost * (1 + 1e-12))
    target = max(g.cost, nm.cost) * (1 + 1e-12)
    summary["evaluations_to_reach_the_higher_cost"] = {
        r.method: next((h["evaluations"] for h in r.history if h["cost"] <= target), None) for r in (g, nm)}
    best = g if g.cost <= nm.cost else nm
    summary["lowest_cost"] = {"method": best.method, "C_Q": best.C_Q, "delta": best.delta}
    return summary


def _deployable(model, s, seed, say):
    """`jaxdea tune`'s default on the identified model (the rig loop with the paper's
    observer, within 72 V/µm), from the paper's point: its gains at both targets against the
    paper's, and with `deploy_batch` a robust tuning too; all checked on fresh plants."""
    sc = {R: Scenario(prestretch=PRESTRETCH, target=R, duration=s.deploy_duration) for R in TARGETS[::-1]}
    paper = {"C_Q": PAPER_CQ, "delta": PAPER_DELTA}
    say(f"tuning C_Q, δ within the rig's limits on the rig loop ({s.deploy_duration:g} s horizon)")
    nominal = tuning_problem(sc[TARGETS[1]], model=model, seed=seed)
    runs = {"tuned": tune_deployable(nominal, paper, steps=s.deploy_steps)}
    gains = {"paper": paper, "nominal tuning": runs["tuned"].values}
    if s.deploy_batch:
        say(f"the same, robust over {s.deploy_batch} Monte Carlo plants (±10 %)")
        robust = tuning_problem(sc[TARGETS[1]], model=model, seed=seed,
                                plants=PlantSet.monte_carlo(s.deploy_batch, seed, 0.1))
        runs["robust"] = tune_deployable(robust, runs["tuned"].values, steps=s.deploy_steps)
        gains["robust tuning"] = runs["robust"].values
    targets = {}
    for R, scenario in sc.items():
        p = dataclasses.replace(nominal, scenario=scenario)
        targets[f"{R * 100:.2f}cm"] = {k: {m: np.asarray(v)[0].item() for m, v in evaluate_gains(p, g).items()
                                            if m != "margins"} for k, g in gains.items()}
    check = PlantSet.monte_carlo(s.deploy_check, seed + 1, 0.1)
    say(f"checking the gains on {check.label}")
    checks = {}
    for k, g in gains.items():
        checks[k] = check_summary(evaluate_gains(nominal, g, check))
    return {"scenario": dataclasses.asdict(sc[TARGETS[1]]), "max_field_V_per_m": float(nominal.limits.max_field),
            "gains": gains, "margins": {k: r.margins for k, r in runs.items()},
            "seconds": {k: r.seconds + r.compile_seconds for k, r in runs.items()},
            "targets": targets, "check_plants": check.label, "check": checks}


def _pid(model, rig, P, C_Q, delta, s, key, tuned: dict):
    ref = {R: SmoothStep(PRESTRETCH, R, 0.0, 0.3) for R in TARGETS}
    gains = jnp.asarray([(kp, 30 * kp, r * kp) for kp, r in s.pid_grid])

    @eqx.filter_jit
    def pid_runs(g, reference):
        return jax.vmap(lambda gi: run_on_rig(rig, SampledController(PID(gi[0], gi[1], gi[2], reference), None), P,
                                              s.rig_duration, key=key))(g)

    grid = [{"kp": float(g[0]), "ki": float(g[1]), "kd": float(g[2])} for g in gains]
    runs = {}
    for R in TARGETS:
        name = f"{R * 100:.2f}cm"
        batch = pid_runs(gains, ref[R])
        for i, row in enumerate(grid):
            run = _member(batch, i)
            row[name] = {"itae": _itae(run), **step_metrics(run), "tripped": bool(np.any(np.asarray(run.tripped)))}
        runs[name] = batch
    stable = {n: sum(g[n]["stable"] for g in grid) for n in ("1.88cm", "1.95cm")}
    lost = [{k: g[k] for k in ("kp", "ki", "kd")} for g in grid if g["1.88cm"]["stable"] and not g["1.95cm"]["stable"]]
    ok = [i for i, g in enumerate(grid) if g["1.88cm"]["stable"]]
    best = min(ok, key=lambda i: grid[i]["1.88cm"]["itae"]) if ok else None
    curves, ida = {}, {}
    for R in TARGETS:
        name = f"{R * 100:.2f}cm"
        obs = Luenberger.design(model, R, P, rig.dt)
        run = run_on_rig(rig, SampledController(IDAPBC(model, ref[R], P, C_Q=C_Q, delta=delta), obs), P,
                         s.rig_duration, key=key)
        ida[name] = {"itae": _itae(run), **step_metrics(run), "tripped": bool(np.any(np.asarray(run.tripped)))}
        curves[f"IDA-PBC {name}"] = run
        if best is not None:
            curves[f"PID {name}"] = _member(runs[name], best)
    # the tuned gains on the rig (same compiled loop): cost (30) knows nothing of the breakdown guard
    R = TARGETS[1]
    obs = Luenberger.design(model, R, P, rig.dt)
    on_rig = {}
    for method, (cq, d) in tuned.items():
        run = run_on_rig(rig, SampledController(IDAPBC(model, ref[R], P, C_Q=cq, delta=d), obs), P, s.rig_duration,
                         key=key)
        m = step_metrics(run)
        on_rig[method] = {"C_Q": cq, "delta": d, "stable": m["stable"], "peak_voltage_V": m["peak_voltage_V"],
                          "first_sample_voltage_V": float(run.voltage[1]),
                          "tripped": bool(np.any(np.asarray(run.tripped)))}
    return {"grid": grid, "stable_counts": stable, "n_gain_sets": len(grid), "stable_at_1.88_lost_at_1.95": lost,
            "best_pid_at_1.88": grid[best] if best is not None else None, "idapbc_observer": ida,
            "tuned_gains_on_rig_1.95cm": on_rig}, curves


def _sweep(model, C_Q, delta, s):
    sc = Scenario(prestretch=PRESTRETCH, target=TARGETS[1], duration=s.sweep_duration)
    out = one_at_a_time_sweep(model, sc, C_Q=C_Q, delta=delta)
    m = out["metrics"]
    err = m["steady_state_error_m"]
    params = [lab.split()[0] for lab in out["labels"][::2]]
    per_param = {p: float(max(abs(err[2 * j] - out["nominal"]["steady_state_error_m"]),
                              abs(err[2 * j + 1] - out["nominal"]["steady_state_error_m"])))
                 for j, p in enumerate(params)}
    most = max(per_param, key=per_param.get)
    return {"labels": out["labels"], **{k: np.asarray(v).tolist() for k, v in m.items()},
            "nominal": {k: float(v) for k, v in out["nominal"].items()},
            "change_of_error_m": per_param, "most_sensitive": most,
            "all_stable": bool(np.all(m["stable"])),
            "all_below_breakdown": bool(np.all(m["peak_field_V_per_m"] < BREAKDOWN_FIELD)),
            "scenario": dataclasses.asdict(sc)}


def _observer(model, seed, C_Q, delta, s, key):
    plant = perturbed_tube(jax.random.key(seed + 17), 0.10)
    P = float(prestretch_pressure(plant, SECOND_TUBE_RADIUS))  # set by the measured radius
    rig = VirtualRig(tube=plant)
    out, curves, curves_nl = {}, {}, {}
    for dR in s.observer_steps:
        R = SECOND_TUBE_RADIUS + dR
        ref = SmoothStep(SECOND_TUBE_RADIUS, R, 0.0, 1.0)
        row = {}
        variants = (("observer", IDAPBC(model, ref, P, C_Q=C_Q, delta=delta), Luenberger.design(model, R, P, rig.dt)),
                    ("true state", IDAPBC(model, ref, P, C_Q=C_Q, delta=delta), None),
                    # beyond the paper: EKF with a pressure-offset state + creep-compensating IDA-PBC
                    ("nonlinear", IDAPBC(model, ref, P, C_Q=C_Q, delta=delta, compensate_creep=True),
                     EKF.design(model, rig.dt)))
        for vname, law, obs in variants:
            run = run_on_rig(rig, SampledController(law, obs), P, s.observer_duration, key=key)
            m = step_metrics(run)
            k = max(2, len(run.ts) // 10)
            row[vname] = {"static_error_m": float(np.mean(np.asarray(run.radius[-k:]) - R)),
                          "peak_voltage_V": m["peak_voltage_V"], "stable": m["stable"],
                          "tripped": bool(np.any(np.asarray(run.tripped)))}
            if vname == "observer":
                curves[f"+{dR * 1e3:.1f}mm"] = run
            if vname == "nonlinear":
                curves_nl[f"+{dR * 1e3:.1f}mm"] = run
        out[f"+{dR * 1e3:.1f}mm"] = row
    ratios = [abs(r["observer"]["static_error_m"]) / max(abs(r["nonlinear"]["static_error_m"]), 1e-12)
              for r in out.values()]
    return {"plant": params_to_dict(plant.params), "pressure_Pa": P, "prestretch_m": SECOND_TUBE_RADIUS,
            "runs": out, "all_stable": bool(all(r["observer"]["stable"] for r in out.values())),
            "no_trips": bool(not any(r["observer"]["tripped"] for r in out.values())),
            "nonlinear_all_stable": bool(all(r["nonlinear"]["stable"] and not r["nonlinear"]["tripped"]
                                             for r in out.values())),
            "static_error_ratio_linear_over_nonlinear": ratios,
            "min_static_error_ratio": float(min(ratios))}, (curves, curves_nl)


def _pressure_step(model, rig, C_Q, delta, s, key):
    """+10 mmHg in 20 ms at 1.5 s, the identified model on the rig's Table 1 tube at 1.95 cm:
    without feed-forward, with the measured pressure fed into Q*(r*, P), and the whole
    nonlinear loop (EKF + creep compensation + feed-forward)."""
    P0 = float(prestretch_pressure(rig.tube, PRESTRETCH))
    t_step, dP = 1.5, 10 * MMHG
    P = SmoothStep(P0, P0 + dP, t_step, 0.02)
    ref = SmoothStep(PRESTRETCH, TARGETS[1], 0.0, 0.3)
    variants = {"true state, no feed-forward": (IDAPBC(model, ref, P0, C_Q=C_Q, delta=delta), None, False),
                "true state, feed-forward": (IDAPBC(model, ref, P0, C_Q=C_Q, delta=delta), None, True)}
    if s.pressure_ekf:
        variants["EKF + creep compensation + feed-forward"] = (
            IDAPBC(model, ref, P0, C_Q=C_Q, delta=delta, compensate_creep=True), EKF.design(model, rig.dt), True)
    out, curves = {}, {}
    for name, (law, obs, ff) in variants.items():
        run = run_on_rig(rig, SampledController(law, obs, pressure_feedforward=ff), P, s.pressure_duration, key=key)
        ts, R = np.asarray(run.ts), np.asarray(run.radius)
        before = R[(ts > t_step - 0.3) & (ts < t_step)].mean()
        after = R[ts > t_step + 0.5 * (s.pressure_duration - t_step)].mean()
        out[name] = {"shift_m": float(after - before), "peak_move_m": float(np.max(np.abs(R[ts >= t_step] - before))),
                     "tripped": bool(np.any(np.asarray(run.tripped)))}
        curves[name] = run
    a, b = out["true state, no feed-forward"], out["true state, feed-forward"]
    return {"step_Pa": dP, "at_s": t_step, "rise_s": 0.02, "target_m": TARGETS[1], "runs": out,
            "shift_ratio": abs(a["shift_m"]) / max(abs(b["shift_m"]), 1e-12),
            "peak_ratio": a["peak_move_m"] / max(b["peak_move_m"], 1e-12)}, curves


# --- figures -------------------------------------------------------------------------------


def _plt():
    from ._plot import _plt as p

    return p()


def _fit_figure(path, tube, recs, title, current=False, window=None):
    plt = _plt()
    fig, axes = plt.subplots(len(recs), 1, figsize=(7, 2.4 * len(recs)), squeeze=False)
    for ax, rec in zip(axes[:, 0], recs):
        e = experiment_from_record(rec, fit_rate=None)
        R, i = eqx.filter_jit(replay)(tube, e, replay_substeps(e.ts))
        y, sim, unit, sc = ((rec.current, i, "current i [mA]", 1e3) if current else
                            (rec.radius, R, "radius R [cm]", 1e2))
        t = np.asarray(rec.time)
        sel = slice(None) if window is None else (t >= window[0]) & (t <= window[1])
        ax.plot(t[sel], np.asarray(y)[sel] * sc, ".", ms=1.5, alpha=0.5, color="0.5", label="measured (virtual rig)")
        ax.plot(t[sel], np.asarray(sim)[sel] * sc, "C0-", lw=1, label="identified model")
        ax.set_ylabel(unit)
        ax.set_title(rec.metadata.get("condition", ""), fontsize=9)
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=7, loc="best")
    axes[-1, 0].set_xlabel("time t [s]")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    save_figure(fig, path, overwrite=True, dpi=110)


# --- the report -----------------------------------------------------------------------------


def _fmt(v, digits=4):
    if v is None:
        return "–"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float | int | np.floating):
        v = float(v)
        if not math.isfinite(v):
            return str(v)
        return f"{v:.{digits}g}"
    return str(v)


def _table(header, rows):
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(_fmt(c) if not isinstance(c, str) else c for c in r) + " |" for r in rows]
    return out


def _report(res: dict) -> str:
    idn, t2, ida, cq, tun, pid, sw, ob = (res[k] for k in ("identification", "table2", "idapbc", "cq_delta",
                                                           "tuning", "pid", "sweep", "observer"))
    L = ["# jaxdea reproduce: the paper on the virtual rig", "",
         f"Command: `{res['command']}`", "",
         f"jaxdea {res['version']}, {res['mode']} run, seed {res['seed']}, {res['seconds']:.0f} s on "
         f"{res['machine']}. Every number below is measured in this run and is in `results.json`; "
         "the records are in `records/`, the identified parameter file is `identified.json`.", "",
         "The virtual rig stands in for the paper's platform: its tube has the paper's Table 1 parameters "
         "(so the truth is known), sensors with noise "
         f"(radius {t2['radius_noise_m'] * 1e6:g} µm, current {t2['current_noise_A'] * 1e6:g} µA, pressure 0.1 mmHg), "
         "1 kHz sampling, an amplifier 0–10 kV and a breakdown guard at 80 V/µm.", ""]
    # paper vs jaxdea
    L += ["## Paper vs jaxdea", ""]
    rows = []
    for k in ("K1", "C1", "C2", "C3", "eps_r", "rho_s", "rho_p"):
        p = idn["parameters"][k]
        rows.append([f"Table 1 {k}", _fmt(p["table1"]), _fmt(p["estimate"]),
                     f"{p['relative_error'] * 100:+.2f} %" + (" (held at the start value: not determined by these experiments)"
                                                              if p.get("held") else "" if p["determined"]
                                                              else " (not determined by the records)")])
    cr = idn["creep"]
    rows.append(["creep branches", "4 (time constants 0.67 ms, 0.21 s, 4.2 s, 4.4 s)",
                 f"{cr['chosen_branches']} chosen by BIC: " + ", ".join(f"{t:.3g} s" for t in cr["time_constants_estimated_s"]),
                 "the two ~4 s branches cannot be told apart from these records" if cr["chosen_branches"] < 4 else ""])
    worst = max(t2["rows"], key=lambda r: r["rmse_radius_m"])
    rows.append(["Table 2 radius RMSE", "1.25e-6 … 6.34e-5 m",
                 f"{min(r['rmse_radius_m'] for r in t2['rows']):.3g} … {worst['rmse_radius_m']:.3g} m",
                 f"true model on the same records: ≤ {max(r['rmse_radius_true_model_m'] for r in t2['rows']):.3g} m"])
    ch = tun["lowest_cost"]
    rows.append(["tuned C_Q, δ", "2.9973e-7 F, 9.3064e4 Ω", f"{ch['C_Q']:.4g} F, {ch['delta']:.4g} Ω ({ch['method']})",
                 f"cost (30) on a {tun['scenario']['duration']:g} s horizon; the minimum is a long valley in C_Q·δ"])
    cert = all(v["certificate"]["strict_minimum"] for v in ida.values())
    rows.append(["IDA-PBC stabilises 1.88 and 1.95 cm", "yes", _fmt(cert and all(v["metrics"]["stable"] for v in ida.values())),
                 "certificate: strict minimum of H_d at both targets" if cert else "certificate fails"])
    rows.append(["C_Q ×3 → slower, lower peak voltage (Fig. 11)", "yes",
                 f"slower: {_fmt(cq['larger_C_Q_slower'])}, lower peak: {_fmt(cq['larger_C_Q_lower_peak'])}", ""])
    rows.append(["δ ×3 → slower, lower peak voltage (Fig. 11)", "yes",
                 f"slower: {_fmt(cq['larger_delta_slower'])}, lower peak: {_fmt(cq['larger_delta_lower_peak'])}", ""])
    rows.append(["a PID good at 1.88 cm fails at 1.95 cm", "yes",
                 f"{len(pid['stable_at_1.88_lost_at_1.95'])} of {pid['n_gain_sets']} gain sets",
                 f"stable: {pid['stable_counts']['1.88cm']} at 1.88 cm, {pid['stable_counts']['1.95cm']} at 1.95 cm"])
    rows.append(["most sensitive parameter (Fig. 14)", "ε_r", sw["most_sensitive"],
                 "pressure re-set to the same pre-stretch radius for each plant"])
    errs = [r["observer"]["static_error_m"] for r in ob["runs"].values()]
    rows.append(["static error of the observer loop (Fig. 17)", "visible", f"{min(errs) * 1e6:+.0f} … {max(errs) * 1e6:+.0f} µm",
                 "second tube ±10 %, controller and observer on the identified model"])
    L += _table(["quantity / claim", "paper", "jaxdea", "note"], rows) + [""]
    # identification
    L += ["## Identification (Figs. 5–7)", "",
          f"Staged fit through the simulation from `default_start()` (Table 1 × 1.2 / 0.8, not the truth): Θ1, Θ2 "
          f"(model order by BIC), ρ, then a joint refinement of all parameters on all records for each number of "
          f"creep branches (the order chosen again there by BIC; log coordinates, then a polish in linear "
          f"ones); a weak prior centred on the start for every stage; forward-mode "
          f"Jacobians ({idn.get('jacobian', 'exact')}: " + ("through the integrator's frozen Jacobian, the same residuals "
          "and optimum, no second derivatives of H" if idn.get('jacobian') == "frozen" else "the exact derivative of the "
          "discrete replay") + f"), MINPACK Levenberg–Marquardt, {idn['seconds']:.0f} s. Blocked-syringe records are replayed with "
          "their gas law fitted to the record's pressure and radius samples: in Θ2 and ρ evaluated at the measured "
          "radius (an input), in the joint refinement closed on the simulated radius as on the rig, with each "
          "record's pressure level and the law's slope fitted as nuisance parameters (their σ from the pressure "
          "sensor and the law's regression); the Θ1 ramp "
          "with its smoothed pressure (the sensor noise would otherwise enter as input noise). Standard errors: Gauss–Newton at the sensors' noise, joint stage, from the records alone (the weak "
          "prior that keeps undetermined parameters in place is left out of them). "
          "C1, C2, C3 are fitted as Cα, Cβ, Cγ; their standard errors follow by the delta method.", ""]
    rows = [[k, _fmt(p["truth"]) + (f" (equivalent {_fmt(p['equivalent_truth'])})" if k == "eta0" and "equivalent_truth" in p
                                      else ""), _fmt(p["estimate"]),
             "—" if p["relative_error"] is None else f"{p['relative_error'] * 100:+.3f} %",
             _fmt(p["relative_std_error"]),
             "—" if not p["relative_error"] or not p["relative_std_error"] else f"{p['relative_error'] / p['relative_std_error']:+.2f}",
             _fmt(p["determined"]), p.get("note", "")] for k, p in idn["parameters"].items()]
    L += _table(["parameter", "truth (Table 1)", "identified", "error", "rel. std. error", "error / std. error",
                 "determined", "compared with"], rows) + [""]
    L += ([] if cr["chosen_branches"] >= len(cr["time_constants_true_s"]) else
          ["The model has fewer creep branches than the tube: η0 is compared with η0 plus the η of the true "
          "branches faster than the 1 ms sample interval (at the records' time scales such a branch is a dashpot "
          "in parallel with η0), each fitted branch with the sum of the true branches nearest to it in τ (parallel "
          "branches of equal τ add exactly; `reduced_truth`).", ""])
    L += ["Model order, chosen on the joint refinement (every parameter free, all records):", ""]
    L += _table(["branches", "loss", "rms residual [σ]", "AIC", "BIC"],
                [[n, o["loss"], o["rms_weighted_residual"], o["aic"], o["bic"]] for n, o in cr["orders"]["orders"].items()])
    if "theta2_orders" in cr:
        L += ["", "and on stage Θ2 alone (the elastic constants held at Θ1's, whose ramp fit carries the start's creep):", ""]
        L += _table(["branches", "loss", "rms residual [σ]", "AIC", "BIC"],
                    [[n, o["loss"], o["rms_weighted_residual"], o["aic"], o["bic"]]
                     for n, o in cr["theta2_orders"]["orders"].items()])
    L += ["", f"Not determined by these records (relative standard error above 10 %): {', '.join(idn['undetermined']) or 'none'}.",
          "", f"![Θ1]({FIGURES['fig05']})", "", f"![Θ2]({FIGURES['fig06']})", "", f"![ρ]({FIGURES['fig07']})", ""]
    # Table 2
    L += ["## Validation (Table 2, Fig. 9)", ""]
    L += _table(["condition", "radius RMSE [m]", "true model [m]", "paper [m]", "current RMSE [A]"],
                [[r["condition"], r["rmse_radius_m"], r["rmse_radius_true_model_m"], r["paper_rmse_radius_m"],
                  r["rmse_current_A"]] for r in t2["rows"]])
    L += ["", "The true model's RMSE on the same records is the floor the rig's noise sets "
          "(the blocked syringe's gas law, fitted to each record's pressure and radius samples, is closed on the "
          "simulated radius).", "", f"![validation]({FIGURES['fig09']})", ""]
    # IDA-PBC
    L += ["## IDA-PBC on the identified model (Figs. 10, 11)", ""]
    L += _table(["target", "strict minimum", "H_d(x*) [J]", "u* [V]", "rise [s]", "peak [kV]", "error at end [µm]", "stable"],
                [[k, v["certificate"]["strict_minimum"], v["certificate"]["H_d_at_target_J"], v["certificate"]["u_star_V"],
                  v["metrics"]["rise_time_s"], v["metrics"]["peak_voltage_V"] / 1e3, v["final_error_m"] * 1e6,
                  v["metrics"]["stable"]] for k, v in ida.items()])
    L += ["", "Continuous-time loops on the identified model (as the paper's Fig. 10 on its model); the error at "
          "the end is the creep residue of Remark 6 (IDA-PBC leaves the slow creep branches' dissipation alone).",
          "", f"![Fig. 10]({FIGURES['fig10']})", ""]
    L += _table(["C_Q ×", "δ ×", "rise [s]", "peak [kV]"],
                [[r["C_Q_scale"], r["delta_scale"], r["rise_time_s"], r["peak_voltage_V"] / 1e3] for r in cq["runs"]])
    L += ["", f"![Fig. 11]({FIGURES['fig11']})", ""]
    # tuning
    g, nm = tun["gradient"], tun["nelder-mead"]
    L += ["## Tuning C_Q and δ (Fig. 12)", "",
          f"Cost (30) at 1.95 cm, {tun['scenario']['duration']:g} s horizon, from C_Q = {tun['start']['C_Q']:.4g} F, "
          f"δ = {tun['start']['delta']:.4g} Ω (3× the paper's). A gradient costs {tun['gradient_cost_ratio']:.1f} forward runs.", ""]
    L += _table(["method", "cost", "C_Q [F]", "δ [Ω]", "forward-run equivalents", "seconds"],
                [[m, r["cost"], r["C_Q"], r["delta"], r["forward_evaluations"], r["seconds"]]
                 for m, r in (("gradient (L-BFGS)", g), ("Nelder–Mead (scipy)", nm))])
    L += ["", f"Gradient reaches Nelder–Mead's cost: {_fmt(tun['gradient_reaches_nelder_mead'])}. "
          "The rig loops below use the paper's gains, as its Figs. 13–17 do; each tuned point was also run on the "
          "rig at 1.95 cm with the observer (cost (30) has no breakdown term):", ""]
    L += _table(["tuned by", "C_Q [F]", "δ [Ω]", "first-sample voltage [kV]", "peak [kV]", "stable", "breakdown guard"],
                [[m, v["C_Q"], v["delta"], v["first_sample_voltage_V"] / 1e3, v["peak_voltage_V"] / 1e3, v["stable"],
                  v["tripped"]] for m, v in pid["tuned_gains_on_rig_1.95cm"].items()])
    L += ["", f"![Fig. 12]({FIGURES['fig12']})", ""]
    dep = res["deployable_tuning"]
    L += ["## Tuning that can be deployed", "",
          f"`jaxdea tune`'s default on the identified model: cost (30) on the rig loop (1 kHz, the paper's "
          f"Luenberger observer, sensor noise from the seed) within {dep['max_field_V_per_m'] / 1e6:g} V/µm and the "
          f"amplifier's 10 kV on every plant, {dep['scenario']['duration']:g} s horizon, from the paper's point "
          "(a log barrier and L-BFGS; `docs/tuning-robustness.md`).", ""]
    L += _table(["gains", "C_Q [F]", "δ [Ω]"] + [f"{t}: {c}" for t in dep["targets"] for c in ("cost", "tripped")],
                [[k, g["C_Q"], g["delta"]] + [v for t in dep["targets"].values() for v in (t[k]["cost"], t[k]["tripped"])]
                 for k, g in dep["gains"].items()])
    L += ["", f"On a fresh {dep['check_plants']} at 1.95 cm:", ""]
    L += _table(["gains", "cost p50", "cost p95", "worst steady-state error [µm]", "tripped [%]", "unstable [%]",
                 "peak field [V/µm]"],
                [[k, c["cost_p50"], c["cost_p95"], c["worst_steady_state_error_m"] * 1e6, c["fraction_tripped"] * 100,
                  c["fraction_unstable"] * 100, c["max_peak_field_V_per_m"] / 1e6] for k, c in dep["check"].items()])
    L += [""]
    # PID
    best = pid["best_pid_at_1.88"]
    L += ["## PID vs IDA-PBC on the rig (Fig. 13)", "",
          f"{pid['n_gain_sets']} PID gain sets (k_i = 30 k_p) on the rig at 1 kHz, {res['settings']['rig_duration']:g} s; "
          f"stable at 1.88 cm: {pid['stable_counts']['1.88cm']}, at 1.95 cm: {pid['stable_counts']['1.95cm']}; "
          f"stable at 1.88 but not at 1.95 cm: {len(pid['stable_at_1.88_lost_at_1.95'])}."
          + (f" The lowest-ITAE PID at 1.88 cm (k_p {best['kp']:.3g}, k_d {best['kd']:.3g}) is "
             f"{'stable' if best['1.95cm']['stable'] else 'unstable'} at 1.95 cm." if best else ""), ""]
    L += _table(["loop", "ITAE", "overshoot [%]", "peak [kV]", "stable", "breakdown guard"],
                [[f"IDA-PBC + observer {k}", v["itae"], v["overshoot_percent"], v["peak_voltage_V"] / 1e3, v["stable"],
                  v["tripped"]] for k, v in pid["idapbc_observer"].items()]
                + ([[f"best PID {k}", best[k]["itae"], best[k]["overshoot_percent"], best[k]["peak_voltage_V"] / 1e3,
                     best[k]["stable"], best[k]["tripped"]] for k in ("1.88cm", "1.95cm")] if best else []))
    L += ["", f"![Fig. 13]({FIGURES['fig13']})", ""]
    # sweep
    L += ["## Robustness to ±10 % (Fig. 14)", "",
          f"All {len(sw['labels'])} plants in one vmapped call, {sw['scenario']['duration']:g} s horizon; most sensitive: "
          f"**{sw['most_sensitive']}**; all stable: {_fmt(sw['all_stable'])}; all below 80 V/µm: {_fmt(sw['all_below_breakdown'])}.", ""]
    L += _table(["plant", "steady-state error [µm]", "peak [kV]", "stable"],
                [[lab, e * 1e6, v / 1e3, st] for lab, e, v, st in zip(sw["labels"], sw["steady_state_error_m"],
                                                                          sw["peak_voltage_V"], sw["stable"])]
                + [["nominal", sw["nominal"]["steady_state_error_m"] * 1e6, sw["nominal"]["peak_voltage_V"] / 1e3,
                    bool(sw["nominal"]["stable"])]])
    L += ["", f"![Fig. 14]({FIGURES['fig14']})", ""]
    # observer
    L += ["## Observer-based loop on a second tube (Fig. 17)", "",
          f"A second tube (every parameter within ±10 % of Table 1, seed {res['seed']} + 17), pre-stretched to "
          f"{ob['prestretch_m'] * 100:.3f} cm at {ob['pressure_Pa'] / MMHG:.1f} mmHg; IDA-PBC and the Luenberger observer "
          "on the identified model, 1 s references.", ""]
    L += _table(["step", "static error, observer [µm]", "static error, true state [µm]", "peak [kV]", "stable",
                 "breakdown guard"],
                [[k, v["observer"]["static_error_m"] * 1e6, v["true state"]["static_error_m"] * 1e6,
                  v["observer"]["peak_voltage_V"] / 1e3, v["observer"]["stable"], v["observer"]["tripped"]]
                 for k, v in ob["runs"].items()])
    L += ["", "The static error is the model mismatch of the second tube (the loop fed the true state shows it too), "
          "as the paper attributes it to its linear observer.", "", f"![Fig. 17]({FIGURES['fig17']})", ""]
    # beyond the paper
    L += ["## Beyond the paper: a nonlinear observer", "",
          "An extended Kalman filter on the PH model (radius and current, 1 kHz) with one more state, a pressure offset "
          "that lumps whatever the model gets wrong as a force on the pressure port; IDA-PBC uses "
          "Q*(r*, P + ΔP̂) and also balances the estimated creep forces (the creep residue of Remark 6). Same tube, "
          "noise and references as above; static error over the last 10 % of the run.", ""]
    L += _table(["step", "linear observer [µm]", "EKF + creep compensation [µm]", "ratio", "peak [kV]", "stable",
                 "breakdown guard"],
                [[k, v["observer"]["static_error_m"] * 1e6, v["nonlinear"]["static_error_m"] * 1e6, ratio,
                  v["nonlinear"]["peak_voltage_V"] / 1e3, v["nonlinear"]["stable"], v["nonlinear"]["tripped"]]
                 for (k, v), ratio in zip(ob["runs"].items(), ob["static_error_ratio_linear_over_nonlinear"])])
    L += ["", f"Smallest ratio: **{ob['min_static_error_ratio']:.3g}×**; the nonlinear loop is stable without trips at "
          f"every step: {_fmt(ob['nonlinear_all_stable'])}.", "", f"![Fig. 17b]({FIGURES['fig17b']})", ""]
    ps = res["pressure_step"]
    L += ["## Beyond the paper: pressure feed-forward", "",
          f"The pressure rises by {ps['step_Pa'] / MMHG:.0f} mmHg in {ps['rise_s'] * 1e3:.0f} ms at {ps['at_s']:g} s "
          f"while IDA-PBC (identified model) holds {ps['target_m'] * 100:.2f} cm on the rig. Feed-forward: the "
          "measured pressure (low-passed, 5 ms) in Q*(r*, P(t)) and its rate through R_s ∂Q*/∂P Ṗ.", ""]
    L += _table(["loop", "radius shift [µm]", "peak move [µm]", "breakdown guard"],
                [[k, v["shift_m"] * 1e6, v["peak_move_m"] * 1e6, v["tripped"]] for k, v in ps["runs"].items()])
    L += ["", f"Feed-forward moves the regulated radius **{ps['shift_ratio']:.3g}× less** (steady shift) and its peak "
          f"**{ps['peak_ratio']:.3g}× less**.", "",
          f"![pressure step]({FIGURES['pressure']})", ""]
    hb = res["heartbeat"]
    h, w = hb["heart"], hb["windkessel"]
    ina = hb["inactive_last_beat"]
    L += ["## Beyond the paper: the heartbeat", "",
          f"The Table 1 tube at the aortic root of a three-element Windkessel (Z_c {w['Z_c_mmHg_s_per_mL']:.3g}, "
          f"R_p {w['R_p_mmHg_s_per_mL']:.3g} mmHg·s/mL, C {w['compliance_mL_per_mmHg']:.3g} mL/mmHg), ventricle at "
          f"{h['rate_bpm']:.0f} bpm, stroke volume {h['stroke_volume_mL']:.0f} mL, ejection {h['ejection_time_s'] * 1e3:.0f} ms; "
          f"{hb['beats']} beats on the rig (1 kHz, amplifier, breakdown guard), last beat against the inactive tube "
          f"(heart work {ina['heart_work_J'] * 1e3:.0f} mJ, systolic {ina['systolic_Pa'] / MMHG:.1f}, end-diastolic "
          f"{ina['end_diastolic_Pa'] / MMHG:.1f} mmHg). "
          + (f"The optimised activation comes from {len(hb['history'])} Adam steps on heart work saved per joule, "
             "gradients through the coupled model." if hb["history"] else
             "This run has the hand-picked activation only (the full run also optimises the timing by gradient; "
             "so does `jaxdea heartbeat --optimize`)."), ""]
    rows = []
    for name, m in hb["last_beat"].items():
        a = hb["activations"][name]
        rows.append([name, a["amplitude_V"] / 1e3, a["lead_s"] * 1e3, a["lag_s"] * 1e3, m["displaced_volume_m3"] * 1e6,
                     m["electrical_energy_J"] * 1e3, m["heart_work_saved_J"] * 1e3, m["heart_work_saved_percent"],
                     m["work_saved_per_joule"], m["systolic_change_percent"], m["end_diastolic_change_percent"],
                     m["early_diastolic_change_percent"], hb["tripped"][name]])
    pub = hb["published"]
    rows.append(["published", "", "", "", "", "", pub["in_vitro_energy_saved_mJ_per_cycle"],
                 pub["in_vitro_heart_energy_saved_percent"], "", f"{pub['in_vivo_lv_pressure_change_percent']} (LV)",
                 pub["in_vivo_end_diastolic_change_percent"], pub["in_vivo_early_diastolic_change_percent"], ""])
    L += _table(["activation", "peak [kV]", "on before systole [ms]", "off after ejection [ms]", "displaced [mL]",
                 "electrical [mJ]", "heart work saved [mJ]", "[%]", "saved per J", "systolic [%]", "end-diastolic [%]",
                 "early diastolic [%]", "breakdown guard"], rows)
    L += ["", "Published: in vitro 5.5 % of the heart's energy (47 mJ per cycle; Almanza et al., Adv. Sci. 2021); in "
          "vivo end-diastolic −5 %, left-ventricular pressure −1 %, early diastolic +2 % (porcine study). Our heart is "
          "a flow source, so its work changes only through the aortic pressure; the published in-vitro energy is of a "
          "mock loop.", "", f"![heartbeat]({FIGURES['heartbeat']})", ""]
    L += ["## Timing", ""] + _table(["step", "seconds"], [[k, v] for k, v in res["timing_s"].items()]) + [""]
    return "\n".join(L) + "\n"


def markdown_to_html(md: str, base_dir: str) -> str:
    """The report as one HTML page (CommonMark with tables, by markdown-it-py) with its
    figures inlined as data URIs, so it opens anywhere."""
    from markdown_it import MarkdownIt

    mdit = MarkdownIt("commonmark", {"html": False}).enable("table")
    default_image = mdit.renderer.rules.get("image")

    def image(renderer, tokens, idx, options, env):
        token = tokens[idx]
        src = token.attrGet("src") or ""
        if not src.startswith(("data:", "http:", "https:")):
            with open(os.path.join(base_dir, src), "rb") as f:
                token.attrSet("src", "data:image/png;base64," + base64.b64encode(f.read()).decode())
        return default_image(tokens, idx, options, env)

    mdit.add_render_rule("image", image)
    return ("<!doctype html><html><head><meta charset='utf-8'><title>jaxdea reproduce</title><style>"
            "body{font-family:sans-serif;max-width:60em;margin:2em auto;line-height:1.4}"
            "table{border-collapse:collapse;margin:.5em 0}td,th{border:1px solid #bbb;padding:2px 6px;font-size:90%}"
            "img{max-width:100%}</style></head><body>\n" + mdit.render(md) + "</body></html>\n")


def _command(quick: bool, seed: int, settings) -> str:
    cmd = "jaxdea reproduce" + (" --quick" if quick else "") + f" --seed {seed}"
    return cmd if settings is None else cmd + " (with settings given in Python)"


# --- the workflow -------------------------------------------------------------------------


def _json_ready(x):
    if isinstance(x, dict):
        return {str(k): _json_ready(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_json_ready(v) for v in x]
    if isinstance(x, np.ndarray | jax.Array):
        return _json_ready(np.asarray(x).tolist())
    if isinstance(x, np.bool_):
        return bool(x)
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.floating):
        x = float(x)
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def reproduce(out_dir: str, *, quick: bool = False, seed: int = 0, overwrite: bool = False,
              progress: Callable[[str], None] | None = None, settings: Settings | None = None) -> dict:
    """Run the paper's workflow on the virtual rig and write the report into `out_dir`
    (see the module docstring). Returns the results (also in `results.json`)."""
    from . import __version__

    s = settings or (Settings.quick() if quick else Settings())
    check_outputs(out_dir, overwrite)
    os.makedirs(out_dir, exist_ok=True)
    # the outputs of an unfinished run are replaced by the next one
    overwrite = overwrite or is_incomplete(out_dir)
    mark_incomplete(out_dir, "jaxdea reproduce")
    t_start = time.perf_counter()
    timing = {}
    steps = 12
    state = {"i": 0, "t": t_start}

    def say(msg):
        if progress:
            progress(f"[{time.perf_counter() - t_start:6.1f} s] {msg}")

    def step(name):
        now = time.perf_counter()
        if state["i"]:
            timing[state["name"]] = now - state["t"]
        state.update(i=state["i"] + 1, t=now, name=name)
        say(f"step {state['i']}/{steps}: {name}")

    rig = VirtualRig()  # Table 1 tube, default sensors
    truth = rig.tube
    key = jax.random.key(seed)
    step("campaigns")
    recs = _campaigns(rig, seed, s, out_dir, overwrite, say)
    step("identification")
    model, idn = _identification(recs, truth.params, s, say)
    save_params(os.path.join(out_dir, "identified.json"), model.params,
                {"identification": {k: idn[k] for k in ("parameters", "undetermined", "creep")}}, overwrite=overwrite)
    fit = [r for r in recs if r.metadata["campaign"].startswith("theta1")]
    th2 = [r for r in recs if r.metadata["campaign"].startswith("theta2")]
    _fit_figure(os.path.join(out_dir, FIGURES["fig05"]), model, fit, "Θ1: slow pressure ramp, u = 0 (cf. Fig. 5b)")
    _fit_figure(os.path.join(out_dir, FIGURES["fig06"]), model, th2, "Θ2: voltage steps, syringe blocked (cf. Fig. 6b)")
    _fit_figure(os.path.join(out_dir, FIGURES["fig07"]), model, th2, "ρ: current over the first second (cf. Fig. 7)",
                current=True, window=(0.0, 1.0))
    step("validation (Table 2)")
    table2 = _table2(model, truth, recs, rig)
    val = [r for r in recs if r.metadata["campaign"].startswith("validation")]
    _fit_figure(os.path.join(out_dir, FIGURES["fig09"]), model, val, "validation records (cf. Fig. 9)")
    step("IDA-PBC design and certificates")
    P_model = float(prestretch_pressure(model, PRESTRETCH))
    # Figs. 10 and 11 are simulations of the identified model, as in the paper
    ida, ida_runs, cq, cq_runs = _design_loops(model, P_model, s)
    plot_runs(os.path.join(out_dir, FIGURES["fig10"]), ida_runs, "IDA-PBC, paper gains, 0.3 s references (cf. Fig. 10)",
                 energy=True)
    plot_runs(os.path.join(out_dir, FIGURES["fig11"]), cq_runs, "C_Q and δ at 1.95 cm (cf. Fig. 11)")
    step("tuning C_Q, δ")
    tuning = _tuning(model, s, say)
    plot_tuning_history(os.path.join(out_dir, FIGURES["fig12"]),
                        {m: tuning[m]["history"] for m in ("gradient", "nelder-mead")}, ["C_Q", "delta"],
                        {"C_Q": PAPER_CQ, "delta": PAPER_DELTA}, overwrite=True)
    step("tuning within the rig's limits")
    deploy = _deployable(model, s, seed, say)
    step("PID vs IDA-PBC on the rig")
    P_rig = float(prestretch_pressure(truth, PRESTRETCH))  # the rig sets the pre-stretch by the measured radius
    # the rig loops use the paper's gains, as its Figs. 13-17 do; the tuned ones are checked on the rig too
    tuned = {m: (tuning[m]["C_Q"], tuning[m]["delta"]) for m in ("gradient", "nelder-mead")}
    pid, pid_curves = _pid(model, rig, P_rig, PAPER_CQ, PAPER_DELTA, s, key, tuned)
    plot_runs(os.path.join(out_dir, FIGURES["fig13"]), pid_curves, "PID tuned at 1.88 cm vs IDA-PBC, rig (cf. Fig. 13)")
    step("robustness sweep (Fig. 14)")
    sweep = _sweep(model, PAPER_CQ, PAPER_DELTA, s)
    plot_sweep(os.path.join(out_dir, FIGURES["fig14"]), sweep["labels"], sweep["steady_state_error_m"],
               sweep["nominal"]["steady_state_error_m"], 0.1, duration=sweep["scenario"]["duration"], overwrite=True)
    step("observer loop on a second tube (Fig. 17), linear and nonlinear")
    obs, (obs_curves, nl_curves) = _observer(model, seed, PAPER_CQ, PAPER_DELTA, s, key)
    plot_runs(os.path.join(out_dir, FIGURES["fig17"]), obs_curves,
                 "observer-based IDA-PBC on a second tube, 1 s references (cf. Fig. 17)")
    plot_runs(os.path.join(out_dir, FIGURES["fig17b"]), nl_curves,
              "the same with the EKF (pressure offset) and creep compensation")
    step("pressure step, with and without feed-forward")
    pstep, p_curves = _pressure_step(model, rig, PAPER_CQ, PAPER_DELTA, s, key)
    plot_runs(os.path.join(out_dir, FIGURES["pressure"]), p_curves, "+10 mmHg at 1.5 s, target 1.95 cm, rig")
    step("heartbeat: the tube in a Windkessel circulation")
    heart = heartbeat_study(rig, beats=s.heart_beats, optimise_steps=s.heart_steps, progress=say)
    plot_heartbeat(os.path.join(out_dir, FIGURES["heartbeat"]), heart, overwrite=overwrite)
    step("report")
    res = {
        "jaxdea_reproduce": 1, "version": __version__, "mode": "quick" if quick else "full", "seed": seed,
        "command": _command(quick, seed, settings),
        "machine": f"{os.cpu_count()} CPU core(s), JAX {jax.__version__} on {jax.default_backend()}",
        "settings": dataclasses.asdict(s), "truth": params_to_dict(truth.params),
        "identification": idn, "table2": table2, "idapbc": ida, "cq_delta": cq, "tuning": tuning, "deployable_tuning": deploy, "pid": pid,
        "sweep": sweep, "observer": obs, "pressure_step": pstep, "heartbeat": heart["summary"], "paper": {"C_Q": PAPER_CQ, "delta": PAPER_DELTA, "table2_radius_m": PAPER_TABLE2,
                                                    "table2_current_A": PAPER_TABLE2_CURRENT},
        "timing_s": timing,
    }
    res["seconds"] = time.perf_counter() - t_start
    res = _json_ready(res)
    md = _report(res)
    write_text(os.path.join(out_dir, "report.md"), md, overwrite=overwrite)
    write_text(os.path.join(out_dir, "report.html"), markdown_to_html(md, out_dir), overwrite=overwrite)
    timing["report"] = time.perf_counter() - state["t"]
    res["timing_s"] = timing
    res["seconds"] = time.perf_counter() - t_start
    write_text(os.path.join(out_dir, "results.json"), json.dumps(_json_ready(res), indent=2) + "\n",
               overwrite=overwrite)
    mark_complete(out_dir)
    say(f"wrote {out_dir}/report.md, report.html, results.json and {len(FIGURES)} figures")
    return res
