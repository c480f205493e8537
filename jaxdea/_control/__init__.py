"""Controllers of the tube: IDA-PBC (section 4, Proposition 5, SPEC §5), a PID baseline,
the reference, and the closed loop in continuous time and on the rig.

The laws are `AbstractLaw`s (`_law`), one module each here (`_idapbc`, `_pid`); the
loops (`_loop`) call them through that interface only.
"""

from ._idapbc import IDAPBC as IDAPBC
from ._loop import ClosedLoopRun as ClosedLoopRun
from ._loop import SampledController as SampledController
from ._loop import _check_law as _check_law
from ._loop import _closed_loop as _closed_loop
from ._loop import run_on_rig as run_on_rig
from ._loop import simulate_closed_loop as simulate_closed_loop
from ._loop import step_metrics as step_metrics
from ._pid import PID as PID
from ._reference import SmoothStep as SmoothStep
