"""Compile time of jaxdea's programs with a RODAS4 step's stages traced as one loop (the
default) against the stages written out, side by side in one run, with the run time and
the largest difference of the results.

Programs: a 10 s Θ2 simulation (adaptive RODAS4, saved at 1 kHz); its reverse-mode
gradient in C1; 10 s on the virtual rig (fixed steps, sensor noise); the tuner's cost (30)
on a 0.3 s IDA-PBC loop, and its fast forward-mode gradient.

    python benchmarks/bench_compile.py [--repeats 10]
"""

import argparse
import os
import platform
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import jaxdea
import jaxdea._integrate as integrate
from jaxdea._tuning import Scenario, controller_cost, idapbc_gains
from jaxdea.constants import PAPER_CQ, PAPER_DELTA

P = 107.4 * jaxdea.units.MMHG
STEP = jaxdea.rate_limited_step(5e3, 0.0, 20e-3)
TS = np.linspace(0.0, 10.0, 10001)
TUBE = jaxdea.Tube()
SCENARIO = Scenario(duration=0.3)
LOG_GAINS = jnp.log(jnp.asarray((3 * PAPER_CQ, 3 * PAPER_DELTA)))
NAMES = ("C_Q", "delta")


def programs():
    """Fresh jitted functions (so that each trace sees the current `STAGE_LOOP`) and their
    arguments."""
    rig = jaxdea.VirtualRig()
    return {
        "simulate, 10 s": (eqx.filter_jit(lambda t: jaxdea.simulate(t, P, STEP, TS).radius), (TUBE,)),
        "grad of simulate": (eqx.filter_jit(jax.grad(lambda c1: jaxdea.simulate(
            jaxdea.Tube(eqx.tree_at(lambda p: p.C1, TUBE.params, c1)), P, STEP, TS).radius[-1])), (TUBE.params.C1,)),
        "rig, 10 s": (eqx.filter_jit(lambda key: rig.run(10001, jaxdea.OpenLoop(STEP), P, key=key).radius),
                      (jax.random.key(1),)),
        "tuner cost, 0.3 s": (eqx.filter_jit(lambda lg: controller_cost(lg, NAMES, idapbc_gains, TUBE, TUBE, SCENARIO)),
                              (LOG_GAINS,)),
        "tuner fast gradient": (eqx.filter_jit(jax.jacfwd(lambda lg: controller_cost(
            lg, NAMES, idapbc_gains, TUBE, TUBE, SCENARIO, freeze_jacobian=True))), (LOG_GAINS,)),
    }


def compiled(loop: bool):
    integrate.STAGE_LOOP = loop
    out = {}
    for name, (fn, args) in programs().items():
        t0 = time.perf_counter()
        value = np.asarray(jax.block_until_ready(fn(*args)))
        out[name] = (fn, args, time.perf_counter() - t0, value)
    integrate.STAGE_LOOP = True
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=10, help="interleaved timing rounds after compilation")
    args = ap.parse_args()
    print(f"machine: {platform.machine()}, {os.cpu_count()} CPUs; jax {jax.__version__}; XLA option: "
          f"{jaxdea.XLA_OPTION}")
    written, looped = compiled(False), compiled(True)
    runs = {name: {"written": [], "loop": []} for name in written}
    for _ in range(args.repeats):  # interleaved, so that a change of the machine's speed hits both
        for name in written:
            for label, table in (("written", written), ("loop", looped)):
                fn, fargs = table[name][:2]
                t0 = time.perf_counter()
                jax.block_until_ready(fn(*fargs))
                runs[name][label].append(time.perf_counter() - t0)
    print(f"{'program':22s} {'compile: written':>17s} {'loop':>7s} {'ratio':>6s}   {'run: written':>13s} {'loop':>9s}"
          f"   largest relative difference")
    for name in written:
        cw, cl = written[name][2], looped[name][2]
        rw, rl = np.median(runs[name]["written"]), np.median(runs[name]["loop"])
        a, b = written[name][3], looped[name][3]
        diff = float(np.max(np.abs(a - b)) / np.max(np.abs(a)))
        print(f"{name:22s} {cw:15.1f} s {cl:5.1f} s {cw / cl:5.2f}x   {rw * 1e3:10.2f} ms {rl * 1e3:6.2f} ms  "
              f" {diff:.1e}")


if __name__ == "__main__":
    main()
