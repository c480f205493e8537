"""The heartbeat (issue 8): the tube in a three-element Windkessel driven by a ventricle."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxdea
from jaxdea import (
    Activation,
    Heart,
    HeartError,
    VirtualRig,
    Windkessel,
    beat_metrics,
    optimise_timing,
    simulate_heartbeat,
)
from jaxdea._heart import coupled_vector_field

RIG = VirtualRig()
HAND = Activation(amplitude=4.5e3, lead=0.03, lag=0.0, rise=0.02, fall=0.02)


@pytest.fixture(scope="module")
def runs():
    """10 beats at 60, 75 and 100 bpm, inactive and with the hand-picked activation."""
    out = {}
    for bpm in (60, 75, 100):
        h = Heart(rate=bpm / 60)
        out[bpm] = (h, simulate_heartbeat(RIG, Activation.off(), 10, heart=h),
                    simulate_heartbeat(RIG, HAND, 10, heart=h))
    return out


def test_power_balance_of_the_coupled_model(runs):
    """d/dt (H + C P_c²/2) = P_ao Q_v + u i − tube losses − Z_c Q_z² − P_c (P_c − P_v)/R_p,
    checked with autodiff at states along an active run."""
    h, _, on = runs[75]
    tube, wk = RIG.tube, Windkessel()
    idx = np.arange(50, on.ts.shape[0], 397)

    def balance(t, x, Pc, u):
        dx, dPc = coupled_vector_field(tube, wk, h, t, x, Pc, u)
        dE = tube.grad_hamiltonian(x) @ dx + wk.compliance * Pc * dPc
        r, p, d, Q = tube.split(x)
        Qv = h.flow(t)
        Qt = tube.surface(r) * p / tube.geometry.m
        Pao = Pc + wk.Z_c * (Qv - Qt)
        i = tube.current(x, u)
        C = tube.capacitance(r)
        par = tube.params
        losses = (par.eta0 * (p / tube.geometry.m) ** 2 + jnp.sum((par.k * d) ** 2 / par.eta)
                  + i**2 * tube.series_resistance(r) + (Q / C) ** 2 / tube.parallel_resistance(r)
                  + wk.Z_c * (Qv - Qt) ** 2 + Pc * (Pc - wk.P_venous) / wk.R_p)
        supplied = Pao * Qv + u * i
        return dE, supplied - losses, jnp.abs(supplied) + losses

    dE, rhs, scale = jax.vmap(balance)(on.ts[idx], on.states[idx], on.P_c[idx], on.voltage[idx])
    assert np.max(np.abs(np.asarray(dE - rhs) / np.asarray(scale))) < 1e-9


@pytest.mark.parametrize("bpm", [60, 75, 100])
def test_ten_beats_without_trips_and_periodic(runs, bpm):
    h, off, on = runs[bpm]
    for run in (off, on):
        assert not bool(np.any(run.tripped))
        assert np.all(np.isfinite(np.asarray(run.P_ao)))
    m = beat_metrics(on, off, h, RIG.dt)
    # periodic by the tenth beat
    assert abs(m["heart_work_J"][-1] - m["heart_work_J"][-2]) < 0.01 * m["heart_work_J"][-1]
    # a circulation: mean pressure ~100 mmHg, pulse pressure 25-60 mmHg
    P = np.asarray(off.P_ao[-int(round(float(h.period) * 1000)):]) / jaxdea.units.MMHG
    assert 85 < P.mean() < 115 and 25 < np.ptp(P) < 60
    # the active tube saves heart work, lowers the end-diastolic and raises the early-diastolic pressure
    assert m["heart_work_saved_J"][-1] > 0
    assert m["end_diastolic_change_percent"][-1] < 0
    assert m["early_diastolic_change_percent"][-1] > 0
    # it displaces millilitres, and the energy is a fraction of a joule
    assert 1e-6 < m["displaced_volume_m3"][-1] < 30e-6
    assert 0.01 < m["electrical_energy_J"][-1] < 1.0


def test_the_heartbeat_drives_the_tube_through_the_rigs_amplifier(runs):
    """The rig's sample: a slew-rate-limited amplifier holds the heartbeat's voltage to
    its rate, and the fast edges of the hand-picked activation are slowed, not skipped."""
    h, _, fast = runs[75]
    rate = 1e5  # V/s, below what 4.5 kV edges of 20 ms ask for
    slow = simulate_heartbeat(jaxdea.VirtualRig(amplifier=jaxdea.Amplifier(slew_rate=rate)), HAND, 10, heart=h)
    du = np.abs(np.diff(np.asarray(slow.voltage)))
    assert np.max(du) <= rate * RIG.dt * (1 + 1e-9)
    assert np.max(np.abs(np.diff(np.asarray(fast.voltage)))) > 2 * rate * RIG.dt
    assert float(np.max(slow.voltage)) == pytest.approx(float(np.max(fast.voltage)), rel=1e-6)


def test_inactive_tube_uses_no_energy(runs):
    h, off, _ = runs[75]
    assert float(jnp.max(jnp.abs(off.voltage))) == 0.0


def test_bad_inputs_are_refused():
    with pytest.raises(HeartError, match="longer than a beat"):
        simulate_heartbeat(RIG, Activation(lead=0.2, lag=0.3), 2, heart=Heart(rate=100 / 60))
    with pytest.raises(HeartError, match="ejection time"):
        Heart(rate=3.0, ejection_time=0.4)
    with pytest.raises(HeartError, match="must be > 0"):
        Windkessel(compliance=-1e-9)
    with pytest.raises(HeartError, match="amplitude"):
        Activation(amplitude=-1.0)


def test_a_circulation_whose_mean_pressure_has_no_equilibrium_is_named_before_the_run():
    """A peripheral resistance so high that the mean arterial pressure lies beyond the
    tube's limit point: a StaticsError naming the pressure, from the host, before anything
    compiles; the compiled beat itself holds no check (no host callback, so JAX can keep
    it in its persistent cache)."""
    from jaxdea._heart import initial_state
    from jaxdea._heart._circulation import _heartbeat

    with pytest.raises(jaxdea.StaticsError, match="no equilibrium at P="):
        simulate_heartbeat(RIG, HAND, 1, windkessel=Windkessel(R_p=3.0 * jaxdea.units.MMHG / 1e-6))
    h, wk = Heart(), Windkessel()
    jaxpr = eqx.filter_make_jaxpr(_heartbeat)(RIG, HAND, h, wk, 10, 1, initial_state(RIG.tube, wk, h))[0]
    assert "callback" not in str(jaxpr)


@pytest.fixture(scope="module")
def optimised():
    return optimise_timing(RIG, HAND, steps=12, learning_rate=0.2)


def test_timing_gradient_matches_finite_differences(optimised):
    opt = optimised
    theta = opt["to_theta"](HAND)
    x0 = opt["warm_state"](theta)
    (f, _), g = opt["value_and_grad"](theta, x0)
    for j in (0, 2, 4):  # lead, rise, amplitude
        h = 1e-4
        e = jnp.zeros(5).at[j].set(h)
        fd = (opt["objective"](theta + e, x0) - opt["objective"](theta - e, x0)) / (2 * h)
        assert abs(float(g[j]) - float(fd)) < 1e-3 * abs(float(fd)) + 1e-6, (j, float(g[j]), float(fd))


def test_optimised_timing_beats_the_hand_picked_one(runs, optimised):
    h, off, on = runs[75]
    best = optimised["activation"]
    run = simulate_heartbeat(RIG, best, 10, heart=h)
    assert not bool(np.any(run.tripped))
    m_hand, m_best = beat_metrics(on, off, h, RIG.dt), beat_metrics(run, off, h, RIG.dt)
    assert m_best["work_saved_per_joule"][-1] > 1.1 * m_hand["work_saved_per_joule"][-1]
    assert m_best["heart_work_saved_J"][-1] > 0


def test_cli_heartbeat_writes_and_refuses_to_overwrite(tmp_path, capsys):
    import json

    from jaxdea.cli import main

    out = tmp_path / "heart"
    assert main(["heartbeat", "--rate", "75bpm", "--beats", "3", "--voltage", "4kV", "--lead", "30ms",
                 "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "heart work" in text and "published" in text
    s = json.loads((out / "heartbeat.json").read_text())
    assert s["beats"] == 3 and s["activations"]["hand-picked"]["amplitude_V"] == 4000.0
    assert (out / "heartbeat.png").stat().st_size > 10_000
    header = (out / "heartbeat.csv").read_text().splitlines()[0]
    assert "hand_picked_P_ao_Pa" in header and "inactive_volume_m3" in header
    assert main(["heartbeat", "--beats", "3", "--out", str(out)]) == 2
    assert "refusing to overwrite" in capsys.readouterr().err
    assert main(["heartbeat", "--rate", "100bpm", "--lead", "200ms", "--lag", "200ms", "--out",
                 str(tmp_path / "x")]) == 2
    assert "longer than a beat" in capsys.readouterr().err
