"""Controller tuning: jaxdea's gradient tuner (L-BFGS on forward-mode gradients through
the closed loop, frozen-Jacobian tangent, bias corrected by central differences at the
end) against the paper's Nelder–Mead (scipy), same start, same cost (30), side by side.
Evaluations are counted in forward-run equivalents (a gradient counts as its measured
cost, a central difference as two runs per parameter); the comparison is at the higher
of the two final costs (to 1e-12 relative, the cost's round-off), each method's count
being the evaluations it spent when it first got there, and in total.

    python benchmarks/bench_tune.py [--duration 3] [--steps 60] [--optimizer lbfgs|adam]
"""

import argparse
import os
import platform

import jax

from jaxdea._tuning import Scenario, tune
from jaxdea.constants import PAPER_CQ, PAPER_DELTA


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=3.0)
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--optimizer", default="lbfgs", choices=["lbfgs", "adam"])
    args = ap.parse_args()
    print(f"machine: {platform.machine()}, {os.cpu_count()} CPUs; jax {jax.__version__}")
    sc = Scenario(duration=args.duration)
    start = (3 * PAPER_CQ, 3 * PAPER_DELTA)
    g = tune(sc, start=start, method="gradient", optimizer=args.optimizer, steps=args.steps)
    nm = tune(sc, start=start, method="nelder-mead", steps=args.steps)
    for r in (g, nm):
        print(f"{r.method:12s}: cost {r.cost:.6g} at C_Q = {r.C_Q:.5g} F, delta = {r.delta:.5g} Ohm; "
              f"{r.forward_evaluations:.0f} forward-run equivalents, {r.seconds:.1f} s")
    # evaluations each needed to reach the higher of the two final costs
    target = max(g.cost, nm.cost) * (1 + 1e-12)
    need = {r.method: next((h["evaluations"] for h in r.history if h["cost"] <= target), float("nan")) for r in (g, nm)}
    print(f"a gradient costs {g.gradient_cost_ratio:.2f} forward runs ({g.corrections} central-difference "
          f"corrections); gradient cost <= Nelder-Mead's (to 1e-12): {g.cost <= nm.cost * (1 + 1e-12)}")
    print(f"to reach cost {target:.13g}: gradient {need['gradient']:.1f}, Nelder-Mead {need['nelder-mead']:.0f} "
          f"forward-run equivalents -> RATIO {need['nelder-mead'] / need['gradient']:.2f}x; in total "
          f"{g.forward_evaluations:.1f} vs {nm.forward_evaluations:.0f} -> "
          f"{nm.forward_evaluations / g.forward_evaluations:.2f}x")
    print(f"paper: C_Q = {PAPER_CQ:.5g} F, delta = {PAPER_DELTA:.5g} Ohm")


if __name__ == "__main__":
    main()
