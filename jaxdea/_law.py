"""The interface every control law of the tube implements.

A law turns what the controller knows at time $t$ — the state (or the observer's
estimate of it), the measured radius, the pressure it assumes and its own internal
state `aux` (an integrator, a filter) — into the voltage $u$ [V] it asks for. The
continuous closed loop (`simulate_closed_loop`), the rig's sampled loop
(`SampledController`) and the tuning call a law only through this interface, so a new
law is one `AbstractLaw` subclass: its voltage, and optionally its internal state.
"""

from __future__ import annotations

import abc
from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from ._inputs import AbstractInput


class AbstractLaw(eqx.Module):
    """A control law $u = \\kappa(x, R, \\text{aux}, t, P)$ with internal state
    $\\dot{\\text{aux}} = a(x, R, \\text{aux}, t, P)$.

    **Attributes:**

    - `reference`: the target radius $R^*(t)$ [m].
    - `pressure`: the pressure the law assumes [Pa] (an input of time).

    **Methods to implement:** `__call__`; and, for a law with internal state, `aux0`
    and `aux_rate`.

    **Class attributes:**

    - `measured_pressure`: whether the law can use a measured pressure in place of
      `pressure` (the rig's pressure feed-forward); then it also implements
      `pressure_rate_voltage`.
    """

    reference: eqx.AbstractVar[AbstractInput]
    pressure: eqx.AbstractVar[AbstractInput]
    measured_pressure: ClassVar[bool] = False

    @abc.abstractmethod
    def __call__(self, x, radius, aux, t, pressure=None) -> Float[Array, ""]:
        """The voltage [V] the law asks for.

        **Arguments:**

        - `x`: the state (or its estimate) in the law's model's state space.
        - `radius`: the measured radius [m].
        - `aux`: the law's internal state (`aux0`'s shape).
        - `t`: time [s].
        - `pressure`: the pressure to assume [Pa] instead of `self.pressure(t)`.
        """

    def aux0(self, radius) -> Float[Array, " n_aux"]:
        """The internal state at the start, given the first measured radius (default:
        none, an empty array)."""
        return jnp.zeros((0,))

    def aux_rate(self, x, radius, aux, t, pressure=None) -> Float[Array, " n_aux"]:
        """$d\\,\\text{aux}/dt$ (the arguments of `__call__`)."""
        return jnp.zeros((0,))

    def check_reachable(self, ts) -> None:
        """Raise `ControlError` if the law cannot reach its reference on the times `ts`
        (default: no check)."""

    def pressure_rate_voltage(self, x, t, pressure, pressure_rate) -> Float[Array, ""]:
        """The voltage that supplies what a changing measured pressure needs at rate
        `pressure_rate` [Pa/s] (only for `measured_pressure` laws)."""
        return jnp.zeros(())

    def closed_loop_energy(self, x, t, plant) -> Float[Array, ""]:
        """The closed loop's storage function on `plant`'s state `x` at time `t`, where
        the law defines one (IDA-PBC's $H_d$); NaN otherwise."""
        return jnp.full((), jnp.nan)
