"""A nonlinear observer for the rig: an extended Kalman filter on the port-Hamiltonian
model with an estimated pressure offset (the paper's open problem of section 5).

Why an EKF, and why the offset. The paper's static error in Fig. 17 is blamed on its
linear Luenberger observer, but on the virtual rig the same loop fed with the *true*
state keeps a static error of the same size (−50 … −170 µm on the second tube): the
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

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
from jaxtyping import Array, Float

from ._errors import ParameterError
from ._integrate import rosenbrock_step
from ._misc import is_traced
from ._model import Tube


class EKF(eqx.Module):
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
