"""The README's identification command on records jaxdea did not write
(`foreign_records.py`: scipy's Radau on SPEC's model, a ±10 % tube with four creep
branches), noise-free and with the rig's sensor noise, each run as a user types it:

    jaxdea identify theta1-ramp.csv theta2-step-4kV.csv theta2-step-5kV.csv --out p.json

(the noise-free set as typed, its noise estimated from the records; `--declare-noise-free`
adds --radius-noise 0 --current-noise 0)

Prints, per record set, each stage's wall time, Jacobian evaluations, loss and rms residual
(in units of the weights' σ) and why it stopped; the command's wall time against the
five-minute target; every parameter against the truth (η0 and the branches against the
reduced truth, `jaxdea._identify.reduced_truth`) in per cent and, with noise, in standard
errors; and the validation RMSE on a third record (100 mmHg, 5 kV) beside the true tube's.
Writes bench_foreign_identify.json into --out.

    python benchmarks/bench_foreign_identify.py [--out DIR] [--tube-seed 0] [--seed 0] [--sets clean,noisy]
        [--args '--jacobian frozen'] [--declare-noise-free] [--records DIR]
"""

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time

import numpy as np
from foreign_records import FIT_RECORDS, truth_params, write_campaign

import jaxdea
from jaxdea._identify import reduced_truth, validation_rmse

TARGET_S = 300.0


def compare(fitted, truth, std):
    red = reduced_truth(truth, fitted)
    rows = {}
    for name in ("K1", "C1", "C2", "C3", "eps_r", "rho_s", "rho_p", "eta0"):
        t = red["eta0"] if name == "eta0" else float(getattr(truth, name))
        rows[name] = (float(getattr(fitted, name)), t, std.get(name))
    for j, (k, eta) in enumerate(zip(np.asarray(fitted.k), np.asarray(fitted.eta))):
        rows[f"k{j + 1}"] = (float(k), float(red["k"][j]), std.get(f"k{j + 1}"))
        rows[f"eta{j + 1}"] = (float(eta), float(red["eta"][j]), std.get(f"eta{j + 1}"))
    return rows


def run_set(name, folder, truth, extra):
    out = os.path.join(folder, "p.json")
    cmd = [sys.executable, "-m", "jaxdea", "identify", *FIT_RECORDS, "--out", "p.json", *extra]
    print(f"\n== {name}: $ jaxdea identify {' '.join(FIT_RECORDS)} --out p.json {' '.join(extra)}", flush=True)
    t0 = time.perf_counter()
    subprocess.run(cmd, cwd=folder, check=True)
    seconds = time.perf_counter() - t0
    with open(out) as f:
        ident = json.load(f)["identification"]
    fitted = jaxdea.load_params(out)
    rel_std = ident["relative_std_error"]
    print(f"\n{name}: the command took {seconds:.1f} s (target {TARGET_S:.0f} s: {seconds / TARGET_S:.2f} of it)")
    print(f"{'stage':<8}{'seconds':>9}{'jacobians':>11}{'loss':>13}{'rms [σ]':>9}  stopped")
    for s in ident["stages"]:
        print(f"{s['stage']:<8}{s['seconds']:>9.1f}{s['iterations']:>11d}{s['loss']:>13.6g}"
              f"{s['rms_weighted_residual']:>9.3g}  {s.get('stop_reason', '')}")
    print(f"{'parameter':<10}{'fitted':>13}{'truth':>13}{'error %':>10}{'error/σ':>9}")
    rows = compare(fitted, truth, rel_std)
    for nm, (f, t, rs) in rows.items():
        err = f / t - 1 if np.isfinite(t) else float("nan")
        z = err / rs if rs else float("nan")
        mark = " (not determined)" if nm in ident["unidentifiable"] else ""
        print(f"{nm:<10}{f:>13.6g}{t:>13.6g}{err * 100:>10.4f}{z:>9.2f}{mark}")
    val = jaxdea.read_record(os.path.join(folder, "validation-100mmHg-5kV.csv"))
    (fit_row,), (true_row,) = validation_rmse(jaxdea.Tube(fitted), [val]), validation_rmse(jaxdea.Tube(truth), [val])
    print(f"validation 100 mmHg, 5 kV: RMSE radius {fit_row['rmse_radius_m'] * 1e6:.4g} µm "
          f"(the true tube's: {true_row['rmse_radius_m'] * 1e6:.4g} µm)")
    return {"command": cmd[3:], "seconds": seconds, "stages": ident["stages"],
            "parameters": {nm: {"fitted": f, "truth": t, "relative_std_error": rs} for nm, (f, t, rs) in rows.items()},
            "unidentifiable": ident["unidentifiable"], "validation_rmse_m": fit_row["rmse_radius_m"],
            "validation_rmse_true_tube_m": true_row["rmse_radius_m"]}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=".", help="folder of bench_foreign_identify.json (default: here)")
    ap.add_argument("--tube-seed", type=int, default=0, help="seed of the ±10 %% true tube")
    ap.add_argument("--seed", type=int, default=0, help="seed of the sensor noise")
    ap.add_argument("--sets", default="clean,noisy", help="record sets to run: clean, noisy or both")
    ap.add_argument("--declare-noise-free", action="store_true",
                    help="run the noise-free set with --radius-noise 0 --current-noise 0 (default: as typed, "
                    "the noise estimated from the records)")
    ap.add_argument("--records", default=None, help="a folder of record sets written by an earlier run "
                    "(clean/, noisy/) to use instead of writing them again")
    ap.add_argument("--args", default="", help="more arguments of the command, e.g. '--jacobian frozen'")
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)
    result_path = os.path.join(args.out, "bench_foreign_identify.json")
    if os.path.exists(result_path):
        raise SystemExit(f"{result_path} exists; refusing to overwrite")
    truth = truth_params(args.tube_seed)
    geometry = jaxdea.Tube().geometry
    results = {"tube_seed": args.tube_seed, "noise_seed": args.seed, "target_s": TARGET_S}
    for name in args.sets.split(","):
        folder = tempfile.mkdtemp(prefix=f"foreign-{name}-")
        if args.records:  # the same tube and noise seeds as the run that wrote them
            for f in FIT_RECORDS + ("validation-100mmHg-5kV.csv",):
                shutil.copy(os.path.join(args.records, name, f), folder)
        else:
            t0 = time.perf_counter()
            write_campaign(folder, truth, geometry, noise=name == "noisy", seed=args.seed)
            print(f"{name}: records written by scipy's Radau into {folder} in {time.perf_counter() - t0:.1f} s")
        noise_free = name == "clean" and args.declare_noise_free
        declared = ["--radius-noise", "0", "--current-noise", "0"] if noise_free else []
        extra = declared + args.args.split()
        results[name] = run_set(name, folder, truth, extra)
    with open(result_path, "x") as f:
        json.dump(results, f, indent=2)
    print(f"\nwrote {result_path}")


if __name__ == "__main__":
    main()
