"""Values with units at the edges of jaxdea (CLI flags, plots, reports).

Inside the code everything is SI. This module is the one place that turns
``"107.4mmHg"`` into pascals and back.
"""

from __future__ import annotations

import math
import re

from ._errors import UnitError
from .constants import MMHG

"""One millimetre of mercury in pascals (exact by definition)."""

# unit -> (dimension, factor to SI)
_UNITS: dict[str, tuple[str, float]] = {
    # pressure
    "Pa": ("pressure", 1.0),
    "kPa": ("pressure", 1e3),
    "mmHg": ("pressure", MMHG),
    "bar": ("pressure", 1e5),
    "mbar": ("pressure", 1e2),
    # voltage
    "V": ("voltage", 1.0),
    "kV": ("voltage", 1e3),
    "mV": ("voltage", 1e-3),
    # length
    "m": ("length", 1.0),
    "cm": ("length", 1e-2),
    "mm": ("length", 1e-3),
    "um": ("length", 1e-6),
    "µm": ("length", 1e-6),
    # time
    "s": ("time", 1.0),
    "ms": ("time", 1e-3),
    "us": ("time", 1e-6),
    "min": ("time", 60.0),
    # frequency
    "Hz": ("frequency", 1.0),
    "kHz": ("frequency", 1e3),
    "bpm": ("frequency", 1.0 / 60.0),
    # current
    "A": ("current", 1.0),
    "mA": ("current", 1e-3),
    "uA": ("current", 1e-6),
    "µA": ("current", 1e-6),
    "nA": ("current", 1e-9),
    # capacitance
    "F": ("capacitance", 1.0),
    "uF": ("capacitance", 1e-6),
    "nF": ("capacitance", 1e-9),
    "pF": ("capacitance", 1e-12),
    # resistance
    "Ohm": ("resistance", 1.0),
    "kOhm": ("resistance", 1e3),
    "MOhm": ("resistance", 1e6),
    "Ω": ("resistance", 1.0),
    "kΩ": ("resistance", 1e3),
    "MΩ": ("resistance", 1e6),
    # force
    "N": ("force", 1.0),
    "mN": ("force", 1e-3),
    "uN": ("force", 1e-6),
    "µN": ("force", 1e-6),
    # fraction
    "%": ("fraction", 1e-2),
    # volume
    "mL": ("volume", 1e-6),
    "L": ("volume", 1e-3),
    # electric field
    "V/m": ("field", 1.0),
    "V/um": ("field", 1e6),
    "V/µm": ("field", 1e6),
    "kV/mm": ("field", 1e6),
    "MV/m": ("field", 1e6),
    # voltage rate
    "V/s": ("slew rate", 1.0),
    "kV/s": ("slew rate", 1e3),
    "V/ms": ("slew rate", 1e3),
    "kV/ms": ("slew rate", 1e6),
}

_DISPLAY = {
    "pressure": "mmHg",
    "voltage": "kV",
    "length": "mm",
    "time": "s",
    "frequency": "Hz",
    "current": "uA",
    "capacitance": "nF",
    "resistance": "kOhm",
    "fraction": "%",
    "volume": "mL",
    "force": "mN",
    "field": "V/um",
    "slew rate": "kV/s",
}

_NUMBER = r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?"
_PATTERN = re.compile(rf"^\s*({_NUMBER})\s*([^\s\d.+-][^\s]*)?\s*$")


def known_units(dimension: str | None = None) -> list[str]:
    """The unit symbols jaxdea understands (optionally of one dimension)."""
    return [u for u, (d, _) in _UNITS.items() if dimension is None or d == dimension]


def parse(text: str, dimension: str | None = None) -> float:
    """Parse a value with a unit into SI.

    **Arguments:**

    - `text`: e.g. `"107.4mmHg"`, `"5kV"`, `"1.95cm"`, `"20ms"`, `"1kHz"`, `"10%"`.
    - `dimension`: if given (`"pressure"`, `"voltage"`, `"length"`, `"time"`,
      `"frequency"`, `"current"`, `"capacitance"`, `"fraction"`), the unit must be
      of that dimension.

    **Returns:** the value in SI units (a fraction for `%`).

    Raises `UnitError` naming the value and the units allowed.
    """
    if not isinstance(text, str):
        raise UnitError(f"expected a value with a unit as text, got {text!r}")
    match = _PATTERN.match(text)
    allowed = known_units(dimension)
    if match is None:
        raise UnitError(
            f"cannot read {text!r} as a number with a unit; "
            f"write it like '107.4mmHg' (known units: {', '.join(allowed)})"
        )
    number, unit = match.group(1), match.group(2)
    if unit is None:
        raise UnitError(
            f"{text!r} has no unit; add one of: {', '.join(allowed)}"
        )
    if unit not in _UNITS:
        raise UnitError(
            f"unknown unit {unit!r} in {text!r}; known units"
            + (f" for {dimension}" if dimension else "")
            + f": {', '.join(allowed)}"
        )
    dim, factor = _UNITS[unit]
    if dimension is not None and dim != dimension:
        raise UnitError(
            f"{text!r} is a {dim}, but a {dimension} is expected here "
            f"(units: {', '.join(allowed)})"
        )
    value = float(number) * factor
    if not math.isfinite(value):
        raise UnitError(f"{text!r} is not a finite value")
    return value


def format(value: float, dimension: str, unit: str | None = None, digits: int = 6) -> str:
    """Print an SI value with a unit, e.g. `format(14318.8, "pressure") == "107.4mmHg"`."""
    unit = unit or _DISPLAY[dimension]
    dim, factor = _UNITS[unit]
    if dim != dimension:
        raise UnitError(f"unit {unit!r} is a {dim}, not a {dimension}")
    return f"{float(value) / factor:.{digits}g}{unit}"
