"""The virtual rig: equals the plain simulation without noise, noise as configured,
reproducible seeds, the breakdown guard, the blocked syringe's P·V = const, vmap."""

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import MMHG, P_PRESTRETCH, TUBE

import jaxdea
from jaxdea import OpenLoop, Sensor, VirtualRig, perturbed_tube

N = 1500  # samples of every run here (one compilation for the module)
STEP = OpenLoop(jaxdea.rate_limited_step(5e3, t_on=0.2, rise=20e-3))
RIG = VirtualRig()


@pytest.fixture(scope="module")
def quiet_run():
    return RIG.noiseless().run(N, STEP, P_PRESTRETCH, key=jax.random.key(0))


@pytest.fixture(scope="module")
def noisy_run():
    return RIG.run(N, STEP, P_PRESTRETCH, key=jax.random.key(7))


def test_noiseless_rig_equals_plain_simulation(quiet_run):
    run = quiet_run
    # the applied voltage is the 1 kHz zero-order hold of the step
    u_expected = np.asarray(jax.vmap(STEP.voltage)(run.ts))
    np.testing.assert_allclose(np.asarray(run.voltage), u_expected, rtol=1e-14, atol=1e-10)
    hold = jaxdea.ZeroOrderHold(run.ts, run.voltage)
    tr = jaxdea.simulate(TUBE, P_PRESTRETCH, hold, run.ts, options=jaxdea.SolverOptions(rtol=1e-10, atol=1e-10))
    err_R = float(jnp.max(jnp.abs(run.radius - tr.radius)))
    err_i = float(jnp.max(jnp.abs(run.current - tr.current)))
    # RODAS4 with one 1 ms step per sample (measured: 2e-9 m, 2e-8 A)
    assert err_R < 1e-8, err_R
    assert err_i < 1e-7, err_i
    assert float(run.true_radius[-1] - run.true_radius[0]) > 5e-4  # it did move (~1 mm)
    np.testing.assert_array_equal(np.asarray(run.radius), np.asarray(run.true_radius))


def test_noise_statistics_match_configuration(quiet_run, noisy_run):
    dR = np.asarray(noisy_run.radius - quiet_run.true_radius)
    dP = np.asarray(noisy_run.pressure - quiet_run.true_pressure)
    di = np.asarray(noisy_run.current - quiet_run.true_current)
    for d, sensor in ((dR, RIG.radius_sensor), (dP, RIG.pressure_sensor), (di, RIG.current_sensor)):
        sd = float(sensor.noise)
        assert abs(d.mean()) < 4 * sd / np.sqrt(N)
        assert d.std() == pytest.approx(np.sqrt(sd**2 + float(sensor.resolution) ** 2 / 12), rel=0.08)
    # quantised to the sensor's resolution
    q = float(RIG.radius_sensor.resolution)
    np.testing.assert_allclose(np.asarray(noisy_run.radius) / q, np.round(np.asarray(noisy_run.radius) / q),
                               atol=1e-6)


def test_offset_and_quantisation():
    s = Sensor(noise=0.0, offset=0.5, resolution=0.25)
    np.testing.assert_allclose(s(jnp.array([1.0, 1.1, 1.2]), jnp.zeros(3)), [1.5, 1.5, 1.75])
    # gradients pass straight through the rounding
    assert float(jax.grad(lambda v: s(v, 0.0))(1.1)) == 1.0
    with pytest.raises(jaxdea.ParameterError, match="noise"):
        Sensor(noise=-1.0)


def test_same_seed_same_record_other_seed_differs(noisy_run):
    again = RIG.run(N, STEP, P_PRESTRETCH, key=jax.random.key(7))
    np.testing.assert_array_equal(np.asarray(again.radius), np.asarray(noisy_run.radius))
    other = RIG.run(N, STEP, P_PRESTRETCH, key=jax.random.key(8))
    assert not np.array_equal(np.asarray(other.radius), np.asarray(noisy_run.radius))


def test_breakdown_guard_fires_and_is_recorded():
    rig = eqx.tree_at(lambda r: r.breakdown_field, RIG, jnp.asarray(40e6))  # 40 V/µm
    run = rig.noiseless().run(N, STEP, P_PRESTRETCH)
    tripped = np.asarray(run.tripped)
    assert tripped.any() and not tripped[0]
    k = int(np.argmax(tripped))
    assert np.all(tripped[k:])  # latched for the rest of the run
    assert np.all(np.asarray(run.voltage)[k:] == 0.0)
    ha = float(TUBE.kinematics(run.states[k, 0]).ha)
    assert float(STEP.voltage(run.ts[k])) / ha > 40e6 >= float(run.voltage[k - 1]) / float(
        TUBE.kinematics(run.states[k - 1, 0]).ha)
    # the tube relaxes once the voltage is off
    assert float(run.true_radius[-1]) < float(run.true_radius[k]) - 2e-5
    assert abs(float(run.true_radius[-1] - run.true_radius[0])) < 1e-5


def test_blocked_syringe_follows_boyle():
    run = RIG.noiseless().run(N, STEP, P_PRESTRETCH, blocked=True)
    Va, Pa = float(RIG.air_volume), float(RIG.atmospheric_pressure)
    dV = jax.vmap(TUBE.swept_volume)(run.states[:, 0]) - TUBE.swept_volume(run.states[0, 0])
    PV = (np.asarray(run.true_pressure) + Pa) * (Va + np.asarray(dV))
    np.testing.assert_allclose(PV, PV[0], rtol=1e-13)
    assert float(run.true_pressure[-1]) < P_PRESTRETCH - 5 * MMHG  # expansion lowers P by mmHg
    np.testing.assert_allclose(np.asarray(run.pressure), np.asarray(run.true_pressure))
    # the swept volume's derivative is the pressure area S of the PH port
    for r in (0.0, 4e-3, 8e-3):
        assert float(jax.grad(TUBE.swept_volume)(r)) == pytest.approx(float(TUBE.surface(r)), rel=1e-12)


def test_vmap_over_tubes_and_keys(noisy_run):
    keys = jax.random.split(jax.random.key(1), 3)
    tubes = jax.vmap(lambda k: perturbed_tube(k, 0.05))(keys)
    runs = eqx.filter_vmap(lambda tube, key: RIG.with_tube(tube).run(N, STEP, P_PRESTRETCH, key=key))(tubes, keys)
    assert runs.radius.shape == (3, N)
    one_tube = jax.tree_util.tree_map(lambda x: x[1], tubes)
    one = RIG.with_tube(one_tube).run(N, STEP, P_PRESTRETCH, key=keys[1])
    np.testing.assert_allclose(np.asarray(runs.radius[1]), np.asarray(one.radius), rtol=0, atol=1e-12)


def test_perturbed_tube_spread():
    tube = perturbed_tube(jax.random.key(3), 0.1)
    for name in ("K1", "C1", "C3", "eta0", "eps_r", "rho_s", "rho_p"):
        ratio = float(getattr(tube.params, name) / getattr(TUBE.params, name))
        assert 0.9 <= ratio <= 1.1 and ratio != 1.0
    with pytest.raises(jaxdea.ParameterError, match="spread"):
        perturbed_tube(jax.random.key(0), 1.5)


def test_bad_rig_configuration():
    with pytest.raises(jaxdea.ParameterError, match="air_volume"):
        VirtualRig(air_volume=-1.0)
    with pytest.raises(jaxdea.ParameterError, match="substeps"):
        dataclasses.replace(RIG, substeps=0)
    with pytest.raises(jaxdea.ParameterError, match="n_samples"):
        RIG.run(0, STEP, P_PRESTRETCH)


def test_a_pressure_without_equilibrium_is_named_and_the_compiled_run_can_leave_the_check_out():
    """Beyond the limit point no radius holds the tube at u = 0: `run` and `run_on_rig`
    raise `StaticsError` from the host; under a trace the program checks it (a host
    callback), unless the caller checks the start itself (`check=False`: the run is NaN,
    and the program, with no callback, can be kept in JAX's persistent cache)."""
    P = 300 * MMHG
    with pytest.raises(jaxdea.StaticsError, match="no equilibrium at P=39996.7Pa"):
        RIG.run(10, STEP, P)
    law = jaxdea.IDAPBC(TUBE, jaxdea.SmoothStep(0.0185, 0.0188, 0.0, 0.05), P_PRESTRETCH)
    with pytest.raises(jaxdea.StaticsError, match="no equilibrium at P=39996.7Pa"):
        jaxdea.run_on_rig(RIG, jaxdea.SampledController(law, None), P, 0.01)

    def lowered(check):
        return jax.jit(lambda P: RIG.run(10, STEP, P, check=check).radius).lower(P).as_text()

    assert "callback" in lowered(True) and "callback" not in lowered(False)
    unchecked = jax.jit(lambda P: RIG.run(10, STEP, P, check=False).states)(P)
    assert bool(jnp.isnan(unchecked[0, 0]))  # the radius of no equilibrium


def test_breakdown_event_lands_in_the_record_metadata():
    from jaxdea._campaigns import Condition, run_condition

    rig = eqx.tree_at(lambda r: r.breakdown_field, RIG, jnp.asarray(40e6))
    cond = Condition("theta2-5kV", "theta2", float("nan"), 5e3, (N - 1) / 1000.0, blocked=True, t_on_s=0.2)
    res = run_condition(rig, cond, jax.random.key(0))
    assert res.summary["breakdown_trips"] == 1
    assert res.record.metadata["breakdown_guard"].startswith("tripped at t = 0.2")
    assert np.all(res.record.voltage[res.record.time > res.summary["breakdown_time_s"]] == 0.0)
