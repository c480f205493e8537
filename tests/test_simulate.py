"""The simulator: energy balance, accuracy against an independent reference,
gradients against finite differences, vmap, and clear failures."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import P_PRESTRETCH, TUBE

import jaxdea
from jaxdea import SimulationError, SolverOptions

STEP = jaxdea.rate_limited_step(5e3, t_on=0.0, rise=20e-3)


@pytest.fixture(scope="module")
def theta2_energy():
    ts = jnp.linspace(0.0, 2.0, 2001)
    return jaxdea.simulate(TUBE, P_PRESTRETCH, STEP, ts, energy=True)


def test_energy_balance_along_trajectory(theta2_energy):
    tr = theta2_energy
    dH = tr.hamiltonian - tr.hamiltonian[0]
    supplied = tr.work_pressure + tr.work_voltage - tr.dissipated
    scale = float(jnp.max(jnp.abs(tr.work_pressure) + jnp.abs(tr.work_voltage) + tr.dissipated))
    residual = float(jnp.max(jnp.abs(dH - supplied))) / scale
    assert residual <= 1e-6, residual
    assert bool(jnp.all(jnp.diff(tr.dissipated) >= -1e-12))  # dissipation never negative
    # passivity: the stored energy never exceeds what was supplied
    assert bool(jnp.all(dH <= tr.work_pressure + tr.work_voltage + 1e-9))


def test_starts_at_equilibrium_and_settles(theta2_energy):
    tr = theta2_energy
    x_eq0 = jaxdea.equilibrium(TUBE, P_PRESTRETCH, 0.0)
    np.testing.assert_allclose(tr.states[0], x_eq0, rtol=0, atol=1e-15)
    # the step expands the tube; the radius creeps on (Remark 6: slow branches)
    assert float(tr.radius[-1]) > float(tr.radius[100]) > float(tr.radius[0])
    assert 0.0 <= float(tr.current[-1]) < 1e-6


@pytest.fixture(scope="module")
def reference_theta2():
    """Θ2 campaign (10 s, 5 kV, 20 ms rise, 107.4 mmHg) by scipy's Radau at rtol 1e-12,
    split at the ramp's kinks: an independent integrator."""
    from scipy.integrate import solve_ivp

    ts = np.linspace(0.0, 10.0, 10001)
    sc = np.asarray(TUBE.state_scale())
    f = jax.jit(lambda t, z: TUBE.vector_field(z * sc, P_PRESTRETCH, STEP(t)) / sc)
    jac = jax.jit(jax.jacfwd(lambda z, t: TUBE.vector_field(z * sc, P_PRESTRETCH, STEP(t)) / sc))
    z = np.asarray(jaxdea.equilibrium(TUBE, P_PRESTRETCH, 0.0)) / sc
    ys = []
    for a, b, mask in [(0.0, 0.02, ts <= 0.02), (0.02, 10.0, ts > 0.02)]:
        sol = solve_ivp(lambda t, z: np.asarray(f(t, z)), (a, b), z, method="Radau", t_eval=ts[mask],
                        rtol=1e-12, atol=1e-12, jac=lambda t, z: np.asarray(jac(z, t)))
        assert sol.success
        ys.append(sol.y.T)
        z = sol.y[:, -1]
    xs = jnp.asarray(np.concatenate(ys) * sc)
    return ts, jax.vmap(TUBE.radius)(xs), jax.vmap(TUBE.current)(xs, jax.vmap(STEP)(ts))


def test_default_accuracy_against_reference(reference_theta2):
    ts, R_ref, i_ref = reference_theta2
    tr = jaxdea.simulate(TUBE, P_PRESTRETCH, STEP, ts)
    err_R = float(jnp.max(jnp.abs(tr.radius - R_ref)))
    err_i = float(jnp.max(jnp.abs(tr.current - i_ref)))
    print(f"default settings: max |ΔR| = {err_R:.2e} m, max |Δi| = {err_i:.2e} A, {int(tr.num_steps)} steps")
    assert err_R <= 1e-8
    assert err_i <= 1e-9


def _scalar(params, ts, options):
    tr = jaxdea.simulate(jaxdea.Tube(params), P_PRESTRETCH, STEP, ts, options=options)
    # radius (mm) and current (mA) both enter, so every parameter matters
    return jnp.mean((tr.radius - 0.0185) * 1e3) + jnp.mean(tr.current * 1e3)


def test_gradient_matches_finite_differences():
    ts = jnp.linspace(0.0, 0.2, 201)
    opts = SolverOptions(rtol=1e-10, atol=1e-10)
    lp0 = jaxdea.to_log(jaxdea.TubeParams())
    f = jax.jit(lambda lp: _scalar(jaxdea.from_log(lp), ts, opts))
    grad = jax.grad(f)(lp0)
    flat, unravel = jax.flatten_util.ravel_pytree(lp0)
    g_flat, _ = jax.flatten_util.ravel_pytree(grad)
    h = 1e-4
    # all 2n perturbed runs in one vmapped call (one compilation)
    shifts = jnp.concatenate([jnp.eye(flat.size), -jnp.eye(flat.size)]) * h
    scalar = jax.jit(jax.vmap(lambda v: _scalar(jaxdea.from_log(unravel(v)), ts, opts)))
    vals = np.asarray(scalar(flat[None, :] + shifts))
    fd = (vals[: flat.size] - vals[flat.size:]) / (2 * h)
    scale = np.abs(fd).max()
    names = [f"{k}" for k in ("K1", "Ca", "Cb", "Cg", "eta0")] + [f"k{j}" for j in range(4)] + \
        [f"eta{j}" for j in range(4)] + ["eps_r", "rho_s", "rho_p"]
    for name, g, d in zip(names, np.asarray(g_flat), fd):
        # relative 1e-5, or 1e-5 of the largest component for parameters that barely matter (rho_p)
        assert abs(g - d) <= 1e-5 * max(abs(d), 1e-3 * scale), (name, g, d)


def test_vmap_equals_loop():
    ts = jnp.linspace(0.0, 0.1, 101)
    eps = jnp.array([2.6, 2.74, 2.9])
    K1 = jnp.array([800.0, 854.34, 900.0])

    def run(e, k):
        p = jaxdea.TubeParams(K1=k, eps_r=e)
        return jaxdea.simulate(jaxdea.Tube(p), P_PRESTRETCH, STEP, ts).radius

    batched = jax.jit(jax.vmap(run))(eps, K1)
    for i in range(3):
        np.testing.assert_allclose(batched[i], run(eps[i], K1[i]), rtol=1e-10, atol=1e-13)


def test_fixed_step_scheme_error_is_bounded(reference_theta2):
    """The lock-step scheme for big batches: Kvaerno3 at 0.5 ms on the 1 kHz grid."""
    ts, R_ref, i_ref = reference_theta2
    tr = jaxdea.simulate(TUBE, P_PRESTRETCH, STEP, ts, options=SolverOptions(dt=5e-4))
    err = float(jnp.max(jnp.abs(tr.radius - R_ref)))
    print(f"fixed dt = 0.5 ms: max |ΔR| = {err:.2e} m")
    assert err < 1e-8


def test_out_of_steps_is_a_clear_error():
    ts = jnp.linspace(0.0, 1.0, 11)
    with pytest.raises(SimulationError, match="max_steps=5"):
        jaxdea.simulate(TUBE, P_PRESTRETCH, STEP, ts, options=SolverOptions(max_steps=5))


def test_beyond_pull_in_is_a_clear_error():
    """A voltage above pull-in has no equilibrium to start from."""
    ts = jnp.linspace(0.0, 0.1, 11)
    with pytest.raises(jaxdea.StaticsError):
        jaxdea.simulate(TUBE, P_PRESTRETCH, 7e3, ts)


def test_bad_inputs():
    with pytest.raises(jaxdea.ParameterError, match="not finite"):
        jaxdea.PiecewiseLinear([0.0, 1.0], [0.0, float("nan")])
    with pytest.raises(jaxdea.ParameterError, match="increase"):
        jaxdea.PiecewiseLinear([0.0, 0.0], [0.0, 1.0])
    with pytest.raises(ValueError, match="strictly increasing"):
        jaxdea.simulate(TUBE, P_PRESTRETCH, 0.0, jnp.array([0.0, 1.0, 0.5]))
    with pytest.raises(ValueError, match="shape"):
        jaxdea.simulate(TUBE, P_PRESTRETCH, 0.0, jnp.linspace(0, 1, 3), x0=jnp.zeros(3))


def test_inputs():
    ramp = jaxdea.Ramp(0.1, 0.3, 1.0, 3.0)
    np.testing.assert_allclose(jax.vmap(ramp)(jnp.array([0.0, 0.2, 0.5])), [1.0, 2.0, 3.0])
    s = jaxdea.Constant(2.0) + jaxdea.rate_limited_step(4.0, 1.0, 0.5)
    np.testing.assert_allclose(jax.vmap(s)(jnp.array([0.0, 1.25, 2.0])), [2.0, 4.0, 6.0])
    np.testing.assert_allclose(s.breakpoints(), [1.0, 1.5])
    pl = jaxdea.PiecewiseLinear([0.0, 1.0, 2.0], [0.0, 10.0, 0.0])
    np.testing.assert_allclose(jax.jit(jax.vmap(pl))(jnp.array([0.5, 1.5, 3.0])), [5.0, 5.0, 0.0])
    assert float(jax.grad(lambda a: jaxdea.Ramp(0.0, 1.0, 0.0, a)(0.5))(2.0)) == 0.5


def test_replay_piecewise_linear_matches_analytic_input():
    ts = jnp.linspace(0.0, 0.3, 301)
    direct = jaxdea.simulate(TUBE, P_PRESTRETCH, STEP, ts)
    replay = jaxdea.simulate(TUBE, jaxdea.PiecewiseLinear(ts, jnp.full_like(ts, P_PRESTRETCH)),
                             jaxdea.PiecewiseLinear(ts, jax.vmap(STEP)(ts)), ts)
    np.testing.assert_allclose(replay.radius, direct.radius, atol=1e-9)
