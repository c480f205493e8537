"""The `jaxdea` command line. Every value takes a unit (`107.4mmHg`, `5kV`, `1.95cm`,
`20ms`, `10s`, `1kHz`); every `--out` refuses to overwrite unless `--force`."""

from __future__ import annotations

import argparse
import math
import os
import sys
import time

from . import units
from ._cache import enable_compilation_cache
from ._errors import JaxdeaError
from ._misc import all_or_nothing, check_output_folder, check_outputs
from .constants import BREAKDOWN_FIELD, MMHG, PAPER_CQ, PAPER_DELTA

EPILOG_MAIN = """\
examples:
  jaxdea reproduce --quick --out first-look
  jaxdea simulate --pressure 107.4mmHg --voltage 5kV --rise 20ms --duration 10s --out run.csv
  jaxdea simulate --inputs run.csv --params tube.json --out replay.csv
  jaxdea statics --pressure 107.4mmHg
  jaxdea rig all --out rig-data --seed 0
  jaxdea control --controller idapbc --target 1.95cm --prestretch 1.85cm --rise 0.3s --out run.csv
  jaxdea heartbeat --rate 75bpm --voltage 4.5kV --lead 30ms --optimize --out heart

Run 'jaxdea COMMAND --help' for the options of one command.
Compiled programs are kept in ~/.cache/jaxdea/jax, so a repeated command starts at once
(JAXDEA_COMPILATION_CACHE=DIR moves the folder, JAXDEA_COMPILATION_CACHE=0 turns it off).
"""


def _quantity(dimension, *, minimum: float | None = None, strict: bool = False,
              maximum: tuple[float, str] | None = None):
    """A value with a unit of `dimension`, checked at parse time: finite, at least
    (`strict`: above) `minimum`, and at most `maximum = (value, what it is)` where given."""

    def parse(text):
        try:
            value = units.parse(text, dimension)
        except units.UnitError as e:
            raise argparse.ArgumentTypeError(str(e)) from None
        value = _check_range(text, value, minimum, strict)
        if maximum is not None and value > maximum[0]:
            raise argparse.ArgumentTypeError(f"{text!r} is above {maximum[1]}")
        return value

    parse.__name__ = dimension
    return parse


def _positive(dimension):
    return _quantity(dimension, minimum=0.0, strict=True)


def _nonnegative(dimension):
    return _quantity(dimension, minimum=0.0)


def _noise(dimension):
    """A sensor's noise: a value with a unit of `dimension` ≥ 0, or a bare 0 (noise-free,
    in any unit)."""
    nonnegative = _nonnegative(dimension)

    def parse(text):
        try:
            if float(text) == 0.0:
                return 0.0
        except ValueError:
            pass
        return nonnegative(text)

    parse.__name__ = dimension
    return parse


def _check_range(text, value, minimum, strict):
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite value")
    if minimum is not None and (value <= minimum if strict else value < minimum):
        raise argparse.ArgumentTypeError(f"{text!r} must be {'>' if strict else '>='} {minimum:g}")
    return value


def _number(*, minimum: float | None = None, strict: bool = False, integer: bool = False):
    """A plain number (a gain, a count), finite and at least (`strict`: above) `minimum`."""

    def parse(text):
        try:
            value = int(text) if integer else float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not {'an integer' if integer else 'a number'}") from None
        return _check_range(text, value, minimum, strict)

    parse.__name__ = "integer" if integer else "number"
    return parse


_seed = _number(minimum=0, integer=True)  # a random seed: an integer >= 0
# the rig amplifier's range, the bound of every voltage it is asked for
_AMPLIFIER_MAX = (10e3, "the 10 kV the rig's amplifier gives")


def _mapping(kind: str):
    """`KEY=VALUE` (one entry of a repeatable option)."""

    def parse(text):
        key, sep, value = text.partition("=")
        if not sep or not key.strip() or not value.strip():
            raise argparse.ArgumentTypeError(f"{text!r} is not {kind}")
        return key.strip(), value.strip()

    parse.__name__ = kind
    return parse


def _add_record_options(p) -> None:
    """How to read a rig's own export: separators, encoding, column names and units."""
    p.add_argument("--encoding", default=None, metavar="NAME",
                   help="the records' text encoding (default UTF-8, with or without a byte-order mark; "
                        "cp1252 for Excel's plain CSV)")
    p.add_argument("--sep", default=",", metavar="CHAR", help="the records' column separator (default ',')")
    p.add_argument("--decimal", default=".", metavar="CHAR", help="the records' decimal mark (default '.')")
    p.add_argument("--rename", type=_mapping("COLUMN=NAME"), action="append", default=[], metavar="COLUMN=NAME",
                   help="a column of the export (or a .mat file's variable) that holds one of the record's "
                        "columns, e.g. --rename 'R [mm]=radius_m' or --rename yout.time=time_s; repeatable")
    p.add_argument("--units", type=_mapping("NAME=UNIT"), action="append", default=[], metavar="NAME=UNIT",
                   help="the unit of a column that is not SI, e.g. --units radius_m=mm; repeatable")
    p.add_argument("--metadata", type=_mapping("KEY=VALUE"), action="append", default=[], metavar="KEY=VALUE",
                   help="a metadata line the records lack, e.g. --metadata sample_rate_hz=1000; repeatable")


def _record_options(args) -> dict:
    return {"encoding": args.encoding, "sep": args.sep, "decimal": args.decimal,
            "rename": dict(args.rename), "units": dict(args.units), "metadata": dict(args.metadata)}


# the longest closed loop a tuning step or a sweep member runs (a sweep holds thousands)
MAX_LOOP = 30.0
# the most Monte-Carlo plants one sweep runs (each a compiled loop: about an hour per million)
MAX_PLANTS = 1_000_000
# the most beats one heartbeat study simulates
MAX_BEATS = 1000

# the most samples one run keeps (its states, the record and the figure: about a gigabyte)
MAX_SAMPLES = 10_000_000


def _check_samples(duration: float, rate: float, what: str = "the run") -> None:
    """Refuse a run too long to hold in memory, before any work."""
    n = duration * rate
    if n > MAX_SAMPLES:
        raise JaxdeaError(f"--duration {duration:g}s at {rate:g} Hz is {n:.3g} samples for {what}; at most "
                          f"{MAX_SAMPLES:.0e} fit in memory: shorten the run or lower the rate")


def _out_paths(out: str, force: bool, suffixes=(".png",)):
    """The output file and its siblings (PNG...); refuse to overwrite unless forced."""
    stem, ext = os.path.splitext(out)
    if ext.lower() != ".csv":
        raise JaxdeaError(f"--out {out!r} must end in .csv (a record); its figure goes next to it")
    paths = [out] + [stem + s for s in suffixes]
    check_outputs(paths, overwrite=force)
    return paths


_STARTED = [time.perf_counter()]  # when the command began (reset by main)


def _progress(msg: str) -> None:
    """A progress line on stderr, with the time since the command began."""
    print(f"[jaxdea {time.perf_counter() - _STARTED[0]:6.1f} s] {msg}", file=sys.stderr, flush=True)


def cmd_simulate(args) -> int:
    import jax
    import numpy as np

    from ._inputs import Constant, PiecewiseLinear, rate_limited_step
    from ._model import Tube
    from ._params import TubeParams, load_params
    from ._plot import plot_record
    from ._records import read_record, record_from_trajectory, write_record
    from ._simulate import SolverOptions, simulate

    out, png = _out_paths(args.out, args.force)
    params = load_params(args.params) if args.params is not None else TubeParams()
    tube = Tube(params)
    if args.inputs:
        rec = read_record(args.inputs, **_record_options(args))
        ts = np.asarray(rec.time)
        pressure = PiecewiseLinear(ts, rec.pressure)
        voltage = PiecewiseLinear(ts, rec.voltage)
        source = f"replay of {args.inputs}"
    else:
        _check_samples(args.duration, args.rate)
        n = int(round(args.duration * args.rate))
        ts = np.arange(n + 1) / args.rate
        pressure = Constant(args.pressure)
        if args.voltage and not args.allow_pull_in:
            from ._statics import pull_in

            pi = pull_in(tube, args.pressure)
            if abs(args.voltage) >= float(pi.voltage):
                raise JaxdeaError(
                    f"--voltage {units.format(args.voltage, 'voltage')} is beyond the pull-in voltage "
                    f"{units.format(pi.voltage, 'voltage')} at {units.format(args.pressure, 'pressure')}: "
                    "the tube has no equilibrium there and expands without bound (electromechanical "
                    f"instability). Allowed: below {units.format(pi.voltage, 'voltage')}, or add "
                    "--allow-pull-in to simulate the runaway anyway")
        voltage = rate_limited_step(args.voltage, args.step_at, args.rise) if args.voltage else Constant(0.0)
        source = (f"P={units.format(args.pressure, 'pressure')}, u={units.format(args.voltage, 'voltage')} "
                  f"step at {args.step_at:g}s with {units.format(args.rise, 'time', 'ms')} rise")
    options = SolverOptions(method=args.method, rtol=args.rtol, atol=args.rtol)
    _progress(f"simulating {source} over {ts[-1] - ts[0]:g} s ({len(ts)} samples); "
              "the first run compiles (~10 s)")
    t0 = time.perf_counter()
    traj = simulate(tube, pressure, voltage, ts, options=options)
    jax.block_until_ready(traj.radius)
    _progress(f"done in {time.perf_counter() - t0:.1f} s, {int(traj.num_steps)} solver steps "
              f"({int(traj.num_rejected)} rejected)")
    C = jax.vmap(tube.capacitance)(traj.states[:, 0])
    Rs = jax.vmap(tube.series_resistance)(traj.states[:, 0])
    meta = {
        "campaign": "simulate",
        "sample_rate_hz": f"{args.rate:g}" if not args.inputs else rec.metadata.get("sample_rate_hz", ""),
        "tube": args.params or "table1",
        "source": source,
        "solver": f"{options.method} rtol=atol={options.rtol:g}",
    }
    record = record_from_trajectory(traj, meta)
    with all_or_nothing([out, png]):
        plot_record(record, png, title=source, overwrite=args.force)
        write_record(out, record, overwrite=args.force)
    R = np.asarray(traj.radius)
    print(f"radius   {units.format(R[0], 'length', 'cm')} -> {units.format(R[-1], 'length', 'cm')} "
          f"(max {units.format(R.max(), 'length', 'cm')})")
    print(f"current  peak {units.format(np.abs(np.asarray(traj.current)).max(), 'current', 'uA')}")
    print(f"C(r)     {float(C.min()) * 1e9:.4g}–{float(C.max()) * 1e9:.4g} nF;  "
          f"R_s(r) {float(Rs.min()) / 1e3:.4g}–{float(Rs.max()) / 1e3:.4g} kΩ")
    print(f"wrote    {out}, {png}")
    return 0


def cmd_statics(args) -> int:
    from ._model import Tube
    from ._params import TubeParams, load_params
    from ._statics import equilibrium, pull_in

    tube = Tube(load_params(args.params) if args.params is not None else TubeParams())
    _progress(f"equilibrium at {units.format(args.pressure, 'pressure')}, {units.format(args.voltage, 'voltage')}")
    x = equilibrium(tube, args.pressure, args.voltage)
    R = float(x[0] + tube.geometry.r0)
    print(f"equilibrium at P={units.format(args.pressure, 'pressure')}, u={units.format(args.voltage, 'voltage')}: "
          f"R = {units.format(R, 'length', 'cm')}, C = {float(tube.capacitance(x[0])) * 1e9:.4g} nF")
    _progress("pull-in voltage (the largest voltage with an equilibrium)")
    pi = pull_in(tube, args.pressure)
    print(f"pull-in at P={units.format(args.pressure, 'pressure')}: u = {units.format(pi.voltage, 'voltage')}, "
          f"R = {units.format(pi.radius, 'length', 'cm')}")
    return 0


def _si_or_unit(dimension):
    """A bare number in SI units (`2.9973e-7`) or a value with a unit (`299.73nF`)."""

    def parse(text):
        try:
            value = float(text)
        except ValueError:
            try:
                value = units.parse(text, dimension)
            except units.UnitError as e:
                raise argparse.ArgumentTypeError(str(e)) from None
        return _check_range(text, value, 0.0, True)

    parse.__name__ = dimension
    return parse


def cmd_control(args) -> int:
    import jax
    import numpy as np

    from ._control import (
        IDAPBC,
        PID,
        SampledController,
        SmoothStep,
        run_on_rig,
        simulate_closed_loop,
        step_metrics,
    )
    from ._inputs import Constant
    from ._model import Tube
    from ._observe import EKF, Luenberger
    from ._params import TubeParams, load_params
    from ._plot import plot_record
    from ._records import Record, write_record
    from ._rig import VirtualRig
    from ._statics import prestretch_pressure, pull_in

    if args.controller == "pid" and (args.integral or args.compensate_creep or args.pressure_feedforward):
        raise JaxdeaError("--integral, --compensate-creep and --pressure-feedforward are IDA-PBC options")
    if args.voltage_offset != 0.0 and args.mode != "continuous":
        raise JaxdeaError("--voltage-offset is a continuous-mode disturbance (the rig's amplifier has none)")
    if args.compensate_creep and args.mode == "rig" and args.observer in ("luenberger", "extended"):
        raise JaxdeaError("--compensate-creep needs estimates of the creep states: use --observer ekf (or none)")
    _check_samples(args.duration, 1000.0, "the loop at its 1 kHz output")
    paths = _out_paths(args.out, args.force, (".png", ".json"))
    model = Tube(load_params(args.params) if args.params is not None else TubeParams())
    plant = Tube(load_params(args.tube) if args.tube else model.params)
    # the pre-stretch is set by the measured radius (SPEC §5): the plant's own pressure
    P = float(prestretch_pressure(plant, args.prestretch))
    pi = pull_in(model, P)
    if not args.target < float(pi.radius):
        raise JaxdeaError(f"--target {args.target * 100:.4g}cm is at or beyond the pull-in radius "
                          f"{float(pi.radius) * 100:.4g} cm at {P / MMHG:.4g} mmHg")
    ref = SmoothStep(args.prestretch, args.target, args.step_at, args.rise)
    P_plant = P
    if args.pressure_step != 0.0:
        P_plant = Constant(P) + SmoothStep(0.0, args.pressure_step, args.pressure_step_at, args.pressure_step_rise)
    if args.controller == "idapbc":
        k_i = IDAPBC.integral_gain(model, args.target, args.cq, args.integral_bandwidth) if args.integral else None
        # in continuous mode the feed-forward reads the plant's (noise-free) pressure directly
        P_law = P_plant if (args.pressure_feedforward and args.mode == "continuous") else P
        law = IDAPBC(model, ref, P_law, C_Q=args.cq, delta=args.delta, k_i=k_i,
                     compensate_creep=args.compensate_creep)
        law.check_reachable(np.linspace(0.0, args.duration, 64))
    else:
        law = PID(args.kp, args.ki, args.kd, ref, u_max=args.u_max, feedforward=args.feedforward,
                  tube=model, pressure=P)
    _progress(f"{args.controller} {args.mode} loop: R {args.prestretch * 100:.4g} -> {args.target * 100:.4g} cm "
              f"(rise {args.rise:g} s) at P = {P / MMHG:.4g} mmHg for {args.duration:g} s")
    t0 = time.perf_counter()
    meta = {"campaign": f"closed-loop-{args.controller}", "mode": args.mode, "sample_rate_hz": "1000",
            "controller": args.controller, "pressure_Pa": repr(P)}
    if args.mode == "continuous":
        run = simulate_closed_loop(plant, law, P_plant, args.duration, u_limits=(0.0, args.u_max),
                                   voltage_disturbance=args.voltage_offset or None)
        cols = {}
    else:
        observer = None
        if args.observer in ("luenberger", "extended"):
            observer = Luenberger.design(model, args.target, P, 1e-3, use_current=args.use_current,
                                         nonlinear_prediction=args.observer == "extended")
        elif args.observer == "ekf":
            observer = EKF.design(model, 1e-3)
        rig = VirtualRig(tube=plant)
        run = run_on_rig(rig, SampledController(law, observer, pressure_feedforward=args.pressure_feedforward),
                         P_plant, args.duration, key=jax.random.key(args.seed))
        meta.update(seed=str(args.seed), observer=args.observer, voltage_hold="zoh")
        cols = {"true_radius_m": np.asarray(run.radius)}
    run = jax.tree_util.tree_map(lambda a: np.asarray(a) if hasattr(a, "shape") else a, run)
    if not np.all(np.isfinite(run.radius)):
        raise JaxdeaError("the closed loop diverged (non-finite state); lower the gains or the target")
    R = run.measured_radius if run.measured_radius is not None else run.radius
    columns = {"time_s": run.ts, "pressure_Pa": run.pressure, "voltage_V": run.voltage, "radius_m": R,
               "current_A": run.current, "reference_m": run.reference, **cols}
    record = Record(columns=columns, metadata=meta)
    m = step_metrics(run)
    if run.tripped is not None:
        m["breakdown_guard_tripped"] = bool(np.any(run.tripped))
    if args.pressure_step != 0.0:
        ts = np.asarray(run.ts)
        before = (ts > args.pressure_step_at - 0.2) & (ts < args.pressure_step_at)
        end = args.pressure_step_at + args.pressure_step_rise
        after = ts > end + 0.5 * (args.duration - end)
        if before.any() and after.any():
            m["radius_shift_after_pressure_step_m"] = float(run.radius[after].mean() - run.radius[before].mean())
            m["peak_radius_move_after_pressure_step_m"] = float(
                np.max(np.abs(run.radius[ts >= args.pressure_step_at] - run.radius[before].mean())))
    with all_or_nothing(paths):
        plot_record(record, paths[1], f"{args.controller} ({args.mode}) to {args.target * 100:.4g} cm",
                    overwrite=args.force)
        write_record(paths[0], record, overwrite=args.force)
        _write_json(paths[2], {"metrics": m, "pressure_Pa": P, "target_m": args.target,
                               "controller": args.controller, "mode": args.mode}, args.force)
    settle = (f"{m['settling_time_s']:.3f} s" if np.isfinite(m["settling_time_s"])
              else "not within the run (creep residue, Remark 6)")
    print(f"settling (2 %): {settle}; overshoot {m['overshoot_percent']:.2f} %; steady-state error "
          f"{m['steady_state_error_m'] * 1e6:.2f} µm; peak voltage {m['peak_voltage_V'] / 1e3:.3f} kV; "
          f"{'stable' if m['stable'] else 'NOT STABLE'}"
          + ("; BREAKDOWN GUARD TRIPPED" if m.get("breakdown_guard_tripped") else ""))
    if "radius_shift_after_pressure_step_m" in m:
        print(f"pressure change {args.pressure_step / MMHG:+.4g} mmHg at {args.pressure_step_at:g} s: radius "
              f"moved {m['radius_shift_after_pressure_step_m'] * 1e6:+.1f} µm (peak "
              f"{m['peak_radius_move_after_pressure_step_m'] * 1e6:.1f} µm)")
    print(f"wrote {', '.join(paths)} in {time.perf_counter() - t0:.1f} s")
    return 0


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


def cmd_identify(args) -> int:
    from ._identify import (
        NOISE_FREE,
        SENSOR_NOISE,
        identify,
        information_criteria,
        plot_fit,
        sensor_noise,
        validation_rmse,
    )
    from ._misc import write_text
    from ._model import Tube
    from ._params import load_params, params_to_dict, save_params
    from ._records import read_record

    if not args.out.endswith(".json"):
        raise JaxdeaError(f"--out {args.out!r} must end in .json (a parameter file)")
    stem = args.out[:-5]
    report = stem + "-report.md"
    names = {}
    for p in args.records:
        name = os.path.splitext(os.path.basename(p))[0]
        if name in names:
            raise JaxdeaError(f"records {names[name]} and {p} share the name {name!r}, so their figures "
                              f"({stem}-{name}.png) would collide; rename one")
        names[name] = p
    figures = [f"{stem}-{name}.png" for name in names]
    check_outputs([args.out, report, *figures], overwrite=args.force)
    fixed = _fixed(args.fix)
    orders = _orders(args.orders, args.start)
    records = [read_record(p, **_record_options(args)) for p in args.records]
    stages = ("theta1", "theta2", "rho", "joint") if args.stage == "all" else (args.stage,)
    start = Tube(load_params(args.start)) if args.start else None
    fit_recs = [r for r in records if not r.metadata.get("campaign", "").startswith("validation")]
    val_recs = [r for r in records if r.metadata.get("campaign", "").startswith("validation")]
    sigma_radius, sigma_current, source = sensor_noise(fit_recs, args.radius_noise, args.current_noise,
                                                       explain=True)
    noise_free = sigma_radius <= NOISE_FREE * SENSOR_NOISE["radius_noise_m"]
    where = sorted({_NOISE_SOURCE[source["radius"]], _NOISE_SOURCE[source["current"]]})
    _progress(f"weights: radius σ = {sigma_radius * 1e6:.4g} µm, current σ = {sigma_current * 1e6:.4g} µA "
              f"({'; '.join(where)})"
              + ("; noise-free records: fitted to the nanometre" if noise_free else ""))
    t0 = time.perf_counter()
    tube, fits = identify(fit_recs, stages=stages, start=start, optimizer=args.optimizer,
                          sigma_radius=sigma_radius, sigma_current=sigma_current,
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
    lines = [f"# Identification report ({', '.join(stages)})", "",
             f"Records: {', '.join(r.path for r in fit_recs)}; optimizer {args.optimizer}; "
             f"{time.perf_counter() - t0:.1f} s.", "", "| parameter | value |", "|---|---|"]
    pd = params_to_dict(tube.params)
    for k, v in pd.items():
        lines.append(f"| {k} | {v} |")
    lines += ["", f"Weights: radius σ = {sigma_radius * 1e6:.4g} µm ({_NOISE_SOURCE[source['radius']]}), "
              f"current σ = {sigma_current * 1e6:.4g} µA ({_NOISE_SOURCE[source['current']]})"
              + (": noise-free records" if noise_free else "") + ".", "",
              "| stage | loss | rms weighted residual | iterations | seconds | stopped | not determined |",
              "|---|---|---|---|---|---|---|"]
    for f in fits:
        s = f.summary()
        lines.append(f"| {f.stage} | {f.loss:.6g} | {s['rms_weighted_residual']:.3g} | {f.iterations} | "
                     f"{f.seconds:.1f} | {f.stop_reason} | {', '.join(f.unidentifiable) or '-'} |")
    rms = [f.summary()["rms_weighted_residual"] for f in fits]
    far = [f"{f.stage} ({r:.3g} σ)" for f, r in zip(fits, rms) if r > FAR_FROM_NOISE]
    if far:
        lines += ["", f"**Far from the noise floor:** {', '.join(far)}. The model, the sensors' noise levels or "
                  "the other stages' parameters are wrong there, and those standard errors are not to be trusted."]
    lines += ["", "Relative standard errors (last stage, Gauss–Newton at the sensors' noise):", ""]
    lines += [f"- {k}: {v:.3g}" for k, v in last.summary()["relative_std_error"].items()]
    if rows:
        lines += ["", "Validation (Table 2):", "", "| record | RMSE radius [µm] | RMSE current [µA] |", "|---|---|---|"]
        for row in rows:
            cur = f"{row['rmse_current_A'] * 1e6:.3f}" if "rmse_current_A" in row else "-"
            lines.append(f"| {row['record']} | {row['rmse_radius_m'] * 1e6:.3f} | {cur} |")
    lines += ["", "Measured vs identified:", ""] + [f"![{os.path.basename(p)}]({os.path.basename(p)})"
                                                   for p in figures]
    # the parameter file last; an interrupted or failed write leaves none of the three kinds
    with all_or_nothing([args.out, report, *figures]):
        for r, png in zip(records, figures):
            plot_fit(tube, r, png, overwrite=args.force)
        write_text(report, "\n".join(lines) + "\n", overwrite=args.force)
        save_params(args.out, tube.params, extra, overwrite=args.force)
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
              f"({sigma_radius * 1e9:.3g} nm, {sigma_current * 1e9:.3g} nA), the records' noise as the fit estimates it")
    for row in rows:
        print(f"validation {row['record']}: RMSE radius {row['rmse_radius_m'] * 1e6:.3f} µm")
    print(f"wrote {args.out}, {report} and {len(figures)} figures")
    return 0


def _write_json(path, data, force):
    import json

    from ._misc import write_text

    write_text(path, json.dumps(data, indent=2, allow_nan=True) + "\n", overwrite=force)


def _json_out(out: str, force: bool):
    if not out.endswith(".json"):
        raise JaxdeaError(f"--out {out!r} must end in .json; the PNG goes next to it")
    paths = [out, out[:-5] + ".png"]
    check_outputs(paths, overwrite=force)
    return paths


def cmd_tune(args) -> int:
    from ._tuning import Scenario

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


def _tune_deployable(args, sc, js, png) -> int:
    import numpy as np

    from ._deploy import (
        Limits,
        PlantSet,
        check_summary,
        evaluate_gains,
        statistic,
        tune_deployable,
        tuning_problem,
    )
    from ._plot import plot_deployable_tuning
    from ._tuning import idapbc_gains, pid_gains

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
    checks, summaries = {}, {}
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
    from ._plot import plot_tuning_history
    from ._tuning import idapbc_gains, pid_gains, tune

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
        plot_tuning_history(png, results, list(start), paper, overwrite=args.force)
        _write_json(js, {"scenario": sc.__dict__, "controller": args.controller, "start": start,
                         "paper": {"C_Q": PAPER_CQ, "delta": PAPER_DELTA},
                         "results": {m: {**r.values, "values": r.values, "cost": r.cost,
                                         "forward_evaluations": r.forward_evaluations, "seconds": r.seconds,
                                         "gradient_cost_ratio": r.gradient_cost_ratio,
                                         "corrections": r.corrections, "history": r.history}
                                     for m, r in results.items()}}, args.force)
    print(f"wrote {js} and {png}")
    return 0


def cmd_sweep(args) -> int:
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

    from ._plot import plot_monte_carlo, plot_sweep
    from ._tuning import Scenario, monte_carlo, one_at_a_time_sweep, sensitivities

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
          f"{out['labels'][order[0]].split()[0]} ({'nominal pressure kept' if args.keep_pressure else 'pressure re-set to the same start radius'})")
    result = {"scenario": sc.__dict__, "spread": args.spread, "keep_pressure": args.keep_pressure,
              "fig14": {"labels": out["labels"], **{k: v.tolist() for k, v in m.items()}},
              "nominal": {k: v.tolist() for k, v in out["nominal"].items()}}
    if lead:
        plot_sweep(paths[1], out["labels"], m["steady_state_error_m"], float(out["nominal"]["steady_state_error_m"]),
                   args.spread, overwrite=args.force)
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
              f"p5-p95 {summary['steady_state_error_m']['p5'] * 1e6:.1f}-{summary['steady_state_error_m']['p95'] * 1e6:.1f} µm")
        if lead:
            plot_monte_carlo(paths[2], mc, args.spread, overwrite=args.force)
    if args.sensitivities:
        result["sensitivities"] = sensitivities(scenario=sc)
    if not lead:
        return 0
    _write_json(paths[0], result, args.force)
    print(f"wrote {', '.join(p for p in paths if os.path.exists(p))} in {time.perf_counter() - t0:.1f} s")
    return 0


def _percent(text):
    """A spread as a percentage with its sign: `10%`, in [0 %, 100 %)."""
    try:
        value = units.parse(text, "fraction")
    except units.UnitError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a percentage: write it with %, e.g. 10%") from None
    if not 0.0 <= value < 1.0:
        raise argparse.ArgumentTypeError(f"{text!r} must lie in [0%, 100%)")
    return value


def cmd_rig(args) -> int:
    import jax

    from ._campaigns import (
        CAMPAIGNS,
        check_outputs,
        conditions,
        perturbed_tube,
        run_campaigns,
        write_campaigns,
    )
    from ._model import Tube
    from ._params import TubeParams, load_params
    from ._rig import VirtualRig

    campaigns = CAMPAIGNS if args.campaign == "all" else (args.campaign,)
    check_outputs(args.out, [c for name in campaigns for c in conditions(name, quick=args.quick)],
                  overwrite=args.force)
    base = Tube(load_params(args.tube) if args.tube else TubeParams())
    source = args.tube or "Table 1"
    if args.spread > 0:
        base = perturbed_tube(jax.random.key(args.seed + 1_000_003), args.spread, base)
        source += f", every parameter drawn within ±{args.spread * 100:g} % (seed {args.seed})"
    rig = VirtualRig(tube=base)
    if args.no_noise:
        rig = rig.noiseless()
    _progress(f"rig campaigns {', '.join(campaigns)} on the tube of {source}; seed {args.seed}")
    t0 = time.perf_counter()
    results = run_campaigns(rig, campaigns, args.seed, quick=args.quick, tube_name=source, progress=_progress)
    manifest = write_campaigns(args.out, results, rig, seed=args.seed, tube_source=source, spread=args.spread,
                               overwrite=args.force)
    for r in results:
        s = r.summary
        line = (f"{r.condition.name}: R {s['radius_cm'][0]:.4f}-{s['radius_cm'][1]:.4f} cm, "
                f"P {s['pressure_mmHg'][0]:.2f}-{s['pressure_mmHg'][1]:.2f} mmHg")
        if r.condition.campaign != "theta1":
            line += f", C {s['C_nF'][0]:.2f}-{s['C_nF'][1]:.2f} nF, R_s {s['Rs_kOhm'][0]:.1f}-{s['Rs_kOhm'][1]:.1f} kOhm"
        if s["breakdown_trips"]:
            line += f", BREAKDOWN GUARD at {s['breakdown_time_s']:.4g} s"
        print(line)
    print(f"wrote {len(results)} records, figures and {manifest} in {time.perf_counter() - t0:.1f} s")
    return 0


def cmd_reproduce(args) -> int:
    from ._reproduce import reproduce

    # reproduce's own progress lines carry the time since it began
    res = reproduce(args.out, quick=args.quick, seed=args.seed, overwrite=args.force,
                    progress=lambda msg: print(f"[jaxdea] {msg}", file=sys.stderr, flush=True))
    idn = res["identification"]["parameters"]
    print(f"identified eps_r {idn['eps_r']['relative_error'] * 100:+.3f} %, C1 {idn['C1']['relative_error'] * 100:+.3f} %, "
          f"rho_s {idn['rho_s']['relative_error'] * 100:+.3f} % from the truth; "
          f"{res['identification']['creep']['chosen_branches']} creep branch(es) chosen")
    worst = max(r["rmse_radius_m"] for r in res["table2"]["rows"])
    print(f"validation radius RMSE <= {worst:.3g} m; certificates: "
          + ", ".join(f"{k} {'strict minimum' if v['certificate']['strict_minimum'] else 'FAILS'}"
                      for k, v in res["idapbc"].items()))
    print(f"wrote {os.path.join(args.out, 'report.md')} (and report.html, results.json, figures) in {res['seconds']:.0f} s")
    return 0


def cmd_heartbeat(args) -> int:
    from ._heart import (
        ML,
        Activation,
        Heart,
        heartbeat_study,
        plot_heartbeat,
        save_heartbeat_csv,
    )
    from ._model import Tube
    from ._params import TubeParams, load_params
    from ._rig import VirtualRig

    names = ("heartbeat.json", "heartbeat.csv", "heartbeat.png")
    paths = [os.path.join(args.out, n) for n in names]
    check_output_folder(args.out)
    if os.path.isdir(args.out):
        check_outputs(paths, overwrite=args.force)
    if not 2 <= args.beats <= MAX_BEATS:
        raise JaxdeaError(f"--beats {args.beats} must lie in 2..{MAX_BEATS} (the last two beats show whether the run "
                          "is periodic)")
    if args.steps < 0:
        raise JaxdeaError(f"--steps {args.steps} must be >= 0")
    heart = Heart(rate=args.rate, stroke_volume=args.stroke_volume)
    hand = Activation(amplitude=args.voltage, lead=args.lead, lag=args.lag, rise=args.rise, fall=args.fall)
    hand.check(heart)
    rig = VirtualRig(tube=Tube(load_params(args.tube) if args.tube else TubeParams()))
    os.makedirs(args.out, exist_ok=True)
    t0 = time.perf_counter()
    study = heartbeat_study(rig, heart=heart, hand=hand, beats=args.beats,
                            optimise_steps=args.steps if args.optimize else 0, progress=_progress)
    s = study["summary"]
    with all_or_nothing(paths):
        plot_heartbeat(paths[2], study, overwrite=args.force)
        save_heartbeat_csv(paths[1], study, overwrite=args.force)
        _write_json(paths[0], s, args.force)
    ina = s["inactive_last_beat"]
    print(f"inactive tube: heart work {ina['heart_work_J'] * 1e3:.1f} mJ per beat, systolic "
          f"{ina['systolic_Pa'] / MMHG:.1f}, end-diastolic {ina['end_diastolic_Pa'] / MMHG:.1f} mmHg")
    for name, m in s["last_beat"].items():
        a = s["activations"][name]
        print(f"{name} ({a['amplitude_V'] / 1e3:.2f} kV, on {a['lead_s'] * 1e3:.0f} ms before systole, off "
              f"{a['lag_s'] * 1e3:+.0f} ms after its end): heart work {m['heart_work_saved_J'] * 1e3:+.1f} mJ saved "
              f"({m['heart_work_saved_percent']:.2f} %), {m['electrical_energy_J'] * 1e3:.0f} mJ electrical, "
              + (f"{m['work_saved_per_joule']:.3f} J/J" if m["electrical_energy_J"] > 0 else "no energy delivered")
              + f"; displaced {m['displaced_volume_m3'] / ML:.2f} mL; systolic "
              f"{m['systolic_change_percent']:+.2f} %, end-diastolic {m['end_diastolic_change_percent']:+.2f} %, "
              f"early-diastolic {m['early_diastolic_change_percent']:+.2f} %"
              + ("; BREAKDOWN GUARD TRIPPED" if s["tripped"][name] else ""))
    print("published: in vitro 5.5 % of heart energy (47 mJ per cycle); in vivo end-diastolic -5 %, "
          "LV pressure -1 %, early diastolic +2 %")
    print(f"wrote {', '.join(paths)} in {time.perf_counter() - t0:.1f} s")
    return 0


class _Parser(argparse.ArgumentParser):
    """argparse, with an error in one line (the value, what is allowed, where the help is)
    instead of the usage block."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see '{self.prog} --help')\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="jaxdea",
        description="Differentiable simulator, identifier and controller-design bench for the DEA tube.",
        epilog=EPILOG_MAIN,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    from . import __version__

    parser.add_argument("--version", action="version", version=f"jaxdea {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    p = sub.add_parser(
        "reproduce",
        help="the paper's whole workflow on the virtual rig: campaigns, identification, control, tuning, robustness, report",
        description="Run the paper's workflow end to end on the built-in virtual rig (Table 1 tube, default sensor "
        "noise): Θ1/Θ2/validation campaigns → staged identification → Table 2 → IDA-PBC certificates → tuning of "
        "C_Q, δ (gradient and Nelder–Mead) → PID comparison → ±10 %% robustness → observer loop on a second tube. "
        "Writes DIR/report.md, DIR/report.html (figures inline), DIR/results.json, one PNG per paper figure, "
        "DIR/identified.json and DIR/records/. Refuses to overwrite an earlier run unless --force; other files "
        "in DIR are left alone.",
        epilog="examples:\n  jaxdea reproduce --out paper-run            # the full study (~15 min on 2 cores)\n"
        "  jaxdea reproduce --quick --out first-look   # short horizons (~4 min)",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--out", default="jaxdea-reproduce", metavar="DIR", help="output folder (default jaxdea-reproduce)")
    p.add_argument("--quick", action="store_true", help="short records and horizons, fewer gain sets (CI, first look)")
    p.add_argument("--seed", type=_seed, default=0, help="seed of the rig's sensor noise and of the second tube (default 0)")
    p.add_argument("--force", action="store_true", help="overwrite the files of an earlier run in DIR")
    p.set_defaults(func=cmd_reproduce)

    p = sub.add_parser(
        "simulate",
        help="simulate the open-loop tube and write a record (CSV) + figure (PNG)",
        description="Simulate the tube from the u = 0 equilibrium at the given pressure, with a "
        "rate-limited voltage step (or replay a record's pressure and voltage), and write a record "
        "sampled at --rate plus a PNG of radius, voltage and current next to it.",
        epilog="example:\n  jaxdea simulate --pressure 107.4mmHg --voltage 5kV --rise 20ms --duration 10s --out run.csv",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--pressure", type=_quantity("pressure"), default=units.parse("107.4mmHg"),
                   help="constant pressure (default 107.4mmHg: pre-stretch to R = 1.85 cm)")
    p.add_argument("--voltage", type=_quantity("voltage"), default=units.parse("5kV"),
                   help="step amplitude (default 5kV)")
    p.add_argument("--rise", type=_positive("time"), default=units.parse("20ms"),
                   help="rise time of the step (default 20ms; a rate-limited step, as an amplifier gives)")
    p.add_argument("--step-at", type=_nonnegative("time"), default=0.0, help="start of the step (default 0s)")
    p.add_argument("--duration", type=_positive("time"), default=units.parse("10s"), help="length of the run (default 10s)")
    p.add_argument("--rate", type=_positive("frequency"), default=units.parse("1kHz"), help="sample rate (default 1kHz)")
    p.add_argument("--params", metavar="FILE", help="parameter file (JSON, SPEC §7); default Table 1")
    p.add_argument("--inputs", metavar="RECORD", help="replay this record's pressure and voltage (and times)")
    _add_record_options(p)
    p.add_argument("--method", default="rodas4",
                   help="ODE solver: rodas4 (default, jaxdea's adaptive Rosenbrock) or diffrax's kvaerno3/4/5")
    p.add_argument("--rtol", type=_number(minimum=0.0, strict=True), default=None,
                   help="solver tolerance on the scaled states (default 1e-6 for rodas4, 1e-7 for kvaerno*)")
    p.add_argument("--allow-pull-in", action="store_true",
                   help="simulate a voltage beyond the static pull-in voltage (the runaway)")
    p.add_argument("--out", required=True, metavar="RUN.csv", help="record to write; the PNG goes next to it")
    p.add_argument("--force", action="store_true", help="overwrite existing output files")
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser(
        "statics",
        help="equilibrium radius and the pull-in point at a pressure",
        epilog="example:\n  jaxdea statics --pressure 107.4mmHg --voltage 4kV",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--pressure", type=_quantity("pressure"), default=units.parse("107.4mmHg"),
                   help="transmural pressure (default 107.4mmHg)")
    p.add_argument("--voltage", type=_quantity("voltage"), default=0.0, help="held voltage (default 0kV)")
    p.add_argument("--params", metavar="FILE", help="parameter file (JSON, SPEC §7); default Table 1")
    p.set_defaults(func=cmd_statics)

    p = sub.add_parser(
        "rig",
        help="run the paper's campaigns on the virtual rig: records (CSV), figures (PNG), manifest (JSON)",
        description="Run the campaigns of the paper on the virtual rig (1 kHz, zero-order hold, amplifier, "
        "sensor noise, blocked syringe, breakdown guard): theta1 = slow pressure ramp at u = 0; theta2 = "
        "blocked syringe at the 1.85 cm pre-stretch with 4 kV and 5 kV steps of 20 ms rise; validation = "
        "the Table 2 conditions. Writes one record and one PNG per experiment and manifest.json (true "
        "parameters, seeds, conditions, C and R_s ranges).",
        epilog="examples:\n  jaxdea rig all --out rig-data --seed 0\n"
        "  jaxdea rig theta2 --out tube-b --spread 10% --seed 3\n"
        "  jaxdea rig validation --out mine --tube tube.json --no-noise",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("campaign", choices=["theta1", "theta2", "validation", "all"],
                   help="theta1: the slow pressure ramp; theta2: the voltage steps; validation: Table 2's runs; all")
    p.add_argument("--out", required=True, metavar="DIR", help="folder for the records (created if missing)")
    p.add_argument("--seed", type=_seed, default=0, help="seed of the sensor noise (and of --spread)")
    p.add_argument("--params", "--tube", dest="tube", metavar="FILE",
                   help="the true tube's parameter file (JSON, SPEC §7); default Table 1")
    p.add_argument("--spread", type=_percent, default=0.0,
                   help="draw every true parameter within ± this fraction from --seed (e.g. 10%%)")
    p.add_argument("--no-noise", action="store_true", help="ideal sensors")
    p.add_argument("--quick", action="store_true", help="short runs (for a first look)")
    p.add_argument("--force", action="store_true", help="overwrite existing records of the same names")
    p.set_defaults(func=cmd_rig)

    p = sub.add_parser(
        "control",
        help="closed loop (IDA-PBC or PID) to a target radius: record + PNG + metrics JSON",
        description="Run the closed loop from the u = 0 pre-stretch to a target radius along a smooth "
        "reference: continuous time (controller inside the vector field, the paper's simulations) or "
        "sampled through the virtual rig at 1 kHz with a zero-order hold, amplifier, sensor noise, breakdown "
        "guard and a Luenberger observer (the paper's experiments). Prints settling time, overshoot, "
        "steady-state error and peak voltage.",
        epilog="examples:\n  jaxdea control --controller idapbc --target 1.95cm --prestretch 1.85cm --rise 0.3s "
        "--duration 3s --out run.csv\n"
        "  jaxdea control --controller idapbc --cq 2.9973e-7 --delta 9.3064e4 --mode rig --observer luenberger "
        "--target 1.95cm --out rig.csv\n"
        "  jaxdea control --controller pid --kp 3e7 --ki 9e8 --kd 9e4 --mode rig --observer none --target 1.88cm "
        "--out pid.csv",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--controller", choices=["idapbc", "pid"], default="idapbc",
                   help="idapbc: the paper's energy-shaping law (default); pid: the PID it is compared with")
    p.add_argument("--target", type=_positive("length"), default=units.parse("1.95cm"), help="target radius R*")
    p.add_argument("--prestretch", type=_positive("length"), default=units.parse("1.85cm"),
                   help="starting radius at u = 0 (sets the pressure; default 1.85cm)")
    p.add_argument("--rise", type=_positive("time"), default=units.parse("0.3s"), help="rise of the reference")
    p.add_argument("--step-at", type=_nonnegative("time"), default=0.0, help="start of the reference (default 0s)")
    p.add_argument("--duration", type=_positive("time"), default=units.parse("3s"), help="length of the run (default 3s)")
    p.add_argument("--cq", type=_si_or_unit("capacitance"), default=PAPER_CQ, help="IDA-PBC C_Q [F] (or e.g. 299.73nF)")
    p.add_argument("--delta", type=_si_or_unit("resistance"), default=PAPER_DELTA, help="IDA-PBC delta [Ohm]")
    p.add_argument("--kp", type=_number(minimum=0.0), default=3e7, help="PID proportional gain [V/m]")
    p.add_argument("--ki", type=_number(minimum=0.0), default=9e8, help="PID integral gain [V/(m s)]")
    p.add_argument("--kd", type=_number(minimum=0.0), default=9e4, help="PID derivative gain [V s/m]")
    p.add_argument("--feedforward", action="store_true", help="PID: add the static voltage of the target")
    p.add_argument("--u-max", type=_quantity("voltage", minimum=0.0, strict=True, maximum=_AMPLIFIER_MAX),
                   default=units.parse("10kV"), help="output limit")
    p.add_argument("--mode", choices=["continuous", "rig"], default="continuous",
                   help="continuous: the controller inside the vector field (the paper's simulations); rig: "
                   "sampled at 1 kHz on the virtual rig, with its sensors, amplifier and an observer")
    p.add_argument("--observer", choices=["luenberger", "extended", "ekf", "none"], default="luenberger",
                   help="rig mode: estimate p, d, Q from the radius — luenberger: the paper's linear observer; "
                   "extended: the same gain with the nonlinear model's prediction; ekf: extended Kalman filter on "
                   "the PH model with a pressure-offset state (radius and current; removes the model-error static "
                   "error); none: the true state")
    p.add_argument("--use-current", action="store_true", help="Luenberger observer also uses the measured current")
    p.add_argument("--compensate-creep", action="store_true",
                   help="IDA-PBC: Q* also balances the creep branches' present force (removes the creep residue "
                   "of Remark 6; needs their estimates: --observer ekf or none)")
    p.add_argument("--integral", action="store_true",
                   help="IDA-PBC: integral action on the passive output (Remark 8; rejects voltage disturbances)")
    p.add_argument("--integral-bandwidth", type=_number(minimum=0.0, strict=True), default=10.0,
                   help="natural frequency of the integral loop [rad/s] (default 10)")
    p.add_argument("--pressure-feedforward", action="store_true",
                   help="IDA-PBC: Q*(r*, P) from the measured (low-passed) pressure instead of the pre-stretch one")
    p.add_argument("--pressure-step", type=_quantity("pressure"), default=0.0,
                   help="disturbance: change the plant's pressure by this much (e.g. 10mmHg)")
    p.add_argument("--pressure-step-at", type=_nonnegative("time"), default=units.parse("1.5s"),
                   help="start of the pressure change (default 1.5s)")
    p.add_argument("--pressure-step-rise", type=_nonnegative("time"), default=units.parse("20ms"),
                   help="its duration (default 20ms; e.g. 10s for a slow drift)")
    p.add_argument("--voltage-offset", type=_quantity("voltage"), default=0.0,
                   help="continuous mode: a matched disturbance added to the voltage (e.g. 200V)")
    p.add_argument("--params", metavar="FILE", help="the controller's model (JSON); default Table 1")
    p.add_argument("--tube", metavar="FILE", help="the plant, if not the model (e.g. a second tube)")
    p.add_argument("--seed", type=_seed, default=0, help="rig mode: seed of the sensor noise")
    p.add_argument("--out", required=True, metavar="RUN.csv", help="record; PNG and JSON go next to it")
    p.add_argument("--force", action="store_true")
    p.set_defaults(func=cmd_control)

    p = sub.add_parser(
        "heartbeat",
        help="the tube in a circulation (3-element Windkessel + ventricle), actuated in synchrony with the beat",
        description="Couple the tube to an arterial load — a three-element Windkessel driven by a ventricular "
        "ejection flow at --rate, the tube's volume as an extra, active compliance at the aortic root — and "
        "actuate it as the published DEA aortas do: voltage on --lead before systole, off --lag after its end. "
        "Runs --beats beats inactive and active on the virtual rig (1 kHz, amplifier, breakdown guard) and "
        "reports per beat the displaced volume, electrical energy, systolic, end-diastolic and early-diastolic "
        "pressure and the heart's external work against the inactive tube, beside the published figures. "
        "--optimize tunes the timing and amplitude by gradient through the coupled model (objective: heart "
        "work saved per joule). Writes DIR/heartbeat.json, .csv and .png.",
        epilog="examples:\n  jaxdea heartbeat --rate 75bpm --voltage 4.5kV --lead 30ms --out heart\n"
        "  jaxdea heartbeat --rate 100bpm --beats 10 --optimize --steps 30 --out heart100",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--rate", type=_positive("frequency"), default=units.parse("75bpm"), help="heart rate (default 75bpm)")
    p.add_argument("--stroke-volume", type=_positive("volume"), default=None,
                   help="default: 5.25 L/min divided by the rate (70mL at 75bpm)")
    p.add_argument("--beats", type=_number(minimum=1, integer=True), default=10, help="number of beats (default 10)")
    p.add_argument("--voltage", type=_quantity("voltage", minimum=0.0, maximum=_AMPLIFIER_MAX),
                   default=units.parse("4.5kV"), help="peak voltage")
    p.add_argument("--lead", type=_nonnegative("time"), default=units.parse("30ms"),
                   help="voltage on this long before the start of ejection (default 30ms)")
    p.add_argument("--lag", type=_nonnegative("time"), default=0.0,
                   help="voltage off this long after the end of ejection (default 0ms)")
    p.add_argument("--rise", type=_positive("time"), default=units.parse("20ms"), help="ramp up (default 20ms)")
    p.add_argument("--fall", type=_positive("time"), default=units.parse("20ms"), help="ramp down (default 20ms)")
    p.add_argument("--optimize", action="store_true", help="also optimise the timing and amplitude by gradient")
    p.add_argument("--steps", type=_number(minimum=1, integer=True), default=30, help="Adam steps of --optimize (default 30)")
    p.add_argument("--params", "--tube", dest="tube", metavar="FILE",
                   help="the tube's parameter file (JSON); default Table 1")
    p.add_argument("--out", required=True, metavar="DIR", help="folder for the study's JSON, CSV and figure")
    p.add_argument("--force", action="store_true", help="overwrite earlier heartbeat outputs in DIR")
    p.set_defaults(func=cmd_heartbeat)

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
    p.add_argument("--out", required=True, metavar="PARAMS.json",
                   help="the parameter file to write; its report and figures go next to it")
    p.add_argument("--stage", choices=["theta1", "theta2", "rho", "joint", "all"], default="all",
                   help="one stage, or all four in turn (default)")
    p.add_argument("--optimizer", choices=["lm", "trf", "lm-jax", "optax"], default="lm",
                   help="lm: MINPACK's Levenberg-Marquardt on the compiled Jacobians (default); trf: scipy's "
                   "trust region; lm-jax: optimistix's Levenberg-Marquardt; optax: Adam")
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
    p.add_argument("--seed", type=_seed, default=0, help="seed of the bootstrap's noise")
    p.add_argument("--force", action="store_true")
    p.set_defaults(func=cmd_identify)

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
    p.add_argument("--seed", type=_seed, default=0, help="the rig's noise and the tuning plants (default 0)")
    p.add_argument("--out", required=True, metavar="TUNED.json",
                   help="the result (JSON, with the history); its figure goes next to it")
    p.add_argument("--force", action="store_true")
    p.set_defaults(func=cmd_tune)

    p = sub.add_parser(
        "sweep",
        help="robustness: Fig. 14 (each parameter ±spread) in one vmapped call, and a Monte-Carlo study",
        epilog="examples:\n  jaxdea sweep --spread 10% --out sweep\n  jaxdea sweep --samples 10000 --seed 1 --out mc",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--spread", type=_percent, default=0.1, help="each parameter's error (default 10%%)")
    p.add_argument("--samples", type=_number(minimum=0, integer=True), default=0, help="Monte-Carlo joint perturbations (0: none)")
    p.add_argument("--seed", type=_seed, default=0, help="seed of the Monte Carlo's draws")
    p.add_argument("--target", type=_positive("length"), default=units.parse("1.95cm"),
                   help="the controller's target radius (default 1.95cm)")
    p.add_argument("--duration", type=_positive("time"), default=units.parse("3s"),
                   help="length of each closed loop (default 3s)")
    p.add_argument("--keep-pressure", action="store_true",
                   help="keep the nominal pressure for every plant (default: re-set it to the same start radius)")
    p.add_argument("--sensitivities", action="store_true", help="also the local gradients of the metrics")
    p.add_argument("--out", required=True, metavar="DIR", help="folder for sweep.json and the figures")
    p.add_argument("--force", action="store_true")
    p.set_defaults(func=cmd_sweep)
    for choice in sub._choices_actions:  # every command's --help opens with what it does
        sp = sub.choices[choice.dest]
        sp.description = sp.description or choice.help[:1].upper() + choice.help[1:] + "."
        for action in sp._actions:
            if action.dest == "force" and not action.help:
                action.help = "replace existing outputs (without it, a run refuses to overwrite any file)"
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    enable_compilation_cache()
    _STARTED[0] = time.perf_counter()
    default_hook = sys.unraisablehook

    def redeliver_interrupt(unraisable):
        # a Ctrl-C that arrives while a library callback runs (JAX's garbage-collection
        # hook) is swallowed there and printed; deliver it again to the command instead
        if unraisable.exc_type is not None and issubclass(unraisable.exc_type, KeyboardInterrupt):
            import _thread
            import threading

            threading.Timer(0.01, _thread.interrupt_main).start()  # once this hook has returned
            return
        default_hook(unraisable)

    sys.unraisablehook = redeliver_interrupt
    try:
        return args.func(args)
    except JaxdeaError as e:  # the user's input; any other exception is a bug, with its traceback
        print(f"jaxdea {args.command}: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # permission, missing folder, is-a-directory, disk full...
        where = f": {e.filename}" if e.filename else ""
        print(f"jaxdea {args.command}: error: {e.strerror or e}{where}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"jaxdea {args.command}: interrupted (no file was left half-written)", file=sys.stderr)
        if argv is None:
            # the program itself: leave at once, without waiting for (or tearing down under)
            # the compilations that the interrupt left running in XLA's threads
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(130)
        return 130
    finally:
        sys.unraisablehook = default_hook


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
