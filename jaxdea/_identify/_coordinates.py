"""Fit coordinates: which parameters a fit moves (`Layout`) and how θ maps to them, log or linear."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from .._errors import JaxdeaError
from .._params import TubeParams, abc_to_yeoh, yeoh_to_abc

# --- parameter vectors ------------------------------------------------------------


# The elastic block's fit coordinates. `"log"` (the default) is SPEC §4 verbatim: log K1 and
# log Cα, log Cβ, log Cγ. The static response is linear in (K1, C1, C2, C3), so
# `coordinates="linear"` fits them as multiples of Table 1's values and keeps W > 0 by
# refusing every step that leaves the cone Cα, Cβ, Cγ > 0, K1 > 0 (the residuals are NaN
# there: Levenberg–Marquardt rejects the step and shrinks its trust region). In log-Cα/Cβ/Cγ
# coordinates the Θ1 valley of K1 against the Yeoh constants is curved, and in log K1, K1 → 0
# is a false stationary point (the gradient in log K1 is K1 times the gradient in K1).
LINEAR_SCALE = {"K1": 854.34, "C1": 294.28e3, "C2": -26.09e3, "C3": 0.76e3}  # Table 1
_YEOH_LABELS = {"Ca": "C1", "Cb": "C2", "Cg": "C3"}  # the Yeoh block's labels in linear coordinates


def fit_values(theta, scales) -> np.ndarray:
    """The parameter values at the fit coordinates θ (`scales`: `Layout.scales()`, 0 for log)."""
    th, sc = np.asarray(theta, float), np.asarray(scales, float)
    return np.where(sc == 0, np.exp(np.where(sc == 0, th, 0.0)), th * sc)


def relative_std(theta, std, scales) -> np.ndarray:
    """Relative standard errors from standard errors in the fit coordinates (σ of log x
    is the relative error; a linear coordinate's is σ_θ/|θ|)."""
    th, sd, sc = np.asarray(theta, float), np.asarray(std, float), np.asarray(scales, float)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(sc == 0, sd, sd / np.abs(th))


@dataclasses.dataclass(frozen=True)
class Layout:
    """Which parameters a fit moves and how a vector θ maps to them: log coordinates for
    the positive parameters; K1 and the Yeoh constants as log K1, log Cα, log Cβ, log Cγ
    (default) or linear (`coordinates="linear"`)."""

    names: tuple[str, ...]
    n_branches: int
    coordinates: str = "log"

    def __post_init__(self):
        if self.coordinates not in ("linear", "log"):
            raise JaxdeaError(f"coordinates={self.coordinates!r}: choose 'linear' or 'log'")
        yeoh = [nm for nm in self.names if nm in _YEOH_LABELS]
        if self.coordinates == "linear" and yeoh and len(yeoh) != 3:
            raise JaxdeaError(f"coordinates='linear' fits the Yeoh constants together; fix all or none of Ca, Cb, Cg "
                              f"(got {yeoh}), or use coordinates='log'")

    def _linear(self, nm) -> bool:
        return self.coordinates == "linear" and (nm == "K1" or nm in _YEOH_LABELS)

    @property
    def labels(self) -> list[str]:
        out = []
        for nm in self.names:
            if nm in ("k", "eta"):
                out += [f"{nm}{j + 1}" for j in range(self.n_branches)]
            else:
                out.append(_YEOH_LABELS[nm] if self._linear(nm) and nm in _YEOH_LABELS else nm)
        return out

    def scales(self) -> np.ndarray:
        """Per label: the scale of a linear coordinate (value = θ·scale), 0 for a log one."""
        return np.array([LINEAR_SCALE.get(lab, 0.0) if self._linear(nm) else 0.0
                         for nm, lab in zip(self._names_per_label(), self.labels)])

    def _names_per_label(self):
        return [nm for nm in self.names for _ in range(self.n_branches if nm in ("k", "eta") else 1)]

    def size(self) -> int:
        return len(self.labels)

    def to_theta(self, params: TubeParams) -> jax.Array:
        if self.coordinates == "linear":
            yeoh = {"Ca": params.C1 / LINEAR_SCALE["C1"], "Cb": params.C2 / LINEAR_SCALE["C2"],
                    "Cg": params.C3 / LINEAR_SCALE["C3"]}
        else:
            yeoh = dict(zip(("Ca", "Cb", "Cg"), (jnp.log(c) for c in yeoh_to_abc(params.C1, params.C2, params.C3))))
        k1 = params.K1 / LINEAR_SCALE["K1"] if self._linear("K1") else jnp.log(params.K1)
        vals = {"K1": k1, **yeoh, "eta0": params.eta0, "k": params.k, "eta": params.eta, "eps_r": params.eps_r,
                "rho_s": params.rho_s, "rho_p": params.rho_p}
        parts = [jnp.atleast_1d(vals[nm] if nm == "K1" or nm in _YEOH_LABELS else jnp.log(vals[nm]))
                 for nm in self.names]
        return jnp.concatenate(parts)

    def _values(self, theta):
        vals = {}
        i = 0
        for nm in self.names:
            m = self.n_branches if nm in ("k", "eta") else 1
            t = theta[i:i + m]
            if self._linear(nm):
                v = t * LINEAR_SCALE[_YEOH_LABELS.get(nm, nm)]
            else:
                v = jnp.exp(t)
            vals[nm] = v if m > 1 or nm in ("k", "eta") else v[0]
            i += m
        return vals

    def from_theta(self, theta, base: TubeParams) -> TubeParams:
        vals = self._values(theta)
        if self.coordinates == "linear":
            C1, C2, C3 = vals.get("Ca", base.C1), vals.get("Cb", base.C2), vals.get("Cg", base.C3)
        else:
            Ca0, Cb0, Cg0 = yeoh_to_abc(base.C1, base.C2, base.C3)
            C1, C2, C3 = abc_to_yeoh(vals.get("Ca", Ca0), vals.get("Cb", Cb0), vals.get("Cg", Cg0))
        return TubeParams(vals.get("K1", base.K1), C1, C2, C3, vals.get("eta0", base.eta0), vals.get("k", base.k),
                          vals.get("eta", base.eta), vals.get("eps_r", base.eps_r), vals.get("rho_s", base.rho_s),
                          vals.get("rho_p", base.rho_p))

    def log_coordinates(self, theta):
        """θ of this layout in the log layout's coordinates (the same names, log K1, log Cα,
        log Cβ, log Cγ; entries past `size()` — pressure levels, slopes — unchanged) and
        the Jacobian of that map, as NumPy arrays; NaN entries outside the cone K1 > 0,
        Cα, Cβ, Cγ > 0. The identity for a log layout."""
        th = np.array(theta, float)
        D = np.eye(th.size)
        if self.coordinates == "log":
            return th, D
        pos = {nm: i for i, nm in enumerate(self._names_per_label()) if nm == "K1" or nm in _YEOH_LABELS}
        out = th.copy()
        with np.errstate(invalid="ignore", divide="ignore"):
            if "K1" in pos:
                i = pos["K1"]
                out[i], D[i, i] = np.log(th[i] * LINEAR_SCALE["K1"]), 1.0 / th[i]
            if "Ca" in pos:  # all three (checked in __post_init__)
                ia, ib, ig = pos["Ca"], pos["Cb"], pos["Cg"]
                a, b, c = th[ia], th[ib], th[ig]
                C1, C2, C3 = a * LINEAR_SCALE["C1"], b * LINEAR_SCALE["C2"], c * LINEAR_SCALE["C3"]
                G = C1 - C2**2 / (4 * C3)  # Cγ
                out[ia] = 0.5 * np.log(C3)  # log Cα
                out[ib] = np.log(-C2 / 2) - 0.5 * np.log(C3)  # log Cβ
                out[ig] = np.log(G)
                D[ia, ia], D[ia, ib], D[ia, ig] = 0.0, 0.0, 0.5 / c
                D[ib, ia], D[ib, ib], D[ib, ig] = 0.0, 1.0 / b, -0.5 / c
                D[ig, ia] = LINEAR_SCALE["C1"] / G
                D[ig, ib] = -C2 * LINEAR_SCALE["C2"] / (2 * C3) / G
                D[ig, ig] = C2**2 * LINEAR_SCALE["C3"] / (4 * C3**2) / G
        return out, D

    def feasible(self, theta, base: TubeParams):
        """False outside the cone K1 > 0, Cα, Cβ, Cγ > 0 (W > 0); always True in log coordinates."""
        if self.coordinates == "log":
            return jnp.asarray(True)
        v = self._values(theta)  # raw values: TubeParams would refuse an infeasible one outside jit
        K1, C1, C2, C3 = v.get("K1", base.K1), v.get("Ca", base.C1), v.get("Cb", base.C2), v.get("Cg", base.C3)
        return (K1 > 0) & (C3 > 0) & (C2 < 0) & (C1 > C2**2 / (4 * C3))


def _via_log_coordinates(layout: Layout, res: Callable, jac: Callable, centre, prior_sigma, n_data: int):
    """The residual and Jacobian of a fit in `layout`'s (linear) coordinates from the log
    layout's compiled ones: the data rows are the log residual at
    `layout.log_coordinates(θ)`, their Jacobian that residual's times the map's Jacobian
    (the chain rule: the same function and derivative, no second compilation); the weak
    prior's rows are this layout's own, (θ − centre)/σ in its coordinates, as the direct
    linear residual has them. Outside the cone every row is NaN (the optimisers refuse the step)."""
    n_p = layout.size()
    n_rows = n_data + (0 if prior_sigma is None else n_p)
    centre = np.asarray(centre, float)

    def residual(theta, _=None):
        th = np.asarray(theta, float)
        th_log, _ = layout.log_coordinates(th)
        if not np.all(np.isfinite(th_log)):
            return np.full(n_rows, np.nan)
        r = np.asarray(res(jnp.asarray(th_log)))[:n_data]
        return r if prior_sigma is None else np.concatenate([r, (th[:n_p] - centre) / prior_sigma])

    def jacobian(theta, _=None):
        th = np.asarray(theta, float)
        th_log, D = layout.log_coordinates(th)
        if not np.all(np.isfinite(th_log)):
            return np.full((n_rows, th.size), np.nan)
        J = np.asarray(jac(jnp.asarray(th_log)))[:n_data] @ D
        if prior_sigma is None:
            return J
        return np.concatenate([J, np.eye(n_p, th.size) / prior_sigma])

    return residual, jacobian
