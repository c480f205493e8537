"""Beyond the paper: the heartbeat. The Table 1 tube at the aortic root of a
three-element Windkessel, ventricle at 60, 75 and 100 bpm (cardiac output 5.25 L/min),
10 beats each on the rig: the inactive tube, a hand-picked activation (4.5 kV, on
30 ms before systole, off at the end of ejection) and the gradient-optimised one
(heart work saved per joule). Writes heartbeat-<rate>bpm.png/.csv and heartbeat.json.

    python experiments/heartbeat.py [--out DIR] [--force] [--steps 30]
"""

import json

from _common import outputs, parser

from jaxdea._heart import Heart, heartbeat_study, save_heartbeat_csv
from jaxdea._plot import plot_heartbeat
from jaxdea._rig import VirtualRig

ap = parser(__doc__)
ap.add_argument("--steps", type=int, default=30, help="Adam steps per rate (default 30)")
args = ap.parse_args()
rates = (60, 75, 100)
names = [f"heartbeat-{r}bpm.{e}" for r in rates for e in ("png", "csv")] + ["heartbeat.json"]
paths = dict(zip(names, outputs(args.out, names, args.force)))
rig = VirtualRig()
summary = {}
for bpm in rates:
    study = heartbeat_study(rig, heart=Heart(rate=bpm / 60), optimise_steps=args.steps, progress=print)
    plot_heartbeat(paths[f"heartbeat-{bpm}bpm.png"], study, overwrite=args.force)
    save_heartbeat_csv(paths[f"heartbeat-{bpm}bpm.csv"], study, overwrite=args.force)
    s = study["summary"]
    summary[f"{bpm}bpm"] = {k: s[k] for k in ("heart", "activations", "last_beat", "tripped", "peak_field_V_per_m",
                                              "periodic_change_percent", "history")}
    for name, m in s["last_beat"].items():
        print(f"{bpm} bpm {name:12s}: saved {m['heart_work_saved_J'] * 1e3:6.1f} mJ "
              f"({m['heart_work_saved_percent']:.2f} %), "
              f"{m['electrical_energy_J'] * 1e3:5.0f} mJ electrical, {m['work_saved_per_joule']:.3f} J/J, "
              f"displaced {m['displaced_volume_m3'] * 1e6:.2f} mL, systolic {m['systolic_change_percent']:+.2f} %, "
              f"EDP {m['end_diastolic_change_percent']:+.2f} %, early diastolic "
              f"{m['early_diastolic_change_percent']:+.2f} %, "
              f"trip {s['tripped'][name]}")
with open(paths["heartbeat.json"], "w") as f:
    json.dump(summary, f, indent=2)
print(f"wrote {', '.join(paths.values())}")
