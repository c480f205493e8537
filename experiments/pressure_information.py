"""How much of a campaign's error in K1 and C3 is the pressure's: the predicted errors
with the rig's pressure sensor and with one 10, 100 and 1000 times less noisy.

The Fisher information of the joint fit (`fisher_information`, every parameter and the
pressure nuisances estimated) of the paper's campaigns and of the design's starting
layout for a budget (`design_layout`), at the Table 1 tube on the virtual rig. Where the
errors stop falling as the pressure noise does, what is left is the other parameters'
share (creep, electrical) and the inputs', which a better pressure sensor cannot remove.

    python experiments/pressure_information.py [--budget 140] [--out DIR] [--force]

Writes pressure_information.json into --out.
"""

import dataclasses
import json
import time

from _common import outputs, parser

from jaxdea._design import Sensors, design_layout, fisher_information, paper_campaign
from jaxdea._rig import VirtualRig

ap = parser(__doc__)
ap.add_argument("--budget", type=float, default=140.0, help="the design layout's length [s]")
args = ap.parse_args()
(js,) = outputs(args.out, ["pressure_information.json"], args.force)

rig = VirtualRig()
tube = rig.tube
base = Sensors.of_rig(rig)
out = {"pressure_noise_Pa": float(base.pressure), "campaigns": {}}
for label, campaign in (("paper", paper_campaign(tube)), (f"layout {args.budget:g} s",
                                                           design_layout(args.budget, tube))):
    rows = []
    for factor in (1, 10, 100, 1000):
        t0 = time.perf_counter()
        sensors = dataclasses.replace(base, pressure=base.pressure / factor)
        s = fisher_information(tube, campaign, rig=rig, sensors=sensors).relative_std()
        rows.append({"pressure_noise_Pa": float(base.pressure) / factor, **{k: s[k] for k in ("K1", "C1", "C2", "C3")}})
        print(f"{label}: pressure noise {float(base.pressure) / factor:.4g} Pa: K1 {100 * s['K1']:.3g} %, "
              f"C3 {100 * s['C3']:.3g} %, C2 {100 * s['C2']:.3g} % ({time.perf_counter() - t0:.0f} s)", flush=True)
    out["campaigns"][label] = rows
with open(js, "w") as f:
    json.dump(out, f, indent=2)
print(f"wrote {js}")
