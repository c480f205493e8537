"""`jaxdea tune`."""

from __future__ import annotations

import argparse

from .. import units
from .._errors import JaxdeaError
from .._misc import all_or_nothing
from ..constants import BREAKDOWN_FIELD, PAPER_CQ, PAPER_DELTA
from ._args import (
    MAX_LOOP,
    MAX_PLANTS,
    _json_out,
    _number,
    _percent,
    _positive,
    _progress,
    _si_or_unit,
    _write_json,
    add_output,
    add_seed,
)


def register(sub) -> None:
    p = sub.add_parser(
        "tune",
        help="tune IDA-PBC (C_Q, delta) or the PID on cost (30) within the rig's limits, robustly over perturbed "
             "plants, on the loop that runs",
        epilog="examples:\n  jaxdea tune --out tuned.json\n"
               "  jaxdea tune --robust 10% --samples 64 --max-field 72V/um --on rig --out robust.json\n"
               "  jaxdea tune --controller pid --target 1.88cm --robust 10% --out pid.json\n"
               "  jaxdea tune --paper --method both --out fig12.json   # the paper's unconstrained problem (Fig. 12)",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--target", type=_positive("length"), default=units.parse("1.95cm"),
                   help="target radius (default 1.95cm)")
    p.add_argument("--prestretch", type=_positive("length"), default=units.parse("1.85cm"),
                   help="starting radius at u = 0 (sets the pressure; default 1.85cm)")
    p.add_argument("--rise", type=_positive("time"), default=units.parse("0.3s"),
                   help="rise of the reference (default 0.3s)")
    p.add_argument("--duration", type=_positive("time"), default=units.parse("3s"), help="t_f of cost (30)")
    p.add_argument("--controller", choices=["idapbc", "pid"], default="idapbc",
                   help="idapbc: tune C_Q and delta (the paper's problem); pid: tune kp, ki, kd")
    p.add_argument("--start-cq", type=_si_or_unit("capacitance"), default=3 * PAPER_CQ,
                   help="IDA-PBC start, F or e.g. 899nF (default 3x the paper's)")
    p.add_argument("--start-delta", type=_si_or_unit("resistance"), default=3 * PAPER_DELTA,
                   help="IDA-PBC start, Ohm or e.g. 279kOhm (default 3x the paper's)")
    p.add_argument("--start-kp", type=_number(minimum=0.0, strict=True), default=3e6, help="PID start, V/m")
    p.add_argument("--start-ki", type=_number(minimum=0.0, strict=True), default=9e7, help="PID start, V/(m s)")
    p.add_argument("--start-kd", type=_number(minimum=0.0, strict=True), default=3e3, help="PID start, V s/m")
    p.add_argument("--method", choices=["gradient", "nelder-mead", "both"], default="gradient",
                   help="gradient (default), the paper's Nelder-Mead, or both side by side")
    p.add_argument("--optimizer", choices=["lbfgs", "adam"], default="lbfgs",
                   help="gradient method: L-BFGS with a line search (default) or optax Adam")
    p.add_argument("--steps", "--max-steps", dest="steps", type=_number(minimum=1, integer=True), default=None,
                   help="L-BFGS iterations per barrier weight (default 30; --paper: iterations, default 60, "
                        "Nelder-Mead at most 4x as many evaluations)")
    p.add_argument("--paper", action="store_true",
                   help="the paper's problem instead: cost (30) of the continuous loop on the nominal tube, no "
                        "constraints (its optimum trips the rig's breakdown guard)")
    p.add_argument("--on", choices=["rig", "continuous"], default="rig",
                   help="the loop tuned: rig (default: 1 kHz sampled, amplifier, sensor noise from --seed, breakdown "
                        "guard, the observer) or continuous (the controller inside the vector field)")
    p.add_argument("--observer", choices=["luenberger", "ekf", "none"], default="luenberger",
                   help="IDA-PBC on the rig: the paper's Luenberger observer (default), the EKF, or the true state")
    p.add_argument("--robust", type=_percent, default=0.0,
                   help="tune over plants with every parameter within this spread (e.g. 10%%): the Fig. 14 set, or "
                        "--samples Monte Carlo plants; default the nominal tube alone")
    p.add_argument("--samples", type=_number(minimum=0, integer=True), default=0,
                   help="Monte Carlo tuning plants drawn from --seed (with --robust)")
    p.add_argument("--statistic", default="mean", metavar="S",
                   help="of the plants' costs: mean (default), quantile:0.95, cvar:0.9 (mean of the worst 10%%)")
    p.add_argument("--max-field", type=_positive("field"), default=units.parse("72V/um"),
                   help="peak electric field on every plant (default 72V/um, 0.9x the film's 80V/um)")
    p.add_argument("--max-voltage", type=_positive("voltage"), default=units.parse("10kV"),
                   help="peak commanded voltage (default 10kV, the amplifier's)")
    p.add_argument("--slew-rate", type=_positive("slew rate"), default=None,
                   help="peak voltage rate, e.g. 100kV/s (default: not constrained)")
    p.add_argument("--max-overshoot", type=_positive("length"), default=None,
                   help="peak overshoot of the radius, e.g. 20um (default: not constrained)")
    p.add_argument("--check-samples", type=_number(minimum=0, integer=True), default=1000,
                   help="fresh Monte Carlo plants (seed --seed + 1) the tuned, start and paper gains are checked on "
                        "(default 1000; 0: none)")
    p.add_argument("--check-spread", type=_percent, default=0.1,
                   help="their spread when tuning on the nominal tube (default 10%%; else --robust)")
    add_seed(p, "the rig's noise and of the tuning plants")
    add_output(p, "TUNED.json", "the result (JSON, with the history); its figure goes next to it")
    p.set_defaults(func=run)


def run(args) -> int:
    from .._tuning import Scenario

    js, png = _json_out(args.out, args.force)
    if args.duration > MAX_LOOP:
        raise JaxdeaError(f"--duration {args.duration:g}s: tuning runs the loop and its gradient at every step; "
                          f"at most {MAX_LOOP:g} s (the paper's cost (30) is over 3 s)")
    sc = Scenario(prestretch=args.prestretch, target=args.target, rise=args.rise, duration=args.duration)
    if args.paper:
        args.steps = args.steps or 60
        return _tune_paper(args, sc, js, png)
    args.steps = args.steps or 30
    if args.method != "gradient" or args.optimizer != "lbfgs":
        raise JaxdeaError(f"--method {args.method} --optimizer {args.optimizer}: these run the paper's unconstrained "
                          "problem; add --paper (the constrained tuning runs L-BFGS on a barrier objective)")
    return _tune_deployable(args, sc, js, png)


def _deployable_problem(args, sc):
    """The tuning problem the flags ask for: the controller and its start, the plants, the
    limits and the loop; said on the progress line."""
    from .._deploy import Limits, PlantSet, tuning_problem
    from .._tuning import idapbc_gains, pid_gains

    if args.samples > MAX_PLANTS or args.check_samples > MAX_PLANTS:
        raise JaxdeaError(f"--samples {args.samples}, --check-samples {args.check_samples}: at most {MAX_PLANTS:.0e}")
    limits = Limits(max_field=args.max_field, max_voltage=args.max_voltage, slew_rate=args.slew_rate,
                    max_overshoot=args.max_overshoot)
    if args.controller == "pid":
        controller, start, observer = pid_gains, {"kp": args.start_kp, "ki": args.start_ki, "kd": args.start_kd}, None
    else:
        controller, start = idapbc_gains, {"C_Q": args.start_cq, "delta": args.start_delta}
        observer = None if args.observer == "none" else args.observer
    if args.samples and not args.robust:
        raise JaxdeaError(f"--samples {args.samples}: give the spread of the plants too, e.g. --robust 10%")
    if not args.robust:
        plants = PlantSet.nominal()
    elif args.samples:
        plants = PlantSet.monte_carlo(args.samples, args.seed, args.robust)
    else:
        plants = PlantSet.corners(args.robust)
    problem = tuning_problem(sc, controller=controller, names=tuple(start), plants=plants, limits=limits,
                             loop=args.on, observer=observer, noise=args.on == "rig", statistic=args.statistic,
                             seed=args.seed)
    where = f"the virtual rig ({observer or 'true state'})" if args.on == "rig" else "the continuous loop"
    _progress(f"tuning {args.controller} on {where}, {plants.label}, {args.statistic} of cost (30), from "
              + ", ".join(f"{k} = {v:.4g}" for k, v in start.items()))
    return problem, start, plants, limits, observer


def _check_gains(args, problem, gains):
    """Each set of gains on a fresh Monte Carlo batch (`--check-samples`): the plant set,
    each one's metrics and their summary."""
    from .._deploy import PlantSet, check_summary, evaluate_gains

    checks, summaries, check = {}, {}, None
    if args.check_samples:
        spread = args.robust or args.check_spread
        check = PlantSet.monte_carlo(args.check_samples, args.seed + 1, spread)
        for name, v in gains.items():
            _progress(f"checking the {name} gains on {check.label}")
            m = evaluate_gains(problem, v, check)
            checks[name] = m
            summaries[name] = check_summary(m)
            s = summaries[name]
            print(f"check, {name}: cost p50 {s['cost_p50']:.4g}, p95 {s['cost_p95']:.4g}; worst steady-state error "
                  f"{s['worst_steady_state_error_m'] * 1e6:.3g} um; tripped {s['fraction_tripped']:.2%}, unstable "
                  f"{s['fraction_unstable']:.2%}; peak field {s['max_peak_field_V_per_m'] / 1e6:.3g} V/um")
    return check, checks, summaries


def _tune_deployable(args, sc, js, png) -> int:
    import numpy as np

    from .._deploy import evaluate_gains, statistic, tune_deployable
    from .._plot import plot_deployable_tuning

    problem, start, plants, limits, observer = _deployable_problem(args, sc)
    r = tune_deployable(problem, start, steps=args.steps, progress=_progress)
    print(f"tuned: {args.statistic} of cost (30) {r.statistic:.6g} (start {r.start_statistic:.6g}) at "
          + ", ".join(f"{k} = {v:.5g}" for k, v in r.values.items())
          + "; margins " + ", ".join(f"{c} {m:.1%}" for c, m in r.margins.items())
          + f"; {r.evaluations} evaluations, {r.seconds:.1f} s (+ {r.compile_seconds:.1f} s compiling)")
    gains = {"tuned": r.values, "start": start}
    if args.controller == "idapbc":
        gains["paper"] = {"C_Q": PAPER_CQ, "delta": PAPER_DELTA}
    on_tuning = {}
    for name, v in gains.items():
        m = evaluate_gains(problem, v)
        on_tuning[name] = {"statistic": float(statistic(m["cost"], args.statistic)), "margins": m["margins"],
                           "tripped": int(np.sum(m["tripped"])), "values": v}
    check, checks, summaries = _check_gains(args, problem, gains)
    with all_or_nothing([js, png]):
        plot_deployable_tuning(png, r.history, checks, {"max_field": float(limits.max_field),
                                                         "breakdown_field": BREAKDOWN_FIELD},
                               overwrite=args.force)
        _write_json(js, {"scenario": sc.__dict__, "controller": args.controller, "loop": args.on,
                         "observer": observer, "noise_seed": args.seed,
                         "limits": {**limits.as_dict(),
                                    "method": "log barrier (interior point), optax L-BFGS per barrier weight"},
                         "tuning_plants": {"label": plants.label, "n": len(plants), "statistic": args.statistic},
                         "tuned": {"values": r.values, "statistic": r.statistic, "start_statistic": r.start_statistic,
                                   "margins": r.margins, "evaluations": r.evaluations, "seconds": r.seconds,
                                   "compile_seconds": r.compile_seconds, "history": r.history},
                         "on_tuning_plants": on_tuning,
                         "check": {"plants": checks and check.label, "summary": summaries,
                                   "cost": {k: m["cost"].tolist() for k, m in checks.items()}}}, args.force)
    print(f"wrote {js} and {png}")
    return 0


def _tune_paper(args, sc, js, png) -> int:
    from .._plot import plot_tuning_history
    from .._tuning import idapbc_gains, pid_gains, tune

    if args.controller == "pid":
        controller, start = pid_gains, {"kp": args.start_kp, "ki": args.start_ki, "kd": args.start_kd}
    else:
        controller, start = idapbc_gains, {"C_Q": args.start_cq, "delta": args.start_delta}
    methods = ["gradient", "nelder-mead"] if args.method == "both" else [args.method]
    results = {}
    for m in methods:
        _progress(f"tuning {args.controller} by {m} from " + ", ".join(f"{k} = {v:.4g}" for k, v in start.items()))
        r = tune(sc, start=start, controller=controller, method=m, optimizer=args.optimizer, steps=args.steps,
                 progress=_progress)
        results[m] = r
        print(f"{m}: cost {r.cost:.8g} at " + ", ".join(f"{k} = {v:.5g}" for k, v in r.values.items()) +
              f" after {r.forward_evaluations:.0f} forward-run equivalents ({r.seconds:.1f} s; a gradient costs "
              f"{r.gradient_cost_ratio:.2f} forward runs)")
    if args.controller == "idapbc":
        print(f"paper: C_Q = {PAPER_CQ:.5g} F, delta = {PAPER_DELTA:.5g} Ohm")
    paper = {"C_Q": PAPER_CQ, "delta": PAPER_DELTA} if args.controller == "idapbc" else None
    with all_or_nothing([js, png]):
        plot_tuning_history(png, {m: r.history for m, r in results.items()}, list(start), paper,
                            overwrite=args.force)
        _write_json(js, {"scenario": sc.__dict__, "controller": args.controller, "start": start,
                         "paper": {"C_Q": PAPER_CQ, "delta": PAPER_DELTA},
                         "results": {m: {**r.values, "values": r.values, "cost": r.cost,
                                         "forward_evaluations": r.forward_evaluations, "seconds": r.seconds,
                                         "gradient_cost_ratio": r.gradient_cost_ratio,
                                         "corrections": r.corrections, "history": r.history}
                                     for m, r in results.items()}}, args.force)
    print(f"wrote {js} and {png}")
    return 0
