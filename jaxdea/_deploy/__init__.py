"""Tuning a controller that can be deployed: cost (30) under the rig's limits, over a set
of perturbed plants, on the loop that runs.

The batch of plants, the limits and the loop's terms (`_plants`, whose docstring gives
the constraints and the loops); the problem, its log-barrier objective and exact gradient,
and the tuner (`_problem`, whose docstring gives the method).
"""

from ._plants import BARRIER_WEIGHTS as BARRIER_WEIGHTS
from ._plants import LOOPS as LOOPS
from ._plants import OBSERVERS as OBSERVERS
from ._plants import Limits as Limits
from ._plants import PlantSet as PlantSet
from ._plants import _check_spread as _check_spread
from ._plants import _check_statistic as _check_statistic
from ._plants import _member_terms as _member_terms
from ._plants import _run_member as _run_member
from ._plants import _soft_max as _soft_max
from ._plants import statistic as statistic
from ._problem import DeployedTuning as DeployedTuning
from ._problem import TuningProblem as TuningProblem
from ._problem import _infeasible as _infeasible
from ._problem import _terms_jit as _terms_jit
from ._problem import _value_and_grad_jit as _value_and_grad_jit
from ._problem import _value_jit as _value_jit
from ._problem import check_summary as check_summary
from ._problem import evaluate_gains as evaluate_gains
from ._problem import objective as objective
from ._problem import tune_deployable as tune_deployable
from ._problem import tuning_problem as tuning_problem
from ._problem import value_and_gradient as value_and_gradient
