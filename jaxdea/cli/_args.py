"""What every command shares: values with units checked as they are parsed, the limits of
one run, the `--out`/`--force`/`--seed` options, output paths and progress lines."""

from __future__ import annotations

import argparse
import math
import os
import sys
import time

from .. import units
from .._errors import JaxdeaError
from .._misc import check_outputs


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


def _stderr_line(text: str) -> None:
    """`text` as one whole line on stderr, written at once: a progress line from a second
    thread and the message of a Ctrl-C never run into each other."""
    sys.stderr.write(text + "\n")
    sys.stderr.flush()


def _progress(msg: str) -> None:
    """A progress line on stderr, with the time since the command began."""
    _stderr_line(f"[jaxdea {time.perf_counter() - _STARTED[0]:6.1f} s] {msg}")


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


def _write_json(path, data, force):
    import json

    from .._misc import write_text

    write_text(path, json.dumps(data, indent=2, allow_nan=True) + "\n", overwrite=force)


def _json_out(out: str, force: bool):
    if not out.endswith(".json"):
        raise JaxdeaError(f"--out {out!r} must end in .json; the PNG goes next to it")
    paths = [out, out[:-5] + ".png"]
    check_outputs(paths, overwrite=force)
    return paths


def _percent(text):
    """A spread as a percentage with its sign: `10%`, in [0 %, 100 %)."""
    try:
        value = units.parse(text, "fraction")
    except units.UnitError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a percentage: write it with %, e.g. 10%") from None
    if not 0.0 <= value < 1.0:
        raise argparse.ArgumentTypeError(f"{text!r} must lie in [0%, 100%)")
    return value


def add_output(p, metavar: str, help: str, *, default: str | None = None) -> None:
    """`--out` (required unless it has a `default`) and `--force`, alike in every command."""
    p.add_argument("--out", required=default is None, default=default, metavar=metavar, help=help)
    p.add_argument("--force", action="store_true",
                   help="replace existing outputs (without it, a run refuses to overwrite any file)")


def add_seed(p, what: str) -> None:
    """`--seed`, an integer >= 0 that fixes `what`."""
    p.add_argument("--seed", type=_seed, default=0, help=f"seed of {what} (default 0)")
