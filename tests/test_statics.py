import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import MMHG, P_PRESTRETCH, TUBE, compile_count

import jaxdea
from jaxdea import StaticsError


@pytest.mark.parametrize("P_mmHg, u", [(107.4, 0.0), (107.4, 5e3), (120, 4e3), (80, 5e3), (0, 3e3)])
def test_equilibrium_is_stationary(P_mmHg, u):
    P = P_mmHg * MMHG
    x = jaxdea.equilibrium(TUBE, P, u)
    f = TUBE.vector_field(x, P, u)
    force_scale = float(TUBE.surface(x[0]) * max(P, 1e3))
    assert abs(float(f[1])) < 1e-9 * force_scale
    np.testing.assert_array_equal(f[0], 0.0)
    assert abs(float(f[-1])) < 1e-12 * float(x[-1] + 1e-12) * 1e3 + 1e-18


def test_equilibria_outside_jit_compile_once_for_every_tube_and_load():
    """A controller's set point, a record's start: equilibria asked for outside jit run one
    compiled program, whatever the tube's parameters, the pressure and the voltage."""
    jaxdea.equilibrium(TUBE, P_PRESTRETCH, 0.0)
    jaxdea.pull_in(TUBE, P_PRESTRETCH)
    other = jaxdea.perturbed_tube(jax.random.key(3), 0.1, TUBE)
    with compile_count() as compiles:
        loads = ((80 * MMHG, 2e3), (P_PRESTRETCH, 4e3))
        states = [jaxdea.equilibrium(tube, P, u) for tube in (TUBE, other) for P, u in loads]
        pull_in = jaxdea.pull_in(other, 90 * MMHG)
    assert compiles.value == 0
    assert float(TUBE.radius(states[1])) > float(TUBE.radius(states[0]))
    assert float(TUBE.radius(states[3])) != float(TUBE.radius(states[1]))  # the other tube's own
    assert 0 < float(pull_in.voltage) < 1e4


def test_equilibrium_charge_is_stationary():
    P = P_PRESTRETCH
    Q = 8e-5
    x = jaxdea.equilibrium_charge(TUBE, P, Q)
    f = TUBE.vector_field(x, P, 0.0)
    assert abs(float(f[1])) < 1e-9 * float(TUBE.surface(x[0]) * P)
    assert float(x[-1]) == Q
    # consistent with the voltage-driven equilibrium at the voltage that holds it
    u = float(jaxdea.static_voltage(TUBE, P, TUBE.radius(x)))
    np.testing.assert_allclose(jaxdea.equilibrium(TUBE, P, u)[0], x[0], rtol=1e-9)


def test_prestretch_pressure_inverts_equilibrium():
    for R in [0.016, 0.0185, 0.020]:
        P = jaxdea.prestretch_pressure(TUBE, R)
        x = jaxdea.equilibrium(TUBE, P, 0.0)
        assert float(TUBE.radius(x)) == pytest.approx(R, abs=1e-12)


def test_pull_in():
    pi = jaxdea.pull_in(TUBE, P_PRESTRETCH)
    du = jax.grad(lambda R: jaxdea.static_voltage(TUBE, P_PRESTRETCH, R))(pi.radius)
    assert abs(float(du)) < 1e-3  # V/m at the maximum
    # just below pull-in there is an equilibrium, just above there is none
    x = jaxdea.equilibrium(TUBE, P_PRESTRETCH, 0.999 * pi.voltage)
    assert float(TUBE.radius(x)) < float(pi.radius)
    with pytest.raises(StaticsError, match="no equilibrium"):
        jaxdea.equilibrium(TUBE, P_PRESTRETCH, 1.001 * pi.voltage)
    curve = jaxdea.static_curve(TUBE, P_PRESTRETCH, num=200)
    assert float(jnp.nanmax(curve.voltage)) <= float(pi.voltage) * (1 + 1e-9)


def test_equilibrium_gradient_is_implicit():
    def r_eq(eps):
        return jaxdea.equilibrium(jaxdea.Tube(jaxdea.TubeParams(eps_r=eps)), P_PRESTRETCH, 5e3)[0]

    g = jax.grad(r_eq)(2.74)
    h = 1e-5
    fd = (r_eq(2.74 + h) - r_eq(2.74 - h)) / (2 * h)
    np.testing.assert_allclose(g, fd, rtol=1e-6)


def test_equilibrium_under_jit_and_vmap():
    us = jnp.array([0.0, 2e3, 4e3])
    xs = jax.jit(jax.vmap(lambda u: jaxdea.equilibrium(TUBE, P_PRESTRETCH, u)))(us)
    for u, x in zip(us, xs):
        np.testing.assert_allclose(x, jaxdea.equilibrium(TUBE, P_PRESTRETCH, u), rtol=1e-12)
