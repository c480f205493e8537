"""Controllers of the tube: IDA-PBC (section 4, Proposition 5, SPEC §5), a PID
baseline, a Luenberger observer, and the closed loop in continuous time and on the rig.

IDA-PBC. For a target $r^*$ at pressure $P$ the equilibrium charge $Q^*$ solves the
static balance with the pressure term (the paper's (25a) folds $P$ into $H_m$):

$$\\partial_r H_{mr}(r^*) - S(r^*) P = \\tfrac12 (Q^*/C(r^*))^2\\, C'(r^*).$$

A target whose left side is $\\le 0$ (at or below the pressure-only equilibrium) cannot
be reached by any voltage and is refused. With

$\\alpha = C'(r)/(2C^2)\\, C_Q (Q + Q^*)$ and
$u = R_s(r)\\,[-\\alpha p/m - (Q - Q^*)/(\\delta C_Q) + Q/(R_e(r) C(r))]$,

the closed loop is $\\dot x = (J_d - R_d)\\nabla H_d$ with
$H_d = H_m + (Q - Q^*)^2/(2C_Q) + Q^{*2}/(2C(r)) - \\text{const}$, where
$H_m = H_{mr} + \\tfrac12\\sum k_j d_j^2 + p^2/(2m) - P\\,V(r)$ includes the pressure
potential ($V$ = `Tube.swept_volume`, $V' = S$) and the constant makes $H_d(x^*) = 0$;
$J_d = J + \\alpha (e_p e_Q^T - e_Q e_p^T)$, $R_d = \\mathrm{diag}(0, \\eta_0, 1/\\eta_j,
1/\\delta)$. The creep branches keep their own dissipation $1/\\eta_j$: the controller
cannot speed up their 4 s time constants, which is the creep residue of Remark 6.
"""

from __future__ import annotations

from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._errors import ControlError
from ._inputs import AbstractInput, as_input
from ._integrate import rosenbrock_integrate
from ._law import AbstractLaw
from ._misc import is_traced
from ._model import Tube
from ._observe import AbstractObserver
from ._rig import AbstractController, Measurement, VirtualRig
from ._rodas import rodas_solve
from ._statics import equilibrium, static_voltage, target_charge
from .constants import PAPER_CQ, PAPER_DELTA

# the paper's tuned values (section 4)


# --- references -----------------------------------------------------------------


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


# --- IDA-PBC ---------------------------------------------------------------------


class IDAPBC(AbstractLaw):
    """The energy-shaping controller of Proposition 5 on a model `tube`.

    **Arguments:**

    - `tube`: the controller's model (the identified parameters).
    - `reference`: target radius $R^*(t)$ [m] (an `AbstractInput` or a number).
    - `pressure`: the pressure the controller assumes [Pa] (number or input).
    - `C_Q` [F], `delta` [Ω]: the tuning (default the paper's 2.9973e-7 F, 9.3064e4 Ω).
    """

    tube: Tube
    reference: AbstractInput
    pressure: AbstractInput
    C_Q: Float[Array, ""]
    delta: Float[Array, ""]
    k_i: Float[Array, ""]
    integral: bool = eqx.field(static=True)
    compensate_creep: bool = eqx.field(static=True)
    measured_pressure: ClassVar[bool] = True

    def __init__(self, tube: Tube, reference, pressure, C_Q=PAPER_CQ, delta=PAPER_DELTA, k_i=None,
                 compensate_creep: bool = False):
        self.tube = tube
        self.compensate_creep = compensate_creep
        self.reference = as_input(reference)
        self.pressure = as_input(pressure)
        self.C_Q = jnp.asarray(C_Q, jnp.float64)
        self.delta = jnp.asarray(delta, jnp.float64)
        self.integral = k_i is not None
        self.k_i = jnp.asarray(0.0 if k_i is None else k_i, jnp.float64)

    def __check_init__(self):
        for name in ("C_Q", "delta"):
            v = getattr(self, name)
            if not is_traced(v) and not float(v) > 0:
                raise ControlError(f"IDA-PBC {name} = {float(v)} must be > 0")
        if self.integral and not is_traced(self.k_i) and not float(self.k_i) > 0:
            raise ControlError(f"IDA-PBC integral gain k_i = {float(self.k_i)} V/C must be > 0 (or None: no integral)")

    @staticmethod
    def integral_gain(tube: Tube, radius, C_Q=PAPER_CQ, bandwidth: float = 10.0):
        """A k_i [V/C] that puts the integral loop's natural frequency at `bandwidth`
        [rad/s] at `radius`: the charge error obeys $\\ddot e + \\dot e/(\\delta C_Q) +
        k_i e/(C_Q R_s^2) = 0$ near the target, so $k_i = \\omega^2 C_Q R_s(r)^2$."""
        r = jnp.asarray(radius, jnp.float64) - tube.geometry.r0
        return float(bandwidth**2 * C_Q * tube.series_resistance(r) ** 2)

    # --- integral action (Remark 8) -------------------------------------------------
    def aux0(self, R0=None):
        """The integrator's state $\\xi$ [C] (empty without integral action)."""
        return jnp.zeros((1,)) if self.integral else jnp.zeros((0,))

    def passive_output(self, x, t, pressure=None):
        """$y_d = g_u^T \\nabla H_d = (Q - Q^*)/(C_Q R_s(r))$ [A]: the closed loop's passive
        output at the voltage port, which the integral action integrates."""
        return (x[-1] - self.charge_target(x, t, pressure)) / (self.C_Q * self.tube.series_resistance(x[0]))

    def aux_rate(self, x, radius, aux, t, pressure=None):
        """$\\dot\\xi = y_d$ (`passive_output`) with integral action; else nothing."""
        if not self.integral:
            return jnp.zeros((0,))
        return self.passive_output(x, t, pressure)[None]

    def __call__(self, x, radius, aux, t, pressure=None):
        """`voltage` (the law acts on the state; the measured radius is not used)."""
        return self.voltage(x, t, pressure=pressure, aux=aux)

    def pressure_rate_voltage(self, x, t, pressure, pressure_rate):
        """$R_s(r)\\,\\partial Q^*/\\partial P\\,\\dot P$: the current that moves the charge
        with the target charge as the pressure changes."""
        _, dQs = jax.jvp(lambda P: self.charge_target(x, t, P), (pressure,), (pressure_rate,))
        return self.tube.series_resistance(x[0]) * dQs

    def closed_loop_energy(self, x, t, plant):
        """$H_d$, when the controller's model has the plant's state (as many creep
        branches); NaN otherwise."""
        if self.tube.n_state != plant.n_state:
            return jnp.full((), jnp.nan)
        return self.closed_loop_hamiltonian(x, t)

    def check_reachable(self, ts) -> None:
        """Raise `ControlError` if the reference's targets on `ts` (its end, and its
        largest value) cannot be reached; points on the way up from the pre-stretch
        get Q* = 0 where they lie at or below the pressure-only equilibrium."""
        R = np.asarray(jax.vmap(self.reference)(jnp.asarray(ts)))
        P = np.asarray(jax.vmap(self.pressure)(jnp.asarray(ts)))
        for Ri, Pi in {(float(R[-1]), float(P[-1])), (float(R.max()), float(P[np.argmax(R)]))}:
            target_charge(self.tube, Ri, Pi)

    def q_star(self, t, pressure=None):
        """$Q^*$ at time `t`, at the controller's `pressure(t)` or at a given `pressure`
        (the measured one, for pressure feed-forward)."""
        P = self.pressure(t) if pressure is None else pressure
        return target_charge(self.tube, self.reference(t), P, check=False, clamp=True)

    def charge_target(self, x, t, pressure=None):
        """The $Q^*$ the law steers to at state `x`: `q_star`, at the creep-compensated
        pressure when `compensate_creep`."""
        if self.compensate_creep:
            pressure = self.creep_pressure(x, t, pressure)
        return self.q_star(t, pressure)

    def creep_pressure(self, x, t, pressure=None):
        """The pressure at which $Q^*$ also balances the creep branches' present force
        $\\sum_j k_j d_j$ at the target: $P - \\sum_j k_j d_j / S(r^*)$
        (`compensate_creep=True`). The paper's law leaves a creep residue that decays
        with the branches' own time constants (Remark 6, ~4 s); with this $Q^*$ the
        charge follows the branches' relaxation instead, so the radius holds its target
        while they relax ($\\dot d_j = -d_j k_j/\\eta_j$ at rest: a stable cascade). It
        needs the creep states, i.e. an observer that estimates them."""
        P = self.pressure(t) if pressure is None else pressure
        tube = self.tube
        _, _, d, _ = tube.split(x)
        r_star = self.reference(t) - tube.geometry.r0
        return P - jnp.sum(tube.params.k * d) / tube.surface(r_star)

    def alpha(self, x, Q_star):
        tube = self.tube
        r, Q = x[0], x[-1]
        C = tube.capacitance(r)
        return jax.grad(tube.capacitance)(r) / (2 * C**2) * self.C_Q * (Q + Q_star)

    def voltage(self, x, t, pressure=None, aux=None):
        """The control law (26) at state `x` and time `t`; `pressure` overrides the
        assumed pressure (feed-forward of a measured one), and with integral action
        (`k_i`, Remark 8) the integrator state `aux` = $[\\xi]$ adds $-k_i \\xi$.

        Integral action: $\\dot\\xi = y_d$ (`passive_output`), $u \\mathrel{+}= -k_i\\xi$.
        Then $W = H_d + k_i \\xi^2/2$ has $\\dot W = -\\nabla H_d^T R_d \\nabla H_d \\le 0$,
        and a constant voltage (matched) disturbance $d$ moves only $\\xi$'s equilibrium
        ($k_i\\xi = d$): at rest $y_d = 0$, so $Q = Q^*$ and the radius error vanishes."""
        tube, Qs = self.tube, self.charge_target(x, t, pressure)
        r, p, Q = x[0], x[1], x[-1]
        C = tube.capacitance(r)
        a = self.alpha(x, Qs)
        u = tube.series_resistance(r) * (
            -a * p / tube.geometry.m - (Q - Qs) / (self.delta * self.C_Q) + Q / (tube.equivalent_resistance(r) * C))
        if self.integral and aux is not None:
            u = u - self.k_i * aux[0]
        return u

    def target_state(self, t):
        """$x^* = [r^*, 0, 0, Q^*]$."""
        r = self.reference(t) - self.tube.geometry.r0
        return self.tube.state(r, 0.0, None, self.q_star(t))

    def closed_loop_hamiltonian(self, x, t):
        """$H_d(x)$ at the target of time `t` ($H_d(x^*) = 0$)."""
        tube, Qs, P = self.tube, self.q_star(t), self.pressure(t)
        r, p, d, Q = tube.split(x)
        rs = self.reference(t) - tube.geometry.r0
        par = tube.params

        def shaped(r, p, d, Q):
            Hm = (tube.elastic_energy(r) + 0.5 * jnp.sum(par.k * d**2) + p**2 / (2 * tube.geometry.m)
                  - P * tube.swept_volume(r))
            return Hm + (Q - Qs) ** 2 / (2 * self.C_Q) + Qs**2 / (2 * tube.capacitance(r))

        return shaped(r, p, d, Q) - shaped(rs, 0.0, jnp.zeros_like(d), Qs)

    def structure(self, x, t):
        """$(J_d, R_d)$ of the closed loop at `x`."""
        tube = self.tube
        n = tube.n_state
        a = self.alpha(x, self.q_star(t))
        Jd = tube.interconnection().at[1, n - 1].add(a).at[n - 1, 1].add(-a)
        Rd = jnp.diag(jnp.concatenate([jnp.zeros(1), tube.params.eta0[None], 1.0 / tube.params.eta,
                                       (1.0 / self.delta)[None]]))
        return Jd, Rd

    def certificate(self, t=None) -> dict:
        """Check $x^*$: $H_d(x^*) = 0$, $\\nabla H_d(x^*) = 0$ and the Hessian of $H_d$ at
        $x^*$ (autodiff); `strict_minimum` when all its eigenvalues are > 0."""
        t = jnp.asarray(0.0 if t is None else t, jnp.float64)
        xs = self.target_state(t)
        Hd = lambda x: self.closed_loop_hamiltonian(x, t)  # noqa: E731
        hess = jax.hessian(Hd)(xs)
        scale = self.tube.state_scale()
        eig = np.linalg.eigvalsh(np.asarray(hess * scale[:, None] * scale[None, :]))  # scaled: comparable
        return {
            "target_radius_m": float(self.reference(t)),
            "Q_star_C": float(xs[-1]),
            "u_star_V": float(self.voltage(xs, t)),
            "H_d_at_target_J": float(Hd(xs)),
            "grad_H_d_norm": float(jnp.linalg.norm(jax.grad(Hd)(xs) * scale)),
            "d2H_d_dr2": float(hess[0, 0]),
            "hessian_eigenvalues_scaled": [float(v) for v in eig],
            "strict_minimum": bool(eig.min() > 0),
        }


# --- PID --------------------------------------------------------------------------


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


# --- the loops ----------------------------------------------------------------------


class ClosedLoopRun(eqx.Module):
    """A closed-loop run sampled at `ts`: true `states`, `radius`, `reference`, applied
    `voltage`, amplifier `current`, the plant's `pressure`, and for IDA-PBC the shaped
    energy `H_d` (NaN otherwise). Rig runs add the measured radius and the estimates."""

    ts: Float[Array, " n"]
    states: Float[Array, "n state"]
    radius: Float[Array, " n"]
    reference: Float[Array, " n"]
    voltage: Float[Array, " n"]
    current: Float[Array, " n"]
    pressure: Float[Array, " n"]
    H_d: Float[Array, " n"]
    measured_radius: Float[Array, " n"] | None = None
    estimates: Float[Array, "n state"] | None = None
    tripped: Array | None = None


def _check_law(controller) -> None:
    if not isinstance(controller, AbstractLaw):
        raise ControlError(f"the controller must be a control law (an AbstractLaw such as IDAPBC or PID), got "
                           f"{type(controller).__name__}")


def simulate_closed_loop(plant: Tube, controller: AbstractLaw, pressure, duration: float, *, rate: float = 1000.0,
                         substeps: int = 2, x0=None, u_limits=None, method: str = "rodas4",
                         voltage_disturbance=None, rtol: float | None = None,
                         freeze_jacobian: bool = False) -> ClosedLoopRun:
    """Continuous-time closed loop (the controller inside the vector field; the paper's
    simulations, Figs. 10–14), integrated by fixed-step RODAS4 (`substeps` per output
    sample at `rate`), differentiable and vmappable. With `rtol` (e.g. 1e-7) it is
    integrated by the adaptive RODAS4 of `simulate` instead (rtol = atol on the scaled
    states, landing on the reference's kinks, saved at the samples by dense output):
    several times fewer steps for a settling loop, exact forward-mode derivatives.

    `x0` defaults to the plant's equilibrium at `pressure(0)` with u = 0; `u_limits`
    optionally clips the voltage, e.g. `(0, 10e3)`. `voltage_disturbance` [V] (number
    or input) is added to the controller's voltage before the plant — a matched
    disturbance such as an amplifier offset (Remark 8); `voltage` reports what the
    plant receives. `freeze_jacobian`: the fixed-step scheme's cheap, biased tangent
    (`rosenbrock_step`).
    """
    pressure = as_input(pressure)
    n = int(round(duration * rate)) + 1
    _check_law(controller)
    if not is_traced(controller):
        controller.check_reachable(jnp.linspace(0.0, duration, 64))
    dist = None if voltage_disturbance is None else as_input(voltage_disturbance)
    return _closed_loop(plant, controller, pressure, n, 1.0 / rate, substeps, x0, u_limits, method, dist,
                        freeze_jacobian=freeze_jacobian, rtol=rtol)


@eqx.filter_jit
def _closed_loop(plant, controller, pressure, n, dt, substeps, x0, u_limits, method, dist=None,
                 freeze_jacobian=False, rtol=None):
    if x0 is None:
        x0 = equilibrium(plant, pressure(0.0), 0.0)
    s = plant.state_scale()
    N = plant.n_state
    aux0 = controller.aux0(plant.radius(x0))

    def volt(x, aux, t):
        R = plant.radius(x)
        u, daux = controller(x, R, aux, t), controller.aux_rate(x, R, aux, t)
        if u_limits is not None:
            u = jnp.clip(u, u_limits[0], u_limits[1])
        return (u if dist is None else u + dist(t)), daux

    def rhs(t, z, _):
        x, aux = z[:N] * s, z[N:]
        u, daux = volt(x, aux, t)
        return jnp.concatenate([plant.vector_field(x, pressure(t), u) / s, daux])

    def step(z, k):
        t = k * dt
        z_next = rosenbrock_integrate(rhs, t, z, dt / substeps, substeps, None, method, freeze_jacobian)
        return z_next, z

    z0 = jnp.concatenate([x0 / s, aux0])
    ts = jnp.arange(n) * dt
    if rtol is None:
        _, zs = jax.lax.scan(step, z0, jnp.arange(n))
    else:
        stops = jnp.sort(jnp.concatenate([controller.reference.breakpoints(), pressure.breakpoints()]
                                         + ([] if dist is None else [dist.breakpoints()])))
        zs, stats = rodas_solve(rhs, z0, ts, None, stops=stops, rtol=rtol, atol=rtol, max_steps=max(100_000, 20 * n))
        # a loop that ran out of steps or blew up ends in NaN (the callers' stability test)
        zs = jnp.where(stats.code == 0, zs, jnp.nan)
    xs = zs[:, :N] * s[None, :]
    us = jax.vmap(lambda z, t: volt(z[:N] * s, z[N:], t)[0])(zs, ts)
    Hd = jax.vmap(lambda x, t: controller.closed_loop_energy(x, t, plant))(xs, ts)
    return ClosedLoopRun(ts=ts, states=xs, radius=jax.vmap(plant.radius)(xs),
                         reference=jax.vmap(controller.reference)(ts), voltage=us,
                         current=jax.vmap(plant.current)(xs, us), pressure=jax.vmap(pressure)(ts), H_d=Hd)


class SampledController(AbstractController):
    """A controller on the rig at its sample rate: IDA-PBC or PID, fed by an observer
    (`Luenberger`, or the nonlinear `EKF`) or, with `observer=None`, by the true state
    (an ideal observer, which no real rig has; for comparison).

    **Arguments:**

    - `law`: any control law (`AbstractLaw`): `IDAPBC`, `PID`, ...
    - `observer`: `Luenberger`, `EKF` or None.
    - `pressure_feedforward`: IDA-PBC only — use the *measured* pressure, low-passed
      with time constant `pressure_filter` [s] (default 5 ms: a shorter one follows a
      step more closely and lets more of the sensor's noise into the voltage), in
      $Q^*(r^*, P(t))$ and in the observer's prediction, instead of the law's assumed
      pressure; with `pressure_rate` (default) also the rate at which that moves the
      target charge, $u \\mathrel{+}= R_s(r)\\,\\partial Q^*/\\partial P\\,\\dot P_f$ (the
      law alone lets the charge lag $Q^*$ by about $\\delta C_Q$ = 28 ms). An
      observer's pressure-offset estimate (`EKF`) is always added.
    """

    law: AbstractLaw
    observer: AbstractObserver | None
    pressure_feedforward: bool = eqx.field(static=True, default=False)
    pressure_filter: float = eqx.field(static=True, default=0.005)
    pressure_rate: bool = eqx.field(static=True, default=True)

    def __check_init__(self):
        _check_law(self.law)
        if self.pressure_feedforward and not self.law.measured_pressure:
            raise ControlError(f"pressure feed-forward needs a law that uses a measured pressure (IDA-PBC, through "
                               f"its Q*(r*, P)); {type(self.law).__name__} does not (the PID's feed-forward is its "
                               "static voltage: PID(feedforward=True))")
        if not self.pressure_filter > 0:
            raise ControlError(f"pressure_filter = {self.pressure_filter} s must be > 0")

    def init(self, rig: VirtualRig, y0: Measurement):
        ostate = self.observer.start(y0) if self.observer is not None else jnp.zeros(0)
        aux = self.law.aux0(y0.radius)
        # the estimate lives in the controller's model, which may have fewer creep branches than the plant
        x_hat = self.observer.estimate(ostate) if self.observer is not None else y0.true_state
        return ostate, aux, x_hat, jnp.asarray(y0.pressure, jnp.float64)

    def _pressure(self, P_f, t):
        return P_f if self.pressure_feedforward else self.law.pressure(t)

    def __call__(self, state, y: Measurement, rig: VirtualRig):
        ostate, aux, _, P_f = state
        dP_dt = jnp.zeros(())
        if self.pressure_feedforward:
            dP_dt = (y.pressure - P_f) / (self.pressure_filter + rig.dt)  # the filter's own rate
            P_f = P_f + rig.dt * dP_dt
        P_assumed = self._pressure(P_f, y.t)
        if self.observer is not None:
            ostate = self.observer.update(ostate, y)
            x_hat = self.observer.estimate(ostate)
            P_ctrl = P_assumed + self.observer.pressure_offset(ostate)
        else:
            x_hat, P_ctrl = y.true_state, P_assumed
        u = self.law(x_hat, y.radius, aux, y.t, P_ctrl)
        if self.pressure_feedforward and self.pressure_rate:
            u = u + self.law.pressure_rate_voltage(x_hat, y.t, P_ctrl, dP_dt)
        aux = aux + rig.dt * self.law.aux_rate(x_hat, y.radius, aux, y.t, P_ctrl)
        command = u / rig.amplifier.gain
        if self.observer is not None:
            u_applied = rig.amplifier(command, y.voltage_prev, rig.dt)
            ostate = self.observer.advance(ostate, u_applied, P_assumed)
        return (ostate, aux, x_hat, P_f), command


def run_on_rig(rig: VirtualRig, controller: SampledController, pressure, duration: float, *, key=None,
               blocked: bool = False, x0=None) -> ClosedLoopRun:
    """The sampled-data loop through the virtual rig (the paper's section 5 experiments):
    1 kHz, zero-order hold, amplifier range, sensor noise, breakdown guard, the observer
    in the loop. The integrator never steps across a sample instant."""
    n = int(round(duration * rig.sample_rate)) + 1
    run = rig.run(n, controller, pressure, blocked=blocked, key=key, x0=x0)
    law = controller.law
    xs_hat = run.controller_states[2]
    Hd = jax.vmap(lambda x, t: law.closed_loop_energy(x, t, rig.tube))(run.states, run.ts)
    return ClosedLoopRun(ts=run.ts, states=run.states, radius=run.true_radius,
                         reference=jax.vmap(law.reference)(run.ts), voltage=run.voltage,
                         current=run.current, pressure=run.true_pressure, H_d=Hd,
                         measured_radius=run.radius, estimates=xs_hat, tripped=run.tripped)


# --- metrics ----------------------------------------------------------------------------


def step_metrics(run: ClosedLoopRun, *, band: float = 0.02, tail: float = 0.1) -> dict:
    """Rise time (10 → 90 % of the step), settling time (into ±`band` of the step around the final target, for good; NaN
    if not within the run — the creep residue of Remark 6 can keep IDA-PBC just outside
    a 2 % band for seconds), overshoot [% of the step], steady-state error (mean
    |R − R*| over the last `tail` of the run) [m], peak voltage [V], and `stable`: the
    run stays finite and ends near its target, calm (over the tail: within 25 % of the
    step of it, peak-to-peak under 10 % of the step)."""
    ts, R, ref = (np.asarray(a) for a in (run.ts, run.radius, run.reference))
    step = ref[-1] - ref[0]
    scale = abs(step) if step != 0 else 1e-3
    err = R - ref[-1]
    tol = band * scale
    outside = np.flatnonzero(np.abs(err) > tol)
    settled = bool(outside.size == 0 or outside[-1] < len(ts) - 1)
    settling = float(ts[outside[-1] + 1] - ts[0]) if outside.size and settled else (0.0 if settled else float("nan"))
    k = max(2, int(tail * len(ts)))
    finite = bool(np.all(np.isfinite(R)))
    if not finite:
        nan = float("nan")
        return {"rise_time_s": nan, "settling_time_s": nan, "overshoot_percent": nan, "steady_state_error_m": nan,
                "peak_voltage_V": float(np.nanmax(np.abs(np.asarray(run.voltage)))), "stable": False}
    over = float(max(0.0, np.max((R - ref[-1]) * np.sign(step))) / abs(step) * 100) if step != 0 else 0.0
    tail_err = np.abs(R[-k:] - ref[-k:])
    calm = float(np.ptp(R[-k:])) < 0.1 * scale
    progress = (R - ref[0]) / step if step != 0 else np.ones_like(R)
    t10 = ts[np.argmax(progress >= 0.1)] if np.any(progress >= 0.1) else np.nan
    t90 = ts[np.argmax(progress >= 0.9)] if np.any(progress >= 0.9) else np.nan
    return {
        "rise_time_s": float(t90 - t10),
        "settling_time_s": settling,
        "overshoot_percent": over,
        "steady_state_error_m": float(np.mean(tail_err)),
        "peak_voltage_V": float(np.max(np.abs(np.asarray(run.voltage)))),
        "stable": bool(calm and not (run.tripped is not None and np.any(np.asarray(run.tripped)))),
    }
