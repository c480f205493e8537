"""An observer added as one module (`jaxdea._model_observer`): it runs in the rig's loop
through the `AbstractObserver` interface alone."""

import jax
import numpy as np
import pytest

from jaxdea import (
    AbstractObserver,
    ControlError,
    FeedforwardP,
    ModelObserver,
    SampledController,
    SmoothStep,
    Tube,
    VirtualRig,
    prestretch_pressure,
    run_on_rig,
)

R0, R1 = 0.0185, 0.0190


def test_the_model_alone_is_exact_on_its_own_noise_free_plant():
    tube = Tube()
    P = prestretch_pressure(tube, R0)
    law = FeedforwardP(tube, SmoothStep(R0, R1, 0.0, 0.3), P, 1e5)
    observer = ModelObserver(tube)
    assert isinstance(observer, AbstractObserver)
    rig = VirtualRig(tube=tube).noiseless()
    run = run_on_rig(rig, SampledController(law, observer), P, 0.5, key=jax.random.key(0))
    R_hat = np.asarray(jax.vmap(tube.radius)(run.estimates))
    # the same RODAS4 step as the rig's, under the same voltage and pressure
    assert np.max(np.abs(R_hat - np.asarray(run.radius))) < 1e-10
    assert abs(float(run.radius[-1]) - R1) < 0.1 * (R1 - R0)


@pytest.mark.parametrize("dt", [0.0, -1e-3])
def test_a_sample_period_that_is_not_positive_is_named(dt):
    with pytest.raises(ControlError, match="dt"):
        ModelObserver(Tube(), dt)
