"""`jaxdea sweep`."""

from __future__ import annotations

import argparse
import os
import time

from .. import units
from .._errors import JaxdeaError
from .._misc import all_or_nothing, check_output_folder, check_outputs
from ..constants import BREAKDOWN_FIELD
from ._args import (
    MAX_LOOP,
    MAX_PLANTS,
    _number,
    _percent,
    _positive,
    _progress,
    _write_json,
    add_output,
    add_seed,
)


def register(sub) -> None:
    p = sub.add_parser(
        "sweep",
        help="robustness: Fig. 14 (each parameter ±spread) in one vmapped call, and a Monte-Carlo study",
        epilog="examples:\n  jaxdea sweep --spread 10% --out sweep\n  jaxdea sweep --samples 10000 --seed 1 --out mc",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--spread", type=_percent, default=0.1, help="each parameter's error (default 10%%)")
    p.add_argument("--samples", type=_number(minimum=0, integer=True), default=0, help="Monte-Carlo joint "
                                                                                       "perturbations (0: none)")
    add_seed(p, "the Monte Carlo's draws")
    p.add_argument("--target", type=_positive("length"), default=units.parse("1.95cm"),
                   help="the controller's target radius (default 1.95cm)")
    p.add_argument("--duration", type=_positive("time"), default=units.parse("3s"),
                   help="length of each closed loop (default 3s)")
    p.add_argument("--keep-pressure", action="store_true",
                   help="keep the nominal pressure for every plant (default: re-set it to the same start radius)")
    p.add_argument("--sensitivities", action="store_true", help="also the local gradients of the metrics")
    add_output(p, "DIR", "folder for sweep.json and the figures")
    p.set_defaults(func=run)


def run(args) -> int:
    import jax

    if args.duration > MAX_LOOP:
        raise JaxdeaError(f"--duration {args.duration:g}s: a sweep runs thousands of such loops at once; at most "
                          f"{MAX_LOOP:g} s (the paper's Fig. 14 uses 3 s)")
    if args.samples > MAX_PLANTS:
        raise JaxdeaError(f"--samples {args.samples}: at most {MAX_PLANTS:.0e} plants in one sweep (split the study "
                          "over seeds)")
    # multi-host (after jax.distributed.initialize()): every process computes, process 0 writes
    lead = jax.process_index() == 0
    paths = [os.path.join(args.out, n) for n in ("sweep.json", "fig14.png", "monte_carlo.png")]
    if lead:
        check_output_folder(args.out)
        if os.path.isdir(args.out):
            check_outputs(paths, overwrite=args.force)
        os.makedirs(args.out, exist_ok=True)
    with all_or_nothing(paths if lead else []):  # a failed or interrupted run leaves none of them
        return _sweep(args, paths, lead)


def _sweep(args, paths, lead) -> int:
    import jax
    import numpy as np

    from .._plot import plot_monte_carlo, plot_sweep
    from .._tuning import Scenario, monte_carlo, one_at_a_time_sweep, sensitivities

    sc = Scenario(target=args.target, duration=args.duration)
    t0 = time.perf_counter()
    _progress(f"Fig. 14 sweep: 7 parameters at ±{args.spread * 100:g} % on {len(jax.devices())} device(s)")
    out = one_at_a_time_sweep(scenario=sc, spread=args.spread, keep_pressure=args.keep_pressure)
    m = out["metrics"]
    order = np.argsort(-m["steady_state_error_m"])
    for j in order:
        print(f"{out['labels'][j]:14s}: steady-state error {m['steady_state_error_m'][j] * 1e6:8.1f} µm, "
              f"peak {m['peak_voltage_V'][j] / 1e3:.3f} kV, start {m['start_radius_m'][j] * 100:.4f} cm")
    print(f"nominal: {float(out['nominal']['steady_state_error_m']) * 1e6:.1f} µm; most sensitive: "
          f"{out['labels'][order[0]].split()[0]} "
          f"({'nominal pressure kept' if args.keep_pressure else 'pressure re-set to the same start radius'})")
    result = {"scenario": sc.__dict__, "spread": args.spread, "keep_pressure": args.keep_pressure,
              "fig14": {"labels": out["labels"], **{k: v.tolist() for k, v in m.items()}},
              "nominal": {k: v.tolist() for k, v in out["nominal"].items()}}
    if lead:
        plot_sweep(paths[1], out["labels"], m["steady_state_error_m"], float(out["nominal"]["steady_state_error_m"]),
                   args.spread, duration=args.duration, overwrite=args.force)
    if args.samples:
        _progress(f"Monte Carlo: {args.samples} joint perturbations (seed {args.seed})")
        t1 = time.perf_counter()
        f, mc = monte_carlo(args.samples, jax.random.key(args.seed), scenario=sc, spread=args.spread,
                            keep_pressure=args.keep_pressure, progress=_progress)
        dt = time.perf_counter() - t1
        ok = mc["stable"] & (mc["peak_field_V_per_m"] < BREAKDOWN_FIELD)
        summary = {k: {"mean": float(np.nanmean(v)), "p5": float(np.nanpercentile(v, 5)),
                       "p95": float(np.nanpercentile(v, 95))}
                   for k, v in mc.items() if k in ("steady_state_error_m", "overshoot_m", "peak_voltage_V")}
        result["monte_carlo"] = {"samples": args.samples, "seed": args.seed, "seconds": dt,
                                 "fraction_stable_below_breakdown": float(np.mean(ok)), "summary": summary}
        print(f"Monte Carlo: {args.samples} loops in {dt:.1f} s ({dt / args.samples * 1e3:.2f} ms per loop); "
              f"{np.mean(ok) * 100:.2f} % stable and below the breakdown field; steady-state error "
              f"p5-p95 {summary['steady_state_error_m']['p5'] * 1e6:.1f}-"
              f"{summary['steady_state_error_m']['p95'] * 1e6:.1f} µm")
        if lead:
            plot_monte_carlo(paths[2], mc, args.spread, overwrite=args.force)
    if args.sensitivities:
        result["sensitivities"] = sensitivities(scenario=sc)
    if not lead:
        return 0
    _write_json(paths[0], result, args.force)
    print(f"wrote {', '.join(p for p in paths if os.path.exists(p))} in {time.perf_counter() - t0:.1f} s")
    return 0
