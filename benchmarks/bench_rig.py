"""The virtual rig's cost per sample for one tube: a 10 s open-loop Θ2 step at 1 kHz
(zero-order-hold voltage, one RODAS4 step per sample, the sensors' noise), against a
scipy loop that does the same sample by sample (LSODA over each 1 ms with the voltage
held, NumPy closed-form vector field), side by side in one run.

    python benchmarks/bench_rig.py [--seconds 10] [--scipy-seconds 1]

Prints compile and run time apart, µs per sample, the ratio, and the accuracy: the
largest difference of the rig's true radius to scipy's at rtol 1e-10.
"""

import argparse
import os
import platform
import time

import jax
import numpy as np
from bench_simulate import P, numpy_rhs, timeit
from scipy.integrate import solve_ivp

import jaxdea


def scipy_rig(tube, x0, n, dt, rtol):
    """Sample-by-sample: hold u_k = STEP(t_k) over [t_k, t_k+1)."""
    sc = np.asarray(tube.state_scale())
    f = numpy_rhs(tube.params, tube.geometry)
    z = np.asarray(x0) / sc
    R = np.empty(n)
    for k in range(n):
        t = k * dt
        u = min(max(t / 0.02, 0.0), 1.0) * 5e3
        R[k] = z[0] * sc[0] + float(tube.geometry.r0)
        sol = solve_ivp(lambda s, w: f(s, w * sc, u) / sc, (t, t + dt), z, method="LSODA", rtol=rtol, atol=rtol)
        z = sol.y[:, -1]
    return R


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--scipy-seconds", type=float, default=1.0)
    args = ap.parse_args()
    print(f"machine: {platform.machine()}, {os.cpu_count()} CPUs; jax {jax.__version__}; XLA option: "
          f"{jaxdea.XLA_OPTION}")
    rig = jaxdea.VirtualRig()
    tube = rig.tube
    step = jaxdea.OpenLoop(jaxdea.rate_limited_step(5e3, 0.0, 20e-3))
    n = int(round(args.seconds * rig.sample_rate))

    def run():
        return jax.block_until_ready(rig.run(n, step, P, key=jax.random.key(1)))

    t0 = time.perf_counter()
    out = run()
    first = time.perf_counter() - t0
    t_run = timeit(run, 5)
    per = t_run / n
    print(f"jaxdea VirtualRig.run, {n} samples: {per * 1e6:.2f} µs per sample ({t_run * 1e3:.1f} ms per run; "
          f"compile {first - t_run:.1f} s)")

    m = int(round(args.scipy_seconds * rig.sample_rate))
    x0 = jaxdea.equilibrium(tube, P, 0.0)
    t0 = time.perf_counter()
    R_sp = scipy_rig(tube, x0, m, rig.dt, 1e-8)
    per_sp = (time.perf_counter() - t0) / m
    R_ref = scipy_rig(tube, x0, m, rig.dt, 1e-10)
    err = np.max(np.abs(np.asarray(out.true_radius[:m]) - R_ref))
    err_sp = np.max(np.abs(R_sp - R_ref))
    print(f"scipy LSODA rtol 1e-8 sample by sample, {m} samples: {per_sp * 1e6:.1f} µs per sample")
    print(f"accuracy against scipy rtol 1e-10 over {m} samples: rig {err:.2e} m, scipy rtol 1e-8 {err_sp:.2e} m")
    print(f"RATIO per sample: {per_sp / per:.1f}x; rig {per * 1e6:.2f} µs per sample (target <= 2 µs)")


if __name__ == "__main__":
    main()
