"""`jaxdea simulate`."""

from __future__ import annotations

import argparse
import time

from .. import units
from .._errors import JaxdeaError
from .._misc import all_or_nothing
from ._args import (
    _add_record_options,
    _check_samples,
    _nonnegative,
    _number,
    _out_paths,
    _positive,
    _progress,
    _quantity,
    _record_options,
    add_output,
)


def register(sub) -> None:
    p = sub.add_parser(
        "simulate",
        help="simulate the open-loop tube and write a record (CSV) + figure (PNG)",
        description="Simulate the tube from the u = 0 equilibrium at the given pressure, with a "
        "rate-limited voltage step (or replay a record's pressure and voltage), and write a record "
        "sampled at --rate plus a PNG of radius, voltage and current next to it.",
        epilog="example:\n  jaxdea simulate --pressure 107.4mmHg --voltage 5kV --rise 20ms --duration 10s "
               "--out run.csv",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--pressure", type=_quantity("pressure"), default=units.parse("107.4mmHg"),
                   help="constant pressure (default 107.4mmHg: pre-stretch to R = 1.85 cm)")
    p.add_argument("--voltage", type=_quantity("voltage"), default=units.parse("5kV"),
                   help="step amplitude (default 5kV)")
    p.add_argument("--rise", type=_positive("time"), default=units.parse("20ms"),
                   help="rise time of the step (default 20ms; a rate-limited step, as an amplifier gives)")
    p.add_argument("--step-at", type=_nonnegative("time"), default=0.0, help="start of the step (default 0s)")
    p.add_argument("--duration", type=_positive("time"), default=units.parse("10s"), help="length of the run "
                                                                                          "(default 10s)")
    p.add_argument("--rate", type=_positive("frequency"), default=units.parse("1kHz"), help="sample rate "
                                                                                            "(default 1kHz)")
    p.add_argument("--params", metavar="FILE", help="parameter file (JSON, SPEC §7); default Table 1")
    p.add_argument("--inputs", metavar="RECORD", help="replay this record's pressure and voltage (and times)")
    _add_record_options(p)
    p.add_argument("--method", default="rodas4",
                   help="ODE solver: rodas4 (default, jaxdea's adaptive Rosenbrock) or diffrax's kvaerno3/4/5")
    p.add_argument("--rtol", type=_number(minimum=0.0, strict=True), default=None,
                   help="solver tolerance on the scaled states (default 1e-6 for rodas4, 1e-7 for kvaerno*)")
    p.add_argument("--allow-pull-in", action="store_true",
                   help="simulate a voltage beyond the static pull-in voltage (the runaway)")
    add_output(p, "RUN.csv", "record to write; the PNG goes next to it")
    p.set_defaults(func=run)


def _inputs(args, tube):
    """The sample times and the inputs: a record's, replayed, or a voltage step at a
    constant pressure, refused beyond the pull-in voltage unless `--allow-pull-in`."""
    import numpy as np

    from .._inputs import Constant, PiecewiseLinear, rate_limited_step
    from .._records import read_record

    rec = None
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
            from .._statics import pull_in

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
    return ts, pressure, voltage, source, rec


def run(args) -> int:
    import jax
    import numpy as np

    from .._model import Tube
    from .._params import TubeParams, load_params
    from .._plot import plot_record
    from .._records import record_from_trajectory, write_record
    from .._simulate import SolverOptions, simulate

    out, png = _out_paths(args.out, args.force)
    params = load_params(args.params) if args.params is not None else TubeParams()
    tube = Tube(params)
    ts, pressure, voltage, source, rec = _inputs(args, tube)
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
