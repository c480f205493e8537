"""Static voltage–radius curves and pull-in points of the Table 1 tube at the paper's
pressures (80, 100, 107.4, 120 mmHg): writes static_curves.csv and static_curves.png.

    python experiments/static_curves.py [--out DIR] [--force]
"""

import argparse
import os

import numpy as np

import jaxdea
from jaxdea._plot import _plt

PRESSURES_MMHG = (80.0, 100.0, 107.4, 120.0)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=".")
    ap.add_argument("--force", action="store_true")
    args = ap.parse_args()
    csv = os.path.join(args.out, "static_curves.csv")
    png = os.path.join(args.out, "static_curves.png")
    for path in (csv, png):
        if os.path.exists(path) and not args.force:
            raise SystemExit(f"{path} exists; refusing to overwrite (add --force)")
    tube = jaxdea.Tube()
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 4))
    rows = []
    for mmhg in PRESSURES_MMHG:
        P = mmhg * jaxdea.units.MMHG
        curve = jaxdea.static_curve(tube, P, num=300, radius_max=0.026)
        pi = jaxdea.pull_in(tube, P)
        R, u = np.asarray(curve.radius), np.asarray(curve.voltage)
        ax.plot(u / 1e3, R * 100, label=f"{mmhg:g} mmHg (pull-in {float(pi.voltage) / 1e3:.2f} kV)")
        ax.plot(float(pi.voltage) / 1e3, float(pi.radius) * 100, "kx")
        rows += [(mmhg, Ri, ui) for Ri, ui in zip(R, u)]
        print(f"P = {mmhg:6.1f} mmHg: R(u=0) = {R[0] * 100:.4f} cm, pull-in u = {float(pi.voltage):.1f} V "
              f"at R = {float(pi.radius) * 100:.4f} cm")
    ax.set_xlabel("static voltage u [kV]")
    ax.set_ylabel("radius R [cm]")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(png, dpi=120)
    np.savetxt(csv, np.array(rows), delimiter=",", header="pressure_mmHg,radius_m,voltage_V", comments="")
    print(f"wrote {csv}, {png}")


if __name__ == "__main__":
    main()
