"""Experiment records (SPEC §7): a CSV file that any rig can export and any tool read.

```
# jaxdea-record: 1
# campaign: theta2-step
# sample_rate_hz: 1000
time_s,pressure_Pa,voltage_V,radius_m,current_A
0.000,14323.1,0.0,0.0185000,0.0
```
"""

from __future__ import annotations

import dataclasses
import math
import os
import warnings
from collections.abc import Mapping

import numpy as np

from ._errors import RecordError
from ._matfile import read_mat_columns, write_mat_record
from ._misc import read_bytes, write_text

REQUIRED = ("time_s", "pressure_Pa", "voltage_V", "radius_m")
OPTIONAL = ("current_A", "reference_m", "command_V")


@dataclasses.dataclass
class Record:
    """One experiment: `metadata` (str -> str) and `columns` (name -> 1-d float array),
    in file order. Required columns: time_s, pressure_Pa, voltage_V, radius_m."""

    columns: dict[str, np.ndarray]
    metadata: dict[str, str] = dataclasses.field(default_factory=dict)
    path: str | None = None

    def __getitem__(self, name: str) -> np.ndarray:
        try:
            return self.columns[name]
        except KeyError:
            raise RecordError(f"{self.path or 'record'}: has no column {name!r} "
                              f"(columns: {', '.join(self.columns)})") from None

    @property
    def time(self) -> np.ndarray:
        return self["time_s"]

    @property
    def pressure(self) -> np.ndarray:
        return self["pressure_Pa"]

    @property
    def voltage(self) -> np.ndarray:
        return self["voltage_V"]

    @property
    def radius(self) -> np.ndarray:
        return self["radius_m"]

    @property
    def current(self) -> np.ndarray:
        return self["current_A"]

    def has(self, name: str) -> bool:
        return name in self.columns


def _at(where: str, first_data_line: int | None, i: int) -> str:
    """Where sample `i` is: its line in a text file (whose first sample is on line
    `first_data_line`), or its number (`None`: a `.mat` file)."""
    return f"{where}: sample {i + 1}" if first_data_line is None else f"{where}: line {first_data_line + i}"


def _validate(columns: Mapping[str, np.ndarray], where: str, first_data_line: int = 1, *,
              trusted=(), warn: bool = False) -> None:
    """Check a record's columns. The magnitude checks (a radius in cm, a voltage in kV, a
    pressure in mmHg) skip the columns in `trusted` (their units were given), and with
    `warn` they warn instead of raising."""
    missing = [c for c in REQUIRED if c not in columns]
    if missing:
        raise RecordError(f"{where}: line {max((first_data_line or 2) - 1, 1)}: missing required column(s) "
                          f"{', '.join(missing)} (required: {', '.join(REQUIRED)})")
    n = len(columns["time_s"])
    if n < 2:
        raise RecordError(f"{where}: needs at least two samples, has {n}")
    for name, values in columns.items():
        if np.shape(values) != (n,):
            raise RecordError(f"{where}: column {name} has shape {np.shape(values)}, but time_s has {n} samples; "
                              "every column needs one value per sample")
    for name, values in columns.items():
        bad = np.flatnonzero(~np.isfinite(values))
        if bad.size:
            i = int(bad[0])
            raise RecordError(f"{_at(where, first_data_line, i)}: {name} = {values[i]} is not finite")
    t = columns["time_s"]
    bad = np.flatnonzero(np.diff(t) <= 0)
    if bad.size:
        i = int(bad[0]) + 1
        raise RecordError(f"{_at(where, first_data_line, i)}: time_s = {float(t[i])!r} does not increase "
                          f"(previous {float(t[i - 1])!r}); time must be strictly increasing")
    for name, message in _magnitude_problems(columns, where, first_data_line):
        if name in trusted:
            continue
        if warn:
            warnings.warn(message, RuntimeWarning, stacklevel=3)
        else:
            raise RecordError(message)


def _magnitude_problems(columns, where, first_data_line):
    """Columns whose values look like another unit than the record's SI one."""
    R = columns["radius_m"]
    i = int(np.argmax(np.abs(R - 0.0145)))
    if not (1e-3 < R[i] < 0.1):
        hint = " (a radius of 1.85 means someone wrote cm)" if 0.1 <= abs(R[i]) < 100 else ""
        yield "radius_m", (f"{_at(where, first_data_line, i)}: radius_m = {float(R[i])!r} is not a plausible "
                           f"radius in metres (expected 0.001–0.1 m){hint}; convert, or read with "
                           "units={'radius_m': 'cm'}")
    u = columns["voltage_V"]
    vmax = float(np.max(np.abs(u)))
    if 0 < vmax <= 20:
        i = int(np.argmax(np.abs(u)))
        yield "voltage_V", (f"{_at(where, first_data_line, i)}: voltage_V peaks at {float(u[i])!r} V, which looks "
                            "like kV (a DEA runs at kilovolts); read with units={'voltage_V': 'kV'}, or "
                            "units={'voltage_V': 'V'} if it is volts")
    P = columns["pressure_Pa"]
    pmax = float(np.max(np.abs(P)))
    if 0 < pmax <= 500:
        i = int(np.argmax(np.abs(P)))
        yield "pressure_Pa", (f"{_at(where, first_data_line, i)}: pressure_Pa peaks at {float(P[i])!r} Pa, which "
                              "looks like mmHg or kPa; read with units={'pressure_Pa': 'mmHg'}, or "
                              "units={'pressure_Pa': 'Pa'} if it is pascals")


def _read_lines(path: str, encoding: str | None) -> list[str]:
    """The file's lines: UTF-8 (a leading byte-order mark, as Excel writes, is dropped)
    unless `encoding` names another; a file that is not in it is refused with the line."""
    data = read_bytes(path)
    try:
        return data.decode(encoding or "utf-8-sig").splitlines()
    except UnicodeDecodeError as e:
        line = data[:e.start].count(b"\n") + 1
        hint = ("; if it was written as Latin-1/Windows-1252 (e.g. Excel's plain 'CSV'), read it with "
                "encoding='cp1252' (jaxdea: --encoding cp1252)") if encoding is None else ""
        raise RecordError(f"{path}: line {line}: byte {data[e.start:e.start + 1]!r} is not "
                          f"{encoding or 'UTF-8'}{hint}") from None
    except LookupError:
        raise RecordError(f"{path}: unknown encoding {encoding!r}") from None


def _metadata_lines(path, lines):
    """The `# key: value` lines before the header: the values, the line of each, and the
    header's line number."""
    found: dict[str, str] = {}
    lines_of: dict[str, int] = {}
    header_line = None
    for i, line in enumerate(lines, start=1):
        stripped = line.strip()
        if not stripped:
            continue
        if stripped.startswith("#"):
            body = stripped[1:].strip()
            if ":" not in body:
                raise RecordError(f"{path}: line {i}: metadata must be '# key: value', got {line!r}")
            key, value = body.split(":", 1)
            found[key.strip()] = value.strip()
            lines_of[key.strip()] = i
            continue
        header_line = i
        break
    if header_line is None:
        raise RecordError(f"{path}: no header line (expected e.g. {','.join(REQUIRED)})")
    return found, lines_of, header_line


def _header(path, lines, header_line, sep, rename) -> list[str]:
    """The header's column names, renamed, with every required one present once."""
    names = [c.strip() for c in lines[header_line - 1].split(sep)]
    for old in (rename or {}):
        if old not in names:
            raise RecordError(f"{path}: line {header_line}: rename names column {old!r}, which the header "
                              f"does not have (columns: {', '.join(names)})")
    names = [(rename or {}).get(n, n) for n in names]
    missing = [c for c in REQUIRED if c not in names]
    if missing:
        others = [c for c in (",", ";", "\t") if c != sep and c in lines[header_line - 1]]
        hint = (f"; its columns look separated by {others[0]!r}, not {sep!r} (sep=)" if len(names) == 1 and others
                else "; map the export's names with rename=")
        header = ", ".join(repr(n) for n in names)
        header = header if len(header) <= 200 else header[:200] + "..."
        raise RecordError(f"{path}: line {header_line}: missing required column(s) {', '.join(missing)} "
                          f"(the header has {header}){hint}")
    if len(set(names)) != len(names):
        dup = next(n for n in names if names.count(n) > 1)
        raise RecordError(f"{path}: line {header_line}: column {dup!r} appears twice")
    return names


def _rows(path, lines, header_line, names, sep, decimal) -> list:
    """Each data line's number and values, every cell a number."""
    rows = []
    for i in range(header_line, len(lines)):
        line = lines[i]
        if not line.strip():
            continue
        cells = line.split(sep)
        if len(cells) != len(names):
            raise RecordError(f"{path}: line {i + 1}: {len(cells)} values for {len(names)} columns")
        row = []
        for name, cell in zip(names, cells):
            text = cell.strip()
            if decimal != ".":
                text = text.replace(decimal, ".")
            try:
                row.append(float(text))
            except ValueError:
                raise RecordError(f"{path}: line {i + 1}: {name} = {cell.strip()!r} is not a number") from None
        rows.append((i + 1, row))
    return rows


def read_record(path: str | os.PathLike, *, sep: str = ",", decimal: str = ".",
                units: Mapping[str, str] | None = None, rename: Mapping[str, str] | None = None,
                encoding: str | None = None, metadata: Mapping[str, str] | None = None) -> Record:
    """Read and validate a record: a CSV file, or a MATLAB `.mat` file.

    **Arguments:**

    - `path`: the CSV file, or a `.mat` file (MATLAB v4–v7, as `save`, Simulink's
      "To Workspace" and dSPACE ControlDesk write; see `read_mat_variables` for how its
      variables are named).
    - `sep`, `decimal`: for lab exports with `;` separators and decimal commas.
    - `units`: explicit units of columns whose values are not SI, e.g.
      `{"radius_m": "mm", "voltage_V": "kV"}` (values are converted to SI).
    - `rename`: header names of a lab export (or a `.mat` file's variable names) mapped
      to the record's, e.g. `{"R [mm]": "radius_m", "U [kV]": "voltage_V"}` or
      `{"yout.time": "time_s", "yout.signals(2).values": "radius_m"}` (applied before
      `units`).
    - `encoding`: the file's text encoding; default UTF-8, with or without the byte-order
      mark Excel writes (`"cp1252"` for Excel's plain CSV on Windows).
    - `metadata`: metadata lines to add (e.g. `{"campaign": "theta2-step"}`); they win over
      the file's own.

    Raises `RecordError` naming the file, the line (or the variable) and the problem.
    """
    path = os.fspath(path)
    if not sep or any(c in sep for c in "\r\n"):
        raise RecordError(f"{path}: sep={sep!r}: give the column separator, e.g. ',' or ';'")
    if not decimal or decimal == sep:
        raise RecordError(f"{path}: decimal={decimal!r} with sep={sep!r}: the decimal mark must be one character "
                          "other than the separator, e.g. decimal=',' with sep=';'")
    if path.lower().endswith(".mat"):
        columns, found = read_mat_columns(path, rename, REQUIRED, OPTIONAL)
        return _finish(columns, found, {}, path, None, units, metadata)
    lines = _read_lines(path, encoding)
    found, lines_of, header_line = _metadata_lines(path, lines)
    names = _header(path, lines, header_line, sep, rename)
    rows = _rows(path, lines, header_line, names, sep, decimal)
    data = np.array([r for _, r in rows], dtype=float).reshape(len(rows), len(names))
    columns = {name: data[:, j].copy() for j, name in enumerate(names)}
    first = rows[0][0] if rows else header_line + 1
    return _finish(columns, found, lines_of, path, first, units, metadata)


_DIMENSIONS = {"time_s": "time", "pressure_Pa": "pressure", "voltage_V": "voltage", "command_V": "voltage",
               "radius_m": "length", "reference_m": "length", "current_A": "current"}


def _finish(columns, found, lines_of, path, first, units, metadata) -> Record:
    """Add the caller's `metadata` to the file's (`found`, at lines `lines_of`), convert
    the columns with explicit `units` to SI, validate, and build the record."""
    from . import units as _units

    found = {**found, **(metadata or {})}
    lines_of = {k: v for k, v in lines_of.items() if k not in (metadata or {})}
    for name, unit in (units or {}).items():
        if name not in columns:
            raise RecordError(f"{path}: units given for {name!r}, which is not a column")
        try:
            factor = _units.parse(f"1{unit}", _DIMENSIONS.get(name))
        except _units.UnitError as e:
            raise RecordError(f"{path}: units for {name!r}: {e}") from None
        columns[name] = columns[name] * factor
    _validate(columns, path, first, trusted=set(units or ()))
    _check_time_axis(columns["time_s"], found, lines_of, path, first)
    return Record(columns=columns, metadata=found, path=path)


# a step this many times the record's median step is a gap in the recording
GAP_FACTOR = 10.0


def _check_time_axis(t, metadata, metadata_lines, where, first_data_line):
    """A record is sampled at a steady rate: its median step agrees with
    `sample_rate_hz` (when the metadata give one) within 1 %, and no step is a gap
    (longer than `GAP_FACTOR` median steps)."""
    steps = np.diff(t)
    median = float(np.median(steps))
    text = metadata.get("sample_rate_hz", "").strip()
    if text:
        line = metadata_lines.get("sample_rate_hz")
        at = f"{where}: line {line}" if line else where
        try:
            rate = float(text)
        except ValueError:
            rate = math.nan
        if not (math.isfinite(rate) and rate > 0):
            raise RecordError(f"{at}: sample_rate_hz = {text!r} is not a positive number of samples per second")
        if abs(median * rate - 1.0) > 1e-2:
            hint = (" (is the time column in ms? read with units={'time_s': 'ms'})"
                    if abs(median * rate / 1e3 - 1.0) <= 1e-2 else "")
            raise RecordError(f"{at}: sample_rate_hz = {text} says a step of {1.0 / rate:g} s, but time_s advances "
                              f"by {median:g} per sample{hint}; correct the time column or sample_rate_hz")
    big = np.flatnonzero(steps > GAP_FACTOR * median)
    if big.size:
        i = int(big[0]) + 1
        raise RecordError(f"{_at(where, first_data_line, i)}: time_s jumps from {float(t[i - 1])!r} to "
                          f"{float(t[i])!r} s, a gap of {float(steps[i - 1]):g} s in a record sampled every "
                          f"{median:g} s; a record must have no gaps: split it there into two records")


def _fmt(x: float) -> str:
    return repr(float(x)) if math.isfinite(x) else str(x)


def write_record(path: str | os.PathLike, record: Record, *, overwrite: bool = False) -> None:
    """Write a record in the SPEC §7 format (full float precision: reading it back
    gives the same numbers), or as a MATLAB file when `path` ends in `.mat`. Refuses to
    replace an existing file unless `overwrite`."""
    path = os.fspath(path)
    _validate(record.columns, path, None, warn=True)  # never discard a finished run
    if path.lower().endswith(".mat"):
        write_mat_record(path, record, overwrite=overwrite)
        return
    meta = {"jaxdea-record": "1", **record.metadata}
    out = [f"# {k}: {v}" for k, v in meta.items()]
    names = list(record.columns)
    out.append(",".join(names))
    cols = [np.asarray(record.columns[n], dtype=float) for n in names]
    for j in range(len(cols[0])):
        out.append(",".join(_fmt(c[j]) for c in cols))
    write_text(path, "\n".join(out) + "\n", overwrite=overwrite)


def record_from_trajectory(traj, metadata: Mapping[str, str] | None = None, **extra) -> Record:
    """A record (time, pressure, voltage, radius, current) from a `Trajectory`."""
    columns = {
        "time_s": np.asarray(traj.ts),
        "pressure_Pa": np.asarray(traj.pressure),
        "voltage_V": np.asarray(traj.voltage),
        "radius_m": np.asarray(traj.radius),
        "current_A": np.asarray(traj.current),
    }
    columns.update({k: np.asarray(v) for k, v in extra.items()})
    return Record(columns=columns, metadata=dict(metadata or {}))
