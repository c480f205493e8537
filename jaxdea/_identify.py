"""Identification through the simulation (section 3.1 of the paper, SPEC §4).

Each record is replayed: its measured pressure (linear between samples) and voltage
(zero-order hold when the record says `voltage_hold: zoh`, as the rig writes, else
linear) drive the model from the equilibrium at the first sample, integrated by the
same fixed-step L-stable RODAS4 as the rig (`_integrate`), and the simulated radius and
current are compared with the measured ones. Records of one length are batched with
`vmap`. Residuals are weighted by the sensors' noise (`sigma_radius`, `sigma_current`),
so that at the optimum the loss per sample is ~1 and the Gauss–Newton covariance is
in the right units.

Stages (SPEC §4): Θ1 = [K1, C1, C2, C3] on the slow ramp (radius), through the Yeoh
re-parameterisation $C_\\alpha, C_\\beta, C_\\gamma > 0$; Θ2 = [η0, k_j, η_j, εr] on the
voltage steps (radius); ρ = [ρ_s, ρ_p] on the current over the first second after the
voltage comes on; `joint` = all of them on all records. Positive parameters are fitted
in log space.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import re
import time
from collections.abc import Callable, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from ._errors import FitError, JaxdeaError, RecordError
from ._integrate import rosenbrock_integrate
from ._model import Tube
from ._params import TubeParams, abc_to_yeoh, yeoh_to_abc
from ._records import Record
from ._statics import equilibrium
from .constants import MMHG, P_ATM

STAGES = ("theta1", "theta2", "rho", "joint")
STAGE_PARAMS = {
    "theta1": ("K1", "Ca", "Cb", "Cg"),
    "theta2": ("eta0", "k", "eta", "eps_r"),
    "rho": ("rho_s", "rho_p"),
}
STAGE_PARAMS["joint"] = STAGE_PARAMS["theta1"] + STAGE_PARAMS["theta2"] + STAGE_PARAMS["rho"]
# which signal each stage fits, and which records it wants (by the `campaign` metadata)
STAGE_SIGNALS = {"theta1": ("radius",), "theta2": ("radius",), "rho": ("current",), "joint": ("radius", "current")}


class Experiment(eqx.Module):
    """One record, ready to replay: samples as arrays, the hold of the voltage, and the
    mask of samples each signal uses."""

    ts: jax.Array
    pressure: jax.Array
    voltage: jax.Array
    radius: jax.Array
    current: jax.Array
    radius_mask: jax.Array
    current_mask: jax.Array
    zoh: bool = eqx.field(static=True)
    # a blocked syringe closed in the simulation (`pressure="gas-law"`): the pressure is
    # $1/(a + b V(r)) - P_{atm}$ of the *simulated* radius, `gas = [a, b, P_atm, V̄]`
    # (V̄: the record's mean swept volume, the pivot of a fitted slope)
    gas: jax.Array | None = None
    closed_syringe: bool = eqx.field(static=True, default=False)
    # the standard error of that law's level [Pa] (the pressure sensor's noise over the
    # record's samples): the prior of the record's fitted pressure offset
    level_std: jax.Array | None = None
    # the relative standard error of the law's slope b (the regression's): the prior of
    # the record's fitted slope correction
    slope_std: jax.Array | None = None
    # a smoothed (polynomial) pressure input: the polynomial's basis at the samples [N, m] and
    # the information of its coefficients from the pressure sensor, R/σ_P with A = QR (rows
    # `pressure_info @ δ` of a fitted correction δ [Pa] to the coefficients)
    pressure_basis: jax.Array | None = None
    pressure_info: jax.Array | None = None
    # a decimated record: how many of the record's samples each row averages; its residuals
    # are weighted by √samples (the mean's noise is σ/√samples)
    samples: jax.Array | None = None




def syringe_pressure(record: Record, geometry=None, *, atmospheric_pressure: float = P_ATM) -> np.ndarray:
    """The pressure of a blocked-syringe record from its gas law instead of the noisy
    pressure sensor: with the syringe blocked, the trapped air obeys
    $(P + P_{atm})(V_a + \\Delta V(R)) = $ const, so $1/(P + P_{atm})$ is *linear* in
    the volume $\\Delta V(R)$ the wall sweeps (closed form, `Tube.swept_volume`, from the
    geometry only). A least-squares line through the measured $(\\Delta V(R_k),
    1/(P_k + P_{atm}))$ gives the pressure at every sample, far below the sensor's
    noise (its floor is the laser's noise through dP/dR).

    Why: replayed with the measured pressure, the sensor's noise enters the model as an
    input and moves the simulated radius by a few µm, which biases Θ2 (errors in
    variables). Returns Pa."""
    a, b, V, _ = _gas_law(record, geometry, atmospheric_pressure)
    return 1.0 / (a + b * V) - atmospheric_pressure


def _gas_law(record: Record, geometry, atmospheric_pressure: float):
    """Least-squares `a, b` of $1/(P + P_{atm}) = a + b V(R)$ over the record's samples
    (V: the swept volume, `Tube.swept_volume`), V at the samples, and the relative
    standard error of `b` (the regression's)."""
    geometry = Tube().geometry if geometry is None else geometry
    tube = Tube(geometry=geometry)
    R = np.asarray(record.radius, float)
    P = np.asarray(record.pressure, float)
    V = np.asarray(jax.vmap(tube.swept_volume)(jnp.asarray(R - geometry.r0)))
    y = 1.0 / (P + atmospheric_pressure)
    Vc = V - V.mean()  # centred: a well-conditioned regression
    A = np.stack([np.ones_like(Vc), Vc], axis=1)
    coef, *_ = np.linalg.lstsq(A, y, rcond=None)
    fit = A @ coef
    if not (np.all(np.isfinite(fit)) and np.all(fit > 0)):
        raise RecordError(f"{record.path or 'record'}: the blocked-syringe pressure fit failed (coefficients {coef})")
    dof = max(y.size - 2, 1)
    b_std = math.sqrt(float(np.sum((y - fit) ** 2)) / dof / max(float(Vc @ Vc), 1e-300))
    return float(coef[0] - coef[1] * V.mean()), float(coef[1]), V, abs(b_std / float(coef[1]))


def smoothed_pressure(record: Record, window: float = 1.0, max_degree: int = 15) -> np.ndarray:
    """The measured pressure of a slow, prescribed ramp (the Θ1 campaign) with the
    sensor's noise averaged out: a least-squares polynomial in time (Chebyshev basis),
    its degree (≤ `max_degree`) chosen by BIC on the pressure samples. A record that names
    the knots its pressure was commanded on (`pressure_knots_s`, with
    `pressure_interpolation` `smooth` or `linear`: a designed experiment's) is fitted on
    that curve's basis instead, its knot values by least squares. If even that
    leaves residuals well above the sensor's white noise (estimated from second
    differences: a ramp with a kink, a pump that stalls), a Savitzky–Golay filter
    (quadratic, `window` seconds) is used instead.

    Why: the replayed radius is most sensitive to the pressure at the top of the ramp
    (the tube softens towards its limit point), where C3 and K1 show; the raw samples, or
    a moving filter's correlated remainder of their noise, bias the Yeoh constants there,
    and the polynomial leaves the radius residual at the sensor's white noise."""
    return _smoothed_pressure(record, window, max_degree)[0]


def _smoothed_pressure(record: Record, window: float = 1.0, max_degree: int = 15):
    """`smoothed_pressure`, and when the polynomial was used its basis at the samples
    [N, m] and the information of its coefficients, R/σ_P (A = QR; σ_P the residual's
    standard deviation): a fit can carry the input's remaining error as m nuisance
    parameters with that prior (`fit_stage(ramp_pressure=True)`). (P, None, None) otherwise."""
    import scipy.signal

    P = np.asarray(record.pressure, float)
    t = np.asarray(record.time, float)
    n_s = P.size
    dt = float(np.median(np.diff(t))) if n_s > 1 else 1.0
    if n_s < 8:
        return P, None, None
    white = float(np.std(np.diff(P, 2))) / np.sqrt(6.0)  # σ of white noise from second differences

    def accepted(A, fit, rss):
        """The smoothed input, its basis and information, if the basis leaves only white noise."""
        if np.sqrt(rss / n_s) > 1.2 * white + 1e-12 * np.max(np.abs(P)):
            return None
        sigma = max(math.sqrt(rss / max(n_s - A.shape[1], 1)), 1e-3)  # floored at 1 mPa, as the syringe's level
        return fit, A, np.linalg.qr(A, mode="r") / sigma

    knots = _commanded_knots(record)
    if knots is not None:
        A = knot_basis(t, *knots)
        if A.shape[1] <= n_s // 4:
            fit = A @ np.linalg.lstsq(A, P, rcond=None)[0]
            out = accepted(A, fit, float(np.sum((P - fit) ** 2)))
            if out is not None:
                return out
    x = 2 * (t - t[0]) / max(t[-1] - t[0], 1e-300) - 1
    best = None
    for deg in range(1, min(max_degree, n_s // 4) + 1):
        coef = np.polynomial.chebyshev.chebfit(x, P, deg)
        fit = np.polynomial.chebyshev.chebval(x, coef)
        rss = float(np.sum((P - fit) ** 2))
        bic = n_s * np.log(max(rss / n_s, 1e-300)) + (deg + 1) * np.log(n_s)
        if best is None or bic < best[0]:
            best = (bic, fit, rss, deg)
    _, fit, rss, deg = best
    out = accepted(np.polynomial.chebyshev.chebvander(x, deg), fit, rss)
    if out is not None:
        return out
    n = int(round(window / dt)) | 1
    if n < 5 or n_s <= n:
        return P, None, None
    return scipy.signal.savgol_filter(P, n, 2, mode="interp"), None, None


def knot_basis(t, knot_times, smooth: bool = True) -> np.ndarray:
    """The basis [N, k] of a curve through knots at `knot_times` at the times `t` (on one
    clock, the record's): column j is the curve through the values e_j, joined by
    `SmoothKnots` (`smooth`) or linearly, held constant outside the knots."""
    from ._inputs import PiecewiseLinear, SmoothKnots

    tk = jnp.asarray(knot_times, jnp.float64)
    kind = SmoothKnots if smooth else PiecewiseLinear
    if tk.shape[0] == 1:
        return np.ones((np.size(t), 1))
    curve = jax.vmap(lambda v: jax.vmap(kind(tk, v))(jnp.asarray(t, jnp.float64)))
    return np.asarray(curve(jnp.eye(tk.shape[0]))).T


def _commanded_knots(record: Record):
    """The knot times and interpolation of a record's commanded pressure (its metadata
    `pressure_knots_s` and `pressure_interpolation`), or None when it names none."""
    text = record.metadata.get("pressure_knots_s")
    if text is None:
        return None
    where = record.path or "record"
    try:
        tk = np.asarray([float(x) for x in str(text).split(",")])
    except ValueError:
        raise RecordError(f"{where}: pressure_knots_s {text!r}: give the knots' times in seconds, "
                          "comma-separated and increasing, e.g. '0,12,24'") from None
    if tk.size < 1 or not np.all(np.isfinite(tk)) or np.any(np.diff(tk) <= 0):
        raise RecordError(f"{where}: pressure_knots_s {text!r}: the knots' times must be finite and increasing")
    kind = record.metadata.get("pressure_interpolation", "smooth")
    if kind not in ("smooth", "linear"):
        raise RecordError(f"{where}: pressure_interpolation {kind!r}: choose 'smooth' or 'linear'")
    return tk, kind == "smooth"


def noisy_signal(x) -> bool:
    """Whether samples carry white noise above their printed precision: the noise's σ
    from second differences against 1e-9 of the signal's size."""
    x = np.asarray(x, float)
    if x.size < 8:
        return False
    white = float(np.std(np.diff(x, 2))) / np.sqrt(6.0)
    return white > 1e-9 * float(np.max(np.abs(x)))


FIT_RATE = 100.0  # [Hz]: a record sampled faster is fitted as block means at this rate where it is slow
SETTLE_NEWTON = 5  # Newton steps to a closed syringe's starting pressure (from the first sample's noise)
SETTLE_TIME = 1.0  # [s]: after a change of the voltage, the samples of this long are fitted one by one


def block_means(record: Record, m: int) -> Record:
    """`record` with every column averaged over consecutive blocks of `m` samples (a
    last, shorter block is dropped), with `averaged_samples: m` in its metadata."""
    lengths = np.full(len(record.time) // m, m)
    cols = {k: _block_means(np.asarray(v, float)[:lengths.sum()], lengths) for k, v in record.columns.items()}
    return dataclasses.replace(record, columns=cols, metadata={**record.metadata, "averaged_samples": str(m)})


def _samples_per_block(t, rate: float) -> int:
    """How many samples of the time axis `t` make one block at about `rate`."""
    return int(np.floor(1.0 / (rate * float(np.median(np.diff(np.asarray(t, float))))) + 1e-9))


def settled_blocks(t, u, rate: float = FIT_RATE, settle: float = SETTLE_TIME) -> np.ndarray | None:
    """Lengths of consecutive blocks that partition a record's samples for the fit: a
    block of one sample at the start, at the sample before each change of the voltage
    `u` and over the `settle` seconds after it; blocks of m samples (about `rate`) where
    the voltage has held for longer. None when the record is sampled at `rate` or slower.

    Where the voltage has held for `settle` seconds, the electrical (ms) and mechanical
    transients are gone and the radius creeps smoothly: a block's mean equals the value at
    its centre to ~R'' h²/24, far below the sensor's noise over the block, so the means
    carry the samples' information at a tenth of the replay's steps."""
    t, u = np.asarray(t, float), np.asarray(u, float)
    n = t.size
    if n < 3:
        return None
    m = _samples_per_block(t, rate)
    if m < 2:
        return None
    changes = np.flatnonzero(np.diff(u) != 0)  # the sample before each change
    fine = np.zeros(n, bool)
    fine[0] = True
    if changes.size:
        j = np.arange(n)
        last = np.searchsorted(changes, j, side="right") - 1  # the latest change at or before j
        k = changes[np.maximum(last, 0)]
        fine |= (last >= 0) & (t <= t[np.minimum(k + 1, n - 1)] + settle)
    lengths = []
    i = 0
    while i < n:  # runs of fine samples one by one, runs of settled ones in blocks of m
        if fine[i]:
            lengths.append(1)
            i += 1
            continue
        end = i + int(np.argmax(fine[i:])) if np.any(fine[i:]) else n
        full, rest = divmod(end - i, m)
        lengths += [m] * full + ([rest] if rest else [])
        i = end
    lengths = np.asarray(lengths)
    return lengths if np.any(lengths > 1) else None


def _block_means(x, lengths):
    x = np.asarray(x, float)
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    sums = np.add.reduceat(x, starts, axis=0)
    return sums / (lengths if x.ndim == 1 else lengths[:, None])


def experiment_from_record(record: Record, *, rho_window: float = 1.0, pressure: str = "auto",
                           geometry=None, fit_rate: float | None = FIT_RATE) -> Experiment:
    """Turn a record into an `Experiment`. The current (when present) is used over
    `rho_window` seconds from the first sample where the voltage is on.

    A record sampled faster than `fit_rate` is fitted as block means at about that rate
    where it is slow (None: every sample). Each mean's residual is weighted by √m, the
    mean's noise being σ/√m.

    - A Θ1 ramp (`campaign: theta1...`, u = 0 throughout) in `block_means` throughout:
      on a quasi-static ramp the radius is smooth over a block (its curvature changes a
      block's mean by ~R'' h²/24).
    - Any other record (a voltage step) where its voltage has held for `SETTLE_TIME`
      (`settled_blocks`); the samples around each change of the voltage are fitted one by
      one. The pressure input is found from every sample first (smoothed, or the gas
      law) and then averaged over the same blocks, so the decimation does not touch it.

    `pressure`: `"measured"` drives the replay with the pressure sensor's samples;
    `"syringe"` with `syringe_pressure` (the gas law of the blocked syringe fitted to
    the record, evaluated at the measured radius); `"gas-law"` closes that gas law in
    the simulation — the pressure is the fitted law at the *simulated* radius, as on the
    rig, so no sensor noise enters the model as an input; `"smoothed"` with
    `smoothed_pressure` (slow prescribed ramps); `"auto"` (default) chooses `"gas-law"`
    for records whose metadata say `syringe: blocked`, `"smoothed"` for Θ1 ramps
    (`campaign: theta1...`) and for other prescribed pressures whose samples are noisy
    (`noisy_signal`: a sensor's noise as the replay's input would drive the simulated
    radius), and `"measured"` otherwise.

    Why `"gas-law"`: `"syringe"` evaluates the law at the measured radius, so the laser's
    noise comes back as a pressure input (~1 Pa/µm) that the simulated radius follows:
    the residuals of the true parameters are then correlated, and a fit moves the creep
    branches to follow that structure."""
    if pressure not in ("auto", "measured", "syringe", "gas-law", "smoothed"):
        raise JaxdeaError(f"pressure={pressure!r}: choose 'auto', 'measured', 'syringe', 'gas-law' or 'smoothed'")
    campaign = str(record.metadata.get("campaign", ""))
    m = 1
    if fit_rate and campaign.startswith("theta1") and not np.any(np.asarray(record.voltage)):
        m = _samples_per_block(record.time, fit_rate)
        if m >= 2:
            record = block_means(record, m)
    if pressure == "auto":
        if record.metadata.get("syringe") == "blocked":
            pressure = "gas-law"
        elif campaign.startswith("theta1") or noisy_signal(record.pressure):
            pressure = "smoothed"
        else:
            pressure = "measured"
    t = np.asarray(record.time, float)
    u = np.asarray(record.voltage, float)
    has_i = record.has("current_A")
    i = np.asarray(record.current, float) if has_i else np.zeros_like(t)
    on = np.flatnonzero(np.abs(u) > 0)
    cmask = np.zeros_like(t, bool)
    if has_i and on.size:
        cmask = (t >= t[on[0]]) & (t <= t[on[0]] + rho_window)
    gas = level_std = slope_std = basis = info = None
    if pressure in ("syringe", "gas-law"):
        a, b, V, b_rel = _gas_law(record, geometry, P_ATM)
        P = 1.0 / (a + b * V) - P_ATM
        if pressure == "gas-law":
            gas = jnp.asarray([a, b, P_ATM, float(V.mean())])
            meas = np.asarray(record.pressure, float)
            # floored at 1 mPa and 1e-9: a noise-free record pins its law without a singular row
            level_std = jnp.asarray(max(float(np.sqrt(np.mean((meas - P) ** 2) / meas.size)), 1e-3))
            slope_std = jnp.asarray(max(b_rel, 1e-9))
    elif pressure == "smoothed":
        P, basis, info = _smoothed_pressure(record)
    else:
        P = np.asarray(record.pressure, float)
    # the first mean of a decimated ramp spans its start, where the radius bends most sharply
    # (the tube's inertia and fastest branch): it is not fitted
    radius_mask = np.ones(t.shape, bool)
    radius_mask[0] = m < 2
    R = np.asarray(record.radius, float)
    samples = None if m < 2 else np.full(t.shape, float(m))
    blocks = settled_blocks(t, u, fit_rate) if fit_rate and m < 2 else None
    if blocks is not None:  # a block is fitted where every one of its samples would be
        mean = functools.partial(_block_means, lengths=blocks)
        t, P, u, R, i = mean(t), mean(P), mean(u), mean(R), mean(i)
        radius_mask, cmask = (mean(radius_mask) == 1.0), (mean(cmask) == 1.0)
        basis = None if basis is None else mean(basis)
        samples = blocks.astype(float)
    return Experiment(jnp.asarray(t), jnp.asarray(P), jnp.asarray(u),
                      jnp.asarray(R), jnp.asarray(i), jnp.asarray(radius_mask),
                      jnp.asarray(cmask), record.metadata.get("voltage_hold", "linear") == "zoh",
                      gas, gas is not None, level_std, slope_std,
                      None if basis is None else jnp.asarray(basis), None if info is None else jnp.asarray(info),
                      None if samples is None else jnp.asarray(samples))


def replay_substeps(ts, max_step: float = 1e-3, decimated: bool = False) -> int:
    """RODAS4 steps per sample interval for replaying a record: at most `max_step` per
    step, except that slow records (sampled at 200 Hz or slower: the Θ1 ramp) and records
    fitted as block means where they are slow (`decimated`) take one L-stable step per
    interval, at most 10 ms."""
    slow = decimated or float(np.median(np.diff(np.asarray(ts)))) > 5e-3
    return substeps_for(ts, max(max_step, 1e-2) if slow else max_step)


def _truncate(e: Experiment, n: int) -> Experiment:
    """The first `n` samples of an experiment."""
    n = min(n, e.ts.shape[0])
    cut = {f: getattr(e, f)[:n] for f in ("ts", "pressure", "voltage", "radius", "current", "radius_mask",
                                          "current_mask")}
    for f in ("pressure_basis", "samples"):
        if getattr(e, f) is not None:
            cut[f] = getattr(e, f)[:n]
    return dataclasses.replace(e, **cut)


def substeps_for(ts, max_step: float = 1e-3) -> int:
    """Integrator steps per sample interval so that no step exceeds `max_step`."""
    dt_max = float(np.max(np.diff(np.asarray(ts))))
    return max(1, int(math.ceil(dt_max / max_step - 1e-9)))


def replay(tube: Tube, exp: Experiment, substeps: int = 1, method: str = "rodas4", freeze_jacobian: bool = False,
           pressure_offset=0.0, pressure_slope=0.0):
    """Simulate `exp` on `tube` (see `replay_states`): (radius, current) at the record's
    sample times."""
    xs = replay_states(tube, exp, substeps, method, freeze_jacobian, pressure_offset, pressure_slope)
    return jax.vmap(tube.radius)(xs), jax.vmap(tube.current)(xs, exp.voltage)


def replay_states(tube: Tube, exp: Experiment, substeps: int = 1, method: str = "rodas4",
                  freeze_jacobian: bool = False, pressure_offset=0.0, pressure_slope=0.0):
    """Simulate `exp` on `tube` with `substeps` RODAS4 steps per sample interval: the
    states at the record's sample times. `freeze_jacobian`: the cheap
    forward-mode tangent of `rosenbrock_step` (the same values). `pressure_offset` [Pa]:
    added to a closed syringe's gas law (the level the fits estimate per record);
    `pressure_slope`: the law's slope b scaled by 1 + this, about the record's mean swept
    volume (so level and slope do not trade)."""
    ts = exp.ts
    n = ts.shape[0]
    s = tube.state_scale()
    if exp.closed_syringe:
        a, b, p_atm, v_mean = exp.gas[0], exp.gas[1], exp.gas[2], exp.gas[3]

        def gas(r):
            return 1.0 / (a + b * v_mean + b * (1.0 + pressure_slope) * (tube.swept_volume(r) - v_mean)) - p_atm \
                + pressure_offset

        # the start: at rest on the gas law, the root of g(P) = gas(r_eq(P)) - P, by Newton's
        # method on P from the measured first pressure. The plain iteration P ← gas(r_eq(P))
        # contracts only by the syringe's stiffness times the tube's compliance, slowly at
        # the pre-stretch, so what it leaves would follow the first sample's noise and start
        # a transient the creep branches would fit. In a loop, so that the equilibrium (the
        # largest piece of this program) is traced and compiled once
        def settle(_, carry):
            P, _x = carry
            x, dx = jax.jvp(lambda P: equilibrium(tube, P, exp.voltage[0], check=False), (P,), (jnp.ones_like(P),))
            g, dg = jax.jvp(gas, (x[0],), (dx[0],))
            return P + (g - P) / (1.0 - dg), x

        P_start = jnp.asarray(exp.pressure[0] + pressure_offset, jnp.float64)
        x_start = jnp.zeros(tube.n_state, jnp.float64)
        _, x0 = jax.lax.fori_loop(0, SETTLE_NEWTON, settle, (P_start, x_start))
    else:
        x0 = equilibrium(tube, exp.pressure[0], exp.voltage[0], check=False)

    def rhs(t, z, seg):
        t0, t1, P0, P1, u0, u1 = seg
        w = (t - t0) / (t1 - t0)
        P = gas(z[0] * s[0]) if exp.closed_syringe else P0 + (P1 - P0) * w
        u = u0 if exp.zoh else u0 + (u1 - u0) * w
        return tube.vector_field(z * s, P, u) / s

    def step(z, k):
        seg = (ts[k], ts[k + 1], exp.pressure[k], exp.pressure[k + 1], exp.voltage[k], exp.voltage[k + 1])
        h = (ts[k + 1] - ts[k]) / substeps
        z1 = rosenbrock_integrate(rhs, ts[k], z, h, substeps, seg, method, freeze_jacobian)
        return z1, z1

    _, zs = jax.lax.scan(step, x0 / s, jnp.arange(n - 1))
    return jnp.concatenate([x0[None, :], zs * s[None, :]])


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


# --- residuals ------------------------------------------------------------------------


def _groups(exps: Sequence[Experiment]):
    """Experiments stacked by (length, hold) for vmap."""
    groups: dict = {}
    for e in exps:
        m = 0 if e.pressure_basis is None else int(e.pressure_basis.shape[1])
        groups.setdefault((e.ts.shape[0], e.zoh, e.closed_syringe, m), []).append(e)
    return [jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *g) for g in groups.values()], [
        g for g in groups.values()]


def n_pressure_offsets(groups) -> int:
    """How many blocked-syringe records (one fitted pressure level each) the groups hold."""
    return sum(int(g.ts.shape[0]) for g in groups if g.closed_syringe)


def n_ramp_coefficients(groups) -> int:
    """How many polynomial pressure-input coefficients (`Experiment.pressure_basis`) the groups hold."""
    return sum(int(g.ts.shape[0]) * int(g.pressure_basis.shape[-1]) for g in groups if g.pressure_basis is not None)


def _weighted_residuals(theta, groups, subs, layout, base, signals, sigma_radius, sigma_current, freeze_jacobian,
                        nuisances=()):
    # θ = [the layout's parameters, then the nuisance parameters `nuisances` names, each kind
    # in group order: "offsets" one pressure level [Pa] per blocked-syringe record, "slopes"
    # one relative slope correction per such record (with "offsets"), "ramp" m corrections [Pa]
    # of the polynomial coefficients per smoothed pressure input]; a kind left out is held
    n_p = layout.size()
    tube = Tube(layout.from_theta(theta[:n_p], base.params), base.geometry)
    ok = layout.feasible(theta[:n_p], base.params)
    n_c = n_pressure_offsets(groups)
    n_off = n_c if "offsets" in nuisances else 0
    n_sl = n_c if "offsets" in nuisances and "slopes" in nuisances else 0
    n_r = n_ramp_coefficients(groups) if "ramp" in nuisances else 0
    extra = theta.shape[0] - n_p  # static
    if extra != n_off + n_sl + n_r:
        raise JaxdeaError(f"theta has {extra} entries beyond the {n_p} parameters; expected {n_off + n_sl + n_r} "
                          f"({n_off} pressure levels, {n_sl} slopes, {n_r} ramp coefficients)")
    offsets = theta[n_p:n_p + n_off] if n_off else None
    slopes = theta[n_p + n_off:n_p + n_off + n_sl] if n_sl else None
    ramp = theta[n_p + n_off + n_sl:] if n_r else None
    out = []
    i0 = j0 = 0
    for g, sub in zip(groups, subs):
        m = int(g.ts.shape[0])
        dP, ds = jnp.zeros(m), jnp.zeros(m)
        if g.closed_syringe and offsets is not None:
            dP = offsets[i0:i0 + m]
            if slopes is not None:
                ds = slopes[i0:i0 + m]
            i0 += m
        dc = None
        if ramp is not None and g.pressure_basis is not None:  # only smoothed inputs have one
            k = int(g.pressure_basis.shape[-1])
            dc = ramp[j0:j0 + m * k].reshape(m, k)
            j0 += m * k
            g = dataclasses.replace(g, pressure=g.pressure + jnp.einsum("rnk,rk->rn", g.pressure_basis, dc))
        R, i = jax.vmap(lambda e, d, s: replay(tube, e, sub, "rodas4", freeze_jacobian, d, s))(g, dP, ds)
        w = 1.0 if g.samples is None else jnp.sqrt(g.samples)
        if "radius" in signals:
            out.append(jnp.where(g.radius_mask, w * (R - g.radius) / sigma_radius, 0.0).ravel())
        if "current" in signals:
            out.append(jnp.where(g.current_mask, w * (i - g.current) / sigma_current, 0.0).ravel())
        if g.closed_syringe and offsets is not None:  # the pressure sensor's information on the law
            out.append(dP / g.level_std)
            if slopes is not None:
                out.append(ds / g.slope_std)
        if dc is not None:  # ... and on the ramp's polynomial
            out.append(jnp.einsum("rjk,rk->rj", g.pressure_info, dc).ravel())
    # outside the cone (W > 0, K1 > 0) the residuals are NaN: the optimisers reject such a step
    return jnp.where(ok, jnp.concatenate(out), jnp.nan)


def _objective(theta, groups, subs, layout, base, signals, sigma_radius, sigma_current, freeze_jacobian, centre,
               prior_sigma, nuisances=()):
    r = _weighted_residuals(theta, groups, subs, layout, base, signals, sigma_radius, sigma_current, freeze_jacobian,
                            nuisances)
    return r if prior_sigma is None else jnp.concatenate([r, (theta[:centre.shape[0]] - centre) / prior_sigma])


# module level, with the records as arguments: a fit of other records of the same shapes
# (another tube measured with the same protocol, a bootstrap) reuses the compilation
_objective_jit = eqx.filter_jit(_objective)


@eqx.filter_jit
def _objective_jacobian_jit(theta, groups, subs, layout, base, signals, sigma_radius, sigma_current, freeze_jacobian,
                            centre, prior_sigma, nuisances=()):
    return jax.jacfwd(_objective)(theta, groups, subs, layout, base, signals, sigma_radius, sigma_current,
                                  freeze_jacobian, centre, prior_sigma, nuisances)


def make_residuals(exps: Sequence[Experiment], layout: Layout, base: Tube, signals: Sequence[str], *,
                   sigma_radius: float = 1e-6, sigma_current: float = 2e-6, max_step: float = 1e-3,
                   freeze_jacobian: bool = False, pressure_offsets: bool = False,
                   pressure_slopes: bool = False, ramp_pressure: bool = False) -> Callable:
    """θ ↦ the weighted residual vector over all experiments (masked samples are 0).
    `freeze_jacobian`: its forward-mode Jacobian through the frozen-Jacobian tangent of
    the integrator (the same residuals; a slightly inexact, several times cheaper
    Jacobian). `pressure_offsets`: θ ends with one pressure level [Pa] per
    blocked-syringe record (`residuals.n_offsets` of them), each with a residual row
    offset / its standard error (the pressure sensor's information on it).
    `pressure_slopes` (with `pressure_offsets`): then one relative correction of the law's
    slope per such record, with the regression's standard error as its row.
    `ramp_pressure`: then, per record with a polynomial pressure input
    (`Experiment.pressure_basis`, the smoothed Θ1 ramp), corrections [Pa] of its
    coefficients (`residuals.n_ramp` in all), with the pressure sensor's information on them
    as rows (`pressure_info`)."""
    if pressure_slopes and not pressure_offsets:
        raise JaxdeaError("pressure_slopes=True needs pressure_offsets=True (θ holds the levels before the slopes)")
    stacked, members = _groups(exps)
    subs = tuple(max(replay_substeps(e.ts, max_step, e.samples is not None) for e in m) for m in members)
    nuisances = _nuisances(pressure_offsets, pressure_slopes, ramp_pressure)

    def residuals(theta, _=None):
        return _weighted_residuals(theta, stacked, subs, layout, base, tuple(signals), sigma_radius, sigma_current,
                                   freeze_jacobian, nuisances)

    # which entries are measured samples (the others are 0 whatever θ): for the bootstrap
    masks = []
    for g in stacked:
        if "radius" in signals:
            masks.append(np.asarray(g.radius_mask, bool).ravel())
        if "current" in signals:
            masks.append(np.asarray(g.current_mask, bool).ravel())
        if g.closed_syringe and pressure_offsets:
            masks.append(np.ones(int(g.ts.shape[0]) * (2 if pressure_slopes else 1), bool))
        if ramp_pressure and g.pressure_basis is not None:
            masks.append(np.ones(int(np.prod(g.pressure_basis.shape[::2])), bool))
    residuals.mask = np.concatenate(masks)
    residuals.groups, residuals.members, residuals.subs, residuals.nuisances = stacked, members, subs, nuisances
    residuals.n_offsets = n_pressure_offsets(stacked) if pressure_offsets else 0
    residuals.n_slopes = residuals.n_offsets if pressure_slopes else 0
    residuals.n_ramp = n_ramp_coefficients(stacked) if ramp_pressure else 0
    return residuals


def _nuisances(pressure_offsets: bool, pressure_slopes: bool, ramp_pressure: bool) -> tuple:
    return (("offsets",) if pressure_offsets else ()) + (("slopes",) if pressure_offsets and pressure_slopes else ()) \
        + (("ramp",) if ramp_pressure else ())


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
    std_log: np.ndarray  # standard errors in the fit coordinates (log: ≈ relative errors; see `scales`)
    correlation: np.ndarray
    singular_values: np.ndarray
    unidentifiable: list[str]
    history: list[float]
    bootstrap: dict | None = None  # fit_stage(bootstrap=K): the refits' scatter against std_log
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
    def relative_std(self) -> np.ndarray:
        """Relative standard errors of the parameters (`std_log` through the coordinates)."""
        return relative_std(self.theta, self.std_log, self.scales)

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
    determined: with K1 pinned within an e-fold of ~0, a full reproduce run reported C3 to
    ~1 %; from the data alone its error is 6.4 % there (and 15–38 % at the truth from the
    Θ1 ramp alone, whose K1 is not determined)."""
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


# a fit has converged when one more Gauss–Newton step would lower the loss (the sum of the
# squared residuals in units of the sensors' noise) by less than this: the estimates are then
# within a tenth of a standard error of the optimum, however many residuals the records hold
STOP_DECREMENT = 1e-2
# a stage whose result only starts the next one (`fit_stage(tolerance="staged")`) stops when the
# step would remove less than this fraction of the noise's loss (the number of data residuals)
STAGED_FRACTION = 1e-3

SENSOR_NOISE = {"radius_noise_m": 1e-6, "current_noise_A": 2e-6}  # the virtual rig's laser and amplifier
# a declared noise of 0 (noise-free records) is fitted with this fraction of the default as its
# weight: the fit then goes to the nanometre, far below any sensor, and the report estimates the
# records' noise from the residual
NOISE_FREE = 1e-3


def white_noise(x) -> float | None:
    """The standard deviation of a signal's white noise from its second differences,
    robustly: $1.4826\\,\\mathrm{MAD}(\\Delta^2 x)/\\sqrt 6$ (the median absolute deviation
    ignores the few differences a step's transient dominates), and at least the rounding
    error $q/\\sqrt{12}$ of its resolution $q$ (the smallest step between samples: a
    quantised signal that varies slowly has mostly zero differences). None for fewer than
    16 samples."""
    x = np.asarray(x, float)
    if x.size < 16:
        return None
    d = np.diff(x, 2)
    steps = np.abs(np.diff(x))
    steps = steps[steps > 0]
    q = float(np.min(steps)) if steps.size else 0.0
    return max(float(1.4826 * np.median(np.abs(d - np.median(d))) / math.sqrt(6.0)), q / math.sqrt(12.0))


_NOISE_COLUMN = {"radius_noise_m": "radius_m", "current_noise_A": "current_A"}


def sensor_noise(records: Sequence[Record], radius: float | None = None, current: float | None = None, *,
                 explain: bool = False):
    """The weights' σ of the radius and the current [m, A]: the values given, else the
    records' `radius_noise_m` / `current_noise_A` metadata (the largest where they differ),
    else the records' own white noise (`white_noise`, the largest over the records), else
    `SENSOR_NOISE`. A noise of 0, declared or estimated, becomes `NOISE_FREE` times the
    default: the fit then goes to the nanometre. With `explain`, also where each came
    from: `{"radius": ..., "current": ...}`, each "given", "metadata", "records" or "rig"."""
    out, source = [], {}
    for key, given in (("radius_noise_m", radius), ("current_noise_A", current)):
        where = "given"
        if given is None:
            declared = []
            for r in records:
                if key in r.metadata:
                    try:
                        declared.append(float(r.metadata[key]))
                    except ValueError:
                        raise RecordError(f"{r.path or 'record'}: metadata {key}: {r.metadata[key]!r} is not a "
                                          "number (give the noise's standard deviation in SI units)") from None
            estimated = [w for r in records if r.has(_NOISE_COLUMN[key])
                         for w in [white_noise(r.columns[_NOISE_COLUMN[key]])] if w is not None]
            if declared:
                given, where = max(declared), "metadata"
            elif estimated:
                given, where = max(estimated), "records"
            else:
                given, where = SENSOR_NOISE[key], "rig"
        if not (np.isfinite(given) and given >= 0):
            raise JaxdeaError(f"{key} = {given}: a noise level must be finite and ≥ 0")
        out.append(max(given, NOISE_FREE * SENSOR_NOISE[key]) if where == "records"
                   else given if given > 0 else NOISE_FREE * SENSOR_NOISE[key])
        source[key.split("_")[0]] = where
    return (out[0], out[1], source) if explain else (out[0], out[1])


def guess_campaign(record: Record) -> str:
    """The campaign of a record without `campaign` metadata, read from its signals:
    `"theta1-ramp"` for a pressure that rises over the record at u = 0, `"theta2-step"`
    for a voltage that switches on, `""` when neither (nothing of the staged fit)."""
    u, P = np.abs(np.asarray(record.voltage, float)), np.asarray(record.pressure, float)
    if u.max() > VOLTAGE_ON:
        return "theta2-step" if u[0] <= VOLTAGE_ON else ""
    span = P.max() - P.min()
    rising = span > RAMP_SPAN and P[-len(P) // 10:].mean() - P[:len(P) // 10].mean() > span / 2
    return "theta1-ramp" if rising else ""


VOLTAGE_ON = 1.0  # [V]: above this the amplifier is on
RAMP_SPAN = 5.0 * MMHG  # [Pa]: a Θ1 ramp sweeps at least this much pressure


def with_campaigns(records: Sequence[Record], progress: Callable[[str], None] | None = None) -> list[Record]:
    """`records` with each missing `campaign` filled in by `guess_campaign` (the records
    themselves are not changed); says what it guessed through `progress`."""
    out = []
    for r in records:
        if r.metadata.get("campaign"):
            out.append(r)
            continue
        guess = guess_campaign(r)
        if progress:
            what = {"theta1-ramp": "a Θ1 pressure ramp at u = 0", "theta2-step": "a Θ2 voltage step",
                    "": "neither a pressure ramp at u = 0 nor a voltage step: not fitted"}[guess]
            progress(f"{r.path or 'a record'}: no campaign metadata; read as {what}")
        out.append(dataclasses.replace(r, metadata={**r.metadata, "campaign": guess}) if guess else r)
    return out


# --- the fits ---------------------------------------------------------------------------


def _records_for_stage(stage: str, records: Sequence[Record]) -> list[Record]:
    records = with_campaigns(records)
    campaigns = [r.metadata.get("campaign", "") for r in records]
    if stage == "theta1":
        chosen = [r for r, c in zip(records, campaigns) if c.startswith("theta1")]
        what = "a Θ1 record (campaign: theta1..., a slow pressure ramp at u = 0)"
    elif stage in ("theta2", "rho"):
        chosen = [r for r, c in zip(records, campaigns) if c.startswith("theta2")]
        what = "a Θ2 record (campaign: theta2-step, a voltage step)"
    else:
        chosen = [r for r, c in zip(records, campaigns) if c.startswith(("theta1", "theta2"))]
        what = "Θ1 or Θ2 records"
    if not chosen:
        got = ", ".join(f"{r.path or 'a record'} ({c or 'neither a ramp at u = 0 nor a voltage step'})"
                        for r, c in zip(records, campaigns))
        raise RecordError(f"stage {stage} needs {what}; got {got}")
    if stage == "rho":
        missing = [r.path or r.metadata.get("condition", "?") for r in chosen if not r.has("current_A")]
        if missing:
            raise RecordError(f"stage rho fits the current, but {', '.join(missing)} has no current_A column")
    if stage in ("theta2", "rho"):
        for r in chosen:
            if not np.any(np.abs(r.voltage) > 0):
                raise RecordError(f"stage {stage} needs a voltage step, but {r.path or 'a record'} has u = 0 "
                                  "throughout")
    return chosen


_STATIC_NAMES = ("K1", "C1", "C2", "C3")


@eqx.filter_jit
def _static_basis(start: Tube, r):
    """At each r: ∂P/∂(K1, C1, C2, C3) of the static pressure (exact: P is linear in them)
    and ∂P/∂r, at `start`'s values."""
    q0 = jnp.stack([jnp.asarray(getattr(start.params, nm), jnp.float64) for nm in _STATIC_NAMES])

    def pressure(q, r):
        params = eqx.tree_at(lambda p: [getattr(p, nm) for nm in _STATIC_NAMES], start.params, list(q))
        tube = Tube(params, start.geometry)
        return jax.grad(tube.elastic_energy)(r) / tube.surface(r)

    basis = jax.vmap(jax.jacfwd(pressure), in_axes=(None, 0))(q0, r)
    stiffness = jax.vmap(jax.grad(pressure, argnums=1), in_axes=(None, 0))(q0, r)
    return basis, stiffness


def creep_lag_force(radius, ts, params: TubeParams) -> np.ndarray:
    """The force the dashpots carry when the tube follows `radius` [m] at `ts`: η0 ṙ plus
    each branch's k_j d_j, with ḋ_j = ṙ − (k_j/η_j) d_j from rest, integrated exactly for
    ṙ held over each sample interval. ṙ comes from the radius smoothed over about 50 ms
    (Savitzky–Golay), so a sensor's noise does not enter as a force."""
    import scipy.signal

    t, R = np.asarray(ts, float), np.asarray(radius, float)
    dt = np.diff(t)
    n = int(round(0.05 / float(np.median(dt)))) | 1
    if 5 <= n < R.size:
        R = scipy.signal.savgol_filter(R, n, 2, mode="interp")
    rdot = np.gradient(R, t)
    force = float(params.eta0) * rdot
    for k, eta in zip(np.asarray(params.k, float), np.asarray(params.eta, float)):
        tau = eta / k
        a = np.exp(-dt / tau)
        gain = tau * (1 - a) * rdot[:-1]
        d = np.zeros_like(R)
        for j in range(dt.size):  # d_{j+1} = a_j d_j + τ(1 − a_j) ṙ_j
            d[j + 1] = a[j] * d[j] + gain[j]
        force += k * d
    return force


def static_start(exps: Sequence[Experiment], start: Tube, *, sigma_radius: float = 1e-6,
                 creep_lag: bool = True) -> TubeParams | None:
    """The Yeoh constants from the force balance of slow ramps at u = 0.

    At rest the pressure that holds radius R is $P = \\partial_r H_{mr}(r) / S(r)$
    (`prestretch_pressure`), and $H_{mr} = K_1 l^2 + V_{ol}(C_1 I + C_2 I^2 + C_3 I^3)$ is
    linear in $(K_1, C_1, C_2, C_3)$: so is $P$. On a ramp the dashpots carry a force too,
    which lags behind the static balance (`creep_lag_force` of `start`'s creep). With
    `creep_lag`, that force enters with one unknown scale $s$: its shape is set by
    `start`'s time constants, its size is fitted. One weighted linear least-squares solve
    over the records' samples — each pressure residual divided by the local stiffness
    $\\partial P/\\partial R$ of `start` and by `sigma_radius`, so that it reads as a radius
    error in sensor units — gives $C_1, C_2, C_3$ (and $s$), with no simulation and no
    iteration. $K_1$ is held at `start`'s value: its spring carries a small part of the
    load, which the Yeoh constants take up. This is a start for the dynamic fit, not its
    result. The basis is the derivative of `Tube.elastic_energy` in the constants.

    Returns the parameters with the fitted Yeoh constants and, with `creep_lag`, every
    stiffness and viscosity of the creep scaled by $s$ (its time constants kept; a fitted
    $s \\le 0$, records at rest, is dropped and the balance solved alone); None when the
    solution leaves the cone where W > 0 (then the dynamic fit starts from `start`)."""
    K1 = float(start.params.K1)
    rows, rhs = [], []
    for e in exps:
        r = jnp.asarray(e.radius) - start.geometry.r0
        basis, stiffness = _static_basis(start, r)
        w = np.where(np.asarray(e.radius_mask), 1.0, 0.0) / (sigma_radius * np.abs(np.asarray(stiffness)))
        if e.samples is not None:
            w = w * np.sqrt(np.asarray(e.samples))
        cols = [np.asarray(basis)[:, 1:]]
        if creep_lag:
            area = np.asarray(jax.vmap(start.surface)(r))
            cols.append((creep_lag_force(e.radius, e.ts, start.params) / area)[:, None])
        rows.append(np.concatenate(cols, axis=1) * w[:, None])
        rhs.append((np.asarray(e.pressure) - np.asarray(basis)[:, 0] * K1) * w)
    A, b = np.concatenate(rows), np.concatenate(rhs)
    if not (np.all(np.isfinite(A)) and np.all(np.isfinite(b))):
        return None
    col = np.linalg.norm(A, axis=0)
    col = np.where(col > 0, col, 1.0)
    sol = np.linalg.lstsq(A / col, b, rcond=None)[0] / col
    scale = float(sol[3]) if creep_lag else 1.0
    if not scale > 0:  # no lag in these records (points at rest): the balance alone
        sol, scale = np.linalg.lstsq(A[:, :3] / col[:3], b, rcond=None)[0] / col[:3], 1.0
    C1, C2, C3 = (float(v) for v in sol[:3])
    if not (C3 > 0 and C2 < 0 and C1 > C2 * C2 / (4 * C3)):
        return None
    p = start.params
    return eqx.tree_at(lambda p: [p.C1, p.C2, p.C3, p.eta0, p.k, p.eta], p,
                       [jnp.asarray(v, jnp.float64) for v in (C1, C2, C3)]
                       + [scale * jnp.asarray(p.eta0), scale * jnp.asarray(p.k), scale * jnp.asarray(p.eta)])


def fit_stage(stage: str, records: Sequence[Record], start: Tube, *, optimizer: str = "lm", max_steps: int = 60,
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
    - `optimizer`: `"lm"` (MINPACK's Levenberg–Marquardt), `"trf"`, `"lm-jax"` (jaxdea's
      Levenberg–Marquardt, which retries refused steps with more damping) or `"optax"`
      (Adam, then L-BFGS).
    - `max_steps`: the optimizer's budget of Jacobians.
    - `sigma_radius`, `sigma_current`: the sensors' noise; the residuals are weighted by
      them and the standard errors are in their units.
    - `max_step`: the replay's largest integrator step [s].
    - `rtol`: the optimizer's relative tolerance on the loss.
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
    - `jacobian`: `"exact"` (forward mode through the discrete replay) or `"frozen"`
      (through the integrator's frozen-Jacobian tangent: the same residuals, no second
      derivatives of the model, cheaper to compile and to run).
    - `coordinates`: how K1 and the Yeoh constants are fitted. `"log"`: log K1, log Cα,
      log Cβ, log Cγ (W > 0 by construction). `"linear"`: multiples of Table 1's values,
      every step out of the cone Cα, Cβ, Cγ > 0, K1 > 0 refused. `"auto"`: Θ1 in log
      coordinates for a third of `max_steps`, then linear (or linear from the static
      start, below); the joint refinement in log coordinates, then a linear polish for a
      third of `max_steps`; the other stages in log coordinates. `optimizer="optax"`
      always runs in log coordinates (a gradient method cannot step around a refused
      point).
    - `pressure_offsets`: fit each blocked-syringe record's pressure level as a nuisance
      parameter, with the pressure sensor's information on it (σ/√N of its samples) as a
      data row, so the standard errors include it (`FitResult.pressure_offsets`).
    - `pressure_slopes`: with `pressure_offsets`, the gas law's slope too, one relative
      correction per record, with the regression's standard error as its data row.
    - `ramp_pressure`: a record replayed with a smoothed (polynomial) pressure — the Θ1
      ramp — gets corrections of the polynomial's coefficients fitted, with the pressure
      sensor's information on them as data rows (errors in variables).
    - `syringe`: how blocked-syringe records are replayed. `"closed"`: the fitted gas law
      closed on the simulated radius, the rig's own system. `"input"`: the law evaluated
      at the measured radius drives the replay, whose loss landscape is easier from a far
      start; the laser's noise then enters the replay as an input, so the standard errors
      are smaller than the estimates' scatter, and those of a closed replay (the joint
      refinement's) are the ones to quote. `"auto"`: closed in the joint refinement, input
      in the other stages.
    - `static`: Θ1 on ramps at u = 0 first solves the static force balance for the Yeoh
      constants (`static_start`, one linear least-squares solve) and starts there when
      that lowers the loss; under `coordinates="auto"` the fit then runs in linear
      coordinates, with `optimizer="lm"` served by `"lm-jax"`.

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
    """
    if stage not in STAGES:
        raise JaxdeaError(f"unknown stage {stage!r}; choose from {', '.join(STAGES)}")
    if jacobian not in ("exact", "frozen"):
        raise JaxdeaError(f"unknown jacobian {jacobian!r}; choose 'exact' or 'frozen'")
    if not (isinstance(bootstrap, int) and (bootstrap == 0 or bootstrap >= 2)):
        raise JaxdeaError(f"bootstrap = {bootstrap!r}: give 0 (none) or at least 2 refits (a scatter needs two)")
    unknown = [f for f in fixed if f not in STAGE_PARAMS["joint"]]
    if unknown:  # names of other stages are ignored here (`identify` passes one list to every stage)
        raise JaxdeaError(f"fixed={unknown}: not parameter names; choose from {', '.join(STAGE_PARAMS['joint'])}")
    names = tuple(nm for nm in STAGE_PARAMS[stage] if nm not in fixed)
    if not names:
        raise JaxdeaError(f"stage {stage}: every parameter is fixed, nothing to fit")
    chosen = _records_for_stage(stage, records)
    if elastic not in ("auto", "held"):
        raise JaxdeaError(f"elastic={elastic!r}: choose 'auto' or 'held'")
    if stage == "theta2" and elastic == "auto" and not any(r.metadata.get("syringe") == "blocked" for r in chosen):
        # at a prescribed pressure the steps' radius at rest is a point of the static curve,
        # which no pressure level of the fit can take up: the Yeoh constants are fitted too
        names = tuple(nm for nm in ("Ca", "Cb", "Cg") if nm not in fixed) + names
    signals = STAGE_SIGNALS[stage]
    if stage == "joint":
        signals = ("radius", "current") if all(r.has("current_A") for r in chosen) else ("radius",)
    if syringe not in ("auto", "closed", "input"):
        raise JaxdeaError(f"syringe={syringe!r}: choose 'auto', 'closed' or 'input'")
    closed = syringe == "closed" or (syringe == "auto" and stage == "joint")
    exps = [experiment_from_record(r, pressure="auto" if closed or r.metadata.get("syringe") != "blocked"
                                   else "syringe") for r in chosen]
    if stage == "rho":  # only the current window is fitted: replay up to its end, not the whole record
        exps = [_truncate(e, int(np.flatnonzero(np.asarray(e.current_mask))[-1]) + 2) if np.any(np.asarray(e.current_mask))
                else e for e in exps]
    if coordinates not in ("auto", "linear", "log"):
        raise JaxdeaError(f"coordinates={coordinates!r}: choose 'log', 'linear' or 'auto'")
    if coordinates == "linear" and optimizer == "optax":
        raise JaxdeaError("coordinates='linear' refuses steps out of the Yeoh cone, which a gradient optimiser "
                          "cannot step around; use coordinates='log' with optimizer='optax'")
    guess = None  # the static force balance's Yeoh constants, solved once for the whole stage
    if static and stage == "theta1" and set(STAGE_PARAMS["theta1"]) <= set(names) \
            and all(not np.any(np.asarray(e.voltage)) for e in exps):
        guess = static_start(exps, start, sigma_radius=sigma_radius)
        if guess is not None:  # the dynamic fit holds the creep at the ramp's lag
            creep_scale = float(guess.eta0) / float(start.params.eta0)
            start = Tube(eqx.tree_at(lambda p: [p.eta0, p.k, p.eta], start.params,
                                     [guess.eta0, guess.k, guess.eta]), start.geometry)
    if coordinates == "auto" and optimizer != "optax" and guess is not None:
        # the static balance brings the start close: linear steps from there. The stage's
        # optimum often lies on the cone's boundary (Cγ → 0: the Yeoh constants take up
        # the ramp's creep lag with the creep held), where log coordinates crawl towards
        # log Cγ = -∞ and MINPACK cannot step around the refused points: jaxdea's LM can
        coordinates = "linear"
        optimizer = "lm-jax" if optimizer == "lm" else optimizer
    if coordinates == "auto":
        two_phase = (optimizer != "optax" and stage in ("theta1", "joint")
                     and any(nm in names for nm in ("Ca", "Cb", "Cg")))
        if not two_phase:
            coordinates = "log"
        else:  # theta1: a third of the steps in log, the rest linear; joint: all in log, a third more linear
            common = dict(optimizer=optimizer, sigma_radius=sigma_radius, sigma_current=sigma_current,
                          max_step=max_step, rtol=rtol, progress=progress, prior_sigma=prior_sigma,
                          prior=prior or start, fixed=fixed, jacobian=jacobian, pressure_offsets=pressure_offsets,
                          pressure_slopes=pressure_slopes, ramp_pressure=ramp_pressure, syringe=syringe,
                          tolerance=tolerance)
            short = max(3, max_steps // 3)
            log_steps, lin_steps = (short, max_steps) if stage == "theta1" else (max_steps, short)
            first = fit_stage(stage, records, start, max_steps=log_steps, coordinates="log", **common)
            fit = fit_stage(stage, records, Tube(first.params, start.geometry), max_steps=lin_steps,
                            coordinates="linear", bootstrap=bootstrap, seed=seed, **common)
            return dataclasses.replace(fit, iterations=first.iterations + fit.iterations,
                                       seconds=first.seconds + fit.seconds, history=first.history + fit.history[1:])
    layout = Layout(names, start.n_branches, coordinates)
    # the compiled residual and Jacobian are always the log layout's; a linear fit goes
    # through them by the chain rule (`_via_log_coordinates`), so the two phases of
    # `coordinates="auto"` share one compilation
    core = dataclasses.replace(layout, coordinates="log")
    res = make_residuals(exps, core, start, signals, sigma_radius=sigma_radius, sigma_current=sigma_current,
                         max_step=max_step, pressure_offsets=pressure_offsets,
                         pressure_slopes=pressure_offsets and pressure_slopes, ramp_pressure=ramp_pressure)
    data_mask = res.mask
    n_p, n_off, n_sl, n_rp = layout.size(), res.n_offsets, res.n_slopes, res.n_ramp
    names = [r.path or r.metadata.get("condition", "record") for r in chosen]

    def name_of(e):
        return names[next(k for k, e2 in enumerate(exps) if e2 is e)]

    members = [e for g in res.members if g[0].closed_syringe for e in g] if n_off else []
    rec_names = [name_of(e) for e in members]
    ramps = [e for g in res.members if g[0].pressure_basis is not None for e in g] if n_rp else []
    off_labels = ([f"pressure_offset:{nm}" for nm in rec_names] + [f"pressure_slope:{nm}" for nm in rec_names[:n_sl]]
                  + [f"ramp_pressure:{name_of(e)}:c{j}" for e in ramps for j in range(int(e.pressure_basis.shape[1]))])
    labels = layout.labels + off_labels
    n_x = n_off + n_sl + n_rp
    scales = np.concatenate([layout.scales(), np.ones(n_x)])
    theta0 = jnp.concatenate([layout.to_theta(start.params), jnp.zeros(n_x)])
    prior_params = (prior or start).params
    if np.shape(prior_params.k) != np.shape(start.params.k):  # a prior of another order: its creep from the start
        prior_params = _with_branches(prior_params, start.params.k, start.params.eta)
    centre = layout.to_theta(prior_params)
    # one compilation of the objective and one of its Jacobian per stage and record shapes,
    # shared by the optimiser, the covariance and the bootstrap (and by later fits of
    # records of the same shapes, in either coordinates)
    fixed_args = (res.groups, res.subs, core, start, tuple(signals), sigma_radius, sigma_current)
    centre_core = core.to_theta(prior_params)

    def res_jit(theta, _=None):
        return _objective_jit(theta, *fixed_args, False, centre_core, prior_sigma, res.nuisances)

    def jac_jit(theta, _=None):
        return _objective_jacobian_jit(theta, *fixed_args, jacobian == "frozen", centre_core, prior_sigma,
                                       res.nuisances)

    if layout.coordinates != "log":
        res_jit, jac_jit = _via_log_coordinates(layout, res_jit, jac_jit, centre, prior_sigma, data_mask.size)

    t0 = time.perf_counter()
    history = [float(jnp.sum(res_jit(theta0) ** 2))]
    if not np.isfinite(history[0]):
        raise FitError(f"stage {stage}: the start gives a non-finite loss (beyond pull-in on some record?)")
    if guess is not None:
        theta_s = jnp.concatenate([layout.to_theta(guess), jnp.zeros(n_x)])
        loss_s = float(jnp.sum(res_jit(theta_s) ** 2))
        if progress:
            progress(f"{stage}: the force balance with the creep's lag gives C1 {float(guess.C1):.4g}, "
                     f"C2 {float(guess.C2):.4g}, C3 {float(guess.C3):.4g} and the creep scaled by "
                     f"{creep_scale:.3g}: loss {loss_s:.4g}"
                     + ("" if loss_s < history[0] else " (no better than the start: not used)"))
        if loss_s < history[0]:
            theta0, history = theta_s, [loss_s]
    if progress:
        progress(f"{stage}: {n_p} parameters" + (f" and {n_off} pressure level(s)" if n_off else "")
                 + (" and slope(s)" if n_sl else "") + (f", {n_rp} ramp pressure coefficient(s)" if n_rp else "")
                 + f", {len(exps)} record(s), start loss {history[0]:.4g}")
    if tolerance == "staged":
        tol = STAGED_FRACTION * float(np.sum(data_mask))
    elif isinstance(tolerance, str) or not tolerance > 0:
        raise JaxdeaError(f"tolerance={tolerance!r}: give a positive decrement, or 'staged'")
    else:
        tol = float(tolerance)
    if optimizer in ("lm", "trf"):
        theta, iters, reason = _scipy_lsq(res_jit, jac_jit, theta0, optimizer, max_steps, history, progress, stage,
                                          tol)
    elif optimizer == "lm-jax":
        theta, iters, reason = _lm(res_jit, jac_jit, theta0, max_steps, rtol, history, progress, stage, tol)
    elif optimizer == "optax":
        theta, iters = _optax(res_jit, theta0, max_steps, learning_rate, history, progress, stage)
        reason = f"ran its {max_steps} steps"
    else:
        raise JaxdeaError(f"unknown optimizer {optimizer!r}; choose 'lm', 'trf', 'lm-jax' or 'optax'")
    r_opt, J_opt = np.asarray(res_jit(theta)), np.asarray(jac_jit(theta))
    loss = float(r_opt @ r_opt)
    decrement = gauss_newton_decrement(J_opt, r_opt)
    params = layout.from_theta(theta[:n_p], start.params)
    # on the W > 0 cone's face Cγ = 0, where the stage's optimum may lie
    at_boundary = "Cg" in layout.names and \
        float(yeoh_to_abc(params.C1, params.C2, params.C3)[2]) < 1e-4 * float(params.C1)
    if tolerance == "staged":  # a looser stop and, through `identify`, a third of the budget, on purpose
        reason = (reason.replace("(raise max_steps)", "(a stage's budget: it only starts the next)")
                  .replace(f"(below {tol:.3g})", f"(below {tol:.3g}, a thousandth of the noise's loss: close "
                           "enough for the next stage)"))
    if progress:
        progress(f"{stage}: stopped: {reason}")
    if progress and decrement > max(1.0, tol) and tolerance != "staged":
        if at_boundary:
            progress(f"{stage}: stopped on the boundary of W > 0 (Cγ = C1 - C2²/(4 C3) ≈ 0), where the unconstrained "
                     f"Gauss–Newton step ({decrement:.3g} in loss) leaves the cone: the records ask for a softer "
                     "large-strain response than a Yeoh solid with W > 0 (with the creep held, often the ramp's "
                     "creep lag: fit it jointly)")
        else:
            progress(f"{stage}: stopped {decrement:.3g} in loss short of its optimum (the Gauss–Newton decrement): "
                     f"the estimates may be a standard error or more from it; raise max_steps")
    std, corr, sv, bad, _ = uncertainty(lambda _: r_opt, theta, labels, jacobian=lambda _: J_opt,
                                        data_rows=data_mask.size, scales=scales)
    bad = [b for b in bad if b not in off_labels]
    boot = (_bootstrap(res_jit, jac_jit, data_mask, theta, labels, std, bootstrap, seed, optimizer, max_steps,
                       progress, stage) if bootstrap else None)
    th = np.asarray(theta)
    if boot:  # the parameters' refits (the pressure levels' scatter stays in std_log)
        boot["theta"] = [t[:n_p] for t in boot["theta"]]
    offsets = {nm: {"offset_Pa": float(th[n_p + k]), "std_Pa": float(std[n_p + k]),
                    **({"slope": float(th[n_p + n_off + k]), "slope_std": float(std[n_p + n_off + k])}
                       if k < n_sl else {})}
               for k, nm in enumerate(rec_names)}
    j0 = n_p + n_off + n_sl
    for e in ramps:  # the ramp's polynomial input, corrected
        m = int(e.pressure_basis.shape[1])
        corr_pa = np.asarray(e.pressure_basis) @ th[j0:j0 + m]
        offsets[name_of(e)] = {"ramp_coefficients_Pa": th[j0:j0 + m].tolist(), "ramp_std_Pa": std[j0:j0 + m].tolist(),
                               "ramp_correction_rms_Pa": float(np.sqrt(np.mean(corr_pa ** 2)))}
        j0 += m
    return FitResult(stage, params, layout.labels, th[:n_p], loss, int(r_opt.size), iters,
                     time.perf_counter() - t0, std[:n_p], corr[:n_p, :n_p], sv, bad, history, boot, layout.scales(),
                     offsets or None, decrement, reason)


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


def _bootstrap(res, jac, data_mask, theta, labels, std, n, seed, optimizer, max_steps, progress, stage):
    """Parametric bootstrap with the compiled residual: the synthetic record k has the
    weighted residual r(θ) − m·(r(θ̂) + ε_k) (m: the measured samples; the model's own
    output at θ̂ plus unit noise), so no recompilation per data set."""
    import scipy.optimize

    rng = np.random.default_rng(seed)
    r_hat = np.asarray(res(theta))
    m = np.zeros(r_hat.shape, bool)
    m[: data_mask.size] = data_mask  # the prior's rows (after the data) get no noise
    method = optimizer if optimizer in ("lm", "trf") else "lm"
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


def _scipy_lsq(res, jac, theta0, method, max_steps, history, progress, stage, tol=None):
    """MINPACK's Levenberg–Marquardt (`method="lm"`) or scipy's trust-region reflective
    (`"trf"`), fed the exact Jacobian by forward mode through the replay, variables
    scaled by the Jacobian's columns (optimistix's LM is not used: see `_lm`)."""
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

    Why not optimistix's `LevenbergMarquardt`: on the Θ1 problem (Jacobian singular
    values spread over six decades) its first Gauss–Newton step jumps by ~100 in log
    space, and its trust region then needs many rejected steps, each with a new
    Jacobian, to recover; this loop's damping keeps the steps short from the start.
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


DEAD_BRANCH = 1e-6  # a creep branch stiffer than this fraction of the stiffest one is live


def _live_branches(params: TubeParams) -> np.ndarray:
    k = np.asarray(params.k, float)
    return k > DEAD_BRANCH * float(np.max(k))


def _criterion(loss: float, n: int, k: int, criterion: str) -> float:
    rss = max(loss, 1e-300)
    return n * math.log(rss / n) + (2 * k if criterion == "aic" else k * math.log(n))


def joint_starts(theta2: OrderResult, tube: Tube) -> dict:
    """The joint order loop's start: Θ2's fit of its smallest order with `tube`'s
    resistivities (the ρ stage's), as `fit_creep_order(stage="joint", starts=)` takes it."""
    n0 = min(theta2.fits)
    return {n0: Tube(dataclasses.replace(theta2.fits[n0].params, rho_s=tube.params.rho_s, rho_p=tube.params.rho_p),
                     tube.geometry)}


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


def information_criteria(fit: FitResult) -> dict:
    return {c: _criterion(fit.loss, fit.n_residuals, len(fit.labels), c) for c in ("aic", "bic")}


def validation_rmse(tube: Tube, records: Sequence[Record], *, max_step: float = 1e-3) -> list[dict]:
    """RMSE of radius and current per record (the paper's Table 2)."""
    out = []
    for rec in records:
        e = experiment_from_record(rec, fit_rate=None)
        R, i = eqx.filter_jit(replay)(tube, e, replay_substeps(e.ts, max_step))
        row = {"record": rec.metadata.get("condition") or rec.path or "record", "rmse_radius_m": float(jnp.sqrt(jnp.mean((R - e.radius) ** 2)))}
        if rec.has("current_A"):
            row["rmse_current_A"] = float(jnp.sqrt(jnp.mean((i - e.current) ** 2)))
        out.append(row)
    return out


# --- the staged workflow and its report ---------------------------------------------------


AUTO_ORDERS = (2, 3, 4)  # `identify(orders="auto")`: from Table 1's two time scales up


def identify(records: Sequence[Record], *, stages: Sequence[str] = ("theta1", "theta2", "rho", "joint"),
             start: Tube | None = None, optimizer: str = "lm", max_steps: int = 60,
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


def plot_fit(tube: Tube, record: Record, path: str, *, overwrite: bool = False) -> None:
    """Measured against simulated radius (and current) of one record (cf. Figs. 5b, 6b, 7, 9)."""
    from ._misc import check_overwrite, save_figure
    from ._plot import _plt

    check_overwrite(path, overwrite)
    e = experiment_from_record(record, fit_rate=None)
    R, i = eqx.filter_jit(replay)(tube, e, replay_substeps(e.ts))
    plt = _plt()
    rows = 2 if record.has("current_A") else 1
    fig, axes = plt.subplots(rows, 1, figsize=(7, 2.6 * rows), sharex=True, squeeze=False)
    ax = axes[0, 0]
    ax.plot(record.time, record.radius * 100, ".", ms=1.5, alpha=0.5, label="measured")
    ax.plot(record.time, np.asarray(R) * 100, "k-", lw=1, label="identified model")
    ax.set_ylabel("radius R [cm]")
    ax.legend(loc="best")
    ax.set_title(record.metadata.get("condition", record.path or "record"))
    if rows == 2:
        axes[1, 0].plot(record.time, record.current * 1e3, ".", ms=1.5, alpha=0.5)
        axes[1, 0].plot(record.time, np.asarray(i) * 1e3, "k-", lw=1)
        axes[1, 0].set_ylabel("current i [mA]")
    axes[-1, 0].set_xlabel("time t [s]")
    for a in axes[:, 0]:
        a.grid(alpha=0.3)
    fig.tight_layout()
    save_figure(fig, path, overwrite=overwrite, dpi=120)
