"""The paper's Fig. 13: a PID tuned to be good at 1.88 cm against IDA-PBC, at 1.88 cm
and 1.95 cm, on the virtual rig (1 kHz, ZOH, amplifier 0-10 kV, sensor noise, breakdown
guard). The PID is tuned by a grid search at 1.88 cm (lowest ITAE among the stable runs);
IDA-PBC uses the paper's gains and the Luenberger observer. Writes fig13.csv/.png/.json.

    python experiments/fig13_pid_vs_idapbc.py [--out DIR] [--seed N] [--force]
"""

import itertools
import json

import jax
import numpy as np
from _common import outputs, parser, plot_runs, save_runs_csv

import jaxdea
from jaxdea import IDAPBC, PID, Luenberger, SampledController, SmoothStep, run_on_rig, step_metrics
from jaxdea._rig import VirtualRig

args = parser(__doc__).parse_args()
csv, png, js = outputs(args.out, ["fig13.csv", "fig13.png", "fig13.json"], args.force)
tube = jaxdea.Tube()
P = float(jaxdea.prestretch_pressure(tube, 0.0185))
rig = VirtualRig()
key = jax.random.key(args.seed)
DUR = 2.0


def itae(run):
    t, e = np.asarray(run.ts), np.abs(np.asarray(run.radius) - np.asarray(run.reference))
    return float(np.sum(t * e) * (t[1] - t[0]))


ref = {R: SmoothStep(0.0185, R, 0.0, 0.3) for R in (0.0188, 0.0195)}
grid = []
for kp, kd_ratio in itertools.product((3e6, 1e7, 3e7, 1e8), (0.0, 1e-3, 3e-3)):
    row = {"kp": kp, "ki": 30 * kp, "kd": kd_ratio * kp}
    for R in (0.0188, 0.0195):
        run = run_on_rig(rig, SampledController(PID(kp, 30 * kp, kd_ratio * kp, ref[R]), None), P, DUR, key=key)
        m = step_metrics(run)
        row[f"{R * 100:.2f}cm"] = {"itae": itae(run), **m}
    grid.append(row)
    print(f"PID grid: kp {kp:.0e} kd {kd_ratio * kp:.0e}: " + "; ".join(
        f"{k} ITAE {row[k]['itae']:.2e} {'stable' if row[k]['stable'] else 'UNSTABLE'}" for k in ("1.88cm", "1.95cm")))
lost = [g for g in grid if g["1.88cm"]["stable"] and not g["1.95cm"]["stable"]]
print(f"{len(lost)} of {len(grid)} PID gain sets are stable at 1.88 cm but not at 1.95 cm; "
      f"{sum(g['1.88cm']['stable'] for g in grid)} stable at 1.88 cm, "
      f"{sum(g['1.95cm']['stable'] for g in grid)} at 1.95 cm")
# "tuned to be good at 1.88 cm": the lowest ITAE at 1.88 cm among the stable runs
best = min((g for g in grid if g["1.88cm"]["stable"]), key=lambda g: g["1.88cm"]["itae"])
best = {**best, "itae": best["1.88cm"]["itae"]}
print(f"chosen PID: kp {best['kp']:.3g}, ki {best['ki']:.3g}, kd {best['kd']:.3g}")
runs, report = {}, {"pid_grid": grid, "pid": {k: best[k] for k in ("kp", "ki", "kd")},
                    "stable_at_1.88_lost_at_1.95": [{k: g[k] for k in ("kp", "ki", "kd")} for g in lost]}
for R in (0.0188, 0.0195):
    pid = PID(best["kp"], best["ki"], best["kd"], ref[R])
    obs = Luenberger.design(tube, R, P, rig.dt)
    for name, ctl in ((f"PID {R * 100:.2f}cm", SampledController(pid, None)),
                      (f"IDA-PBC {R * 100:.2f}cm", SampledController(IDAPBC(tube, ref[R], P), obs))):
        run = run_on_rig(rig, ctl, P, DUR, key=key)
        runs[name] = run
        m = step_metrics(run)
        report[name] = {**m, "itae": itae(run), "tripped": bool(np.any(run.tripped))}
        print(f"{name:16s}: ITAE {report[name]['itae']:.3e}, overshoot {m['overshoot_percent']:.2f} %, "
              f"peak {m['peak_voltage_V'] / 1e3:.3f} kV, stable {m['stable']}, breakdown guard "
              f"{report[name]['tripped']}")
save_runs_csv(csv, runs)
plot_runs(png, runs, "PID tuned at 1.88 cm vs IDA-PBC, on the rig (cf. Fig. 13)")
with open(js, "w") as f:
    json.dump({"pressure_Pa": P, "seed": args.seed, **report}, f, indent=2)
print(f"wrote {csv}, {png}, {js}")
