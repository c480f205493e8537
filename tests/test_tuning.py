"""Cost (30), the Fig. 14 sweep (εr dominates when the pre-stretch is
re-set; C1 when the nominal pressure is kept), and sharded = unsharded. The gradient of
cost (30) against finite differences and the tuners: tests/test_notebook.py (the
tutorial notebook on a short horizon)."""

import os
import subprocess
import sys

import jax.numpy as jnp
import numpy as np
import pytest

from jaxdea import Scenario, one_at_a_time_sweep, tracking_cost

SHORT = Scenario(duration=0.4)


def test_cost30_matches_its_definition():
    ts = jnp.linspace(0.0, 1.0, 1001)
    e = 2e-4 * jnp.ones_like(ts)  # |r - r*| = 2 units of 0.1 mm
    u = 1e4 * ts  # du/dt = 1e4 V/s
    # ∫ t·2 dt = 1 and ∫ (1e4)²/1e8 dt = 1
    assert float(tracking_cost(ts, e, 0 * e, u)) == pytest.approx(2.0, rel=1e-6)


@pytest.fixture(scope="module")
def sweeps():
    sc = Scenario(duration=1.0)
    return (one_at_a_time_sweep(scenario=sc, shard=False),
            one_at_a_time_sweep(scenario=sc, keep_pressure=True, shard=False))


def test_fig14_eps_r_dominates_with_reset_prestretch(sweeps):
    reset, keep = sweeps
    sse = reset["metrics"]["steady_state_error_m"]
    top = reset["labels"][int(np.argmax(sse))]
    assert top.startswith("eps_r"), dict(zip(reset["labels"], sse))
    np.testing.assert_allclose(reset["metrics"]["start_radius_m"], 0.0185, atol=1e-12)  # same start
    sse_k = keep["metrics"]["steady_state_error_m"]
    assert keep["labels"][int(np.argmax(sse_k))].startswith("C1")
    # keeping the nominal pressure, a 10 % change of C1 moves the start itself by ~1 mm
    start = dict(zip(keep["labels"], keep["metrics"]["start_radius_m"]))
    assert abs(start["C1 -10%"] - 0.0185) > 5e-4
    assert np.all(reset["metrics"]["stable"])


def test_sharded_sweep_equals_unsharded():
    """Over 4 host devices; equal to round-off (1e-14: XLA vectorises a shard of 2 and a
    batch of 6 differently)."""
    code = (
        "import numpy as np, jaxdea, jax\n"
        "from jaxdea._tuning import Scenario, one_at_a_time_sweep\n"
        "assert len(jax.devices()) == 4\n"
        "sc = Scenario(duration=0.2)\n"
        "a = one_at_a_time_sweep(scenario=sc, params=('C1', 'eps_r', 'rho_s'), shard=True)['metrics']\n"
        "b = one_at_a_time_sweep(scenario=sc, params=('C1', 'eps_r', 'rho_s'), shard=False)['metrics']\n"
        "for k in a: np.testing.assert_allclose(a[k], b[k], rtol=1e-12, atol=1e-18)\n"
        "print('identical')\n")
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4", JAX_PLATFORMS="cpu")
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0 and "identical" in r.stdout, r.stderr[-3000:]


def test_the_tuners_programs_hold_no_start_check_and_the_host_names_a_missing_start():
    """The tuner's cost and its value-and-gradient compile without the check of the start
    equilibrium (a host callback: JAX would not keep them in its persistent compilation
    cache); the host names a loop start without equilibrium, and `controller_cost`, `cost`
    and `cost_and_gradient` under a trace of the caller's still check it in the program."""
    import equinox as eqx

    import jaxdea
    from jaxdea._tuning import (
        _cost_and_grad_jit,
        _cost_jit,
        controller_cost,
        cost,
        cost_and_gradient,
        idapbc_gains,
    )
    from jaxdea._tuning._costs import check_loop_start
    from jaxdea.constants import MMHG, PAPER_CQ, PAPER_DELTA

    tube = jaxdea.Tube()
    x = jnp.log(jnp.asarray([PAPER_CQ, PAPER_DELTA]))
    args = (x, ("C_Q", "delta"), idapbc_gains, tube, tube, SHORT)
    for f in (_cost_jit, _cost_and_grad_jit):
        assert "callback" not in str(eqx.filter_make_jaxpr(f)(*args)[0])
    assert "callback" in str(eqx.filter_make_jaxpr(lambda lv: controller_cost(lv, *args[1:]))(x)[0])
    assert "callback" in str(eqx.filter_make_jaxpr(lambda lv: cost(lv, tube, scenario=SHORT))(x)[0])
    assert "callback" in str(eqx.filter_make_jaxpr(lambda lv: cost_and_gradient(lv, tube, scenario=SHORT))(x)[0])
    with pytest.raises(jaxdea.StaticsError, match="no equilibrium at P="):
        check_loop_start(tube, SHORT, 300 * MMHG)
    check_loop_start(tube, SHORT)  # the scenario's own start: its pre-stretch is an equilibrium
