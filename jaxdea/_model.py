"""The port-Hamiltonian model of the DEA tube (SPEC §2–3, paper eqs. (1)–(20)).

State $x = [r, p, d_1, \\dots, d_n, Q]$: radial deformation [m], momentum [kg·m/s],
creep-branch deformations [m] and charge [C]. The Hamiltonian `Tube.hamiltonian` is
the single source of truth; its gradient comes from autodiff.
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from ._errors import ParameterError
from ._params import Geometry, TubeParams

Scalar = Float[Array, ""]
State = Float[Array, " state"]


def _sum_entries(v) -> Scalar:
    """The sum of a short vector written out entry by entry: under `vmap` over many
    states a reduction over a 4-long axis is an order of magnitude slower than the
    additions, and inside a time loop it is one more kernel."""
    if v.shape[0] == 0:
        return jnp.zeros((), v.dtype)
    out = v[0]
    for j in range(1, v.shape[0]):
        out = out + v[j]
    return out


class Kinematics(NamedTuple):
    """The tube's geometry at a deformation r (SPEC §2): the radius R = r + r0, the length L
    of one longitudinal half, sin θ = r/L, the stretches λ1, λ2, λ3, the first invariant I,
    and the active layer's and the electrodes' thicknesses."""

    R: Scalar  # radius at the middle point
    L: Scalar  # length of one longitudinal half
    sin_theta: Scalar
    l: Scalar  # elongation of each longitudinal spring
    lam1: Scalar
    lam2: Scalar
    lam3: Scalar
    ha: Scalar  # thickness of one active layer
    he: Scalar  # thickness of one electrode
    I: Scalar  # first invariant minus 3


class Tube(eqx.Module):
    """A DEA tube: identifiable `params` and known `geometry`.

    All methods are pure functions of the state and jit/vmap/grad-friendly.
    """

    params: TubeParams = eqx.field(default_factory=TubeParams)
    geometry: Geometry = eqx.field(default_factory=Geometry)

    def __check_init__(self):
        for name, kind in (("params", TubeParams), ("geometry", Geometry)):
            value = getattr(self, name)
            if not isinstance(value, kind):
                raise ParameterError(f"Tube.{name} must be a {kind.__name__}, got {type(value).__name__}"
                                     + (" (jaxdea.load_params reads one from a file)" if name == "params" else ""))

    # --- layout -------------------------------------------------------------
    @property
    def n_branches(self) -> int:
        return self.params.n_branches

    @property
    def n_state(self) -> int:
        return self.n_branches + 3

    def state(self, r, p=0.0, d=None, Q=0.0) -> State:
        """Assemble a state vector from its parts."""
        d = jnp.zeros(self.n_branches) if d is None else jnp.asarray(d, dtype=jnp.float64)
        return jnp.concatenate([jnp.stack([jnp.asarray(r, jnp.float64), jnp.asarray(p, jnp.float64)]),
                                d, jnp.asarray(Q, jnp.float64)[None]])

    @staticmethod
    def split(x: State):
        """`x -> (r, p, d, Q)`."""
        return x[0], x[1], x[2:-1], x[-1]

    def state_scale(self) -> State:
        """Typical magnitudes of the states, used to scale the ODE to O(1)."""
        return jnp.concatenate(
            [jnp.array([1e-3, 1e-4]), jnp.full((self.n_branches,), 1e-4), jnp.array([1e-4])]
        )

    # --- kinematics and electrical elements -----------------------------------
    def kinematics(self, r: Scalar) -> Kinematics:
        g = self.geometry
        R = r + g.r0
        L2 = self._length_squared(r)
        L = jnp.sqrt(L2)
        lam3 = g.l0 * g.r0 / (L * R)
        return Kinematics(R, L, r / L, self._elongation(r), L / g.l0, R / g.r0, lam3, g.ha0 * lam3, g.he0 * lam3,
                          self._invariant(r))

    # The elements below are written as the rational functions of r they are: with
    # $\lambda_3 = l_0 r_0/(L R)$, $h = h_0 \lambda_3$ and $L^2 = r^2 + l_0^2$, eqs.
    # (11)–(13) and the invariant need no square root. A Rosenbrock step differentiates
    # them up to four times (its Jacobian, then the sensitivities, then a design's
    # derivative of those), and the derivatives of a rational function stay short.
    def _length_squared(self, r: Scalar) -> Scalar:
        return r**2 + self.geometry.l0**2

    def _elongation(self, r: Scalar) -> Scalar:
        """$l = L - l_0$, taken as $r^2/(L + l_0)$: no cancellation at small r."""
        return r**2 / (jnp.sqrt(self._length_squared(r)) + self.geometry.l0)

    def _invariant(self, r: Scalar) -> Scalar:
        """$I - 3 = \\lambda_1^2 + \\lambda_2^2 + \\lambda_3^2 - 3$, with
        $\\lambda_1^2 = L^2/l_0^2$, $\\lambda_2^2 = R^2/r_0^2$, $\\lambda_3^2 = 1/(\\lambda_1\\lambda_2)^2$."""
        g = self.geometry
        a = self._length_squared(r) / g.l0**2
        b = ((r + g.r0) / g.r0) ** 2
        return a + b + 1.0 / (a * b) - 3.0

    def capacitance(self, r: Scalar) -> Scalar:
        """$C(r) = 4\\pi N_c \\varepsilon_0 \\varepsilon_r R L / h_a$, eq. (11)
        ($= 4\\pi N_c \\varepsilon_0 \\varepsilon_r R^2 L^2/(h_{a0} l_0 r_0)$)."""
        g = self.geometry
        return (4 * jnp.pi * g.n_layers * g.eps0 * self.params.eps_r / (g.ha0 * g.l0 * g.r0)
                * (r + g.r0) ** 2 * self._length_squared(r))

    def series_resistance(self, r: Scalar) -> Scalar:
        """$R_s(r) = N_c \\rho_s/(2\\pi) \\cdot L/(R h_e)$, eq. (12) with SPEC's labels
        ($= N_c \\rho_s L^2/(2\\pi h_{e0} l_0 r_0)$)."""
        g = self.geometry
        return g.n_layers * self.params.rho_s / (2 * jnp.pi * g.he0 * g.l0 * g.r0) * self._length_squared(r)

    def parallel_resistance(self, r: Scalar) -> Scalar:
        """$R_p(r) = N_c \\rho_p/(4\\pi) \\cdot h_a/(R L)$, eq. (13) with SPEC's labels
        ($= N_c \\rho_p h_{a0} l_0 r_0/(4\\pi R^2 L^2)$)."""
        g = self.geometry
        return (g.n_layers * self.params.rho_p * g.ha0 * g.l0 * g.r0 / (4 * jnp.pi)
                / ((r + g.r0) ** 2 * self._length_squared(r)))

    def equivalent_resistance(self, r: Scalar) -> Scalar:
        """$R_e = R_s R_p / (R_s + R_p)$."""
        Rs, Rp = self.series_resistance(r), self.parallel_resistance(r)
        return Rs * Rp / (Rs + Rp)

    def surface(self, r: Scalar) -> Scalar:
        """Pressure area $S(r) = 4\\pi (R + r_0) L$."""
        return 4 * jnp.pi * (r + 2 * self.geometry.r0) * jnp.sqrt(self._length_squared(r))

    def swept_volume(self, r: Scalar) -> Scalar:
        """$V(r) = \\int_0^r S(s)\\,ds$, the volume the tube's wall sweeps from $r = 0$
        (closed form; $dV/dr = S$, so $P\\,dV$ is the work of the pressure port)."""
        l0, r0 = self.geometry.l0, self.geometry.r0

        def F(s):
            root = jnp.sqrt(s**2 + l0**2)
            return root**3 / 3 + r0 * (s * root + l0**2 * jnp.arcsinh(s / l0))

        return 4 * jnp.pi * (F(r) - F(0.0))

    # --- energy -----------------------------------------------------------------
    def strain_energy_density(self, r: Scalar) -> Scalar:
        """Yeoh $W = C_1 I + C_2 I^2 + C_3 I^3$, eq. (2)."""
        I = self._invariant(r)
        p = self.params
        return p.C1 * I + p.C2 * I**2 + p.C3 * I**3

    def elastic_energy(self, r: Scalar) -> Scalar:
        """$H_{mr}(r) = K_1 l^2 + V_{ol} W(r)$."""
        return self.params.K1 * self._elongation(r) ** 2 + self.geometry.volume * self.strain_energy_density(r)

    def hamiltonian(self, x: State) -> Scalar:
        """$H = K_1 l^2 + V_{ol} W + \\tfrac12\\sum k_j d_j^2 + p^2/(2m) + Q^2/(2C(r))$, eq. (16)."""
        r, p, d, Q = self.split(x)
        return (
            self.elastic_energy(r)
            + 0.5 * _sum_entries(self.params.k * d**2)
            + p**2 / (2 * self.geometry.m)
            + Q**2 / (2 * self.capacitance(r))
        )

    def grad_hamiltonian(self, x: State) -> State:
        """$\\nabla H$ by autodiff."""
        return jax.grad(self.hamiltonian)(x)

    # --- port-Hamiltonian structure, eq. (20) ---------------------------------
    def interconnection(self) -> Float[Array, "state state"]:
        """$J$ (constant, skew-symmetric)."""
        n, N = self.n_branches, self.n_state
        J = jnp.zeros((N, N))
        J = J.at[0, 1].set(1.0).at[1, 0].set(-1.0)
        J = J.at[1, 2 : 2 + n].set(-1.0).at[2 : 2 + n, 1].set(1.0)
        return J

    def dissipation_matrix(self, x: State) -> Float[Array, "state state"]:
        """$R(x) = \\mathrm{diag}(0, \\eta_0, 1/\\eta_j, 1/R_e(r)) \\succeq 0$."""
        r = x[0]
        diag = jnp.concatenate(
            [jnp.zeros(1), self.params.eta0[None], 1.0 / self.params.eta,
             (1.0 / self.equivalent_resistance(r))[None]]
        )
        return jnp.diag(diag)

    def input_pressure(self, x: State) -> State:
        """$g_P(x) = [0, S(r), 0, 0]^T$."""
        return jnp.zeros(self.n_state).at[1].set(self.surface(x[0]))

    def input_voltage(self, x: State) -> State:
        """$g_u(x) = [0, 0, 0, 1/R_s(r)]^T$."""
        return jnp.zeros(self.n_state).at[-1].set(1.0 / self.series_resistance(x[0]))

    def vector_field(self, x: State, pressure: Scalar, voltage: Scalar) -> State:
        """$\\dot x = (J - R(x))\\nabla H + g_P(x) P + g_u(x) u$, eq. (20).

        $\nabla H$ comes from autodiff; the products with the sparse $J$, $R$, $g$ are
        written out (`structure_vector_field` forms the matrices, and the tests check
        that both agree).
        """
        dH = self.grad_hamiltonian(x)
        r = x[0]
        pr, n = self.params, self.n_branches
        d_p, d_d = dH[1], dH[2 : 2 + n]
        r_dot = d_p
        p_dot = -dH[0] - pr.eta0 * d_p - _sum_entries(d_d) + self.surface(r) * pressure
        d_dot = d_p - d_d / pr.eta
        Q_dot = -dH[-1] / self.equivalent_resistance(r) + voltage / self.series_resistance(r)
        return jnp.concatenate([jnp.stack([r_dot, p_dot]), d_dot, Q_dot[None]])

    def structure_vector_field(self, x: State, pressure: Scalar, voltage: Scalar) -> State:
        """The same vector field from the matrices: $(J - R)\nabla H + g_P P + g_u u$."""
        dH = self.grad_hamiltonian(x)
        return (
            (self.interconnection() - self.dissipation_matrix(x)) @ dH
            + self.input_pressure(x) * pressure
            + self.input_voltage(x) * voltage
        )

    # --- outputs ----------------------------------------------------------------
    def radius(self, x: State) -> Scalar:
        """Measured radius $R = r + r_0$ (laser)."""
        return x[0] + self.geometry.r0

    def electrode_voltage(self, x: State) -> Scalar:
        """Voltage across the capacitance, $Q/C(r)$."""
        return x[-1] / self.capacitance(x[0])

    def current(self, x: State, voltage: Scalar) -> Scalar:
        """Amplifier current $i = (u - Q/C)/R_s$."""
        return (voltage - self.electrode_voltage(x)) / self.series_resistance(x[0])

    def passive_outputs(self, x: State):
        """$(y_P, y_u) = (g_P^T \\nabla H, g_u^T \\nabla H)$."""
        dH = self.grad_hamiltonian(x)
        return self.input_pressure(x) @ dH, self.input_voltage(x) @ dH

    def dissipated_power(self, x: State) -> Scalar:
        """$\\nabla H^T R(x) \\nabla H \\ge 0$."""
        dH = self.grad_hamiltonian(x)
        return dH @ self.dissipation_matrix(x) @ dH

    def electric_field(self, x: State) -> Scalar:
        """Field across one active layer, $(Q/C)/h_a$ [V/m]."""
        return self.electrode_voltage(x) / self.kinematics(x[0]).ha


DEFAULT_TUBE = Tube()
