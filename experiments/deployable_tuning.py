"""Tuning that can be deployed, against the paper's point and nominal tuning.

On the Table 1 tube, 1.85 -> 1.95 cm (and 1.88 cm), on the virtual rig with the paper's
Luenberger observer, within 72 V/um:

1. nominal constrained tuning (what `jaxdea tune` does by default), run at both targets;
2. robust constrained tuning over a Monte Carlo batch of ±10 % plants;
3. both checked on a fresh Monte Carlo set (another seed): the 95th-percentile cost, the
   worst steady-state error, the fractions that trip and that go unstable;
4. the exact gradient of the robust objective against central differences, and what a
   value-and-gradient costs against a batched forward run;
5. the PID tuned robustly at 1.88 cm, checked at 1.95 cm on the same fresh set.

Writes deployable_tuning.json and deployable_tuning.png.

    python experiments/deployable_tuning.py [--batch 64] [--check 10000] [--duration 3] [--out DIR] [--force]
"""

import dataclasses
import json
import time

import jax.numpy as jnp
import numpy as np
from _common import outputs, parser

import jaxdea  # noqa: F401
from jaxdea._deploy import (
    PlantSet,
    _value_and_grad_jit,
    _value_jit,
    check_summary,
    evaluate_gains,
    tune_deployable,
    tuning_problem,
)
from jaxdea._tuning import Scenario, pid_gains
from jaxdea.constants import BREAKDOWN_FIELD, PAPER_CQ, PAPER_DELTA

ap = parser(__doc__)
ap.add_argument("--batch", type=int, default=64, help="Monte Carlo plants of the robust tuning")
ap.add_argument("--check", type=int, default=10_000, help="plants of the fresh Monte Carlo check")
ap.add_argument("--duration", type=float, default=3.0, help="horizon of cost (30) [s]")
ap.add_argument("--statistic", default="mean", help="of the robust batch's costs")
ap.add_argument("--steps", type=int, default=30, help="L-BFGS iterations per barrier weight")
args = ap.parse_args()
js, png = outputs(args.out, ["deployable_tuning.json", "deployable_tuning.png"], args.force)
T0 = time.perf_counter()


def say(msg):
    print(f"[{time.perf_counter() - T0:7.1f} s] {msg}", flush=True)


sc = {R: Scenario(target=R, duration=args.duration) for R in (0.0195, 0.0188)}
paper = {"C_Q": PAPER_CQ, "delta": PAPER_DELTA}
check = PlantSet.monte_carlo(args.check, args.seed + 1, 0.1)
batch = PlantSet.monte_carlo(args.batch, args.seed, 0.1)
out = {"duration_s": args.duration, "check_plants": check.label, "tuning_plants": batch.label,
       "statistic": args.statistic}

# 1. nominal constrained tuning, run at both targets
nominal = tuning_problem(sc[0.0195], seed=args.seed)
say("nominal constrained tuning at 1.95 cm")
r_nom = tune_deployable(nominal, paper, steps=args.steps)
say(f"nominal: {r_nom.values}, cost {r_nom.statistic:.6g} (paper's point {r_nom.start_statistic:.6g})")
out["nominal_tuning"] = {"values": r_nom.values, "cost": r_nom.statistic, "margins": r_nom.margins,
                         "seconds": r_nom.seconds, "compile_seconds": r_nom.compile_seconds,
                         "evaluations": r_nom.evaluations}
runs = {}
for R, s in sc.items():
    p = dataclasses.replace(nominal, scenario=s)
    row = {}
    for name, v in (("tuned", r_nom.values), ("paper", paper)):
        m = evaluate_gains(p, v)
        row[name] = {"cost": float(m["cost"][0]), "tripped": bool(m["tripped"][0]), "stable": bool(m["stable"][0]),
                     "peak_field_V_per_m": float(m["peak_field_V_per_m"][0]),
                     "steady_state_error_m": float(m["steady_state_error_m"][0]), "margins": m["margins"]}
    runs[f"{R * 100:.2f}cm"] = row
    say(f"{R * 100:.2f} cm: {row}")
out["nominal_gains_on_the_rig"] = runs

# 2. robust constrained tuning
robust = tuning_problem(sc[0.0195], plants=batch, seed=args.seed, statistic=args.statistic)
say(f"robust constrained tuning over {batch.label}")
r_rob = tune_deployable(robust, r_nom.values, steps=args.steps,
                        progress=lambda m: say(m) if "step 0:" in m or "step 10:" in m or "step 20:" in m else None)
say(f"robust: {r_rob.values}, {args.statistic} {r_rob.statistic:.6g}, margins {r_rob.margins}")
out["robust_tuning"] = {"values": r_rob.values, "statistic": r_rob.statistic, "margins": r_rob.margins,
                        "seconds": r_rob.seconds, "compile_seconds": r_rob.compile_seconds,
                        "evaluations": r_rob.evaluations}

# 3. the fresh check set
checks = {}
for name, v in (("nominal tuning", r_nom.values), ("robust tuning", r_rob.values), ("paper", paper)):
    say(f"checking {name} on {check.label}")
    checks[name] = evaluate_gains(nominal, v, check)
out["check"] = {k: check_summary(m) for k, m in checks.items()}
say(json.dumps(out["check"], indent=1))

# 4. the gradient of the robust objective, and its cost
x = jnp.log(jnp.asarray([r_nom.values[k] for k in robust.names]))
mu, scale = jnp.asarray(0.0), jnp.asarray(1.0)
v, g, _ = _value_and_grad_jit(robust, x, mu, scale)
fd = []
for j in range(x.shape[0]):
    e = jnp.zeros_like(x).at[j].set(1e-5)
    fd.append((float(_value_jit(robust, x + e, mu, scale)[0]) - float(_value_jit(robust, x - e, mu, scale)[0])) / 2e-5)
fd = np.asarray(fd)
rel = float(np.max(np.abs(np.asarray(g) - fd)) / np.max(np.abs(fd)))


def alternated(f, g, rounds=10):
    """Seconds of `f` and of `g`, called in turn `rounds` times after a first call each
    (the machine's speed drifts: each pair is measured under the same conditions)."""
    f(), g()
    tf, tg = [], []
    for _ in range(rounds):
        for fn, ts in ((f, tf), (g, tg)):
            t0 = time.perf_counter()
            fn()
            ts.append(time.perf_counter() - t0)
    return np.asarray(tf), np.asarray(tg)


t_f, t_g = alternated(lambda: _value_jit(robust, x, mu, scale)[0].block_until_ready(),
                      lambda: _value_and_grad_jit(robust, x, mu, scale)[1].block_until_ready())
ratios = t_g / t_f
out["gradient"] = {"at": r_nom.values, "plants": len(batch), "exact": np.asarray(g).tolist(), "central": fd.tolist(),
                   "max_relative_difference": rel, "forward_s": float(np.median(t_f)),
                   "value_and_gradient_s": float(np.median(t_g)), "ratio": float(np.median(ratios)),
                   "ratio_range": [float(ratios.min()), float(ratios.max())], "rounds": len(ratios)}
say(f"gradient: exact {np.asarray(g)}, central {fd}, relative {rel:.2e}; value-and-gradient {np.median(t_g):.3f} s = "
    f"{np.median(ratios):.2f}x a batched forward run ({np.median(t_f):.3f} s; medians of {len(ratios)} alternated "
    f"pairs, the pairs' ratios {ratios.min():.2f}-{ratios.max():.2f}x)")

# 5. the PID, robustly tuned at 1.88 cm, checked at 1.95 cm
pid_start = {"kp": 3e6, "ki": 9e7, "kd": 3e3}
pid = tuning_problem(sc[0.0188], controller=pid_gains, names=tuple(pid_start), plants=batch, observer=None,
                     seed=args.seed, statistic=args.statistic)
say("robust PID tuning at 1.88 cm")
r_pid = tune_deployable(pid, pid_start, steps=args.steps)
say(f"PID: {r_pid.values}, {args.statistic} {r_pid.statistic:.6g}")
pid_checks = {R: check_summary(evaluate_gains(dataclasses.replace(pid, scenario=s), r_pid.values, check))
              for R, s in sc.items()}
out["pid"] = {"values": r_pid.values, "statistic": r_pid.statistic, "margins": r_pid.margins,
              "check": {f"{R * 100:.2f}cm": v for R, v in pid_checks.items()}}
say(json.dumps(out["pid"], indent=1))
out["seconds"] = time.perf_counter() - T0

with open(js, "w") as f:
    json.dump(out, f, indent=2)
from jaxdea._plot import plot_deployable_tuning  # noqa: E402

plot_deployable_tuning(png, r_rob.history, checks, {"max_field": 0.9 * BREAKDOWN_FIELD,
                                                     "breakdown_field": BREAKDOWN_FIELD}, overwrite=True)
say(f"wrote {js} and {png}")
