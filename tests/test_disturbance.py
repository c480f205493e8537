"""Beyond the paper (issue 8): the nonlinear observer (EKF with a pressure offset),
pressure feed-forward, creep compensation and integral action (Remark 8)."""

import jax
import numpy as np
import pytest

import jaxdea
from jaxdea._campaigns import perturbed_tube
from jaxdea._control import (
    IDAPBC,
    ControlError,
    Luenberger,
    SampledController,
    SmoothStep,
    run_on_rig,
    simulate_closed_loop,
    step_metrics,
)
from jaxdea._observe import EKF
from jaxdea._rig import VirtualRig

MODEL = jaxdea.Tube()
R_SECOND = 0.01626  # the paper's second tube, section 5
MMHG = jaxdea.units.MMHG


def _tail_error(run, target, seconds=0.3):
    k = int(seconds * 1000)
    return float(np.mean(np.asarray(run.radius[-k:]) - target))


@pytest.fixture(scope="module")
def second_tube_runs():
    """The section 5 experiment at its largest step (+0.5 mm, 1 s reference), 3 s, on a
    ±10 % tube with the sensors' default noise: the paper's loop (linear Luenberger) and
    the nonlinear one (EKF with a pressure offset + creep-compensating IDA-PBC)."""
    plant = perturbed_tube(jax.random.key(17), 0.10)
    P = float(jaxdea.prestretch_pressure(plant, R_SECOND))
    rig = VirtualRig(tube=plant)
    R = R_SECOND + 0.5e-3
    ref = SmoothStep(R_SECOND, R, 0.0, 1.0)
    key = jax.random.key(0)
    lin = run_on_rig(rig, SampledController(IDAPBC(MODEL, ref, P), Luenberger.design(MODEL, R, P, rig.dt)), P, 3.0,
                     key=key)
    ekf = run_on_rig(rig, SampledController(IDAPBC(MODEL, ref, P, compensate_creep=True), EKF.design(MODEL)), P, 3.0,
                     key=key)
    true_state = run_on_rig(rig, SampledController(IDAPBC(MODEL, ref, P), None), P, 3.0, key=key)
    return {"lin": lin, "ekf": ekf, "true": true_state, "R": R, "P": P, "rig": rig}


def test_nonlinear_observer_removes_the_static_error(second_tube_runs):
    r = second_tube_runs
    e_lin, e_ekf = _tail_error(r["lin"], r["R"]), _tail_error(r["ekf"], r["R"])
    assert abs(e_lin) > 20e-6  # the paper's static error
    assert abs(e_ekf) * 10 <= abs(e_lin), (e_lin, e_ekf)
    assert abs(e_ekf) < 2e-6  # at the noise level of the laser (1 µm per sample)
    for name in ("lin", "ekf"):
        m = step_metrics(r[name])
        assert m["stable"] and not bool(np.any(r[name].tripped)), name


def test_the_static_error_is_the_model_not_the_observer(second_tube_runs):
    """Fed the true state, the paper's controller keeps a static error of the same order:
    the model is wrong (the ±10 % tube), which only a disturbance estimate removes."""
    r = second_tube_runs
    assert abs(_tail_error(r["true"], r["R"])) > 50e-6


def test_ekf_estimates_the_state_and_the_offset(second_tube_runs):
    r = second_tube_runs
    run = r["ekf"]
    # the estimated radius follows the true one to within the laser's noise
    err = np.asarray(run.estimates[:, 0] - run.states[:, 0])
    assert np.sqrt(np.mean(err[500:] ** 2)) < 1.5e-6
    # and the estimated charge gives the true electrode voltage to 1 % (εr differs: Q itself may not)
    ts = slice(1500, None)
    u_true = np.asarray(jax.vmap(r["rig"].tube.electrode_voltage)(run.states[ts]))
    u_est = np.asarray(jax.vmap(MODEL.electrode_voltage)(run.estimates[ts]))
    assert np.max(np.abs(u_est - u_true)) < 0.01 * np.max(u_true)


def test_ekf_recovers_a_known_pressure_offset():
    """Model = plant, but the controller believes the pressure is 4 mmHg lower than it is:
    the filter's offset converges to +4 mmHg and the radius to its target."""
    rig = VirtualRig(tube=MODEL)
    P_true = float(jaxdea.prestretch_pressure(MODEL, 0.0185))
    P_believed = P_true - 4 * MMHG
    R = 0.0188
    ref = SmoothStep(0.0185, R, 0.0, 0.3)
    ctl = SampledController(IDAPBC(MODEL, ref, P_believed, compensate_creep=True), EKF.design(MODEL))
    run = rig.run(3001, ctl, P_true, key=jax.random.key(1))  # the fixture's length: one compilation
    a = run.controller_states[0][0]  # the filter's augmented state per sample
    offset = np.asarray(a[:, -1]) * 100.0
    assert abs(np.mean(offset[-200:]) - 4 * MMHG) < 0.05 * 4 * MMHG
    assert abs(np.mean(np.asarray(run.true_radius[-200:])) - R) < 2e-6


@pytest.fixture(scope="module")
def pressure_step_runs():
    """Table 1 tube at the paper's large target 1.95 cm, true-state IDA-PBC; +10 mmHg
    pressure step (20 ms) at 1.0 s; with and without feed-forward of the measured pressure."""
    rig = VirtualRig(tube=MODEL)
    P0 = float(jaxdea.prestretch_pressure(MODEL, 0.0185))
    ref = SmoothStep(0.0185, 0.0195, 0.0, 0.3)
    P = SmoothStep(P0, P0 + 10 * MMHG, 1.0, 0.02)
    law = IDAPBC(MODEL, ref, P0)
    out = {}
    for ff in (False, True):
        out[ff] = run_on_rig(rig, SampledController(law, None, pressure_feedforward=ff), P, 2.2, key=jax.random.key(2))
    return out


def _shift(run):
    ts, R = np.asarray(run.ts), np.asarray(run.radius)
    return float(R[ts > 2.0].mean() - R[(ts > 0.8) & (ts < 1.0)].mean())


def test_pressure_feedforward_rejects_a_10_mmHg_step(pressure_step_runs):
    without, with_ff = _shift(pressure_step_runs[False]), _shift(pressure_step_runs[True])
    assert without > 300e-6  # the tube is soft: 10 mmHg moves it by most of a millimetre
    assert abs(with_ff) * 5 <= abs(without), (without, with_ff)
    for run in pressure_step_runs.values():
        assert not bool(np.any(run.tripped))


def test_feedforward_needs_idapbc():
    pid = jaxdea.PID(1e7, 0.0, 0.0, 0.0188)
    with pytest.raises(ControlError, match="IDA-PBC only"):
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
