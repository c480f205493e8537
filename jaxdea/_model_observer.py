"""An observer in one module: the model alone, the baseline an observer's feedback improves
on, and the template for adding one (an `AbstractObserver` subclass; nothing else in
jaxdea changes).

It starts at rest at the first measured radius with the voltage off ($p = d = Q = 0$),
then predicts each sample with one RODAS4 step of the model under the voltage the
amplifier applies and the pressure the law assumes. It reads no measurement after the
first: on a plant equal to the model and without noise it is exact; any mismatch it
carries for the rest of the run, where `Luenberger` and `EKF` correct it.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from ._errors import ControlError
from ._integrate import rosenbrock_step
from ._model import Tube
from ._observe import AbstractObserver
from ._rig import Measurement


class ModelObserver(AbstractObserver):
    """The state predicted by `model` alone at the sample period `dt` [s] (module
    docstring). Its state is the model's state scaled by `Tube.state_scale`.

    **Raises:** `ControlError` for a sample period that is not positive.
    """

    model: Tube
    dt: float = eqx.field(static=True, default=1e-3)

    def __check_init__(self):
        if not self.dt > 0:
            raise ControlError(f"ModelObserver: dt = {self.dt!r} s must be > 0")

    def start(self, y0: Measurement) -> Float[Array, " n"]:
        x = jnp.zeros(self.model.n_state).at[0].set(y0.radius - self.model.geometry.r0)
        return x / self.model.state_scale()

    def update(self, state, y: Measurement):
        return state

    def estimate(self, state) -> Float[Array, " n"]:
        return state * self.model.state_scale()

    def advance(self, state, u, pressure):
        model, s = self.model, self.model.state_scale()
        return rosenbrock_step(lambda t, z, uu: model.vector_field(z * s, pressure, uu) / s, 0.0, state, self.dt, u)
