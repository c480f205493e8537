"""jaxdea: a differentiable simulator, identifier and controller-design bench for the
dielectric elastomer actuator (DEA) tube of cardiac assist.

Importing jaxdea turns on JAX's float64 mode (`jax_enable_x64`): the model's charges
(~1e-4 C), capacitances (~1e-8 F) and leakage resistances (~1e13 Ω) need it. A run
started with float64 switched off again raises a clear error.

Importing jaxdea also raises XLA:CPU's small-while-loop threshold, so that each of its
time loops compiles to one kernel (`jaxdea._xla` has the rules and the opt-out,
`JAXDEA_XLA_SMALL_LOOPS=0`), and gives JAX's CPU backend one device per core, over which
jaxdea's batches split their members (`JAXDEA_CPU_DEVICES=1` keeps one). Import jaxdea
before creating any JAX array.
"""

import importlib.metadata

from . import _xla

XLA_OPTION = _xla.apply()
"""What importing jaxdea did with XLA:CPU's small-while-loop option: `"set"`, `"user"`
(already in `XLA_FLAGS`), `"opted-out"` (`JAXDEA_XLA_SMALL_LOOPS=0`), `"not-needed"`
(a jaxlib whose XLA:CPU needs no option) or `"too-late"` (JAX's backend had started)."""

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

CPU_DEVICES = _xla.apply_devices()
"""What importing jaxdea did with the CPU backend's device count: `"set"` (one per core),
`"user"` (a count the user chose), `"single"` (`JAXDEA_CPU_DEVICES=1`, or one core) or
`"too-late"` (JAX's backend had started)."""

from . import constants as constants  # noqa: E402
from . import units as units
from ._cache import enable_compilation_cache as enable_compilation_cache  # noqa: E402
from ._campaigns import perturbed_tube as perturbed_tube  # noqa: E402
from ._campaigns import run_campaigns as run_campaigns
from ._control import IDAPBC as IDAPBC  # noqa: E402
from ._control import PID as PID
from ._control import SampledController as SampledController
from ._control import SmoothStep as SmoothStep
from ._control import run_on_rig as run_on_rig
from ._control import simulate_closed_loop as simulate_closed_loop
from ._control import step_metrics as step_metrics
from ._deploy import Limits as Limits  # noqa: E402
from ._deploy import PlantSet as PlantSet
from ._deploy import evaluate_gains as evaluate_gains
from ._deploy import tune_deployable as tune_deployable
from ._deploy import tuning_problem as tuning_problem
from ._design import DesignedExperiment as DesignedExperiment  # noqa: E402
from ._design import DesignLimits as DesignLimits
from ._design import DesignResult as DesignResult
from ._design import Information as Information
from ._design import Sensors as Sensors
from ._design import design_campaign as design_campaign
from ._design import design_layout as design_layout
from ._design import fisher_information as fisher_information
from ._design import limit_point as limit_point
from ._design import paper_campaign as paper_campaign
from ._design import read_campaign as read_campaign
from ._design import run_design_on_rig as run_design_on_rig
from ._design import write_campaign as write_campaign
from ._errors import ControlError as ControlError  # noqa: E402
from ._errors import FitError as FitError
from ._errors import HeartError as HeartError
from ._errors import JaxdeaError as JaxdeaError
from ._errors import OutputError as OutputError
from ._errors import OverwriteError as OverwriteError
from ._errors import ParameterError as ParameterError
from ._errors import RecordError as RecordError
from ._errors import SimulationError as SimulationError
from ._errors import StaticsError as StaticsError
from ._errors import UnitError as UnitError
from ._feedforward import FeedforwardP as FeedforwardP  # noqa: E402
from ._heart import Activation as Activation  # noqa: E402
from ._heart import Heart as Heart
from ._heart import Windkessel as Windkessel
from ._heart import beat_metrics as beat_metrics
from ._heart import optimise_timing as optimise_timing
from ._heart import simulate_heartbeat as simulate_heartbeat
from ._identify import AbstractOptimiser as AbstractOptimiser  # noqa: E402
from ._identify import AdamLBFGS as AdamLBFGS
from ._identify import LevenbergMarquardt as LevenbergMarquardt
from ._identify import Minimum as Minimum
from ._identify import Minpack as Minpack
from ._identify import OptimistixLM as OptimistixLM
from ._identify import ReplayOptions as ReplayOptions
from ._identify import default_start as default_start
from ._identify import fit_creep_order as fit_creep_order
from ._identify import fit_stage as fit_stage
from ._identify import identify as identify
from ._identify import validation_rmse as validation_rmse
from ._inputs import AbstractInput as AbstractInput  # noqa: E402
from ._inputs import Constant as Constant
from ._inputs import PiecewiseLinear as PiecewiseLinear
from ._inputs import Ramp as Ramp
from ._inputs import SmoothKnots as SmoothKnots
from ._inputs import Sum as Sum
from ._inputs import ZeroOrderHold as ZeroOrderHold
from ._inputs import rate_limited_step as rate_limited_step
from ._law import AbstractLaw as AbstractLaw  # noqa: E402
from ._model import Kinematics as Kinematics  # noqa: E402
from ._model import Tube as Tube
from ._model_observer import ModelObserver as ModelObserver  # noqa: E402
from ._observe import EKF as EKF
from ._observe import AbstractObserver as AbstractObserver
from ._observe import Luenberger as Luenberger
from ._params import DEFAULT_PARAMS as DEFAULT_PARAMS  # noqa: E402
from ._params import Geometry as Geometry
from ._params import LogParams as LogParams
from ._params import TubeParams as TubeParams
from ._params import abc_to_yeoh as abc_to_yeoh
from ._params import from_log as from_log
from ._params import load_params as load_params
from ._params import save_params as save_params
from ._params import to_log as to_log
from ._params import yeoh_to_abc as yeoh_to_abc
from ._records import Record as Record  # noqa: E402
from ._records import read_record as read_record
from ._records import record_from_trajectory as record_from_trajectory
from ._records import write_record as write_record
from ._reproduce import reproduce as reproduce  # noqa: E402
from ._rig import Amplifier as Amplifier  # noqa: E402
from ._rig import OpenLoop as OpenLoop
from ._rig import Sensor as Sensor
from ._rig import VirtualRig as VirtualRig
from ._rodas import Rodas4 as Rodas4  # noqa: E402
from ._simulate import SolverOptions as SolverOptions  # noqa: E402
from ._simulate import Trajectory as Trajectory
from ._simulate import simulate as simulate
from ._statics import equilibrium as equilibrium  # noqa: E402
from ._statics import equilibrium_charge as equilibrium_charge
from ._statics import prestretch_pressure as prestretch_pressure
from ._statics import pull_in as pull_in
from ._statics import static_curve as static_curve
from ._statics import static_voltage as static_voltage
from ._statics import target_charge as target_charge
from ._tuning import Scenario as Scenario  # noqa: E402
from ._tuning import monte_carlo as monte_carlo
from ._tuning import one_at_a_time_sweep as one_at_a_time_sweep
from ._tuning import tracking_cost as tracking_cost
from ._tuning import tune as tune

__all__ = [
    "abc_to_yeoh",
    "AbstractInput",
    "AbstractLaw",
    "AbstractObserver",
    "AbstractOptimiser",
    "AdamLBFGS",
    "Activation",
    "Amplifier",
    "beat_metrics",
    "Constant",
    "ControlError",
    "tracking_cost",
    "DEFAULT_PARAMS",
    "default_start",
    "EKF",
    "FeedforwardP",
    "enable_compilation_cache",
    "equilibrium",
    "equilibrium_charge",
    "one_at_a_time_sweep",
    "fit_creep_order",
    "fit_stage",
    "from_log",
    "Geometry",
    "Heart",
    "HeartError",
    "IDAPBC",
    "identify",
    "FitError",
    "JaxdeaError",
    "Kinematics",
    "LevenbergMarquardt",
    "load_params",
    "LogParams",
    "Luenberger",
    "Minimum",
    "Minpack",
    "ModelObserver",
    "monte_carlo",
    "OpenLoop",
    "OptimistixLM",
    "optimise_timing",
    "OutputError",
    "OverwriteError",
    "ParameterError",
    "perturbed_tube",
    "PID",
    "PiecewiseLinear",
    "prestretch_pressure",
    "pull_in",
    "Ramp",
    "rate_limited_step",
    "read_record",
    "Record",
    "record_from_trajectory",
    "RecordError",
    "ReplayOptions",
    "reproduce",
    "Rodas4",
    "run_campaigns",
    "run_on_rig",
    "SampledController",
    "save_params",
    "Scenario",
    "Sensor",
    "simulate",
    "simulate_closed_loop",
    "simulate_heartbeat",
    "SimulationError",
    "SmoothStep",
    "SolverOptions",
    "static_curve",
    "static_voltage",
    "StaticsError",
    "step_metrics",
    "Sum",
    "target_charge",
    "to_log",
    "UnitError",
    "Trajectory",
    "Tube",
    "TubeParams",
    "tune",
    "tune_deployable",
    "tuning_problem",
    "evaluate_gains",
    "Limits",
    "PlantSet",
    "constants",
    "units",
    "validation_rmse",
    "VirtualRig",
    "Windkessel",
    "write_record",
    "XLA_OPTION",
    "CPU_DEVICES",
    "yeoh_to_abc",
    "ZeroOrderHold",
    "DesignedExperiment",
    "DesignLimits",
    "DesignResult",
    "Information",
    "Sensors",
    "SmoothKnots",
    "design_campaign",
    "design_layout",
    "fisher_information",
    "limit_point",
    "paper_campaign",
    "read_campaign",
    "run_design_on_rig",
    "write_campaign",
]

try:
    __version__ = importlib.metadata.version("jaxdea")
except importlib.metadata.PackageNotFoundError:  # pragma: no cover
    __version__ = "0+unknown"

# names kept for one release, each with a DeprecationWarning that names its replacement
_DEPRECATED = {"cost30": "tracking_cost", "fig14_sweep": "one_at_a_time_sweep", "RateLimitedStep": "rate_limited_step"}


def __getattr__(name):
    if name in _DEPRECATED:
        import warnings

        new = _DEPRECATED[name]
        warnings.warn(f"jaxdea.{name} is deprecated and will be removed; use jaxdea.{new}", DeprecationWarning,
                      stacklevel=2)
        return globals()[new]
    raise AttributeError(f"module 'jaxdea' has no attribute {name!r}")
