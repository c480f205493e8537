"""A control law added as one module (`jaxdea._feedforward`): it runs in every loop through
the `AbstractLaw` interface alone."""

import jax
import numpy as np
import pytest

from jaxdea import (
    AbstractLaw,
    ControlError,
    FeedforwardP,
    SampledController,
    SmoothStep,
    Tube,
    VirtualRig,
    equilibrium,
    prestretch_pressure,
    run_on_rig,
    simulate_closed_loop,
    step_metrics,
)

R0, R1 = 0.0185, 0.0190


@pytest.fixture(scope="module")
def setup():
    tube = Tube()
    return tube, prestretch_pressure(tube, R0), SmoothStep(R0, R1, 0.0, 0.3)


def test_feedforward_holds_the_target_as_an_equilibrium(setup):
    tube, P, ref = setup
    law = FeedforwardP(tube, ref, P, 0.0)
    assert isinstance(law, AbstractLaw)
    u = float(law.feedforward(1.0))
    R = float(tube.radius(equilibrium(tube, P, u)))
    assert abs(R - R1) < 1e-9


def test_proportional_action_reduces_the_creep_residue(setup):
    tube, P, ref = setup
    errors = []
    for kp in (0.0, 1e5, 1e6):
        m = step_metrics(simulate_closed_loop(tube, FeedforwardP(tube, ref, P, kp), P, 1.5))
        assert m["stable"] and m["overshoot_percent"] < 1.0
        errors.append(m["steady_state_error_m"])
    # the step is 500 µm; what is left is the creep branches' lag, shrunk by the loop gain
    assert errors[0] < 0.1 * (R1 - R0)
    assert errors[0] > errors[1] > errors[2]


def test_runs_on_the_rig_through_the_sampled_controller(setup):
    tube, P, ref = setup
    law = FeedforwardP(tube, ref, P, 1e5)
    run = run_on_rig(VirtualRig(tube=tube), SampledController(law, None), P, 1.0, key=jax.random.key(0))
    assert not np.any(np.asarray(run.tripped))
    assert abs(float(run.radius[-1]) - R1) < 0.1 * (R1 - R0)
    # it defines no closed-loop storage function
    assert np.all(np.isnan(np.asarray(run.H_d)))


def test_pressure_feedforward_is_refused_for_a_law_without_it(setup):
    tube, P, ref = setup
    with pytest.raises(ControlError, match="FeedforwardP"):
        SampledController(FeedforwardP(tube, ref, P, 1e5), None, pressure_feedforward=True)


@pytest.mark.parametrize("kp", [-1.0, float("nan")])
def test_bad_gain_is_named(setup, kp):
    tube, P, ref = setup
    with pytest.raises(ControlError, match="kp"):
        FeedforwardP(tube, ref, P, kp)
