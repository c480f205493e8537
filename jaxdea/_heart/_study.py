"""What a beat is worth, and the activation that saves the most.

A beat's metrics against the inactive tube, the activation's timing by gradient, and the
study of hand-picked and optimised activations with its CSV.
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._errors import HeartError
from .._rig import VirtualRig
from ..constants import MMHG
from ._circulation import (
    ML,
    PUBLISHED,
    Activation,
    Heart,
    HeartRun,
    Windkessel,
    _heartbeat,
    _layout,
    initial_state,
    simulate_heartbeat,
)


def beat_quantities(run: HeartRun, heart: Heart, dt: float, early: float = 0.1, *, layout=None):
    """Per-beat arrays (jnp, differentiable): heart work [J], electrical energy
    delivered [J], systolic, end-diastolic and early-diastolic pressure [Pa], tube
    volume range [m³]. Beat $k$ covers $[kT, (k+1)T)$ and starts with ejection."""
    spb, k_ej, k_early = _layout(heart, dt, early) if layout is None else layout
    nb = run.ts.shape[0] // spb

    def per_beat(a):
        return a[: nb * spb].reshape(nb, spb)

    P, Q, u, i, V = (per_beat(a) for a in (run.P_ao, run.flow, run.voltage, run.current, run.volume))
    work = jnp.sum(P * Q, axis=1) * dt
    energy = jnp.sum(jnp.maximum(u * i, 0.0), axis=1) * dt
    return {"heart_work_J": work, "electrical_energy_J": energy, "systolic_Pa": jnp.max(P, axis=1),
            "end_diastolic_Pa": P[:, 0], "early_diastolic_Pa": jnp.mean(P[:, k_ej:k_early], axis=1),
            "tube_volume_range_m3": jnp.max(V, axis=1) - jnp.min(V, axis=1)}


def beat_metrics(active: HeartRun, inactive: HeartRun, heart: Heart, dt: float) -> dict:
    """Per beat: the quantities of `beat_quantities` for both runs, the volume the tube
    displaces against the inactive tube, the heart work saved [J and %], the pressure
    changes [%], and the work saved per joule of electrical energy."""
    a = {k: np.asarray(v) for k, v in beat_quantities(active, heart, dt).items()}
    b = {k: np.asarray(v) for k, v in beat_quantities(inactive, heart, dt).items()}
    spb = _layout(heart, dt)[0]
    nb = active.ts.shape[0] // spb
    dV = np.asarray(active.volume[: nb * spb] - inactive.volume[: nb * spb]).reshape(nb, spb)
    saved = b["heart_work_J"] - a["heart_work_J"]
    with np.errstate(divide="ignore", invalid="ignore"):
        per_joule = np.where(a["electrical_energy_J"] > 0, saved / a["electrical_energy_J"], np.nan)
    out = {
        "heart_work_J": a["heart_work_J"], "heart_work_inactive_J": b["heart_work_J"],
        "heart_work_saved_J": saved, "heart_work_saved_percent": 100 * saved / b["heart_work_J"],
        "electrical_energy_J": a["electrical_energy_J"], "work_saved_per_joule": per_joule,
        "displaced_volume_m3": dV.max(axis=1) - dV.min(axis=1),
        "tube_volume_range_m3": a["tube_volume_range_m3"],
    }
    for k in ("systolic_Pa", "end_diastolic_Pa", "early_diastolic_Pa"):
        out[k] = a[k]
        out[k.replace("_Pa", "_inactive_Pa")] = b[k]
        out[k.replace("_Pa", "_change_percent")] = 100 * (a[k] - b[k]) / b[k]
    return out


@dataclasses.dataclass(frozen=True)
class TimingBounds:
    """Box of the optimised activation, as fractions of the beat for the times and
    volts for the amplitude (the bounds keep the pulse inside one beat)."""

    lead: tuple[float, float] = (0.0, 0.2)  # × period
    lag: tuple[float, float] = (-0.1, 0.1)  # × period
    rise: tuple[float, float] = (0.005, 0.1)  # s
    fall: tuple[float, float] = (0.005, 0.1)  # s
    amplitude: tuple[float, float] = (1e3, 6e3)  # V


def _to_activation(theta, heart: Heart, b: TimingBounds) -> Activation:
    sig = jax.nn.sigmoid
    T = heart.period

    def box(v, lo_hi, scale=1.0):
        lo, hi = lo_hi
        return scale * (lo + (hi - lo) * sig(v))

    return Activation(amplitude=box(theta[4], b.amplitude), lead=box(theta[0], b.lead, T),
                      lag=box(theta[1], b.lag, T), rise=box(theta[2], b.rise), fall=box(theta[3], b.fall))


def _from_activation(act: Activation, heart: Heart, b: TimingBounds):
    T = float(heart.period)

    def unbox(v, lo_hi, scale=1.0):
        lo, hi = lo_hi
        f = np.clip((float(v) / scale - lo) / (hi - lo), 1e-4, 1 - 1e-4)
        return np.log(f / (1 - f))

    return jnp.asarray([unbox(act.lead, b.lead, T), unbox(act.lag, b.lag, T), unbox(act.rise, b.rise),
                        unbox(act.fall, b.fall), unbox(act.amplitude, b.amplitude)])


def _timing_objective(theta, x0, W0, rig, heart, wk, bounds, limit, layout):
    """−(work saved per joule) of the last of two beats from `x0`, plus the field penalty."""
    act = _to_activation(theta, heart, bounds)
    run = _heartbeat(rig, act, heart, wk, 2 * layout[0], 1, x0)
    q = beat_quantities(run, heart, rig.dt, layout=layout)
    saved, E = W0 - q["heart_work_J"][-1], q["electrical_energy_J"][-1]
    over = jax.nn.softplus((run.field - limit) / (0.01 * limit))
    return -(saved / E) + 1e2 * jnp.mean(over**2), (saved, E, jnp.max(run.field))


# one compiled objective and gradient for every call (the bounds and the layout are static)
_timing_value_and_grad = eqx.filter_jit(jax.value_and_grad(_timing_objective, has_aux=True))


_timing_value = eqx.filter_jit(_timing_objective)


def optimise_timing(rig: VirtualRig, start: Activation, *, heart: Heart | None = None,
                    windkessel: Windkessel | None = None, steps: int = 30, learning_rate: float = 0.1,
                    warm_beats: int = 8, rewarm: int = 5, field_margin: float = 0.9,
                    bounds: TimingBounds | None = None, progress=None) -> dict:
    """Maximise the heart work saved per joule of electrical energy over lead, lag,
    rise, fall and amplitude, by Adam on box-bounded (sigmoid) parameters with exact
    gradients through the coupled model.

    The objective is one beat at the periodic state of the current activation, against
    the inactive tube's periodic beat: every `rewarm` steps a forward run of
    `warm_beats` beats with the current activation gives the starting state (the slow
    creep branch needs several beats to settle), and the gradient runs through the last
    two beats from there. The peak field is kept below `field_margin` × the breakdown
    field by a smooth penalty. Returns the best activation seen (below the breakdown
    field), the history per step, and `objective(theta, x0)` / `value_and_grad` for
    checks (unconstrained `theta` = `to_theta(activation)`)."""
    import optax

    heart = Heart() if heart is None else heart
    wk = Windkessel() if windkessel is None else windkessel
    b = TimingBounds() if bounds is None else bounds
    if not (isinstance(steps, int) and steps >= 1):
        raise HeartError(f"steps = {steps!r} must be an integer >= 1")
    start.check(heart)
    dt = rig.dt
    layout = _layout(heart, dt)
    spb = layout[0]
    base = simulate_heartbeat(rig, Activation.off(), warm_beats + 2, heart=heart, windkessel=wk)
    W0 = beat_quantities(base, heart, dt, layout=layout)["heart_work_J"][-1]
    limit = field_margin * rig.breakdown_field
    args = (W0, rig, heart, wk, b, limit, layout)

    start_state = initial_state(rig.tube, wk, heart)

    def warm_state(theta):
        warm = _heartbeat(rig, _to_activation(theta, heart, b), heart, wk, warm_beats * spb, 1, start_state)
        return warm.states[-spb], warm.P_c[-spb]

    theta = _from_activation(start, heart, b)
    opt = optax.adam(learning_rate)
    state = opt.init(theta)
    hist, best = [], (np.inf, theta)
    x0 = None
    for k in range(steps):
        if k % rewarm == 0:
            x0 = warm_state(theta)
        (f, (saved, E, fmax)), g = _timing_value_and_grad(theta, x0, *args)
        f = float(f)
        if not np.isfinite(f):
            raise HeartError(f"the timing objective became {f} at step {k}; lower the learning rate")
        act = _to_activation(theta, heart, b)
        hist.append({"step": k, "objective": f, "saved_per_joule": float(saved / E), "saved_J": float(saved),
                     "energy_J": float(E), "peak_field_V_per_m": float(fmax),
                     **{n_: float(getattr(act, n_)) for n_ in ("lead", "lag", "rise", "fall", "amplitude")}})
        if f < best[0] and fmax < rig.breakdown_field:
            best = (f, theta)
        if progress:
            progress(k, hist[-1])
        upd, state = opt.update(g, state, theta)
        theta = optax.apply_updates(theta, upd)
    return {"activation": _to_activation(best[1], heart, b), "history": hist,
            "objective": lambda th, x: _timing_value(th, x, *args)[0],
            "value_and_grad": lambda th, x: _timing_value_and_grad(th, x, *args),
            "to_theta": lambda a: _from_activation(a, heart, b), "warm_state": warm_state}


def _last(m: dict) -> dict:
    return {k: float(v[-1]) for k, v in m.items()}


def _act_dict(a: Activation) -> dict:
    return {"amplitude_V": float(a.amplitude), "lead_s": float(a.lead), "lag_s": float(a.lag),
            "rise_s": float(a.rise), "fall_s": float(a.fall)}


def heartbeat_study(rig: VirtualRig, *, heart: Heart | None = None, windkessel: Windkessel | None = None,
                    hand: Activation | None = None, beats: int = 10, optimise_steps: int = 30,
                    learning_rate: float = 0.2, progress=None) -> dict:
    """The inactive tube, a hand-picked activation and (with `optimise_steps` > 0) the
    gradient-optimised one, each over `beats` beats from the mean state. Returns the
    runs, the per-beat metrics of the last beat, the history of the optimisation and
    the published figures beside them."""
    heart = Heart() if heart is None else heart
    wk = Windkessel() if windkessel is None else windkessel
    hand = Activation() if hand is None else hand
    say = progress or (lambda msg: None)
    say(f"heartbeat: {beats} beats at {float(heart.rate) * 60:.4g} bpm, stroke volume "
        f"{float(heart.stroke_volume) / ML:.3g} mL, ejection {float(heart.t_ej) * 1e3:.0f} ms; inactive and "
        "hand-picked")
    runs = {"inactive": simulate_heartbeat(rig, Activation.off(), beats, heart=heart, windkessel=wk),
            "hand-picked": simulate_heartbeat(rig, hand, beats, heart=heart, windkessel=wk)}
    acts = {"hand-picked": hand}
    for name, run in runs.items():
        if not bool(jnp.all(jnp.isfinite(run.states))):
            raise HeartError(f"the {name} run diverged (non-finite state): at {float(hand.amplitude) / 1e3:.3g} kV the "
                             "tube passes its pull-in point during the beat; lower the voltage")
    hist = []
    if optimise_steps > 0:
        say(f"heartbeat: optimising lead, lag, rise, fall and amplitude by gradient ({optimise_steps} Adam steps)")

        def step(k, h):
            if k % 5 == 0 or k == optimise_steps - 1:
                say(f"  step {k:3d}: {h['saved_per_joule']:.4f} J saved per J, lead {h['lead'] * 1e3:.1f} ms, "
                    f"lag {h['lag'] * 1e3:.1f} ms, rise {h['rise'] * 1e3:.1f} ms, fall {h['fall'] * 1e3:.1f} ms, "
                    f"{h['amplitude'] / 1e3:.2f} kV")

        res = optimise_timing(rig, hand, heart=heart, windkessel=wk, steps=optimise_steps,
                              learning_rate=learning_rate, progress=step)
        acts["optimised"] = res["activation"]
        hist = res["history"]
        runs["optimised"] = simulate_heartbeat(rig, acts["optimised"], beats, heart=heart, windkessel=wk)
    metrics = {name: beat_metrics(runs[name], runs["inactive"], heart, rig.dt) for name in acts}
    spb = _layout(heart, rig.dt)[0]
    inactive = {k: float(v[-1]) for k, v in beat_quantities(runs["inactive"], heart, rig.dt).items()}
    out = {
        "heart": {"rate_bpm": float(heart.rate) * 60, "stroke_volume_mL": float(heart.stroke_volume) / ML,
                  "ejection_time_s": float(heart.t_ej)},
        "windkessel": {"Z_c_mmHg_s_per_mL": float(wk.Z_c) * ML / MMHG,
                       "compliance_mL_per_mmHg": float(wk.compliance) * MMHG / ML,
                       "R_p_mmHg_s_per_mL": float(wk.R_p) * ML / MMHG, "P_venous_mmHg": float(wk.P_venous) / MMHG},
        "beats": beats,
        "inactive_last_beat": inactive,
        "activations": {k: _act_dict(a) for k, a in acts.items()},
        "last_beat": {k: _last(m) for k, m in metrics.items()},
        "per_beat": {k: {q: np.asarray(v).tolist() for q, v in m.items()} for k, m in metrics.items()},
        "tripped": {k: bool(np.any(np.asarray(r.tripped))) for k, r in runs.items()},
        "peak_field_V_per_m": {k: float(np.max(np.asarray(r.field))) for k, r in runs.items()},
        "breakdown_field_V_per_m": float(rig.breakdown_field),
        "periodic_change_percent": {k: float(100 * abs(m["heart_work_J"][-1] - m["heart_work_J"][-2])
                                             / m["heart_work_J"][-1]) for k, m in metrics.items()},
        "history": hist,
        "published": PUBLISHED,
        "samples_per_beat": spb,
    }
    return {"summary": out, "runs": runs}


def save_heartbeat_csv(path: str, study: dict, *, overwrite: bool = False) -> None:
    """Time, ventricular flow and, per activation, aortic pressure, voltage, current,
    radius and tube volume — every sample of every beat."""
    from .._misc import write_text

    runs = study["runs"]
    first = runs["inactive"]
    cols = {"time_s": first.ts, "flow_m3_per_s": first.flow}
    for name, r in runs.items():
        tag = name.replace("-", "_")
        cols.update({f"{tag}_P_ao_Pa": r.P_ao, f"{tag}_voltage_V": r.voltage, f"{tag}_current_A": r.current,
                     f"{tag}_radius_m": r.radius, f"{tag}_volume_m3": r.volume})
    arr = np.column_stack([np.asarray(v) for v in cols.values()])
    lines = [",".join(cols)] + [",".join(f"{v:.10g}" for v in row) for row in arr]
    write_text(path, "\n".join(lines) + "\n", overwrite=overwrite)
