"""The tuning problem: the log-barrier objective over the batch, its exact gradient, and the tuner.

**Method: an interior-point (log-barrier) method.** Each constraint's peak over the run
is replaced by a soft maximum, $\\tau \\log \\sum_k e^{x_k/\\tau}$ of the quantity in
units of its limit ($\\tau$ = `Limits.sharpness`), which is never below the true peak, so
a point feasible by the soft measure is feasible by the true one. The objective is

$$F_\\mu(\\theta) = \\frac{S(\\{f_i(\\theta)\\})}{S_0} - \\mu \\frac{1}{n}\\sum_{i,c}\\log m_{ic}(\\theta),$$

with $S$ the statistic of the batch's costs (mean, a quantile or CVaR), $S_0$ its value at
the start and $m_{ic} = 1 - \\text{softmax}_{ic}$ the margins; outside the feasible set,
or where a loop blew up or the rig's guard tripped, $F_\\mu = +\\infty$. optax's L-BFGS
directions (`optax.scale_by_lbfgs`) with a backtracking line search on the host
(`jaxdea._tuning.backtracking_lbfgs`: the full step, halved until $F_\\mu$ is finite and
falls enough) minimises $F_\\mu$ for $\\mu$ =
`BARRIER_WEIGHTS` in turn, each warm-started from the last; every trial is one pass of
the compiled value and gradient, which is the tuning's one large program. Every iterate
stays feasible, so the reported optimum never violates a constraint; the start must be
feasible (the paper's point is), and a start that is not is refused with the
constraint, the plant and the margin named.

The gradient is exact: forward mode through the fixed-step loop (every RODAS4 step's
Jacobian differentiated too), all parameters' tangents in one pass, over the whole batch
in one compiled program.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._errors import ParameterError
from .._model import Tube
from .._statics import prestretch_pressure, target_charge
from .._tuning import OptaxDirections, Scenario, _members, backtracking_lbfgs, idapbc_gains
from ..constants import BREAKDOWN_FIELD
from ._plants import (
    BARRIER_WEIGHTS,
    LOOPS,
    OBSERVERS,
    Limits,
    PlantSet,
    _check_statistic,
    _member_terms,
    statistic,
)


class TuningProblem(eqx.Module):
    """Everything the robust objective depends on apart from the tuned values."""

    names: tuple = eqx.field(static=True)
    make_controller: Callable = eqx.field(static=True)
    model: Tube
    factors: jax.Array
    params: tuple = eqx.field(static=True)
    plants_label: str = eqx.field(static=True)
    scenario: Scenario = eqx.field(static=True)
    limits: Limits
    loop: str = eqx.field(static=True)
    observer: str | None = eqx.field(static=True)
    noise: bool = eqx.field(static=True)
    statistic: str = eqx.field(static=True)
    # the rig's noise seed is traced: another seed runs the same compiled programs
    seed: jax.Array = eqx.field(converter=lambda s: jnp.asarray(s, jnp.int64))
    rounding: jax.Array = eqx.field(default=False, converter=lambda r: jnp.asarray(r, bool))

    def terms(self, log_values, target=None):
        """Per plant: cost, soft peaks, true peaks, tripped, metrics; `target` [m] in place
        of the scenario's (a traced value)."""
        key = jax.random.key(self.seed)
        target = self.scenario.target if target is None else target
        args = (log_values, self.names, self.make_controller, self.model, self.params, self.scenario, target,
                self.loop, self.observer, self.noise, key, self.limits, self.rounding)
        return _members(_member_terms, self.factors, args)

    @property
    def plants(self) -> PlantSet:
        return PlantSet(np.asarray(self.factors), self.params, self.plants_label)

    def with_plants(self, plants: PlantSet) -> TuningProblem:
        """The same problem on other plants (e.g. a fresh Monte Carlo check set)."""
        return dataclasses.replace(self, factors=jnp.asarray(plants.factors, jnp.float64), params=tuple(plants.params),
                                   plants_label=plants.label)

    def barrier(self, log_values, mu, scale, target=None):
        """$F_\\mu$ (module docstring) and the statistic of the costs."""
        cost, soft, _, tripped, _ = self.terms(log_values, target)
        return _barrier(cost, soft, tripped, mu, scale, self.statistic)


def _barrier(cost, soft, tripped, mu, scale, name: str):
    """$F_\\mu$ and the statistic `name` from the plants' costs, soft peaks and trips."""
    stat = statistic(cost, name)
    margin = 1.0 - soft
    ok = jnp.all(margin > 0) & ~jnp.any(tripped) & jnp.all(jnp.isfinite(cost))
    logs = jnp.log(jnp.where(margin > 0, margin, 1.0))
    value = stat / scale - mu * jnp.sum(logs) / cost.shape[0]
    return jnp.where(ok, value, jnp.inf), stat


@eqx.filter_jit
def _target_charge_on(model: Tube, target, prestretch):
    """Q* at `target` on `model` held at `prestretch` (NaN where no voltage reaches it): one
    small program, where the eager check would run its operations one by one on every pass
    of the tuning."""
    return target_charge(model, target, prestretch_pressure(model, prestretch), check=False)


def _target_apart(problem: TuningProblem):
    """`problem` with the target taken out of its scenario (a static argument of the
    compiled programs), and the target as an array: one compiled program serves every
    target. The plants' label, which the objective does not read, is left out too, so
    that another plant set of the same size (a check set) runs the same program. The
    target must be one the model reaches (the observer is designed there): checked here,
    on the host, so that the compiled programs hold no check that calls back to it."""
    sc = problem.scenario
    target, prestretch = (jnp.asarray(v, jnp.float64) for v in (sc.target, sc.prestretch))
    if bool(jnp.isnan(_target_charge_on(problem.model, target, prestretch))):
        target_charge(problem.model, sc.target, prestretch_pressure(problem.model, sc.prestretch))  # names it
    apart = dataclasses.replace(problem, scenario=dataclasses.replace(sc, target=0.0), plants_label="")
    return apart, target


@eqx.filter_jit
def _terms_at(problem: TuningProblem, target, log_values):
    return problem.terms(log_values, target)


@eqx.filter_jit
def _value_and_grad_at(problem: TuningProblem, target, log_values, mu, scale):
    """$F_\\mu$, its exact gradient (forward mode, one pass for all parameters) and the
    statistic."""

    def f(x):
        v, stat = problem.barrier(x, mu, scale, target)
        return v, (v, stat)

    g, (v, stat) = jax.jacfwd(f, has_aux=True)(log_values)
    return v, g, stat


def _terms_jit(problem: TuningProblem, log_values):
    return _terms_at(*_target_apart(problem), log_values)


_barrier_jit = jax.jit(_barrier, static_argnames="name")


def _value_jit(problem: TuningProblem, log_values, mu, scale):
    """$F_\\mu$ and the statistic from the batch's forward run: the program that gives the
    tuning its terms, then the small one that forms the barrier from them."""
    cost, soft, _, tripped, _ = _terms_jit(problem, log_values)
    return _barrier_jit(cost, soft, tripped, mu, scale, name=problem.statistic)


def _value_and_grad_jit(problem: TuningProblem, log_values, mu, scale):
    return _value_and_grad_at(*_target_apart(problem), log_values, mu, scale)


@dataclasses.dataclass
class DeployedTuning:
    """The result of `tune_deployable`.

    `values`: the tuned parameters by name; `statistic`: the cost statistic over the
    tuning plants there (and `start_statistic` at the start); `margins`: per constraint,
    the smallest margin $1 - \\text{peak}/\\text{limit}$ over the plants on the loop as it
    runs (on the rig: with its sensors' rounding), all ≥ 0;
    `history`: per iteration the barrier weight, the statistic and the values;
    `evaluations`: passes of the batch (the start's forward run, then value and gradient);
    `compile_seconds`: the first value-and-gradient pass's wall time, compilation included; `seconds`: the rest."""

    values: dict
    statistic: float
    start_statistic: float
    margins: dict
    history: list
    evaluations: int
    seconds: float
    compile_seconds: float
    problem: TuningProblem = dataclasses.field(repr=False)


def tuning_problem(scenario: Scenario = Scenario(), *, model: Tube | None = None, controller: Callable = idapbc_gains,
                   names: Sequence[str] = ("C_Q", "delta"), plants: PlantSet | None = None,
                   limits: Limits | None = None, loop: str = "rig", observer: str | None = "luenberger",
                   noise: bool = True, statistic: str = "mean", seed: int = 0) -> TuningProblem:
    """The robust, constrained tuning problem (module docstring); `seed` fixes the rig's
    sensor noise."""
    if loop not in LOOPS:
        raise ParameterError(f"unknown loop {loop!r}; choose from {LOOPS}")
    if observer not in OBSERVERS:
        raise ParameterError(f"unknown observer {observer!r}; choose 'luenberger', 'ekf' or None")
    if loop == "continuous" and observer not in (None, "luenberger"):
        raise ParameterError("the continuous loop has no observer (the controller sees the true state)")
    _check_statistic(statistic)
    limits = Limits() if limits is None else limits
    plants = PlantSet.nominal() if plants is None else plants
    return TuningProblem(tuple(names), controller, Tube() if model is None else model,
                         jnp.asarray(plants.factors, jnp.float64), tuple(plants.params), plants.label, scenario, limits,
                         loop,
                         None if loop == "continuous" else observer, bool(noise), statistic, int(seed))


def evaluate_gains(problem: TuningProblem, values: dict, plants: PlantSet | None = None) -> dict:
    """The metrics of every plant's loop at `values` (NumPy arrays): cost, steady-state
    error, overshoot, peak field and voltage, tripped, stable; and `margins`, the smallest
    true margin of each constraint. On the rig its sensors round to their resolution here,
    as the rig's do (the tuning leaves the rounding out: it makes the objective piecewise
    constant, with a gradient of zero between the steps)."""
    problem = dataclasses.replace(problem, rounding=True)
    if plants is not None:
        problem = problem.with_plants(plants)
    x = jnp.log(jnp.asarray([values[k] for k in problem.names], jnp.float64))
    _, _, peak, _, metrics = _terms_jit(problem, x)
    out = {k: np.asarray(v) for k, v in metrics.items()}
    out["margins"] = {c: float(1 - np.max(np.asarray(peak)[:, j])) for j, c in enumerate(problem.limits.names)}
    return out


def check_summary(metrics: dict) -> dict:
    """What a check set says of one gain set (`evaluate_gains`' metrics): the median, 95th
    percentile and largest cost (a loop that blew up counts as an infinite cost), the
    worst steady-state error, the fractions that trip (the guard, or a field above the
    film's breakdown field) and that are unstable, and the largest peak field."""
    c = np.asarray(metrics["cost"])
    c = np.where(np.isfinite(c), c, np.inf)
    field = np.asarray(metrics["peak_field_V_per_m"])
    return {"n": int(c.size), "cost_p50": float(np.median(c)), "cost_p95": float(np.quantile(c, 0.95)),
            "cost_max": float(np.max(c)),
            "worst_steady_state_error_m": float(np.max(np.asarray(metrics["steady_state_error_m"]))),
            "fraction_tripped": float(np.mean(np.asarray(metrics["tripped"]) | (field > BREAKDOWN_FIELD))),
            "fraction_unstable": float(np.mean(~np.asarray(metrics["stable"]))),
            "max_peak_field_V_per_m": float(np.max(field))}


def tune_deployable(problem: TuningProblem, start: dict, *, steps: int = 30, tol: float = 1e-7, memory: int = 10,
                    linesearch_steps: int = 15, progress: Callable[[str], None] | None = None) -> DeployedTuning:
    """Minimise the problem's cost statistic over its plants under its limits, from a
    feasible `start` (dict of the tuned parameters, all > 0; tuned in log space): the
    barrier method of the module docstring, at most `steps` L-BFGS iterations per barrier
    weight (each trial step halved at most `linesearch_steps` times), each weight's run
    stopped when $F_\\mu$ changes by less than `tol` relative."""
    if set(start) != set(problem.names):
        raise ParameterError(f"start {sorted(start)} must give exactly the tuned parameters {list(problem.names)}")
    bad = {k: v for k, v in start.items() if not (np.isfinite(v) and v > 0)}
    if bad:
        raise ParameterError(f"start values {bad} must be finite and > 0 (they are tuned in log space)")
    x = jnp.log(jnp.asarray([start[k] for k in problem.names], jnp.float64))
    t0 = time.perf_counter()
    cost, soft, peak, tripped, _ = _terms_jit(problem, x)
    _infeasible(problem, start, np.asarray(cost), np.asarray(soft), np.asarray(tripped))
    scale = float(statistic(cost, problem.statistic))
    compile_s = 0.0
    history, evals = [], 1

    def values(z):
        return {k: float(np.exp(v)) for k, v in zip(problem.names, np.asarray(z))}

    for mu in BARRIER_WEIGHTS:
        mu_, scale_ = jnp.asarray(mu, jnp.float64), jnp.asarray(scale, jnp.float64)

        def vg(z, mu_=mu_, scale_=scale_):
            v, g, _ = _value_and_grad_jit(problem, z, mu_, scale_)
            return v, g, None

        def on_step(k, v, z, mu=mu):
            history.append({"barrier_weight": mu, "iteration": k, "objective": v, **values(z)})
            if progress:
                progress(f"barrier {mu:g}, L-BFGS step {k}: objective {v:.8g}, "
                         + ", ".join(f"{n} {val:.4g}" for n, val in values(z).items()))

        tc = time.perf_counter()
        at_x = vg(x)
        if evals == 1:
            compile_s = time.perf_counter() - tc
        x, _, _, passes, _ = backtracking_lbfgs(vg, x, at_x, steps, halvings=linesearch_steps, tol=0.0, rtol=tol,
                                                on_step=on_step, directions=OptaxDirections(memory))
        evals += 1 + passes
    cost, soft, peak, tripped, _ = _terms_jit(problem, x)
    _infeasible(problem, values(x), np.asarray(cost), np.asarray(soft), np.asarray(tripped))
    # the rig rounds its sensors, which the tuning leaves out: an optimum on a limit may cross
    # it there by the rounding's effect. Then the last iterate within every limit on the rig as
    # it runs is the result (the start is one: the barrier method only ever lowers the cost)
    best = values(x)
    for v in [best] + [{n: h[n] for n in problem.names} for h in reversed(history)] + [dict(start)]:
        m = evaluate_gains(problem, v)
        if min(m["margins"].values()) >= 0 and not np.any(m["tripped"]):
            best = v
            break
    else:
        raise ParameterError(f"no iterate, the start included, stays within the limits on the rig with its sensors' "
                             f"rounding (margins at the start: {m['margins']}); start from slower gains")
    x = jnp.log(jnp.asarray([best[k] for k in problem.names], jnp.float64))
    cost = _terms_jit(problem, x)[0]
    return DeployedTuning(best, float(statistic(cost, problem.statistic)), scale, m["margins"], history, evals,
                          time.perf_counter() - t0 - compile_s, compile_s, problem)


def _infeasible(problem: TuningProblem, values: dict, cost, soft, tripped):
    """Refuse a point where some plant violates a (soft) limit, trips or blows up."""
    at = ", ".join(f"{k} = {v:.5g}" for k, v in values.items())
    for j, c in enumerate(problem.limits.names):
        i = int(np.argmax(soft[:, j]))
        if not soft[i, j] < 1:
            raise ParameterError(f"at {at}: plant {i} of {len(problem.plants)} reaches {soft[i, j]:.4g}x its "
                                 f"{c} limit; the tuning must start (and stays) where every plant is within its "
                                 "limits: start from slower gains (e.g. the paper's)")
    if np.any(tripped) or not np.all(np.isfinite(cost)):
        i = int(np.argmax(tripped | ~np.isfinite(cost)))
        raise ParameterError(f"at {at}: plant {i} of {len(problem.plants)} trips the breakdown guard or its loop "
                             "blows up; start from slower gains (e.g. the paper's)")


def value_and_gradient(problem: TuningProblem, values: dict, *, barrier_weight: float = 0.0, scale: float = 1.0):
    """The barrier objective $F_\\mu$ at `values` (in log space), its exact gradient in
    the log values, and the cost statistic — the one compiled program the tuning runs.
    With `barrier_weight=0` and `scale=1`, $F$ is the statistic itself."""
    x = jnp.log(jnp.asarray([values[k] for k in problem.names], jnp.float64))
    mu, scale = jnp.asarray(barrier_weight, jnp.float64), jnp.asarray(scale, jnp.float64)
    v, g, stat = _value_and_grad_jit(problem, x, mu, scale)
    return float(v), np.asarray(g), float(stat)


def objective(problem: TuningProblem, values: dict, *, barrier_weight: float = 0.0, scale: float = 1.0) -> float:
    """$F_\\mu$ at `values` alone (one batched forward run)."""
    x = jnp.log(jnp.asarray([values[k] for k in problem.names], jnp.float64))
    return float(_value_jit(problem, x, jnp.asarray(barrier_weight, jnp.float64), jnp.asarray(scale, jnp.float64))[0])
