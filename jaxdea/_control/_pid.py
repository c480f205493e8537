"""The PID baseline on the radius error.

Output limits, anti-windup, a filtered derivative and an optional static feed-forward.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .._errors import ControlError
from .._inputs import AbstractInput, as_input
from .._law import AbstractLaw
from .._misc import is_traced
from .._model import Tube
from .._statics import static_voltage


class PID(AbstractLaw):
    """PID on the radius error $e = R^* - R$, output $u$ [V], with output limits,
    back-calculation anti-windup, a filtered derivative (on the measurement) and an
    optional static feed-forward $u_{ff}(R^*)$ from the model `tube` at `pressure`.

    Its state is $[\\int e\\,dt, R_f]$ (integral and the derivative filter's output).
    """

    kp: Float[Array, ""]
    ki: Float[Array, ""]
    kd: Float[Array, ""]
    reference: AbstractInput
    u_min: Float[Array, ""]
    u_max: Float[Array, ""]
    tau_d: Float[Array, ""]
    t_aw: Float[Array, ""]
    feedforward: bool = eqx.field(static=True)
    tube: Tube | None
    pressure: AbstractInput

    def __init__(self, kp, ki, kd, reference, *, u_min=0.0, u_max=10e3, tau_d=2e-3, t_aw=0.05,
                 feedforward=False, tube=None, pressure=0.0):
        self.kp, self.ki, self.kd = (jnp.asarray(v, jnp.float64) for v in (kp, ki, kd))
        self.reference = as_input(reference)
        self.u_min, self.u_max = jnp.asarray(u_min, jnp.float64), jnp.asarray(u_max, jnp.float64)
        self.tau_d, self.t_aw = jnp.asarray(tau_d, jnp.float64), jnp.asarray(t_aw, jnp.float64)
        self.feedforward = feedforward
        if feedforward and tube is None:
            raise ControlError("PID feed-forward needs the model tube (and the pressure)")
        self.tube = tube
        self.pressure = as_input(pressure)

    def __check_init__(self):
        for name in ("kp", "ki", "kd"):
            v = getattr(self, name)
            if not is_traced(v) and not (np.isfinite(float(v)) and float(v) >= 0):
                raise ControlError(f"PID gain {name} = {float(v)} must be finite and >= 0")
        for name in ("tau_d", "t_aw"):
            v = getattr(self, name)
            if not is_traced(v) and not float(v) > 0:
                raise ControlError(f"PID {name} = {float(v)} s must be > 0")
        lo, hi = self.u_min, self.u_max
        if not is_traced((lo, hi)) and not float(lo) < float(hi):
            raise ControlError(f"PID output limits u_min = {float(lo)} V, u_max = {float(hi)} V: u_min must be "
                               "below u_max")

    def aux0(self, R0):
        return jnp.stack([jnp.zeros(()), jnp.asarray(R0, jnp.float64)])

    def output(self, R, aux, t):
        """(saturated u, unsaturated u)."""
        e = self.reference(t) - R
        deriv = -(R - aux[1]) / self.tau_d  # d/dt of -R, filtered
        u = self.kp * e + self.ki * aux[0] + self.kd * deriv
        if self.feedforward:
            u = u + jnp.nan_to_num(static_voltage(self.tube, self.pressure(t), self.reference(t)))
        return jnp.clip(u, self.u_min, self.u_max), u

    def __call__(self, x, radius, aux, t, pressure=None):
        """The saturated output at the measured `radius` (the state is not used)."""
        return self.output(radius, aux, t)[0]

    def aux_rate(self, x, radius, aux, t, pressure=None):
        """The integral of the error (with back-calculation anti-windup) and the
        derivative filter."""
        R = radius
        u_sat, u = self.output(R, aux, t)
        e = self.reference(t) - R
        ki = jnp.where(self.ki != 0, self.ki, 1.0)
        windup = jnp.where(self.ki != 0, (u_sat - u) / (ki * self.t_aw), 0.0)
        return jnp.stack([e + windup, (R - aux[1]) / self.tau_d])
