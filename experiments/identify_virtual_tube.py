"""Identification end to end on the virtual rig (issue: recovery of a ±10 % tube).

A true tube is drawn within ±10 % of Table 1 (--seed), the Θ1/Θ2/validation campaigns
are run on the rig (noise-free, or with the rig's default noise with --noise), and the
staged identification runs from `default_start()` (Table 1 scaled by 1.2/0.8, not the
truth). Writes identify_virtual_tube.json (truth, estimates, relative errors, standard
errors, validation RMSE) and prints the comparison.

    python experiments/identify_virtual_tube.py [--out DIR] [--seed N] [--noise] [--quick] [--force]
"""

import json
import time

import jax
import numpy as np
from _common import outputs, parser

from jaxdea._campaigns import perturbed_tube, run_campaigns
from jaxdea._identify import identify, validation_rmse
from jaxdea._params import params_to_dict
from jaxdea._rig import VirtualRig

ap = parser(__doc__)
ap.add_argument("--noise", action="store_true")
ap.add_argument("--quick", action="store_true")
ap.add_argument("--max-steps", type=int, default=60)
args = ap.parse_args()
tag = ("noisy" if args.noise else "noisefree") + ("-quick" if args.quick else "")
(js,) = outputs(args.out, [f"identify_virtual_tube-{tag}.json"], args.force)
true = perturbed_tube(jax.random.key(args.seed + 1_000_003), 0.10)
rig = VirtualRig(tube=true)
if not args.noise:
    rig = rig.noiseless()
t0 = time.perf_counter()
recs = [r.record for r in run_campaigns(rig, ["theta1", "theta2", "validation"], args.seed, quick=args.quick)]
fit_recs = [r for r in recs if not r.metadata["campaign"].startswith("validation")]
val_recs = [r for r in recs if r.metadata["campaign"].startswith("validation")]
tube, fits = identify(fit_recs, max_steps=args.max_steps, progress=lambda m: print("  ", m, flush=True))
truth, est = params_to_dict(true.params), params_to_dict(tube.params)
rel = {k: (np.asarray(est[k]) / np.asarray(truth[k]) - 1).tolist() for k in truth}
last = fits[-1].summary()
rows = validation_rmse(tube, val_recs)
rows_true = validation_rmse(true, val_recs)
print(f"{'param':8s} {'truth':>14s} {'estimate':>14s} {'rel. error':>12s}")
for k in truth:
    print(f"{k:8s} {str(np.round(truth[k], 6)):>14s} {str(np.round(est[k], 6)):>14s} {str(np.round(rel[k], 5)):>12s}")
print("relative standard errors (joint):", {k: round(v, 5) for k, v in last["relative_std_error"].items()})
print("not determined:", last["unidentifiable"])
for a, b in zip(rows, rows_true):
    print(f"validation {a['record']}: RMSE radius {a['rmse_radius_m'] * 1e6:.3f} µm (true model: "
          f"{b['rmse_radius_m'] * 1e6:.3f} µm)")
with open(js, "w") as f:
    json.dump({"seed": args.seed, "noise": args.noise, "truth": truth, "estimate": est, "relative_error": rel,
               "stages": [f.summary() for f in fits], "validation_rmse": rows, "validation_rmse_true_model": rows_true,
               "seconds": time.perf_counter() - t0}, f, indent=2)
print(f"wrote {js} in {time.perf_counter() - t0:.0f} s")
