"""The validation campaign on the virtual rig (the conditions of the paper's Table 2):
(P, u) = (120, 4), (100, 5), (100, 4), (80, 5), (80, 4) mmHg/kV, blocked syringe,
20 ms steps. Writes one record per condition, campaign_validation.json and .png.

    python experiments/campaign_validation.py [--out DIR] [--seed N] [--force]
"""

import json

from _common import outputs, parser

import jaxdea
from jaxdea._campaigns import conditions, run_campaigns
from jaxdea._plot import _plt
from jaxdea._rig import VirtualRig

args = parser(__doc__).parse_args()
names = [c.name + ".csv" for c in conditions("validation")]
js, png, *csvs = outputs(args.out, ["campaign_validation.json", "campaign_validation.png", *names], args.force)
results = run_campaigns(VirtualRig(), ["validation"], args.seed, tube_name="Table 1")
plt = _plt()
fig, axes = plt.subplots(2, 1, figsize=(7, 6), sharex=True)
summary = {}
for res, csv in zip(results, csvs):
    jaxdea.write_record(csv, res.record, overwrite=args.force)
    rec, name = res.record, res.condition.name
    axes[0].plot(rec.time, rec.radius * 100, label=name)
    axes[1].plot(rec.time, rec.current * 1e3, label=name)
    summary[name] = {k: res.summary[k] for k in ("C_nF", "Rs_kOhm", "pressure_mmHg", "radius_cm")}
    print(f"{name}: R {res.summary['radius_cm'][0]:.4f}-{res.summary['radius_cm'][1]:.4f} cm")
axes[0].set_ylabel("radius R [cm]")
axes[1].set_ylabel("current i [mA]")
axes[1].set_xlabel("time t [s]")
axes[0].set_title("validation conditions (paper Table 2)")
for a in axes:
    a.grid(alpha=0.3)
axes[0].legend(fontsize=7)
fig.tight_layout()
fig.savefig(png, dpi=120)
with open(js, "w") as f:
    json.dump({"runs": summary, "seed": args.seed}, f, indent=2)
print(f"wrote {js}, {png} and the records")
