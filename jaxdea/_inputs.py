"""Input signals $P(t)$ and $u(t)$ that work inside jit, vmap and grad.

Each input is an `equinox.Module` with `__call__(t)` and `breakpoints()`, the times
where its derivative jumps; the simulator makes the integrator stop there instead of
stepping across a kink. Inputs add: `Constant(1.0) + Ramp(...)` is a `Sum`.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._errors import ParameterError
from ._misc import is_traced


def _concrete(x):
    """`x` as a NumPy array, or None when it is traced."""
    return None if is_traced(x) else np.asarray(x)


def _scalar(x):
    """A float64 scalar: a NumPy one when `x` is concrete (no device transfer per
    input built), else the traced value."""
    return jnp.asarray(x, jnp.float64) if is_traced(x) else np.asarray(x, np.float64)


class AbstractInput(eqx.Module):
    """A scalar signal of time."""

    def __call__(self, t) -> Float[Array, ""]:
        raise NotImplementedError

    def breakpoints(self) -> Float[Array, " k"]:
        return jnp.zeros((0,))

    def jumps(self) -> Float[Array, " k"]:
        """Times where the signal itself jumps (a zero-order hold); the integrator
        evaluates on either side of them."""
        return jnp.zeros((0,))

    def __add__(self, other: AbstractInput) -> Sum:
        return Sum((self, other))


class Constant(AbstractInput):
    """$v(t) = $ `value`."""

    value: Float[Array, ""]

    def __init__(self, value):
        self.value = _scalar(value)

    def __call__(self, t):
        return self.value + 0.0 * t


class Ramp(AbstractInput):
    """Linear from `start` at `t_start` to `end` at `t_end`, constant outside."""

    t_start: Float[Array, ""]
    t_end: Float[Array, ""]
    start: Float[Array, ""]
    end: Float[Array, ""]

    def __init__(self, t_start, t_end, start, end):
        self.t_start = _scalar(t_start)
        self.t_end = _scalar(t_end)
        self.start = _scalar(start)
        self.end = _scalar(end)

    def __check_init__(self):
        t0, t1 = _concrete(self.t_start), _concrete(self.t_end)
        if t0 is not None and t1 is not None and not t1 > t0:
            raise ParameterError(f"a ramp must end after it starts: t_start={t0} s, t_end={t1} s")

    def __call__(self, t):
        frac = jnp.clip((t - self.t_start) / (self.t_end - self.t_start), 0.0, 1.0)
        return self.start + (self.end - self.start) * frac

    def breakpoints(self):
        return jnp.stack([self.t_start, self.t_end])


def rate_limited_step(amplitude, t_on=0.0, rise=20e-3, base=0.0) -> Ramp:
    """A step from `base` to `amplitude` at `t_on`, rate-limited to rise in `rise` seconds
    (the paper's 20 ms voltage "step")."""
    if isinstance(rise, (int, float)) and rise <= 0:
        raise ParameterError(f"rise time {rise} s must be > 0")
    return Ramp(t_on, t_on + rise, base, amplitude)


class PiecewiseLinear(AbstractInput):
    """Linear interpolation of samples `(times, values)`, held constant outside.
    Replays a record's measured pressure or voltage."""

    times: Float[Array, " k"]
    values: Float[Array, " k"]

    def __init__(self, times, values):
        times = jnp.asarray(times, jnp.float64)
        values = jnp.asarray(values, jnp.float64)
        self.times, self.values = times, values

    def __check_init__(self):
        if self.times.shape != self.values.shape or self.times.ndim != 1 or self.times.shape[0] < 1:
            raise ParameterError(
                f"PiecewiseLinear needs 1-d times and values of one length, got shapes "
                f"{self.times.shape} and {self.values.shape}"
            )
        t, v = _concrete(self.times), _concrete(self.values)
        if t is None or v is None:
            return
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(v))):
            bad = int(np.flatnonzero(~(np.isfinite(t) & np.isfinite(v)))[0])
            raise ParameterError(f"PiecewiseLinear sample {bad} is not finite (t={t[bad]}, value={v[bad]})")
        if np.any(np.diff(t) <= 0):
            bad = int(np.flatnonzero(np.diff(t) <= 0)[0]) + 1
            raise ParameterError(f"PiecewiseLinear times must increase strictly; sample {bad} "
                                 f"(t={t[bad]}) does not follow {t[bad - 1]}")

    def __call__(self, t):
        return jnp.interp(t, self.times, self.values)

    def breakpoints(self):
        return self.times


class SmoothKnots(PiecewiseLinear):
    """Through knots `(times, values)` with a smoothstep $3w^2 - 2w^3$ from each knot to
    the next ($w$ the fraction of the interval), held constant outside: continuously
    differentiable, and between two knots it stays between their values, so bounds on
    the knots bound the signal. A designed experiment's pressure and voltage."""

    def __call__(self, t):
        k = self.times.shape[0]
        if k == 1:
            return self.values[0] + 0.0 * t
        i = jnp.clip(jnp.searchsorted(self.times, t, side="right") - 1, 0, k - 2)
        t0, t1 = self.times[i], self.times[i + 1]
        w = jnp.clip((t - t0) / (t1 - t0), 0.0, 1.0)
        v0, v1 = self.values[i], self.values[i + 1]
        return v0 + (v1 - v0) * w * w * (3.0 - 2.0 * w)

    def breakpoints(self):
        return jnp.zeros((0,))  # no kinks


class ZeroOrderHold(AbstractInput):
    """Samples `(times, values)` held constant from each sample time to the next: the
    voltage of a sampled rig (the record metadata `voltage_hold: zoh`)."""

    times: Float[Array, " k"]
    values: Float[Array, " k"]
    _jumps: Float[Array, " j"]

    def __init__(self, times, values):
        self.times = jnp.asarray(times, jnp.float64)
        self.values = jnp.asarray(values, jnp.float64)
        t, v = _concrete(self.times), _concrete(self.values)
        if t is not None and v is not None and t.ndim == 1 and t.shape == v.shape:
            # only where the value changes (a held step has a few dozen, not one per sample)
            self._jumps = jnp.asarray(t[1:][np.diff(v) != 0])
        else:
            self._jumps = self.times

    def __check_init__(self):
        PiecewiseLinear.__check_init__(self)

    def __call__(self, t):
        i = jnp.clip(jnp.searchsorted(self.times, t, side="right") - 1, 0, self.times.shape[0] - 1)
        return self.values[i]

    def jumps(self):
        return self._jumps


class Sum(AbstractInput):
    """The sum of several inputs."""

    terms: tuple[AbstractInput, ...]

    def __call__(self, t):
        return sum(term(t) for term in self.terms)

    def breakpoints(self):
        return jnp.concatenate([term.breakpoints() for term in self.terms])

    def jumps(self):
        return jnp.concatenate([term.jumps() for term in self.terms])


def as_input(value) -> AbstractInput:
    """A number becomes a `Constant`; inputs pass through. Anything else (text, a list,
    an array with more than one entry) is refused with what to give instead."""
    if isinstance(value, AbstractInput):
        return value
    if isinstance(value, (str, bytes)):
        raise ParameterError(f"an input is a number in SI units or an AbstractInput, got the text {value!r}; "
                             f"for a value with a unit give jaxdea.units.parse({value!r})")
    if np.ndim(value) != 0:
        raise ParameterError(f"an input is a number or an AbstractInput, got an array of shape {np.shape(value)}; "
                             "for a signal sampled at times ts give PiecewiseLinear(ts, values)")
    return Constant(value)
