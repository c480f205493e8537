"""Differentiable controller tuning (cost (30), Fig. 12) and vectorised robustness
studies (Fig. 14, Monte Carlo), sharded over all JAX devices.

Cost (30) of SPEC §5 on the closed loop sampled at `ts`:
$f = \\int_0^{t_f} t\\,|r - r^*|/10^{-4}\\,dt + \\int_0^{t_f} |\\dot u|^2/10^8\\,dt$.
For gradients $|e|$ is smoothed to $\\sqrt{e^2 + \\epsilon^2}$ with $\\epsilon$ = 1 nm
(a change of the ITAE term below $t_f^2\\epsilon/2\\cdot10^4$, i.e. < 1e-4 for
t_f = 3 s) and $\\dot u$ is the first difference of the 1 kHz samples (the control of
the continuous loop is smooth; on the rig it is what the amplifier sees); both
integrals use the trapezoidal rule.

The costs and their gradients (`_costs`), the tuners (`_tune`), and the batches of
perturbed plants (`_sweeps`).
"""

from .._misc import batch_mode as batch_mode
from ._costs import Scenario as Scenario
from ._costs import _cost_and_grad_jit as _cost_and_grad_jit
from ._costs import _cost_jit as _cost_jit
from ._costs import controller_cost as controller_cost
from ._costs import cost as cost
from ._costs import cost_and_gradient as cost_and_gradient
from ._costs import idapbc_gains as idapbc_gains
from ._costs import loop_cost as loop_cost
from ._costs import pid_gains as pid_gains
from ._costs import tracking_cost as tracking_cost
from ._sweeps import SWEEP_PARAMS as SWEEP_PARAMS
from ._sweeps import SWEEP_RTOL as SWEEP_RTOL
from ._sweeps import _members as _members
from ._sweeps import _scale_params as _scale_params
from ._sweeps import _scaled_member as _scaled_member
from ._sweeps import _sharded as _sharded
from ._sweeps import _sharded_vmap as _sharded_vmap
from ._sweeps import _vmapped as _vmapped
from ._sweeps import loop_metrics as loop_metrics
from ._sweeps import monte_carlo as monte_carlo
from ._sweeps import one_at_a_time_sweep as one_at_a_time_sweep
from ._sweeps import sensitivities as sensitivities
from ._tune import OptaxDirections as OptaxDirections
from ._tune import TuneResult as TuneResult
from ._tune import _central_gradient as _central_gradient
from ._tune import _descent_direction as _descent_direction
from ._tune import _quasi_newton as _quasi_newton
from ._tune import _timed as _timed
from ._tune import backtracking_lbfgs as backtracking_lbfgs
from ._tune import tune as tune
