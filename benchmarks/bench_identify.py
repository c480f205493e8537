"""Θ2 identification: jaxdea (replay with the rig's RODAS4, forward-mode Jacobian —
exact, and through the integrator's frozen-Jacobian tangent — MINPACK LM) against scipy
(`least_squares`, finite-difference Jacobian, `solve_ivp` LSODA on a NumPy vector field),
same records, same start, side by side.

    python benchmarks/bench_identify.py [--duration 3]

Both minimise the same objective: the noise-weighted residuals plus jaxdea's weak prior
(one e-fold around the start; without it MINPACK's LM ran the unobservable fast branch
off to exp(365) from this start). The true tube has two creep branches (Table 1's 0.21 s
and 0.67 ms ones, every parameter drawn within ±10 %); the records are noise-free 4 kV and 5 kV steps on the blocked
syringe. Prints wall time, final loss, parameter errors and the ratio of wall times to
reach the loss the slower one ends at — for a first fit (compilation included) and for
a second fit of records of the same shapes ("warm": the compiled objective and Jacobian
are reused, everything else recomputed; timed on the same records, so the iterations
match).
"""

import argparse
import dataclasses
import os
import platform
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import scipy.optimize
from numpy_model import vector_field
from scipy.integrate import solve_ivp

import jaxdea
from jaxdea._campaigns import Condition, perturbed_tube, run_condition
from jaxdea._identify import STAGE_PARAMS, Layout, fit_stage
from jaxdea._rig import VirtualRig


def scipy_residuals(records, layout, base, sigma=1e-6):
    geo = base.geometry
    r0 = float(geo.r0)

    def res(theta):
        params = layout.from_theta(jnp.asarray(theta), base.params)
        field = vector_field(params, geo)
        tube = jaxdea.Tube(params, geo)
        sc = np.asarray(tube.state_scale())
        out = []
        for rec in records:
            t, P, u = rec.time, rec.pressure, rec.voltage

            def f(tt, z, uk):
                return field(z * sc, np.interp(tt, t, P), uk) / sc

            x0 = np.asarray(jaxdea.equilibrium(tube, float(P[0]), float(u[0])))
            jumps = np.flatnonzero(np.diff(u) != 0) + 1  # zero-order hold: integrate between jumps
            edges = [0, *jumps.tolist(), len(t) - 1]
            z = x0 / sc
            R = [x0[0] + r0]
            for a, b in zip(edges[:-1], edges[1:]):
                sol = solve_ivp(f, (t[a], t[b]), z, method="LSODA", t_eval=t[a + 1:b + 1], rtol=1e-8, atol=1e-8,
                                args=(u[a],))
                z = sol.y[:, -1]
                R.extend(sol.y[0] * sc[0] + r0)
            out.append((np.asarray(R) - rec.radius) / sigma)
        return np.concatenate(out)

    return res


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=3.0)
    args = ap.parse_args()
    sys.stdout.reconfigure(line_buffering=True)  # progress shows when the output goes to a file
    print(f"machine: {platform.machine()}, {os.cpu_count()} CPUs; jax {jax.__version__}")
    base = jaxdea.Tube(dataclasses.replace(jaxdea.TubeParams(), k=jnp.array([610.0, 1760.0]),
                                           eta=jnp.array([130.0, 1.18])))
    true = perturbed_tube(jax.random.key(11), 0.1, base)
    rig = VirtualRig(tube=true).noiseless()
    recs = [run_condition(rig, Condition(f"theta2-{kv:g}kV", "theta2", float("nan"), kv * 1e3, args.duration,
                                         blocked=True), jax.random.key(0)).record for kv in (4.0, 5.0)]
    p = true.params
    start = jaxdea.Tube(dataclasses.replace(p, eta0=p.eta0 * 1.2, eps_r=p.eps_r * 0.9, k=p.k * jnp.array([1.1, 0.9]),
                                            eta=p.eta * jnp.array([0.9, 1.1])), true.geometry)
    layout = Layout(STAGE_PARAMS["theta2"], 2)
    truth = np.asarray(layout.to_theta(p))

    fits, times = {}, {}
    for jac in ("exact", "frozen"):
        t = time.perf_counter()
        fits[jac] = fit_stage("theta2", recs, start, optimizer="lm", max_steps=60, jacobian=jac)  # weak log prior
        times[jac] = time.perf_counter() - t
        print(f"jaxdea, {jac} Jacobian: {times[jac]:.1f} s incl. compilation, loss {fits[jac].loss:.4e}")
    # a second fit of records of the same shapes reuses the compiled objective and
    # Jacobian (what a lab fitting many records of one protocol pays per fit); measured on
    # the same records so that the iterations are the same: nothing but compiled code is
    # reused, every residual and Jacobian is recomputed
    for jac in ("exact", "frozen"):
        t = time.perf_counter()
        fits[jac + " warm"] = fit_stage("theta2", recs, start, optimizer="lm", max_steps=60, jacobian=jac)
        times[jac + " warm"] = time.perf_counter() - t
        print(f"jaxdea, {jac} Jacobian, warm: {times[jac + ' warm']:.1f} s; now scipy (several minutes)")
    fit, t_jax = fits["exact"], times["exact"]
    err_jax = np.exp(fit.theta - truth) - 1

    res = scipy_residuals(recs, layout, start)
    theta0 = np.asarray(layout.to_theta(start.params))
    hist = []

    def fun(th):  # the same weak prior as jaxdea's (one e-fold around the start)
        r = np.concatenate([res(th), th - theta0])
        hist.append((time.perf_counter() - t0, float(r @ r)))
        return r

    t0 = time.perf_counter()
    out = scipy.optimize.least_squares(fun, np.asarray(layout.to_theta(start.params)), jac="2-point", method="lm",
                                       x_scale="jac", xtol=1e-12, ftol=1e-12, gtol=1e-12, max_nfev=2000)
    t_sp = time.perf_counter() - t0
    err_sp = np.exp(out.x - truth) - 1
    loss_sp = 2 * out.cost
    print(f"jaxdea (exact Jacobian, MINPACK LM): {t_jax:.1f} s incl. compilation, loss {fit.loss:.3e}, "
          f"max |relative parameter error| {np.max(np.abs(err_jax)):.2e}")
    print(f"scipy (FD Jacobian, LSODA rtol 1e-8):  {t_sp:.1f} s, {out.nfev} solves, loss {loss_sp:.3e}, "
          f"max |relative parameter error| {np.max(np.abs(err_sp)):.2e}")
    for lab, a, b in zip(layout.labels, err_jax, err_sp):
        print(f"  {lab:6s}: jaxdea {a:+.2e}, scipy {b:+.2e}")
    for jac in ("exact", "frozen", "exact warm", "frozen warm"):
        f_, t_ = fits[jac], times[jac]
        e_ = np.exp(f_.theta - truth) - 1
        target = max(f_.loss, loss_sp) * 1.0001
        t_sp_reach = next((tt for tt, l in hist if l <= target), t_sp)
        print(f"{jac} Jacobian: {t_:.1f} s{'' if 'warm' in jac else ' incl. compilation'}, loss "
              f"{f_.loss:.3e}, eps_r {e_[-1]:+.2e}; "
              f"time to reach loss {target:.3e}: jaxdea {t_:.1f} s (whole fit), scipy {t_sp_reach:.1f} s -> "
              f"RATIO {t_sp_reach / t_:.2f}x (target >= 50x)")


if __name__ == "__main__":
    main()
