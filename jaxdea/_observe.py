"""A nonlinear observer for the rig: an extended Kalman filter on the port-Hamiltonian
model with an estimated pressure offset (the paper's open problem of section 5).

Why an EKF, and why the offset. The paper's static error in Fig. 17 is blamed on its
linear Luenberger observer, but on the virtual rig the same loop fed with the *true*
state keeps a static error of the same size (docs/beyond-the-paper.md): the
error is the controller's model being wrong (every parameter of the second tube is
up to 10 % off Table 1), so $Q^*(r^*)$ is the wrong charge. No observer of the state
alone can remove that — it needs an estimate of what the model gets wrong. The
filter therefore carries one extra state, an unknown pressure offset $\\Delta P$ on the
mechanical port (a random walk), which lumps every model error that acts as a force:
wrong Yeoh constants, K1, εr. It is a physical, power-consistent disturbance (it
enters exactly where the syringe pressure does), the controller compensates it
through $Q^*(r^*, P + \\widehat{\\Delta P})$, and at rest the filter's innovations are zero
on average, so the estimated radius equals the measured one and the loop is
offset-free (the disturbance-model construction of offset-free MPC, Pannocchia &
Rawlings 2003). An energy-based observer would need the state's energy, which is
exactly what the unknown parameters spoil; the EKF linearises the nonlinear model
along the trajectory at every sample (no operating point, unlike the Luenberger
observer), uses both the radius and the amplifier current, and costs one forward-mode
Jacobian of the vector field and one 8 × 8 matrix exponential per sample — cheap at 1 kHz.

Per sample $k$ (the rig's timing, `_rig`): correct with $y_k = (R_k, i_k)$, where the
current is $(u_{k-1} - Q/C)/R_s$; then the controller acts on $\\hat x_k$; then predict
to $t_{k+1}$ with the applied voltage $u_k$ held and the pressure the controller assumes.
"""

from __future__ import annotations

import abc

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
import numpy as np
from jaxtyping import Array, Float

from ._errors import ParameterError
from ._integrate import rosenbrock_step
from ._misc import is_traced
from ._model import Tube
from ._rig import Measurement
from ._statics import target_charge


class AbstractObserver(eqx.Module):
    """What a sampled controller (`SampledController`) asks of an observer, once per
    sample: `update` with the sample's measurement, `estimate` the state for the law,
    then `advance` to the next sample with the voltage the amplifier applies.

    Implement `start`, `update`, `estimate` and `advance`; `pressure_offset` (default
    0 Pa) for an observer that also estimates a disturbance on the mechanical port.
    """

    @abc.abstractmethod
    def start(self, y0: Measurement):
        """The observer's state at the first sample, from its measurement `y0`."""

    @abc.abstractmethod
    def update(self, state, y: Measurement):
        """The state corrected with the measurement `y` of this sample."""

    @abc.abstractmethod
    def estimate(self, state) -> Float[Array, " n"]:
        """The estimate of the tube's state (in the observer's model's state space)."""

    @abc.abstractmethod
    def advance(self, state, u, pressure):
        """The state predicted to the next sample, with the voltage `u` [V] held and the
        assumed `pressure` [Pa]."""

    def pressure_offset(self, state) -> Float[Array, ""]:
        """The estimated pressure offset on the mechanical port [Pa] (default: none)."""
        return jnp.zeros(())


class EKF(AbstractObserver):
    """Extended Kalman filter on `model` with a pressure-offset state (see the module
    docstring). Build it with `EKF.design`.

    Its state is `(a, P)`: `a` = [scaled model state, $\\Delta P$/`offset_scale`] and its
    covariance `P`.
    """

    model: Tube
    scale: Float[Array, " n"]
    offset_scale: Float[Array, ""]
    W: Float[Array, " n1"]
    V: Float[Array, " m"]
    P0: Float[Array, " n1"]
    r0: Float[Array, ""]
    use_current: bool = eqx.field(static=True)
    estimate_offset: bool = eqx.field(static=True)
    dt: float = eqx.field(static=True, default=1e-3)

    @staticmethod
    def design(model: Tube, dt: float = 1e-3, *, use_current: bool = True, estimate_offset: bool = True,
               radius_noise: float = 1e-6, current_noise: float = 2e-6, process_noise: float = 1e-3,
               offset_noise: float = 2.0, offset_std0: float = 2000.0) -> EKF:
        """**Arguments:**

        - `model`: the controller's tube model (identified or nominal parameters).
        - `use_current`: also use the amplifier current (default True).
        - `estimate_offset`: carry the pressure offset $\\Delta P$ (default True; False
          gives a plain EKF on the state, which keeps the model-error static error).
        - `radius_noise` [m], `current_noise` [A]: the sensors' noise (the rig's defaults).
        - `process_noise`: std of the model error per scaled state per sample (as the
          Luenberger design).
        - `offset_noise` [Pa per sample^½]: random-walk std of $\\Delta P$; it sets how
          fast the offset is learnt against how much noise reaches it.
        - `offset_std0` [Pa]: prior std of $\\Delta P$ (a 10 % error of the Yeoh constants
          is ~1 kPa at the rig's pre-stretch).
        """
        for name, v in (("radius_noise", radius_noise), ("current_noise", current_noise),
                        ("process_noise", process_noise), ("offset_noise", offset_noise),
                        ("offset_std0", offset_std0), ("dt", dt)):
            if not float(v) > 0:
                raise ParameterError(f"EKF {name} = {v} must be > 0")
        s = model.state_scale()
        n = s.shape[0]
        osc = 100.0  # Pa per unit of the scaled offset
        W = jnp.concatenate([jnp.full((n,), process_noise**2),
                             jnp.array([(offset_noise / osc) ** 2 if estimate_offset else 0.0])])
        P0 = jnp.concatenate([jnp.full((n,), 1e-6), jnp.array([(offset_std0 / osc) ** 2 if estimate_offset else 0.0])])
        V = jnp.array([radius_noise, current_noise] if use_current else [radius_noise], jnp.float64) ** 2
        return EKF(model, s, jnp.asarray(osc, jnp.float64), W, V, P0, model.geometry.r0, use_current,
                   estimate_offset, float(dt))

    # --- the observer protocol of SampledController -------------------------------
    def start(self, y0):
        """The loop starts at rest with the voltage off: p = d = Q = 0, r from the laser."""
        x = jnp.zeros_like(self.scale).at[0].set(y0.radius - self.r0)
        a = jnp.concatenate([x / self.scale, jnp.zeros(1)])
        return a, jnp.diag(self.P0)

    def estimate(self, ostate):
        """$\\hat x$ in the model's state space."""
        return ostate[0][:-1] * self.scale

    def pressure_offset(self, ostate):
        """$\\widehat{\\Delta P}$ [Pa]."""
        return ostate[0][-1] * self.offset_scale

    def _measure(self, a, u_prev):
        x = a[:-1] * self.scale
        out = [self.model.radius(x) / jnp.sqrt(self.V[0])]
        if self.use_current:
            out.append(self.model.current(x, u_prev) / jnp.sqrt(self.V[1]))
        return jnp.stack(out)

    def update(self, ostate, y):
        """Measurement update with the radius (and the current), Joseph form."""
        a, P = ostate
        ymeas = [y.radius / jnp.sqrt(self.V[0])]
        if self.use_current:
            ymeas.append(y.current / jnp.sqrt(self.V[1]))
        ymeas = jnp.stack(ymeas)
        H, ypred = jax.jacfwd(lambda aa: (self._measure(aa, y.voltage_prev),) * 2, has_aux=True)(a)
        innov = ymeas - ypred
        S = H @ P @ H.T + jnp.eye(H.shape[0])  # measurements normalised by their noise
        K = jnp.linalg.solve(S, H @ P).T
        IKH = jnp.eye(a.shape[0]) - K @ H
        P = IKH @ P @ IKH.T + K @ K.T
        return a + K @ innov, 0.5 * (P + P.T)

    def _field(self, a, u, pressure):
        """The augmented vector field in scaled units ($\\Delta P$ constant)."""
        s = self.scale
        x = a[:-1] * s
        dx = self.model.vector_field(x, pressure + a[-1] * self.offset_scale, u) / s
        return jnp.concatenate([dx, jnp.zeros(1)])

    def advance(self, ostate, u, pressure):
        """Predict to the next sample: one RODAS4 step of the model at `pressure` +
        $\\widehat{\\Delta P}$ with `u` held; $P \\leftarrow F P F^T + W$ with
        $F = e^{A\\,dt}$, $A$ the augmented Jacobian at the estimate (first derivatives
        only: differentiating the Rosenbrock step itself would need second ones)."""
        a, P = ostate
        f = lambda t, w, uu: self._field(w, uu, pressure)  # noqa: E731
        a_next = rosenbrock_step(f, 0.0, a, self.dt, u)
        A = jax.jacfwd(self._field)(a, u, pressure)
        F = jsl.expm(A * self.dt)
        P = F @ P @ F.T + jnp.diag(self.W)
        return a_next, 0.5 * (P + P.T)

    def __check_init__(self):
        if not is_traced(self.W) and not bool(jnp.all(self.W >= 0)):
            raise ParameterError("EKF process noise variances must be >= 0")


# --- Luenberger observer --------------------------------------------------------


def _dare_filter(A, C, W, V, iters: int = 40):
    """Steady-state prediction covariance of $x_{k+1} = A x_k + w$, $y = C x + v$
    (structure-preserving doubling on the dual control Riccati equation)."""
    n = A.shape[0]
    Ak, Gk, Hk = A.T, C.T @ jnp.linalg.solve(V, C), W

    def body(_, carry):
        Ak, Gk, Hk = carry
        Wm = jnp.eye(n) + Gk @ Hk
        AW = jnp.linalg.solve(Wm.T, Ak.T).T  # Ak Wm^{-1}
        return AW @ Ak, Gk + AW @ Gk @ Ak.T, Hk + Ak.T @ Hk @ jnp.linalg.solve(Wm, Ak)

    _, _, P = jax.lax.fori_loop(0, iters, body, (Ak, Gk, Hk))
    return 0.5 * (P + P.T)


class Luenberger(AbstractObserver):
    """A discrete Luenberger observer at the rig's rate, on the model linearised at an
    operating point $(x_{op}, u_{op}, P_{op})$ — the paper's section 5 observer.

    The model is discretised exactly for a zero-order-hold voltage ($e^{A\\,dt}$); the
    gain is the steady-state Kalman gain for process noise `process_noise` (std per
    scaled state per sample) and the sensors' noise (documented design choice: it
    places the poles by the noise levels instead of by hand, and always gives a stable
    observer when the pair is detectable). It estimates $p$, $d_j$ and $Q$ from the
    measured radius, and optionally the amplifier current too.

    `nonlinear_prediction=True` keeps the gain but predicts with one RODAS4 step of the
    nonlinear model (an "extended" Luenberger observer). The linear prediction is the
    paper's; far from the operating point (the loop starts at the pre-stretch with Q = 0,
    where the linearised electrostatic force has the wrong sign) it misleads the
    controller for the first tenth of a second, and the radius runs ahead of the
    reference; with the nonlinear prediction it does not (tests/test_control.py).
    """

    x_op: Float[Array, " n"]
    u_op: Float[Array, ""]
    P_op: Float[Array, ""]
    Ad: Float[Array, "n n"]
    Bd: Float[Array, " n"]
    Cm: Float[Array, "m n"]
    Dm: Float[Array, " m"]
    y_op: Float[Array, " m"]
    L: Float[Array, "n m"]
    scale: Float[Array, " n"]
    r0: Float[Array, ""]
    use_current: bool = eqx.field(static=True)
    model: Tube | None = None
    dt: float = eqx.field(static=True, default=1e-3)

    @staticmethod
    def design(tube: Tube, radius, pressure, dt: float = 1e-3, *, use_current: bool = False,
               radius_noise: float = 1e-6, current_noise: float = 2e-6, process_noise: float = 1e-3,
               nonlinear_prediction: bool = False, check: bool = True):
        """Linearise `tube` at the equilibrium of radius $R$ = `radius` under `pressure`
        (held by the static voltage) and build the observer.

        An operating point no voltage reaches raises `ControlError`: at once for
        concrete arguments, from the compiled program under a trace. `check=False`
        leaves the trace's check out (the operating point is then NaN there) for a
        caller that checked the point itself: a compiled program with a check in it
        calls back to the host, and JAX does not keep such a program in its persistent
        compilation cache."""
        radius, pressure = jnp.asarray(radius, jnp.float64), jnp.asarray(pressure, jnp.float64)
        concrete = not is_traced((tube, radius, pressure))
        if check and concrete:
            target_charge(tube, radius, pressure)
        # one compiled program per tube structure and options (the operating point traced)
        return _luenberger_design(tube, radius, pressure, float(dt), bool(use_current), float(radius_noise),
                                  float(current_noise), float(process_noise), bool(nonlinear_prediction),
                                  check and not concrete)

    @staticmethod
    def _design(tube: Tube, radius, pressure, dt, use_current, radius_noise, current_noise, process_noise,
                nonlinear_prediction, check):
        r = jnp.asarray(radius, jnp.float64) - tube.geometry.r0
        Qs = target_charge(tube, radius, pressure, check=check)
        x_op = tube.state(r, 0.0, None, Qs)
        u_op = Qs / tube.capacitance(r) * (1 + tube.series_resistance(r) / tube.parallel_resistance(r))
        P_op = jnp.asarray(pressure, jnp.float64)
        s = tube.state_scale()
        f = lambda z, u: tube.vector_field(x_op + z * s, P_op, u) / s  # noqa: E731
        z0 = jnp.zeros_like(s)
        A = jax.jacfwd(f)(z0, u_op)
        B = jax.jacfwd(f, argnums=1)(z0, u_op)
        n = A.shape[0]
        M = jnp.zeros((n + 1, n + 1)).at[:n, :n].set(A).at[:n, n].set(B)
        E = jsl.expm(M * dt)
        Ad, Bd = E[:n, :n], E[:n, n]
        outputs = [lambda z, u: tube.radius(x_op + z * s)]
        noise = [radius_noise]
        if use_current:
            outputs.append(lambda z, u: tube.current(x_op + z * s, u))
            noise.append(current_noise)
        Cm = jnp.stack([jax.grad(h)(z0, u_op) for h in outputs])
        Dm = jnp.stack([jax.grad(h, argnums=1)(z0, u_op) for h in outputs])
        y_op = jnp.stack([h(z0, u_op) for h in outputs])
        V = jnp.diag(jnp.asarray(noise) ** 2)
        W = jnp.eye(n) * process_noise**2
        Pp = _dare_filter(Ad, Cm, W, V)
        L = Pp @ Cm.T @ jnp.linalg.inv(Cm @ Pp @ Cm.T + V)
        return Luenberger(x_op, u_op, P_op, Ad, Bd, Cm, Dm, y_op, L, s, tube.geometry.r0, use_current,
                          tube if nonlinear_prediction else None, float(dt))

    def poles(self):
        """Eigenvalues of the error dynamics $(I - LC) A_d$ (inside the unit circle)."""
        n = self.Ad.shape[0]
        return np.linalg.eigvals(np.asarray((jnp.eye(n) - self.L @ self.Cm) @ self.Ad))

    def correct(self, z_pred, y: Measurement):
        meas = [y.radius]
        if self.use_current:
            meas.append(y.current)
        ymeas = jnp.stack(meas)
        ypred = self.y_op + self.Cm @ z_pred + self.Dm * (y.voltage_prev - self.u_op)
        return z_pred + self.L @ (ymeas - ypred)

    def predict(self, z, u):
        if self.model is None:
            return self.Ad @ z + self.Bd * (u - self.u_op)
        model, s, P = self.model, self.scale, self.P_op
        x = self.state(z)
        x_next = rosenbrock_step(lambda t, w, uu: model.vector_field(w * s, P, uu) / s, 0.0, x / s, self.dt, u) * s
        return self.deviation(x_next)

    def state(self, z):
        return self.x_op + z * self.scale

    def deviation(self, x):
        return (x - self.x_op) / self.scale

    # --- the observer protocol of SampledController (shared with `EKF`) -------------
    def start(self, y0: Measurement):
        """The loop starts at rest with the voltage off: p = d = Q = 0, r from the laser."""
        return self.deviation(jnp.zeros_like(self.x_op).at[0].set(y0.radius - self.r0))

    def update(self, z, y: Measurement):
        return self.correct(z, y)

    def estimate(self, z):
        return self.state(z)

    def pressure_offset(self, z):
        """No disturbance estimate: 0 Pa."""
        return jnp.zeros(())

    def advance(self, z, u, pressure):
        """Predict (at the design pressure: the linearisation's operating point)."""
        return self.predict(z, u)


_luenberger_design = eqx.filter_jit(Luenberger._design)
