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
