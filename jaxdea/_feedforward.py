"""A static feed-forward law with proportional feedback: the simplest controller of the
tube, and the template for adding one (an `AbstractLaw` subclass; nothing else in jaxdea
changes).

$$u = \\mathrm{clip}\\big(u_{ff}(R^*(t), P(t)) + k_p\\,(R^*(t) - R),\\ u_{min},\\ u_{max}\\big),$$

with $u_{ff}$ the constant voltage that holds $R^*$ at $P$ on the model (`static_voltage`).
On a plant equal to the model the feed-forward alone reaches the target once the creep
branches have relaxed; $k_p$ shortens that and reduces the error a model mismatch leaves,
by the loop gain $1 + k_p\\,\\partial R/\\partial u$.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._errors import ControlError
from ._inputs import AbstractInput, as_input
from ._law import AbstractLaw
from ._misc import is_traced
from ._model import Tube
from ._statics import static_voltage


class FeedforwardP(AbstractLaw):
    """Static feed-forward from the model plus proportional feedback on the measured
    radius (module docstring).

    **Arguments:**

    - `tube`: the controller's model, for the feed-forward voltage.
    - `reference`: the target radius $R^*(t)$ [m] (an input or a number).
    - `pressure`: the pressure the feed-forward assumes [Pa] (an input or a number).
    - `kp`: the proportional gain [V/m], ≥ 0.
    - `u_min`, `u_max`: the output range [V] (default the amplifier's 0–10 kV).
    """

    tube: Tube
    reference: AbstractInput
    pressure: AbstractInput
    kp: Float[Array, ""]
    u_min: Float[Array, ""]
    u_max: Float[Array, ""]

    def __init__(self, tube: Tube, reference, pressure, kp=0.0, *, u_min=0.0, u_max=10e3):
        self.tube = tube
        self.reference = as_input(reference)
        self.pressure = as_input(pressure)
        self.kp = jnp.asarray(kp, jnp.float64)
        self.u_min = jnp.asarray(u_min, jnp.float64)
        self.u_max = jnp.asarray(u_max, jnp.float64)

    def __check_init__(self):
        if not is_traced(self.kp) and not (np.isfinite(float(self.kp)) and float(self.kp) >= 0):
            raise ControlError(f"feed-forward P gain kp = {float(self.kp)} V/m must be finite and >= 0")
        if not is_traced((self.u_min, self.u_max)) and not float(self.u_min) < float(self.u_max):
            raise ControlError(f"output limits u_min = {float(self.u_min)} V, u_max = {float(self.u_max)} V: "
                               "u_min must be below u_max")

    def feedforward(self, t, pressure=None):
        """$u_{ff}$ [V] at time `t` (0 V where the target needs no voltage)."""
        P = self.pressure(t) if pressure is None else pressure
        return jnp.nan_to_num(static_voltage(self.tube, P, self.reference(t)))

    def __call__(self, x, radius, aux, t, pressure=None):
        u = self.feedforward(t, pressure) + self.kp * (self.reference(t) - radius)
        return jnp.clip(u, self.u_min, self.u_max)
