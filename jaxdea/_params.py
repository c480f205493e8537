"""Parameters of the DEA tube: the known geometry and the identifiable set.

Both are `equinox.Module`s whose fields are float64 JAX arrays, so a tube is a
pytree: it can be differentiated, vmapped over and fitted.
"""

from __future__ import annotations

import difflib
import json
import math
import os
from collections.abc import Mapping
from typing import Any

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._errors import ParameterError, RecordError
from ._misc import is_traced, write_text

EPS0 = 8.854e-12
"""Vacuum permittivity in F/m (the paper prints "nF/m": a typo)."""


def _f64(x) -> Array:
    return jnp.asarray(x, dtype=jnp.float64)


def _check(name: str, value, *, positive: bool = True, finite: bool = True) -> None:
    """Check a parameter value when it is concrete (skipped under tracing)."""
    if is_traced(value):
        return
    arr = np.asarray(value, dtype=float)
    if finite and not np.all(np.isfinite(arr)):
        raise ParameterError(f"{name} = {arr.tolist()} is not finite; it must be a finite number")
    if positive and not np.all(arr > 0):
        raise ParameterError(f"{name} = {arr.tolist()} must be > 0")


class Geometry(eqx.Module):
    """Known constants of the tube (SPEC §1), SI units.

    **Arguments:**

    - `l0`: half length, clamp to middle point [m].
    - `r0`: undeformed radius [m].
    - `h0`: wall thickness [m].
    - `ha0`: thickness of one active layer [m].
    - `he0`: thickness of one electrode [m].
    - `m`: moving mass [kg].
    - `eps0`: vacuum permittivity [F/m].
    - `n_layers`: number of active layers $N_c$ (default $h_0/h_{a0} = 10$).
    - `volume`: elastomer volume $V_{ol}$ [m³] (default $2\\pi r_0 h_0 \\cdot 2 l_0$).
    """

    l0: Float[Array, ""]
    r0: Float[Array, ""]
    h0: Float[Array, ""]
    ha0: Float[Array, ""]
    he0: Float[Array, ""]
    m: Float[Array, ""]
    eps0: Float[Array, ""]
    n_layers: Float[Array, ""]
    volume: Float[Array, ""]

    def __init__(
        self,
        l0=0.0235,
        r0=0.0145,
        h0=1.0e-3,
        ha0=100e-6,
        he0=8e-6,
        m=14.68e-3,
        eps0=EPS0,
        n_layers=None,
        volume=None,
    ):
        self.l0 = _f64(l0)
        self.r0 = _f64(r0)
        self.h0 = _f64(h0)
        self.ha0 = _f64(ha0)
        self.he0 = _f64(he0)
        self.m = _f64(m)
        self.eps0 = _f64(eps0)
        self.n_layers = _f64(self.h0 / self.ha0 if n_layers is None else n_layers)
        self.volume = _f64(
            2 * jnp.pi * self.r0 * self.h0 * 2 * self.l0 if volume is None else volume
        )

    def __check_init__(self):
        for name in ("l0", "r0", "h0", "ha0", "he0", "m", "eps0", "n_layers", "volume"):
            _check(f"Geometry.{name}", getattr(self, name))


# the identifiable parameters that must be > 0, and those that need only be finite
_POSITIVE = ("K1", "eta0", "k", "eta", "eps_r", "rho_s", "rho_p")
_FINITE = ("C1", "C2", "C3")


class TubeParams(eqx.Module):
    """The identifiable parameters of the tube (SPEC §4), SI units.

    Defaults are the paper's Table 1. `k` and `eta` hold one entry per creep branch;
    any number $n \\ge 0$ of branches is allowed.

    Naming: the paper's Table 1 labels are swapped (SPEC §3). Here `rho_s` is the
    series (electrode) resistivity, the paper's "$\\rho_l$ = 1.50 Ω·m" as printed, and
    `rho_p` the parallel (leakage) resistivity, the paper's "$\\rho_d$ = 55.39 TΩ·m".
    """

    K1: Float[Array, ""]
    C1: Float[Array, ""]
    C2: Float[Array, ""]
    C3: Float[Array, ""]
    eta0: Float[Array, ""]
    k: Float[Array, " n"]
    eta: Float[Array, " n"]
    eps_r: Float[Array, ""]
    rho_s: Float[Array, ""]
    rho_p: Float[Array, ""]

    def __init__(
        self,
        K1=854.34,
        C1=294.28e3,
        C2=-26.09e3,
        C3=0.76e3,
        eta0=59.20,
        k=(1.14e3, 0.61e3, 0.55e3, 1.76e3),
        eta=(4.84e3, 0.13e3, 2.40e3, 1.18),
        eps_r=2.74,
        rho_s=1.50,
        rho_p=55.39e12,
    ):
        self.K1 = _f64(K1)
        self.C1 = _f64(C1)
        self.C2 = _f64(C2)
        self.C3 = _f64(C3)
        self.eta0 = _f64(eta0)
        self.k = jnp.atleast_1d(_f64(k))
        self.eta = jnp.atleast_1d(_f64(eta))
        self.eps_r = _f64(eps_r)
        self.rho_s = _f64(rho_s)
        self.rho_p = _f64(rho_p)

    def __check_init__(self):
        if self.k.shape[-1:] != self.eta.shape[-1:]:
            raise ParameterError(
                f"k has {self.k.shape[-1]} creep branches but eta has {self.eta.shape[-1]}; "
                "give one stiffness and one damping per branch"
            )
        for name in _POSITIVE:
            _check(f"TubeParams.{name}", getattr(self, name))
        for name in _FINITE:
            _check(f"TubeParams.{name}", getattr(self, name), positive=False)

    @property
    def n_branches(self) -> int:
        return self.k.shape[-1]

    def out_of_range(self):
        """Whether any parameter is outside what `__check_init__` allows (non-finite, or
        not > 0 where it must be): a boolean array, for checks under `jit` and `vmap`,
        where `__check_init__` cannot see the values."""
        bad = jnp.zeros((), bool)
        for name in _POSITIVE:
            v = getattr(self, name)
            bad = bad | jnp.any(~jnp.isfinite(v) | (v <= 0))
        for name in _FINITE:
            bad = bad | ~jnp.isfinite(getattr(self, name))
        return bad


DEFAULT_PARAMS = TubeParams()
"""The paper's Table 1 parameters (four creep branches; ρ_s and ρ_p by role, SPEC §3)."""


# --- Yeoh re-parameterisation and log-space transforms ----------------------


def yeoh_to_abc(C1, C2, C3):
    """$(C_1, C_2, C_3) \\to (C_\\alpha, C_\\beta, C_\\gamma)$ with
    $C_1 = C_\\beta^2 + C_\\gamma$, $C_2 = -2C_\\alpha C_\\beta$, $C_3 = C_\\alpha^2$."""
    Ca = jnp.sqrt(C3)
    Cb = -C2 / (2 * Ca)
    Cg = C1 - Cb**2
    return Ca, Cb, Cg


def abc_to_yeoh(Ca, Cb, Cg):
    """$(C_\\alpha, C_\\beta, C_\\gamma) \\to (C_1, C_2, C_3)$; $W > 0$ whenever all three are > 0."""
    return Cb**2 + Cg, -2 * Ca * Cb, Ca**2


class LogParams(eqx.Module):
    """Unconstrained coordinates of `TubeParams`: logs of the positive parameters,
    with the Yeoh constants through $(\\log C_\\alpha, \\log C_\\beta, \\log C_\\gamma)$."""

    log_K1: Float[Array, ""]
    log_Ca: Float[Array, ""]
    log_Cb: Float[Array, ""]
    log_Cg: Float[Array, ""]
    log_eta0: Float[Array, ""]
    log_k: Float[Array, " n"]
    log_eta: Float[Array, " n"]
    log_eps_r: Float[Array, ""]
    log_rho_s: Float[Array, ""]
    log_rho_p: Float[Array, ""]


def to_log(params: TubeParams) -> LogParams:
    """Map parameters to unconstrained log coordinates (raises if $C_\\alpha, C_\\beta, C_\\gamma > 0$ fails)."""
    Ca, Cb, Cg = yeoh_to_abc(params.C1, params.C2, params.C3)
    if not is_traced((Ca, Cb, Cg)):
        for name, v in (("C_alpha = sqrt(C3)", Ca), ("C_beta = -C2/(2 C_alpha)", Cb),
                        ("C_gamma = C1 - C_beta^2", Cg)):
            if not np.all(np.asarray(v) > 0):
                raise ParameterError(
                    f"{name} = {np.asarray(v).tolist()} is not > 0 (C1={np.asarray(params.C1)}, "
                    f"C2={np.asarray(params.C2)}, C3={np.asarray(params.C3)}); the Yeoh "
                    "re-parameterisation needs C3 > 0, C2 < 0 and C1 > C2^2/(4 C3)"
                )
    return LogParams(
        jnp.log(params.K1), jnp.log(Ca), jnp.log(Cb), jnp.log(Cg), jnp.log(params.eta0),
        jnp.log(params.k), jnp.log(params.eta), jnp.log(params.eps_r),
        jnp.log(params.rho_s), jnp.log(params.rho_p),
    )


def from_log(lp: LogParams) -> TubeParams:
    """Inverse of `to_log`."""
    C1, C2, C3 = abc_to_yeoh(jnp.exp(lp.log_Ca), jnp.exp(lp.log_Cb), jnp.exp(lp.log_Cg))
    return TubeParams(
        jnp.exp(lp.log_K1), C1, C2, C3, jnp.exp(lp.log_eta0), jnp.exp(lp.log_k),
        jnp.exp(lp.log_eta), jnp.exp(lp.log_eps_r), jnp.exp(lp.log_rho_s), jnp.exp(lp.log_rho_p),
    )


# --- parameter files (SPEC §7) ----------------------------------------------

_SCALAR_KEYS = ("K1", "C1", "C2", "C3", "eta0", "eps_r", "rho_s", "rho_p")


def params_to_dict(params: TubeParams) -> dict[str, Any]:
    out: dict[str, Any] = {key: float(getattr(params, key)) for key in _SCALAR_KEYS}
    out["k"] = [float(v) for v in np.asarray(params.k)]
    out["eta"] = [float(v) for v in np.asarray(params.eta)]
    return {key: out[key] for key in ("K1", "C1", "C2", "C3", "eta0", "k", "eta", "eps_r", "rho_s", "rho_p")}


def params_from_dict(data: Mapping[str, Any], source: str = "<dict>") -> TubeParams:
    names = (*_SCALAR_KEYS, "k", "eta")
    # other keys are kept for what identification adds; one that looks like a parameter's
    # name but is not it is a misspelling, not an extra
    for key in data:
        if key in names:
            continue
        close = [n for n in names if n.lower() == str(key).lower()] or difflib.get_close_matches(
            str(key), names, n=1, cutoff=0.75)
        if close:
            raise RecordError(f"{source}: key {key!r} is not a parameter; did you mean {close[0]!r}? "
                              f"(parameters: {', '.join(names)})")
    missing = [k for k in names if k not in data]
    if missing:
        raise RecordError(f"{source}: parameter file lacks key(s) {missing}; "
                          f"required: {list(names)} (SI units)")
    values = {}
    for key in _SCALAR_KEYS:
        v = data[key]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise RecordError(f"{source}: {key} = {v!r} is not a finite number")
        values[key] = float(v)
    for key in ("k", "eta"):
        v = data[key]
        if not isinstance(v, list) or not all(
            isinstance(e, (int, float)) and not isinstance(e, bool) and math.isfinite(e) for e in v
        ):
            raise RecordError(f"{source}: {key} = {v!r} must be a list of finite numbers, one per creep branch")
        values[key] = [float(e) for e in v]
    try:
        return TubeParams(**values)
    except ParameterError as e:
        raise RecordError(f"{source}: {e}") from None


def load_params(path: str | os.PathLike) -> TubeParams:
    """Read a parameter file (JSON, SI units, SPEC §7)."""
    path = os.fspath(path)
    if not path.strip():
        raise RecordError(f"parameter file {path!r}: an empty name; give the path of a JSON parameter file")
    try:
        with open(path, encoding="utf-8-sig") as f:
            data = json.load(f)
    except FileNotFoundError:
        raise RecordError(f"{path}: no such parameter file") from None
    except IsADirectoryError:
        raise RecordError(f"{path}: is a folder, not a parameter file") from None
    except UnicodeDecodeError as e:
        raise RecordError(f"{path}: not UTF-8 text ({e.reason} at byte {e.start})") from None
    except json.JSONDecodeError as e:
        raise RecordError(f"{path}: line {e.lineno}: not valid JSON ({e.msg})") from None
    if not isinstance(data, dict):
        raise RecordError(f"{path}: a parameter file must hold a JSON object")
    return params_from_dict(data, source=path)


def save_params(path: str | os.PathLike, params: TubeParams, extra: Mapping[str, Any] | None = None,
                *, overwrite: bool = False) -> None:
    """Write a parameter file; `extra` adds keys (uncertainties, loss, records used)."""
    path = os.fspath(path)
    data = params_to_dict(params)
    if extra:
        clash = set(extra) & set(data)
        if clash:
            raise ParameterError(f"extra keys {sorted(clash)} would shadow parameters")
        data.update(extra)
    write_text(path, json.dumps(data, indent=2) + "\n", overwrite=overwrite)

