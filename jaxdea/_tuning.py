"""Differentiable controller tuning (cost (30), Fig. 12) and vectorised robustness
studies (Fig. 14, Monte Carlo), sharded over all JAX devices.

Cost (30) of SPEC §5 on the closed loop sampled at `ts`:
$f = \\int_0^{t_f} t\\,|r - r^*|/10^{-4}\\,dt + \\int_0^{t_f} |\\dot u|^2/10^8\\,dt$.
For gradients $|e|$ is smoothed to $\\sqrt{e^2 + \\epsilon^2}$ with $\\epsilon$ = 1 nm
(a change of the ITAE term below $t_f^2\\epsilon/2\\cdot10^4$, i.e. < 1e-4 for
t_f = 3 s) and $\\dot u$ is the first difference of the 1 kHz samples (the control of
the continuous loop is smooth; on the rig it is what the amplifier sees); both
integrals use the trapezoidal rule.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._control import IDAPBC, PID, SmoothStep, simulate_closed_loop
from ._errors import ParameterError
from ._inputs import Constant
from ._model import Tube
from ._params import TubeParams
from ._statics import equilibrium, prestretch_pressure
from .constants import PAPER_CQ, PAPER_DELTA

SWEEP_PARAMS = ("K1", "C1", "C2", "C3", "eps_r", "rho_s", "rho_p")
# the sweeps' loops: adaptive RODAS4 at this tolerance on the scaled states (its metrics
# agree with the fixed 0.5 ms steps' well below a nanometre; `benchmarks/bench_sweep.py`)
SWEEP_RTOL = 1e-7


def tracking_cost(ts, radius, reference, voltage, *, eps: float = 1e-9):
    """Cost (30): ITAE of the radius (in units of 0.1 mm) plus the voltage-rate energy
    (in units of 1e8 V²/s²), trapezoidal, |e| smoothed by `eps` [m]."""
    dt = ts[1:] - ts[:-1]
    e = jnp.sqrt((radius - reference) ** 2 + eps**2) / 1e-4
    te = ts * e
    itae = jnp.sum(0.5 * (te[1:] + te[:-1]) * dt)
    du = (voltage[1:] - voltage[:-1]) / dt
    rate = jnp.sum(du**2 * dt) / 1e8
    return itae + rate


@dataclasses.dataclass(frozen=True)
class Scenario:
    """A closed-loop scenario of the paper: plant, controller model, reference, horizon."""

    prestretch: float = 0.0185
    target: float = 0.0195
    rise: float = 0.3
    duration: float = 3.0
    rate: float = 1000.0
    substeps: int = 2

    def __post_init__(self):
        # a scenario is a static argument of the compiled loops: round away the last bits of
        # unit conversions (1.85 * 0.01 != 0.0185) so that equal scenarios compile once
        for f in ("prestretch", "target", "rise", "duration", "rate"):
            object.__setattr__(self, f, round(float(getattr(self, f)), 12))


def idapbc_gains(values: dict, model: Tube, reference, pressure):
    """The paper's tuning: IDA-PBC with trainable `C_Q` [F] and `delta` [Ω]."""
    return IDAPBC(model, reference, pressure, C_Q=values["C_Q"], delta=values["delta"])


def controller_cost(log_values, names: tuple, make_controller: Callable, plant: Tube, model: Tube,
                    scenario: Scenario, pressure=None, *, freeze_jacobian: bool = False):
    """Cost (30) of the continuous closed loop with the controller
    `make_controller(dict(zip(names, exp(log_values))), model, reference, pressure)`
    (any positive parameters a user marks trainable: IDA-PBC gains, PID gains, ...);
    differentiable in them and in the plant. `freeze_jacobian`: the cheap tangent of
    `rosenbrock_step` (the same value; its derivative is biased, ~5e-5 relative on a 3 s
    horizon, 1 % on 0.4 s, away from a stationary point)."""
    P = prestretch_pressure(plant, scenario.prestretch) if pressure is None else pressure
    ref = SmoothStep(scenario.prestretch, scenario.target, 0.0, scenario.rise)
    ctl = make_controller(dict(zip(names, jnp.exp(log_values))), model, ref, P)
    run = simulate_closed_loop(plant, ctl, Constant(P), scenario.duration, rate=scenario.rate,
                               substeps=scenario.substeps, freeze_jacobian=freeze_jacobian)
    return tracking_cost(run.ts, run.radius, run.reference, run.voltage)


def loop_cost(log_gains, plant: Tube, model: Tube, scenario: Scenario, pressure=None, *,
              freeze_jacobian: bool = False):
    """Cost (30) of the IDA-PBC loop with gains `exp(log_gains) = (C_Q, δ)`."""
    return controller_cost(log_gains, ("C_Q", "delta"), idapbc_gains, plant, model, scenario, pressure,
                           freeze_jacobian=freeze_jacobian)


_cost_jit = eqx.filter_jit(controller_cost)


@eqx.filter_jit
def _cost_and_grad_jit(log_values, names, make_controller, plant, model, scenario):
    """Value and gradient in one forward-mode pass (few parameters: forward mode carries
    all tangents at once and compiles several times faster than reverse mode through
    the scan), with the frozen-Jacobian tangent (no higher derivatives of H)."""

    def value(lv):
        v = controller_cost(lv, names, make_controller, plant, model, scenario, freeze_jacobian=True)
        return v, v

    g, v = jax.jacfwd(value, has_aux=True)(log_values)
    return v, g


def cost(log_values, plant: Tube, model: Tube | None = None, scenario: Scenario = Scenario(), *,
         names: Sequence[str] = ("C_Q", "delta"), controller: Callable = idapbc_gains):
    """The tuner's cost (30) at the log values, the very program `tune` runs (compiled
    once per scenario and controller, and shared with it)."""
    model = plant if model is None else model
    return _cost_jit(jnp.asarray(log_values, jnp.float64), tuple(names), controller, plant, model, scenario)


def cost_and_gradient(log_values, plant: Tube, model: Tube | None = None, scenario: Scenario = Scenario(), *,
                      names: Sequence[str] = ("C_Q", "delta"), controller: Callable = idapbc_gains):
    """The tuner's cost (30) and its fast (frozen-Jacobian) gradient in the log values,
    one forward-mode pass, compiled once per scenario and controller."""
    model = plant if model is None else model
    return _cost_and_grad_jit(jnp.asarray(log_values, jnp.float64), tuple(names), controller, plant, model, scenario)


def pid_gains(values: dict, model: Tube, reference, pressure):
    """PID with trainable `kp` [V/m], `ki` [V/(m s)], `kd` [V s/m] (limits 0–10 kV, the
    rig's), e.g. `tune(controller=pid_gains, start={"kp": 3e6, "ki": 9e7, "kd": 3e3})`."""
    return PID(values["kp"], values["ki"], values["kd"], reference)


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


def _quasi_newton(vg, f, x0, ratio, steps, tol, record, progress, memory=10, describe=str):
    """L-BFGS on a few parameters with a line search (the full step; doubled while the
    slope stays steep and the cost falls; backtracked on forward runs if it fails the
    sufficient decrease), driven by the cheap (frozen-Jacobian) gradient `vg`.

    That gradient is off by a small, smooth bias b(x) (5e-5 … 1e-2 relative), so its
    stationary point is not quite the cost's: when the line search fails or the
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
        d = _lbfgs_direction(gc, pairs)
        slope = float(gc @ d)
        if not slope < 0:  # not a descent direction: drop the memory
            pairs = []
            d = _lbfgs_direction(gc, pairs)
            slope = float(gc @ d)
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
    import optax

    plant = Tube() if plant is None else plant
    model = plant if model is None else model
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
    names = tuple(start)
    x0 = jnp.log(jnp.asarray([start[k] for k in names], jnp.float64))
    # module-level compiled functions: a second tuning of the same scenario (the other
    # method, another start) reuses the compilation
    f = lambda lv: _cost_jit(lv, names, controller, plant, model, scenario)  # noqa: E731
    vg = lambda lv: _cost_and_grad_jit(lv, names, controller, plant, model, scenario)  # noqa: E731
    # measured cost of a gradient in forward runs (after compilation)
    f(x0).block_until_ready()
    vg(x0)[0].block_until_ready()
    # interleaved, fastest of 5 each: the least disturbed by other load on the machine
    t_f = t_g = np.inf
    for _ in range(5):
        t_f, t_g = min(t_f, _timed(lambda: f(x0), 1)), min(t_g, _timed(lambda: vg(x0)[0], 1))
    ratio = t_g / t_f
    history = []

    def values(x):
        return {k: float(np.exp(xi)) for k, xi in zip(names, np.asarray(x))}

    def describe(x):
        return ", ".join(f"{k} {v:.4g}" for k, v in values(x).items())

    def record(k, v, x, evals):
        history.append({"iteration": int(k), "cost": float(v), **values(x), "evaluations": float(evals)})

    t0 = time.perf_counter()
    if method == "gradient" and optimizer == "lbfgs":
        x, v, evals, nc = _quasi_newton(vg, f, np.asarray(x0), ratio, steps, tol, record, progress, describe=describe)
        return TuneResult("gradient", values(x), v, history, evals, time.perf_counter() - t0, ratio, nc)
    if method == "gradient":
        opt = optax.adam(learning_rate)
        state = opt.init(x0)
        x, evals = x0, 0.0
        best = (np.inf, x0)
        for k in range(steps):
            v, g = vg(x)
            evals += ratio
            v = float(v)
            record(k, v, np.asarray(x), evals)
            if v < best[0]:
                best = (v, x)
            if progress and k % 5 == 0:
                progress(f"Adam step {k}: cost {v:.6g}, {describe(x)}")
            if k > 5 and abs(history[-2]["cost"] - v) < tol * v and float(jnp.max(jnp.abs(g))) < 1e-2 * v:
                break
            upd, state = opt.update(g, state)
            x = optax.apply_updates(x, upd)
        cost, xb = best
        return TuneResult("gradient", values(xb), cost, history, evals, time.perf_counter() - t0, ratio)
    import scipy.optimize

    count = [0]

    def fun(z):
        v = float(f(jnp.asarray(z)))
        count[0] += 1
        record(count[0], v, z, count[0])
        if progress and count[0] % 10 == 0:
            progress(f"Nelder-Mead evaluation {count[0]}: cost {v:.6g}")
        return v

    out = scipy.optimize.minimize(fun, np.asarray(x0), method="Nelder-Mead",
                                  options={"maxfev": steps * 4, "xatol": 1e-4, "fatol": max(tol, 1e-6)})
    return TuneResult("nelder-mead", values(out.x), float(out.fun), history, float(count[0]),
                      time.perf_counter() - t0, ratio)


# --- robustness ------------------------------------------------------------------------


def _scale_params(params: TubeParams, factors: dict) -> TubeParams:
    return dataclasses.replace(params, **{k: getattr(params, k) * v for k, v in factors.items()})


def loop_metrics(plant: Tube, model: Tube, scenario: Scenario, C_Q, delta, *, keep_pressure: bool = False,
                 nominal_pressure=None, rtol: float | None = SWEEP_RTOL):
    """Metrics of one IDA-PBC loop as JAX scalars (vmap-able): steady-state error [m]
    (mean |R − R*| over the last 10 %), overshoot [m], peak voltage [V], peak field
    [V/m], stable (finite and calm tail), cost (30).

    The loop is integrated by the adaptive RODAS4 at `rtol` (`simulate_closed_loop`);
    `rtol=None` gives the scenario's fixed steps instead."""
    # the controller keeps the identified values, the pressure it was designed for included
    P_ctl = prestretch_pressure(model, scenario.prestretch) if nominal_pressure is None else nominal_pressure
    # default: the rig sets the pre-stretch by the measured radius, each plant its own pressure
    P = jnp.where(keep_pressure, P_ctl, prestretch_pressure(plant, scenario.prestretch))
    ref = SmoothStep(scenario.prestretch, scenario.target, 0.0, scenario.rise)
    ctl = IDAPBC(model, ref, P_ctl, C_Q=C_Q, delta=delta)
    x0 = equilibrium(plant, P, 0.0, check=False)
    run = simulate_closed_loop(plant, ctl, Constant(P), scenario.duration, rate=scenario.rate,
                               substeps=scenario.substeps, x0=x0, rtol=rtol)
    n = run.ts.shape[0]
    k = max(2, n // 10)
    err = run.radius - scenario.target
    tail = err[-k:]
    field = run.voltage / jax.vmap(lambda x: plant.kinematics(x[0]).ha)(run.states)
    finite = jnp.all(jnp.isfinite(run.radius))
    step = abs(scenario.target - scenario.prestretch)
    return {
        "steady_state_error_m": jnp.mean(jnp.abs(tail)),
        "overshoot_m": jnp.maximum(jnp.max(err), 0.0),
        "peak_voltage_V": jnp.max(jnp.abs(run.voltage)),
        "peak_field_V_per_m": jnp.max(jnp.abs(field)),
        "stable": finite & (jnp.max(tail) - jnp.min(tail) < 0.1 * step),
        "start_radius_m": run.radius[0],
        "cost": tracking_cost(run.ts, run.radius, run.reference, run.voltage),
    }


def batch_mode() -> str:
    """How the members of a batch run on this backend: `"map"` on the CPU (each member
    its own loop, one after the other on each device: adaptive members do not wait for
    the slowest, and XLA:CPU gains nothing from running them in lock-step), `"vmap"` on
    accelerators (lock-step across the batch, which is what a GPU wants)."""
    return "map" if jax.default_backend() == "cpu" else "vmap"


def _members(member, batch, args):
    if batch_mode() == "map":
        return jax.lax.map(lambda b: member(b, *args), batch)
    return jax.vmap(lambda b: member(b, *args))(batch)


@eqx.filter_jit
def _vmapped(member, batch, args):
    return _members(member, batch, args)


def _sharded_vmap(member, batch, args, *, shard: bool = True):
    """`member(b, *args)` for every `b` of `batch` (one compilation per member and
    shapes), the batch axis split over all devices (padded to a multiple of the device
    count); on each device the members run as `batch_mode` says. Equal to the unsharded
    result to round-off.

    Multi-host (after `jax.distributed.initialize()`): `jax.devices()` are then the
    devices of every process; each process builds the same batch (same seed) and puts
    only its own shards (`make_array_from_callback`), and the metrics are gathered to
    every process at the end."""
    n = jax.tree_util.tree_leaves(batch)[0].shape[0]
    devices = jax.devices()
    if not shard or len(devices) == 1:
        return _vmapped(member, batch, args)
    pad = (-n) % len(devices)
    padded = jax.tree_util.tree_map(lambda a: np.concatenate([np.asarray(a), np.repeat(np.asarray(a)[-1:], pad, axis=0)]),
                                    batch)
    mesh = jax.sharding.Mesh(np.array(devices), ("batch",))
    spec = jax.sharding.PartitionSpec("batch")
    sharding = jax.sharding.NamedSharding(mesh, spec)
    placed = jax.tree_util.tree_map(lambda a: jax.make_array_from_callback(a.shape, sharding, lambda idx: a[idx]), padded)
    out = _sharded(member, placed, args, mesh)
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        out = multihost_utils.process_allgather(out, tiled=True)
    return jax.tree_util.tree_map(lambda a: a[:n], out)


@eqx.filter_jit
def _sharded(member, batch, args, mesh):
    spec = jax.sharding.PartitionSpec("batch")
    # check_vma=False: the Jacobian is built from a replicated identity (linearize + vmap)
    local = jax.shard_map(lambda b: _members(member, b, args), mesh=mesh, in_specs=spec, out_specs=spec,
                          check_vma=False)
    return local(batch)


def _scaled_member(factors, model, params, scenario, C_Q, delta, keep, P_nom, rtol=SWEEP_RTOL):
    plant = Tube(_scale_params(model.params, dict(zip(params, factors))), model.geometry)
    return loop_metrics(plant, model, scenario, C_Q, delta, keep_pressure=keep, nominal_pressure=P_nom, rtol=rtol)


def one_at_a_time_sweep(model: Tube | None = None, scenario: Scenario = Scenario(), *, spread: float = 0.1,
                C_Q=PAPER_CQ, delta=PAPER_DELTA, keep_pressure: bool = False, params: Sequence[str] = SWEEP_PARAMS,
                shard: bool = True, rtol: float | None = SWEEP_RTOL) -> dict:
    """Fig. 14: each of `params` of the plant at −spread and +spread (the controller
    keeps the nominal values), all 2·len(params) loops in one compiled call (see
    `batch_mode`; `rtol` as in `loop_metrics`)."""
    model = Tube() if model is None else model
    factors = np.ones((2 * len(params), len(params)))
    for j in range(len(params)):
        factors[2 * j, j], factors[2 * j + 1, j] = 1 - spread, 1 + spread
    factors = np.vstack([factors, np.ones(len(params))])  # the last member is the nominal plant
    P_nom = prestretch_pressure(model, scenario.prestretch)
    args = (model, tuple(params), scenario, C_Q, delta, jnp.asarray(keep_pressure), P_nom, rtol)
    both = _sharded_vmap(_scaled_member, jnp.asarray(factors), args, shard=shard)
    out = jax.tree_util.tree_map(lambda a: a[:-1], both)
    nominal = jax.tree_util.tree_map(lambda a: a[-1], both)
    labels = [f"{p} {sign}{spread * 100:g}%" for p in params for sign in ("-", "+")]
    return {"labels": labels, "metrics": jax.tree_util.tree_map(np.asarray, out),
            "nominal": jax.tree_util.tree_map(np.asarray, nominal), "keep_pressure": bool(keep_pressure)}


def monte_carlo(n: int, key, model: Tube | None = None, scenario: Scenario = Scenario(), *, spread: float = 0.1,
                C_Q=PAPER_CQ, delta=PAPER_DELTA, params: Sequence[str] = SWEEP_PARAMS, keep_pressure: bool = False,
                shard: bool = True, chunk: int = 2500, progress: Callable[[str], None] | None = None,
                rtol: float | None = SWEEP_RTOL):
    """N joint perturbations (each parameter uniform in ±spread), in compiled chunks of
    `chunk` loops (each sharded over the devices, see `batch_mode`; `progress` hears of
    each chunk; `rtol` as in `loop_metrics`). Returns the factors and metrics."""
    model = Tube() if model is None else model
    factors = np.asarray(jax.random.uniform(key, (n, len(params)), minval=1 - spread, maxval=1 + spread))
    P_nom = prestretch_pressure(model, scenario.prestretch)

    args = (model, tuple(params), scenario, C_Q, delta, jnp.asarray(keep_pressure), P_nom, rtol)
    outs = []
    t0 = time.perf_counter()
    for i in range(0, n, chunk):
        outs.append(jax.tree_util.tree_map(np.asarray, _sharded_vmap(_scaled_member, jnp.asarray(factors[i:i + chunk]),
                                                                     args, shard=shard)))
        if progress:
            done = min(n, i + chunk)
            progress(f"Monte Carlo: {done}/{n} loops, {time.perf_counter() - t0:.0f} s")
    metrics = {k: np.concatenate([o[k] for o in outs]) for k in outs[0]}
    return factors, metrics


def sensitivities(model: Tube | None = None, scenario: Scenario = Scenario(), *, C_Q=PAPER_CQ, delta=PAPER_DELTA,
                  params: Sequence[str] = SWEEP_PARAMS) -> dict:
    """d(metric)/d(log parameter) of the plant at the nominal point, by forward mode:
    a cheap cross-check of the sweep (a 10 % change moves a metric by ~0.1 × this)."""
    model = Tube() if model is None else model

    def metrics(logf):
        plant = Tube(_scale_params(model.params, dict(zip(params, jnp.exp(logf)))), model.geometry)
        m = loop_metrics(plant, model, scenario, C_Q, delta)
        return jnp.stack([m["steady_state_error_m"], m["peak_voltage_V"], m["cost"]])

    J = np.asarray(jax.jit(jax.jacfwd(metrics))(jnp.zeros(len(params))))
    return {"params": list(params), "metrics": ["steady_state_error_m", "peak_voltage_V", "cost"],
            "d_metric_d_log_param": J.tolist()}
