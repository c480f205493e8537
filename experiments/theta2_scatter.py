"""The Θ2 stage's standard errors against the scatter of its estimates over noise seeds,
with the blocked syringe's gas law evaluated at the measured radius (`syringe="input"`,
the staged pipeline's default) and closed on the simulated radius (`syringe="closed"`,
the joint refinement's).

The rig's tube is the fitted model order's own truth (`reduced_truth` of Table 1 with
--branches creep branches), so that the estimates scatter about the truth and the
difference between the two replays is the noise's path into each. For each seed, the
paper's two Θ2 steps are recorded with the rig's sensor noise, and the stage is fitted
from the truth. Prints, per parameter and replay: the scatter, the mean reported standard
error, their ratio and the mean squared z-score; writes theta2_scatter.json.

    python experiments/theta2_scatter.py [--seeds 0-39] [--branches 2] [--out DIR] [--force]
"""

import dataclasses
import json

import numpy as np
from _common import outputs, parser

from jaxdea._campaigns import run_campaigns
from jaxdea._identify import _BRANCH_LADDER, _with_branches, default_start, fit_stage, reduced_truth
from jaxdea._model import Tube
from jaxdea._params import params_to_dict
from jaxdea._rig import VirtualRig

ap = parser(__doc__)
ap.add_argument("--seeds", default="0-39", help="noise seeds: a range a-b")
ap.add_argument("--branches", type=int, default=2, help="creep branches of the fitted model")
args = ap.parse_args()
lo, hi = (int(v) for v in args.seeds.split("-"))
(js,) = outputs(args.out, ["theta2_scatter.json"], args.force)

table1 = Tube()
keep = np.sort(np.asarray(_BRANCH_LADDER[: args.branches]))
red = reduced_truth(table1.params, _with_branches(table1.params, np.asarray(table1.params.k)[keep],
                                                   np.asarray(table1.params.eta)[keep]))
truth = Tube(dataclasses.replace(_with_branches(table1.params, red["k"], red["eta"]), eta0=red["eta0"]),
             table1.geometry)
rig = VirtualRig(tube=truth)
ref = params_to_dict(truth.params)
labels = ["eps_r", "eta0"] + [f"{n}{j + 1}" for n in ("k", "eta") for j in range(args.branches)]


def value(d, k):
    return d[k] if k in ("eps_r", "eta0") else d[k[:-1]][int(k[-1]) - 1]


errors = {m: [] for m in ("input", "closed")}
stds = {m: [] for m in errors}
for seed in range(lo, hi + 1):
    records = [r.record for r in run_campaigns(rig, ["theta2"], seed)]
    for mode in errors:
        fit = fit_stage("theta2", records, truth, max_steps=15, jacobian="frozen", syringe=mode,
                        prior=default_start(args.branches))
        est, std = params_to_dict(fit.params), fit.summary()["relative_std_error"]
        errors[mode].append([value(est, k) / value(ref, k) - 1 for k in labels])
        stds[mode].append([std[k] for k in labels])
    print(f"seed {seed}: " + "; ".join(
        f"{mode} η0 {100 * errors[mode][-1][1]:+.3f} ± {100 * stds[mode][-1][1]:.3f} %" for mode in errors), flush=True)

summary = {}
print(f"\n{'replay':8s}{'param':7s}{'scatter':>10s}{'reported':>10s}{'ratio':>7s}{'mean z²':>9s}")
for mode in errors:
    e, s = np.asarray(errors[mode]), np.asarray(stds[mode])
    summary[mode] = {}
    for j, k in enumerate(labels):
        scatter, reported = float(e[:, j].std(ddof=1)), float(s[:, j].mean())
        summary[mode][k] = {"scatter": scatter, "reported_std": reported, "ratio": scatter / reported,
                            "mean_z2": float(np.mean((e[:, j] / s[:, j]) ** 2))}
        print(f"{mode:8s}{k:7s}{100 * scatter:9.4f}%{100 * reported:9.4f}%{scatter / reported:7.2f}"
              f"{summary[mode][k]['mean_z2']:9.2f}")
with open(js, "w") as f:
    json.dump({"seeds": [lo, hi], "branches": args.branches, "truth": ref, "labels": labels, "summary": summary,
               "errors": errors, "reported_std": stds}, f, indent=2)
print(f"wrote {js}")
