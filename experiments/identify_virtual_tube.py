"""Identification end to end on the virtual rig (issue: recovery of a ±10 % tube).

A true tube is drawn within ±10 % of Table 1 (--tube-seed), the Θ1/Θ2/validation
campaigns are run on the rig (noise-free, or with the rig's default noise with --noise,
--seed), and the staged identification of `jaxdea reproduce` runs from
`default_start()` (Table 1 scaled by 1.2/0.8, not the truth): Θ1, Θ2 for n = --orders
creep branches (BIC), ρ, joint refinement. Every parameter is compared with the truth —
η0 and the creep branches with the truth as a model of the fitted order sees it
(`jaxdea._identify.reduced_truth`) — and with its reported standard error (from the
records alone, at the rig's sensor noise). Writes identify_virtual_tube-<tag>.json and
prints the table and the validation RMSE against the true model's on the same records.

    python experiments/identify_virtual_tube.py [--out DIR] [--tube-seed N] [--seed N] [--noise] [--quick]
        [--orders 1,2,3] [--joint-steps N] [--force]
"""

import json
import time

import jax
import numpy as np
from _common import outputs, parser

from jaxdea._campaigns import perturbed_tube, run_campaigns
from jaxdea._identify import validation_rmse
from jaxdea._reproduce import Settings, _identification
from jaxdea._rig import VirtualRig

ap = parser(__doc__)
ap.add_argument("--noise", action="store_true", help="the rig's default sensor noise (default: noise-free)")
ap.add_argument("--quick", action="store_true", help="the quick campaigns (20 s ramp, 3 s steps)")
ap.add_argument("--tube-seed", type=int, default=0, help="seed of the ±10 %% true tube")
ap.add_argument("--orders", default="1,2,3", help="numbers of creep branches to try (BIC chooses)")
ap.add_argument("--joint-steps", type=int, default=None, help="the joint refinement's step budget (default: "
                                                              "reproduce's)")
args = ap.parse_args()
tag = ("noisy" if args.noise else "noisefree") + ("-quick" if args.quick else "") + f"-tube{args.tube_seed}"
(js,) = outputs(args.out, [f"identify_virtual_tube-{tag}.json"], args.force)
true = perturbed_tube(jax.random.key(args.tube_seed + 1_000_003), 0.10)
rig = VirtualRig(tube=true)
if not args.noise:
    rig = rig.noiseless()
settings = Settings(quick_campaigns=args.quick, orders=tuple(int(n) for n in args.orders.split(",")),
                    joint_steps=args.joint_steps
                    or (Settings.quick().joint_steps if args.quick else Settings().joint_steps))
t0 = time.perf_counter()
recs = [r.record for r in run_campaigns(rig, ["theta1", "theta2", "validation"], args.seed, quick=args.quick)]
val_recs = [r for r in recs if r.metadata["campaign"].startswith("validation")]
tube, idn = _identification(recs, true.params, settings, lambda m: print("  ", m, flush=True))
rows = validation_rmse(tube, val_recs)
rows_true = validation_rmse(true, val_recs)
print(f"{'param':7s} {'truth':>12s} {'estimate':>12s} {'error':>10s} {'std. err.':>10s} {'err/std':>8s}  determined")
for k, p in idn["parameters"].items():
    rel, sd = p["relative_error"], p["relative_std_error"]
    z = rel / sd if rel is not None and sd else float("nan")
    print(f"{k:7s} {p['truth']:12.6g} {p['estimate']:12.6g} {100 * rel if rel is not None else float('nan'):+9.4f}% "
          f"{100 * sd if sd is not None else float('nan'):9.4f}% {z:+8.2f}  {p['determined']}  {p.get('note', '')}")
print("not determined:", ", ".join(idn["undetermined"]))
det = [k for k, p in idn["parameters"].items() if p["determined"]]
worst = max(det, key=lambda k: abs(idn["parameters"][k]["relative_error"]))
worst_z = max(det,
              key=lambda k: abs(idn["parameters"][k]["relative_error"] / idn["parameters"][k]["relative_std_error"]))
print(f"determined: largest error {worst} {100 * idn['parameters'][worst]['relative_error']:+.4f} %, largest "
      f"|error|/std {worst_z} "
      f"{idn['parameters'][worst_z]['relative_error'] / idn['parameters'][worst_z]['relative_std_error']:+.2f}")
for a, b in zip(rows, rows_true):
    print(f"validation {a['record']}: RMSE radius {a['rmse_radius_m'] * 1e6:.3f} µm (true model: "
          f"{b['rmse_radius_m'] * 1e6:.3f} µm)")
with open(js, "w") as f:
    json.dump({"tube_seed": args.tube_seed, "seed": args.seed, "noise": args.noise, "quick": args.quick,
               "identification": idn,
               "validation_rmse": rows, "validation_rmse_true_model": rows_true,
               "seconds": time.perf_counter() - t0}, f, indent=2, default=lambda x: np.asarray(x).tolist())
print(f"wrote {js} in {time.perf_counter() - t0:.0f} s")
