"""Which campaign a record belongs to, and which records each stage fits."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence

import numpy as np

from .._errors import RecordError
from .._records import Record
from ..constants import MMHG


def guess_campaign(record: Record) -> str:
    """The campaign of a record without `campaign` metadata, read from its signals:
    `"theta1-ramp"` for a pressure that rises over the record at u = 0, `"theta2-step"`
    for a voltage that switches on, `""` when neither (nothing of the staged fit)."""
    u, P = np.abs(np.asarray(record.voltage, float)), np.asarray(record.pressure, float)
    if u.max() > VOLTAGE_ON:
        return "theta2-step" if u[0] <= VOLTAGE_ON else ""
    span = P.max() - P.min()
    rising = span > RAMP_SPAN and P[-len(P) // 10:].mean() - P[:len(P) // 10].mean() > span / 2
    return "theta1-ramp" if rising else ""


VOLTAGE_ON = 1.0  # [V]: above this the amplifier is on
RAMP_SPAN = 5.0 * MMHG  # [Pa]: a Θ1 ramp sweeps at least this much pressure


def with_campaigns(records: Sequence[Record], progress: Callable[[str], None] | None = None) -> list[Record]:
    """`records` with each missing `campaign` filled in by `guess_campaign` (the records
    themselves are not changed); says what it guessed through `progress`."""
    out = []
    for r in records:
        if r.metadata.get("campaign"):
            out.append(r)
            continue
        guess = guess_campaign(r)
        if progress:
            what = {"theta1-ramp": "a Θ1 pressure ramp at u = 0", "theta2-step": "a Θ2 voltage step",
                    "": "neither a pressure ramp at u = 0 nor a voltage step: not fitted"}[guess]
            progress(f"{r.path or 'a record'}: no campaign metadata; read as {what}")
        out.append(dataclasses.replace(r, metadata={**r.metadata, "campaign": guess}) if guess else r)
    return out


# --- the fits ---------------------------------------------------------------------------


def _records_for_stage(stage: str, records: Sequence[Record]) -> list[Record]:
    records = with_campaigns(records)
    campaigns = [r.metadata.get("campaign", "") for r in records]
    if stage == "theta1":
        chosen = [r for r, c in zip(records, campaigns) if c.startswith("theta1")]
        what = "a Θ1 record (campaign: theta1..., a slow pressure ramp at u = 0)"
    elif stage in ("theta2", "rho"):
        chosen = [r for r, c in zip(records, campaigns) if c.startswith("theta2")]
        what = "a Θ2 record (campaign: theta2-step, a voltage step)"
    else:
        chosen = [r for r, c in zip(records, campaigns) if c.startswith(("theta1", "theta2"))]
        what = "Θ1 or Θ2 records"
    if not chosen:
        got = ", ".join(f"{r.path or 'a record'} ({c or 'neither a ramp at u = 0 nor a voltage step'})"
                        for r, c in zip(records, campaigns))
        raise RecordError(f"stage {stage} needs {what}; got {got}")
    if stage == "rho":
        missing = [r.path or r.metadata.get("condition", "?") for r in chosen if not r.has("current_A")]
        if missing:
            raise RecordError(f"stage rho fits the current, but {', '.join(missing)} has no current_A column")
    if stage in ("theta2", "rho"):
        for r in chosen:
            if not np.any(np.abs(r.voltage) > 0):
                raise RecordError(f"stage {stage} needs a voltage step, but {r.path or 'a record'} has u = 0 "
                                  "throughout")
    return chosen
