"""Creep branches: growing and pruning them, the default start and the truth reduced to a
fitted order."""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from .._errors import JaxdeaError
from .._model import Tube
from .._params import TubeParams

# --- starts, staging, validation -------------------------------------------------------


def default_start(n_branches: int = 4) -> Tube:
    """A start that is not the truth: Table 1 with every parameter scaled by a fixed,
    documented factor (×1.2 or ×0.8; the Yeoh constants so that the start stays inside
    the cone $C_\\alpha, C_\\beta, C_\\gamma > 0$), and for n < 4 branches the Table 1
    branches in `fit_creep_order`'s order (4.4 s, 0.21 s, 4.2 s). Against a tube drawn
    within ±10 % of Table 1, this start is 10–30 % off every parameter."""
    p = TubeParams()
    if not 1 <= n_branches <= len(_BRANCH_LADDER):
        raise JaxdeaError(f"n_branches = {n_branches} must lie in 1..{len(_BRANCH_LADDER)}")
    keep = np.sort(np.asarray(_BRANCH_LADDER[:n_branches]))  # in the order fit_creep_order adds them
    f = [1.2, 0.8]
    return Tube(TubeParams(p.K1 * 1.2, p.C1 * 1.2, p.C2 * 0.8, p.C3 * 1.2, p.eta0 * 0.8,
                           np.asarray(p.k)[keep] * np.array([f[j % 2] for j in range(len(keep))]),
                           np.asarray(p.eta)[keep] * np.array([f[(j + 1) % 2] for j in range(len(keep))]),
                           p.eps_r * 0.8, p.rho_s * 1.2, p.rho_p * 0.8))


# Table 1's branches in the order a growing model adds them: 4.4 s, 0.21 s, then the
# second slow one (4.2 s), then 0.67 ms, which acts at the 1 ms sample interval as a
# dashpot beside η0 (`reduced_truth`)
_BRANCH_LADDER = (2, 1, 0, 3)


def _grow(k, eta, j):
    """The creep branches of the next order: Table 1's branch j (×1.2 in k, ×0.8 in η, as
    `default_start`), or, where a fitted branch lies within a factor 2 of its τ, that
    branch split in two of half its stiffness and τ × 0.85, × 1.15 (a start beside the
    previous optimum instead of one that double-counts the stiffness)."""
    table = TubeParams()
    k_t, eta_t = np.asarray(table.k), np.asarray(table.eta)
    k, eta = [float(v) for v in k], [float(v) for v in eta]
    tau_new = eta_t[j] / k_t[j]
    if k:
        tau = np.asarray(eta) / np.asarray(k)
        i = int(np.argmin(np.abs(np.log(tau / tau_new))))
        if abs(np.log(tau[i] / tau_new)) < np.log(2.0):
            half = k[i] / 2
            k[i], eta[i] = half, half * tau[i] * 0.85
            return k + [half], eta + [half * tau[i] * 1.15]
    return k + [k_t[j] * 1.2], eta + [eta_t[j] * 0.8]


def _with_branches(params: TubeParams, k, eta) -> TubeParams:
    return dataclasses.replace(params, k=jnp.asarray(k, jnp.float64), eta=jnp.asarray(eta, jnp.float64))


DEAD_BRANCH = 1e-6  # a creep branch stiffer than this fraction of the stiffest one is live


def _live_branches(params: TubeParams) -> np.ndarray:
    k = np.asarray(params.k, float)
    return k > DEAD_BRANCH * float(np.max(k))


def reduced_truth(truth: TubeParams, fitted: TubeParams, *, dashpot_below: float = 1e-3) -> dict:
    """What a model with fewer creep branches than `truth` should find, to compare a fit
    with a known (virtual) tube: each true branch with τ = η/k below `dashpot_below`
    (the records' sample interval) acts at the records' time scales as a dashpot η in
    parallel with η0 (its force k d with ḋ = v − d/τ is η v for ωτ ≪ 1), so the
    equivalent η0 is η0 + Σ η of those; every other true branch joins the fitted
    branch nearest in log τ, and parallel branches of equal τ add (k and η sum: exact
    when their τ are equal, approximate otherwise — `tau_spread` says how far apart the
    merged ones are). Returns {"eta0", "k", "eta", "tau_spread", "groups",
    "folded_into_eta0"}; a fitted branch no true branch joins gets NaN."""
    k_t, eta_t = np.asarray(truth.k, float), np.asarray(truth.eta, float)
    tau_t = eta_t / k_t
    tau_f = np.asarray(fitted.eta, float) / np.asarray(fitted.k, float)
    fast = tau_t < dashpot_below
    if np.any(tau_f < dashpot_below):  # the fit has its own fast branch: nothing is folded into η0
        fast = np.zeros_like(fast)
    eta0 = float(truth.eta0) + float(np.sum(eta_t[fast]))
    nf = tau_f.size
    k_eq, eta_eq, spread = np.full(nf, np.nan), np.full(nf, np.nan), np.full(nf, np.nan)
    groups = [[] for _ in range(nf)]
    for i in np.flatnonzero(~fast):
        groups[int(np.argmin(np.abs(np.log(tau_f) - np.log(tau_t[i]))))].append(int(i))
    for j, g in enumerate(groups):
        if g:
            k_eq[j], eta_eq[j] = k_t[g].sum(), eta_t[g].sum()
            spread[j] = float(tau_t[g].max() / tau_t[g].min())
    return {"eta0": eta0, "k": k_eq, "eta": eta_eq, "tau_spread": spread, "groups": groups,
            "folded_into_eta0": np.flatnonzero(fast).tolist()}
