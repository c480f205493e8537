"""The control studies on the identified model, and the PID grid on the rig.

The IDA-PBC certificates, C_Q and δ, the tuning, IDA-PBC against the PID on the rig, the
sweep, the observer loops and the pressure step: the tuning within the rig's limits, the
observer loops and the sweep on a second thread (`_Steps.background`), the others on the
run's thread. The PID grid needs no identified model: it runs beside the fits.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._campaigns import perturbed_tube
from .._control import (
    IDAPBC,
    PID,
    SampledController,
    SmoothStep,
    run_on_rig,
    simulate_closed_loop,
    step_metrics,
)
from .._deploy import PlantSet, check_summary, evaluate_gains, tune_deployable, tuning_problem
from .._misc import map_batch
from .._observe import EKF, Luenberger
from .._params import params_to_dict
from .._plot import plot_runs, plot_sweep, plot_tuning_history
from .._rig import VirtualRig
from .._statics import equilibrium, prestretch_pressure
from .._tuning import Scenario, one_at_a_time_sweep, tune
from ..constants import BREAKDOWN_FIELD, MMHG, PAPER_CQ, PAPER_DELTA
from ._settings import PRESTRETCH, SECOND_TUBE_RADIUS, TARGETS, _Background, _Steps


def _itae(run) -> float:
    t, e = np.asarray(run.ts), np.abs(np.asarray(run.radius) - np.asarray(run.reference))
    return float(np.sum(t * e) * (t[1] - t[0]))


def _member(tree, i):
    """Member `i` of a batch of runs, as host arrays (indexing the device arrays would
    compile a slice for every shape)."""
    return jax.tree_util.tree_map(lambda a: np.asarray(a)[i] if isinstance(a, jax.Array) and a.ndim > 0 else a, tree)


FIG11_SCALES = ((1.0, 1.0), (1 / 3, 1.0), (3.0, 1.0), (1.0, 1 / 3), (1.0, 3.0))


def _design_loops(model, P, s, C_Q=PAPER_CQ, delta=PAPER_DELTA):
    """Figs. 10 and 11 in one compiled call: the loop to 1.88 and 1.95 cm at the given
    gains, and at 1.95 cm with C_Q and δ scaled by 1/3 and 3 (on the identified model,
    as the paper's figures are simulations of its model)."""
    cases = [(TARGETS[0], 1.0, 1.0)] + [(TARGETS[1], a, b) for a, b in FIG11_SCALES]
    batch_in = jnp.asarray([(R, C_Q * a, delta * b) for R, a, b in cases])
    for R in TARGETS:
        IDAPBC(model, SmoothStep(PRESTRETCH, R, 0.0, 0.3), P).check_reachable(jnp.linspace(0.0, s.loop_duration, 64))
    x0 = equilibrium(model, P, 0.0)  # the start, checked here: the compiled batch holds no check

    @eqx.filter_jit
    def runs(b):
        return map_batch(lambda c: simulate_closed_loop(
            model, IDAPBC(model, SmoothStep(PRESTRETCH, c[0], 0.0, 0.3), P, C_Q=c[1], delta=c[2]), P,
            s.loop_duration, x0=x0), b)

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


def _pid_grid(rig, s, key):
    """The PID gain grid on the rig at both targets (Fig. 13's PID): it needs only the rig,
    so it runs beside the fits. Returns the grid's rows, with each run's metrics, and the
    batched runs per target."""
    P = float(prestretch_pressure(rig.tube, PRESTRETCH))  # the rig sets the pre-stretch by the measured radius
    gains = jnp.asarray([(kp, 30 * kp, r * kp) for kp, r in s.pid_grid])
    x0 = equilibrium(rig.tube, P, 0.0)  # the start, checked here: the compiled batch holds no check

    @eqx.filter_jit
    def pid_runs(g, reference):
        return map_batch(lambda gi: run_on_rig(rig, SampledController(PID(gi[0], gi[1], gi[2], reference), None), P,
                                               s.rig_duration, key=key, x0=x0), g)

    grid = [{"kp": float(g[0]), "ki": float(g[1]), "kd": float(g[2])} for g in gains]
    runs = {}
    for R in TARGETS:
        name = f"{R * 100:.2f}cm"
        batch = pid_runs(gains, SmoothStep(PRESTRETCH, R, 0.0, 0.3))
        for i, row in enumerate(grid):
            run = _member(batch, i)
            row[name] = {"itae": _itae(run), **step_metrics(run), "tripped": bool(np.any(np.asarray(run.tripped)))}
        runs[name] = batch
    return grid, runs


def _pid(model, rig, P, C_Q, delta, s, key, tuned: dict, pid_grid):
    """IDA-PBC with the paper's observer on the rig beside the PID grid (`_pid_grid`), and
    the tuned gains on the rig."""
    ref = {R: SmoothStep(PRESTRETCH, R, 0.0, 0.3) for R in TARGETS}
    grid, runs = pid_grid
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


DEPLOYABLE = "tuning within the rig's limits"
PID_GRID = "PID gain grid on the rig (Fig. 13)"
SWEEP = "robustness sweep (Fig. 14)"
OBSERVER = "observer loop on a second tube (Fig. 17), linear and nonlinear"
PRESSURE_STEP = "pressure step, with and without feed-forward"


def _studies_beside(run: _Steps, model, rig, s, seed, key) -> _Background:
    """The studies that need only the identified model and the rig, started on a second
    thread: the tuning within the rig's limits, the observer loops (Fig. 17) and the sweep
    (Fig. 14). `_control_studies` runs the others meanwhile, takes their results and draws
    their figures."""
    say = run.say
    return run.background((DEPLOYABLE, lambda: _deployable(model, s, seed, say)),
                          (OBSERVER, lambda: _observer(model, seed, PAPER_CQ, PAPER_DELTA, s, key)),
                          (SWEEP, lambda: _sweep(model, PAPER_CQ, PAPER_DELTA, s)))


def _control_studies(run: _Steps, figure, model, rig, s, key, beside: _Background, pid_grid: Callable) -> dict:
    """The control steps on the identified model, each with its figures: the IDA-PBC
    certificates and C_Q, δ (Figs. 10, 11), the tuning (Fig. 12), IDA-PBC against the PID
    grid on the rig (Fig. 13; `pid_grid()` gives the grid's `_pid_grid`) and the
    pressure step on this thread; the others from `beside` (`_studies_beside`). Returns
    their results under the report's keys."""
    say = run.say
    run.step("IDA-PBC design and certificates")
    # Figs. 10 and 11 are simulations of the identified model, as in the paper
    ida, ida_runs, cq, cq_runs = _design_loops(model, float(prestretch_pressure(model, PRESTRETCH)), s)
    plot_runs(figure("fig10"), ida_runs, "IDA-PBC, paper gains, 0.3 s references (cf. Fig. 10)", energy=True)
    plot_runs(figure("fig11"), cq_runs, "C_Q and δ at 1.95 cm (cf. Fig. 11)")
    run.step("tuning C_Q, δ")
    tuning = _tuning(model, s, say)
    plot_tuning_history(figure("fig12"), {m: tuning[m]["history"] for m in ("gradient", "nelder-mead")},
                        ["C_Q", "delta"], {"C_Q": PAPER_CQ, "delta": PAPER_DELTA}, overwrite=True)
    run.step("PID vs IDA-PBC on the rig")
    P_rig = float(prestretch_pressure(rig.tube, PRESTRETCH))  # the rig sets the pre-stretch by the measured radius
    # the rig loops use the paper's gains, as its Figs. 13-17 do; the tuned ones are checked on the rig too
    tuned = {m: (tuning[m]["C_Q"], tuning[m]["delta"]) for m in ("gradient", "nelder-mead")}
    pid, pid_curves = _pid(model, rig, P_rig, PAPER_CQ, PAPER_DELTA, s, key, tuned, pid_grid())
    plot_runs(figure("fig13"), pid_curves, "PID tuned at 1.88 cm vs IDA-PBC, rig (cf. Fig. 13)")
    run.step(PRESSURE_STEP)
    pstep, p_curves = _pressure_step(model, rig, PAPER_CQ, PAPER_DELTA, s, key)
    plot_runs(figure("pressure"), p_curves, "+10 mmHg at 1.5 s, target 1.95 cm, rig")
    run.finish()
    deploy, (obs, (obs_curves, nl_curves)), sweep = beside.result()
    plot_sweep(figure("fig14"), sweep["labels"], sweep["steady_state_error_m"],
               sweep["nominal"]["steady_state_error_m"], 0.1, duration=sweep["scenario"]["duration"], overwrite=True)
    plot_runs(figure("fig17"), obs_curves, "observer-based IDA-PBC on a second tube, 1 s references (cf. Fig. 17)")
    plot_runs(figure("fig17b"), nl_curves, "the same with the EKF (pressure offset) and creep compensation")
    return {"idapbc": ida, "cq_delta": cq, "tuning": tuning, "deployable_tuning": deploy, "pid": pid, "sweep": sweep,
            "observer": obs, "pressure_step": pstep}
