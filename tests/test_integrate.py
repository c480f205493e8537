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


# --- the adaptive RODAS4 (jaxdea._rodas) -------------------------------------------------

from jaxdea import Rodas4  # noqa: E402
from jaxdea._rodas import MAX_STEPS, SUCCESS, rodas_solve  # noqa: E402

TS = np.linspace(0.0, 1.0, 11)


def _radau(rhs_np, ts, y0=(1.0, 1.0), **kw):
    return solve_ivp(rhs_np, (ts[0], ts[-1]), list(y0), method="Radau", rtol=1e-13, atol=1e-14, t_eval=ts,
                     **kw).y.T


@pytest.mark.parametrize("rtol", [1e-5, 1e-8])
def test_adaptive_meets_its_tolerance(rtol):
    """The error at the save times (dense output included) is of the order of the
    tolerance, and shrinks with it."""
    ref = _radau(NUMPY[f], TS)
    ys, stats = jax.jit(lambda z: rodas_solve(f, z, TS, None, rtol=rtol, atol=rtol))(jnp.array([1.0, 1.0]))
    assert int(stats.code) == SUCCESS
    err = np.abs(np.asarray(ys) - ref).max()
    assert err < 20 * rtol, err


def test_adaptive_lands_on_kinks_and_jumps():
    """A forcing whose slope jumps (a stop) and one that itself jumps at t = 0.5 (a jump
    stop: no stage of the step before it sees the new value)."""

    def jumped(t, z, args):
        return jnp.array([-2.0 * z[0] + jnp.where(t >= 0.5, 1.0, 0.0), -100.0 * (z[1] - z[0])])

    def jumped_np(t, z):
        return np.array([-2.0 * z[0] + (1.0 if t >= 0.5 else 0.0), -100.0 * (z[1] - z[0])])

    stops = jnp.array([0.5])
    ref = _radau(NUMPY[kinked], TS, max_step=0.01)
    ys, _ = rodas_solve(kinked, jnp.array([1.0, 1.0]), TS, None, stops=stops, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(ys, ref, atol=2e-8)
    # the jump: integrate the two halves separately for the reference
    first = _radau(jumped_np, TS[TS <= 0.5])
    second = _radau(jumped_np, TS[TS >= 0.5], y0=first[-1])
    ref = np.concatenate([first, second[1:]])
    ys, _ = rodas_solve(jumped, jnp.array([1.0, 1.0]), TS, None, stops=stops, jump_at_stop=jnp.array([True]),
                        rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(ys, ref, atol=2e-8)


def test_adaptive_failure_codes():
    _, stats = rodas_solve(f, jnp.array([1.0, 1.0]), TS, None, rtol=1e-10, atol=1e-10, max_steps=5)
    assert int(stats.code) == MAX_STEPS
    blowup = lambda t, z, args: z**2  # noqa: E731  (z' = z², z(0) = 1 blows up at t = 1)
    _, stats = rodas_solve(blowup, jnp.array([1.0]), jnp.array([0.0, 2.0]), None)
    assert int(stats.code) != SUCCESS


def test_adaptive_forward_derivative_matches_finite_differences():
    def final(a):
        g = lambda t, z, args: jnp.array([-a * z[0] + jnp.sin(3 * t), -1000.0 * (z[1] - z[0])])  # noqa: E731
        return rodas_solve(g, jnp.array([1.0, 0.5]), TS, None, rtol=1e-10, atol=1e-10)[0][-1]

    a, h = 1.3, 1e-5
    d = jax.jacfwd(final)(a)
    fd = (final(a + h) - final(a - h)) / (2 * h)
    np.testing.assert_allclose(d, fd, rtol=1e-6)


def test_diffrax_solver_matches_jaxdea_loop():
    import diffrax

    ys, _ = rodas_solve(f, jnp.array([1.0, 1.0]), TS, None, rtol=1e-8, atol=1e-8)
    sol = diffrax.diffeqsolve(diffrax.ODETerm(f), Rodas4(), 0.0, 1.0, None, jnp.array([1.0, 1.0]),
                              saveat=diffrax.SaveAt(ts=jnp.asarray(TS)),
                              stepsize_controller=diffrax.PIDController(rtol=1e-8, atol=1e-8))
    ref = _radau(NUMPY[f], TS)
    # both at their tolerance against the reference, and the same method
    assert np.abs(np.asarray(sol.ys) - ref).max() < 1e-6
    np.testing.assert_allclose(sol.ys, ys, atol=1e-6)


@pytest.mark.parametrize("freeze", [False, True])
def test_the_stage_loop_is_the_written_out_step(freeze, monkeypatch):
    """A RODAS4 step with its stages traced as a loop equals the written-out one, value and
    forward tangent, on the tube's stiff nonlinear vector field, to round-off (XLA may
    contract a product and a sum into one operation in one program and not the other)."""
    import jaxdea
    import jaxdea._integrate as integ

    tube = jaxdea.Tube()
    s = tube.state_scale()

    def rhs(t, z, args):
        return tube.vector_field(z * s, 14323.0, args * jnp.minimum(t / 0.02, 1.0)) / s

    z0 = jaxdea.equilibrium(tube, 14323.0, 0.0) / s

    def step(u):
        return integ.rosenbrock_step(rhs, 0.01, z0, 5e-4, u, "rodas4", freeze)

    out = {}
    for loop in (False, True):
        monkeypatch.setattr(integ, "STAGE_LOOP", loop)
        out[loop] = [np.asarray(v) for v in jax.jit(lambda u: jax.jvp(step, (u,), (1.0,)))(5e3)]
    for a, b in zip(out[False], out[True]):
        np.testing.assert_allclose(b, a, rtol=1e-13, atol=1e-13 * np.abs(a).max())
