"""Stage Θ1 on a long record that jaxdea did not write: a user's 30 s ramp at 1 kHz.

A true tube is drawn within ±10 % of Table 1 (--tube-seed). Its noise-free response to a
pressure ramp 0 → 120 mmHg over --duration at u = 0 is sampled at --rate and written as
a plain record (time, pressure, voltage, radius; no current column, no campaign
metadata), as another rig would export it. Then the command a user types runs on it,

    jaxdea identify ramp.csv --stage theta1 --out theta1.json

from `default_start()` (Table 1 scaled by 1.2/0.8). Prints and writes
long_ramp_theta1.json: the wall time of the command, its loss and iterations, and the
Yeoh constants against the truth (K1, which the ramp cannot determine, is reported but
not compared).

    python experiments/long_ramp_theta1.py [--out DIR] [--tube-seed N] [--duration 30] [--rate 1000] [--force]
"""

import json
import subprocess
import sys
import time

import jax
import numpy as np
from _common import outputs, parser

import jaxdea
from jaxdea._campaigns import perturbed_tube
from jaxdea._params import load_params
from jaxdea._records import Record, write_record
from jaxdea.units import MMHG

ap = parser(__doc__)
ap.add_argument("--tube-seed", type=int, default=0, help="seed of the ±10 %% true tube")
ap.add_argument("--duration", type=float, default=30.0, help="ramp duration [s]")
ap.add_argument("--rate", type=float, default=1000.0, help="sample rate [Hz]")
args = ap.parse_args()
tag = f"tube{args.tube_seed}-{args.duration:g}s-{args.rate:g}Hz"
record_path, fit_path, summary_path = outputs(
    args.out, [f"ramp-{tag}.csv", f"theta1-{tag}.json", f"long_ramp_theta1-{tag}.json"], args.force)

truth = perturbed_tube(jax.random.PRNGKey(args.tube_seed), 0.1)
n = int(round(args.duration * args.rate)) + 1
ts = np.linspace(0.0, args.duration, n)
ramp = jaxdea.Ramp(0.0, args.duration, 0.0, 120.0 * MMHG)
traj = jaxdea.simulate(truth, ramp, 0.0, ts, options=jaxdea.SolverOptions(rtol=1e-9, atol=1e-9))
rec = Record({"time_s": ts, "pressure_Pa": np.asarray(traj.pressure), "voltage_V": np.zeros(n),
              "radius_m": np.asarray(traj.radius)}, {"sample_rate_hz": f"{args.rate:g}"})
write_record(record_path, rec, overwrite=args.force)
print(f"wrote {record_path}: {n} samples, radius {traj.radius[0] * 1e3:.3f} → {traj.radius[-1] * 1e3:.3f} mm")

cmd = [sys.executable, "-m", "jaxdea", "identify", record_path, "--stage", "theta1", "--out", fit_path]
if args.force:
    cmd.append("--force")
print("$ jaxdea", " ".join(cmd[3:]), flush=True)
t0 = time.perf_counter()
subprocess.run(cmd, check=True)
seconds = time.perf_counter() - t0

with open(fit_path) as f:
    fitted = json.load(f)
stage = fitted["identification"]["stages"][0]
est = load_params(fit_path)
rows = {}
for name in ("C1", "C2", "C3", "K1"):
    t, e = float(getattr(truth.params, name)), float(getattr(est, name))
    rows[name] = {"true": t, "fitted": e, "relative_error": e / t - 1,
                  "relative_std_error": fitted["identification"]["relative_std_error"].get(name)}
summary = {"record": record_path, "samples": n, "duration_s": args.duration, "rate_hz": args.rate,
           "tube_seed": args.tube_seed, "command": cmd[1:], "wall_seconds": seconds,
           "loss": stage["loss"], "iterations": stage["iterations"],
           "unidentifiable": fitted["identification"]["unidentifiable"], "parameters": rows}
with open(summary_path, "w") as f:
    json.dump(summary, f, indent=2)
print(f"\n{args.duration:g} s ramp at {args.rate:g} Hz: `jaxdea identify --stage theta1` took {seconds:.1f} s, "
      f"{stage['iterations']} iterations, loss {stage['loss']:.4g}")
for name, r in rows.items():
    print(f"  {name}: true {r['true']:.6g}, fitted {r['fitted']:.6g} ({r['relative_error'] * 100:+.4f} %)")
print(f"wrote {summary_path}")
