"""The creep model's order (`fit_creep_order`) and the whole identification (`identify`)."""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Callable, Sequence

import equinox as eqx
import numpy as np

from .._errors import FitError, JaxdeaError
from .._model import Tube
from .._params import TubeParams
from .._records import Record
from ._branches import _BRANCH_LADDER, _grow, _live_branches, _with_branches, default_start
from ._campaign import with_campaigns
from ._optimise import AbstractOptimiser
from ._stages import fit_stage
from ._uncertainty import FitResult


@dataclasses.dataclass
class OrderResult:
    """The model-order loop of stage Θ2: one fit per number of creep branches, the
    information criteria of each, and the chosen order."""

    fits: dict  # n -> FitResult
    criteria: dict  # n -> {"aic", "bic"}
    chosen: int
    criterion: str

    @property
    def best(self) -> FitResult:
        return self.fits[self.chosen]

    def summary(self) -> dict:
        return {"criterion": self.criterion, "chosen": self.chosen,
                "orders": {str(n): {"loss": f.loss, "rms_weighted_residual": f.summary()["rms_weighted_residual"],
                                    "seconds": f.seconds, **self.criteria[n], "unidentifiable": f.unidentifiable}
                           for n, f in self.fits.items()}}


def fit_creep_order(records: Sequence[Record], start: Tube, *, orders: Sequence[int] = (1, 2, 3, 4),
                    criterion: str = "bic", progress: Callable[[str], None] | None = None, stage: str = "theta2",
                    starts: dict | None = None, greedy: bool = False, **kw) -> OrderResult:
    """Stage Θ2 for n = 1, 2, ... creep branches (the paper tests up to n = 4), each fit
    warm-started from the previous one plus one new branch (`_grow`: Table 1's next
    time scale, scaled ×1.2 in k and ×0.8 in η like `default_start`, or a fitted branch
    of nearly that τ split in two; never the truth),
    and the order chosen by the information criterion (`"bic"` or `"aic"`).

    On the paper's records one branch misses the 0.2 s creep, and the two ~4 s branches
    of Table 1 cannot be told apart from 10 s of data.

    `stage="joint"`: the same loop on the joint refinement (every parameter, all
    records), where the order is chosen with the elastic constants free too; `starts`
    ({n: Tube}) gives a fit's own start for an order (e.g. the staged fit of that order),
    else it grows from the previous order's fit. `greedy`: stop at the first order whose
    criterion is no lower than the previous fitted order's (the records do not support
    another branch), instead of fitting every order."""
    if stage not in ("theta2", "joint"):
        raise JaxdeaError(f"fit_creep_order: stage {stage!r}; choose 'theta2' or 'joint'")
    if criterion not in ("aic", "bic"):
        raise JaxdeaError(f"unknown criterion {criterion!r}; choose 'aic' or 'bic'")
    orders = sorted(set(int(n) for n in orders))
    if not orders or orders[0] < 1 or orders[-1] > len(_BRANCH_LADDER):
        raise JaxdeaError(f"orders {orders} must lie in 1..{len(_BRANCH_LADDER)}")
    fits, crit = {}, {}
    unsupported = set()  # orders whose added branches the records do not determine
    k, eta = [], []
    params = start.params
    for n in range(1, orders[-1] + 1):
        k, eta = _grow(k, eta, _BRANCH_LADDER[n - 1])
        if n not in orders:
            continue
        tube_n = Tube(_with_branches(params, k, eta), start.geometry)
        if starts and n in starts:
            tube_n = starts[n]
        fit = fit_stage(stage, records, tube_n, progress=progress, **kw)
        fits[n], crit[n] = fit, information_criteria(fit)
        params = fit.params
        k, eta = list(np.asarray(fit.params.k)), list(np.asarray(fit.params.eta))
        if progress:
            progress(f"{stage} with {n} branch(es): loss {fit.loss:.6g}, AIC {crit[n]['aic']:.1f}, "
                     f"BIC {crit[n]['bic']:.1f}")
        previous = [m for m in fits if m < n]
        if greedy and previous and crit[n][criterion] >= crit[max(previous)][criterion]:
            if progress:
                progress(f"{stage}: {n} branches do not lower the {criterion.upper()}: no more branches fitted")
            break
        if greedy and previous and _undetermined_branches(fit):
            unsupported.add(n)
            if progress:
                progress(f"{stage}: these records do not determine the branches of {n} "
                         f"({', '.join(_undetermined_branches(fit))}): no more branches fitted")
            break
    chosen = min((n for n in fits if n not in unsupported), key=lambda n: crit[n][criterion])
    return OrderResult(fits, crit, chosen, criterion)


def _undetermined_branches(fit: FitResult) -> list[str]:
    """The creep branches' stiffnesses and viscosities a fit names as not determined."""
    return [lab for lab in fit.unidentifiable if re.fullmatch(r"k\d+|eta[1-9]\d*", lab)]


RESOLVED_SAMPLES = 10  # a creep branch's time scale must span this many sample intervals to be grown


def _more_branches(fit: FitResult, records, geometry, common: dict, progress, criterion: str = "bic") -> FitResult:
    """The joint refinement grown by one creep branch at a time (`_grow`, from the
    converged fit) while the information criterion falls. Stage Θ2 cannot see a branch
    that the elastic and resistive mismatch of its start hides; with every parameter
    free, the joint fit can.

    A branch more is tried only where the records ask for one: while the loss exceeds
    what the sensors' noise explains (n + 5√(2n) for n data residuals: at the noise floor
    no branch can pay its way), and while the next branch's time scale exceeds
    `RESOLVED_SAMPLES` sample intervals (a faster branch acts at the samples as a dashpot
    beside η0, and trades with the RC circuit's time constant)."""
    dt = min(float(np.median(np.diff(np.asarray(r.time, float)))) for r in records)
    table = TubeParams()
    best = fit
    for _ in range(len(_BRANCH_LADDER)):
        # a branch the fit switched off (k → 0) counts as none: the next one grows in its place
        live = _live_branches(best.params)
        n = int(np.sum(live))
        crit = _criterion(best.loss, best.n_residuals, len(best.labels) - 2 * int(np.sum(~live)), criterion)
        if n >= len(_BRANCH_LADDER):
            break
        j = _BRANCH_LADDER[n]
        if not best.loss > best.n_residuals + 5 * math.sqrt(2 * best.n_residuals):
            break
        if float(table.eta[j] / table.k[j]) < RESOLVED_SAMPLES * dt:
            break
        k, eta = _grow(list(np.asarray(best.params.k)[live]), list(np.asarray(best.params.eta)[live]), j)
        try:
            cand = fit_stage("joint", records, Tube(_with_branches(best.params, k, eta), geometry), **common)
        except FitError:
            break
        c = information_criteria(cand)[criterion]
        if progress:
            progress(f"joint with {n + 1} branches: loss {cand.loss:.6g}, {criterion.upper()} {c:.1f} "
                     f"(with {n}: {crit:.1f})")
        spent = dict(seconds=best.seconds + cand.seconds, iterations=best.iterations + cand.iterations)
        if not c < crit or _undetermined_branches(cand):  # the time spent on it counts to the stage
            if progress:
                why = (f"do not lower the {criterion.upper()}" if not c < crit else
                       f"are not determined by these records ({', '.join(_undetermined_branches(cand))})")
                progress(f"joint: {n + 1} branches {why}: {n} kept")
            return dataclasses.replace(best, **spent)
        best = dataclasses.replace(cand, **spent)
    return best


def _criterion(loss: float, n: int, k: int, criterion: str) -> float:
    rss = max(loss, 1e-300)
    return n * math.log(rss / n) + (2 * k if criterion == "aic" else k * math.log(n))


def joint_starts(theta2: OrderResult, tube: Tube) -> dict:
    """The joint order loop's start: Θ2's fit of its smallest order with `tube`'s
    resistivities (the ρ stage's), as `fit_creep_order(stage="joint", starts=)` takes it."""
    n0 = min(theta2.fits)
    return {n0: Tube(dataclasses.replace(theta2.fits[n0].params, rho_s=tube.params.rho_s, rho_p=tube.params.rho_p),
                     tube.geometry)}


def information_criteria(fit: FitResult) -> dict:
    return {c: _criterion(fit.loss, fit.n_residuals, len(fit.labels), c) for c in ("aic", "bic")}


# --- the staged workflow and its report ---------------------------------------------------


AUTO_ORDERS = (2, 3, 4)  # `identify(orders="auto")`: from Table 1's two time scales up


def identify(records: Sequence[Record], *, stages: Sequence[str] = ("theta1", "theta2", "rho", "joint"),
             start: Tube | None = None, optimizer: str | AbstractOptimiser = "lm", max_steps: int = 60,
             progress: Callable[[str], None] | None = None, orders: Sequence[int] | str | None = None,
             **kw) -> tuple[Tube, list[FitResult]]:
    """The paper's staged identification from `start` (default `default_start()`):
    each stage starts from the previous one's result. Returns the tube and the fits.

    `orders` (e.g. `(1, 2)`): stage Θ2 and the joint refinement fit each number of creep
    branches (`fit_creep_order`) and keep the one BIC chooses; the joint loop starts its
    smallest order from Θ2's fit of that order (with the ρ stage's resistivities), so the
    order is chosen again where every parameter moves. `"auto"`: stage Θ2 fits 2, 3, 4
    branches, each grown from the last, and stops at the first that does not lower the
    BIC (`AUTO_ORDERS`); the joint refinement starts from Θ2's choice and grows one branch
    at a time while its residual exceeds the noise's and the BIC falls (`_more_branches`).
    None: the start's
    branches.

    Every stage's prior (`fit_stage(prior=)`) is `start` unless `prior` is given. Each
    stage but the last stops as soon as it is close enough to start the next
    (`fit_stage(tolerance="staged")`), within a third of `max_steps`."""
    tube = default_start() if start is None else start
    records = with_campaigns(records, progress)
    # every stage's prior is centred on this start, not on the previous stage's result: a
    # parameter the records cannot determine (K1) stays near it instead of following the chain
    kw.setdefault("prior", tube)
    fits = []
    max_step = kw.pop("max_step", None)
    theta2_orders = None
    elastic = None  # stage Θ1's K1, C1, C2, C3
    for n_stage, stage in enumerate(stages):
        common = dict(optimizer=optimizer, max_steps=max_steps, progress=progress, max_step=max_step or 1e-3, **kw)
        if n_stage < len(stages) - 1:  # only a start for the next stage: a looser stop, a third of the budget
            common.setdefault("tolerance", "staged")
            common["max_steps"] = max(5, max_steps // 3)
        if orders == "auto" and stage == "theta2":
            loop = fit_creep_order(records, tube, orders=AUTO_ORDERS, greedy=True, **common)
            fit = loop.best
            if progress:
                progress(f"{stage}: {loop.chosen} creep branch(es) chosen by BIC")
        elif orders and orders != "auto" and stage in ("theta2", "joint"):
            starts = joint_starts(theta2_orders, tube) if stage == "joint" and theta2_orders is not None else None
            loop = fit_creep_order(records, tube, orders=orders, stage=stage, starts=starts, **common)
            if stage == "theta2":
                theta2_orders = loop
            fit = loop.best
            if progress:
                progress(f"{stage}: {loop.chosen} creep branch(es) chosen by BIC")
        else:
            try:
                fit = fit_stage(stage, records, tube, **common)
            except FitError:
                # Θ2 at a prescribed pressure fits the Yeoh constants on the steps alone, which
                # may carry the tube past its limit point at the ramp's top: start from Θ1's
                if stage != "joint" or elastic is None:
                    raise
                tube = Tube(eqx.tree_at(lambda p: [p.K1, p.C1, p.C2, p.C3], tube.params, list(elastic)),
                            tube.geometry)
                if progress:
                    progress(f"{stage}: the previous stage's elastic constants fail on some record; "
                             "started from stage theta1's")
                fit = fit_stage(stage, records, tube, **common)
        if stage == "theta1":
            elastic = (fit.params.K1, fit.params.C1, fit.params.C2, fit.params.C3)
        if orders == "auto" and stage == "joint":
            fit = _more_branches(fit, records, tube.geometry, common, progress)
        tube = Tube(fit.params, tube.geometry)
        fits.append(fit)
        if progress:
            progress(f"{stage}: done in {fit.seconds:.1f} s, loss {fit.loss:.6g}"
                     + (f"; not determined by these records: {', '.join(fit.unidentifiable)}" if fit.unidentifiable
                        else ""))
    return tube, fits
