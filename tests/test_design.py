"""Experiment design: the Fisher information of a campaign, its gradient in the campaign's
knots, the design within the rig's limits, and the campaign file on the rig and the CLI.

The programs compile once per module: the paper's campaigns (a prescribed and a blocked
syringe), the design's value and gradient, shared by the tests and the CLI run."""

import dataclasses
import json
import sys

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxdea import ParameterError, StaticsError, Tube, VirtualRig, cli, perturbed_tube
from jaxdea._design import (
    DesignedExperiment,
    DesignLimits,
    Sensors,
    _design_problem,
    _inputs,
    _n_nuisances,
    _nuisance_rows,
    _problem,
    _pull_in_table,
    _pull_in_voltages,
    _unconstrained,
    _value_and_grad,
    design_campaign,
    design_layout,
    fisher_information,
    limit_point,
    paper_campaign,
    read_campaign,
    run_design_on_rig,
    write_campaign,
)
from jaxdea._errors import RecordError
from jaxdea._identify import STAGE_PARAMS, _smoothed_pressure
from jaxdea._inputs import SmoothKnots
from jaxdea.constants import MMHG


@pytest.fixture(scope="module")
def tube():
    return Tube()


@pytest.fixture(scope="module")
def paper(tube):
    return fisher_information(tube, paper_campaign(tube))


def test_smooth_knots_pass_through_the_knots_and_stay_between_them():
    t = jnp.array([0.0, 1.0, 3.0, 4.0])
    v = jnp.array([0.0, 2.0, -1.0, -1.0])
    s = SmoothKnots(t, v)
    assert np.allclose(jax.vmap(s)(t), v)
    ds = jax.vmap(jax.grad(s))
    assert np.allclose(ds(t[1:3]), 0.0)  # C1, flat at the inner knots
    ts = jnp.linspace(-1.0, 5.0, 601)
    vals = jax.vmap(s)(ts)
    assert float(vals.min()) >= -1.0 - 1e-12 and float(vals.max()) <= 2.0 + 1e-12
    assert float(s(-1.0)) == 0.0 and float(s(5.0)) == -1.0
    left, right = float(ds(jnp.array([1.0 - 1e-7]))[0]), float(ds(jnp.array([1.0 + 1e-7]))[0])
    assert abs(left) < 1e-5 and abs(right) < 1e-5


def test_the_physical_parameters_are_read_by_name_and_branch(tube):
    from jaxdea._design import _physical_logs

    p = tube.params
    logs = np.asarray(_physical_logs(p, ["eta0", "eta1", "k2", "K1"]))
    assert np.allclose(np.exp(logs), [p.eta0, p.eta[0], p.k[1], p.K1], rtol=1e-12)


def test_the_paper_campaigns_leave_K1_and_C3_undetermined(paper):
    """What the identification reports on the paper's campaigns: K1 ~100 %, C3 ~15 %, while
    C1, eps_r and rho_s are pinned to a fraction of a per cent."""
    se = paper.relative_std()
    assert se["K1"] > 0.5 and 0.1 < se["C3"] < 0.5
    assert se["C1"] < 1e-3 and se["eps_r"] < 1e-3 and se["rho_s"] < 1e-3
    # the ramp carries the elastic information: without it C3 is far worse
    assert paper.relative_std("theta1-ramp")["C3"] > 3 * se["C3"]
    # the matrix is symmetric positive definite, the nuisances included
    F = paper.matrix()
    assert np.allclose(F, F.T, rtol=1e-12, atol=0)
    assert np.linalg.eigvalsh(F / np.sqrt(np.outer(np.diag(F), np.diag(F))))[0] > 0


def test_an_axial_force_sensor_determines_K1(tube, paper):
    with_force = fisher_information(tube, paper_campaign(tube), sensors=Sensors(axial_force=1e-3))
    se, se0 = with_force.relative_std(), paper.relative_std()
    assert se["K1"] < 1e-3 < se0["K1"]
    assert all(se[k] <= se0[k] * (1 + 1e-9) for k in se)  # more data never loses information


def test_the_information_is_that_of_the_replayed_radius(tube):
    """One prescribed experiment, radius only: F equals JᵀJ of the replayed radius by
    central differences in the fit coordinates, at the row weights the rig's rate gives."""
    from jaxdea._design import _rows

    exp = DesignedExperiment("ramp", "theta1", 30.0, jnp.array([0.0, 30.0]), jnp.array([0.0, 120.0 * MMHG]),
                             jnp.array([0.0]), jnp.array([0.0]), smooth=False, grid_points=61)
    prob = _problem(tube, ("K1", "Ca", "Cb", "Cg"), None, None, 2)
    theta0 = prob.layout.to_theta(tube.params)
    inp = _inputs(exp)
    info = fisher_information(tube, [exp], params=("K1", "Ca", "Cb", "Cg"))
    h = 1e-5
    rows = jax.jit(lambda th: _rows(th, jnp.zeros(_n_nuisances(exp)), inp, prob))
    J = np.stack([(np.asarray(rows(theta0.at[j].add(h))) - np.asarray(rows(theta0.at[j].add(-h)))) / (2 * h)
                  for j in range(4)], axis=1)
    F_fd = J.T @ J
    F = info.matrix()[:4, :4]
    assert np.allclose(F, F_fd, rtol=1e-5, atol=1e-5 * np.max(np.abs(F)))


def test_an_experiments_factor_is_computed_once_per_content(tube, monkeypatch):
    """The information keeps the factors it computed, by their content: the same
    experiment at the same tube and sensors again computes nothing; another sensor noise
    or another tube is computed anew, and a kept factor cannot be written to."""
    info_module = sys.modules["jaxdea._design._information"]
    block, calls = info_module._block_jit, []
    monkeypatch.setattr(info_module, "_block_jit", lambda inp, prob: calls.append(prob) or block(inp, prob))
    exp = DesignedExperiment("ramp", "theta1", 30.0, jnp.array([0.0, 30.0]), jnp.array([0.0, 120.0 * MMHG]),
                             jnp.array([0.0]), jnp.array([0.0]), smooth=False, grid_points=61)
    params = ("K1", "Ca", "Cb", "Cg")
    first = fisher_information(tube, [exp], params=params, sensors=Sensors(radius=3e-6))
    again = fisher_information(tube, [exp], params=params, sensors=Sensors(radius=3e-6))
    assert len(calls) == 1 and np.array_equal(first.matrix(), again.matrix())
    with pytest.raises(ValueError, match="read-only"):
        first.factors["ramp"][0, 0] = 0.0
    # the radius rows alone carry the parameters' information: twice the noise, a quarter
    noisier = fisher_information(tube, [exp], params=params, sensors=Sensors(radius=6e-6))
    assert len(calls) == 2
    assert np.allclose(noisier.matrix()[:4, :4], first.matrix()[:4, :4] / 4, rtol=1e-9, atol=0)
    fisher_information(perturbed_tube(jax.random.key(3), 0.1, tube), [exp], params=params,
                       sensors=Sensors(radius=3e-6))
    assert len(calls) == 3


def test_the_information_of_blocked_steps_is_the_fits_own():
    """The design's information on two blocked-syringe steps against the joint fit's
    Gauss–Newton information on their rig records, at the truth: the same replay (the
    voltage held between samples, as the rig holds it), the same nuisances (the law's
    level and slope, the slope about the record's mean swept volume). Compared as the
    parameters' precision with the nuisances marginalised, so that a nuisance the two
    model differently shows."""
    from jaxdea import TubeParams, fit_stage

    tube = Tube(dataclasses.replace(TubeParams(), k=jnp.array([610.0, 1760.0]), eta=jnp.array([130.0, 1.18])))
    steps = paper_campaign(tube, step_s=2.0)[1:]
    records = [r.record for r in run_design_on_rig(VirtualRig(tube=tube), steps, seed=0)]
    fit = fit_stage("joint", records, tube, max_steps=1, coordinates="log", jacobian="exact", prior_sigma=None)
    info = fisher_information(tube, steps)
    p = info.n_params
    design_cov = np.linalg.inv(info.matrix())[:p, :p]
    sd = np.asarray(fit.std)
    fit_cov = np.asarray(fit.correlation) * np.outer(sd, sd)
    assert list(fit.labels) == info.labels[:p]
    for name in ("eps_r", "rho_s", "eta0", "k1", "eta1", "k2", "eta2"):
        i = info.labels.index(name)
        design_std = 1.0 / np.sqrt(np.linalg.inv(design_cov)[i, i])
        fit_std = 1.0 / np.sqrt(np.linalg.inv(fit_cov)[i, i])
        assert design_std == pytest.approx(fit_std, rel=0.02), name


@pytest.fixture(scope="module")
def prior_problems(tube):
    """The default design problem (the CLI's: the two steps fixed, two experiments free)
    over a prior of two perturbed tubes, and over each of them twice. They share one
    compiled objective with each other, with `design_campaign` over two tubes and with
    the CLI run's `--prior-samples 2`."""
    ta, tb = (perturbed_tube(jax.random.key(k), 0.1, tube) for k in (1, 2))
    layout = design_layout(140.0, tube)
    prob = _problem(tube, STAGE_PARAMS["joint"], None, None, 2)

    def problem(prior):
        d, _ = _design_problem(tube, layout, ["K1", "C3"], criterion="A", params=STAGE_PARAMS["joint"],
                               limits=DesignLimits(), prob=prob, design_grid=121, prior=prior, say=lambda _m: None)
        return d

    return problem, problem([ta, tb]), problem([ta, ta]), problem([tb, tb])


def test_the_limit_point_and_the_pull_in_table(tube):
    R, P = limit_point(tube)
    from jaxdea._statics import prestretch_pressure

    for dR in (-1e-4, 1e-4):
        assert float(prestretch_pressure(tube, R + dR)) < P
    assert 130 * MMHG < P < 150 * MMHG
    Ps, us = _pull_in_table(tube, 0.95 * P)  # the design's table: one compiled program
    assert np.all(np.diff(np.asarray(us)) < 0)  # pressure lowers the pull-in voltage
    # the program holds no check (a host callback, which JAX's persistent cache refuses):
    # a table beyond the limit point is refused on the host, naming the first pressure
    assert "callback" not in str(eqx.filter_make_jaxpr(_pull_in_voltages)(tube, Ps)[0])
    with pytest.raises(StaticsError, match="no equilibrium at P="):
        _pull_in_table(tube, 1.2 * P)


def test_the_design_gradient_matches_central_differences(prior_problems):
    _, d, _, _ = prior_problems
    rng = np.random.default_rng(0)
    z0 = _unconstrained(d.free, float(d.P_max), 1e4)
    z = z0 + 0.1 * jnp.asarray(rng.standard_normal(z0.shape))
    value, g, (crit, peaks) = _value_and_grad(z, d)
    assert np.isfinite(float(value)) and np.all(np.asarray(peaks) < 1)
    for j in (0, 5, 9, 15):
        h = 1e-4
        fd = (float(_value_and_grad(z.at[j].add(h), d)[0]) - float(_value_and_grad(z.at[j].add(-h), d)[0])) / (2 * h)
        assert abs(float(g[j]) - fd) <= 1e-5 * max(abs(fd), 0.1 * float(jnp.max(jnp.abs(g)))), (j, float(g[j]), fd)


def test_a_bayesian_design_averages_the_criterion_and_holds_the_limits_on_every_tube(prior_problems):
    """Over a prior of two tubes the criterion is the mean of each tube's, and each
    constraint's peak the larger of the two: a problem of one tube twice over gives that
    tube's own values (the same compiled objective)."""
    problem, both, only_a, only_b = prior_problems
    assert float(both.P_max) == min(float(only_a.P_max), float(only_b.P_max))  # the lower limit point's box
    only_a, only_b = (eqx.tree_at(lambda d: d.P_max, d, both.P_max) for d in (only_a, only_b))
    z = _unconstrained(both.free, float(both.P_max), 1e4)
    (crit, peaks), (crit_a, peaks_a), (crit_b, peaks_b) = (_value_and_grad(z, d)[2] for d in (both, only_a, only_b))
    assert abs(float(crit_a) - float(crit_b)) > 1e-3  # the tubes differ in what the campaign says of them
    assert float(crit) == pytest.approx(0.5 * (float(crit_a) + float(crit_b)), rel=1e-12, abs=1e-12)
    assert np.array_equal(np.asarray(peaks), np.maximum(np.asarray(peaks_a), np.asarray(peaks_b)))
    with pytest.raises(ParameterError, match="prior"):
        problem([])


def test_a_design_lowers_the_targets_errors_within_the_limits(tube):
    """A few steps of the design (Adam, then L-BFGS) lower the targets' summed relative
    variances (the A criterion) on the experiments' own grids, from those of the layout it
    starts from; L-BFGS's line search lowers the objective at every iteration. Designed
    over a prior of the tube twice, whose criterion is the tube's own (as the Bayesian
    test shows), so that it runs the module's one compiled objective."""
    layout = design_layout(140.0, tube)
    res = design_campaign(tube, layout, ["K1", "C3"], steps=2, polish=4, starts=1, prior=[tube, tube])
    trace = res.history[0]
    assert trace[-1] < trace[0]
    assert len(trace) > 3 and all(b < a for a, b in zip(trace[2:], trace[3:])), trace
    assert all(0 <= p < 1 for p in res.peaks)
    se, se0 = res.information.relative_std(), fisher_information(tube, layout).relative_std()
    assert se["K1"] ** 2 + se["C3"] ** 2 < 0.8 * (se0["K1"] ** 2 + se0["C3"] ** 2), (se, se0)
    _, P_lim = limit_point(tube)
    for e in res.campaign:
        assert float(jnp.max(e.pressure)) <= 0.95 * P_lim and float(jnp.max(e.voltage)) <= 1e4
    with pytest.raises(Exception, match="targets"):
        design_campaign(tube, layout, ["K9"], steps=1, starts=1)
    with pytest.raises(ParameterError, match="polish = -1"):
        design_campaign(tube, layout, ["K1"], polish=-1)


def test_a_campaign_file_runs_on_the_rig(tmp_path, tube):
    exp = DesignedExperiment("short", "theta2-design", 2.0, jnp.array([0.0, 1.0, 2.0]),
                             jnp.array([80.0, 90.0, 85.0]) * MMHG, jnp.array([0.0, 1.0, 2.0]),
                             jnp.array([0.0, 2e3, 1e3]), free=("pressure", "voltage"))
    path = tmp_path / "campaign.json"
    write_campaign(str(path), [exp])
    back = read_campaign(str(path))
    assert back[0].name == "short" and np.allclose(back[0].voltage, exp.voltage)
    with pytest.raises(Exception, match="overwrite"):
        write_campaign(str(path), [exp])
    rec = run_design_on_rig(VirtualRig(tube=tube), back, seed=1)[0]
    assert rec.record.metadata["campaign"] == "theta2-design"
    assert rec.record.time.size == 2001
    u = np.asarray(rec.record.voltage)
    assert abs(u[1000] - 2e3) < 5.0 and abs(u[-1] - 1e3) < 5.0  # the knots, through the amplifier
    # the record names its commanded pressure knots; the identification fits the pressure
    # samples on that curve, and its information on the knot values is the design's nuisance prior
    assert rec.record.metadata["pressure_knots_s"] == "0,1,2"
    P_fit, basis, info_R = _smoothed_pressure(rec.record)
    sensor = float(np.std(rec.record.pressure - np.asarray(rec.run.true_pressure)))
    assert basis.shape == (2001, 3)
    assert float(np.sqrt(np.mean((P_fit - np.asarray(rec.run.true_pressure)) ** 2))) < 0.1 * sensor
    prob = _problem(tube, STAGE_PARAMS["joint"], None, None, 2)
    inp = _inputs(back[0])
    G_design = np.asarray(_nuisance_rows(inp, prob, None).T @ _nuisance_rows(inp, prob, None))[:3, :3]
    G_fit = info_R.T @ info_R
    assert np.allclose(G_design, G_fit, rtol=0.1, atol=0), (G_design, G_fit)
    bad_meta = dataclasses.replace(rec.record, metadata={**rec.record.metadata, "pressure_knots_s": "0,2,1"})
    with pytest.raises(RecordError, match="increasing"):
        _smoothed_pressure(bad_meta)
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"experiments": [{"name": "x"}]}))
    with pytest.raises(Exception, match="malformed"):
        read_campaign(str(bad))
    out = tmp_path / "records"
    assert cli.main(["rig", "design", str(path), "--out", str(out), "--seed", "2"]) == 0
    assert (out / "short.csv").exists() and (out / "manifest.json").exists()
    assert cli.main(["rig", "design", str(path), "--out", str(out)]) == 2  # refuses to overwrite
    assert cli.main(["rig", "design", "--out", str(tmp_path / "x")]) == 2  # no file


def test_design_cli_writes_the_campaign_errors_and_figure(tmp_path, capsys):
    out = tmp_path / "D"
    rc = cli.main(["design", "--params", "K1,C3", "--budget", "140s", "--starts", "1", "--steps", "2",
                   "--polish", "2", "--prior", "10%", "--prior-samples", "2", "--out", str(out)])
    assert rc == 0
    res = json.loads((out / "design.json").read_text())
    for k in ("relative_std_error", "paper_relative_std_error", "with_axial_force_sensor",
              "information_per_experiment", "constraint_peaks", "undetermined_by_design"):
        assert k in res, k
    assert res["with_axial_force_sensor"]["relative_std_error"]["K1"] < res["relative_std_error"]["K1"]
    assert res["prior_tubes"] == 2  # a Bayesian design: the errors at each of the prior's tubes
    K1 = res["prior_relative_std_error"]["K1"]
    assert 0 < K1["mean"] <= K1["largest"] and K1["largest"] != res["relative_std_error"]["K1"]
    assert (out / "design.png").stat().st_size > 0
    camp = read_campaign(str(out / "campaign.json"))
    assert abs(sum(e.duration for e in camp) - 140.0) < 1e-9
    assert "K1:" in capsys.readouterr().out
    assert cli.main(["design", "--starts", "1", "--steps", "1", "--out", str(out)]) == 2  # refuses to overwrite
    # going on from a campaign file: its length must be the budget
    assert cli.main(["design", "--start", str(out / "campaign.json"), "--budget", "100s",
                     "--out", str(tmp_path / "E")]) == 2
    assert "lasts 140 s" in capsys.readouterr().err
    assert cli.main(["design", "--start", str(out / "campaign.json"), "--prior", "10%", "--prior-samples", "2",
                     "--starts", "1", "--steps", "0", "--polish", "1", "--out", str(tmp_path / "E")]) == 0
    assert len(read_campaign(str(tmp_path / "E" / "campaign.json"))) == len(camp)
