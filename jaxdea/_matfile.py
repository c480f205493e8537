"""Records in MATLAB `.mat` files (v4 to v7, read and written through `scipy.io`).

A rig's software exports its signals as variables: plain vectors (`save`), or structs
such as Simulink's "Structure With Time" (`yout.time`, `yout.signals(k).values`) and
dSPACE ControlDesk's recorder (`rec.X.Data`, `rec.Y(k).Data`). `read_mat_variables`
names every numeric vector in such a file by its MATLAB path, so that `read_record`'s
`rename` maps the ones a record needs onto its columns.
"""

from __future__ import annotations

import io
import os
from collections.abc import Mapping

import numpy as np

from ._errors import RecordError
from ._misc import read_bytes, write_atomically

METADATA = "metadata"


def _flatten(name: str, value, out: dict) -> None:
    if isinstance(value, dict):
        for key, item in value.items():
            _flatten(f"{name}.{key}", item, out)
    elif isinstance(value, (list, tuple)) or (isinstance(value, np.ndarray) and value.dtype == object):
        items = list(value.ravel()) if isinstance(value, np.ndarray) else list(value)
        for k, item in enumerate(items, start=1):
            _flatten(f"{name}({k})", item, out)
    elif isinstance(value, np.ndarray) and value.dtype.kind in "fiub" and value.size >= 2:
        data = np.asarray(value, dtype=float)
        if data.ndim == 1:
            out[name] = data
        elif data.ndim == 2:
            if 1 in data.shape:
                out[name] = data.ravel()
            else:  # one signal per column (MATLAB's layout for N samples of k signals)
                data = data if data.shape[0] >= data.shape[1] else data.T
                for j in range(data.shape[1]):
                    out[f"{name}(:,{j + 1})"] = data[:, j].copy()


def _metadata_from(value, path: str) -> dict[str, str]:
    """A `metadata` variable: `key: value` lines (a char array or a cell of strings) or a
    struct of strings and numbers."""
    if isinstance(value, dict):
        return {str(k): str(v) for k, v in value.items()}
    lines = [value] if isinstance(value, str) else [str(v) for v in np.ravel(value)]
    meta = {}
    for line in "\n".join(lines).splitlines():
        if not line.strip():
            continue
        if ":" not in line:
            raise RecordError(f"{path}: variable {METADATA!r}: each line must be 'key: value', got {line!r}")
        key, text = line.split(":", 1)
        meta[key.strip()] = text.strip()
    return meta


def read_mat_variables(path: str) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """The numeric vectors of a `.mat` file by their MATLAB paths — `t`, `yout.time`,
    `yout.signals(2).values`, `data(:,3)` for the third column of a matrix — and the
    metadata of its `metadata` variable, if any. Raises `RecordError` for a file that
    is not a readable MATLAB file."""
    from scipy.io import loadmat
    from scipy.io.matlab import MatReadError

    data = read_bytes(path)
    try:
        raw = loadmat(io.BytesIO(data), squeeze_me=True, simplify_cells=True)
    except NotImplementedError:
        raise RecordError(f"{path}: a MATLAB v7.3 (HDF5) file, which jaxdea does not read; save it with "
                          "save(..., '-v7') or export CSV") from None
    except (MatReadError, ValueError, TypeError, OSError, EOFError, KeyError, IndexError) as e:
        raise RecordError(f"{path}: not a readable MATLAB .mat file ({type(e).__name__}: {e})") from None
    variables: dict[str, np.ndarray] = {}
    meta: dict[str, str] = {}
    for name, value in raw.items():
        if name.startswith("__"):
            continue
        if name == METADATA:
            meta = _metadata_from(value, path)
            continue
        _flatten(name, value, variables)
    return variables, meta


def read_mat_columns(path: str, rename: Mapping[str, str] | None, required: tuple, optional: tuple):
    """A record's columns from a `.mat` file: its variables named by `rename`, or already
    named like the `required` and `optional` columns, in that order; and its metadata."""
    variables, found = read_mat_variables(path)
    rename = dict(rename or {})
    for old in rename:
        if old not in variables:
            raise RecordError(f"{path}: rename names variable {old!r}, which the file does not have "
                              f"(numeric vectors: {', '.join(sorted(variables)) or 'none'})")
    columns = {}
    for name, values in variables.items():
        new = rename.get(name, name)
        if new in required + optional or name in rename:
            if new in columns:
                raise RecordError(f"{path}: two variables map to column {new!r}")
            columns[new] = values
    missing = [c for c in required if c not in columns]
    if missing:
        raise RecordError(f"{path}: no variable for {', '.join(missing)} (numeric vectors: "
                          f"{', '.join(sorted(variables)) or 'none'}); map them with rename=, e.g. "
                          "{'yout.time': 'time_s'}")
    n = len(columns["time_s"])
    for name, values in columns.items():
        if len(values) != n:
            raise RecordError(f"{path}: column {name!r} has {len(values)} samples, time_s has {n}")
    ordered = {c: columns[c] for c in required + optional if c in columns}
    ordered.update({c: v for c, v in columns.items() if c not in ordered})
    return ordered, found


def write_mat_record(path: str, record, *, overwrite: bool = False) -> None:
    """Write a record as a `.mat` file: one variable per column, and its metadata as a
    `metadata` char array of `key: value` lines (MATLAB: `load(path)`)."""
    from scipy.io import savemat

    path = os.fspath(path)
    data = {name: np.asarray(values, dtype=float) for name, values in record.columns.items()}
    meta = {"jaxdea-record": "1", **record.metadata}
    data[METADATA] = "\n".join(f"{k}: {v}" for k, v in meta.items())
    buffer = io.BytesIO()
    savemat(buffer, data, oned_as="column")

    def write(tmp):
        with open(tmp, "wb") as f:
            f.write(buffer.getvalue())

    write_atomically(path, write, overwrite=overwrite)
