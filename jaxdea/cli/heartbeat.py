"""`jaxdea heartbeat`."""

from __future__ import annotations

import argparse
import os
import time

from .. import units
from .._errors import JaxdeaError
from .._misc import all_or_nothing, check_output_folder, check_outputs
from ..constants import MMHG
from ._args import (
    _AMPLIFIER_MAX,
    MAX_BEATS,
    _nonnegative,
    _number,
    _positive,
    _progress,
    _quantity,
    _write_json,
    add_output,
)


def register(sub) -> None:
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
    p.add_argument("--rate", type=_positive("frequency"), default=units.parse("75bpm"),
                   help="heart rate (default 75bpm)")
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
    p.add_argument("--steps", type=_number(minimum=1, integer=True), default=30, help="Adam steps of "
                                                                                      "--optimize (default 30)")
    p.add_argument("--params", "--tube", dest="tube", metavar="FILE",
                   help="the tube's parameter file (JSON); default Table 1")
    add_output(p, "DIR", "folder for the study's JSON, CSV and figure")
    p.set_defaults(func=run)


def run(args) -> int:
    from .._heart import (
        Activation,
        Heart,
        heartbeat_study,
        save_heartbeat_csv,
    )
    from .._model import Tube
    from .._params import TubeParams, load_params
    from .._plot import plot_heartbeat
    from .._rig import VirtualRig
    from ..constants import ML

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
