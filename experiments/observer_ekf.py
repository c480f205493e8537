"""Beyond the paper: the nonlinear observer on the section 5 experiment. A second tube
(every parameter within ±10 % of Table 1, from --seed + 17), pre-stretched to
R = 1.626 cm, targets +0.2 ... +0.5 mm along 1 s references, the rig's default noise;
controller and observers on the nominal (Table 1) model. Compares the paper's loop
(linear Luenberger observer), the EKF with a pressure-offset state with and without
creep compensation, and the true state. Writes ekf_observer.csv/.png/.json.

    python experiments/observer_ekf.py [--out DIR] [--seed N] [--force] [--duration 4]
"""

import json

import jax
import numpy as np
from _common import outputs, parser, plot_runs, save_runs_csv

import jaxdea
from jaxdea import IDAPBC, Luenberger, SampledController, SmoothStep, run_on_rig, step_metrics
from jaxdea._campaigns import perturbed_tube
from jaxdea._observe import EKF
from jaxdea._rig import VirtualRig

ap = parser(__doc__)
ap.add_argument("--duration", type=float, default=4.0, help="seconds per run (default 4)")
args = ap.parse_args()
csv, png, js = outputs(args.out, ["ekf_observer.csv", "ekf_observer.png", "ekf_observer.json"], args.force)
model = jaxdea.Tube()
plant = perturbed_tube(jax.random.key(args.seed + 17), 0.10)
R0 = 0.01626
P = float(jaxdea.prestretch_pressure(plant, R0))
rig = VirtualRig(tube=plant)
key = jax.random.key(args.seed)
runs, report = {}, {}
for dR in (0.2e-3, 0.3e-3, 0.4e-3, 0.5e-3):
    R = R0 + dR
    ref = SmoothStep(R0, R, 0.0, 1.0)
    variants = {
        "linear (paper)": SampledController(IDAPBC(model, ref, P), Luenberger.design(model, R, P, rig.dt)),
        "EKF": SampledController(IDAPBC(model, ref, P), EKF.design(model, rig.dt)),
        "EKF + creep compensation": SampledController(IDAPBC(model, ref, P, compensate_creep=True),
                                                      EKF.design(model, rig.dt)),
        "true state": SampledController(IDAPBC(model, ref, P), None),
    }
    for vname, ctl in variants.items():
        run = run_on_rig(rig, ctl, P, args.duration, key=key)
        m = step_metrics(run)
        k = max(2, len(run.ts) // 10)
        name = f"+{dR * 1e3:.1f}mm {vname}"
        report[name] = {**m, "static_error_m": float(np.mean(np.asarray(run.radius[-k:]) - R)),
                        "tripped": bool(np.any(run.tripped))}
        if vname in ("linear (paper)", "EKF + creep compensation"):
            runs[f"+{dR * 1e3:.1f}mm {'linear' if vname.startswith('linear') else 'EKF'}"] = run
        print(f"{name:34s}: static error {report[name]['static_error_m'] * 1e6:8.2f} µm, "
              f"peak {m['peak_voltage_V'] / 1e3:.3f} kV, stable {m['stable']}, trip {report[name]['tripped']}")
ratios = {f"+{d:.1f}mm": abs(report[f"+{d:.1f}mm linear (paper)"]["static_error_m"])
          / max(abs(report[f"+{d:.1f}mm EKF + creep compensation"]["static_error_m"]), 1e-12)
          for d in (0.2, 0.3, 0.4, 0.5)}
print("linear / nonlinear static error:", {k: round(v, 1) for k, v in ratios.items()})
save_runs_csv(csv, runs)
plot_runs(png, runs, "second tube: linear Luenberger vs EKF (pressure offset) + creep compensation")
with open(js, "w") as f:
    json.dump({"pressure_Pa": P, "seed": args.seed, "duration_s": args.duration,
               "plant": jaxdea._params.params_to_dict(plant.params), "runs": report, "ratios": ratios}, f, indent=2)
print(f"wrote {csv}, {png}, {js}")
