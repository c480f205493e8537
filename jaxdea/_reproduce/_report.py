"""The `reproduce` report: Markdown filled from the run's `results.json` alone, one
function per section, and the same page as self-contained HTML.

Each section is a function of the results dictionary that returns its lines; `SECTIONS`
orders them. A new study adds its function there. Nothing here runs a simulation: the
report can be rebuilt from a saved `results.json` (`report(json.load(f))`).
"""

from __future__ import annotations

import base64
import math
import os

import numpy as np

from ..constants import MMHG

FIGURES = {
    "fig05": "fig05_theta1.png", "fig06": "fig06_theta2.png", "fig07": "fig07_current.png",
    "fig09": "fig09_validation.png", "fig10": "fig10_idapbc.png", "fig11": "fig11_cq_delta.png",
    "fig12": "fig12_tuning.png", "fig13": "fig13_pid.png", "fig14": "fig14_robustness.png",
    "fig17": "fig17_observer.png", "fig17b": "fig17b_nonlinear_observer.png",
    "pressure": "pressure_step.png", "heartbeat": "heartbeat.png",
}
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


def _header(res: dict) -> list[str]:
    """The title, the command and what the virtual rig stands for."""
    t2 = res["table2"]
    L = ["# jaxdea reproduce: the paper on the virtual rig", "",
         f"Command: `{res['command']}`", "",
         f"jaxdea {res['version']}, {res['mode']} run, seed {res['seed']}, {res['seconds']:.0f} s on "
         f"{res['machine']}. Every number below is measured in this run and is in `results.json`; "
         "the records are in `records/`, the identified parameter file is `identified.json`.", "",
         "The virtual rig stands in for the paper's platform: its tube has the paper's Table 1 parameters "
         "(so the truth is known), sensors with noise "
         f"(radius {t2['radius_noise_m'] * 1e6:g} µm, current {t2['current_noise_A'] * 1e6:g} µA, pressure 0.1 mmHg), "
         "1 kHz sampling, an amplifier 0–10 kV and a breakdown guard at 80 V/µm.", ""]
    return L


def _paper_vs_jaxdea(res: dict) -> list[str]:
    """The summary table: each of the paper's quantities and claims beside this run's."""
    idn, t2, ida, cq, tun, pid, sw, ob = (res[k] for k in ("identification", "table2", "idapbc", "cq_delta",
                                                           "tuning", "pid", "sweep", "observer"))
    L = []
    L += ["## Paper vs jaxdea", ""]
    rows = []
    for k in ("K1", "C1", "C2", "C3", "eps_r", "rho_s", "rho_p"):
        p = idn["parameters"][k]
        rows.append([f"Table 1 {k}", _fmt(p["table1"]), _fmt(p["estimate"]),
                     f"{p['relative_error'] * 100:+.2f} %" + (" (held at the start value: not determined by "
                                                              "these experiments)"
                                                              if p.get("held") else "" if p["determined"]
                                                              else " (not determined by the records)")])
    cr = idn["creep"]
    rows.append(["creep branches", "4 (time constants 0.67 ms, 0.21 s, 4.2 s, 4.4 s)",
                 f"{cr['chosen_branches']} chosen by BIC: "
                 + ", ".join(f"{t:.3g} s" for t in cr["time_constants_estimated_s"]),
                 "the two ~4 s branches cannot be told apart from these records" if cr["chosen_branches"] < 4 else ""])
    worst = max(t2["rows"], key=lambda r: r["rmse_radius_m"])
    rows.append(["Table 2 radius RMSE", "1.25e-6 … 6.34e-5 m",
                 f"{min(r['rmse_radius_m'] for r in t2['rows']):.3g} … {worst['rmse_radius_m']:.3g} m",
                 f"true model on the same records: ≤ {max(r['rmse_radius_true_model_m'] for r in t2['rows']):.3g} m"])
    ch = tun["lowest_cost"]
    rows.append(["tuned C_Q, δ", "2.9973e-7 F, 9.3064e4 Ω", f"{ch['C_Q']:.4g} F, {ch['delta']:.4g} Ω ({ch['method']})",
                 f"cost (30) on a {tun['scenario']['duration']:g} s horizon; the minimum is a long valley in C_Q·δ"])
    cert = all(v["certificate"]["strict_minimum"] for v in ida.values())
    rows.append(["IDA-PBC stabilises 1.88 and 1.95 cm", "yes",
                 _fmt(cert and all(v["metrics"]["stable"] for v in ida.values())),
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
    rows.append(["static error of the observer loop (Fig. 17)", "visible", f"{min(errs) * 1e6:+.0f} … "
                                                                           f"{max(errs) * 1e6:+.0f} µm",
                 "second tube ±10 %, controller and observer on the identified model"])
    L += _table(["quantity / claim", "paper", "jaxdea", "note"], rows) + [""]
    return L


def _identification_method(idn: dict) -> str:
    """How the identification ran, in one paragraph."""
    jacobian = ("through the integrator's frozen Jacobian, the same residuals and optimum, no second derivatives "
                "of H" if idn.get("jacobian") == "frozen" else "the exact derivative of the discrete replay")
    return ("Staged fit through the simulation from `default_start()` (Table 1 × 1.2 / 0.8, not the truth): Θ1, Θ2 "
            "(model order by BIC), ρ, then a joint refinement of all parameters on all records for each number of "
            "creep branches (the order chosen again there by BIC; log coordinates, then a polish in linear "
            "ones); a weak prior centred on the start for every stage; forward-mode "
            f"Jacobians ({idn.get('jacobian', 'exact')}: {jacobian}), MINPACK Levenberg–Marquardt, "
            f"{idn['seconds']:.0f} s. Blocked-syringe records are replayed with "
            "their gas law fitted to the record's pressure and radius samples: in Θ2 and ρ evaluated at the measured "
            "radius (an input), in the joint refinement closed on the simulated radius as on the rig, with each "
            "record's pressure level and the law's slope fitted as nuisance parameters (their σ from the pressure "
            "sensor and the law's regression); the Θ1 ramp "
            "with its smoothed pressure (the sensor noise would otherwise enter as input noise). Standard errors: "
            "Gauss–Newton at the sensors' noise, joint stage, from the records alone (the weak "
            "prior that keeps undetermined parameters in place is left out of them). "
            "C1, C2, C3 are fitted as Cα, Cβ, Cγ; their standard errors follow by the delta method.")


def _parameter_row(k: str, p: dict) -> list:
    truth = _fmt(p["truth"])
    if k == "eta0" and "equivalent_truth" in p:
        truth += f" (equivalent {_fmt(p['equivalent_truth'])})"
    error = "—" if p["relative_error"] is None else f"{p['relative_error'] * 100:+.3f} %"
    ratio = ("—" if not p["relative_error"] or not p["relative_std_error"]
             else f"{p['relative_error'] / p['relative_std_error']:+.2f}")
    return [k, truth, _fmt(p["estimate"]), error, _fmt(p["relative_std_error"]), ratio, _fmt(p["determined"]),
            p.get("note", "")]


def _order_rows(orders: dict) -> list:
    return [[n, o["loss"], o["rms_weighted_residual"], o["aic"], o["bic"]] for n, o in orders["orders"].items()]


def _identification(res: dict) -> list[str]:
    """The identification's method, its parameters against the truth, the model order (Figs. 5–7)."""
    idn = res["identification"]
    cr = idn["creep"]
    L = ["## Identification (Figs. 5–7)", "", _identification_method(idn), ""]
    L += _table(["parameter", "truth (Table 1)", "identified", "error", "rel. std. error", "error / std. error",
                 "determined", "compared with"], [_parameter_row(k, p) for k, p in idn["parameters"].items()]) + [""]
    L += ([] if cr["chosen_branches"] >= len(cr["time_constants_true_s"]) else
          ["The model has fewer creep branches than the tube: η0 is compared with η0 plus the η of the true "
           "branches faster than the 1 ms sample interval (at the records' time scales such a branch is a dashpot "
           "in parallel with η0), each fitted branch with the sum of the true branches nearest to it in τ (parallel "
           "branches of equal τ add exactly; `reduced_truth`).", ""])
    L += ["Model order, chosen on the joint refinement (every parameter free, all records):", ""]
    L += _table(["branches", "loss", "rms residual [σ]", "AIC", "BIC"], _order_rows(cr["orders"]))
    if "theta2_orders" in cr:
        L += ["", "and on stage Θ2 alone (the elastic constants held at Θ1's, whose ramp fit carries the "
                  "start's creep):", ""]
        L += _table(["branches", "loss", "rms residual [σ]", "AIC", "BIC"], _order_rows(cr["theta2_orders"]))
    L += ["", f"Not determined by these records (relative standard error above 10 %): "
              f"{', '.join(idn['undetermined']) or 'none'}.",
          "", f"![Θ1]({FIGURES['fig05']})", "", f"![Θ2]({FIGURES['fig06']})", "", f"![ρ]({FIGURES['fig07']})", ""]
    return L


def _validation(res: dict) -> list[str]:
    """Table 2 and Fig. 9: the identified model on the validation records."""
    t2 = res["table2"]
    L = []
    L += ["## Validation (Table 2, Fig. 9)", ""]
    L += _table(["condition", "radius RMSE [m]", "true model [m]", "paper [m]", "current RMSE [A]"],
                [[r["condition"], r["rmse_radius_m"], r["rmse_radius_true_model_m"], r["paper_rmse_radius_m"],
                  r["rmse_current_A"]] for r in t2["rows"]])
    L += ["", "The true model's RMSE on the same records is the floor the rig's noise sets "
          "(the blocked syringe's gas law, fitted to each record's pressure and radius samples, is closed on the "
          "simulated radius).", "", f"![validation]({FIGURES['fig09']})", ""]
    return L


def _idapbc(res: dict) -> list[str]:
    """IDA-PBC on the identified model: the certificates, Figs. 10 and 11."""
    ida, cq = res["idapbc"], res["cq_delta"]
    L = []
    L += ["## IDA-PBC on the identified model (Figs. 10, 11)", ""]
    L += _table(["target", "strict minimum", "H_d(x*) [J]", "u* [V]", "rise [s]", "peak [kV]", "error at end "
                                                                                               "[µm]", "stable"],
                [[k, v["certificate"]["strict_minimum"], v["certificate"]["H_d_at_target_J"],
                  v["certificate"]["u_star_V"],
                  v["metrics"]["rise_time_s"], v["metrics"]["peak_voltage_V"] / 1e3, v["final_error_m"] * 1e6,
                  v["metrics"]["stable"]] for k, v in ida.items()])
    L += ["", "Continuous-time loops on the identified model (as the paper's Fig. 10 on its model); the error at "
          "the end is the creep residue of Remark 6 (IDA-PBC leaves the slow creep branches' dissipation alone).",
          "", f"![Fig. 10]({FIGURES['fig10']})", ""]
    L += _table(["C_Q ×", "δ ×", "rise [s]", "peak [kV]"],
                [[r["C_Q_scale"], r["delta_scale"], r["rise_time_s"], r["peak_voltage_V"] / 1e3] for r in cq["runs"]])
    L += ["", f"![Fig. 11]({FIGURES['fig11']})", ""]
    return L


def _tuning(res: dict) -> list[str]:
    """Tuning C_Q and δ by gradient and by Nelder–Mead (Fig. 12)."""
    tun, pid = res["tuning"], res["pid"]
    L = []
    g, nm = tun["gradient"], tun["nelder-mead"]
    L += ["## Tuning C_Q and δ (Fig. 12)", "",
          f"Cost (30) at 1.95 cm, {tun['scenario']['duration']:g} s horizon, from C_Q = {tun['start']['C_Q']:.4g} F, "
          f"δ = {tun['start']['delta']:.4g} Ω (3× the paper's). A gradient costs "
          f"{tun['gradient_cost_ratio']:.1f} forward runs.", ""]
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
    return L


def _deployable(res: dict) -> list[str]:
    """The tuning within the field limit and the amplifier on the rig loop, checked on fresh plants."""
    L = []
    dep = res["deployable_tuning"]
    L += ["## Tuning that can be deployed", "",
          f"`jaxdea tune`'s default on the identified model: cost (30) on the rig loop (1 kHz, the paper's "
          f"Luenberger observer, sensor noise from the seed) within {dep['max_field_V_per_m'] / 1e6:g} V/µm and the "
          f"amplifier's 10 kV on every plant, {dep['scenario']['duration']:g} s horizon, from the paper's point "
          "(a log barrier and L-BFGS; `docs/tuning-robustness.md`).", ""]
    L += _table(["gains", "C_Q [F]", "δ [Ω]"] + [f"{t}: {c}" for t in dep["targets"] for c in ("cost", "tripped")],
                [[k, g["C_Q"], g["delta"]] + [v for t in dep["targets"].values() for v in (t[k]["cost"],
                                                                                           t[k]["tripped"])]
                 for k, g in dep["gains"].items()])
    L += ["", f"On a fresh {dep['check_plants']} at 1.95 cm:", ""]
    L += _table(["gains", "cost p50", "cost p95", "worst steady-state error [µm]", "tripped [%]", "unstable [%]",
                 "peak field [V/µm]"],
                [[k, c["cost_p50"], c["cost_p95"], c["worst_steady_state_error_m"] * 1e6, c["fraction_tripped"] * 100,
                  c["fraction_unstable"] * 100, c["max_peak_field_V_per_m"] / 1e6] for k, c in dep["check"].items()])
    L += [""]
    return L


def _pid(res: dict) -> list[str]:
    """PID against IDA-PBC on the rig (Fig. 13)."""
    pid = res["pid"]
    L = []
    best = pid["best_pid_at_1.88"]
    L += ["## PID vs IDA-PBC on the rig (Fig. 13)", "",
          f"{pid['n_gain_sets']} PID gain sets (k_i = 30 k_p) on the rig at 1 kHz, "
          f"{res['settings']['rig_duration']:g} s; "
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
    return L


def _sweep(res: dict) -> list[str]:
    """The ±10 % one-at-a-time sweep (Fig. 14)."""
    sw = res["sweep"]
    L = []
    L += ["## Robustness to ±10 % (Fig. 14)", "",
          f"All {len(sw['labels'])} plants in one vmapped call, {sw['scenario']['duration']:g} s horizon; "
          f"most sensitive: "
          f"**{sw['most_sensitive']}**; all stable: {_fmt(sw['all_stable'])}; all below 80 V/µm: "
          f"{_fmt(sw['all_below_breakdown'])}.", ""]
    L += _table(["plant", "steady-state error [µm]", "peak [kV]", "stable"],
                [[lab, e * 1e6, v / 1e3, st] for lab, e, v, st in zip(sw["labels"], sw["steady_state_error_m"],
                                                                          sw["peak_voltage_V"], sw["stable"])]
                + [["nominal", sw["nominal"]["steady_state_error_m"] * 1e6, sw["nominal"]["peak_voltage_V"] / 1e3,
                    bool(sw["nominal"]["stable"])]])
    L += ["", f"![Fig. 14]({FIGURES['fig14']})", ""]
    return L


def _observer(res: dict) -> list[str]:
    """The observer-based loop on a second tube (Fig. 17)."""
    ob = res["observer"]
    L = []
    L += ["## Observer-based loop on a second tube (Fig. 17)", "",
          f"A second tube (every parameter within ±10 % of Table 1, seed {res['seed']} + 17), pre-stretched to "
          f"{ob['prestretch_m'] * 100:.3f} cm at {ob['pressure_Pa'] / MMHG:.1f} mmHg; IDA-PBC and the "
          f"Luenberger observer "
          "on the identified model, 1 s references.", ""]
    L += _table(["step", "static error, observer [µm]", "static error, true state [µm]", "peak [kV]", "stable",
                 "breakdown guard"],
                [[k, v["observer"]["static_error_m"] * 1e6, v["true state"]["static_error_m"] * 1e6,
                  v["observer"]["peak_voltage_V"] / 1e3, v["observer"]["stable"], v["observer"]["tripped"]]
                 for k, v in ob["runs"].items()])
    L += ["", "The static error is the model mismatch of the second tube (the loop fed the true state shows it too), "
          "as the paper attributes it to its linear observer.", "", f"![Fig. 17]({FIGURES['fig17']})", ""]
    return L


def _nonlinear_observer(res: dict) -> list[str]:
    """Beyond the paper: the EKF with creep compensation on the same tube."""
    ob = res["observer"]
    L = []
    L += ["## Beyond the paper: a nonlinear observer", "",
          "An extended Kalman filter on the PH model (radius and current, 1 kHz) with one more state, a "
          "pressure offset "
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
    return L


def _pressure_step(res: dict) -> list[str]:
    """Beyond the paper: the pressure feed-forward under a pressure step."""
    L = []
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
    return L


def _heartbeat(res: dict) -> list[str]:
    """Beyond the paper: the tube against a Windkessel and a beating ventricle."""
    L = []
    hb = res["heartbeat"]
    h, w = hb["heart"], hb["windkessel"]
    ina = hb["inactive_last_beat"]
    L += ["## Beyond the paper: the heartbeat", "",
          f"The Table 1 tube at the aortic root of a three-element Windkessel (Z_c {w['Z_c_mmHg_s_per_mL']:.3g}, "
          f"R_p {w['R_p_mmHg_s_per_mL']:.3g} mmHg·s/mL, C {w['compliance_mL_per_mmHg']:.3g} mL/mmHg), ventricle at "
          f"{h['rate_bpm']:.0f} bpm, stroke volume {h['stroke_volume_mL']:.0f} mL, ejection "
          f"{h['ejection_time_s'] * 1e3:.0f} ms; "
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
    return L


def _timing(res: dict) -> list[str]:
    """The run's time per step."""
    L = ["## Timing", "", "On other threads: the heartbeat beside the campaigns and the fits; beside the first "
         "fit, which needs only the Θ1 ramp, the other campaigns, the joint refinement's programs and the PID gain "
         "grid; and the tuning within the rig's limits, the observer loops and the sweep beside the other control "
         "studies. Their times overlap, and each is longer than it would be alone.", ""]
    L += _table(["step", "seconds"], [[k, v] for k, v in res["timing_s"].items()]) + [""]
    return L


SECTIONS = (_header, _paper_vs_jaxdea, _identification, _validation, _idapbc, _tuning, _deployable, _pid, _sweep,
            _observer, _nonlinear_observer, _pressure_step, _heartbeat, _timing)


def report(res: dict) -> str:
    """The report's Markdown from the results dictionary `res` (`results.json`'s content)."""
    return "\n".join(line for section in SECTIONS for line in section(res)) + "\n"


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
