"""IDA-PBC (section 4, Proposition 5, SPEC §5).

For a target $r^*$ at pressure $P$ the equilibrium charge $Q^*$ solves the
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

from .._errors import ControlError
from .._inputs import AbstractInput, as_input
from .._law import AbstractLaw
from .._misc import is_traced
from .._model import Tube
from .._statics import target_charge
from ..constants import PAPER_CQ, PAPER_DELTA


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
        R, xs, u, H, grad_norm, hess = (np.asarray(v) for v in _certificate_terms(self, t))
        scale = np.asarray(self.tube.state_scale())
        eig = np.linalg.eigvalsh(hess * scale[:, None] * scale[None, :])  # scaled: comparable
        return {
            "target_radius_m": float(R),
            "Q_star_C": float(xs[-1]),
            "u_star_V": float(u),
            "H_d_at_target_J": float(H),
            "grad_H_d_norm": float(grad_norm),
            "d2H_d_dr2": float(hess[0, 0]),
            "hessian_eigenvalues_scaled": [float(v) for v in eig],
            "strict_minimum": bool(eig.min() > 0),
        }


@eqx.filter_jit
def _certificate_terms(law: IDAPBC, t):
    """The certificate's numbers in one compiled program: the target radius, $x^*$, $u^*$,
    $H_d(x^*)$, the scaled norm of $\\nabla H_d(x^*)$ and the Hessian of $H_d$ there."""
    xs = law.target_state(t)
    Hd = lambda x: law.closed_loop_hamiltonian(x, t)  # noqa: E731
    grad_norm = jnp.linalg.norm(jax.grad(Hd)(xs) * law.tube.state_scale())
    return law.reference(t), xs, law.voltage(xs, t), Hd(xs), grad_norm, jax.hessian(Hd)(xs)
