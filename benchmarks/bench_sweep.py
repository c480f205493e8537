"""Robustness sweep throughput: jaxdea's Monte Carlo of closed loops (adaptive RODAS4,
each member its own loop, sharded over the devices) against a scipy loop over the same
IDA-PBC closed loop, side by side, same plants.

    python benchmarks/bench_sweep.py [--samples 10000] [--scipy-samples 20] [--duration 3] [--check 200]

The batch runs on jaxdea's default host devices, one per core (`JAXDEA_CPU_DEVICES=1`
for one).

Prints compile and run time apart, per-loop times, the ratio, and the accuracy at which
they were measured: the largest radius difference to scipy on the scipy members, and the
largest difference of the metrics to the fixed-step (0.5 ms RODAS4) path on `--check`
members.
"""

import argparse
import os
import platform
import time

import jax
import numpy as np
from numpy_model import elements, vector_field
from scipy.integrate import solve_ivp

import jaxdea
from jaxdea import IDAPBC, SmoothStep
from jaxdea._control import _closed_loop
from jaxdea._tuning import (
    SWEEP_PARAMS,
    SWEEP_RTOL,
    Scenario,
    _scale_params,
    _scaled_member,
    _sharded_vmap,
    batch_mode,
    monte_carlo,
)
from jaxdea.constants import PAPER_CQ, PAPER_DELTA


def scipy_loop(plant, model, P_plant, P_ctl, sc, ts, x0):
    """The same loop in NumPy (closed forms), LSODA rtol 1e-9 on scaled states."""
    field, me = vector_field(plant.params, plant.geometry), elements(model.params, model.geometry)
    m, r0 = float(plant.geometry.m), float(plant.geometry.r0)
    sc_ = np.asarray(plant.state_scale())

    def ref(t):
        tau = min(max(t / sc.rise, 0.0), 1.0)
        return sc.prestretch + (sc.target - sc.prestretch) * tau**3 * (10 - 15 * tau + 6 * tau**2)

    def f(t, z):
        x = z * sc_
        r, mom, Q = x[0], x[1], x[-1]
        _, mC, mdC, mRs, mRe, _ = me(r)
        rs = ref(t) - r0
        sdHmr, sC, sdC, _, _, sS = me(rs)
        Qs = sC * np.sqrt(2 * max(sdHmr - sS * P_ctl, 1e-9) / sdC)
        alpha = mdC / (2 * mC**2) * PAPER_CQ * (Q + Qs)
        u = mRs * (-alpha * mom / m - (Q - Qs) / (PAPER_DELTA * PAPER_CQ) + Q / (mRe * mC))
        return field(x, P_plant, u) / sc_

    sol = solve_ivp(f, (ts[0], ts[-1]), np.asarray(x0) / sc_, method="LSODA", t_eval=ts, rtol=1e-9, atol=1e-9)
    if not sol.success:
        raise RuntimeError(sol.message)
    return sol.y[0] * sc_[0] + r0


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--samples", type=int, default=10_000)
    ap.add_argument("--scipy-samples", type=int, default=20)
    ap.add_argument("--duration", type=float, default=3.0)
    ap.add_argument("--check", type=int, default=200, help="members compared with the fixed-step path")
    args = ap.parse_args()
    print(f"machine: {platform.machine()}, {os.cpu_count()} CPUs, {platform.platform()}; jax {jax.__version__}, "
          f"{len(jax.devices())} device(s) {jax.devices()[0].platform}")
    sc = Scenario(duration=args.duration)
    model = jaxdea.Tube()
    key = jax.random.key(0)
    t = time.perf_counter()
    monte_carlo(args.samples, key, scenario=sc)
    first = time.perf_counter() - t
    t = time.perf_counter()
    factors, mc = monte_carlo(args.samples, key, scenario=sc)
    run_s = time.perf_counter() - t
    per = run_s / args.samples
    print(f"jaxdea Monte Carlo of {args.samples} loops ({sc.duration:g} s, saved at 1 kHz, adaptive RODAS4 rtol "
          f"{SWEEP_RTOL:g}, {batch_mode()} on {len(jax.devices())} device(s)): {per * 1e3:.3f} ms per loop; "
          f"compile {first - run_s:.1f} s; {int(np.sum(~mc['stable']))} unstable")

    # the same members on the fixed-step path (today's tuning grid): the metrics agree
    P_nom = jaxdea.prestretch_pressure(model, sc.prestretch)
    sub = factors[:args.check]
    common = (model, tuple(SWEEP_PARAMS), sc, PAPER_CQ, PAPER_DELTA, jax.numpy.asarray(False), P_nom)
    fixed = _sharded_vmap(_scaled_member, jax.numpy.asarray(sub), common + (None,))
    t = time.perf_counter()
    fixed = jax.tree_util.tree_map(np.asarray, _sharded_vmap(_scaled_member, jax.numpy.asarray(sub), common + (None,)))
    per_fixed = (time.perf_counter() - t) / len(sub)
    ok = fixed["stable"] & mc["stable"][:len(sub)]
    for name in ("steady_state_error_m", "overshoot_m"):
        diff = np.max(np.abs(fixed[name][ok] - mc[name][:len(sub)][ok]))
        print(f"  {name}: max |adaptive - fixed 0.5 ms| over {int(ok.sum())} stable members = {diff:.2e} m")
    print(f"  cost (30): max |adaptive - fixed| = {np.max(np.abs(fixed['cost'][ok] - mc['cost'][:len(sub)][ok])):.2e}; "
          f"fixed-step path {per_fixed * 1e3:.2f} ms per loop")
    ts = np.linspace(0, sc.duration, int(round(sc.duration * sc.rate)) + 1)
    P_ctl = float(jaxdea.prestretch_pressure(model, sc.prestretch))
    times, errs = [], []
    for i in range(args.scipy_samples):
        plant = jaxdea.Tube(_scale_params(model.params, dict(zip(SWEEP_PARAMS, factors[i]))), model.geometry)
        P = float(jaxdea.prestretch_pressure(plant, sc.prestretch))
        x0 = np.asarray(jaxdea.equilibrium(plant, P, 0.0))
        t = time.perf_counter()
        R_sp = scipy_loop(plant, model, P, P_ctl, sc, ts, x0)
        times.append(time.perf_counter() - t)
        ctl = IDAPBC(model, SmoothStep(sc.prestretch, sc.target, 0.0, sc.rise), P_ctl)
        run = _closed_loop(plant, ctl, jaxdea.Constant(P), ts.size, 1 / sc.rate, sc.substeps, None, None, "rodas4",
                           rtol=SWEEP_RTOL)
        errs.append(float(np.max(np.abs(np.asarray(run.radius) - R_sp))))
    per_sp = float(np.mean(times))
    print(f"scipy LSODA (rtol 1e-9, NumPy closed forms) loop over {args.scipy_samples} of the same plants: "
          f"{per_sp * 1e3:.1f} ms per loop")
    print(f"max |R_jaxdea - R_scipy| over those plants: {max(errs):.2e} m")
    print(f"RATIO per loop: {per_sp / per:.1f}x (target >= 150x); the fixed-step path {per_sp / per_fixed:.1f}x; "
          f"scipy's loop runs on one core, jaxdea's batch on {len(jax.devices())} device(s): "
          f"{per_sp / per / len(jax.devices()):.1f}x per device")


if __name__ == "__main__":
    main()
