"""The reference: a smooth step between radii.
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Float

from .._errors import ControlError
from .._inputs import AbstractInput
from .._misc import is_traced


class SmoothStep(AbstractInput):
    """A smooth reference from `start` to `end` that begins at `t_on` and arrives
    `rise` seconds later: the quintic $s(\\tau) = 10\\tau^3 - 15\\tau^4 + 6\\tau^5$ (zero
    velocity and acceleration at both ends). Radii in m."""

    start: Float[Array, ""]
    end: Float[Array, ""]
    t_on: Float[Array, ""]
    rise: Float[Array, ""]

    def __init__(self, start, end, t_on=0.0, rise=0.3):
        self.start = jnp.asarray(start, jnp.float64)
        self.end = jnp.asarray(end, jnp.float64)
        self.t_on = jnp.asarray(t_on, jnp.float64)
        self.rise = jnp.asarray(rise, jnp.float64)

    def __check_init__(self):
        if not is_traced(self.rise) and not float(self.rise) > 0:
            raise ControlError(f"reference rise time {float(self.rise)} s must be > 0")

    def __call__(self, t):
        tau = jnp.clip((t - self.t_on) / self.rise, 0.0, 1.0)
        s = tau**3 * (10.0 - 15.0 * tau + 6.0 * tau**2)
        return self.start + (self.end - self.start) * s

    def breakpoints(self):
        return jnp.stack([self.t_on, self.t_on + self.rise])
