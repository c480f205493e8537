"""The sensors' noise: the records' declared noise, or an estimate from the signal itself."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from .._errors import JaxdeaError, RecordError
from .._records import Record

SENSOR_NOISE = {"radius_noise_m": 1e-6, "current_noise_A": 2e-6}  # the virtual rig's laser and amplifier
# a declared noise of 0 (noise-free records) is fitted with this fraction of the default as its
# weight: the fit then goes to the nanometre, far below any sensor, and the report estimates the
# records' noise from the residual
NOISE_FREE = 1e-3


def white_noise(x) -> float | None:
    """The standard deviation of a signal's white noise from its second differences,
    robustly: $1.4826\\,\\mathrm{MAD}(\\Delta^2 x)/\\sqrt 6$ (the median absolute deviation
    ignores the few differences a step's transient dominates), and at least the rounding
    error $q/\\sqrt{12}$ of its resolution $q$ (the smallest step between samples: a
    quantised signal that varies slowly has mostly zero differences). None for fewer than
    16 samples."""
    x = np.asarray(x, float)
    if x.size < 16:
        return None
    d = np.diff(x, 2)
    steps = np.abs(np.diff(x))
    steps = steps[steps > 0]
    q = float(np.min(steps)) if steps.size else 0.0
    return max(float(1.4826 * np.median(np.abs(d - np.median(d))) / math.sqrt(6.0)), q / math.sqrt(12.0))


_NOISE_COLUMN = {"radius_noise_m": "radius_m", "current_noise_A": "current_A"}


def sensor_noise(records: Sequence[Record], radius: float | None = None, current: float | None = None, *,
                 explain: bool = False):
    """The weights' σ of the radius and the current [m, A]: the values given, else the
    records' `radius_noise_m` / `current_noise_A` metadata (the largest where they differ),
    else the records' own white noise (`white_noise`, the largest over the records), else
    `SENSOR_NOISE`. A noise of 0, declared or estimated, becomes `NOISE_FREE` times the
    default: the fit then goes to the nanometre. With `explain`, also where each came
    from: `{"radius": ..., "current": ...}`, each "given", "metadata", "records" or "rig"."""
    out, source = [], {}
    for key, given in (("radius_noise_m", radius), ("current_noise_A", current)):
        where = "given"
        if given is None:
            declared = []
            for r in records:
                if key in r.metadata:
                    try:
                        declared.append(float(r.metadata[key]))
                    except ValueError:
                        raise RecordError(f"{r.path or 'record'}: metadata {key}: {r.metadata[key]!r} is not a "
                                          "number (give the noise's standard deviation in SI units)") from None
            estimated = [w for r in records if r.has(_NOISE_COLUMN[key])
                         for w in [white_noise(r.columns[_NOISE_COLUMN[key]])] if w is not None]
            if declared:
                given, where = max(declared), "metadata"
            elif estimated:
                given, where = max(estimated), "records"
            else:
                given, where = SENSOR_NOISE[key], "rig"
        if not (np.isfinite(given) and given >= 0):
            raise JaxdeaError(f"{key} = {given}: a noise level must be finite and ≥ 0")
        out.append(max(given, NOISE_FREE * SENSOR_NOISE[key]) if where == "records"
                   else given if given > 0 else NOISE_FREE * SENSOR_NOISE[key])
        source[key.split("_")[0]] = where
    return (out[0], out[1], source) if explain else (out[0], out[1])
