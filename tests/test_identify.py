"""Identification through the replay: the replay reproduces the rig, each stage
recovers what its records determine, and names what they cannot."""

import dataclasses

import equinox as eqx
import jax
import numpy as np
import pytest

import jaxdea
from jaxdea import Record, VirtualRig, fit_stage, perturbed_tube
from jaxdea._campaigns import Condition, run_condition
from jaxdea._identify import (
    _smoothed_pressure,
    experiment_from_record,
    replay,
    smoothed_pressure,
    static_start,
    substeps_for,
)
from jaxdea.cli import main
from jaxdea.constants import P_ATM

# a true tube with two creep branches (Table 1's 0.21 s and 0.67 ms ones), ±10 % off
BASE = jaxdea.Tube(dataclasses.replace(jaxdea.TubeParams(), k=jax.numpy.array([610.0, 1760.0]),
                                       eta=jax.numpy.array([130.0, 1.18])))
TRUE = perturbed_tube(jax.random.key(11), 0.1, BASE)


@pytest.fixture(scope="module")
def records():
    rig = VirtualRig(tube=TRUE).noiseless()
    step = Condition("theta2-5kV", "theta2", float("nan"), 5e3, 1.2, blocked=True, t_on_s=0.2)
    ramp = Condition("theta1-ramp", "theta1", 110 * jaxdea.units.MMHG, 0.0, 12.0, blocked=False, sample_rate_hz=50.0)
    return {c.campaign: run_condition(rig, c, jax.random.key(0)).record for c in (step, ramp)}


def with_params(**scaled):
    p = TRUE.params
    return jaxdea.Tube(dataclasses.replace(p, **{k: getattr(p, k) * v for k, v in scaled.items()}), TRUE.geometry)


def test_replay_reproduces_the_rig(records):
    for rec, tol in ((records["theta2"], 1e-12), (records["theta1"], 1e-7)):
        e = experiment_from_record(rec, fit_rate=None)
        R, i = jax.jit(replay, static_argnums=2)(TRUE, e, substeps_for(e.ts, 1e-3))
        # the blocked syringe's gas law is closed in the replay as on the rig: the same
        # integrator on the same coupled system (the ramp's pressure is a fitted polynomial)
        assert float(np.max(np.abs(np.asarray(R) - rec.radius))) < tol


def test_rho_stage_recovers_series_resistivity_and_flags_leakage(records):
    fit = fit_stage("rho", [records["theta2"]], with_params(rho_s=1.2, rho_p=0.8), jacobian="frozen")
    assert float(fit.params.rho_s / TRUE.params.rho_s) == pytest.approx(1.0, abs=5e-3)
    assert fit.unidentifiable == ["rho_p"]  # TΩ leakage leaves no trace in 1 s
    assert fit.loss < 1.0  # noise-free: the fit is exact


def test_theta2_stage_recovers_eps_r_and_the_slow_branch(records):
    start = with_params(eta0=1.2, eps_r=0.9, k=np.array([1.1, 0.9]), eta=np.array([0.9, 1.1]))
    # the frozen-Jacobian path (the reproduce run's; the other stages' tests take the exact one)
    fit = fit_stage("theta2", [records["theta2"]], start, max_steps=25, bootstrap=8, seed=3, jacobian="frozen")
    err = {lab: abs(float(np.exp(t)) / v - 1) for lab, t, v in zip(
        fit.labels, fit.theta, [TRUE.params.eta0, *TRUE.params.k, *TRUE.params.eta, TRUE.params.eps_r])}
    std = dict(zip(fit.labels, fit.std))
    for lab in ("eps_r", "k1", "eta1"):
        assert err[lab] < 5e-3, (lab, err, std)
    # every parameter the fit calls determined is recovered within 3 of its standard errors (+0.1 %)
    for lab in fit.labels:
        if lab not in fit.unidentifiable:
            assert err[lab] < 3 * std[lab] + 1e-3, (lab, err[lab], std[lab])
    # the reported uncertainties are what the noise does: 8 refits of the fitted model's
    # output plus fresh 1 µm noise scatter as the Gauss-Newton standard errors say
    # (8 refits: a sample std within 0.47-1.5 of the true one 95 % of the time)
    # closed on the simulated radius (the joint refinement's replay), from that fit: it
    # stays, and the syringe's pressure level is fitted beside it (noise-free: the regression's)
    closed = fit_stage("theta2", [records["theta2"]], jaxdea.Tube(fit.params, TRUE.geometry), max_steps=5,
                       jacobian="frozen", syringe="closed")
    assert closed.loss < 1.0 and float(closed.params.eps_r / TRUE.params.eps_r) == pytest.approx(1.0, abs=1e-4)
    (off,) = closed.pressure_offsets.values()
    assert abs(off["offset_Pa"]) < 4 * off["std_Pa"] + 1e-6, off
    # and the law's slope beside it (noise-free: the regression's, to its floor)
    assert abs(off["slope"]) < 4 * off["slope_std"] + 1e-8, off
    assert fit.pressure_offsets is None  # the input replay has no level to fit
    boot = fit.bootstrap
    determined = [lab for lab in fit.labels if lab not in fit.unidentifiable]
    assert len(determined) >= 3, fit.unidentifiable
    z = (np.asarray(boot["theta"]) - fit.theta) / fit.std
    idx = [fit.labels.index(lab) for lab in determined]
    assert np.all(np.abs(z[:, idx]) < 4.5), z[:, idx]
    assert 0.55 < float(np.sqrt(np.mean(z[:, idx] ** 2))) < 1.6, z[:, idx]
    for lab in determined:
        assert 0.3 < boot["ratio_to_gauss_newton"][lab] < 2.2, (lab, boot["ratio_to_gauss_newton"])


def test_theta1_stage_fits_the_ramp_and_flags_k1(records):
    fit = fit_stage("theta1", [records["theta1"]], with_params(K1=1.2, C1=1.1, C2=0.9, C3=1.1),
                    max_step=2e-2, max_steps=15)
    assert fit.loss < fit.history[0] * 1e-4
    assert "K1" in fit.unidentifiable  # the longitudinal spring carries ~0.1 % of the load
    assert float(fit.params.C1 / TRUE.params.C1) == pytest.approx(1.0, abs=0.02)
    # the smoothed ramp's polynomial is a nuisance of the fit (its sensor information as rows):
    # on the noise-free ramp its correction stays within the pressure's 1 Pa quantisation
    (ramp_fit,) = fit.pressure_offsets.values()
    assert len(ramp_fit["ramp_coefficients_Pa"]) >= 2 and ramp_fit["ramp_correction_rms_Pa"] < 1.0, ramp_fit
    # from the static force balance's Yeoh constants, in linear coordinates (the command
    # line's default): a closer start, the same optimum
    quick = fit_stage("theta1", [records["theta1"]], with_params(K1=1.2, C1=1.1, C2=0.9, C3=1.1),
                      max_step=2e-2, max_steps=15, static=True, coordinates="auto")
    print(f"log: {fit.history[0]:.4g} -> {fit.loss:.4g} in {fit.iterations}; "
          f"static: {quick.history[0]:.4g} -> {quick.loss:.4g} in {quick.iterations}")
    assert quick.history[0] < fit.history[0] * 1e-2
    assert quick.loss < max(2 * fit.loss, fit.history[0] * 1e-6)
    assert float(quick.params.C1 / TRUE.params.C1) == pytest.approx(1.0, abs=0.02)


class GaussNewton(jaxdea.AbstractOptimiser):
    """Gauss–Newton with a fixed Marquardt damping and step halving: an optimiser a user
    adds in one Module."""

    damping: float = 1e-3

    def minimise(self, res, jac, theta0, *, max_steps, tol=1e-2, history=None, progress=None, label="fit"):
        theta = jax.numpy.asarray(theta0)
        r = np.asarray(res(theta))
        history = [float(r @ r)] if history is None else history
        for k in range(max_steps):
            J = np.asarray(jac(theta))
            A = J.T @ J
            step = -np.linalg.solve(A + self.damping * np.diag(np.diag(A)), J.T @ r)
            if float(np.sum((J @ step) ** 2)) < tol:
                return jaxdea.Minimum(theta, k, "converged")
            for _ in range(20):
                cand = theta + step
                r_c = np.asarray(res(cand))
                if np.isfinite(r_c @ r_c) and r_c @ r_c < history[-1]:
                    break
                step = step / 2
            theta, r = cand, r_c
            history.append(float(r @ r))
        return jaxdea.Minimum(theta, max_steps, "ran out of steps")


def test_a_new_optimiser_is_one_module(records):
    start = with_params(K1=1.2, C1=1.1, C2=0.9, C3=1.1)
    fit = fit_stage("theta1", [records["theta1"]], start, max_steps=15, optimizer=GaussNewton(),
                    replay=jaxdea.ReplayOptions(max_step=2e-2))
    assert fit.loss < fit.history[0] * 1e-4, fit.stop_reason
    assert float(fit.params.C1 / TRUE.params.C1) == pytest.approx(1.0, abs=0.02)


class Runaway(jaxdea.AbstractOptimiser):
    """An optimiser that diverges: it doubles a step along the least determined direction
    (the Jacobian's smallest singular vector) without looking at the loss."""

    def minimise(self, res, jac, theta0, *, max_steps, tol=1e-2, history=None, progress=None, label="fit"):
        direction = np.linalg.svd(np.asarray(jac(theta0)))[2][-1]
        direction = direction * np.sign(direction[np.argmax(np.abs(direction))])
        return jaxdea.Minimum(jax.numpy.asarray(theta0) + 2.0**max_steps * direction, max_steps, "ran out of steps")


def test_a_fit_that_ends_past_a_finite_parameter_names_it(records):
    # ρ_p, the leakage the step leaves no trace of, runs off until exp(log ρ_p) overflows
    message = r"stage rho: the fit ended \(ran out of steps\) where rho_p \(log value .*\) is not a finite number"
    with pytest.raises(jaxdea.FitError, match=message):
        fit_stage("rho", [records["theta2"]], with_params(rho_s=1.2, rho_p=0.8), jacobian="frozen",
                  optimizer=Runaway(), max_steps=11)


def test_the_replay_options_are_one_object_or_keywords_not_both(records):
    with pytest.raises(jaxdea.JaxdeaError, match="unknown jacobian 'adjoint'"):
        jaxdea.ReplayOptions(jacobian="adjoint")
    with pytest.raises(jaxdea.JaxdeaError, match="sigma_radius=0.0: give a positive"):
        jaxdea.ReplayOptions(sigma_radius=0.0)
    with pytest.raises(jaxdea.JaxdeaError, match="replay= and max_step= given together"):
        fit_stage("theta1", [records["theta1"]], TRUE, replay=jaxdea.ReplayOptions(), max_step=2e-2)


def test_stage_needs_the_right_records(records, tmp_path):
    with pytest.raises(jaxdea.RecordError, match="stage theta1 needs"):
        fit_stage("theta1", [records["theta2"]], TRUE)
    rec = dataclasses.replace(records["theta2"], columns={k: v for k, v in records["theta2"].columns.items()
                                                          if k != "current_A"})
    with pytest.raises(jaxdea.RecordError, match="no current_A column"):
        fit_stage("rho", [rec], TRUE)
    path = tmp_path / "nocurrent.csv"
    jaxdea.write_record(path, rec)
    assert main(["identify", str(path), "--stage", "rho", "--out", str(tmp_path / "p.json")]) == 2


def test_syringe_pressure_removes_the_sensor_noise():
    """A noisy blocked-syringe record: the gas-law pressure the replay uses is far closer
    to the true pressure than the sensor, whose noise would enter the replay as input."""
    from jaxdea._identify import syringe_pressure

    rig = VirtualRig(tube=TRUE)
    step = Condition("theta2-5kV", "theta2", float("nan"), 5e3, 1.2, blocked=True, t_on_s=0.2)
    cr = run_condition(rig, step, jax.random.key(3))
    true_P = np.asarray(cr.run.true_pressure)
    sensor = float(np.std(cr.record.pressure - true_P))
    fitted = float(np.sqrt(np.mean((syringe_pressure(cr.record) - true_P) ** 2)))
    assert sensor == pytest.approx(float(rig.pressure_sensor.noise), rel=0.1)
    # the floor is the laser's 1 µm noise through dP/dR (~1 Pa/µm on this step): ~10x below the sensor
    assert fitted < 0.15 * sensor
    assert float(np.ptp(true_P)) > 20 * sensor  # the step really moves the pressure
    e = experiment_from_record(cr.record, fit_rate=None)  # "auto": blocked records close the gas law in the replay
    assert e.closed_syringe
    # the law's slope (the syringe's stiffness) against the true air's, (P_b + P_atm) V_a:
    # within 4 of the regression's standard error, which the fits use as its prior row
    b_true = 1.0 / ((float(true_P[0]) + P_ATM) * float(rig.air_volume))
    assert 1e-4 < float(e.slope_std) < 1e-2, float(e.slope_std)
    assert abs(float(e.gas[1]) / b_true - 1) < 4 * float(e.slope_std), (float(e.gas[1]) / b_true - 1,
                                                                        float(e.slope_std))
    np.testing.assert_allclose(np.asarray(e.pressure), syringe_pressure(cr.record))
    with pytest.raises(jaxdea.JaxdeaError, match="pressure="):
        experiment_from_record(cr.record, pressure="filtered")
    # replayed with the true tube: the law evaluated at the measured radius feeds the laser's
    # noise back as a pressure input (correlated residuals); closed on the simulated radius,
    # the residuals are the sensor's white noise (measured: rms 1.15 / 1.04, lag-1 0.23 / 0.02)
    rep = jax.jit(replay, static_argnums=2)
    stats = {}
    for mode in ("syringe", "gas-law"):
        em = experiment_from_record(cr.record, pressure=mode, fit_rate=None)
        R, _ = rep(TRUE, em, substeps_for(em.ts, 1e-3))
        res = (np.asarray(R) - cr.record.radius) / float(rig.radius_sensor.noise)
        stats[mode] = (float(np.sqrt(np.mean(res ** 2))), float(np.corrcoef(res[:-1], res[1:])[0, 1]))
    assert stats["gas-law"][1] < 0.1 < 0.15 < stats["syringe"][1], stats
    assert stats["gas-law"][0] < 1.08 and stats["syringe"][0] > stats["gas-law"][0] + 0.05, stats
    # the replay starts at rest on the fitted law, whatever the first (noisy) pressure sample:
    # a start that followed it would begin every record with a transient of its own
    e = experiment_from_record(cr.record, fit_rate=None)
    R0, _ = rep(TRUE, e, 1)
    for dP in (-3.0 * sensor, 3.0 * sensor):
        R1, _ = rep(TRUE, dataclasses.replace(e, pressure=e.pressure.at[0].add(dP)), 1)
        assert float(np.max(np.abs(np.asarray(R1) - np.asarray(R0)))) < 1e-12


def test_smoothed_pressure_of_a_ramp_averages_the_sensor_noise():
    """A noisy Θ1 ramp: the polynomial the replay takes for the pressure is ~√N closer
    to the true pressure than the sensor; a ramp with a kink falls back to the filter."""
    rig = VirtualRig(tube=TRUE)
    ramp = Condition("theta1-ramp", "theta1", 110 * jaxdea.units.MMHG, 0.0, 12.0, blocked=False, sample_rate_hz=50.0)
    cr = run_condition(rig, ramp, jax.random.key(5))
    true_P = np.asarray(cr.run.true_pressure)
    sensor = float(np.std(cr.record.pressure - true_P))
    err = float(np.sqrt(np.mean((smoothed_pressure(cr.record) - true_P) ** 2)))
    assert err < 0.15 * sensor, (err, sensor)  # 601 samples: a line through them is ~25x better
    # a kinked ramp (up, then held): no low-degree polynomial fits it; the 1 s filter does
    kinked = np.where(true_P > 0.5 * true_P[-1], 0.5 * true_P[-1], true_P)
    noise = np.asarray(cr.record.pressure) - true_P
    rec = dataclasses.replace(cr.record, columns={**cr.record.columns, "pressure_Pa": kinked + noise})
    err_k = float(np.sqrt(np.mean((smoothed_pressure(rec) - kinked) ** 2)))
    assert err_k < 0.5 * sensor, (err_k, sensor)
    assert _smoothed_pressure(rec)[1] is None  # the filter: no polynomial for a fit to correct


def test_the_ramp_pressure_information_matches_its_scatter():
    """The information `_smoothed_pressure` gives a fit on the polynomial's coefficients
    (rows R/σ_P, the nuisance prior of `fit_stage(ramp_pressure=True)`) says how far the
    smoothed input is from the true pressure: over 300 sensor-noise draws the error at the
    ramp's top, in units of its stated standard error, has rms ~1."""
    rig = VirtualRig(tube=TRUE)
    ramp = Condition("theta1-ramp", "theta1", 110 * jaxdea.units.MMHG, 0.0, 12.0, blocked=False, sample_rate_hz=50.0)
    rec = run_condition(rig.noiseless(), ramp, jax.random.key(5)).record
    true_P = np.asarray(rec.pressure)
    rng = np.random.default_rng(7)
    z = []
    for _ in range(300):
        noisy = np.round(true_P + 13.3 * rng.standard_normal(true_P.size))  # the rig's sensor: 13.3 Pa, 1 Pa steps
        P, A, info = _smoothed_pressure(dataclasses.replace(rec, columns={**rec.columns, "pressure_Pa": noisy}))
        cov = np.linalg.inv(info.T @ info)
        z.append((P[-1] - true_P[-1]) / np.sqrt(A[-1] @ cov @ A[-1]))
    assert 0.85 < float(np.sqrt(np.mean(np.square(z)))) < 1.15, np.sqrt(np.mean(np.square(z)))


def test_fixed_names_are_checked(records):
    with pytest.raises(jaxdea.JaxdeaError, match="not parameter names"):
        fit_stage("theta1", [records["theta1"]], TRUE, fixed=("K2",))
    with pytest.raises(jaxdea.JaxdeaError, match="every parameter is fixed"):
        fit_stage("rho", [records["theta2"]], TRUE, fixed=("rho_s", "rho_p"))


def test_reduced_truth_folds_fast_branches_into_eta0_and_merges_equal_time_constants():
    from jaxdea._identify import reduced_truth

    truth = jaxdea.TubeParams()  # τ = 4.25 s, 0.21 s, 4.36 s, 0.67 ms
    fitted = dataclasses.replace(truth, k=jax.numpy.array([600.0, 1700.0]), eta=jax.numpy.array([125.0, 7300.0]))
    red = reduced_truth(truth, fitted)
    assert red["eta0"] == pytest.approx(59.20 + 1.18)  # the 0.67 ms branch is a dashpot at 1 kHz
    assert red["folded_into_eta0"] == [3]
    assert red["groups"] == [[1], [0, 2]]
    np.testing.assert_allclose(red["k"], [610.0, 1140.0 + 550.0])
    np.testing.assert_allclose(red["eta"], [130.0, 4840.0 + 2400.0])
    assert 1.0 < red["tau_spread"][1] < 1.03 and red["tau_spread"][0] == 1.0
    # a fit with its own fast branch folds nothing into η0
    own = dataclasses.replace(truth, k=jax.numpy.array([1700.0]), eta=jax.numpy.array([1.0]))
    assert reduced_truth(truth, own)["eta0"] == pytest.approx(59.20)


def test_the_order_loop_grows_a_new_time_scale_and_splits_a_near_one():
    from jaxdea._identify import _BRANCH_LADDER, _grow

    t1 = jaxdea.TubeParams()
    k, eta = _grow([], [], _BRANCH_LADDER[0])  # the 4.4 s branch, from Table 1 scaled (not a fitted value)
    k, eta = _grow(k, eta, _BRANCH_LADDER[1])  # 0.21 s: no fitted branch within a factor 2, added
    np.testing.assert_allclose(k, [550.0 * 1.2, 610.0 * 1.2])
    np.testing.assert_allclose(eta, [2400.0 * 0.8, 130.0 * 0.8])
    # the third, Table 1's 4.2 s, lies within a factor 2 of a fitted 4.1 s branch: that one
    # is split (half the stiffness each, τ × 0.85 and × 1.15), its total stiffness kept
    k3, eta3 = _grow([1700.0, 580.0], [1700.0 * 4.1, 120.0], _BRANCH_LADDER[2])
    np.testing.assert_allclose(k3, [850.0, 580.0, 850.0])
    np.testing.assert_allclose(np.asarray(eta3) / np.asarray(k3), [4.1 * 0.85, 120.0 / 580.0, 4.1 * 1.15])
    # the fourth, 0.67 ms, is a new time scale again
    k4, eta4 = _grow(k3, eta3, _BRANCH_LADDER[3])
    assert k4[-1] == pytest.approx(float(t1.k[3]) * 1.2) and len(k4) == 4


def test_linear_coordinates_round_trip_and_refuse_the_outside_of_the_yeoh_cone(records):
    from jaxdea._identify import Layout, fit_values, relative_std

    p = TRUE.params
    lay = Layout(("K1", "Ca", "Cb", "Cg", "eps_r"), p.n_branches, "linear")
    assert lay.labels == ["K1", "C1", "C2", "C3", "eps_r"]
    th = lay.to_theta(p)
    back = lay.from_theta(th, p)
    for k in ("K1", "C1", "C2", "C3", "eps_r"):
        assert float(getattr(back, k)) == pytest.approx(float(getattr(p, k)), rel=1e-12)
    np.testing.assert_allclose(fit_values(th, lay.scales()),
                               [float(p.K1), float(p.C1), float(p.C2), float(p.C3), float(p.eps_r)], rtol=1e-12)
    assert bool(lay.feasible(th, p))
    for i, v in ((0, -0.1), (3, -0.1), (2, -0.5)):  # K1 < 0, C3 < 0, C2 > 0
        assert not bool(lay.feasible(th.at[i].set(v), p))
    assert not bool(lay.feasible(th.at[1].set(0.1), p))  # C1 below C2²/(4 C3): Cγ < 0, W < 0 somewhere
    # relative errors: σ of a linear coordinate over its value, σ of a log one as it is
    np.testing.assert_allclose(relative_std(th, np.full(5, 0.01), lay.scales())[[0, 4]],
                               [0.01 / float(th[0]), 0.01])
    with pytest.raises(jaxdea.JaxdeaError, match="Yeoh constants together"):
        Layout(("Ca", "Cb"), 2, "linear")
    with pytest.raises(jaxdea.JaxdeaError, match="AdamLBFGS cannot step around"):
        fit_stage("theta1", [records["theta1"]], TRUE, optimizer="optax", coordinates="linear")
    with pytest.raises(jaxdea.JaxdeaError, match="unknown optimizer 'newton'"):
        fit_stage("theta1", [records["theta1"]], TRUE, optimizer="newton")


def test_linear_coordinates_through_the_log_compilation_are_the_direct_ones(records):
    """A linear-coordinate fit runs on the log layout's compiled residual and Jacobian
    (the chain rule through `Layout.log_coordinates`): the same rows and derivatives as
    the linear layout's own residual, NaN outside the Yeoh cone."""
    from jaxdea._identify import Layout, _truncate, _via_log_coordinates, make_residuals

    p = TRUE.params
    names = ("K1", "Ca", "Cb", "Cg", "eps_r")
    lin, log = Layout(names, p.n_branches, "linear"), Layout(names, p.n_branches, "log")
    exps = [_truncate(experiment_from_record(records["theta1"]), 10)]
    # the frozen-Jacobian tangent (cheap to compile): the chain rule holds for either
    direct = make_residuals(exps, lin, TRUE, ("radius",), freeze_jacobian=True)
    core = make_residuals(exps, log, TRUE, ("radius",), freeze_jacobian=True)
    centre = lin.to_theta(p)
    via_r, via_j = _via_log_coordinates(lin, core, eqx.filter_jit(jax.jacfwd(core)), centre, 1.0, direct.mask.size)
    th = centre * np.array([1.3, 1.02, 0.9, 1.2, 1.01])
    r_direct = np.concatenate([np.asarray(direct(th)), np.asarray(th - centre)])
    J_direct = np.concatenate([np.asarray(eqx.filter_jit(jax.jacfwd(direct))(th)), np.eye(5)])
    assert np.max(np.abs(r_direct[:-5])) > 0.1  # a point off the records' optimum
    np.testing.assert_allclose(via_r(th), r_direct, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(via_j(th), J_direct, rtol=1e-7, atol=1e-7 * np.max(np.abs(J_direct)))
    assert np.all(np.isnan(via_r(th.at[1].set(0.1))))  # Cγ < 0
    assert np.all(np.isnan(via_r(th.at[0].set(-0.1))))  # K1 < 0


def test_gauss_newton_decrement_is_the_loss_one_step_removes():
    from jaxdea._identify import gauss_newton_decrement

    rng = np.random.default_rng(0)
    J = rng.standard_normal((200, 3)) * np.array([1.0, 1e-3, 30.0])
    y = rng.standard_normal(200)
    x_opt = np.linalg.lstsq(J, y, rcond=None)[0]
    assert gauss_newton_decrement(J, J @ x_opt - y) < 1e-20
    d = np.array([0.3, -20.0, 0.01])  # a linear problem: the decrement is exactly the loss above the optimum
    r = J @ (x_opt + d) - y
    assert gauss_newton_decrement(J, r) == pytest.approx(float(r @ r - (J @ x_opt - y) @ (J @ x_opt - y)), rel=1e-9)


def test_standard_errors_leave_the_prior_out():
    """A parameter only the prior holds makes the one it trades with look determined,
    unless the prior's rows are left out of the covariance."""
    import jax.numpy as jnp

    from jaxdea._identify import uncertainty

    x = jnp.linspace(0.0, 1.0, 50)

    def res(th):  # two nearly collinear columns; the second parameter is tied down by a prior row
        data = (th[0] * x + th[1] * (x + 1e-3 * x**2) - x) / 1e-2
        return jnp.concatenate([data, jnp.atleast_1d(th[1] / 1e-3)])

    th = jnp.array([1.0, 0.0])
    with_prior, *_ = uncertainty(res, th, ["a", "b"])
    data_only, *_ = uncertainty(res, th, ["a", "b"], data_rows=50)
    assert with_prior[0] < 0.01  # looks determined
    assert data_only[0] > 30 * with_prior[0]  # the trade with b, which the data cannot resolve


def test_identify_cli_writes_the_parameter_file_report_and_figures(records, tmp_path, capsys):
    path = tmp_path / "theta2-5kV.csv"
    jaxdea.write_record(path, records["theta2"])
    start = tmp_path / "start.json"
    jaxdea.save_params(start, with_params(rho_s=1.2).params)
    out = tmp_path / "tube.json"
    # the rig's sensors' noise, declared: these records are noiseless, and at the nanometre weights
    # an estimate of their noise would give, the frozen Jacobian's bias shows above the floor
    args = ["identify", str(path), "--stage", "rho", "--start", str(start), "--jacobian", "frozen",
            "--radius-noise", "1um", "--current-noise", "2uA", "--out", str(out)]
    assert main(args) == 0
    fitted = jaxdea.load_params(out)
    assert float(fitted.rho_s / TRUE.params.rho_s) == pytest.approx(1.0, abs=5e-3)
    report = (tmp_path / "tube-report.md").read_text()
    assert "rho_s" in report and (tmp_path / "tube-theta2-5kV.png").stat().st_size > 10_000
    before = out.read_text()
    assert main(args) == 2 and out.read_text() == before  # refuses to overwrite without --force
    assert main(args[:-2] + ["--orders", "1,x", "--out", str(tmp_path / "other.json")]) == 2
    assert "warning" not in capsys.readouterr().err  # the fit reached the noise floor
    # a permittivity 10 % off, which the rho stage does not fit: far from the noise floor, said so
    jaxdea.save_params(start, with_params(rho_s=1.2, eps_r=1.1).params, overwrite=True)
    wrong = tmp_path / "wrong.json"
    assert main(args[:-1] + [str(wrong)]) == 0
    assert "warning: rho ends" in capsys.readouterr().err
    assert "Far from the noise floor" in (tmp_path / "wrong-report.md").read_text()


def test_static_start_solves_the_force_balance_for_the_yeoh_constants():
    """Radii at rest under a pressure sweep: the linear static solve gives back the Yeoh
    constants of the tube (K1 held at its value), and refuses a solution outside W > 0."""
    P = np.linspace(2e3, 16e3, 60)
    radius = np.asarray(jax.vmap(lambda p: TRUE.radius(jaxdea.equilibrium(TRUE, p)))(P))
    rec = Record({"time_s": np.linspace(0.0, 59.0, 60), "pressure_Pa": P, "voltage_V": np.zeros(60),
                  "radius_m": radius})
    start = jaxdea.Tube(dataclasses.replace(TRUE.params, C1=TRUE.params.C1 * 1.2, C2=TRUE.params.C2 * 0.8,
                                            C3=TRUE.params.C3 * 1.2), TRUE.geometry)
    got = static_start([experiment_from_record(rec, pressure="measured")], start)
    for name in ("C1", "C2", "C3"):
        np.testing.assert_allclose(float(getattr(got, name)), float(getattr(TRUE.params, name)), rtol=1e-7)
    # a curve no Yeoh solid with W > 0 gives (the tube inflating under suction): no start
    suction = Record({**rec.columns, "pressure_Pa": -P})
    assert static_start([experiment_from_record(suction, pressure="measured")], start) is None
