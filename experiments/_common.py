"""Helpers of the experiment scripts: an output folder that refuses to overwrite."""

import argparse
import os


def parser(doc: str) -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="experiments/out", help="output folder (default experiments/out)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the rig's sensor noise")
    ap.add_argument("--force", action="store_true", help="overwrite existing outputs")
    return ap


def outputs(out: str, names, force: bool):
    os.makedirs(out, exist_ok=True)
    paths = [os.path.join(out, n) for n in names]
    existing = [p for p in paths if os.path.exists(p)]
    if existing and not force:
        raise SystemExit(f"{', '.join(existing)} exist(s); refusing to overwrite (add --force)")
    return paths


def save_runs_csv(path, runs: dict):
    """One CSV of several closed-loop runs: time, then radius/voltage/reference per run."""
    import numpy as np

    names = list(runs)
    ts = np.asarray(runs[names[0]].ts)
    cols = {"time_s": ts}
    for n in names:
        cols[f"{n}_radius_m"] = np.asarray(runs[n].radius)
        cols[f"{n}_reference_m"] = np.asarray(runs[n].reference)
        cols[f"{n}_voltage_V"] = np.asarray(runs[n].voltage)
    with open(path, "w") as f:
        f.write(",".join(cols) + "\n")
        for row in zip(*cols.values()):
            f.write(",".join(repr(float(v)) for v in row) + "\n")


def plot_runs(path, runs: dict, title: str, energy: bool = False):
    from jaxdea._plot import plot_runs as _plot_runs

    _plot_runs(path, runs, title, energy=energy)
