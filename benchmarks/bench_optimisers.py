"""The fit's optimisers side by side on the same compiled residuals: scipy's MINPACK
Levenberg–Marquardt (the baseline), jaxdea's Levenberg–Marquardt and optimistix's, on a Θ2
problem and a Θ1 problem, from the same start.

    python benchmarks/bench_optimisers.py [--duration 3]

Θ2: noise-free 4 kV and 5 kV steps on the blocked syringe of a two-branch tube drawn within
±10 % of Table 1, started 10–20 % off. Θ1: a noise-free 12 s ramp to 110 mmHg at u = 0 at
50 Hz, started with K1 +20 % and the Yeoh constants ±10 % off. Each fit runs twice: first
and warm (a second fit of records of the same shapes reuses the compiled residual,
Jacobian and, for optimistix, its whole loop). MINPACK runs first, so its first time
includes the residual's and the Jacobian's compilation, which the others then reuse; their
first time is their own compilation (optimistix: the whole loop). Prints per optimiser the
loss, the Gauss–Newton decrement where it stopped (below 1: within a standard error of the
optimum), the Jacobians it took, both wall times, and the ratio of MINPACK's warm wall time
to its own ("RATIO", above 1: faster than MINPACK).
"""

import argparse
import dataclasses
import os
import platform
import sys
import time

import jax
import jax.numpy as jnp

import jaxdea
from jaxdea._campaigns import Condition, perturbed_tube, run_condition
from jaxdea._rig import VirtualRig
from jaxdea.units import MMHG

OPTIMISERS = {"MINPACK LM": jaxdea.Minpack(), "jaxdea LM": jaxdea.LevenbergMarquardt(),
              "optimistix LM": jaxdea.OptimistixLM()}


def theta2_problem(duration):
    base = jaxdea.Tube(dataclasses.replace(jaxdea.TubeParams(), k=jnp.array([610.0, 1760.0]),
                                           eta=jnp.array([130.0, 1.18])))
    true = perturbed_tube(jax.random.key(11), 0.1, base)
    rig = VirtualRig(tube=true).noiseless()
    recs = [run_condition(rig, Condition(f"theta2-{kv:g}kV", "theta2", float("nan"), kv * 1e3, duration,
                                         blocked=True), jax.random.key(0)).record for kv in (4.0, 5.0)]
    p = true.params
    start = jaxdea.Tube(dataclasses.replace(p, eta0=p.eta0 * 1.2, eps_r=p.eps_r * 0.9, k=p.k * jnp.array([1.1, 0.9]),
                                            eta=p.eta * jnp.array([0.9, 1.1])), true.geometry)
    return "theta2", recs, start


def theta1_problem():
    true = jaxdea.Tube()
    rig = VirtualRig(tube=true).noiseless()
    ramp = Condition("theta1-ramp", "theta1", 110 * MMHG, 0.0, 12.0, blocked=False, sample_rate_hz=50.0)
    rec = run_condition(rig, ramp, jax.random.key(0)).record
    p = true.params
    start = jaxdea.Tube(dataclasses.replace(p, K1=p.K1 * 1.2, C1=p.C1 * 1.1, C2=p.C2 * 0.9, C3=p.C3 * 1.1),
                        true.geometry)
    return "theta1", [rec], start


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=3.0, help="the Θ2 steps' length [s]")
    args = ap.parse_args()
    sys.stdout.reconfigure(line_buffering=True)
    print(f"machine: {platform.machine()}, {os.cpu_count()} CPUs; jax {jax.__version__}")
    for stage, recs, start in (theta2_problem(args.duration), theta1_problem()):
        print(f"\n{stage}: {len(recs)} record(s), {sum(r.time.size for r in recs)} samples")
        rows = {}
        for name, opt in OPTIMISERS.items():
            times = []
            for _ in range(2):
                t = time.perf_counter()
                fit = fit_once(stage, recs, start, opt)
                times.append(time.perf_counter() - t)
            rows[name] = (fit, times)
            print(f"  {name:14s} loss {fit.loss:.5e}, decrement {fit.decrement:.2g}, {fit.iterations} Jacobians, "
                  f"first {times[0]:.1f} s, warm {times[1]:.2f} s; {fit.stop_reason}")
        base = rows["MINPACK LM"][1]
        for name, (fit, times) in rows.items():
            if name != "MINPACK LM":
                print(f"  {name} vs MINPACK LM: warm RATIO {base[1] / times[1]:.2f}x, loss {fit.loss:.5e} against "
                      f"{rows['MINPACK LM'][0].loss:.5e}")


def fit_once(stage, recs, start, opt):
    # the stage in log coordinates throughout, so that every optimiser solves the same problem
    return jaxdea.fit_stage(stage, recs, start, optimizer=opt, max_steps=60, coordinates="log")


if __name__ == "__main__":
    main()
