"""`jaxdea control`."""

from __future__ import annotations

import argparse
import time

from .. import units
from .._errors import JaxdeaError
from .._misc import all_or_nothing
from ..constants import MMHG, PAPER_CQ, PAPER_DELTA
from ._args import (
    _AMPLIFIER_MAX,
    _check_samples,
    _nonnegative,
    _number,
    _out_paths,
    _positive,
    _progress,
    _quantity,
    _si_or_unit,
    _write_json,
    add_output,
    add_seed,
)


def register(sub) -> None:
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
    p.add_argument("--duration", type=_positive("time"), default=units.parse("3s"),
                   help="length of the run (default 3s)")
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
    add_seed(p, "the sensor noise (rig mode)")
    add_output(p, "RUN.csv", "record; PNG and JSON go next to it")
    p.set_defaults(func=run)


def _check_flags(args):
    """Refuse flags that do not go together, before anything is built."""
    if args.controller == "pid" and (args.integral or args.compensate_creep or args.pressure_feedforward):
        raise JaxdeaError("--integral, --compensate-creep and --pressure-feedforward are IDA-PBC options")
    if args.voltage_offset != 0.0 and args.mode != "continuous":
        raise JaxdeaError("--voltage-offset is a continuous-mode disturbance (the rig's amplifier has none)")
    if args.compensate_creep and args.mode == "rig" and args.observer in ("luenberger", "extended"):
        raise JaxdeaError("--compensate-creep needs estimates of the creep states: use --observer ekf (or none)")
    _check_samples(args.duration, 1000.0, "the loop at its 1 kHz output")


def _law(args, model, ref, P, P_plant):
    """The control law the flags ask for, on the controller's model."""
    import numpy as np

    from .._control import IDAPBC, PID

    if args.controller == "idapbc":
        k_i = IDAPBC.integral_gain(model, args.target, args.cq, args.integral_bandwidth) if args.integral else None
        # in continuous mode the feed-forward reads the plant's (noise-free) pressure directly
        P_law = P_plant if (args.pressure_feedforward and args.mode == "continuous") else P
        law = IDAPBC(model, ref, P_law, C_Q=args.cq, delta=args.delta, k_i=k_i,
                     compensate_creep=args.compensate_creep)
        law.check_reachable(np.linspace(0.0, args.duration, 64))
        return law
    return PID(args.kp, args.ki, args.kd, ref, u_max=args.u_max, feedforward=args.feedforward, tube=model, pressure=P)


def _run_loop(args, plant, model, law, P, P_plant, meta: dict):
    """The loop in continuous time or on the virtual rig (with the observer the flags
    name); returns the run with NumPy arrays and the extra record columns."""
    import jax
    import numpy as np

    from .._control import SampledController, run_on_rig, simulate_closed_loop
    from .._observe import EKF, Luenberger
    from .._rig import VirtualRig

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
    return run, cols


def _metrics(args, run) -> dict:
    """The step's metrics, the guard, and the radius' move after a pressure step."""
    import numpy as np

    from .._control import step_metrics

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
    return m


def _say_metrics(args, m):
    import numpy as np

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


def run(args) -> int:
    from .._control import SmoothStep
    from .._inputs import Constant
    from .._model import Tube
    from .._params import TubeParams, load_params
    from .._plot import plot_record
    from .._records import Record, write_record
    from .._statics import prestretch_pressure, pull_in

    _check_flags(args)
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
    law = _law(args, model, ref, P, P_plant)
    _progress(f"{args.controller} {args.mode} loop: R {args.prestretch * 100:.4g} -> {args.target * 100:.4g} cm "
              f"(rise {args.rise:g} s) at P = {P / MMHG:.4g} mmHg for {args.duration:g} s")
    t0 = time.perf_counter()
    meta = {"campaign": f"closed-loop-{args.controller}", "mode": args.mode, "sample_rate_hz": "1000",
            "controller": args.controller, "pressure_Pa": repr(P)}
    run, cols = _run_loop(args, plant, model, law, P, P_plant, meta)
    R = run.measured_radius if run.measured_radius is not None else run.radius
    columns = {"time_s": run.ts, "pressure_Pa": run.pressure, "voltage_V": run.voltage, "radius_m": R,
               "current_A": run.current, "reference_m": run.reference, **cols}
    record = Record(columns=columns, metadata=meta)
    m = _metrics(args, run)
    with all_or_nothing(paths):
        plot_record(record, paths[1], f"{args.controller} ({args.mode}) to {args.target * 100:.4g} cm",
                    overwrite=args.force)
        write_record(paths[0], record, overwrite=args.force)
        _write_json(paths[2], {"metrics": m, "pressure_Pa": P, "target_m": args.target,
                               "controller": args.controller, "mode": args.mode}, args.force)
    _say_metrics(args, m)
    print(f"wrote {', '.join(paths)} in {time.perf_counter() - t0:.1f} s")
    return 0
