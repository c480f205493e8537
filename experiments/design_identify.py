"""A designed campaign against the paper's, identified on the virtual rig over noise seeds
(issue: optimal experiment design).

The true tube is Table 1's (the tube `jaxdea design` designs for by default). For each
noise seed in --seeds, both campaigns are recorded on the rig with its default sensor
noise — the paper's Θ1 ramp and Θ2 steps (`run_campaigns`), and the campaign file
--campaign (`run_design_on_rig`) — and the joint refinement (`fit_stage("joint")`, the
reproduce pipeline's settings: log steps, then the linear polish) is fitted to each with
--branches creep branches, from the truth as that model order sees it (`reduced_truth`),
with the weak prior centred on `default_start()`. This tests the local scatter of the
estimate; `experiments/identify_virtual_tube.py` tests the convergence from far.

For every parameter and campaign: the scatter of the estimates over the seeds, the mean
reported Gauss–Newton standard error, the standard error `fisher_information` predicts
for the campaign (at the reduced truth, the rig's sensors), the bias, and the coverage
(|error| ≤ 3 reported standard errors). Per seed and campaign: the identified model's
validation RMSE on the rig's validation records (one noise draw, shared), the
IDA-PBC steady-state error on the rig at 1.88 and 1.95 cm with the paper's gains (the
controller and observer built on the identified model), and the largest radius error of
its static curve at u = 0 up to 0.95 of the limit point, where K1 and C3 show. `--exact`
puts the reduced truth itself on the rig (no misspecification). Writes
design_identify.json and design_identify.png.

    python experiments/design_identify.py --campaign D/campaign.json [--seeds 0-7]
        [--only paper|designed] [--exact] [--branches 2] [--steps 15] [--out DIR] [--force]
    python experiments/design_identify.py --merge A/design_identify.json B/design_identify.json
        [--campaign D/campaign.json] --out C
"""

import dataclasses
import json
import time

import jax
import jax.numpy as jnp
import numpy as np
from _common import outputs, parser

from jaxdea._campaigns import run_campaigns
from jaxdea._control import IDAPBC, SampledController, SmoothStep, run_on_rig, step_metrics
from jaxdea._design import (
    Sensors,
    fisher_information,
    limit_point,
    paper_campaign,
    read_campaign,
    run_design_on_rig,
)
from jaxdea._identify import (
    _BRANCH_LADDER,
    _with_branches,
    default_start,
    fit_stage,
    reduced_truth,
    validation_rmse,
)
from jaxdea._model import Tube
from jaxdea._observe import Luenberger
from jaxdea._params import params_from_dict, params_to_dict
from jaxdea._reproduce import PRESTRETCH, TARGETS, Settings, _yeoh_relative_std
from jaxdea._rig import VirtualRig
from jaxdea._statics import equilibrium, prestretch_pressure
from jaxdea.constants import MMHG, PAPER_CQ, PAPER_DELTA

ap = parser(__doc__)
ap.add_argument("--campaign", help="the designed campaign file (jaxdea design's campaign.json)")
ap.add_argument("--seeds", default="0-7", help="noise seeds: a range a-b or a list a,b,c")
ap.add_argument("--branches", type=int, default=2, help="creep branches of the fitted model")
ap.add_argument("--steps", type=int, default=15, help="the joint fit's log steps (a third more linear)")
ap.add_argument("--only", choices=("paper", "designed"), help="identify one campaign only")
ap.add_argument("--exact", action="store_true",
                help="the rig's tube is the reduced truth itself (the fitted model exactly: no misspecification)")
ap.add_argument("--merge", nargs="+", metavar="JSON",
                help="fit nothing: combine earlier runs' design_identify.json (per campaign, --only; runs of one "
                     "campaign over other seeds are pooled) into one table and figure; with --campaign, the "
                     "predictions are computed again")
args = ap.parse_args()
if not (args.campaign or args.merge or args.only == "paper"):
    ap.error("give --campaign D/campaign.json (or --only paper, or --merge earlier runs)")
seeds = (list(range(int(args.seeds.split("-")[0]), int(args.seeds.split("-")[1]) + 1)) if "-" in args.seeds
         else [int(s) for s in args.seeds.split(",")])
js, png = outputs(args.out, ["design_identify.json", "design_identify.png"], args.force)

true = Tube()
rig = VirtualRig(tube=true)
keep = np.sort(np.asarray(_BRANCH_LADDER[: args.branches]))
guess = _with_branches(true.params, np.asarray(true.params.k)[keep], np.asarray(true.params.eta)[keep])
red = reduced_truth(true.params, guess)
ref = Tube(dataclasses.replace(_with_branches(true.params, red["k"], red["eta"]), eta0=red["eta0"]), true.geometry)
ref_d = params_to_dict(ref.params)
if args.exact:
    true = ref
    rig = rig.with_tube(ref)
designed = read_campaign(args.campaign) if args.campaign else ()
campaigns = {"paper": paper_campaign(ref), "designed": designed} if designed else {"paper": paper_campaign(ref)}
if args.only:
    campaigns = {args.only: campaigns[args.only]}
SCALARS = ("K1", "C1", "C2", "C3", "eps_r", "rho_s", "rho_p", "eta0")
labels = list(SCALARS) + [f"{n}{j + 1}" for n in ("k", "eta") for j in range(args.branches)]

P_rig = float(prestretch_pressure(true, PRESTRETCH))


def controller_errors(model: Tube) -> dict:
    """IDA-PBC (the paper's gains) and the Luenberger observer built on `model`, on the rig."""
    out = {}
    for R in TARGETS:
        ref_R = SmoothStep(PRESTRETCH, R, 0.0, 0.3)
        obs = Luenberger.design(model, R, P_rig, rig.dt)
        run = run_on_rig(rig, SampledController(IDAPBC(model, ref_R, P_rig, C_Q=PAPER_CQ, delta=PAPER_DELTA), obs),
                         P_rig, 2.0, key=jax.random.key(20_000))
        m = step_metrics(run)
        out[f"{R * 100:.2f}cm"] = {"steady_state_error_m": m["steady_state_error_m"], "stable": m["stable"],
                                   "tripped": bool(np.any(np.asarray(run.tripped)))}
    return out


def records(name: str, seed: int):
    if name == "paper":
        return [r.record for r in run_campaigns(rig, ["theta1", "theta2"], seed)]
    return [r.record for r in run_design_on_rig(rig, designed, seed)]


def predict(names) -> dict:
    """The campaigns' predicted relative standard errors, at the reduced truth."""
    print("predicted standard errors (fisher_information at the reduced truth)", flush=True)
    predicted = {nm: fisher_information(ref, campaigns[nm], sensors=Sensors.of_rig(rig)).relative_std()
                 for nm in names}
    for nm, se in predicted.items():
        print(f"  {nm}: " + ", ".join(f"{k} {100 * se[k]:.3g} %" for k in ("K1", "C3", "C2", "C1") if k in se),
              flush=True)
    return predicted


def identify_over_seeds():
    """Predict, record and fit every campaign over the seeds."""
    predicted = predict(campaigns)
    validation = [r.record for r in run_campaigns(rig, ["validation"], 10_000)]
    fits = {nm: [] for nm in campaigns}
    truth_errors = controller_errors(true)
    print(f"IDA-PBC on the true tube's model: {truth_errors}", flush=True)
    for i, seed in enumerate(seeds):
        for nm in campaigns:
            t0 = time.perf_counter()
            fit = fit_stage("joint", records(nm, seed), ref, max_steps=args.steps, coordinates="auto",
                            jacobian=Settings().jacobian, prior=default_start(args.branches))
            est = params_to_dict(fit.params)
            std = dict(fit.summary()["relative_std_error"])
            std.update(_yeoh_relative_std(fit))
            model = Tube(fit.params, true.geometry)
            val = validation_rmse(model, validation)
            row = {"seed": seed, "loss": fit.loss, "n_residuals": fit.n_residuals, "iterations": fit.iterations,
                   "stop": fit.stop_reason, "undetermined": fit.unidentifiable,
                   "validation_rmse_radius_m": float(np.sqrt(np.mean([v["rmse_radius_m"] ** 2 for v in val]))),
                   "idapbc": controller_errors(model), "parameters": {}}
            for k in labels:
                e = est[k] if k in SCALARS else est[k[:-1]][int(k[-1]) - 1]
                t = ref_d[k] if k in SCALARS else ref_d[k[:-1]][int(k[-1]) - 1]
                row["parameters"][k] = {"estimate": e, "truth": t, "relative_error": e / t - 1,
                                        "relative_std_error": std.get(k)}
            row["seconds"] = time.perf_counter() - t0
            fits[nm].append(row)
            p = row["parameters"]
            print(f"seed {seed} ({i + 1}/{len(seeds)}) {nm}: loss/n {fit.loss / fit.n_residuals:.3f}, "
                  f"K1 {100 * p['K1']['relative_error']:+.1f} ± {100 * p['K1']['relative_std_error']:.1f} %, "
                  f"C3 {100 * p['C3']['relative_error']:+.2f} ± {100 * p['C3']['relative_std_error']:.2f} %, "
                  f"validation {1e6 * row['validation_rmse_radius_m']:.2f} µm, "
                  f"IDA-PBC 1.95 cm {1e6 * row['idapbc']['1.95cm']['steady_state_error_m']:.1f} µm; "
                  f"{row['seconds']:.0f} s", flush=True)

    return predicted, fits, truth_errors


t_all = time.perf_counter()
if args.merge:
    predicted, fits, truth_errors, seeds = {}, {}, None, set()
    for path in args.merge:  # runs of one campaign over other seeds are pooled
        with open(path) as f:
            earlier = json.load(f)
        for nm, se in earlier["predicted_relative_std"].items():
            predicted.setdefault(nm, se)
        for nm, rows in earlier["fits"].items():
            known = {r["seed"] for r in fits.get(nm, [])}
            fits.setdefault(nm, []).extend(r for r in rows if r["seed"] not in known)
        truth_errors = earlier["idapbc_true_model"]
        seeds |= set(earlier["seeds"])
    seeds = sorted(seeds)
    if args.campaign:  # predicted again, from the campaign file
        predicted = predict(fits)
else:
    predicted, fits, truth_errors = identify_over_seeds()

# the static curve at u = 0 up to the design's top pressure (0.95 of the true limit point):
# where K1 and C3 show, beyond the operating points of the validation and the controller
_, P_lim = limit_point(true)
P_grid = jnp.linspace(0.0, 0.95 * P_lim, 40)


@jax.jit
def static_radius(params):
    tube = Tube(params, true.geometry)
    return jax.vmap(lambda P: tube.radius(equilibrium(tube, P, 0.0, check=False)))(P_grid)


R_true = np.asarray(static_radius(true.params))


def static_error(row) -> float:
    p = row["parameters"]
    d = {k: p[k]["estimate"] for k in SCALARS}
    d.update({n: [p[f"{n}{j + 1}"]["estimate"] for j in range(args.branches)] for n in ("k", "eta")})
    err = np.abs(np.asarray(static_radius(params_from_dict(d))) - R_true)
    return float(np.max(err)) if np.all(np.isfinite(err)) else float("inf")


summary = {}
for nm, rows in fits.items():
    for r in rows:
        r["static_curve_max_error_m"] = static_error(r)
    summary[nm] = {}
    for k in labels:
        err = np.array([r["parameters"][k]["relative_error"] for r in rows])
        sd = np.array([r["parameters"][k]["relative_std_error"] or np.nan for r in rows], float)
        scatter = float(err.std(ddof=1)) if len(rows) > 1 else float("nan")
        pred = predicted[nm].get(k)
        summary[nm][k] = {
            "bias": float(err.mean()), "scatter": scatter, "gauss_newton_std": float(np.mean(sd)),
            "predicted_std": pred, "scatter_over_predicted": scatter / pred if pred else None,
            "within_3_sigma": int(np.sum(np.abs(err) <= 3 * sd)), "fits": len(rows), "z": (err / sd).tolist()}
    summary[nm]["validation_rmse_radius_m"] = float(np.mean([r["validation_rmse_radius_m"] for r in rows]))
    summary[nm]["static_curve_max_error_m"] = [r["static_curve_max_error_m"] for r in rows]
    for R in ("1.88cm", "1.95cm"):
        summary[nm][f"idapbc_steady_state_error_{R}_m"] = float(np.mean(
            [r["idapbc"][R]["steady_state_error_m"] for r in rows]))

print(f"\n{'':9s}{'param':7s}{'bias':>9s}{'scatter':>9s}{'GN std':>9s}{'predicted':>10s}{'ratio':>7s}{'in 3σ':>7s}")
for nm in fits:
    for k in labels:
        s = summary[nm][k]
        pred = s["predicted_std"]
        print(f"{nm:9s}{k:7s}{100 * s['bias']:+8.3f}%{100 * s['scatter']:8.3f}%{100 * s['gauss_newton_std']:8.3f}%"
              f"{'' if pred is None else f'{100 * pred:9.3f}%':>10s}"
              f"{'' if s['scatter_over_predicted'] is None else format(s['scatter_over_predicted'], '.2f'):>7s}"
              f"{s['within_3_sigma']:>4d}/{s['fits']}")
    print(f"{nm:9s}validation RMSE {1e6 * summary[nm]['validation_rmse_radius_m']:.3f} µm; IDA-PBC steady-state "
          f"error {1e6 * summary[nm]['idapbc_steady_state_error_1.88cm_m']:.2f} µm (1.88 cm), "
          f"{1e6 * summary[nm]['idapbc_steady_state_error_1.95cm_m']:.2f} µm (1.95 cm)")
    se = np.asarray(summary[nm]["static_curve_max_error_m"])
    print(f"{nm:9s}static curve 0-{0.95 * P_lim / MMHG:.1f} mmHg: largest radius error per fit, median "
          f"{1e6 * np.median(se):.1f} µm, worst {1e6 * se.max():.1f} µm")
seconds = time.perf_counter() - t_all
print(f"{seconds:.0f} s")
with open(js, "w") as f:
    json.dump({"campaign_file": args.campaign, "branches": args.branches, "steps": args.steps, "seeds": seeds,
               "exact": args.exact, "reference": ref_d, "predicted_relative_std": predicted, "fits": fits,
               "summary": summary,
               "idapbc_true_model": truth_errors, "seconds": seconds}, f, indent=2, default=float)

import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

shown = [k for k in ("K1", "C1", "C2", "C3", "eps_r", "rho_s", "eta0", "k1", "eta1", "k2", "eta2") if k in labels]
fig, ax = plt.subplots(figsize=(1.2 + 0.9 * len(shown), 4.0))
x = np.arange(len(shown))
for j, (nm, c) in enumerate(zip(fits, ("C1", "C0"))):
    off = -0.18 if j == 0 else 0.18
    for i, k in enumerate(shown):
        err = 100 * np.abs([r["parameters"][k]["relative_error"] for r in fits[nm]])
        ax.plot(np.full(err.size, x[i] + off), err, ".", color=c, alpha=0.6,
                label=f"{nm}: |error| per seed" if i == 0 else None)
    pred = [100 * (predicted[nm].get(k) or np.nan) for k in shown]
    ax.plot(x + off, pred, "_", ms=16, mew=2, color=c, label=f"{nm}: predicted std. error")
ax.set_yscale("log")
ax.set_xticks(x, shown)
ax.set_ylabel("relative error [%]")
ax.set_title("joint refinement over noise seeds (" + ", ".join(f"{nm} {len(rows)}" for nm, rows in fits.items()) + "), "
             + (f"the {args.branches}-branch reduced truth" if args.exact else "Table 1 tube")
             + f", n = {args.branches}")
ax.legend(fontsize=8)
fig.tight_layout()
fig.savefig(png, dpi=120)
print(f"wrote {js}, {png}")
