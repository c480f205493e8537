"""The paper's Fig. 17: the observer-based IDA-PBC loop on the rig with a second tube
(every parameter drawn within ±10 % of Table 1 from --seed), pre-stretched to
R = 1.626 cm, targets +0.2 ... +0.5 mm along 1 s references. The controller and the
Luenberger observer use the nominal (Table 1) model, as on the rig. To explain the
static error the same loops are run with the true state instead of the observer, and
with the observer built on the true tube. Writes fig17.csv/.png/.json.

    python experiments/fig17_observer_rig.py [--out DIR] [--seed N] [--force]
"""

import json

import jax
import numpy as np
from _common import outputs, parser, plot_runs, save_runs_csv

import jaxdea
from jaxdea import IDAPBC, Luenberger, SampledController, SmoothStep, run_on_rig, step_metrics
from jaxdea._campaigns import perturbed_tube
from jaxdea._rig import VirtualRig

args = parser(__doc__).parse_args()
csv, png, js = outputs(args.out, ["fig17.csv", "fig17.png", "fig17.json"], args.force)
model = jaxdea.Tube()
plant = perturbed_tube(jax.random.key(args.seed + 17), 0.10)
R0 = 0.01626
P = float(jaxdea.prestretch_pressure(plant, R0))  # set by the measured radius
rig = VirtualRig(tube=plant)
key = jax.random.key(args.seed)
DUR = 4.0
runs, report = {}, {}
for dR in (0.2e-3, 0.3e-3, 0.4e-3, 0.5e-3):
    R = R0 + dR
    ref = SmoothStep(R0, R, 0.0, 1.0)
    variants = {
        "observer": SampledController(IDAPBC(model, ref, P), Luenberger.design(model, R, P, rig.dt)),
        "true state": SampledController(IDAPBC(model, ref, P), None),
        "observer, true model": SampledController(IDAPBC(plant, ref, P), Luenberger.design(plant, R, P, rig.dt)),
    }
    for vname, ctl in variants.items():
        run = run_on_rig(rig, ctl, P, DUR, key=key)
        m = step_metrics(run)
        name = f"+{dR * 1e3:.1f}mm {vname}"
        report[name] = {**m, "final_error_m": float(np.mean(np.asarray(run.radius[-200:]) - R)),
                        "tripped": bool(np.any(run.tripped))}
        if vname == "observer":
            runs[f"+{dR * 1e3:.1f}mm"] = run
        print(f"{name:28s}: static error {report[name]['final_error_m'] * 1e6:8.1f} µm, "
              f"peak {m['peak_voltage_V'] / 1e3:.3f} kV, stable {m['stable']}")
save_runs_csv(csv, runs)
plot_runs(png, runs, "observer-based IDA-PBC on a second tube, 1 s references (cf. Fig. 17)")
with open(js, "w") as f:
    json.dump({"pressure_Pa": P, "seed": args.seed, "plant": jaxdea._params.params_to_dict(plant.params),
               "runs": report}, f, indent=2)
print(f"wrote {csv}, {png}, {js}")
