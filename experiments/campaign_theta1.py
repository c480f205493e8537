"""The Θ1 campaign on the virtual rig (the paper's Fig. 5a): a slow pressure ramp at
u = 0, radius against pressure, with the static curve of the true tube beside it.
Writes campaign_theta1.csv (the record) and campaign_theta1.png.

    python experiments/campaign_theta1.py [--out DIR] [--seed N] [--force]
"""

import jax
import numpy as np
from _common import outputs, parser

import jaxdea
from jaxdea._campaigns import conditions, run_condition
from jaxdea._plot import _plt
from jaxdea._rig import VirtualRig

args = parser(__doc__).parse_args()
csv, png = outputs(args.out, ["campaign_theta1.csv", "campaign_theta1.png"], args.force)
rig = VirtualRig()
res = run_condition(rig, conditions("theta1")[0], jax.random.key(args.seed), tube_name="Table 1", seed=args.seed)
jaxdea.write_record(csv, res.record, overwrite=args.force)
P = res.record.pressure / jaxdea.units.MMHG
R = res.record.radius * 100
Rs = np.linspace(1.45, float(R.max()) * 1.0005, 200) / 100  # m
P_static = np.asarray(jax.vmap(lambda r: jaxdea.prestretch_pressure(rig.tube, r))(Rs)) / jaxdea.units.MMHG
plt = _plt()
fig, ax = plt.subplots(figsize=(6, 4))
ax.plot(P, R, ".", ms=1, alpha=0.4, label="rig record (100 Hz, noisy)")
ax.plot(P_static, Rs * 100, "k-", lw=1, label="static curve of the true tube")
ax.set_xlabel("pressure P [mmHg]")
ax.set_ylabel("radius R [cm]")
ax.set_title("Θ1: slow pressure ramp, u = 0 (cf. paper Fig. 5a)")
ax.grid(alpha=0.3)
ax.legend()
fig.tight_layout()
fig.savefig(png, dpi=120)
lag = float(np.max(np.abs(np.interp(res.run.true_pressure, P_static * jaxdea.units.MMHG, Rs) - res.run.true_radius)))
print(f"wrote {csv} and {png}; largest lag of the ramp behind the static curve: {lag * 1e6:.1f} µm")
