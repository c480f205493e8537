"""`FitResult` and the Gauss–Newton uncertainty of a fit: standard errors, correlations,
the decrement and the parametric bootstrap."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from .._params import TubeParams
from ._coordinates import fit_values, relative_std

# --- results --------------------------------------------------------------------------


@dataclasses.dataclass
class FitResult:
    """A fitted stage: parameters, loss, uncertainties, identifiability."""

    stage: str
    params: TubeParams
    labels: list[str]
    theta: np.ndarray
    loss: float  # sum of squared weighted residuals
    n_residuals: int
    iterations: int
    seconds: float
    std: np.ndarray  # standard errors in the fit coordinates: of a log one ≈ relative, of a linear one see `scales`
    correlation: np.ndarray
    singular_values: np.ndarray
    unidentifiable: list[str]
    history: list[float]
    bootstrap: dict | None = None  # fit_stage(bootstrap=K): the refits' scatter against std
    scales: np.ndarray | None = None  # per label: a linear coordinate's scale (value = θ·scale), 0 for log
    # per blocked-syringe record: the fitted level [Pa] and its std (and the slope's); per smoothed
    # ramp record: its polynomial's fitted coefficient corrections [Pa], their stds, the rms correction
    pressure_offsets: dict | None = None
    # the loss one more Gauss–Newton step would remove, ||U^T r||² at the result (J = U S V^T,
    # with the prior's rows): ≪ 1 at an optimum, where a parameter's error is its noise; ~1 or
    # more means the fit stopped a standard error or more short of it (the step budget ran out)
    decrement: float = float("nan")
    stop_reason: str = ""  # why the optimiser stopped, in words

    @property
    def std_log(self) -> np.ndarray:
        """Deprecated: `std` (it holds the linear coordinates' errors too)."""
        import warnings

        warnings.warn("FitResult.std_log is deprecated and will be removed; use FitResult.std", DeprecationWarning,
                      stacklevel=2)
        return self.std

    @property
    def relative_std(self) -> np.ndarray:
        """Relative standard errors of the parameters (`std` through the coordinates)."""
        return relative_std(self.theta, self.std, self.scales)

    def summary(self) -> dict:
        return {
            "stage": self.stage,
            "loss": self.loss,
            "rms_weighted_residual": math.sqrt(self.loss / max(self.n_residuals, 1)),
            "n_residuals": self.n_residuals,
            "iterations": self.iterations,
            "seconds": self.seconds,
            "parameters": {lab: float(v) for lab, v in zip(self.labels, fit_values(self.theta, self.scales))},
            "relative_std_error": {lab: float(s) for lab, s in zip(self.labels, self.relative_std)},
            "singular_values": [float(v) for v in self.singular_values],
            "correlation": [[float(c) for c in row] for row in self.correlation],
            "unidentifiable": self.unidentifiable,
            "gauss_newton_decrement": self.decrement,
            "stop_reason": self.stop_reason,
            **({"pressure_offsets": self.pressure_offsets} if self.pressure_offsets else {}),
            **({"bootstrap": self.bootstrap} if self.bootstrap else {}),
        }


def gauss_newton_decrement(J, r) -> float:
    """The loss a full Gauss–Newton step from here would remove, ‖Uᵀr‖² with
    J = U S Vᵀ (numerically zero singular values left out): a convergence measure on
    the noise's scale — at a least-squares optimum it is 0; 1 means the estimate is about
    one standard error (along some direction) short of it."""
    J, r = np.asarray(J, float), np.asarray(r, float)
    ok = np.all(np.isfinite(J), axis=1) & np.isfinite(r)
    U, sv, _ = np.linalg.svd(J[ok], full_matrices=False)
    U = U[:, sv > sv[0] * 1e-12] if sv.size and sv[0] > 0 else U[:, :0]
    return float(np.sum((U.T @ r[ok]) ** 2))


def uncertainty(residuals: Callable, theta, labels, *, threshold: float = 0.1, known_noise: bool = True,
                jacobian: Callable | None = None, data_rows: int | None = None, scales=None):
    """Gauss–Newton covariance at `theta`: standard errors of the log parameters
    (≈ relative errors), correlations, singular values of the Jacobian (log parameters,
    noise-weighted residuals), and the parameters the data cannot determine (relative
    standard error above `threshold`).

    With `known_noise` (default) the residuals are taken to be weighted by the true
    sensor noise, so the covariance is $(J^TJ)^{-1}$: what the records could tell at the
    rig's noise, also for noise-free records. Otherwise it is scaled by the residual
    variance $s^2 = \\|r\\|^2/(N - p)$.

    `data_rows`: the residuals' first rows that are data; the rest (a prior's) are left
    out, so the errors say what the records determine. A prior that holds a parameter
    the data cannot see would otherwise make the parameters it trades with look
    determined: a prior that pins K1 lends C3, which trades with it, a precision the
    records do not have."""
    J = np.asarray((jacobian or jax.jacfwd(residuals))(theta))
    r = np.asarray(residuals(theta))
    if data_rows is not None:
        J, r = J[:data_rows], r[:data_rows]
    dof = max(J.shape[0] - J.shape[1], 1)
    s2 = 1.0 if known_noise else max(float(r @ r) / dof, 1e-300)
    U, sv, Vt = np.linalg.svd(J, full_matrices=False)
    inv = np.full_like(sv, np.inf)
    ok = sv > sv[0] * 1e-14
    inv[ok] = 1.0 / sv[ok] ** 2
    cov = (Vt.T * np.where(np.isfinite(inv), inv, 0.0)) @ Vt * s2
    std = np.sqrt(np.maximum(np.diag(cov), 0.0))
    # a direction with (numerically) no singular value leaves its parameters undetermined
    for j in np.flatnonzero(~np.isfinite(inv)):
        std[np.abs(Vt[j]) > 0.1] = np.inf
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov / np.outer(std, std)
    corr = np.where(np.isfinite(corr), corr, 0.0)
    rel = std if scales is None else relative_std(theta, std, scales)
    bad = [lab for lab, sd in zip(labels, rel) if not sd < threshold]
    return std, corr, sv, bad, s2


def _bootstrap(res, jac, data_mask, theta, labels, std, n, seed, optimizer, max_steps, progress, stage):
    """Parametric bootstrap with the compiled residual: the synthetic record k has the
    weighted residual r(θ) − m·(r(θ̂) + ε_k) (m: the measured samples; the model's own
    output at θ̂ plus unit noise), so no recompilation per data set."""
    import scipy.optimize

    rng = np.random.default_rng(seed)
    r_hat = np.asarray(res(theta))
    m = np.zeros(r_hat.shape, bool)
    m[: data_mask.size] = data_mask  # the prior's rows (after the data) get no noise
    from ._optimise import Minpack

    method = optimizer.method if isinstance(optimizer, Minpack) else "lm"
    thetas = []
    for k in range(n):
        shift = np.where(m, r_hat + rng.standard_normal(r_hat.shape), 0.0)
        out = scipy.optimize.least_squares(lambda th: np.asarray(res(jnp.asarray(th))) - shift,
                                           np.asarray(theta), jac=lambda th: np.asarray(jac(jnp.asarray(th))),
                                           method=method, x_scale="jac", xtol=1e-10, ftol=1e-10, gtol=1e-10,
                                           max_nfev=4 * max_steps)
        thetas.append(out.x)
        if progress:
            progress(f"{stage}: bootstrap refit {k + 1}/{n}")
    thetas = np.asarray(thetas)
    sd = thetas.std(axis=0, ddof=1) if n > 1 else np.full(len(labels), np.nan)
    return {"refits": n, "seed": seed, "std_log": {lab: float(v) for lab, v in zip(labels, sd)},
            "ratio_to_gauss_newton": {lab: float(v / g) if g > 0 and np.isfinite(g) else None
                                      for lab, v, g in zip(labels, sd, std)},
            "theta": thetas.tolist()}
