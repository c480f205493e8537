"""The numerics of the fast path: the written-out LU against LAPACK, the XLA:CPU option's
rules, and the hot loops compiled as one kernel each."""

import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import P_PRESTRETCH, TUBE

import jaxdea
from jaxdea import _xla
from jaxdea._control import _closed_loop
from jaxdea._integrate import LINALG, MAX_GROWTH
from jaxdea._linalg import growth, linear_solver, lu_factor, lu_solve, lu_solve_transpose


def _matrices():
    rng = np.random.default_rng(1)
    yield rng.standard_normal((7, 7))
    A = rng.standard_normal((5, 5))
    A[0, 0] = 0.0  # no LU without row exchanges
    yield A
    B = rng.standard_normal((6, 6))
    B[:3, :3] *= 1e-9  # small leading block: pivoting keeps the factors accurate
    yield B


@pytest.mark.parametrize("A", list(_matrices()))
def test_lu_solves_like_lapack(A):
    b = np.arange(1.0, A.shape[0] + 1)
    lu = jax.jit(lambda A: lu_factor(A))(jnp.asarray(A))
    x = lu_solve(lu, jnp.asarray(b))
    xt = lu_solve_transpose(lu, jnp.asarray(b))
    np.testing.assert_allclose(x, np.linalg.solve(A, b), rtol=1e-9, atol=0)
    np.testing.assert_allclose(xt, np.linalg.solve(A.T, b), rtol=1e-9, atol=0)


def test_pivoted_factors_under_vmap():
    """A batch of matrices, each with its own row exchanges (the permutation is a batched
    gather), solved as LAPACK solves each one."""
    rng = np.random.default_rng(3)
    A = rng.standard_normal((5, 6, 6))
    A[1, 0, 0] = 0.0
    A[2, :3, :3] *= 1e-9
    b = rng.standard_normal((5, 6))

    def both(A, b):
        lu = lu_factor(A)
        return lu_solve(lu, b), lu_solve_transpose(lu, b)

    x, xt = jax.jit(jax.vmap(both))(jnp.asarray(A), jnp.asarray(b))
    np.testing.assert_allclose(x, np.linalg.solve(A, b[..., None])[..., 0], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(xt, np.linalg.solve(np.swapaxes(A, 1, 2), b[..., None])[..., 0], rtol=1e-9,
                               atol=1e-12)


@pytest.mark.parametrize("A", list(_matrices()))
def test_default_solver_falls_back_to_pivoting_where_needed(A):
    """`"unrolled"` (the fixed steps' default) factorises without row exchanges and
    pivots where that would be unsound (a zero or tiny leading pivot): LAPACK's answer
    either way, inside a jitted function (the fallback is a `lax.cond`)."""
    b = np.arange(1.0, A.shape[0] + 1)
    x = jax.jit(lambda A, b: LINALG["unrolled"](A)[0](b))(jnp.asarray(A), jnp.asarray(b))
    np.testing.assert_allclose(x, np.linalg.solve(A, b), rtol=1e-9, atol=0)


def test_unpivoted_factorisation_reports_its_growth():
    """Without row exchanges a Rosenbrock matrix $1/(h\\gamma) - J$ with a large step can
    need an elimination that amplifies rounding errors; the unpivoted solver says so
    (for the adaptive solver to reject the step), and where it accepts it solves like
    LAPACK."""
    rng = np.random.default_rng(2)
    J = rng.standard_normal((7, 7))
    b = jnp.arange(1.0, 8.0)
    solve, sound = LINALG["unpivoted"](jnp.asarray(1e3 * np.eye(7) - J))  # a short step
    assert bool(sound)
    np.testing.assert_allclose(solve(b), np.linalg.solve(1e3 * np.eye(7) - J, b), rtol=1e-12)
    A = np.array(1e3 * np.eye(7) - J)
    A[0, 0] = 1e-12  # a near-zero leading pivot: the multipliers explode
    assert float(growth(lu_factor(jnp.asarray(A), pivot=False), jnp.asarray(A))) > MAX_GROWTH
    assert not bool(LINALG["unpivoted"](jnp.asarray(A))[1])
    A[0, 0] = 0.0
    assert not bool(LINALG["unpivoted"](jnp.asarray(A))[1])
    # partial pivoting keeps the growth small on the same matrix
    assert float(growth(lu_factor(jnp.asarray(A)), jnp.asarray(A))) < 2.0**6


def test_linear_solver_derivatives():
    """Forward and reverse derivatives through the solver (factors outside the
    derivative, custom_linear_solve's rule) equal those of a LAPACK solve."""
    A = jnp.asarray(next(_matrices()))
    b = jnp.arange(1.0, 8.0)

    def ours(A, b):
        return jnp.sum(jnp.sin(linear_solver(A)(b)))

    def lapack(A, b):
        return jnp.sum(jnp.sin(jnp.linalg.solve(A, b)))

    for argnums in (0, 1):
        np.testing.assert_allclose(jax.grad(ours, argnums)(A, b), jax.grad(lapack, argnums)(A, b), rtol=1e-9)
        np.testing.assert_allclose(jax.jacfwd(ours, argnums)(A, b), jax.jacfwd(lapack, argnums)(A, b), rtol=1e-9)


def test_xla_flag_composition():
    entry = f"{_xla.OPTION}={_xla.THRESHOLD}"
    assert _xla.with_option("") == f"--xla_backend_extra_options={entry}"
    assert _xla.with_option("--xla_force_host_platform_device_count=2") == \
        f"--xla_force_host_platform_device_count=2 --xla_backend_extra_options={entry}"
    assert _xla.with_option("--xla_backend_extra_options=a=1") == f"--xla_backend_extra_options=a=1,{entry}"


def _import_in_fresh_process(env, code="import jaxdea; print(jaxdea.XLA_OPTION)"):
    env = {**os.environ, **env}
    out = subprocess.run([sys.executable, "-W", "always", "-c", code], env=env, capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    return out.stdout.strip().splitlines()[-1], out.stderr


def test_xla_option_rules():
    """Set at import; the user's own value wins; an opt-out; a warning when too late."""
    clean = {"XLA_FLAGS": "", _xla.OPT_OUT: "1"}
    assert _import_in_fresh_process(clean)[0] == "set"
    assert _import_in_fresh_process({**clean, "XLA_FLAGS": f"--xla_backend_extra_options={_xla.OPTION}=5"})[0] == "user"
    assert _import_in_fresh_process({**clean, _xla.OPT_OUT: "0"})[0] == "opted-out"
    late, err = _import_in_fresh_process(
        clean, "import jax.numpy as jnp; jnp.zeros(1).block_until_ready(); import jaxdea; print(jaxdea.XLA_OPTION)")
    assert late == "too-late" and "could not be raised" in err


def test_cpu_device_rules():
    """One CPU device per core unless asked otherwise; the user's own count wins; too late
    once JAX's backend started; a malformed request names itself."""
    code = "import jax, jaxdea; print(jaxdea.CPU_DEVICES, len(jax.devices()))"
    clean = {"XLA_FLAGS": "", "JAX_NUM_CPU_DEVICES": "-1", _xla.OPT_OUT: "0"}
    assert _import_in_fresh_process({**clean, _xla.DEVICES_ENV: "3"}, code)[0] == "set 3"
    assert _import_in_fresh_process({**clean, _xla.DEVICES_ENV: "1"}, code)[0] == "single 1"
    assert _import_in_fresh_process({**clean, "JAX_NUM_CPU_DEVICES": "2", _xla.DEVICES_ENV: "3"}, code)[0] == "user 2"
    late = "import jax, jax.numpy as jnp; jnp.zeros(1).block_until_ready(); " + code
    assert _import_in_fresh_process({**clean, _xla.DEVICES_ENV: "3"}, late)[0] == "too-late 1"
    assert _xla.requested_devices(None) == _xla.requested_devices("auto") == _xla.cores() >= 1
    with pytest.raises(ValueError, match="JAXDEA_CPU_DEVICES='two'.*whole number"):
        _xla.requested_devices("two")
    with pytest.raises(ValueError, match="'0'"):
        _xla.requested_devices("0")


def test_compilation_cache_rules(tmp_path):
    """The command line's compilation cache: an opt-out, a folder from the environment,
    and a folder the user configured wins."""
    mine, other = tmp_path / "mine", tmp_path / "other"
    code = f"""
import os, jax, jaxdea
from jaxdea._cache import ENV
os.environ[ENV] = "0"
assert jaxdea.enable_compilation_cache() is None and not jax.config.jax_compilation_cache_dir
os.environ[ENV] = {str(mine)!r}
assert jaxdea.enable_compilation_cache() == {str(mine)!r} == jax.config.jax_compilation_cache_dir
os.environ[ENV] = {str(other)!r}
assert jaxdea.enable_compilation_cache() == {str(mine)!r}
print("ok")
"""
    assert _import_in_fresh_process({}, code)[0] == "ok"
    assert mine.is_dir() and not other.exists()


def _loops(fn, *args):
    return _xla.loops_outside_kernels(jax.jit(fn).lower(*args).compile().as_text())


needs_option = pytest.mark.skipif(jaxdea.XLA_OPTION not in ("set", "user"),
                                  reason="XLA:CPU's small-loop option is not in effect in this process")


@needs_option
def test_hot_loops_compile_to_one_kernel():
    """The rig's sample loop, the continuous closed loop and the adaptive solve: every
    while loop of each compiled program is one XLA:CPU kernel (no custom call inside)."""
    rig = jaxdea.VirtualRig()
    step = jaxdea.OpenLoop(jaxdea.rate_limited_step(4e3, 0.01, 0.02))
    n, bad = _loops(lambda key: rig.run(50, step, P_PRESTRETCH, key=key).radius, jax.random.key(0))
    assert n >= 1 and bad == 0, (n, bad)

    ref = jaxdea.SmoothStep(0.0185, 0.0188, 0.0, 0.05)
    law = jaxdea.IDAPBC(TUBE, ref, P_PRESTRETCH)
    for rtol in (None, 1e-7):
        n, bad = _loops(lambda x0: _closed_loop(TUBE, law, jaxdea.Constant(P_PRESTRETCH), 51, 1e-3, 2, x0, None,
                                                "rodas4", rtol=rtol).radius,
                        jaxdea.equilibrium(TUBE, P_PRESTRETCH, 0.0))
        assert n >= 1 and bad == 0, (rtol, n, bad)

    n, bad = _loops(lambda x0: jaxdea.simulate(TUBE, P_PRESTRETCH, jaxdea.rate_limited_step(4e3, 0.0, 0.02),
                                               jnp.linspace(0.0, 0.1, 11), x0=x0).radius,
                    jaxdea.equilibrium(TUBE, P_PRESTRETCH, 0.0))
    assert n >= 1 and bad == 0, (n, bad)
