"""The Θ2 campaign on the virtual rig (the paper's Fig. 6a): syringe blocked at the
1.85 cm pre-stretch, voltage steps of 20 ms rise to 4 kV and 5 kV; radius, pressure and
current against time, and the ranges of C(r) and R_s(r) beside the paper's Fig. 8.
Writes campaign_theta2.json, one record per step and campaign_theta2.png.

    python experiments/campaign_theta2.py [--out DIR] [--seed N] [--force]
"""

import json

from _common import outputs, parser

import jaxdea
from jaxdea._campaigns import PAPER_FIG8, run_campaigns
from jaxdea._plot import _plt
from jaxdea._rig import VirtualRig

args = parser(__doc__).parse_args()
js, png, *csvs = outputs(args.out, ["campaign_theta2.json", "campaign_theta2.png", "theta2-4kV.csv",
                                    "theta2-5kV.csv"], args.force)
rig = VirtualRig()
results = run_campaigns(rig, ["theta2"], args.seed, tube_name="Table 1")
plt = _plt()
fig, axes = plt.subplots(3, 1, figsize=(7, 7), sharex=True)
summary = {}
for res, csv in zip(results, csvs):
    jaxdea.write_record(csv, res.record, overwrite=args.force)
    rec, name = res.record, res.condition.name
    axes[0].plot(rec.time, rec.radius * 100, label=name)
    axes[1].plot(rec.time, rec.pressure / jaxdea.units.MMHG, label=name)
    axes[2].plot(rec.time, rec.current * 1e3, label=name)
    summary[name] = {k: res.summary[k] for k in ("C_nF", "Rs_kOhm", "pressure_mmHg", "radius_cm")}
    s = res.summary
    print(f"{name}: C {s['C_nF'][0]:.2f}-{s['C_nF'][1]:.2f} nF (paper Fig. 8: 17.3-20.4), "
          f"R_s {s['Rs_kOhm'][0]:.1f}-{s['Rs_kOhm'][1]:.1f} kOhm (paper: 495.5-505.7), "
          f"P {s['pressure_mmHg'][0]:.2f}-{s['pressure_mmHg'][1]:.2f} mmHg")
axes[0].set_ylabel("radius R [cm]")
axes[1].set_ylabel("pressure P [mmHg]")
axes[2].set_ylabel("current i [mA]")
axes[2].set_xlabel("time t [s]")
axes[0].set_title("Θ2: blocked syringe, 20 ms voltage steps (cf. paper Fig. 6a)")
for a in axes:
    a.grid(alpha=0.3)
    a.legend(loc="best")
fig.tight_layout()
fig.savefig(png, dpi=120)
with open(js, "w") as f:
    json.dump({"runs": summary, "paper_fig8": PAPER_FIG8, "seed": args.seed}, f, indent=2)
print(f"wrote {js}, {png} and the records")
