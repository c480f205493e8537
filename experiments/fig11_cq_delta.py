"""The paper's Fig. 11: the effect of C_Q and δ on the IDA-PBC response to 1.95 cm.
Each is scaled by 1/3, 1, 3, 10 around the paper's tuned values, the other held.
Writes fig11.csv/.png/.json with rise time and peak voltage per run.

    python experiments/fig11_cq_delta.py [--out DIR] [--force]
"""

import json

from _common import outputs, parser, plot_runs, save_runs_csv

import jaxdea
from jaxdea import IDAPBC, SmoothStep, simulate_closed_loop, step_metrics
from jaxdea.constants import PAPER_CQ, PAPER_DELTA

args = parser(__doc__).parse_args()
csv, png, js = outputs(args.out, ["fig11.csv", "fig11.png", "fig11.json"], args.force)
tube = jaxdea.Tube()
P = float(jaxdea.prestretch_pressure(tube, 0.0185))
runs, report = {}, {}
for which in ("C_Q", "delta"):
    for f in (1 / 3, 1.0, 3.0, 10.0):
        cq, d = (PAPER_CQ * f, PAPER_DELTA) if which == "C_Q" else (PAPER_CQ, PAPER_DELTA * f)
        run = simulate_closed_loop(tube, IDAPBC(tube, SmoothStep(0.0185, 0.0195, 0.0, 0.3), P, C_Q=cq, delta=d), P, 3.0)
        name = f"{which}x{f:.3g}"
        runs[name] = run
        m = step_metrics(run)
        report[name] = {"C_Q": cq, "delta": d, **m}
        print(f"{name:12s}: rise {m['rise_time_s']:.3f} s, peak voltage {m['peak_voltage_V'] / 1e3:.3f} kV, "
              f"overshoot {m['overshoot_percent']:.2f} %")
save_runs_csv(csv, runs)
plot_runs(png, runs, "IDA-PBC to 1.95 cm: C_Q and δ scaled (cf. Fig. 11)")
with open(js, "w") as f:
    json.dump({"pressure_Pa": P, "runs": report}, f, indent=2)
print(f"wrote {csv}, {png}, {js}")
