"""The fixed-step Rosenbrock integrator of the sampled runs: convergence orders."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from jaxdea._integrate import rosenbrock_integrate

integrate = jax.jit(rosenbrock_integrate, static_argnums=(0, 4, 6))

A = np.array([[-1.0, 1.0], [0.0, -1000.0]])  # stiff, linear, with time-dependent forcing


def f(t, z, args):
    return jnp.asarray(A) @ z + jnp.array([jnp.sin(3 * t), jnp.cos(t)])


def kinked(t, z, args):  # forcing whose slope jumps at t = 0.5, a step boundary
    return jnp.array([-2.0 * z[0] + jnp.clip(t - 0.5, 0.0, None), -100.0 * (z[1] - z[0])])


NUMPY = {
    f: lambda t, z: A @ z + np.array([np.sin(3 * t), np.cos(t)]),
    kinked: lambda t, z: np.array([-2.0 * z[0] + max(t - 0.5, 0.0), -100.0 * (z[1] - z[0])]),
}


@pytest.mark.parametrize("method, order", [("rodas3", 3), ("rodas4", 4)])
@pytest.mark.parametrize("rhs", [f, kinked])
def test_convergence_order(method, order, rhs):
    ref = solve_ivp(NUMPY[rhs], (0, 1), [1.0, 1.0], method="Radau", rtol=1e-13, atol=1e-14,
                    t_eval=[1.0], max_step=0.01 if rhs is kinked else np.inf).y[:, -1]
    errs = [np.abs(np.asarray(integrate(rhs, 0.0, jnp.array([1.0, 1.0]), 1.0 / n, n, None, method))
                   - ref).max() for n in (10, 20, 40)]
    rates = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    assert np.all(rates > order - 0.35), (errs, rates)
