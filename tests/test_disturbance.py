"""Beyond the paper (issue 8): the nonlinear observer (EKF with a pressure offset),
pressure feed-forward, creep compensation and integral action (Remark 8)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxdea
from jaxdea import (
    EKF,
    IDAPBC,
    ControlError,
    SampledController,
    SmoothStep,
    VirtualRig,
    simulate_closed_loop,
)

MODEL = jaxdea.Tube()
R_SECOND = 0.01626  # the paper's second tube, section 5
MMHG = jaxdea.units.MMHG


def _tail_error(run, target, seconds=0.3):
    k = int(seconds * 1000)
    return float(np.mean(np.asarray(run.radius[-k:]) - target))


# The must-shows of issue 8 on the second tube (EKF vs linear observer, >= 10x) and on the
# +10 mmHg pressure step (feed-forward, >= 5x) are checked on the quick reproduce run
# (tests/test_reproduce.py::test_beyond_the_paper_sections): one run of each there.


def test_ekf_recovers_a_known_pressure_offset_and_the_state():
    """Model = plant, but the controller believes the pressure is 4 mmHg lower than it is:
    the filter's offset converges to +4 mmHg, the radius to its target, and the estimates
    follow the true state (radius to the laser's noise, electrode voltage to 1 %)."""
    rig = VirtualRig(tube=MODEL)
    P_true = float(jaxdea.prestretch_pressure(MODEL, 0.0185))
    P_believed = P_true - 4 * MMHG
    R = 0.0188
    ref = SmoothStep(0.0185, R, 0.0, 0.3)
    ctl = SampledController(IDAPBC(MODEL, ref, P_believed, compensate_creep=True), EKF.design(MODEL))
    run = rig.run(1501, ctl, P_true, key=jax.random.key(1))
    a = run.controller_states[0][0]  # the filter's augmented state per sample
    offset = np.asarray(a[:, -1]) * 100.0
    assert abs(np.mean(offset[-200:]) - 4 * MMHG) < 0.05 * 4 * MMHG
    assert abs(np.mean(np.asarray(run.true_radius[-200:])) - R) < 2e-6
    x_hat = np.asarray(run.controller_states[2])
    err = x_hat[300:, 0] - np.asarray(run.states[300:, 0])
    assert np.sqrt(np.mean(err**2)) < 1.5e-6
    u_true = np.asarray(jax.vmap(MODEL.electrode_voltage)(run.states[300:]))
    u_est = np.asarray(jax.vmap(MODEL.electrode_voltage)(jnp.asarray(x_hat[300:])))
    assert np.max(np.abs(u_est - u_true)) < 0.01 * np.max(u_true)
    assert not bool(np.any(run.tripped))


def test_feedforward_needs_idapbc():
    pid = jaxdea.PID(1e7, 0.0, 0.0, 0.0188)
    with pytest.raises(ControlError, match="uses a measured pressure"):
        SampledController(pid, None, pressure_feedforward=True)


def test_integral_action_rejects_a_matched_voltage_disturbance():
    """Remark 8: a 200 V amplifier offset moves the paper's loop by > 100 µm; with the
    integral of the passive output y_d the error returns to that of the undisturbed loop."""
    R0, R = 0.0185, 0.0188
    P0 = float(jaxdea.prestretch_pressure(MODEL, R0))
    ref = SmoothStep(R0, R, 0.0, 0.3)
    k_i = IDAPBC.integral_gain(MODEL, R)
    kw = dict(u_limits=(0.0, 10e3))  # as the CLI runs it
    plain = simulate_closed_loop(MODEL, IDAPBC(MODEL, ref, P0), P0, 2.0, voltage_disturbance=200.0, **kw)
    integ = simulate_closed_loop(MODEL, IDAPBC(MODEL, ref, P0, k_i=k_i), P0, 2.0, voltage_disturbance=200.0, **kw)
    clean = simulate_closed_loop(MODEL, IDAPBC(MODEL, ref, P0, k_i=k_i), P0, 2.0, voltage_disturbance=0.0, **kw)
    e = {k: float(v.radius[-1] - R) for k, v in (("plain", plain), ("integral", integ), ("clean", clean))}
    assert e["plain"] > 100e-6
    assert abs(e["integral"] - e["clean"]) < 3e-6, e


def test_observer_and_integral_settings_are_checked():
    with pytest.raises(ControlError, match="k_i"):
        IDAPBC(MODEL, 0.0188, 14000.0, k_i=-1.0)
    with pytest.raises(jaxdea.ParameterError, match="offset_noise"):
        EKF.design(MODEL, offset_noise=0.0)


def test_cli_control_refuses_options_that_cannot_work(tmp_path, capsys):
    from jaxdea.cli import main

    for argv, msg in ((["--mode", "rig", "--observer", "luenberger", "--compensate-creep"], "needs estimates"),
                      (["--mode", "rig", "--voltage-offset", "200V"], "continuous-mode disturbance"),
                      (["--controller", "pid", "--pressure-feedforward"], "IDA-PBC options")):
        assert main(["control", *argv, "--out", str(tmp_path / "x.csv")]) == 2
        assert msg in capsys.readouterr().err
