"""The paper's Fig. 10: IDA-PBC (C_Q = 2.9973e-7 F, δ = 9.3064e4 Ω) from the 1.85 cm
pre-stretch to 1.88 cm and 1.95 cm along 0.3 s references, continuous time, with the
shaped energy H_d and the certificate at both targets. Writes fig10.csv/.png/.json.

    python experiments/fig10_idapbc.py [--out DIR] [--force]
"""

import json

from _common import outputs, parser, plot_runs, save_runs_csv

import jaxdea
from jaxdea import IDAPBC, SmoothStep, simulate_closed_loop, step_metrics

args = parser(__doc__).parse_args()
csv, png, js = outputs(args.out, ["fig10.csv", "fig10.png", "fig10.json"], args.force)
tube = jaxdea.Tube()
P = float(jaxdea.prestretch_pressure(tube, 0.0185))
runs, report = {}, {}
for target in (0.0188, 0.0195):
    ctl = IDAPBC(tube, SmoothStep(0.0185, target, 0.0, 0.3), P)
    run = simulate_closed_loop(tube, ctl, P, 3.0)
    name = f"{target * 100:.2f}cm"
    runs[name] = run
    m = step_metrics(run)
    report[name] = {"metrics": m, "certificate": IDAPBC(tube, target, P).certificate(),
                    "error_at_1s_m": float(run.radius[1000] - target), "error_at_3s_m": float(run.radius[-1] - target)}
    print(f"{name}: rise {m['rise_time_s']:.3f} s, error at 1 s {report[name]['error_at_1s_m'] * 1e6:.1f} µm, at 3 s "
          f"{report[name]['error_at_3s_m'] * 1e6:.1f} µm (creep residue), peak {m['peak_voltage_V'] / 1e3:.3f} kV, "
          f"certificate strict minimum: {report[name]['certificate']['strict_minimum']}")
save_runs_csv(csv, runs)
plot_runs(png, runs, "IDA-PBC, paper gains, 0.3 s references (cf. Fig. 10)", energy=True)
with open(js, "w") as f:
    json.dump({"pressure_Pa": P, "runs": report}, f, indent=2)
print(f"wrote {csv}, {png}, {js}")
