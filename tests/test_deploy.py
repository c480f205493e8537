"""Constrained, robust tuning on the rig loop (`jaxdea._deploy`): the exact gradient of the
batch objective against central differences, the barrier keeping every plant within its
limits, refused infeasible starts, and `jaxdea tune` end to end."""

import dataclasses
import json

import jax.numpy as jnp
import numpy as np
import pytest
from helpers import compile_count

import jaxdea  # noqa: F401
from jaxdea import (
    ControlError,
    Limits,
    ParameterError,
    PlantSet,
    Scenario,
    evaluate_gains,
    tune_deployable,
    tuning_problem,
)
from jaxdea._deploy import _soft_max, _value_and_grad_jit, _value_jit, statistic
from jaxdea.cli import main
from jaxdea.constants import PAPER_CQ, PAPER_DELTA

# the CLI test below builds the very same problem: one compilation for the module
SCENARIO = Scenario(duration=0.2)
PLANTS = PlantSet.monte_carlo(2, 0, 0.1)
PAPER = {"C_Q": PAPER_CQ, "delta": PAPER_DELTA}


@pytest.fixture(scope="module")
def problem():
    return tuning_problem(SCENARIO, plants=PLANTS)


def test_an_unreachable_target_is_refused_before_any_run(problem):
    """Checked on the host (the compiled programs hold no check that calls back to it)."""
    below = dataclasses.replace(problem, scenario=dataclasses.replace(SCENARIO, target=0.0180))
    with pytest.raises(ControlError, match="target radius 1.8 cm is unreachable"):
        evaluate_gains(below, PAPER)


def test_limits_and_statistics_refuse_bad_values():
    with pytest.raises(ParameterError, match="max_field = -1"):
        Limits(max_field=-1.0)
    with pytest.raises(ParameterError, match="above the film's breakdown field"):
        Limits(max_field=90e6)
    with pytest.raises(ParameterError, match="statistic 'median'"):
        tuning_problem(SCENARIO, statistic="median")
    with pytest.raises(ParameterError, match="unknown loop"):
        tuning_problem(SCENARIO, loop="sampled")
    c = jnp.arange(1.0, 11.0)
    assert float(statistic(c, "mean")) == 5.5
    assert float(statistic(c, "cvar:0.8")) == 9.5  # the mean of the worst two of ten
    assert float(statistic(c, "quantile:1")) == 10.0


def test_soft_max_bounds_the_peak_from_above():
    x = jnp.asarray(np.random.default_rng(1).uniform(0.0, 1.0, 3001))
    tau = 1e-3
    s = float(_soft_max(x, tau))
    assert float(jnp.max(x)) <= s <= float(jnp.max(x)) + tau * np.log(x.size)


def test_exact_gradient_of_the_batch_objective_matches_central_differences(problem):
    x = jnp.log(jnp.asarray([PAPER_CQ, PAPER_DELTA]))
    mu, scale = jnp.asarray(1e-3), jnp.asarray(0.5)  # the barrier term included
    v, g, _ = _value_and_grad_jit(problem, x, mu, scale)
    h = 1e-5
    fd = np.array([(float(_value_jit(problem, x.at[j].add(h), mu, scale)[0])
                    - float(_value_jit(problem, x.at[j].add(-h), mu, scale)[0])) / (2 * h) for j in range(2)])
    assert np.isfinite(float(v))
    np.testing.assert_allclose(np.asarray(g), fd, rtol=1e-5)


def test_barrier_keeps_every_plant_within_an_active_field_limit(problem):
    peak = float(np.max(evaluate_gains(problem, PAPER)["peak_field_V_per_m"]))
    # a limit just above what the paper's point reaches: faster gains must stop at it
    tight = tuning_problem(SCENARIO, plants=PLANTS, limits=Limits(max_field=1.05 * peak))
    r = tune_deployable(tight, PAPER, steps=6)
    assert r.statistic < r.start_statistic
    assert all(m >= 0 for m in r.margins.values())
    m = evaluate_gains(tight, r.values)
    assert np.all(m["peak_field_V_per_m"] <= 1.05 * peak) and not np.any(m["tripped"])
    # the limit was active: the field went up to within a few per cent of it
    assert r.margins["field"] < 0.05
    with pytest.raises(ParameterError, match="reaches .*x its field limit"):
        tune_deployable(tuning_problem(SCENARIO, plants=PLANTS, limits=Limits(max_field=0.5 * peak)), PAPER, steps=1)


def test_cli_tune_writes_gains_margins_check_and_figure(tmp_path, capsys):
    out = tmp_path / "robust.json"
    args = ["tune", "--duration", "0.2s", "--robust", "10%", "--samples", "2", "--steps", "2",
            "--start-cq", "299.73nF", "--start-delta", "93.064kOhm", "--check-samples", "2", "--out", str(out)]
    assert main(args) == 0
    d = json.loads(out.read_text())
    assert d["loop"] == "rig" and d["observer"] == "luenberger" and d["tuning_plants"]["n"] == 2
    assert d["tuned"]["statistic"] <= d["tuned"]["start_statistic"]
    assert all(m >= 0 for m in d["tuned"]["margins"].values())
    assert set(d["check"]["summary"]) == {"tuned", "start", "paper"}
    assert (tmp_path / "robust.png").stat().st_size > 10_000
    before = out.read_bytes()
    assert main(args) == 2 and "refusing to overwrite" in capsys.readouterr().err
    assert out.read_bytes() == before
    assert main(["tune", "--method", "nelder-mead", "--out", str(tmp_path / "nm.json")]) == 2
    assert "add --paper" in capsys.readouterr().err


def test_one_compiled_program_serves_every_target(problem):
    """The target is traced, not a static part of the program: the gains evaluated on a
    loop that stays at the pre-stretch compile nothing new, and that loop stays at rest
    where the step's loop is still on its way. Nor is the plants' label: a check set of
    as many plants runs the same program; nor the rig's noise seed."""
    step = evaluate_gains(problem, PAPER)
    at_rest = dataclasses.replace(problem, scenario=dataclasses.replace(SCENARIO, target=SCENARIO.prestretch))
    check = PlantSet.monte_carlo(2, 5, 0.1)
    assert check.label != problem.plants_label
    with compile_count() as compiles:
        rest = evaluate_gains(at_rest, PAPER)
        on_check = evaluate_gains(problem, PAPER, check)
        other_noise = evaluate_gains(dataclasses.replace(problem, seed=1), PAPER)
        same_noise = evaluate_gains(dataclasses.replace(problem, seed=0), PAPER)
    assert compiles.value == 0
    assert not np.array_equal(on_check["cost"], step["cost"])  # other plants, other costs
    assert not np.array_equal(other_noise["cost"], step["cost"])  # other sensor noise
    assert np.array_equal(same_noise["cost"], step["cost"])
    assert np.all(rest["steady_state_error_m"] < 1e-7) and np.all(rest["overshoot_m"] < 1e-7)
    assert np.all(step["steady_state_error_m"] > 1e-5)
