"""IDA-PBC (matching, passivity, certificate, reachability), the creep residue of
Remark 6, the Luenberger observer, the PID baseline, and the loops (continuous and rig)."""

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import MMHG, TUBE

import jaxdea
from jaxdea import (
    IDAPBC,
    PID,
    ControlError,
    Luenberger,
    SampledController,
    SmoothStep,
    VirtualRig,
    run_on_rig,
    simulate_closed_loop,
    step_metrics,
    target_charge,
)

P = float(jaxdea.prestretch_pressure(TUBE, 0.0185))  # pre-stretch to R = 1.85 cm
R_A, R_B = 0.0188, 0.0195  # the paper's targets
DURATION = 1.5


def ida(target, rise=0.3, **kw):
    return IDAPBC(TUBE, SmoothStep(0.0185, target, 0.0, rise), P, **kw)


@pytest.fixture(scope="module")
def run_b():
    return simulate_closed_loop(TUBE, ida(R_B), P, DURATION)


def test_matching_equation_on_random_states(getkey):
    ctl = IDAPBC(TUBE, R_B, P)  # constant target
    x_star = ctl.target_state(0.0)
    s = TUBE.state_scale()
    spread = s * jnp.array([1, 1, 1, 1, 1, 1, 0.3])
    xs = x_star[None, :] + jax.random.normal(getkey(), (20, TUBE.n_state)) * spread[None, :]

    def both(x):
        f_cl = TUBE.vector_field(x, P, ctl.voltage(x, 0.0))
        Jd, Rd = ctl.structure(x, 0.0)
        return f_cl, (Jd - Rd) @ jax.grad(ctl.closed_loop_hamiltonian)(x, 0.0)

    f_cl, f_pH = jax.vmap(both)(xs)
    np.testing.assert_allclose(f_cl / s[None, :], f_pH / s[None, :], rtol=1e-9, atol=1e-9)
    Jd, Rd = ctl.structure(xs[0], 0.0)
    np.testing.assert_allclose(Jd, -Jd.T)
    assert np.all(np.linalg.eigvalsh(np.asarray(Rd)) >= 0)


@pytest.mark.parametrize("target", [R_A, R_B])
def test_certificate_at_paper_targets(target):
    cert = IDAPBC(TUBE, target, P).certificate()
    assert cert["strict_minimum"] and cert["d2H_d_dr2"] > 0
    assert abs(cert["H_d_at_target_J"]) < 1e-15 and cert["grad_H_d_norm"] < 1e-12
    # Q* from the static balance with the pressure term equals the static voltage's charge
    r = target - float(TUBE.geometry.r0)
    u_static = float(jaxdea.static_voltage(TUBE, P, target))
    assert cert["u_star_V"] == pytest.approx(u_static, rel=1e-9)
    x_eq = jaxdea.equilibrium(TUBE, P, u_static)
    assert float(x_eq[0]) == pytest.approx(r, rel=1e-9)


def test_unreachable_target_is_refused():
    with pytest.raises(ControlError, match="unreachable.*1.85 cm"):
        target_charge(TUBE, 0.0180, P)
    with pytest.raises(ControlError, match="unreachable"):
        simulate_closed_loop(TUBE, IDAPBC(TUBE, SmoothStep(0.0185, 0.0182, 0.0, 0.3), P), P, 0.1)
    assert bool(jnp.isnan(target_charge(TUBE, 0.0180, P, check=False)))
    assert float(target_charge(TUBE, 0.0180, P, check=False, clamp=True)) < 1e-8  # no charge: the best one can do
    with pytest.raises(ControlError, match="C_Q"):
        IDAPBC(TUBE, R_A, P, C_Q=-1.0)


def test_a_loop_from_a_pressure_without_equilibrium_is_named(run_b):
    """Beyond the limit point there is no start: the loop's program (the fixture's, the
    check left to the host) runs, and the host names the pressure."""
    with pytest.raises(jaxdea.StaticsError, match="no equilibrium at P=39996.7Pa"):
        simulate_closed_loop(TUBE, ida(R_B), 300 * MMHG, DURATION)


def test_observer_design_checks_its_point_on_the_host_or_in_the_program():
    """An unreachable operating point: refused at once for concrete arguments; under a
    trace the program checks it (a host callback), unless the caller checked it itself
    (`check=False`: no callback, so JAX can keep the program in its persistent cache)."""
    from jaxdea import Luenberger

    with pytest.raises(ControlError, match="unreachable.*1.85 cm"):
        Luenberger.design(TUBE, 0.0180, P)

    def lowered(check):
        return jax.jit(lambda R: Luenberger.design(TUBE, R, P, check=check).x_op).lower(0.0190).as_text()

    assert "callback" in lowered(True) and "callback" not in lowered(False)


def test_closed_loop_decreases_shaped_energy_and_tracks(run_b):
    Hd = np.asarray(run_b.H_d)
    k = int(0.3 * 1000) + 1  # after the reference has arrived, H_d is a Lyapunov function
    assert np.all(np.diff(Hd[k:]) <= 1e-12 * Hd[k])
    assert Hd[k] > 0 and Hd[-1] < 0.3 * Hd[k]
    m = step_metrics(run_b)
    assert m["stable"] and m["overshoot_percent"] < 1.0
    assert abs(float(run_b.radius[-1]) - R_B) < 1e-4
    assert float(jnp.max(run_b.voltage)) < 5.0e3  # below pull-in's 5.5 kV


def test_constant_target_energy_decreases_from_the_start():
    ctl = IDAPBC(TUBE, R_A, P)  # a step target: H_d decreases all the way
    run = simulate_closed_loop(TUBE, ctl, P, DURATION)
    Hd = np.asarray(run.H_d)
    assert np.all(np.diff(Hd) <= 1e-12 * Hd[0])


def test_target_reached_with_creep_residue():
    """Remark 6: the creep branches keep their own dissipation, so after the fast
    response r approaches r* only at their ~4 s time constants."""
    run = simulate_closed_loop(TUBE, ida(R_B), P, 16.0, rate=100.0, substeps=10)
    err = np.abs(np.asarray(run.radius) - R_B)
    ts = np.asarray(run.ts)
    assert err[ts == 1.0][0] > 2e-5  # the residue is visible after 1 s ...
    assert err[-1] < 0.15 * err[ts == 4.0][0] and err[-1] < 1e-5  # ... and creeps away
    # its decay rate is that of the slow creep branches (eta_j / k_j = 4.2 and 4.4 s)
    slope = np.polyfit(ts[(ts >= 6) & (ts <= 16)], np.log(err[(ts >= 6) & (ts <= 16)]), 1)[0]
    tau = -1 / slope
    assert 3.0 < tau < 6.0, tau


def test_fixed_step_loop_matches_adaptive_reference(run_b):
    ctl = ida(R_B)
    s = TUBE.state_scale()

    def rhs(t, z, _):
        x = z * s
        return TUBE.vector_field(x, P, ctl.voltage(x, t)) / s

    x0 = jaxdea.equilibrium(TUBE, P, 0.0)
    n = 701  # the first 0.7 s: the whole transient
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(rhs), diffrax.Kvaerno5(), 0.0, float(run_b.ts[n - 1]), None, x0 / s,
        saveat=diffrax.SaveAt(ts=run_b.ts[:n]),
        stepsize_controller=diffrax.PIDController(rtol=1e-9, atol=1e-9, jump_ts=jnp.array([0.3])),
        max_steps=100_000)
    err = float(jnp.max(jnp.abs(sol.ys[:, 0] * s[0] - run_b.states[:n, 0])))
    assert err < 1e-8, err


def test_increasing_cq_or_delta_slows_the_response():
    base = step_metrics(simulate_closed_loop(TUBE, ida(R_B, rise=0.05), P, DURATION))
    slow_cq = step_metrics(simulate_closed_loop(TUBE, ida(R_B, rise=0.05, C_Q=3e-6), P, DURATION))
    slow_d = step_metrics(simulate_closed_loop(TUBE, ida(R_B, rise=0.05, delta=9.3e5), P, DURATION))
    for slow in (slow_cq, slow_d):
        assert slow["peak_voltage_V"] < base["peak_voltage_V"]


def test_pid_respects_limits_and_tracks():
    pid = PID(1e7, 3e8, 0.0, SmoothStep(0.0185, R_A, 0.0, 0.3), u_max=10e3)
    run = simulate_closed_loop(TUBE, pid, P, DURATION)
    assert float(jnp.min(run.voltage)) >= 0.0 and float(jnp.max(run.voltage)) <= 10e3
    assert step_metrics(run)["stable"] and abs(float(run.radius[-1]) - R_A) < 1e-6  # integral action
    with pytest.raises(ControlError, match="feed-forward"):
        PID(1.0, 0.0, 0.0, R_A, feedforward=True)


@pytest.fixture(scope="module")
def rig_observer_run():
    obs = Luenberger.design(TUBE, R_B, P, 1e-3)
    rig = VirtualRig().noiseless()
    return obs, run_on_rig(rig, SampledController(ida(R_B), obs), P, DURATION)


def test_observer_is_stable_and_converges_on_noiseless_rig(rig_observer_run):
    obs, run = rig_observer_run
    assert np.max(np.abs(obs.poles())) < 1.0
    est, true = np.asarray(run.estimates), np.asarray(run.states)
    s = np.asarray(TUBE.state_scale())
    e = (np.abs(est - true) / s)[:, [0, 1, -1]]  # r, p, Q (the creep states d_j are the
    assert e[-1].max() < 0.02 * e[1:50].max()  # slow, weakly observable modes: 4 s poles)
    assert abs(est[-1, -1] - true[-1, -1]) / true[-1, -1] < 5e-3  # charge to 0.5 % (measured 0.24 %)


def test_sampled_loop_at_1khz_is_stable_at_paper_gains(rig_observer_run):
    _, run = rig_observer_run
    m = step_metrics(run)
    assert m["stable"] and not bool(np.any(run.tripped))
    assert abs(float(run.radius[-1]) - R_B) < 1.5e-4  # creep residue and the linear observer's bias


def test_nonlinear_prediction_removes_the_starting_spike(rig_observer_run):
    _, linear = rig_observer_run
    obs = Luenberger.design(TUBE, R_B, P, 1e-3, nonlinear_prediction=True)
    run = run_on_rig(VirtualRig().noiseless(), SampledController(ida(R_B), obs), P, DURATION)
    ahead = lambda r: float(jnp.max(r.radius[:200] - r.reference[:200]))  # noqa: E731
    assert ahead(linear) > 5e-5  # the linear observer's start misleads the controller (~140 µm)
    assert ahead(run) < 1e-6
    assert step_metrics(run)["stable"]
