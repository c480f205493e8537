"""The model against the paper's closed forms and the port-Hamiltonian structure."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import MMHG, TUBE

import jaxdea


def random_states(key, tube, n=20):
    k1, k2, k3, k4 = jax.random.split(key, 4)
    r = jax.random.uniform(k1, (n,), minval=-2e-3, maxval=9e-3)
    p = jax.random.normal(k2, (n,)) * 1e-3
    d = jax.random.normal(k3, (n, tube.n_branches)) * 1e-3
    Q = jax.random.uniform(k4, (n,), minval=0.0, maxval=1.5e-4)
    return jax.vmap(tube.state)(r, p, d, Q)


def closed_form_dHmr(tube, r):
    """Eq. (5): 2 K1 l sin(theta) + V_ol dW/dr, with dW/dr written out by hand."""
    g, p = tube.geometry, tube.params
    R, L = r + g.r0, jnp.sqrt(r**2 + g.l0**2)
    s = r / L
    lam1, lam2 = L / g.l0, R / g.r0
    lam3 = 1 / (lam1 * lam2)
    I = lam1**2 + lam2**2 + lam3**2 - 3
    dlam1, dlam2 = s / g.l0, 1 / g.r0
    dlam3 = -lam3 * (dlam1 / lam1 + dlam2 / lam2)
    dI = 2 * (lam1 * dlam1 + lam2 * dlam2 + lam3 * dlam3)
    dW = (p.C1 + 2 * p.C2 * I + 3 * p.C3 * I**2) * dI
    return 2 * p.K1 * (L - g.l0) * s + g.volume * dW


def closed_form_dC(tube, r):
    """Eq. (19)."""
    g, p = tube.geometry, tube.params
    R, L = r + g.r0, jnp.sqrt(r**2 + g.l0**2)
    s = r / L
    return 8 * jnp.pi * g.n_layers * g.eps0 * p.eps_r / (g.l0 * g.r0 * g.ha0) * (R * L**2 + R**2 * L * s)


def test_autodiff_gradient_matches_closed_forms(getkey):
    xs = random_states(getkey(), TUBE)
    for x in xs:
        r, p, d, Q = TUBE.split(x)
        dH = TUBE.grad_hamiltonian(x)
        C = TUBE.capacitance(r)
        dC = closed_form_dC(TUBE, r)
        np.testing.assert_allclose(jax.grad(TUBE.capacitance)(r), dC, rtol=1e-12)
        expected_r = closed_form_dHmr(TUBE, r) - 0.5 * (Q / C) ** 2 * dC  # eq. (5) + (17)
        np.testing.assert_allclose(dH[0], expected_r, rtol=1e-11, atol=1e-12)
        np.testing.assert_allclose(dH[1], p / TUBE.geometry.m, rtol=1e-14)
        np.testing.assert_allclose(dH[2:-1], TUBE.params.k * d, rtol=1e-14)
        np.testing.assert_allclose(dH[-1], Q / C, rtol=1e-14)


def test_the_elements_are_the_papers_forms():
    """C, R_s, R_p and I are evaluated as the rational functions of r they are; they are
    eqs. (11)-(13) and the invariant as the paper writes them, from R, L and the thinned
    layers. The elongation l = L - l0 is evaluated without the cancellation at small r."""
    g, p = TUBE.geometry, TUBE.params
    for r in np.linspace(-2e-3, 9e-3, 23):
        kin = TUBE.kinematics(r)
        R, L = r + g.r0, np.sqrt(r**2 + g.l0**2)
        lam1, lam2 = L / g.l0, R / g.r0
        lam3 = 1 / (lam1 * lam2)
        ha, he = g.ha0 * lam3, g.he0 * lam3
        papers = {
            "capacitance": 4 * np.pi * g.n_layers * g.eps0 * p.eps_r * R * L / ha,
            "series_resistance": g.n_layers * p.rho_s / (2 * np.pi) * L / (R * he),
            "parallel_resistance": g.n_layers * p.rho_p / (4 * np.pi) * ha / (R * L),
            "surface": 4 * np.pi * (R + g.r0) * L,
        }
        for name, value in papers.items():
            np.testing.assert_allclose(float(getattr(TUBE, name)(r)), value, rtol=1e-13, err_msg=name)
        np.testing.assert_allclose(float(kin.I), lam1**2 + lam2**2 + lam3**2 - 3, rtol=1e-12,
                                   atol=1e-15)
        np.testing.assert_allclose([float(kin.lam3), float(kin.ha), float(kin.he)], [lam3, ha, he], rtol=1e-14)
        if abs(r) > 1e-3:
            np.testing.assert_allclose(float(kin.l), L - g.l0, rtol=1e-10)
    r = 1e-6  # where L - l0 keeps only a few digits
    series = r**2 / (2 * g.l0) - r**4 / (8 * g.l0**3)
    np.testing.assert_allclose(float(TUBE.kinematics(r).l), series, rtol=1e-14)
    assert abs((np.sqrt(r**2 + g.l0**2) - g.l0) / series - 1) > 1e-10


def test_remark4_electrostatic_force_is_maxwell_stress():
    for r in np.linspace(0.0, 8e-3, 9):
        u = 4.5e3
        C = TUBE.capacitance(r)
        x = TUBE.state(r, 0.0, None, C * u)  # quasi-static: u = Q/C
        kin = TUBE.kinematics(r)
        grad_He = jax.grad(lambda s: x[-1] ** 2 / (2 * TUBE.capacitance(s)))(r)
        E = u / kin.ha
        S_r = 4 * np.pi * kin.L * kin.ha
        S_l = 4 * np.pi * kin.R * kin.ha
        sigma = -TUBE.geometry.eps0 * TUBE.params.eps_r * E**2
        F_el = TUBE.geometry.n_layers * (S_r + S_l * kin.sin_theta) * sigma
        np.testing.assert_allclose(grad_He, F_el, rtol=1e-12)


def test_structure(getkey):
    J = TUBE.interconnection()
    np.testing.assert_array_equal(J, -J.T)
    for x in random_states(getkey(), TUBE):
        Rm = TUBE.dissipation_matrix(x)
        np.testing.assert_array_equal(Rm, Rm.T)
        assert float(jnp.linalg.eigvalsh(Rm).min()) >= 0
        f1 = TUBE.vector_field(x, 1.2e4, 3e3)
        f2 = TUBE.structure_vector_field(x, 1.2e4, 3e3)
        np.testing.assert_allclose(f1, f2, rtol=1e-12, atol=1e-14 * float(jnp.abs(f2).max()))


def test_spec_component_form(getkey):
    """The component equations written in SPEC §3."""
    pr, g = TUBE.params, TUBE.geometry
    for x in random_states(getkey(), TUBE, 5):
        r, p, d, Q = TUBE.split(x)
        P, u = 1.1e4, 4e3
        f = TUBE.vector_field(x, P, u)
        dHr = TUBE.grad_hamiltonian(x)[0]
        C = TUBE.capacitance(r)
        np.testing.assert_allclose(f[0], p / g.m, rtol=1e-14)
        np.testing.assert_allclose(
            f[1], -dHr - pr.eta0 * p / g.m - jnp.sum(pr.k * d) + TUBE.surface(r) * P, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(f[2:-1], p / g.m - pr.k / pr.eta * d, rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(
            f[-1], -(Q / C) / TUBE.equivalent_resistance(r) + u / TUBE.series_resistance(r), rtol=1e-12)


def test_pointwise_power_balance(getkey):
    """dH/dt = grad H . f = -grad H^T R grad H + y_P P + y_u u."""
    for x in random_states(getkey(), TUBE):
        P, u = 1.3e4, 4.2e3
        dHdt = TUBE.grad_hamiltonian(x) @ TUBE.vector_field(x, P, u)
        yP, yu = TUBE.passive_outputs(x)
        rhs = -TUBE.dissipated_power(x) + yP * P + yu * u
        scale = abs(float(yP * P)) + abs(float(yu * u)) + float(TUBE.dissipated_power(x))
        assert abs(float(dHdt - rhs)) <= 1e-12 * scale
        np.testing.assert_allclose(yP, TUBE.surface(x[0]) * x[1] / TUBE.geometry.m, rtol=1e-13)
        np.testing.assert_allclose(yu, TUBE.electrode_voltage(x) / TUBE.series_resistance(x[0]), rtol=1e-13)


def test_prestretch_to_4mm():
    P = jaxdea.prestretch_pressure(TUBE, 0.0145 + 4e-3)
    assert float(P) / MMHG == pytest.approx(107.4, abs=0.05)
    assert float(TUBE.capacitance(4e-3)) == pytest.approx(17.4e-9, rel=2e-3)


def test_electrical_elements_in_paper_ranges():
    """Fig. 8: R_s in 495.5-505.7 kOhm and C from 17.3 nF over the deformations of Fig. 6."""
    Rs = jax.vmap(TUBE.series_resistance)(jnp.linspace(3.9e-3, 5.5e-3, 20))
    assert 490e3 < float(Rs.min()) and float(Rs.max()) < 515e3
    Rp = TUBE.parallel_resistance(4e-3)
    assert 1e12 < float(Rp) < 1e14  # TΩ
    C = jax.vmap(TUBE.capacitance)(jnp.linspace(3.9e-3, 6e-3, 5))
    assert bool(jnp.all(jnp.diff(C) > 0))


def test_outputs():
    x = TUBE.state(4e-3, 0.0, None, 1e-4)
    assert float(TUBE.radius(x)) == pytest.approx(0.0185)
    u = 5e3
    np.testing.assert_allclose(
        TUBE.current(x, u), (u - 1e-4 / TUBE.capacitance(4e-3)) / TUBE.series_resistance(4e-3), rtol=1e-14)
