"""The virtual rig: the paper's measurement platform (its Fig. 4, SPEC §6).

A `VirtualRig` wraps a "true" `Tube` with what stands between it and a researcher:

- sampling at `sample_rate` (1 kHz) with a zero-order hold on the voltage;
- a high-voltage amplifier (gain 1000 from command [V] to output [V], output range,
  optional slew-rate limit); the current it measures is the amplifier current
  $i = (u - Q/C)/R_s$ (SPEC §3);
- a laser radius sensor, a pressure sensor and the amplifier's current monitor, each
  with noise, offset and quantisation (`Sensor`);
- the syringe: a prescribed pressure profile, or blocked — then the trapped air
  (isothermal, $(P + P_{atm}) V$ constant) sets the pressure as the tube expands;
- a dielectric-breakdown guard: when the field $u/h_a$ exceeds `breakdown_field` the
  voltage is reset to zero for the rest of the run and the event is recorded.

Timing of one sample $k$ at $t_k$: the sensors read $R(t_k)$ and $P(t_k)$, the
controller turns them into a command $c_k$, the amplifier holds $u_k$ over
$[t_k, t_{k+1})$, and the current channel of row $k$ is the amplifier current just
after the update, $(u_k - Q(t_k)/C)/R_s$ — so every row of a record is consistent at
$t_k$, and replaying `voltage_V` as a zero-order hold reproduces the run exactly.

Between samples the tube is integrated with a fixed-step L-stable Rosenbrock method
(`_integrate`), `substeps` steps per sample: the integrator never looks across a
sample instant. Everything is a pure function of the rig, the experiment and a JAX
random key: `jax.jit` and `jax.vmap` over tubes and keys work.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, PRNGKeyArray

from ._errors import ParameterError
from ._inputs import AbstractInput, as_input
from ._integrate import TABLEAUS, rosenbrock_integrate
from ._misc import is_traced
from ._model import Tube
from ._statics import equilibrium
from .constants import BREAKDOWN_FIELD, P_ATM


class Sensor(eqx.Module):
    """A sampled sensor: `value + offset + noise·N(0,1)`, then rounded to `resolution`
    (0: no quantisation). The rounding passes gradients straight through."""

    noise: Float[Array, ""]
    offset: Float[Array, ""]
    resolution: Float[Array, ""]

    def __init__(self, noise=0.0, offset=0.0, resolution=0.0):
        self.noise = jnp.asarray(noise, jnp.float64)
        self.offset = jnp.asarray(offset, jnp.float64)
        self.resolution = jnp.asarray(resolution, jnp.float64)

    def __check_init__(self):
        for name in ("noise", "resolution"):
            v = getattr(self, name)
            if not is_traced(v) and not float(v) >= 0:
                raise ParameterError(f"Sensor.{name} = {float(v)} must be >= 0")

    def __call__(self, value, z):
        v = value + self.offset + self.noise * z
        q = jnp.where(self.resolution > 0, self.resolution, 1.0)
        rounded = jnp.where(self.resolution > 0, jnp.round(v / q) * q, v)
        return v + jax.lax.stop_gradient(rounded - v)


class Amplifier(eqx.Module):
    """High-voltage amplifier: output $u = \\mathrm{clip}(\\text{gain}\\cdot c,
    u_{min}, u_{max})$, optionally slew-rate limited to `slew_rate` [V/s] (0: none)."""

    gain: Float[Array, ""]
    u_min: Float[Array, ""]
    u_max: Float[Array, ""]
    slew_rate: Float[Array, ""]

    def __init__(self, gain=1000.0, u_min=0.0, u_max=10e3, slew_rate=0.0):
        self.gain = jnp.asarray(gain, jnp.float64)
        self.u_min = jnp.asarray(u_min, jnp.float64)
        self.u_max = jnp.asarray(u_max, jnp.float64)
        self.slew_rate = jnp.asarray(slew_rate, jnp.float64)

    def __check_init__(self):
        if not is_traced((self.u_min, self.u_max, self.gain)):
            if not float(self.u_max) > float(self.u_min):
                raise ParameterError(f"amplifier range [{float(self.u_min)}, {float(self.u_max)}] V is empty")
            if not float(self.gain) > 0:
                raise ParameterError(f"amplifier gain {float(self.gain)} must be > 0")

    def __call__(self, command, u_prev, dt):
        u = jnp.clip(self.gain * command, self.u_min, self.u_max)
        step = self.slew_rate * dt
        limited = u_prev + jnp.clip(u - u_prev, -step, step)
        return jnp.where(self.slew_rate > 0, limited, u)


class Measurement(eqx.Module):
    """What a controller sees at sample $t_k$: measured radius and pressure, the voltage
    held since the previous sample and the amplifier current measured at $t_k$ just
    before the update, $(u_{k-1} - Q/C)/R_s$. `true_state` is the plant's state, which
    no real rig gives: only an ideal observer (`observer=None`) may read it."""

    t: Float[Array, ""]
    radius: Float[Array, ""]
    pressure: Float[Array, ""]
    voltage_prev: Float[Array, ""]
    current: Float[Array, ""]
    true_state: Float[Array, " state"]


class AbstractController(eqx.Module):
    """A discrete-time controller run by the rig once per sample.

    `init(rig, y0)` returns the controller's state; `__call__(state, y, rig)` returns
    `(state, command)` with the command in volts *before* the amplifier.
    """

    def init(self, rig: VirtualRig, y0: Measurement):
        return ()

    def __call__(self, state, y: Measurement, rig: VirtualRig):
        raise NotImplementedError


class OpenLoop(AbstractController):
    """An open-loop test: the amplifier output follows `voltage(t)` [V] (the command is
    `voltage(t_k)/gain`)."""

    voltage: AbstractInput

    def __init__(self, voltage):
        self.voltage = as_input(voltage)

    def __call__(self, state, y, rig):
        return state, self.voltage(y.t) / rig.amplifier.gain


class RigRun(eqx.Module):
    """A run on the rig, one row per sample.

    Measured: `radius`, `pressure`, `current` (with the sensors' noise); applied:
    `voltage` (amplifier output held from $t_k$), `command`. Truth (what no real rig
    gives): `states`, `true_radius`, `true_pressure`, `true_current`, and `tripped`,
    True from the sample at which the breakdown guard fired.
    """

    ts: Float[Array, " n"]
    radius: Float[Array, " n"]
    pressure: Float[Array, " n"]
    voltage: Float[Array, " n"]
    current: Float[Array, " n"]
    command: Float[Array, " n"]
    states: Float[Array, "n state"]
    true_radius: Float[Array, " n"]
    true_pressure: Float[Array, " n"]
    true_current: Float[Array, " n"]
    tripped: Bool[Array, " n"]
    controller_states: object = None


class VirtualRig(eqx.Module):
    """The measurement platform around a true tube. See the module docstring.

    **Arguments:**

    - `tube`: the true tube (default Table 1).
    - `amplifier`: `Amplifier` (gain 1000, 0–10 kV).
    - `radius_sensor`, `pressure_sensor`, `current_sensor`: `Sensor`s. Defaults: laser
      1 µm noise, 0.1 µm resolution; pressure 13.3 Pa (0.1 mmHg) noise, 1 Pa
      resolution; current 2 µA noise, 0.1 µA resolution.
    - `air_volume`: gas trapped in syringe and tubing when the syringe is blocked [m³]
      (default 1 L: a 5 kV step then lowers the pressure by a few mmHg).
    - `breakdown_field`: guard limit on $u/h_a$ [V/m] (default 80 V/µm, the Elastosil
      Film 2030 data sheet; `inf` switches the guard off).
    - `sample_rate` [Hz], `substeps` (integrator steps per sample), `method`
      (`"rodas4"` or `"rodas3"`).
    """

    tube: Tube = eqx.field(default_factory=Tube)
    amplifier: Amplifier = eqx.field(default_factory=Amplifier)
    radius_sensor: Sensor = eqx.field(default_factory=lambda: Sensor(1e-6, 0.0, 1e-7))
    pressure_sensor: Sensor = eqx.field(default_factory=lambda: Sensor(13.3, 0.0, 1.0))
    current_sensor: Sensor = eqx.field(default_factory=lambda: Sensor(2e-6, 0.0, 1e-7))
    air_volume: Float[Array, ""] = eqx.field(default=1e-3, converter=lambda x: jnp.asarray(x, jnp.float64))
    atmospheric_pressure: Float[Array, ""] = eqx.field(default=P_ATM, converter=lambda x: jnp.asarray(x, jnp.float64))
    breakdown_field: Float[Array, ""] = eqx.field(
        default=BREAKDOWN_FIELD, converter=lambda x: jnp.asarray(x, jnp.float64))
    sample_rate: float = eqx.field(static=True, default=1000.0)
    substeps: int = eqx.field(static=True, default=1)
    method: str = eqx.field(static=True, default="rodas4")

    def __check_init__(self):
        if self.method not in TABLEAUS:
            raise ParameterError(f"unknown rig integrator {self.method!r}; choose from {sorted(TABLEAUS)}")
        if not self.sample_rate > 0:
            raise ParameterError(f"sample_rate = {self.sample_rate} Hz must be > 0")
        if not (isinstance(self.substeps, int) and self.substeps >= 1):
            raise ParameterError(f"substeps = {self.substeps!r} must be an integer >= 1")
        if not is_traced(self.air_volume) and not float(self.air_volume) > 0:
            raise ParameterError(f"air_volume = {float(self.air_volume)} m^3 must be > 0")

    @property
    def dt(self) -> float:
        return 1.0 / self.sample_rate

    def noiseless(self) -> VirtualRig:
        """The same rig with ideal sensors."""
        ideal = Sensor()
        return eqx.tree_at(lambda r: (r.radius_sensor, r.pressure_sensor, r.current_sensor),
                           self, (ideal, ideal, ideal))

    def with_tube(self, tube: Tube) -> VirtualRig:
        return eqx.tree_at(lambda r: r.tube, self, tube)

    # --- the syringe ------------------------------------------------------------
    def guard(self, u, x, tripped):
        """The dielectric-breakdown guard at one sample: the field $u/h_a$ of the voltage
        `u` [V] at the tube's state `x`; once it has exceeded `breakdown_field`
        (`tripped`), the voltage is zero for the rest of the run. Returns the voltage
        applied, the field and whether the guard has tripped."""
        field = u / self.tube.kinematics(x[0]).ha
        tripped = tripped | (field > self.breakdown_field)
        return jnp.where(tripped, 0.0, u), field, tripped

    # --- one sample of a sampled loop ---------------------------------------------
    def actuate(self, command, u_prev, x, tripped):
        """The voltage of one sample: the amplifier's response to `command` (in the
        amplifier's input units) from the voltage `u_prev` it held, then the breakdown
        guard at the state `x`. Every sampled loop (the rig's runs, the heartbeat) applies
        its voltage through this. Returns the voltage applied, the field and whether the
        guard has tripped."""
        return self.guard(self.amplifier(command, u_prev, self.dt), x, tripped)

    def hold(self, rhs, t, z, u, *, substeps: int | None = None, linalg: str = "unrolled"):
        """The scaled state `z` at the next sample, the voltage `u` held over the sample
        (zero-order hold): `substeps` (default the rig's) steps of the rig's Rosenbrock
        method on `rhs(t, z, u)`. `linalg="lapack"` for a loop that is differentiated in
        reverse mode."""
        n = self.substeps if substeps is None else substeps
        return rosenbrock_integrate(rhs, t, z, self.dt / n, n, u, self.method, linalg=linalg)

    def blocked_pressure(self, r, r_block, P_block):
        """Pressure of the blocked syringe when the tube is at `r`, blocked at
        `(r_block, P_block)`: isothermal air, $(P + P_{atm})(V_a + \\Delta V) =
        (P_b + P_{atm}) V_a$ with $\\Delta V$ the tube's swept volume
        (`Tube.swept_volume`, whose derivative is the pressure area $S$)."""
        dV = self.tube.swept_volume(r) - self.tube.swept_volume(r_block)
        Va, Pa = self.air_volume, self.atmospheric_pressure
        return (P_block + Pa) * Va / (Va + dV) - Pa

    # --- one run -------------------------------------------------------------------
    def run(
        self,
        n_samples: int,
        controller: AbstractController,
        pressure: AbstractInput | float,
        *,
        blocked: bool = False,
        key: PRNGKeyArray | None = None,
        x0=None,
        t0: float = 0.0,
        check: bool = True,
    ) -> RigRun:
        """Run an experiment of `n_samples` samples from `t0`.

        **Arguments:**

        - `controller`: an `AbstractController`, e.g. `OpenLoop(rate_limited_step(5e3, 0.5))`.
        - `pressure`: the syringe's pressure profile [Pa]; with `blocked=True` the
          syringe is blocked at `t0` at `pressure(t0)` and the air sets it from then on.
        - `key`: JAX random key of the sensor noise (None: `jax.random.key(0)`).
        - `x0`: initial state; default the tube's equilibrium at `pressure(t0)`, u = 0.
        - `check`: without `x0`, a pressure at which the tube has no equilibrium raises
          `StaticsError`: after the run for concrete arguments, from the compiled program
          under a trace. `check=False` leaves the trace's check out (the run is then NaN)
          for a caller that checks the start itself: a compiled program with a check in
          it calls back to the host, and JAX does not keep such a program in its
          persistent compilation cache.
        """
        if not (isinstance(n_samples, int) and n_samples >= 1):
            raise ParameterError(f"n_samples = {n_samples!r} must be an integer >= 1")
        pressure = as_input(pressure)
        key = jax.random.key(0) if key is None else key
        t0 = jnp.asarray(t0, jnp.float64)
        concrete = not is_traced((self, controller, pressure, key, x0, t0))
        run = _run(self, n_samples, controller, pressure, blocked, key, x0, t0, check and not concrete)
        if concrete and check and x0 is None:
            check_start(self.tube, pressure, t0, run.states)
        return run


def check_start(tube, pressure, t0, states):
    """Raise `StaticsError` when a run that started from the equilibrium at `pressure(t0)`
    (u = 0) has a non-finite first state: there was no equilibrium."""
    if not bool(jnp.all(jnp.isfinite(states[0]))):
        equilibrium(tube, pressure(t0), 0.0)  # raises StaticsError with the details


@eqx.filter_jit
def _run(rig: VirtualRig, n: int, controller, pressure, blocked: bool, key, x0, t0, check: bool = True):
    tube = rig.tube
    dt = rig.dt
    scale = tube.state_scale()
    P0 = pressure(t0)
    if x0 is None:
        x0 = equilibrium(tube, P0, 0.0, check=check)
    x0 = jnp.asarray(x0, jnp.float64)
    r_block = x0[0]

    def pressure_at(t, x):
        if blocked:
            return rig.blocked_pressure(x[0], r_block, P0)
        return pressure(t)

    def rhs(t, z, u):
        x = z * scale
        return tube.vector_field(x, pressure_at(t, x), u) / scale

    noise = jax.random.normal(key, (n, 4), dtype=jnp.float64)
    y0 = Measurement(t0, rig.radius_sensor(tube.radius(x0), noise[0, 0]),
                     rig.pressure_sensor(pressure_at(t0, x0), noise[0, 1]), jnp.zeros(()),
                     rig.current_sensor(tube.current(x0, 0.0), noise[0, 3]), x0)
    c_state0 = controller.init(rig, y0)

    def sample(carry, inp):
        x, u_prev, tripped, c_state = carry
        k, z = inp
        t = t0 + k * dt
        P_true = pressure_at(t, x)
        R_true = tube.radius(x)
        i_before = rig.current_sensor(tube.current(x, u_prev), z[3])
        y = Measurement(t, rig.radius_sensor(R_true, z[0]), rig.pressure_sensor(P_true, z[1]), u_prev,
                        i_before, x)
        c_state, command = controller(c_state, y, rig)
        u, field, tripped = rig.actuate(command, u_prev, x, tripped)
        i_true = tube.current(x, u)
        i_meas = rig.current_sensor(i_true, z[2])
        z_next = rig.hold(rhs, t, x / scale, u)
        out = (y.radius, y.pressure, u, i_meas, command, x, R_true, P_true, i_true, tripped, c_state)
        return (z_next * scale, u, tripped, c_state), out

    carry0 = (x0, jnp.zeros(()), jnp.zeros((), bool), c_state0)
    _, out = jax.lax.scan(sample, carry0, (jnp.arange(n), noise))
    R, P, u, i, c, xs, R_true, P_true, i_true, tripped, c_states = out
    return RigRun(ts=t0 + jnp.arange(n) * dt, radius=R, pressure=P, voltage=u, current=i, command=c,
                  states=xs, true_radius=R_true, true_pressure=P_true, true_current=i_true,
                  tripped=tripped, controller_states=c_states)
