"""The best error any quasi-static campaign within the rig's limits could give K1 and C3.

Every sample of a quasi-static campaign is an equilibrium $r(P, u; \\theta)$ of a point
$(P, u)$ of the feasible set: the pressure in 0 … `pressure_fraction` of the limit
point's, the voltage within the field limit, the pull-in margin and the amplifier.
Measured with the laser's noise $\\sigma_r$, a sample there carries the information
$g g^T / \\sigma_r^2$, $g = \\partial r / \\partial \\theta$ in the fit's coordinates (log K1,
log Cα, log Cβ, log Cγ, log εr; the other parameters do not move an equilibrium, and ρ
only through $R_p/(R_s + R_p) \\approx 1$). A campaign of N samples is then
$N \\sum_i w_i g_i g_i^T / \\sigma_r^2$ with weights $w_i \\ge 0$, $\\sum w_i = 1$ over the points it
visits. Elfving's theorem gives the smallest variance of $c^T \\theta$ over every such
design by a linear program: $\\min \\mathrm{var} = \\sigma_r^2 / (N h^2)$, with $h$ the largest
number such that $h c$ lies in the convex hull of the $\\pm g_i$.

What the bound leaves out only makes it lower (more optimistic) than any real campaign:
the pressure is taken as known exactly (the identification fits it as a nuisance), the
creep and electrical parameters as known, and every sample as fully informative (no
settling). So a target below the bound cannot be reached by any quasi-static campaign of
that length; one above it may or may not be.

    python experiments/design_bound.py [--duration 140] [--grid 161] [--out DIR]

Writes design_bound.json and design_bound.png into --out.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import scipy.optimize

sys.path.insert(0, os.path.dirname(__file__))
from _common import outputs  # noqa: E402

import jaxdea  # noqa: E402
from jaxdea._design import DesignLimits, limit_point  # noqa: E402
from jaxdea._params import abc_to_yeoh, yeoh_to_abc  # noqa: E402
from jaxdea._statics import equilibrium, pull_in  # noqa: E402
from jaxdea.constants import MMHG  # noqa: E402

ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
ap.add_argument("--duration", type=float, default=140.0, help="the campaign's length [s] (default: the paper's "
                "Θ1 + Θ2, 120 s + 2 × 10 s)")
ap.add_argument("--rate", type=float, default=1000.0, help="the laser's sample rate [Hz]")
ap.add_argument("--sigma", type=float, default=1e-6, help="the laser's noise [m]")
ap.add_argument("--grid", type=int, default=161, help="points along the pressure (and as many voltage levels)")
ap.add_argument("--out", default=".", help="folder of design_bound.json and design_bound.png")
ap.add_argument("--force", action="store_true", help="overwrite earlier outputs")
args = ap.parse_args()
js, png = outputs(args.out, ["design_bound.json", "design_bound.png"], args.force)
t0 = time.perf_counter()

tube = jaxdea.Tube()
p0 = tube.params
limits = DesignLimits()
_, P_lim = limit_point(tube)
P_max = limits.pressure_fraction * P_lim
LABELS = ("K1", "Ca", "Cb", "Cg", "eps_r")
Ca0, Cb0, Cg0 = yeoh_to_abc(p0.C1, p0.C2, p0.C3)


def radius(theta, P, u):
    """The equilibrium radius at (P, u) of the tube at the log-coordinate offsets θ."""
    e = jnp.exp(theta)
    C1, C2, C3 = abc_to_yeoh(Ca0 * e[1], Cb0 * e[2], Cg0 * e[3])
    params = dataclasses.replace(p0, K1=p0.K1 * e[0], C1=C1, C2=C2, C3=C3, eps_r=p0.eps_r * e[4])
    return equilibrium(jaxdea.Tube(params, tube.geometry), P, u, check=False)[0]


# the feasible set: at each pressure, voltages up to the tightest of the limits
P = np.linspace(0.0, P_max, args.grid)
u_pull = np.asarray(jax.jit(jax.vmap(lambda p: pull_in(tube, p).voltage))(jnp.asarray(P)))
frac = np.linspace(0.0, 1.0, args.grid)


def field(P, u):
    return u / tube.kinematics(radius(jnp.zeros(5), P, u)).ha


u_cap = np.minimum(limits.pull_in_margin * u_pull, limits.max_voltage)
# the field grows with u at every pressure: bisect the largest u within max_field
lo, hi = np.zeros_like(P), u_cap.copy()
field_v = jax.jit(jax.vmap(field))
for _ in range(40):
    mid = 0.5 * (lo + hi)
    ok = np.asarray(field_v(jnp.asarray(P), jnp.asarray(mid))) <= limits.max_field
    lo, hi = np.where(ok, mid, lo), np.where(ok, hi, mid)
u_top = np.where(np.asarray(field_v(jnp.asarray(P), jnp.asarray(u_cap))) <= limits.max_field, u_cap, lo)
PP, UU = np.meshgrid(P, frac)
UU = UU * u_top[None, :]
pts_P, pts_u = PP.ravel(), UU.ravel()
G = np.asarray(jax.jit(jax.vmap(jax.grad(radius), in_axes=(None, 0, 0)))(jnp.zeros(5), jnp.asarray(pts_P),
                                                                          jnp.asarray(pts_u)))
good = np.all(np.isfinite(G), axis=1)
G, pts_P, pts_u = G[good], pts_P[good], pts_u[good]
N = args.duration * args.rate


def elfving(c):
    """The c-optimal design over the points: (its smallest variance of cᵀθ, the weights)."""
    m = G.shape[0]
    # variables [a (m), b (m), h]: max h s.t. Gᵀ(a - b) = h c, Σ(a + b) = 1, a, b ≥ 0
    A_eq = np.zeros((G.shape[1] + 1, 2 * m + 1))
    A_eq[:-1, :m], A_eq[:-1, m:2 * m], A_eq[:-1, -1] = G.T, -G.T, -c
    A_eq[-1, :2 * m] = 1.0
    b_eq = np.zeros(G.shape[1] + 1)
    b_eq[-1] = 1.0
    scale = np.max(np.abs(G))  # in units of the largest sensitivity, for the solver
    A_eq[:-1] /= scale
    res = scipy.optimize.linprog(np.r_[np.zeros(2 * m), -1.0], A_eq=A_eq, b_eq=b_eq,
                                 bounds=[(0, None)] * (2 * m) + [(0, None)], method="highs")
    if res.status != 0:
        raise SystemExit(f"the linear program failed: {res.message}")
    h = res.x[-1] / scale
    return args.sigma ** 2 / (N * h ** 2), res.x[:m] + res.x[m:2 * m]


targets = {"K1": np.eye(5)[0], "C3": 2.0 * np.eye(5)[1]}  # log C3 = 2 log Cα
out = {"duration_s": args.duration, "samples": N, "sigma_radius_m": args.sigma, "points": int(G.shape[0]),
       "pressure_max_mmHg": P_max / MMHG, "limits": {"max_field_V_per_um": limits.max_field / 1e6,
                                                    "pull_in_margin": limits.pull_in_margin,
                                                    "pressure_fraction": limits.pressure_fraction},
       "bound_relative_std": {}, "support": {}}
for name, c in targets.items():
    var, w = elfving(c)
    out["bound_relative_std"][name] = float(np.sqrt(var))
    keep = np.argsort(w)[::-1][:8]
    out["support"][name] = [{"pressure_mmHg": float(pts_P[i] / MMHG), "voltage_V": float(pts_u[i]),
                             "weight": float(w[i])} for i in keep if w[i] > 1e-6]
    print(f"{name}: the relative error of any quasi-static campaign of {args.duration:g} s is at least "
          f"{100 * np.sqrt(var):.3g} %; the optimal design's points:")
    for s in out["support"][name]:
        print(f"    {s['pressure_mmHg']:7.2f} mmHg, {s['voltage_V']:7.0f} V: weight {s['weight']:.3f}")
out["seconds"] = time.perf_counter() - t0
with open(js, "w") as f:
    json.dump(out, f, indent=2)

import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

fig, ax = plt.subplots(figsize=(7, 4.2))
sens = np.abs(G[:, 0]) * 1e6
sc = ax.scatter(pts_P / MMHG, pts_u / 1e3, c=np.log10(np.maximum(sens, 1e-6)), s=6, cmap="viridis")
fig.colorbar(sc, ax=ax, label="log10 |∂r/∂log K1| [µm]")
for name, mk in (("K1", "o"), ("C3", "s")):
    s = out["support"][name]
    ax.scatter([q["pressure_mmHg"] for q in s], [q["voltage_V"] / 1e3 for q in s],
               s=[40 + 400 * q["weight"] for q in s], facecolors="none", edgecolors="C3" if name == "K1" else "C1",
               marker=mk, label=f"{name}-optimal points: ≥ {100 * out['bound_relative_std'][name]:.3g} %")
ax.plot(P / MMHG, u_top / 1e3, "k-", lw=1, label="the feasible set's top (field, pull-in margin)")
ax.set_xlabel("pressure [mmHg]")
ax.set_ylabel("voltage [kV]")
ax.set_title(f"best quasi-static campaign of {args.duration:g} s at {args.rate:g} Hz, Table 1 tube")
ax.legend(fontsize=8, loc="upper right")
fig.tight_layout()
fig.savefig(png, dpi=130)
print(f"wrote {js} and {png} ({out['seconds']:.0f} s)")
