"""jaxdea: a differentiable simulator, identifier and controller-design bench for the
dielectric elastomer actuator (DEA) tube of cardiac assist.

Importing jaxdea turns on JAX's float64 mode (`jax_enable_x64`): the model's charges
(~1e-4 C), capacitances (~1e-8 F) and leakage resistances (~1e13 Ω) need it. A run
started with float64 switched off again raises a clear error.
"""

import importlib.metadata

import jax

jax.config.update("jax_enable_x64", True)

from . import units as units  # noqa: E402
from ._errors import (  # noqa: E402
    JaxdeaError as JaxdeaError,
    OverwriteError as OverwriteError,
    ParameterError as ParameterError,
    RecordError as RecordError,
    SimulationError as SimulationError,
    StaticsError as StaticsError,
)
from ._inputs import (  # noqa: E402
    AbstractInput as AbstractInput,
    Constant as Constant,
    PiecewiseLinear as PiecewiseLinear,
    Ramp as Ramp,
    RateLimitedStep as RateLimitedStep,
    Sum as Sum,
)
from ._model import Kinematics as Kinematics, Tube as Tube  # noqa: E402
from ._params import (  # noqa: E402
    DEFAULT_PARAMS as DEFAULT_PARAMS,
    Geometry as Geometry,
    LogParams as LogParams,
    TubeParams as TubeParams,
    abc_to_yeoh as abc_to_yeoh,
    from_log as from_log,
    load_params as load_params,
    save_params as save_params,
    to_log as to_log,
    yeoh_to_abc as yeoh_to_abc,
)
from ._records import (  # noqa: E402
    Record as Record,
    read_record as read_record,
    record_from_trajectory as record_from_trajectory,
    write_record as write_record,
)
from ._simulate import SolverOptions as SolverOptions, Trajectory as Trajectory, simulate as simulate  # noqa: E402
from ._statics import (  # noqa: E402
    equilibrium as equilibrium,
    equilibrium_charge as equilibrium_charge,
    prestretch_pressure as prestretch_pressure,
    pull_in as pull_in,
    static_curve as static_curve,
    static_voltage as static_voltage,
)

try:
    __version__ = importlib.metadata.version("jaxdea")
except importlib.metadata.PackageNotFoundError:  # pragma: no cover
    __version__ = "0+unknown"
