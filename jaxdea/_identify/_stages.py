"""One identification stage (`fit_stage`): Θ1, Θ2, ρ or the joint refinement."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from .._errors import FitError, JaxdeaError
from .._model import Tube
from .._params import yeoh_to_abc
from .._records import Record
from ._branches import _with_branches
from ._campaign import _records_for_stage
from ._coordinates import Layout, _via_log_coordinates, fit_values
from ._experiment import _truncate, experiment_from_record
from ._optimise import STOP_DECREMENT, AbstractOptimiser, optimiser_from_name
from ._residuals import _Objective, _SharedEvaluation, make_residuals
from ._static import static_start
from ._uncertainty import FitResult, _bootstrap, gauss_newton_decrement, uncertainty

STAGES = ("theta1", "theta2", "rho", "joint")
STAGE_PARAMS = {
    "theta1": ("K1", "Ca", "Cb", "Cg"),
    "theta2": ("eta0", "k", "eta", "eps_r"),
    "rho": ("rho_s", "rho_p"),
}
STAGE_PARAMS["joint"] = STAGE_PARAMS["theta1"] + STAGE_PARAMS["theta2"] + STAGE_PARAMS["rho"]
# which signal each stage fits, and which records it wants (by the `campaign` metadata)
STAGE_SIGNALS = {"theta1": ("radius",), "theta2": ("radius",), "rho": ("current",), "joint": ("radius", "current")}


@dataclasses.dataclass(frozen=True)
class ReplayOptions:
    """How a stage replays its records and weights their residuals (`fit_stage(replay=)`).

    **Attributes:**

    - `sigma_radius`, `sigma_current`: the sensors' noise [m], [A]; the residuals are
      weighted by them and the standard errors are in their units.
    - `max_step`: the replay's largest integrator step [s].
    - `jacobian`: `"exact"` (forward mode through the discrete replay) or `"frozen"`
      (through the integrator's frozen-Jacobian tangent: the same residuals, no second
      derivatives of the model, cheaper to compile and to run).
    - `syringe`: how blocked-syringe records are replayed. `"closed"`: the fitted gas law
      closed on the simulated radius, the rig's own system. `"input"`: the law evaluated
      at the measured radius drives the replay, whose loss landscape is easier from a far
      start; the laser's noise then enters the replay as an input, so the standard errors
      are smaller than the estimates' scatter, and those of a closed replay (the joint
      refinement's) are the ones to quote. `"auto"`: closed in the joint refinement, input
      in the other stages.
    - `pressure_offsets`: fit each blocked-syringe record's pressure level as a nuisance
      parameter, with the pressure sensor's information on it (σ/√N of its samples) as a
      data row, so the standard errors include it (`FitResult.pressure_offsets`).
    - `pressure_slopes`: with `pressure_offsets`, the gas law's slope too, one relative
      correction per record, with the regression's standard error as its data row.
    - `ramp_pressure`: a record replayed with a smoothed pressure — the Θ1 ramp — gets
      corrections of the smoothing basis' coefficients fitted, with the pressure sensor's
      information on them as data rows (errors in variables).

    **Raises:** `JaxdeaError` for an unknown `jacobian` or `syringe`, or a noise or step
    that is not positive.
    """

    sigma_radius: float = 1e-6
    sigma_current: float = 2e-6
    max_step: float = 1e-3
    jacobian: str = "exact"
    syringe: str = "auto"
    pressure_offsets: bool = True
    pressure_slopes: bool = True
    ramp_pressure: bool = True

    def __post_init__(self):
        if self.jacobian not in ("exact", "frozen"):
            raise JaxdeaError(f"unknown jacobian {self.jacobian!r}; choose 'exact' or 'frozen'")
        if self.syringe not in ("auto", "closed", "input"):
            raise JaxdeaError(f"syringe={self.syringe!r}: choose 'auto', 'closed' or 'input'")
        for name in ("sigma_radius", "sigma_current", "max_step"):
            if not getattr(self, name) > 0:
                raise JaxdeaError(f"{name}={getattr(self, name)!r}: give a positive value")

    def closed_syringe(self, stage: str) -> bool:
        """Whether `stage` replays a blocked syringe closed on the simulated radius."""
        return self.syringe == "closed" or (self.syringe == "auto" and stage == "joint")


# a stage whose result only starts the next one (`fit_stage(tolerance="staged")`) stops when the
# step would remove less than this fraction of the noise's loss (the number of data residuals)
STAGED_FRACTION = 1e-3


def fit_stage(stage: str, records: Sequence[Record], start: Tube, *, optimizer: str | AbstractOptimiser = "lm",
              max_steps: int = 60, replay: ReplayOptions | None = None,
              sigma_radius: float = 1e-6, sigma_current: float = 2e-6, max_step: float = 1e-3,
              rtol: float = 1e-10, progress: Callable[[str], None] | None = None, learning_rate: float = 3e-2,
              prior_sigma: float | None = 1.0, prior: Tube | None = None, fixed: Sequence[str] = (),
              bootstrap: int = 0, seed: int = 0, jacobian: str = "exact",
              coordinates: str = "log", pressure_offsets: bool = True, pressure_slopes: bool = True,
              ramp_pressure: bool = True, syringe: str = "auto", static: bool = False,
              elastic: str = "auto", tolerance: float | str = STOP_DECREMENT) -> FitResult:
    """Fit one stage of the tube's parameters to records, through their replay.

    **Arguments:**

    - `stage`: `"theta1"` (K1, C1, C2, C3 on the slow ramp), `"theta2"` (η0, k_j, η_j, ε_r
      on the voltage steps), `"rho"` (ρ_s, ρ_p on the steps' current) or `"joint"` (all
      of them on all records).
    - `records`: the records; each stage takes those of its campaigns.
    - `start`: a `Tube`; the stage's parameters start there, the others are held.
    - `optimizer`: an `AbstractOptimiser` (`Minpack`, `LevenbergMarquardt`, `OptimistixLM`,
      `AdamLBFGS`, or your own), or its name (`optimiser_from_name`): `"lm"` (MINPACK's
      Levenberg–Marquardt), `"trf"`, `"lm-jax"` (jaxdea's Levenberg–Marquardt, which
      retries refused steps with more damping), `"optimistix"` or `"optax"` (Adam, then
      L-BFGS).
    - `max_steps`: the optimizer's budget of Jacobians.
    - `replay`: a `ReplayOptions`: how the records are replayed and their residuals
      weighted. Its fields may instead be given one by one as keywords (`sigma_radius`,
      `sigma_current`, `max_step`, `jacobian`, `syringe`, `pressure_offsets`,
      `pressure_slopes`, `ramp_pressure`), not both.
    - `rtol`: `"lm-jax"`'s relative tolerance on the loss.
    - `progress`: called with a line of text per iteration.
    - `learning_rate`: Adam's, for `optimizer="optax"`.
    - `prior_sigma`: a weak Gaussian prior on the log parameters, centred on `prior`
      (default: the start), with this standard deviation (1.0 = one e-fold; None: none).
      A parameter the records determine is not moved by it; one they cannot determine
      (K1, ρ_p) stays near the prior instead of drifting, and the uncertainty report
      names it. The prior is left out of the reported covariance.
    - `fixed`: parameter names to hold at their start values (e.g. `("K1",)`).
    - `bootstrap`, `seed`: K ≥ 2 parametric-bootstrap refits — the fitted model's output
      plus fresh sensor noise, refitted from the optimum with the same compiled residual
      and Jacobian; `FitResult.bootstrap` holds their scatter beside the Gauss–Newton
      errors (a ratio near 1 where the model is locally linear over the noise).
    - `coordinates`: how K1 and the Yeoh constants are fitted. `"log"`: log K1, log Cα,
      log Cβ, log Cγ (W > 0 by construction). `"linear"`: multiples of Table 1's values,
      every step out of the cone Cα, Cβ, Cγ > 0, K1 > 0 refused. `"auto"`: Θ1 in log
      coordinates for a third of `max_steps`, then linear (or linear from the static
      start, below); the joint refinement in log coordinates, then a linear polish for a
      third of `max_steps`; the other stages in log coordinates. An optimiser that
      traces the residual (`AdamLBFGS`, `OptimistixLM`) always runs in log coordinates (it
      cannot step around a point the linear ones refuse).
    - `static`: Θ1 on ramps at u = 0 first solves the static force balance for the Yeoh
      constants (`static_start`, one linear least-squares solve) and starts there when
      that lowers the loss; under `coordinates="auto"` the fit then runs in linear
      coordinates, with the optimiser's `for_refused_steps()` (MINPACK's LM served by
      jaxdea's).
    - `tolerance`: stop when one more Gauss–Newton step would lower the loss by less than
      this (`STOP_DECREMENT`: the estimates within a tenth of a standard error of the
      optimum); `"staged"`: by less than `STAGED_FRACTION` of the noise's loss (the number
      of data residuals), for a stage that only starts the next.
    - `elastic`: `"auto"`: stage Θ2 on records at a prescribed pressure (no blocked
      syringe) fits the Yeoh constants Cα, Cβ, Cγ beside its own parameters: the steps'
      radius at rest pins the static curve there, and Θ1's constants from a ramp, with its
      creep lag modelled by the start's creep, are off by more than the noise. `"held"`:
      Θ2 holds them.

    **Returns:** a `FitResult`: the fitted tube, the loss and its history, the standard
    errors, correlations and singular values, and the parameters not determined.

    **Raises:** `FitError` where the start's loss is not finite, or where the fit ends with
    a parameter the records leave unbounded grown past a finite number.
    """
    opt = optimiser_from_name(optimizer, rtol=rtol, learning_rate=learning_rate)
    replay = _replay_options(replay, sigma_radius=sigma_radius, sigma_current=sigma_current, max_step=max_step,
                             jacobian=jacobian, syringe=syringe, pressure_offsets=pressure_offsets,
                             pressure_slopes=pressure_slopes, ramp_pressure=ramp_pressure)
    _check_options(stage, opt, bootstrap, fixed, elastic, coordinates, tolerance)
    chosen = _records_for_stage(stage, records)
    names = _stage_names(stage, fixed, elastic, chosen)
    signals = STAGE_SIGNALS[stage]
    if stage == "joint":
        signals = ("radius", "current") if all(r.has("current_A") for r in chosen) else ("radius",)
    exps = _stage_experiments(stage, chosen, replay.closed_syringe(stage))
    guess = None  # the static force balance's Yeoh constants, solved once for the whole stage
    if static and stage == "theta1" and set(STAGE_PARAMS["theta1"]) <= set(names) \
            and all(not np.any(np.asarray(e.voltage)) for e in exps):
        guess = static_start(exps, start, sigma_radius=replay.sigma_radius)
        if guess is not None:  # the dynamic fit holds the creep at the ramp's lag
            creep_scale = float(guess.eta0) / float(start.params.eta0)
            start = Tube(eqx.tree_at(lambda p: [p.eta0, p.k, p.eta], start.params,
                                     [guess.eta0, guess.k, guess.eta]), start.geometry)
    if coordinates == "auto" and not opt.traced and guess is not None:
        # the static balance brings the start close: linear steps from there. The stage's
        # optimum often lies on the cone's boundary (Cγ → 0: the Yeoh constants take up
        # the ramp's creep lag with the creep held), where log coordinates crawl towards
        # log Cγ = -∞ and MINPACK cannot step around the refused points: jaxdea's LM can
        coordinates = "linear"
        opt = opt.for_refused_steps()
    if coordinates == "auto":
        if not opt.traced and stage in ("theta1", "joint") and any(nm in names for nm in ("Ca", "Cb", "Cg")):
            return _log_then_linear(stage, records, start, max_steps, bootstrap, seed, optimizer=opt, replay=replay,
                                    progress=progress, prior_sigma=prior_sigma, prior=prior or start, fixed=fixed,
                                    tolerance=tolerance)
        coordinates = "log"
    layout = Layout(names, start.n_branches, coordinates)
    prob = _StageProblem.build(stage, chosen, exps, layout, start, prior or start, signals, replay, prior_sigma)

    t0 = time.perf_counter()
    theta0 = prob.theta0
    history = [float(jnp.sum(prob.res(theta0) ** 2))]
    if not np.isfinite(history[0]):
        raise FitError(f"stage {stage}: the start gives a non-finite loss (beyond pull-in on some record?)")
    if guess is not None:
        theta0, history = _static_or_start(prob, guess, creep_scale, theta0, history, progress, stage)
    if progress:
        progress(prob.describe(len(exps), history[0]))
    tol = STAGED_FRACTION * float(np.sum(prob.data_mask)) if tolerance == "staged" else float(tolerance)
    # a traced optimiser gets the objective itself: a pytree, so its compiled loop or
    # gradient is reused by a fit of records of the same shapes
    res = prob.objective if opt.traced else prob.res
    theta, iters, reason = opt.minimise(res, prob.jac, theta0, max_steps=max_steps, tol=tol, history=history,
                                        progress=progress, label=stage)
    if tolerance == "staged":  # a looser stop and, through `identify`, a third of the budget, on purpose
        reason = (reason.replace("(raise max_steps)", "(a stage's budget: it only starts the next)")
                  .replace(f"(below {tol:.3g})", f"(below {tol:.3g}, a thousandth of the noise's loss: close "
                           "enough for the next stage)"))
    if progress:
        progress(f"{stage}: stopped: {reason}")
    return _result(prob, theta, iters, reason, history, time.perf_counter() - t0, tol, tolerance == "staged",
                   progress, bootstrap, seed, opt, max_steps)


def _log_then_linear(stage, records, start, max_steps, bootstrap, seed, **common) -> FitResult:
    """`coordinates="auto"` for the Yeoh constants: Θ1 a third of the steps in log
    coordinates, the rest linear; the joint refinement all in log, a third more linear."""
    short = max(3, max_steps // 3)
    log_steps, lin_steps = (short, max_steps) if stage == "theta1" else (max_steps, short)
    first = fit_stage(stage, records, start, max_steps=log_steps, coordinates="log", **common)
    fit = fit_stage(stage, records, Tube(first.params, start.geometry), max_steps=lin_steps, coordinates="linear",
                    bootstrap=bootstrap, seed=seed, **common)
    return dataclasses.replace(fit, iterations=first.iterations + fit.iterations,
                               seconds=first.seconds + fit.seconds, history=first.history + fit.history[1:])


def _replay_options(replay, **given) -> ReplayOptions:
    """`replay`, or the options given one by one; refused where both are given."""
    if replay is None:
        return ReplayOptions(**given)
    defaults = ReplayOptions()
    both = [k for k, v in given.items() if v != getattr(defaults, k)]
    if both:
        raise JaxdeaError(f"replay= and {', '.join(both)}= given together: set {', '.join(both)} in the "
                          "ReplayOptions (dataclasses.replace(replay, ...))")
    return replay


def _check_options(stage, optimizer, bootstrap, fixed, elastic, coordinates, tolerance):
    """Refuse an unknown choice before anything is compiled, naming the value and what is allowed."""
    if stage not in STAGES:
        raise JaxdeaError(f"unknown stage {stage!r}; choose from {', '.join(STAGES)}")
    if not (isinstance(bootstrap, int) and (bootstrap == 0 or bootstrap >= 2)):
        raise JaxdeaError(f"bootstrap = {bootstrap!r}: give 0 (none) or at least 2 refits (a scatter needs two)")
    unknown = [f for f in fixed if f not in STAGE_PARAMS["joint"]]
    if unknown:  # names of other stages are ignored here (`identify` passes one list to every stage)
        raise JaxdeaError(f"fixed={unknown}: not parameter names; choose from {', '.join(STAGE_PARAMS['joint'])}")
    if all(nm in fixed for nm in STAGE_PARAMS[stage]):
        raise JaxdeaError(f"stage {stage}: every parameter is fixed, nothing to fit")
    if elastic not in ("auto", "held"):
        raise JaxdeaError(f"elastic={elastic!r}: choose 'auto' or 'held'")
    if coordinates not in ("auto", "linear", "log"):
        raise JaxdeaError(f"coordinates={coordinates!r}: choose 'log', 'linear' or 'auto'")
    if coordinates == "linear" and optimizer.traced:
        raise JaxdeaError(f"coordinates='linear' refuses steps out of the Yeoh cone on the host, which "
                          f"{type(optimizer).__name__} cannot step around (it traces the residual); use "
                          "coordinates='log' with it")
    if tolerance != "staged" and (isinstance(tolerance, str) or not tolerance > 0):
        raise JaxdeaError(f"tolerance={tolerance!r}: give a positive decrement, or 'staged'")


def _stage_names(stage, fixed, elastic, chosen) -> tuple:
    """The parameters a stage moves: its own, less the fixed ones, and for Θ2 at a
    prescribed pressure the Yeoh constants too."""
    names = tuple(nm for nm in STAGE_PARAMS[stage] if nm not in fixed)
    if stage == "theta2" and elastic == "auto" and not any(r.metadata.get("syringe") == "blocked" for r in chosen):
        # at a prescribed pressure the steps' radius at rest is a point of the static curve,
        # which no pressure level of the fit can take up: the Yeoh constants are fitted too
        names = tuple(nm for nm in ("Ca", "Cb", "Cg") if nm not in fixed) + names
    return names


def _stage_experiments(stage, chosen, closed: bool) -> list:
    """The stage's records made ready to replay: a blocked syringe closed on the simulated
    radius or driven by its law at the measured one; ρ up to the end of its current window."""
    exps = [experiment_from_record(r, pressure="auto" if closed or r.metadata.get("syringe") != "blocked"
                                   else "syringe") for r in chosen]
    if stage == "rho":  # only the current window is fitted: replay up to its end, not the whole record
        exps = [_truncate(e,
                          int(np.flatnonzero(np.asarray(e.current_mask))[-1]) + 2) if np.any(np.asarray(e.current_mask))
                else e for e in exps]
    return exps


@dataclasses.dataclass
class _StageProblem:
    """A stage's least-squares problem: the compiled residual and Jacobian in the fit
    coordinates, the start θ, and the labels of the parameters and the nuisances."""

    stage: str
    layout: Layout
    start: Tube
    res: Callable
    jac: Callable
    theta0: jnp.ndarray
    labels: list
    off_labels: list
    scales: np.ndarray
    data_mask: np.ndarray
    n_off: int
    n_sl: int
    n_rp: int
    rec_names: list  # the blocked-syringe records' names, in the order of their nuisances
    ramps: list  # (name, experiment) of each ramp whose pressure polynomial is corrected
    objective: Callable  # the log layout's residuals as a pytree, for the traced optimisers

    def describe(self, n_records: int, loss: float) -> str:
        return (f"{self.stage}: {self.layout.size()} parameters"
                + (f" and {self.n_off} pressure level(s)" if self.n_off else "")
                + (" and slope(s)" if self.n_sl else "")
                + (f", {self.n_rp} ramp pressure coefficient(s)" if self.n_rp else "")
                + f", {n_records} record(s), start loss {loss:.4g}")

    @classmethod
    def build(cls, stage, chosen, exps, layout, start, prior, signals, replay: ReplayOptions, prior_sigma):
        # the compiled residual and Jacobian are always the log layout's; a linear fit goes
        # through them by the chain rule (`_via_log_coordinates`), so the two phases of
        # `coordinates="auto"` share one compilation
        core = dataclasses.replace(layout, coordinates="log")
        res = make_residuals(exps, core, start, signals, sigma_radius=replay.sigma_radius,
                             sigma_current=replay.sigma_current, max_step=replay.max_step,
                             pressure_offsets=replay.pressure_offsets,
                             pressure_slopes=replay.pressure_offsets and replay.pressure_slopes,
                             ramp_pressure=replay.ramp_pressure)
        n_off, n_sl, n_rp = res.n_offsets, res.n_slopes, res.n_ramp
        names = [r.path or r.metadata.get("condition", "record") for r in chosen]

        def name_of(e):
            return names[next(k for k, e2 in enumerate(exps) if e2 is e)]

        members = [e for g in res.members if g[0].closed_syringe for e in g] if n_off else []
        rec_names = [name_of(e) for e in members]
        ramps = [(name_of(e), e) for g in res.members if g[0].pressure_basis is not None for e in g] if n_rp else []
        off_labels = ([f"pressure_offset:{nm}" for nm in rec_names]
                      + [f"pressure_slope:{nm}" for nm in rec_names[:n_sl]]
                      + [f"ramp_pressure:{nm}:c{j}" for nm, e in ramps for j in range(int(e.pressure_basis.shape[1]))])
        n_x = n_off + n_sl + n_rp
        prior_params = prior.params
        if np.shape(prior_params.k) != np.shape(start.params.k):  # a prior of another order: its creep from the start
            prior_params = _with_branches(prior_params, start.params.k, start.params.eta)
        # one compilation of the objective and one of its Jacobian per stage and record shapes,
        # shared by the optimiser, the covariance and the bootstrap (and by later fits of
        # records of the same shapes, in either coordinates)
        objective = _Objective(tuple(res.groups), tuple(res.subs), core, start, tuple(signals), replay.sigma_radius,
                               replay.sigma_current, replay.jacobian == "frozen", core.to_theta(prior_params),
                               prior_sigma, tuple(res.nuisances))
        shared = _SharedEvaluation(objective)
        res_jit, jac_jit = shared.residual, shared.jacobian

        if layout.coordinates != "log":
            res_jit, jac_jit = _via_log_coordinates(layout, res_jit, jac_jit, layout.to_theta(prior_params),
                                                    prior_sigma, res.mask.size)
        return cls(stage, layout, start, res_jit, jac_jit, jnp.concatenate([layout.to_theta(start.params),
                                                                            jnp.zeros(n_x)]),
                   layout.labels + off_labels, off_labels, np.concatenate([layout.scales(), np.ones(n_x)]), res.mask,
                   n_off, n_sl, n_rp, rec_names, ramps, objective)


def _static_or_start(prob: _StageProblem, guess, creep_scale, theta0, history, progress, stage):
    """The static force balance's start where it gives the lower loss, else the given one."""
    theta_s = jnp.concatenate([prob.layout.to_theta(guess), jnp.zeros(prob.n_off + prob.n_sl + prob.n_rp)])
    loss_s = float(jnp.sum(prob.res(theta_s) ** 2))
    if progress:
        progress(f"{stage}: the force balance with the creep's lag gives C1 {float(guess.C1):.4g}, "
                 f"C2 {float(guess.C2):.4g}, C3 {float(guess.C3):.4g} and the creep scaled by "
                 f"{creep_scale:.3g}: loss {loss_s:.4g}"
                 + ("" if loss_s < history[0] else " (no better than the start: not used)"))
    return (theta_s, [loss_s]) if loss_s < history[0] else (theta0, history)


def _check_bounded(layout, theta, stage, reason):
    """A `FitError` naming the parameters whose value at θ is not finite: the fit ran
    along a direction the records (or its budget of steps) did not bound until exp(θ)
    overflowed."""
    with np.errstate(over="ignore"):
        values = fit_values(theta, layout.scales())
    bad = [(nm, lab, t) for nm, lab, v, t in zip(layout._names_per_label(), layout.labels, values, theta)
           if not np.isfinite(v)]
    if bad:
        names = ", ".join(f"{lab} (log value {t:.4g})" for _, lab, t in bad)
        creep = any(nm in ("k", "eta") for nm, _, _ in bad)
        raise FitError(f"stage {stage}: the fit ended ({reason}) where {names} is not a finite number: the records, "
                       "or the steps it was given, do not bound it. Raise max_steps if it ran out of them; "
                       + ("fit fewer creep branches, or hold " if creep else "hold ")
                       + "it at its start (fixed=, the command line's --fix), tighten the prior (prior_sigma), "
                       "or give records that excite it")


def _result(prob: _StageProblem, theta, iters, reason, history, seconds, tol, staged, progress, bootstrap, seed,
            optimizer, max_steps) -> FitResult:
    """The fit's result at θ: the parameters, their Gauss–Newton uncertainty (and bootstrap),
    the nuisances' values, and a word where the fit stopped short of its optimum."""
    layout, stage, n_p = prob.layout, prob.stage, prob.layout.size()
    _check_bounded(layout, np.asarray(theta[:n_p]), stage, reason)
    r_opt, J_opt = np.asarray(prob.res(theta)), np.asarray(prob.jac(theta))
    loss = float(r_opt @ r_opt)
    decrement = gauss_newton_decrement(J_opt, r_opt)
    params = layout.from_theta(theta[:n_p], prob.start.params)
    if progress and decrement > max(1.0, tol) and not staged:
        # on the W > 0 cone's face Cγ = 0, where the stage's optimum may lie
        if "Cg" in layout.names and float(yeoh_to_abc(params.C1, params.C2, params.C3)[2]) < 1e-4 * float(params.C1):
            progress(f"{stage}: stopped on the boundary of W > 0 (Cγ = C1 - C2²/(4 C3) ≈ 0), where the unconstrained "
                     f"Gauss–Newton step ({decrement:.3g} in loss) leaves the cone: the records ask for a softer "
                     "large-strain response than a Yeoh solid with W > 0 (with the creep held, often the ramp's "
                     "creep lag: fit it jointly)")
        else:
            progress(f"{stage}: stopped {decrement:.3g} in loss short of its optimum (the Gauss–Newton decrement): "
                     f"the estimates may be a standard error or more from it; raise max_steps")
    std, corr, sv, bad, _ = uncertainty(lambda _: r_opt, theta, prob.labels, jacobian=lambda _: J_opt,
                                        data_rows=prob.data_mask.size, scales=prob.scales)
    bad = [b for b in bad if b not in prob.off_labels]
    boot = (_bootstrap(prob.res, prob.jac, prob.data_mask, theta, prob.labels, std, bootstrap, seed, optimizer,
                       max_steps, progress, stage) if bootstrap else None)
    th = np.asarray(theta)
    if boot:  # the parameters' refits (the pressure levels' scatter stays in std)
        boot["theta"] = [t[:n_p] for t in boot["theta"]]
    n_off, n_sl = prob.n_off, prob.n_sl
    offsets = {nm: {"offset_Pa": float(th[n_p + k]), "std_Pa": float(std[n_p + k]),
                    **({"slope": float(th[n_p + n_off + k]), "slope_std": float(std[n_p + n_off + k])}
                       if k < n_sl else {})}
               for k, nm in enumerate(prob.rec_names)}
    j0 = n_p + n_off + n_sl
    for nm, e in prob.ramps:  # the ramp's polynomial input, corrected
        m = int(e.pressure_basis.shape[1])
        corr_pa = np.asarray(e.pressure_basis) @ th[j0:j0 + m]
        offsets[nm] = {"ramp_coefficients_Pa": th[j0:j0 + m].tolist(), "ramp_std_Pa": std[j0:j0 + m].tolist(),
                       "ramp_correction_rms_Pa": float(np.sqrt(np.mean(corr_pa ** 2)))}
        j0 += m
    return FitResult(stage, params, layout.labels, th[:n_p], loss, int(r_opt.size), iters, seconds, std[:n_p],
                     corr[:n_p, :n_p], sv, bad, history, boot, layout.scales(), offsets or None, decrement, reason)
