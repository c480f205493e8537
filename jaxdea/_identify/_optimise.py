"""The optimisers of a fit, each a Module with one `minimise` method: jaxdea's
Levenberg–Marquardt on the compiled residuals, scipy's MINPACK and trust-region
reflective, optimistix's Levenberg–Marquardt, optax's Adam then L-BFGS; their stopping rules.

A new optimiser subclasses `AbstractOptimiser` and implements `minimise`; `fit_stage`,
`identify` and the CLI take it in place of a name."""

from __future__ import annotations

import abc
import time
from collections.abc import Callable, Sequence
from typing import ClassVar, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
import optimistix as optx

from .._errors import JaxdeaError
from ._uncertainty import gauss_newton_decrement

# a fit has converged when one more Gauss–Newton step would lower the loss (the sum of the
# squared residuals in units of the sensors' noise) by less than this: the estimates are then
# within a tenth of a standard error of the optimum, however many residuals the records hold
STOP_DECREMENT = 1e-2


def _scipy_lsq(res, jac, theta0, method, max_steps, history, progress, stage, tol=None):
    """MINPACK's Levenberg–Marquardt (`method="lm"`) or scipy's trust-region reflective
    (`"trf"`), fed the exact Jacobian by forward mode through the replay, variables
    scaled by the Jacobian's columns (`_lm` says why optimistix's is not the default)."""
    import scipy.optimize

    tol = STOP_DECREMENT if tol is None else tol
    count, last, njev = [0], {}, [0]

    def fun(th):
        r = np.asarray(res(jnp.asarray(th)))
        count[0] += 1
        last.clear()
        last[th.tobytes()] = r
        loss = float(r @ r)
        if np.isfinite(loss) and loss < history[-1]:
            history.append(loss)
            if progress:
                progress(f"{stage}: evaluation {count[0]}: loss {loss:.6g}")
        return r

    clock = _StageClock(progress, stage, 4 * max_steps)

    def jacobian(th):
        J = np.asarray(jac(jnp.asarray(th)))
        njev[0] += 1
        clock.tick()
        r = last.get(th.tobytes())
        if r is None:
            r = np.asarray(res(jnp.asarray(th)))
        dec = gauss_newton_decrement(J, r)
        if dec < tol:
            raise _Converged(th.copy(), dec)
        losses.append(float(r @ r))
        crawl = _crawling(losses, dec)
        if crawl:
            raise _Converged(th.copy(), dec, crawl)
        return J

    losses = []  # at each Jacobian: MINPACK takes them at accepted points only
    try:
        out = scipy.optimize.least_squares(fun, np.asarray(theta0), jac=jacobian, method=method, x_scale="jac",
                                           xtol=1e-10, ftol=1e-10, gtol=1e-10, max_nfev=4 * max_steps)
    except _Converged as done:
        return jnp.asarray(done.theta), njev[0], done.reason or _converged_reason(done.decrement, tol)
    reason = {0: f"ran out of its {4 * max_steps} evaluations (raise max_steps)", 1: "the gradient vanished",
              2: "the loss stopped falling (relative change below 1e-10)", 3: "the steps shrank below 1e-10",
              4: "the loss and the steps stopped changing"}.get(out.status, out.message)
    return jnp.asarray(out.x), int(out.njev or 0), reason


class _StageClock:
    """Says, once the compiled Jacobian has run twice, how long one takes and the most the
    stage's remaining budget of `budget` Jacobians can take."""

    def __init__(self, progress, stage, budget):
        self.progress, self.stage, self.budget, self.times = progress, stage, budget, []

    def tick(self):
        self.times.append(time.perf_counter())
        if self.progress and len(self.times) == 3:
            per = (self.times[2] - self.times[1])
            left = max(self.budget - 3, 0) * per
            self.progress(f"{self.stage}: {per:.2g} s per Jacobian (with its residuals); the budget's "
                          f"{self.budget} Jacobians end this stage within about {left:.0f} s more")


class _Converged(Exception):
    def __init__(self, theta, decrement, reason=None):
        super().__init__()
        self.theta, self.decrement, self.reason = theta, decrement, reason


CRAWL_WINDOW = 10  # Jacobians


def _crawling(losses: Sequence[float], decrement: float) -> str | None:
    """Why a fit is crawling, or None: over the last `CRAWL_WINDOW` Jacobians the loss
    fell by under a hundredth of what one Gauss–Newton step from here would remove, and
    by under 1e-4 of itself (the steps are held back, as on a boundary of the Yeoh cone
    in log coordinates, or in a curved valley): more of the same steps cannot pay."""
    if len(losses) <= CRAWL_WINDOW:
        return None
    fell = losses[-CRAWL_WINDOW - 1] - losses[-1]
    if fell < 0.01 * decrement and fell < 1e-4 * abs(losses[-1]):
        return (f"crawling: its last {CRAWL_WINDOW} Jacobians lowered the loss by {fell:.2g}, under a hundredth "
                f"of what one Gauss–Newton step would ({decrement:.2g})")
    return None


def _converged_reason(decrement: float, tol: float) -> str:
    return (f"converged: one more Gauss–Newton step would lower the loss by {decrement:.2g} (below {tol:.3g}"
            + (": within a tenth of a standard error)" if tol <= STOP_DECREMENT else ")"))


def _lm(res, jac, theta0, max_steps, rtol, history, progress, stage, tol=None):
    """Levenberg–Marquardt with Marquardt's scaling, the exact Jacobian by forward mode
    (`jax.jacfwd` through the replay); the damping also keeps every step within 5 e-folds
    in log space (a trust region).

    Beside optimistix's `LevenbergMarquardt` (`OptimistixLM`): on a problem whose
    Jacobian's singular values spread over many decades (Θ1) a first undamped
    Gauss–Newton step can jump far in log space, and a trust region then spends rejected
    steps, each with a new Jacobian, to come back; this loop's damping keeps the steps
    short from the start, and it stops on the Gauss–Newton decrement. `benchmarks/bench_optimisers.py`
    sets MINPACK's, this one and optimistix's side by side.
    """
    theta = jnp.asarray(theta0)
    r = res(theta)
    loss = float(r @ r)
    lam = 1e-3
    iters = 0
    tol = STOP_DECREMENT if tol is None else tol
    reason = f"ran its {max_steps} iterations (raise max_steps)"
    clock = _StageClock(progress, stage, max_steps)
    losses = []
    for iters in range(1, max_steps + 1):
        J = np.asarray(jac(theta))
        clock.tick()
        rn = np.asarray(r)
        dec = gauss_newton_decrement(J, rn)
        if dec < tol:
            reason = _converged_reason(dec, tol)
            iters -= 1
            break
        losses.append(loss)
        crawl = _crawling(losses, dec)
        if crawl:
            reason = crawl
            iters -= 1
            break
        A = J.T @ J
        g = J.T @ rn
        D = np.diag(np.maximum(np.diag(A), 1e-30 * max(np.max(np.diag(A)), 1e-300)))
        accepted = False
        for _ in range(30):
            step = -np.linalg.solve(A + lam * D, g)
            if not np.max(np.abs(step)) <= 5.0:  # a trust region of 5 e-folds in log space
                lam *= 10.0
                continue
            cand = theta + jnp.asarray(step)
            r_c = res(cand)
            loss_c = float(r_c @ r_c)
            if np.isfinite(loss_c) and loss_c < loss:
                accepted = True
                break
            lam *= 10.0
        if not accepted:
            reason = "no step within the damping's range lowered the loss"
            break
        rel = (loss - loss_c) / max(loss, 1e-300)
        theta, r, loss = cand, r_c, loss_c
        lam = max(lam / 3.0, 1e-12)
        history.append(loss)
        if progress:
            progress(f"{stage}: LM iteration {iters}: loss {loss:.6g} (lambda {lam:.1e})")
        # stalled: a relative decrease below 1e-6 (on a boundary of the cone the damping
        # grows without end while the loss moves in its last digits)
        if rel < max(rtol, 1e-6) or np.max(np.abs(step)) < 1e-10:
            reason = f"the loss stalled (relative decrease {rel:.1g})"
            break
    return theta, iters, reason


def _optax(res, theta0, max_steps, lr, history, progress, stage):
    """Adam for a third of the budget, then L-BFGS (optax), on the sum of squares with
    reverse-mode gradients through the replay."""
    loss = lambda th: jnp.sum(res(th) ** 2)  # noqa: E731
    vg = jax.jit(jax.value_and_grad(loss))
    adam = optax.adam(lr)
    state = adam.init(theta0)
    theta = theta0
    n_adam = max_steps // 3
    for k in range(n_adam):
        v, g = vg(theta)
        upd, state = adam.update(g, state)
        theta = optax.apply_updates(theta, upd)
        if progress and k % 10 == 0:
            progress(f"{stage}: Adam step {k}: loss {float(v):.6g}")
    lbfgs = optax.lbfgs()
    state = lbfgs.init(theta)
    vg_state = optax.value_and_grad_from_state(loss)
    step = jax.jit(lambda th, st: _lbfgs_step(lbfgs, vg_state, loss, th, st))
    for k in range(max_steps - n_adam):
        theta, state, v = step(theta, state)
        history.append(float(v))
        if progress and k % 5 == 0:
            progress(f"{stage}: L-BFGS step {k}: loss {float(v):.6g}")
        if len(history) > 3 and abs(history[-2] - history[-1]) <= 1e-12 * abs(history[-1]):
            break
    return theta, max_steps


def _lbfgs_step(opt, vg_state, loss, theta, state):
    v, g = vg_state(theta, state=state)
    upd, state = opt.update(g, state, theta, value=v, grad=g, value_fn=loss)
    return optax.apply_updates(theta, upd), state, v


class Minimum(NamedTuple):
    """Where an optimiser stopped: the point, its count of iterations (Jacobians) and why."""

    theta: jnp.ndarray
    iterations: int
    reason: str


class AbstractOptimiser(eqx.Module):
    """A least-squares optimiser of a fit: minimises $\\|r(\\theta)\\|^2$ given the compiled
    residual `res` and its Jacobian `jac`.

    Implement `minimise`. Set the class attribute `traced = True` where `minimise` traces
    `res` with JAX (a gradient or a compiled loop), which needs the fit's log coordinates
    (the linear ones refuse a step out of the Yeoh cone on the host).
    """

    traced: ClassVar[bool] = False

    @abc.abstractmethod
    def minimise(self, res: Callable, jac: Callable, theta0, *, max_steps: int, tol: float = STOP_DECREMENT,
                 history: list | None = None, progress: Callable[[str], None] | None = None,
                 label: str = "fit") -> Minimum:
        """Minimise the sum of the squared residuals from `theta0`.

        **Arguments:**

        - `res`, `jac`: θ ↦ the residual vector, and its Jacobian.
        - `theta0`: the start.
        - `max_steps`: the budget of Jacobians (of gradient steps, for a gradient method).
        - `tol`: stop when one more Gauss–Newton step would lower the loss by less than this.
        - `history`: the loss at the start, as a one-item list; each lower loss is appended.
        - `progress`: called with a line of text per iteration.
        - `label`: the text each progress line starts with.

        **Returns:** a `Minimum`.
        """

    def for_refused_steps(self) -> AbstractOptimiser:
        """The optimiser to use where some steps are refused (a NaN residual out of the
        Yeoh cone, in linear coordinates): this one, unless it cannot step around them."""
        return self


def _history(history, res, theta0):
    return [float(jnp.sum(res(theta0) ** 2))] if history is None else history


class Minpack(AbstractOptimiser):
    """scipy's `least_squares`: MINPACK's Levenberg–Marquardt (`method="lm"`) or the
    trust-region reflective method (`"trf"`), with the variables scaled by the Jacobian's
    columns, stopped on the Gauss–Newton decrement or when it crawls."""

    method: str = "lm"

    def __check_init__(self):
        if self.method not in ("lm", "trf"):
            raise JaxdeaError(f"Minpack(method={self.method!r}): choose 'lm' or 'trf'")

    def minimise(self, res, jac, theta0, *, max_steps, tol=STOP_DECREMENT, history=None, progress=None, label="fit"):
        return Minimum(*_scipy_lsq(res, jac, theta0, self.method, max_steps, _history(history, res, theta0), progress,
                                   label, tol))

    def for_refused_steps(self):
        # MINPACK's LM cannot step around a refused point: jaxdea's retries with more damping
        return LevenbergMarquardt() if self.method == "lm" else self


class LevenbergMarquardt(AbstractOptimiser):
    """jaxdea's Levenberg–Marquardt: Marquardt's scaling, a refused or worse step retried
    with ten times the damping, every step within 5 e-folds in log space; stopped on the
    Gauss–Newton decrement, when it crawls, or when the loss falls by less than `rtol`
    of itself in a step."""

    rtol: float = 1e-10

    def minimise(self, res, jac, theta0, *, max_steps, tol=STOP_DECREMENT, history=None, progress=None, label="fit"):
        return Minimum(*_lm(res, jac, theta0, max_steps, self.rtol, _history(history, res, theta0), progress, label,
                            tol))


class AdamLBFGS(AbstractOptimiser):
    """optax: Adam with `learning_rate` for a third of the steps, then L-BFGS, on the
    sum of squares with reverse-mode gradients through the replay."""

    learning_rate: float = 3e-2
    traced: ClassVar[bool] = True

    def minimise(self, res, jac, theta0, *, max_steps, tol=STOP_DECREMENT, history=None, progress=None, label="fit"):
        theta, iters = _optax(res, theta0, max_steps, self.learning_rate, _history(history, res, theta0), progress,
                              label)
        return Minimum(theta, iters, f"ran its {max_steps} steps")

    def for_refused_steps(self):
        raise JaxdeaError("linear coordinates refuse steps out of the Yeoh cone, which a gradient optimiser "
                          "cannot step around; use log coordinates with AdamLBFGS")


class OptimistixLM(AbstractOptimiser):
    """optimistix's `LevenbergMarquardt`: the whole fit one compiled loop, the Jacobian by
    forward mode through the replay inside it, no host round-trip per step. It stops on
    its own Cauchy criterion (`rtol`, `atol` on the step and the residuals), not on the
    Gauss–Newton decrement; the fit's result reports the decrement where it stopped."""

    rtol: float = 1e-8
    atol: float = 1e-8
    traced: ClassVar[bool] = True

    def minimise(self, res, jac, theta0, *, max_steps, tol=STOP_DECREMENT, history=None, progress=None, label="fit"):
        history = _history(history, res, theta0)
        solver = optx.LevenbergMarquardt(rtol=self.rtol, atol=self.atol)
        if progress:
            progress(f"{label}: optimistix's Levenberg–Marquardt, up to {max_steps} steps in one compiled loop "
                     "(no progress until it ends)")
        sol = _optimistix_solve(res, solver, jnp.asarray(theta0), max_steps)
        theta = sol.value
        loss = float(jnp.sum(res(theta) ** 2))
        if np.isfinite(loss) and loss < history[-1]:
            history.append(loss)
        steps = int(sol.stats["num_steps"])
        if sol.result == optx.RESULTS.successful:
            reason = f"converged: optimistix's criterion (rtol {self.rtol:.1g}, atol {self.atol:.1g})"
        elif sol.result == optx.RESULTS.max_steps_reached:
            reason = f"ran its {max_steps} steps (raise max_steps)"
        else:
            reason = f"optimistix stopped: {optx.RESULTS[sol.result]}"
        if progress:
            progress(f"{label}: optimistix: {steps} steps, loss {loss:.6g}")
        return Minimum(theta, steps, reason)

    def for_refused_steps(self):
        raise JaxdeaError("linear coordinates refuse steps out of the Yeoh cone on the host, which a compiled "
                          "optimistix loop cannot see; use log coordinates with OptimistixLM")


@eqx.filter_jit
def _optimistix_solve(res, solver, theta0, max_steps):
    # `res` as an argument, not wrapped in a new closure per call: a residual that is a
    # pytree (a stage's) compiles once for every fit of records of the same shapes
    return optx.least_squares(lambda th, _: res(th), solver, theta0, max_steps=max_steps, throw=False)


OPTIMISERS = ("lm", "trf", "lm-jax", "optimistix", "optax")


def optimiser_from_name(name: str | AbstractOptimiser, *, rtol: float = 1e-10,
                        learning_rate: float = 3e-2) -> AbstractOptimiser:
    """The optimiser a name stands for (an `AbstractOptimiser` is returned as it is):
    `"lm"`/`"trf"`: `Minpack`; `"lm-jax"`: `LevenbergMarquardt(rtol)`; `"optimistix"`:
    `OptimistixLM()`; `"optax"`: `AdamLBFGS(learning_rate)`.

    **Raises:** `JaxdeaError` for another name.
    """
    if isinstance(name, AbstractOptimiser):
        return name
    table = {"lm": lambda: Minpack("lm"), "trf": lambda: Minpack("trf"), "lm-jax": lambda: LevenbergMarquardt(rtol),
             "optimistix": OptimistixLM, "optax": lambda: AdamLBFGS(learning_rate)}
    if name not in table:
        raise JaxdeaError(f"unknown optimizer {name!r}; choose {', '.join(map(repr, OPTIMISERS))} or give an "
                          "AbstractOptimiser")
    return table[name]()
