"""`jaxdea identify`."""

from __future__ import annotations

import argparse
import os
import sys
import time

from .._errors import JaxdeaError
from .._identify._optimise import OPTIMISERS
from .._misc import all_or_nothing, check_outputs
from ._args import (
    _add_record_options,
    _noise,
    _number,
    _progress,
    _record_options,
    add_output,
    add_seed,
)


def register(sub) -> None:
    p = sub.add_parser(
        "identify",
        help="fit the tube's parameters to records through the simulation (staged, with uncertainties)",
        description="Identify Θ1 (slow pressure ramp), Θ2 (voltage steps), ρ (current) and a joint refinement "
        "through the differentiable replay of the records, with forward-mode Jacobians; writes the SPEC §7 parameter "
        "file with standard errors, a Markdown report and one PNG of measured vs simulated per record. "
        "Records whose campaign is 'validation' are not fitted but scored (Table 2).",
        epilog="examples:\n  jaxdea identify rig-data/theta1-ramp.csv rig-data/theta2-*.csv --out tube.json\n"
        "  jaxdea identify rig-data/*.csv --stage theta2 --start tube.json --out tube2.json\n"
        "  jaxdea identify rig-data/theta*.csv --orders 1,2 --jacobian frozen --out tube.json",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("records", nargs="+", metavar="RECORD",
                   help="records (CSV or .mat); those whose campaign is 'validation' are scored, not fitted")
    _add_record_options(p)
    add_output(p, "PARAMS.json", "the parameter file to write; its report and figures go next to it")
    p.add_argument("--stage", choices=["theta1", "theta2", "rho", "joint", "all"], default="all",
                   help="one stage, or all four in turn (default)")
    p.add_argument("--optimizer", choices=list(OPTIMISERS), default="lm",
                   help="lm: MINPACK's Levenberg-Marquardt on the compiled Jacobians (default); trf: scipy's "
                   "trust region; lm-jax: jaxdea's Levenberg-Marquardt; optimistix: optimistix's "
                   "Levenberg-Marquardt, the whole fit one compiled loop; optax: Adam, then L-BFGS")
    p.add_argument("--params", "--start", dest="start", metavar="FILE",
                   help="the starting parameter file (default: Table 1 scaled by 1.2/0.8)")
    p.add_argument("--max-steps", "--steps", dest="max_steps", type=_number(minimum=1, integer=True), default=60,
                   help="the most optimiser iterations per stage (default 60)")
    p.add_argument("--fix", action="append", default=[], metavar="NAME",
                   help="a parameter to hold at its start value, by its name in the parameter file (repeatable), "
                   "e.g. --fix K1 (not determined by the paper's experiments); C1, C2, C3 are held together")
    p.add_argument("--radius-noise", type=_noise("length"), default=None, metavar="SIGMA",
                   help="the radius sensor's noise, e.g. 1um (default: the records' radius_noise_m, else estimated "
                   "from the records' second differences); "
                   "0: noise-free records, fitted to the nanometre and the noise estimated from the residual")
    p.add_argument("--current-noise", type=_noise("current"), default=None, metavar="SIGMA",
                   help="the current sensor's noise, e.g. 2uA (default: the records' current_noise_A, else estimated "
                   "from the records); "
                   "0: noise-free")
    p.add_argument("--jacobian", choices=["exact", "frozen"], default="frozen",
                   help="forward-mode Jacobian through the replay: through the integrator's frozen Jacobian "
                   "(default: the same residuals and optimum, about half the time), or exact (the derivative "
                   "of the replay as run)")
    p.add_argument("--orders", default=None, metavar="N,N|auto",
                   help="numbers of creep branches to fit in theta2 and the joint refinement, BIC chooses "
                   "(e.g. 1,2); auto: theta2 grows from 2 branches while the BIC falls, and the joint grows "
                   "one more at a time while the records ask for it and the BIC falls (default without "
                   "--params; with --params: the start's branches)")
    p.add_argument("--coordinates", choices=["log", "linear", "auto"], default="auto",
                   help="fit coordinates of K1 and the Yeoh constants: log K1, log Ca, Cb, Cg (SPEC); linear "
                   "(steps out of W > 0 refused); auto (default; theta1: linear from the ramp's static force "
                   "balance, or log then linear without one; joint: log, then a linear polish)")
    p.add_argument("--no-static-start", action="store_true",
                   help="theta1: do not start from the Yeoh constants of the ramp's static force balance (one "
                   "linear solve, used when it lowers the loss)")
    p.add_argument("--bootstrap", type=_number(minimum=0, integer=True), default=0, metavar="K",
                   help="check the standard errors by K parametric-bootstrap refits per stage (fresh sensor noise)")
    add_seed(p, "the bootstrap's noise")
    p.set_defaults(func=run)


def _fixed(names) -> tuple:
    """`--fix` names: the parameter file's (K1, C1, C2, C3, eta0, k, eta, eps_r, rho_s,
    rho_p) or the fit's own coordinates of the Yeoh block (Ca, Cb, Cg); C1, C2 and C3
    are held together, as the block they are fitted in."""
    import difflib

    file_names = ("K1", "C1", "C2", "C3", "eta0", "k", "eta", "eps_r", "rho_s", "rho_p")
    allowed = file_names + ("Ca", "Cb", "Cg")
    for name in names:
        if name not in allowed:
            close = difflib.get_close_matches(name, allowed, n=1, cutoff=0.6)
            hint = f" (did you mean {close[0]}?)" if close else ""
            raise JaxdeaError(f"--fix {name!r} is not a parameter's name{hint}; choose from {', '.join(file_names)}")
    yeoh = {n for n in names if n in ("C1", "C2", "C3")}
    if yeoh and yeoh != {"C1", "C2", "C3"}:
        raise JaxdeaError(f"--fix {', '.join(sorted(yeoh))}: the Yeoh constants are fitted as one block; "
                          "fix C1, C2 and C3 together, or none of them")
    return tuple(dict.fromkeys({"C1": "Ca", "C2": "Cb", "C3": "Cg"}.get(n, n) for n in names))


def _orders(text, start=None):
    if text is None:
        return None if start else "auto"
    if text == "auto":
        return "auto"
    try:
        orders = tuple(int(n) for n in text.split(","))
    except ValueError:
        raise JaxdeaError(f"--orders {text!r}: give numbers of creep branches separated by commas, e.g. 1,2") from None
    if not all(1 <= n <= 4 for n in orders):
        raise JaxdeaError(f"--orders {text!r}: each number of creep branches must lie in 1..4")
    return orders


# an rms residual (in units of the sensors' noise) above this is far from the noise floor
FAR_FROM_NOISE = 3.0


_NOISE_SOURCE = {"given": "from the command line", "metadata": "the records' metadata",
                 "records": "estimated from the records' second differences", "rig": "the virtual rig's sensors"}


def _outputs(args) -> tuple[str, list[str]]:
    """The report's and the figures' paths beside `--out`, refused where two records would
    share a figure or an output exists (without `--force`)."""
    if not args.out.endswith(".json"):
        raise JaxdeaError(f"--out {args.out!r} must end in .json (a parameter file)")
    stem = args.out[:-5]
    names = {}
    for p in args.records:
        name = os.path.splitext(os.path.basename(p))[0]
        if name in names:
            raise JaxdeaError(f"records {names[name]} and {p} share the name {name!r}, so their figures "
                              f"({stem}-{name}.png) would collide; rename one")
        names[name] = p
    report, figures = stem + "-report.md", [f"{stem}-{name}.png" for name in names]
    check_outputs([args.out, report, *figures], overwrite=args.force)
    return report, figures


def _weights(args, fit_recs) -> tuple[float, float, dict, bool]:
    """The sensors' noise the residuals are weighted by, where each came from, and whether
    the records are noise-free; said on the progress line."""
    from .._identify import NOISE_FREE, SENSOR_NOISE, sensor_noise

    sigma_radius, sigma_current, source = sensor_noise(fit_recs, args.radius_noise, args.current_noise,
                                                       explain=True)
    noise_free = sigma_radius <= NOISE_FREE * SENSOR_NOISE["radius_noise_m"]
    where = sorted({_NOISE_SOURCE[source["radius"]], _NOISE_SOURCE[source["current"]]})
    _progress(f"weights: radius σ = {sigma_radius * 1e6:.4g} µm, current σ = {sigma_current * 1e6:.4g} µA "
              f"({'; '.join(where)})"
              + ("; noise-free records: fitted to the nanometre" if noise_free else ""))
    return sigma_radius, sigma_current, source, noise_free


def _report_lines(args, tube, fits, fit_recs, rows, figures, weights, stages, seconds) -> list[str]:
    """The Markdown report: the parameters, the weights, each stage, the standard errors,
    the validation and the figures."""
    from .._params import params_to_dict

    sigma_radius, sigma_current, source, noise_free = weights
    lines = [f"# Identification report ({', '.join(stages)})", "",
             f"Records: {', '.join(r.path for r in fit_recs)}; optimizer {args.optimizer}; "
             f"{seconds:.1f} s.", "", "| parameter | value |", "|---|---|"]
    lines += [f"| {k} | {v} |" for k, v in params_to_dict(tube.params).items()]
    lines += ["", f"Weights: radius σ = {sigma_radius * 1e6:.4g} µm ({_NOISE_SOURCE[source['radius']]}), "
              f"current σ = {sigma_current * 1e6:.4g} µA ({_NOISE_SOURCE[source['current']]})"
              + (": noise-free records" if noise_free else "") + ".", "",
              "| stage | loss | rms weighted residual | iterations | seconds | stopped | not determined |",
              "|---|---|---|---|---|---|---|"]
    for f in fits:
        s = f.summary()
        lines.append(f"| {f.stage} | {f.loss:.6g} | {s['rms_weighted_residual']:.3g} | {f.iterations} | "
                     f"{f.seconds:.1f} | {f.stop_reason} | {', '.join(f.unidentifiable) or '-'} |")
    far = [f"{f.stage} ({f.summary()['rms_weighted_residual']:.3g} σ)" for f in fits
           if f.summary()["rms_weighted_residual"] > FAR_FROM_NOISE]
    if far:
        lines += ["", f"**Far from the noise floor:** {', '.join(far)}. The model, the sensors' noise levels or "
                  "the other stages' parameters are wrong there, and those standard errors are not to be trusted."]
    lines += ["", "Relative standard errors (last stage, Gauss–Newton at the sensors' noise):", ""]
    lines += [f"- {k}: {v:.3g}" for k, v in fits[-1].summary()["relative_std_error"].items()]
    if rows:
        lines += ["", "Validation (Table 2):", "", "| record | RMSE radius [µm] | RMSE current [µA] |", "|---|---|---|"]
        for row in rows:
            cur = f"{row['rmse_current_A'] * 1e6:.3f}" if "rmse_current_A" in row else "-"
            lines.append(f"| {row['record']} | {row['rmse_radius_m'] * 1e6:.3f} | {cur} |")
    lines += ["", "Measured vs identified:", ""] + [f"![{os.path.basename(p)}]({os.path.basename(p)})"
                                                   for p in figures]
    return lines


def _say_results(fits, rows, weights):
    """Each stage's loss and residual on stdout, a warning on stderr for one far from the
    noise floor, and the validation."""
    sigma_radius, sigma_current, _, noise_free = weights
    rms = [f.summary()["rms_weighted_residual"] for f in fits]
    for f, r in zip(fits, rms):
        print(f"{f.stage}: loss {f.loss:.6g}, rms residual {r:.3g} σ, {f.iterations} iterations, {f.seconds:.1f} s"
              + (f"; not determined: {', '.join(f.unidentifiable)}" if f.unidentifiable else "")
              + (f"; {f.stop_reason}" if f.stop_reason else ""))
        if r > FAR_FROM_NOISE:
            print(f"warning: {f.stage} ends {r:.3g} σ from the noise floor (rms residual in units of the "
                  "sensors' noise): the model, the sensors' noise levels or the other stages' parameters are "
                  "wrong, and its standard errors are not to be trusted", file=sys.stderr)
    if noise_free:
        print(f"noise-free records: the {fits[-1].stage} stage's rms residual is {rms[-1]:.3g} × the weights' σ "
              f"({sigma_radius * 1e9:.3g} nm, {sigma_current * 1e9:.3g} nA), the records' noise as the fit "
              f"estimates it")
    for row in rows:
        print(f"validation {row['record']}: RMSE radius {row['rmse_radius_m'] * 1e6:.3f} µm")


def run(args) -> int:
    from .._identify import identify, information_criteria, plot_fit, validation_rmse
    from .._misc import write_text
    from .._model import Tube
    from .._params import load_params, save_params
    from .._records import read_record

    report, figures = _outputs(args)
    fixed = _fixed(args.fix)
    orders = _orders(args.orders, args.start)
    records = [read_record(p, **_record_options(args)) for p in args.records]
    stages = ("theta1", "theta2", "rho", "joint") if args.stage == "all" else (args.stage,)
    start = Tube(load_params(args.start)) if args.start else None
    fit_recs = [r for r in records if not r.metadata.get("campaign", "").startswith("validation")]
    val_recs = [r for r in records if r.metadata.get("campaign", "").startswith("validation")]
    weights = _weights(args, fit_recs)
    t0 = time.perf_counter()
    tube, fits = identify(fit_recs, stages=stages, start=start, optimizer=args.optimizer,
                          sigma_radius=weights[0], sigma_current=weights[1],
                          max_steps=args.max_steps, progress=_progress, fixed=fixed,
                          jacobian=args.jacobian, bootstrap=args.bootstrap, seed=args.seed,
                          coordinates=args.coordinates, orders=orders, static=not args.no_static_start)
    last = fits[-1]
    extra = {"identification": {
        "stages": [f.summary() | information_criteria(f) for f in fits],
        "records": [r.path for r in fit_recs],
        "optimizer": args.optimizer,
        "start": args.start or "default_start (Table 1 scaled by 1.2/0.8)",
        "relative_std_error": last.summary()["relative_std_error"],
        "unidentifiable": last.unidentifiable,
    }}
    rows = []
    if val_recs:
        rows = validation_rmse(tube, val_recs)
        extra["identification"]["validation_rmse"] = rows
    lines = _report_lines(args, tube, fits, fit_recs, rows, figures, weights, stages, time.perf_counter() - t0)
    # the parameter file last; an interrupted or failed write leaves none of the three kinds
    with all_or_nothing([args.out, report, *figures]):
        for r, png in zip(records, figures):
            plot_fit(tube, r, png, overwrite=args.force)
        write_text(report, "\n".join(lines) + "\n", overwrite=args.force)
        save_params(args.out, tube.params, extra, overwrite=args.force)
    _say_results(fits, rows, weights)
    print(f"wrote {args.out}, {report} and {len(figures)} figures")
    return 0
