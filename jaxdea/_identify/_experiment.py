"""Records made ready to replay: `Experiment`, the syringe's pressure (gas law, smoothing), block
means and the settled samples."""

from __future__ import annotations

import dataclasses
import functools
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._errors import JaxdeaError, RecordError
from .._model import Tube
from .._records import Record
from ..constants import P_ATM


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
    from .._inputs import PiecewiseLinear, SmoothKnots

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


def _truncate(e: Experiment, n: int) -> Experiment:
    """The first `n` samples of an experiment."""
    n = min(n, e.ts.shape[0])
    cut = {f: getattr(e, f)[:n] for f in ("ts", "pressure", "voltage", "radius", "current", "radius_mask",
                                          "current_mask")}
    for f in ("pressure_basis", "samples"):
        if getattr(e, f) is not None:
            cut[f] = getattr(e, f)[:n]
    return dataclasses.replace(e, **cut)
