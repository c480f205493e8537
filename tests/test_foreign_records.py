"""Records jaxdea did not write: an independent simulator's (scipy's Radau on SPEC's model in
plain NumPy, `benchmarks/numpy_model.py`), read as a user's lab export would be — no
campaign metadata, any sample rate, a prescribed pressure, noise declared or not."""

import dataclasses
import pathlib
import sys

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

import jaxdea
from jaxdea import Record, default_start, validation_rmse
from jaxdea._identify import (
    STOP_DECREMENT,
    block_means,
    creep_lag_force,
    experiment_from_record,
    guess_campaign,
    replay,
    replay_substeps,
    sensor_noise,
    settled_blocks,
    static_start,
    with_campaigns,
)
from jaxdea.units import MMHG

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "benchmarks"))
from numpy_model import radau_run  # noqa: E402

FIELDS = ("K1", "C1", "C2", "C3", "eta0", "k", "eta", "eps_r", "rho_s", "rho_p")
rng = np.random.default_rng(2)
# a tube within ±10 % of Table 1, drawn with NumPy (not jaxdea's `perturbed_tube`)
TRUTH = jaxdea.TubeParams(*(np.asarray(getattr(jaxdea.DEFAULT_PARAMS, n)) * rng.uniform(0.9, 1.1, np.shape(
    getattr(jaxdea.DEFAULT_PARAMS, n))) for n in FIELDS))
GEOMETRY = jaxdea.Tube().geometry


def step_record(volts, pressure_mmhg, duration, rate=1000.0, t_on=0.5, rise=0.02):
    ts = np.linspace(0.0, duration, int(round(duration * rate)) + 1)
    volt = lambda t: volts * min(max((t - t_on) / rise, 0.0), 1.0)
    R, i, _ = radau_run(TRUTH, GEOMETRY, lambda t: pressure_mmhg * MMHG, volt, ts, kinks=(t_on, t_on + rise))
    return Record({"time_s": ts, "pressure_Pa": np.full(ts.shape, pressure_mmhg * MMHG),
                   "voltage_V": np.array([volt(t) for t in ts]), "radius_m": R, "current_A": i})


def ramp_record(duration=30.0, rate=1000.0, top_mmhg=120.0):
    ts = np.linspace(0.0, duration, int(round(duration * rate)) + 1)
    R, _, _ = radau_run(TRUTH, GEOMETRY, lambda t: top_mmhg * MMHG * t / duration, lambda t: 0.0, ts)
    return Record({"time_s": ts, "pressure_Pa": top_mmhg * MMHG * ts / duration, "voltage_V": np.zeros(ts.shape),
                   "radius_m": R})


@pytest.fixture(scope="module")
def ramp():
    return ramp_record()


def test_the_independent_simulator_and_the_replay_agree():
    """The same tube, two codes: scipy's Radau on closed forms, jaxdea's RODAS4 replay
    through autodiff of H. A prescribed pressure, a 5 kV step with its 20 ms rise."""
    rec = step_record(5e3, 107.4, 2.0)
    (row,) = validation_rmse(jaxdea.Tube(TRUTH), [rec])
    assert row["rmse_radius_m"] < 1e-10 and row["rmse_current_A"] < 1e-10, row


def test_the_campaign_is_read_from_the_signals_when_the_metadata_are_silent(ramp):
    step = step_record(4e3, 107.4, 0.6)
    still = Record({**step.columns, "voltage_V": np.zeros(step.time.shape)})
    assert [guess_campaign(r) for r in (ramp, step, still)] == ["theta1-ramp", "theta2-step", ""]
    said = []
    labelled = dataclasses.replace(step, metadata={"campaign": "validation"})
    out = with_campaigns([ramp, step, labelled], said.append)
    assert [r.metadata.get("campaign") for r in out] == ["theta1-ramp", "theta2-step", "validation"]
    assert len(said) == 2 and "Θ1 pressure ramp" in said[0] and "Θ2 voltage step" in said[1]
    assert "campaign" not in ramp.metadata  # the caller's records are not changed


def test_a_fast_ramp_is_fitted_as_block_means_weighted_by_their_count(ramp):
    noisy = dataclasses.replace(ramp, columns={**ramp.columns, "radius_m": ramp.radius + 1e-6 * np.random.default_rng(
        0).standard_normal(ramp.radius.shape)}, metadata={"campaign": "theta1-ramp"})
    e = experiment_from_record(noisy)
    m = 10  # 1 kHz to 100 Hz
    assert e.ts.shape[0] == ramp.time.size // m and np.all(np.asarray(e.samples) == m)
    # each mean's weighted residual has the unit scatter of one sample's
    clean = block_means(ramp, m)
    z = np.sqrt(m) * (np.asarray(e.radius) - clean.radius) / 1e-6
    assert z.std() == pytest.approx(1.0, abs=0.05)
    # on a quasi-static ramp a block's mean is its centre's value to far below the noise,
    # except at the ramp's start, which is not fitted
    centre = np.interp(clean.time, ramp.time, ramp.radius)
    assert np.max(np.abs(clean.radius - centre)[1:]) < 1e-9
    assert not bool(e.radius_mask[0]) and bool(np.all(e.radius_mask[1:]))
    # the whole-rate view (figures, validation) keeps every sample
    assert experiment_from_record(noisy, fit_rate=None).ts.shape[0] == ramp.time.size


def test_a_step_is_fitted_sample_by_sample_while_it_settles_and_as_block_means_after():
    """A 4 s record at 1 kHz, the voltage stepped at 0.5 s with a 20 ms rise: every sample
    from the one before the step to 1 s after its rise is its own row, the rest are
    means of 10; replayed on those rows, the tube's radius is the block means of its
    replay on every sample, far below the noise-free records' weights (1 nm)."""
    n, t_on = 4001, 0.5
    t = np.linspace(0.0, 4.0, n)
    u = 4e3 * np.clip((t - t_on) / 0.02, 0.0, 1.0)
    lengths = settled_blocks(t, u)
    assert lengths.sum() == n and lengths[0] == 1
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    one = starts[lengths == 1]
    assert one[0] == 0 and set(range(500, 1521)) <= set(one.tolist())  # the sample before the step .. rise + 1 s
    assert set(lengths[(starts > 1520)].tolist()) <= {10, 10 - 1, 1} and np.sum(lengths == 10) >= 240
    rec = Record({"time_s": t, "pressure_Pa": np.full(n, 107.4 * MMHG), "voltage_V": u,
                  "radius_m": np.full(n, 0.0188), "current_A": np.zeros(n)})
    every, means = experiment_from_record(rec, fit_rate=None), experiment_from_record(rec)
    assert means.ts.shape[0] == lengths.size and np.array_equal(np.asarray(means.samples), lengths)
    assert replay_substeps(means.ts, 1e-3, decimated=True) == 1
    tube = jaxdea.Tube()
    R_every, _ = eqx.filter_jit(replay)(tube, every, 1)
    R_means, _ = eqx.filter_jit(replay)(tube, means, 1)
    block = np.add.reduceat(np.asarray(R_every), starts) / lengths
    assert np.max(np.abs(np.asarray(R_means) - block)) < 5e-10
    # the current's window (1 s from the step) lies in the sample-by-sample part
    assert int(np.asarray(means.current_mask).sum()) == int(np.asarray(every.current_mask).sum())


def test_the_ramps_creep_lag_is_fitted_in_the_static_start(ramp):
    """On a 30 s ramp the dashpots hold the radius ~0.1 mm behind the static curve. With
    the lag's shape from the true creep, the linear solve recovers the Yeoh constants'
    C1 and C2 and the lag's scale 1; with the start's creep it is still far closer than
    the balance without the lag."""
    e = experiment_from_record(dataclasses.replace(ramp, metadata={"campaign": "theta1-ramp"}))
    true_shape = jaxdea.Tube(dataclasses.replace(TRUTH, C1=TRUTH.C1 * 1.2, C2=TRUTH.C2 * 0.8), GEOMETRY)
    got = static_start([e], true_shape)
    assert float(got.eta0) / float(TRUTH.eta0) == pytest.approx(1.0, abs=2e-3)
    assert float(got.C1) / float(TRUTH.C1) == pytest.approx(1.0, abs=1e-4)
    assert float(got.C2) / float(TRUTH.C2) == pytest.approx(1.0, abs=1e-2)
    start = default_start()
    with_lag, without = static_start([e], start), static_start([e], start, creep_lag=False)
    err = lambda p: abs(float(p.C1) / float(TRUTH.C1) - 1)
    assert err(with_lag) < 0.4 * err(without), (err(with_lag), err(without))
    # the lag force itself: the dashpots' steady force η v on a constant-velocity ramp
    t = np.linspace(0.0, 60.0, 6001)
    force = creep_lag_force(1e-4 * t, t, TRUTH)
    assert force[-1] == pytest.approx(1e-4 * (float(TRUTH.eta0) + float(np.sum(TRUTH.eta))), rel=2e-3)


def test_the_sensor_noise_comes_from_the_flags_the_metadata_or_the_rig():
    a = Record({"time_s": np.arange(3.0), "pressure_Pa": np.zeros(3), "voltage_V": np.zeros(3),
                "radius_m": np.full(3, 0.0185)}, {"radius_noise_m": "5e-7"})
    b = dataclasses.replace(a, metadata={"radius_noise_m": "2e-6", "current_noise_A": "1e-6"})
    assert sensor_noise([a]) == (5e-7, 2e-6)
    assert sensor_noise([a, b]) == (2e-6, 1e-6)
    assert sensor_noise([a, b], 1e-7, 3e-6) == (1e-7, 3e-6)
    r0, i0 = sensor_noise([a], 0.0, 0.0)  # noise-free: a thousandth of the rig's sensors
    assert r0 == pytest.approx(1e-9) and i0 == pytest.approx(2e-9)
    bad = dataclasses.replace(a, metadata={"radius_noise_m": "1um"}, path="lab.csv")
    with pytest.raises(jaxdea.RecordError, match="lab.csv.*radius_noise_m"):
        sensor_noise([bad])


@pytest.mark.parametrize("optimizer,most", [(jaxdea.Minpack(), 3), (jaxdea.LevenbergMarquardt(), 3),
                                            (jaxdea.OptimistixLM(), 10)], ids=["Minpack", "LevenbergMarquardt",
                                                                               "OptimistixLM"])
def test_the_fit_stops_on_the_noises_scale_and_says_why(optimizer, most):
    """A least-squares problem whose optimum is reached in one Gauss–Newton step from a
    far start: every Levenberg–Marquardt stops there, with the reason in words; those on
    the Gauss–Newton decrement within a step or two of it, optimistix's on its own
    criterion on successive steps."""
    A = np.random.default_rng(1).standard_normal((200, 3))
    b = A @ np.array([1.0, -2.0, 0.5]) + np.random.default_rng(2).standard_normal(200)
    res = lambda th, _=None: jnp.asarray(A) @ th - jnp.asarray(b)
    jac = lambda th, _=None: jnp.asarray(A)
    theta0 = jnp.zeros(3)
    history = [float(jnp.sum(res(theta0) ** 2))]
    theta, iters, reason = optimizer.minimise(res, jac, theta0, max_steps=50, history=history, label="s")
    assert reason.startswith("converged") and iters <= most, (reason, iters)
    assert history[-1] < history[0]
    exact = np.linalg.lstsq(A, b, rcond=None)[0]
    r = A @ np.asarray(theta) - b
    assert float(r @ r) - float((A @ exact - b) @ (A @ exact - b)) < STOP_DECREMENT


def test_a_noisy_prescribed_pressure_is_smoothed_and_a_clean_one_used_as_given():
    n = 2001
    t = np.linspace(0.0, 2.0, n)
    clean = Record({"time_s": t, "pressure_Pa": np.full(n, 107.4 * MMHG), "voltage_V": np.where(t > 0.5, 4e3, 0.0),
                    "radius_m": np.full(n, 0.0188)})
    noise = 13.3 * np.random.default_rng(3).standard_normal(n)
    noisy = dataclasses.replace(clean, columns={**clean.columns, "pressure_Pa": clean.pressure + noise})
    np.testing.assert_array_equal(np.asarray(experiment_from_record(clean, fit_rate=None).pressure), clean.pressure)
    e = experiment_from_record(noisy)
    # the level to the noise's σ/√n, and its coefficients carried as nuisances with that information
    assert np.max(np.abs(np.asarray(e.pressure) - 107.4 * MMHG)) < 5 * 13.3 / np.sqrt(n) * 3
    assert e.pressure_basis is not None and e.pressure_info is not None


@pytest.mark.parametrize("optimizer", [jaxdea.Minpack(), jaxdea.LevenbergMarquardt(rtol=1e-12)],
                         ids=lambda o: type(o).__name__)
def test_a_stage_says_how_long_its_budget_can_take(optimizer):
    """Rosenbrock's valley, a dozen Jacobians from (-1.2, 1): once the Jacobian has run
    twice the fit prints its time per Jacobian and the bound of the remaining budget."""
    res = lambda th, _=None: jnp.stack([10.0 * (th[1] - th[0] ** 2), 1.0 - th[0]])
    jac = lambda th, _=None: jnp.array([[-20.0 * th[0], 10.0], [-1.0, 0.0]])
    theta0 = jnp.array([-1.2, 1.0])
    said = []
    history = [float(jnp.sum(res(theta0) ** 2))]
    _, iters, _ = optimizer.minimise(res, jac, theta0, max_steps=50, history=history, progress=said.append,
                                     label="valley")
    lines = [s for s in said if "per Jacobian" in s]
    assert iters >= 3 and len(lines) == 1, (iters, said)
    assert lines[0].startswith("valley: ") and "within about" in lines[0]


def test_a_fit_that_crawls_is_named_and_one_that_converges_is_not():
    from jaxdea._identify import CRAWL_WINDOW, _crawling
    crawl = [1e8 - 10.0 * j for j in range(CRAWL_WINDOW + 1)]  # 100 in loss, against 1e6 a step would remove
    assert "crawling" in _crawling(crawl, 1e6)
    assert _crawling(crawl[:-1], 1e6) is None  # not yet a window of Jacobians
    assert _crawling(crawl, 1e3) is None  # the steps take what Gauss–Newton promises
    fast = [1e8 * 0.5 ** j for j in range(CRAWL_WINDOW + 1)]
    assert _crawling(fast, 1e6) is None


def _fit_of(params, loss, n=1000):
    from jaxdea._identify import FitResult
    labels = [f"k{j}" for j in range(np.size(params.k))] + [f"eta{j}" for j in range(np.size(params.k))]
    return FitResult("joint", params, labels, np.zeros(0), loss, n, 1, 1.0, np.zeros(0), np.zeros((0, 0)),
                     np.zeros(0), [], [loss])


def test_the_fit_results_std_log_is_a_deprecated_name_of_std():
    fit = _fit_of(jaxdea.DEFAULT_PARAMS, 1.0)
    with pytest.warns(DeprecationWarning, match="FitResult.std"):
        assert fit.std_log is fit.std


def test_the_joint_grows_a_branch_only_where_the_records_ask_for_one(monkeypatch):
    """At the noise floor, or where the next branch is faster than the samples resolve, no
    fit is run; otherwise a grown fit is kept while the BIC falls."""
    from jaxdea._identify import _order
    records = [step_record(4e3, 107.4, 0.1)]  # 1 kHz
    two = dataclasses.replace(jaxdea.DEFAULT_PARAMS, k=jaxdea.DEFAULT_PARAMS.k[:2], eta=jaxdea.DEFAULT_PARAMS.eta[:2])
    ran = []

    def fit_stage(stage, recs, start, **kw):
        n = int(np.size(start.params.k))
        ran.append(n)
        return _fit_of(start.params, {3: 2e3, 4: 1.99e3}[n])

    monkeypatch.setattr(_order, "fit_stage", fit_stage)
    at_floor = _fit_of(two, 1000.0 + 5 * np.sqrt(2000.0))
    assert _order._more_branches(at_floor, records, GEOMETRY, {}, None) is at_floor and ran == []
    far = _fit_of(two, 1e5)
    got = _order._more_branches(far, records, GEOMETRY, {}, None)
    # three branches pay their way; the fourth (Table 1's 0.67 ms) is faster than ten 1 ms samples
    assert np.size(got.params.k) == 3 and ran == [3] and got.loss == 2e3 and got.seconds == 2.0
    ran.clear()
    monkeypatch.setattr(_order, "RESOLVED_SAMPLES", 0.1)
    got = _order._more_branches(far, records, GEOMETRY, {}, None)
    # the fourth lowers the loss too little for its two parameters: three are kept, its time counted
    assert ran == [3, 4] and np.size(got.params.k) == 3 and got.seconds == 3.0


def test_a_joint_start_that_fails_on_the_ramp_starts_from_the_ramps_elastic_constants(monkeypatch):
    """Θ2 at a prescribed pressure fits the Yeoh constants on the steps alone; where they
    carry the ramp past the tube's limit point, the joint refinement starts from Θ1's."""
    from jaxdea._identify import _order
    theta1 = dataclasses.replace(jaxdea.DEFAULT_PARAMS, C1=jnp.asarray(2.9e5), C3=jnp.asarray(700.0))
    theta2 = dataclasses.replace(theta1, C1=jnp.asarray(2.0e5), C3=jnp.asarray(1.0))
    starts = []

    def fit_stage(stage, recs, start, **kw):
        starts.append((stage, float(start.params.C1), float(start.params.C3)))
        if stage == "joint" and len(starts) == 3:
            raise jaxdea.FitError("stage joint: the start gives a non-finite loss")
        return _fit_of({"theta1": theta1, "theta2": theta2, "joint": start.params}[stage], 1.0)

    monkeypatch.setattr(_order, "fit_stage", fit_stage)
    said = []
    tube, fits = _order.identify([ramp_record(1.0, 100.0)], stages=("theta1", "theta2", "joint"),
                                    progress=said.append)
    assert starts[2] == ("joint", 2.0e5, 1.0) and starts[3] == ("joint", 2.9e5, 700.0)
    assert any("started from stage theta1's" in s for s in said)
    # a failure of any other stage is the caller's to see
    monkeypatch.setattr(_order, "fit_stage", lambda *a, **k: (_ for _ in ()).throw(jaxdea.FitError("x")))
    with pytest.raises(jaxdea.FitError):
        _order.identify([ramp_record(1.0, 100.0)], stages=("theta1", "joint"))


def test_an_undeclared_noise_is_estimated_from_the_records():
    """Neither flag nor metadata: the records' own white noise (second differences, robust
    to a step's transient) sets the weights; noise-free records are fitted at the
    nanometre; a record too short to tell falls back to the rig's sensors."""
    t = np.linspace(0.0, 2.0, 2001)
    smooth = 0.0188 + 1e-4 * (t > 0.5) * (1 - np.exp(-(t - 0.5) / 0.05))
    current = 1e-5 * (t > 0.5) * np.exp(-(t - 0.5) / 0.0087)
    noise = np.random.default_rng(4).standard_normal((2, t.size))
    rec = lambda R, i: Record({"time_s": t, "pressure_Pa": np.zeros(t.size), "voltage_V": 4e3 * (t > 0.5),
                               "radius_m": R, "current_A": i})
    r, i, source = sensor_noise([rec(smooth + 1e-6 * noise[0], current + 3e-6 * noise[1])], explain=True)
    assert r == pytest.approx(1e-6, rel=0.05) and i == pytest.approx(3e-6, rel=0.05)
    assert source == {"radius": "records", "current": "records"}
    r, i = sensor_noise([rec(smooth, current)])
    assert r == pytest.approx(1e-9) and i == pytest.approx(2e-9)
    # a noise-free signal quantised at 0.1 µm carries at least its rounding error
    r, _ = sensor_noise([rec(np.round(smooth / 1e-7) * 1e-7, current)])
    assert 1e-7 / np.sqrt(12) * (1 - 1e-9) <= r < 1e-7
    # a declared value wins over the estimate
    declared = dataclasses.replace(rec(smooth, current), metadata={"radius_noise_m": "5e-7"})
    assert sensor_noise([declared], explain=True)[::2] == (5e-7, {"radius": "metadata", "current": "records"})


def test_a_branch_the_joint_switched_off_is_grown_again_in_its_place(monkeypatch):
    from jaxdea._identify import _order
    records = [step_record(4e3, 107.4, 0.1)]
    p = jaxdea.DEFAULT_PARAMS
    k, eta = np.asarray(p.k[:3]).copy(), np.asarray(p.eta[:3]).copy()
    k[1] = 1e-12  # switched off: two live branches
    dead = dataclasses.replace(p, k=jnp.asarray(k), eta=jnp.asarray(eta))
    ran = []

    def fit_stage(stage, recs, start, **kw):
        ran.append(np.asarray(start.params.k))
        return _fit_of(start.params, 2e3)

    monkeypatch.setattr(_order, "fit_stage", fit_stage)
    got = _order._more_branches(_fit_of(dead, 1e5), records, GEOMETRY, {}, None)
    # the third branch grows beside the two live ones, the dead one dropped
    assert len(ran) == 1 and ran[0].size == 3 and np.all(ran[0] > 1.0) and np.size(got.params.k) == 3


def test_a_branch_the_records_do_not_determine_is_not_kept(monkeypatch):
    from jaxdea._identify import _order
    records = [step_record(4e3, 107.4, 0.1)]
    two = dataclasses.replace(jaxdea.DEFAULT_PARAMS, k=jaxdea.DEFAULT_PARAMS.k[:2], eta=jaxdea.DEFAULT_PARAMS.eta[:2])

    def fit_stage(stage, recs, start, **kw):  # a far lower loss, but two branches trade
        return dataclasses.replace(_fit_of(start.params, 2e3), unidentifiable=["k1", "eta3", "rho_p"])

    monkeypatch.setattr(_order, "fit_stage", fit_stage)
    far = _fit_of(two, 1e5)
    got = _order._more_branches(far, records, GEOMETRY, {}, None)
    assert np.size(got.params.k) == 2 and got.loss == 1e5
    assert _order._undetermined_branches(fit_stage(None, None, jaxdea.Tube())) == ["k1", "eta3"]
