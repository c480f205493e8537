"""Coverage of the joint refinement's standard errors over sensor-noise seeds (issue:
identification with uncertainty).

One true tube (±10 % of Table 1, --tube-seed) on the virtual rig; for each noise seed in
--seeds the Θ1 and Θ2 campaigns are recorded with the rig's default sensor noise and the
joint refinement (`fit_stage("joint")`, the reproduce pipeline's settings: log steps, then
the linear polish; frozen-Jacobian tangent) is fitted with --branches creep branches from
the truth as that model order sees it (`reduced_truth`) — the local scatter of the
estimate is what is tested here, not the convergence from far (experiments/
identify_virtual_tube.py does that from `default_start()`), and the weak prior stays
centred on `default_start()` as in the pipeline. For every determined parameter: the
scatter of the estimates over the seeds against the mean reported Gauss–Newton standard
error, the bias (mean error) and z = error / reported std. error. Writes
coverage_joint-<tag>.json and .png (z per parameter and seed).

`--exact` puts the reduced truth itself on the rig (the fitted model is then the rig's:
no misspecification). `--sensors radius` leaves only the laser noisy (the pressure and current sensors ideal, their
resolution kept): the noise the Gauss–Newton covariance models row by row.

    python experiments/coverage_joint.py [--out DIR] [--tube-seed N] [--seeds 0-11] [--branches 2]
        [--quick] [--steps N] [--exact] [--sensors radius,pressure,current] [--force]
"""

import dataclasses
import json
import time

import equinox as eqx
import jax
import numpy as np
from _common import outputs, parser

from jaxdea._campaigns import perturbed_tube, run_campaigns
from jaxdea._identify import _BRANCH_LADDER, _with_branches, default_start, fit_stage, reduced_truth
from jaxdea._model import Tube
from jaxdea._params import params_to_dict
from jaxdea._reproduce import Settings, _yeoh_relative_std
from jaxdea._rig import Sensor, VirtualRig

ap = parser(__doc__)
ap.add_argument("--quick", action="store_true", help="the quick campaigns (20 s ramp, 3 s steps)")
ap.add_argument("--tube-seed", type=int, default=0, help="seed of the ±10 %% true tube")
ap.add_argument("--seeds", default="0-11", help="noise seeds: a range a-b or a list a,b,c")
ap.add_argument("--branches", type=int, default=2, help="creep branches of the fitted model")
ap.add_argument("--steps", type=int, default=15, help="the joint fit's log steps (a third more linear)")
ap.add_argument("--exact", action="store_true",
                help="the rig's tube is the reduced truth itself (a model of --branches branches exactly)")
ap.add_argument("--sensors", default="radius,pressure,current",
                help="the sensors with the rig's default noise (the others ideal), e.g. radius,current")
args = ap.parse_args()
seeds = (list(range(int(args.seeds.split("-")[0]), int(args.seeds.split("-")[1]) + 1)) if "-" in args.seeds
         else [int(s) for s in args.seeds.split(",")])
noisy = set(args.sensors.split(",")) - {""}
if not noisy <= {"radius", "pressure", "current"}:
    raise SystemExit(f"--sensors {args.sensors!r}: name radius, pressure and/or current")
tag = (("quick-" if args.quick else "") + f"tube{args.tube_seed}-n{args.branches}"
       + ("" if noisy == {"radius", "pressure", "current"} else "-noisy-" + "-".join(sorted(noisy)))
       + ("-exact" if args.exact else ""))
js, png = outputs(args.out, [f"coverage_joint-{tag}.json", f"coverage_joint-{tag}.png"], args.force)

true = perturbed_tube(jax.random.key(args.tube_seed + 1_000_003), 0.10)
rig = VirtualRig(tube=true)
rig = eqx.tree_at(lambda r: [getattr(r, f"{nm}_sensor") for nm in ("radius", "pressure", "current") if nm not in noisy],
                  rig, [Sensor(0.0, 0.0, getattr(rig, f"{nm}_sensor").resolution)
                        for nm in ("radius", "pressure", "current") if nm not in noisy])
# the truth as a model of --branches branches sees it: the 0.67 ms branch folded into η0, the
# others merged into the nearest of the fitted model's time constants — the true branches the
# order loop's ladder adds first (`_BRANCH_LADDER`: 4.4 s, 0.21 s, 4.2 s, 0.67 ms), so with two
# the 4.2 s and 4.4 s branches add up
keep = np.sort(np.asarray(_BRANCH_LADDER[: args.branches]))
guess = _with_branches(true.params, np.asarray(true.params.k)[keep], np.asarray(true.params.eta)[keep])
red = reduced_truth(true.params, guess)
ref = dataclasses.replace(_with_branches(true.params, red["k"], red["eta"]), eta0=red["eta0"])
ref_d = params_to_dict(ref)
if args.exact:  # the fitted model is then exactly the rig's: no 0.67 ms branch, no merged pair
    true = Tube(ref, true.geometry)
    rig = rig.with_tube(true)
prior = default_start(args.branches)
s = Settings.quick() if args.quick else Settings()
rows, t_all = [], time.perf_counter()
for i, seed in enumerate(seeds):
    t0 = time.perf_counter()
    recs = [r.record for r in run_campaigns(rig, ["theta1", "theta2"], seed, quick=args.quick)]
    fit = fit_stage("joint", recs, Tube(ref, true.geometry), max_steps=args.steps, coordinates="auto",
                    jacobian=s.jacobian, prior=prior)
    est = params_to_dict(fit.params)
    std = dict(fit.summary()["relative_std_error"])
    std.update(_yeoh_relative_std(fit))
    row = {"seed": seed, "loss": fit.loss, "iterations": fit.iterations, "seconds": time.perf_counter() - t0,
           "undetermined": fit.unidentifiable, "pressure_offsets": fit.pressure_offsets,
           "parameters": {}}
    for k in ("C1", "C2", "C3", "K1", "eps_r", "rho_s", "rho_p", "eta0"):
        row["parameters"][k] = {"estimate": est[k], "truth": ref_d[k], "relative_error": est[k] / ref_d[k] - 1,
                                "relative_std_error": std.get(k)}
    for name in ("k", "eta"):
        for j in range(args.branches):
            lab = f"{name}{j + 1}"
            row["parameters"][lab] = {"estimate": est[name][j], "truth": ref_d[name][j],
                                      "relative_error": est[name][j] / ref_d[name][j] - 1,
                                      "relative_std_error": std.get(lab)}
    rows.append(row)
    zs = {k: p["relative_error"] / p["relative_std_error"] for k, p in row["parameters"].items()
          if p["relative_std_error"] and p["relative_std_error"] < 0.1}
    worst = max(zs, key=lambda k: abs(zs[k]))
    print(f"seed {seed} ({i + 1}/{len(seeds)}): loss {fit.loss:.6g} in {fit.iterations} iterations, "
          f"{row['seconds']:.0f} s; largest |z| {worst} {zs[worst]:+.2f}", flush=True)

names = [k for k in rows[0]["parameters"]
         if all(r["parameters"][k]["relative_std_error"] and r["parameters"][k]["relative_std_error"] < 0.1
                for r in rows)]
summary = {}
print(f"\n{'param':6s} {'bias':>9s} {'scatter':>9s} {'GN std':>9s} {'scatter/GN':>10s} {'rms z':>6s} {'max|z|':>6s}")
for k in names:
    err = np.array([r["parameters"][k]["relative_error"] for r in rows])
    sd = np.array([r["parameters"][k]["relative_std_error"] for r in rows])
    z = err / sd
    scatter = float(err.std(ddof=1)) if len(rows) > 1 else float("nan")
    summary[k] = {"bias": float(err.mean()), "scatter": scatter, "gauss_newton_std": float(sd.mean()),
                  "scatter_over_std": scatter / float(sd.mean()), "rms_z": float(np.sqrt(np.mean(z ** 2))),
                  "max_abs_z": float(np.abs(z).max()), "z": z.tolist()}
    print(f"{k:6s} {100 * err.mean():+8.4f}% {100 * scatter:8.4f}% {100 * sd.mean():8.4f}% "
          f"{summary[k]['scatter_over_std']:10.2f} {summary[k]['rms_z']:6.2f} {summary[k]['max_abs_z']:6.2f}")
allz = np.concatenate([summary[k]["z"] for k in names])
n_in = int(np.sum(np.abs(allz) <= 3))
print(f"all {allz.size} determined estimates: rms z {np.sqrt(np.mean(allz ** 2)):.2f}, {n_in} within 3 σ; "
      f"{time.perf_counter() - t_all:.0f} s")
with open(js, "w") as f:
    json.dump({"tube_seed": args.tube_seed, "quick": args.quick, "branches": args.branches, "steps": args.steps,
               "reference": ref_d, "fits": rows, "summary": summary,
               "rms_z": float(np.sqrt(np.mean(allz ** 2))), "within_3_sigma": n_in, "estimates": int(allz.size),
               "seconds": time.perf_counter() - t_all}, f, indent=2)

import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

fig, ax = plt.subplots(figsize=(1.0 + 0.8 * len(names), 3.6))
for j, k in enumerate(names):
    z = np.asarray(summary[k]["z"])
    ax.plot(j + np.linspace(-0.25, 0.25, z.size), z, "o", ms=4, color="C0")
ax.axhspan(-3, 3, color="0.9", zorder=0)
ax.axhline(0, color="0.5", lw=0.8)
ax.set_xticks(range(len(names)), names)
ax.set_ylabel("error / reported std. error")
ax.set_title(f"joint refinement, {len(rows)} noise seeds, tube {args.tube_seed}, n = {args.branches}"
             + (" (quick)" if args.quick else ""))
fig.tight_layout()
fig.savefig(png, dpi=120)
print(f"wrote {js}, {png}")
