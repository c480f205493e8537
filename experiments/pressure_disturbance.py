"""Beyond the paper: disturbances. (1) Unmatched: the pressure rises by 10 mmHg, as a
step (20 ms) and as a slow drift (over 10 s), while IDA-PBC holds 1.95 cm on the rig
(Table 1 tube); without and with feed-forward of the measured pressure into
Q*(r*, P(t)), fed by the true state and by the EKF. (2) Matched: a 200 V amplifier
offset in the continuous loop, without and with the integral action of Remark 8.
Writes disturbance.csv/.png/.json.

    python experiments/pressure_disturbance.py [--out DIR] [--seed N] [--force]
"""

import json

import jax
import numpy as np
from _common import outputs, parser, plot_runs, save_runs_csv

import jaxdea
from jaxdea import IDAPBC, SampledController, SmoothStep, run_on_rig, simulate_closed_loop
from jaxdea._observe import EKF
from jaxdea._rig import VirtualRig

MMHG = jaxdea.units.MMHG
args = parser(__doc__).parse_args()
csv, png, js = outputs(args.out, ["disturbance.csv", "disturbance.png", "disturbance.json"], args.force)
model = jaxdea.Tube()
rig = VirtualRig(tube=model)
key = jax.random.key(args.seed)
P0 = float(jaxdea.prestretch_pressure(model, 0.0185))
ref = SmoothStep(0.0185, 0.0195, 0.0, 0.3)
report, runs = {"unmatched": {}, "matched": {}}, {}
for shape, rise, dur in (("step", 0.02, 4.0), ("drift", 10.0, 13.0)):
    P = SmoothStep(P0, P0 + 10 * MMHG, 1.5, rise)
    for name, law, obs, ff in (
            ("true state", IDAPBC(model, ref, P0), None, False),
            ("true state + feed-forward", IDAPBC(model, ref, P0), None, True),
            ("EKF + creep comp.", IDAPBC(model, ref, P0, compensate_creep=True), EKF.design(model), False),
            ("EKF + creep comp. + feed-forward", IDAPBC(model, ref, P0, compensate_creep=True), EKF.design(model),
             True)):
        run = run_on_rig(rig, SampledController(law, obs, pressure_feedforward=ff), P, dur, key=key)
        ts, R = np.asarray(run.ts), np.asarray(run.radius)
        before = R[(ts > 1.2) & (ts < 1.5)].mean()
        dev = R[ts >= 1.5] - before
        row = {"final_shift_m": float(R[-200:].mean() - before), "peak_move_m": float(np.max(np.abs(dev))),
               "rms_move_m": float(np.sqrt(np.mean(dev**2))), "tripped": bool(np.any(run.tripped))}
        report["unmatched"][f"{shape}: {name}"] = row
        if shape == "step":
            runs[name] = run
        print(f"{shape:5s} {name:34s}: final shift {row['final_shift_m'] * 1e6:8.2f} µm, peak "
              f"{row['peak_move_m'] * 1e6:7.1f} µm, "
              f"rms {row['rms_move_m'] * 1e6:7.2f} µm, trip {row['tripped']}")
R = 0.0188
ref2 = SmoothStep(0.0185, R, 0.0, 0.3)
k_i = IDAPBC.integral_gain(model, R)
for name, law, d in (("no disturbance", IDAPBC(model, ref2, P0), 0.0), ("200 V offset", IDAPBC(model, ref2, P0), 200.0),
                     ("200 V offset + integral", IDAPBC(model, ref2, P0, k_i=k_i), 200.0)):
    run = simulate_closed_loop(model, law, P0, 3.0, voltage_disturbance=d)
    err = float(run.radius[-1] - R)
    report["matched"][name] = {"final_error_m": err, "k_i_V_per_C": k_i if "integral" in name else None}
    print(f"matched: {name:26s}: error at 3 s {err * 1e6:8.2f} µm")
save_runs_csv(csv, runs)
plot_runs(png, runs, "+10 mmHg in 20 ms at 1.5 s, target 1.95 cm, rig")
with open(js, "w") as f:
    json.dump({"seed": args.seed, **report}, f, indent=2)
print(f"wrote {csv}, {png}, {js}")
