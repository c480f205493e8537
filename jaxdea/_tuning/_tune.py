"""`tune`: C_Q and δ (or a PID's gains) by gradient, quasi-Newton or Nelder–Mead on cost (30).
"""

from __future__ import annotations

import dataclasses
import functools
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from .._errors import ParameterError
from .._model import Tube
from ..constants import PAPER_CQ, PAPER_DELTA
from ._costs import Scenario, _cost_and_grad_jit, _cost_jit, check_loop_start, idapbc_gains


@dataclasses.dataclass
class TuneResult:
    method: str
    values: dict  # the tuned parameters by name (IDA-PBC: C_Q [F], delta [Ω])
    cost: float
    history: list[dict]  # per iteration: cost, each parameter, evaluations (forward-run equivalents)
    forward_evaluations: float
    seconds: float
    gradient_cost_ratio: float | None = None
    corrections: int = 0  # gradient method: central-difference corrections of the gradient's bias

    @property
    def C_Q(self) -> float:
        return self.values["C_Q"]

    @property
    def delta(self) -> float:
        return self.values["delta"]


def _timed(fn, repeats: int = 5) -> float:
    """The fastest of `repeats` runs of a compiled `fn` [s] (the least disturbed by the
    machine's other load)."""
    best = np.inf
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - t)
    return best


def _central_gradient(f, x, h=1e-4):
    """Central differences of `f` at `x` (log space, step `h`): 2·len(x) forward runs.
    On the fixed-step loop they match the exact derivative to ~1e-9 relative."""
    g = np.zeros_like(x)
    for j in range(x.shape[0]):
        e = np.zeros_like(x)
        e[j] = h
        g[j] = (float(f(jnp.asarray(x + e))) - float(f(jnp.asarray(x - e)))) / (2 * h)
    return g


def _lbfgs_direction(g, pairs):
    """L-BFGS two-loop recursion (Nocedal & Wright, Alg. 7.4): −H g from the curvature
    pairs (s, y), with the initial matrix scaled by s·y / y·y of the newest pair."""
    q = g.copy()
    alphas = []
    for s_, y_ in reversed(pairs):
        a = float(s_ @ q) / float(s_ @ y_)
        alphas.append(a)
        q = q - a * y_
    if pairs:
        s_, y_ = pairs[-1]
        q = q * float(s_ @ y_) / float(y_ @ y_)
    else:
        q = q / max(1.0, float(np.linalg.norm(g)))  # first step at most 1 in log space
    for (s_, y_), a in zip(pairs, reversed(alphas)):
        b = float(y_ @ q) / float(s_ @ y_)
        q = q + (a - b) * s_
    return -q


def _descent_direction(g, pairs):
    """The L-BFGS direction for the gradient `g` from the curvature `pairs`, or, when that
    is not a descent direction, the memory dropped and the first step's direction;
    returns the direction, its slope g·d and the pairs kept."""
    d = _lbfgs_direction(g, pairs)
    if not float(g @ d) < 0:
        pairs = []
        d = _lbfgs_direction(g, pairs)
    return d, float(g @ d), pairs


class _TwoLoop:
    """jaxdea's L-BFGS directions: the two-loop recursion on the last `memory` curvature
    pairs, a pair kept only where its curvature is positive."""

    def __init__(self, memory: int):
        self.memory, self.pairs = memory, []

    def direction(self, g, z):
        d, slope, self.pairs = _descent_direction(g, self.pairs)
        return d, slope

    def accepted(self, s, y):
        if s @ y > 1e-12 * np.linalg.norm(s) * np.linalg.norm(y):
            self.pairs = (self.pairs + [(s, y)])[-self.memory:]


@functools.cache
def _optax_lbfgs(memory: int):
    import optax

    opt = optax.scale_by_lbfgs(memory_size=memory)
    return opt, jax.jit(opt.update)


class OptaxDirections:
    """optax's L-BFGS directions (`optax.scale_by_lbfgs`: the two-loop recursion, the
    first step within a unit ball) for `backtracking_lbfgs`, its update compiled once; a
    direction that is not one of descent drops the memory."""

    def __init__(self, memory: int = 10):
        self._opt, self._update = _optax_lbfgs(memory)
        self.state = None

    def _fresh(self, z):
        from .._misc import strong_types

        return strong_types(self._opt.init(jnp.asarray(z)))  # the update's types: compiled once

    def direction(self, g, z):
        if self.state is None:
            self.state = self._fresh(z)
        for _ in range(2):
            h, state = self._update(jnp.asarray(g), self.state, jnp.asarray(z))
            d = -np.asarray(h, np.float64)
            slope = float(np.asarray(g) @ d)
            if slope < 0:
                break
            self.state = self._fresh(z)
        self.state = state
        return d, slope

    def accepted(self, s, y):
        pass  # the next update reads the pair from the points and gradients it is given


def backtracking_lbfgs(vg, z, at_z, steps: int, *, memory: int = 10, halvings: int = 20, tol: float = 1e-7,
                       rtol: float = 0.0, on_step: Callable | None = None, directions=None):
    """L-BFGS from `z` on a host loop, every trial one pass of the compiled `vg`.

    `vg(z)` returns the value, its gradient and anything else the caller keeps (`aux`);
    `at_z` is that triple at `z`. Each iteration takes the two-loop direction on the last
    `memory` curvature pairs and a backtracking line search: the full step, halved until
    the value is finite (a barrier's +inf outside the feasible set refuses the step) and
    meets the sufficient decrease. The accepted trial's gradient comes with its value, so
    an iteration costs its trials and nothing more, and the caller compiles one program.

    Stops when the predicted decrease −g·d falls below `tol`, when an accepted step lowers
    the value by less than `rtol` of itself, when no halving is accepted, or after `steps`
    iterations. `on_step(k, value, z)` is called after each accepted step. `directions`:
    where the search directions come from (`OptaxDirections`, or by default jaxdea's own
    two-loop recursion on `memory` pairs).

    **Returns:** the last point, the triple there, the value's history (the start's
    first), the number of `vg` passes and why it stopped.
    """
    value, g, aux = at_z
    value, g = float(value), np.asarray(g, np.float64)
    directions = _TwoLoop(memory) if directions is None else directions
    trace, passes = [value], 0
    reason = f"ran its {steps} iterations"
    for k in range(steps):
        direction, slope = directions.direction(g, np.asarray(z))
        if -slope < tol:
            reason = f"the predicted decrease {-slope:.2g} fell below {tol:.2g}"
            break
        t = 1.0
        for _ in range(halvings):
            z_new = z + t * jnp.asarray(direction)
            v_new, g_new, aux_new = vg(z_new)
            passes += 1
            if np.isfinite(float(v_new)) and float(v_new) <= value + 1e-4 * t * slope:
                break
            t *= 0.5
        else:
            reason = f"iteration {k + 1}: no step along the search direction lowers the objective"
            break
        g_new = np.asarray(g_new, np.float64)
        directions.accepted(np.asarray(z_new - z), g_new - g)
        drop = value - float(v_new)
        z, value, g, aux = z_new, float(v_new), g_new, aux_new
        trace.append(value)
        if on_step:
            on_step(k, value, z)
        if drop < rtol * abs(value):
            reason = f"an accepted step lowered the objective by {drop:.2g}, below {rtol:.2g} of itself"
            break
    return z, (value, g, aux), trace, passes, reason


def _quasi_newton(vg, f, x0, ratio, steps, tol, record, progress, memory=10, describe=str):
    """L-BFGS on a few parameters with a line search (the full step; doubled while the
    slope stays steep and the cost falls; backtracked on forward runs if it fails the
    sufficient decrease), driven by the cheap (frozen-Jacobian) gradient `vg`.

    That gradient is off by a small, smooth bias b(x), so its stationary point is not
    quite the cost's: when the line search fails or the
    predicted decrease falls below `tol` (relative), the bias is measured by central
    differences at the current point, c = ∇f − g, and the search goes on with g + c
    (the curvature pairs are differences, in which the bias cancels, so they are kept).
    It stops when a freshly corrected search cannot decrease the cost or predicts a
    decrease below `tol`, or when the steps run out."""
    x = np.asarray(x0, np.float64)
    v, g = vg(jnp.asarray(x))
    v, g = float(v), np.asarray(g, np.float64)
    evals = ratio
    c = np.zeros(x.shape[0])
    pairs: list = []
    corrections, fresh = 0, False
    record(0, v, x, evals)

    def correct():
        nonlocal c, evals, corrections, fresh
        c = _central_gradient(f, x) - g
        evals += 2 * x.shape[0]
        corrections, fresh = corrections + 1, True

    for k in range(1, steps + 1):
        gc = g + c
        d, slope, pairs = _descent_direction(gc, pairs)
        if -slope < tol * abs(v):
            if fresh:
                break  # the predicted decrease of a freshly corrected step is below tol: converged
            correct()
            record(k, v, x, evals)
            continue
        # line search: the full step (value and gradient in one pass); while the slope
        # along d stays steep (Wolfe's curvature condition fails), try doubling the step
        # on forward runs and take the gradient at the last step that lowered the cost;
        # if the full step fails the sufficient decrease, backtrack on forward runs
        # (unless the predicted decrease is at the gradient-bias floor: then correct)
        t, accepted = 1.0, False
        vt, gt = vg(jnp.asarray(x + d))
        vt, gt = float(vt), np.asarray(gt, np.float64)
        evals += ratio
        if np.isfinite(vt) and vt <= v + 1e-4 * slope:
            accepted = True
            if float(gt @ d) < 0.9 * slope:
                t_best, v_best = t, vt
                while t_best < 64:
                    v2 = float(f(jnp.asarray(x + 2 * t_best * d)))
                    evals += 1
                    if not (np.isfinite(v2) and v2 < v_best):
                        break
                    t_best, v_best = 2 * t_best, v2
                if t_best > t:
                    v2, g2 = vg(jnp.asarray(x + t_best * d))
                    evals += ratio
                    t, vt, gt = t_best, float(v2), np.asarray(g2, np.float64)
        elif -slope > 1e-6 * abs(v) or fresh:
            for _ in range(4):
                q = -slope * t**2 / (2 * (vt - v - slope * t)) if np.isfinite(vt) else 0.1 * t
                t = float(np.clip(q, 0.1 * t, 0.5 * t))
                vt = float(f(jnp.asarray(x + t * d)))
                evals += 1
                if np.isfinite(vt) and vt <= v + 1e-4 * t * slope:
                    v2, g2 = vg(jnp.asarray(x + t * d))
                    evals += ratio
                    vt, gt, accepted = float(v2), np.asarray(g2, np.float64), True
                    break
        if not accepted:
            if fresh:
                break  # no decrease along a freshly corrected direction: converged
            correct()
            record(k, v, x, evals)
            continue
        s_, y_ = t * d, gt - g
        if float(s_ @ y_) > 1e-12 * np.linalg.norm(s_) * np.linalg.norm(y_):
            pairs = (pairs + [(s_, y_)])[-memory:]
        x, v, g, fresh = x + s_, vt, gt, False
        record(k, v, x, evals)
        if progress and k % 5 == 0:
            progress(f"L-BFGS step {k}: cost {v:.8g}, {describe(x)}")
    return x, v, evals, corrections


def tune(scenario: Scenario = Scenario(), *, plant: Tube | None = None, model: Tube | None = None,
         start=(PAPER_CQ * 3, PAPER_DELTA * 3), method: str = "gradient", optimizer: str = "lbfgs", steps: int = 60,
         learning_rate: float = 0.1, tol: float = 1e-12, progress: Callable[[str], None] | None = None,
         controller: Callable = idapbc_gains) -> TuneResult:
    """Tune a controller on cost (30) in log space from `start`.

    By default the paper's problem: IDA-PBC's (C_Q, δ), `start` a pair. Any other
    positive controller parameters are marked trainable by passing
    `controller(values, model, reference, pressure)` (a module-level function, e.g.
    one building a `PID` from `values["kp"]`, ...) and `start` as a dict of their
    starting values.

    - `method="gradient"`: gradients by forward mode through the fixed-step closed loop
      (value and gradient in one pass, with the frozen-Jacobian tangent); `optimizer`
      `"lbfgs"` (default: L-BFGS with a line search and a central-difference
      correction of the cheap gradient's bias once it matters, see `_quasi_newton`) or
      `"adam"` (optax, `learning_rate`, stops on a relative cost change below `tol`
      with a small gradient).
    - `method="nelder-mead"`: scipy's Nelder–Mead, the paper's method (`xatol` 1e-4,
      `fatol` max(`tol`, 1e-6), at most 4·`steps` evaluations).

    Evaluations are counted in forward-run equivalents: a gradient counts as its
    measured cost (`gradient_cost_ratio`, timed after compilation), a central
    difference as two forward runs per parameter."""
    plant = Tube() if plant is None else plant
    model = plant if model is None else model
    start = _checked_start(start, controller, method, optimizer)
    check_loop_start(plant, scenario)  # on the host: the compiled cost holds no check
    names = tuple(start)
    x0 = jnp.log(jnp.asarray([start[k] for k in names], jnp.float64))
    # module-level compiled functions: a second tuning of the same scenario (the other
    # method, another start) reuses the compilation
    f = lambda lv: _cost_jit(lv, names, controller, plant, model, scenario)  # noqa: E731
    vg = lambda lv: _cost_and_grad_jit(lv, names, controller, plant, model, scenario)  # noqa: E731
    ratio = _gradient_cost_ratio(f, vg, x0)
    trace = _Trace(names)
    t0 = time.perf_counter()
    if method == "gradient" and optimizer == "lbfgs":
        x, v, evals, nc = _quasi_newton(vg, f, np.asarray(x0), ratio, steps, tol, trace.record, progress,
                                        describe=trace.describe)
        return TuneResult("gradient", trace.values(x), v, trace.history, evals, time.perf_counter() - t0, ratio, nc)
    if method == "gradient":
        x, cost, evals = _adam(vg, x0, ratio, steps, learning_rate, tol, trace, progress)
        return TuneResult("gradient", trace.values(x), cost, trace.history, evals, time.perf_counter() - t0, ratio)
    x, cost, evals = _nelder_mead(f, x0, steps, tol, trace, progress)
    return TuneResult("nelder-mead", trace.values(x), cost, trace.history, evals, time.perf_counter() - t0, ratio)


def _checked_start(start, controller, method, optimizer) -> dict:
    """The start as a dict of positive values, the method and optimizer checked."""
    if not isinstance(start, dict):
        if controller is not idapbc_gains:
            raise ParameterError("with a custom controller, give start as a dict of its trainable parameters")
        start = {"C_Q": start[0], "delta": start[1]}
    bad = {k: v for k, v in start.items() if not (np.isfinite(v) and v > 0)}
    if not start or bad:
        raise ParameterError(f"start values {bad or start} must be finite and > 0 (they are tuned in log space)")
    if method not in ("gradient", "nelder-mead"):
        raise ParameterError(f"unknown tuning method {method!r}; choose 'gradient' or 'nelder-mead'")
    if optimizer not in ("lbfgs", "adam"):
        raise ParameterError(f"unknown optimizer {optimizer!r}; choose 'lbfgs' or 'adam'")
    return start


def _gradient_cost_ratio(f, vg, x0) -> float:
    """The measured cost of a value and gradient in forward runs, after compilation."""
    f(x0).block_until_ready()
    vg(x0)[0].block_until_ready()
    # interleaved, fastest of 5 each: the least disturbed by other load on the machine
    t_f = t_g = np.inf
    for _ in range(5):
        t_f, t_g = min(t_f, _timed(lambda: f(x0), 1)), min(t_g, _timed(lambda: vg(x0)[0], 1))
    return t_g / t_f


class _Trace:
    """A tuning's history: each evaluation's cost, values and count of forward runs."""

    def __init__(self, names):
        self.names, self.history = names, []

    def values(self, x) -> dict:
        return {k: float(np.exp(xi)) for k, xi in zip(self.names, np.asarray(x))}

    def describe(self, x) -> str:
        return ", ".join(f"{k} {v:.4g}" for k, v in self.values(x).items())

    def record(self, k, v, x, evals):
        self.history.append({"iteration": int(k), "cost": float(v), **self.values(x), "evaluations": float(evals)})


def _adam(vg, x0, ratio, steps, learning_rate, tol, trace: _Trace, progress):
    """optax's Adam until the cost stops changing with a small gradient; the best point."""
    import optax

    opt = optax.adam(learning_rate)
    state = opt.init(x0)
    x, evals = x0, 0.0
    best = (np.inf, x0)
    for k in range(steps):
        v, g = vg(x)
        evals += ratio
        v = float(v)
        trace.record(k, v, np.asarray(x), evals)
        if v < best[0]:
            best = (v, x)
        if progress and k % 5 == 0:
            progress(f"Adam step {k}: cost {v:.6g}, {trace.describe(x)}")
        if k > 5 and abs(trace.history[-2]["cost"] - v) < tol * v and float(jnp.max(jnp.abs(g))) < 1e-2 * v:
            break
        upd, state = opt.update(g, state)
        x = optax.apply_updates(x, upd)
    return best[1], best[0], evals


def _nelder_mead(f, x0, steps, tol, trace: _Trace, progress):
    """scipy's Nelder–Mead, the paper's method."""
    import scipy.optimize

    count = [0]

    def fun(z):
        v = float(f(jnp.asarray(z)))
        count[0] += 1
        trace.record(count[0], v, z, count[0])
        if progress and count[0] % 10 == 0:
            progress(f"Nelder-Mead evaluation {count[0]}: cost {v:.6g}")
        return v

    out = scipy.optimize.minimize(fun, np.asarray(x0), method="Nelder-Mead",
                                  options={"maxfev": steps * 4, "xatol": 1e-4, "fatol": max(tol, 1e-6)})
    return out.x, float(out.fun), float(count[0])
