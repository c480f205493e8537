"""Optimal experiment design: the campaign whose records pin down chosen parameters.

The campaign and its files (`_campaign`), a campaign's Fisher information from the
identification replay's sensitivities (`_information`), and the design by gradient within
the rig's limits (`_optimal`). The module docstrings of `_information` and `_optimal` give
the method.
"""

from ._campaign import KNOTS as KNOTS
from ._campaign import PHYSICAL as PHYSICAL
from ._campaign import DesignedExperiment as DesignedExperiment
from ._campaign import design_layout as design_layout
from ._campaign import experiment_from_dict as experiment_from_dict
from ._campaign import paper_campaign as paper_campaign
from ._campaign import read_campaign as read_campaign
from ._campaign import run_design_on_rig as run_design_on_rig
from ._campaign import total_duration as total_duration
from ._campaign import write_campaign as write_campaign
from ._information import PRIOR_NODES as PRIOR_NODES
from ._information import PRIOR_STD as PRIOR_STD
from ._information import Information as Information
from ._information import Sensors as Sensors
from ._information import _block as _block
from ._information import _block_jit as _block_jit
from ._information import _corrected as _corrected
from ._information import _gas_law as _gas_law
from ._information import _information as _information
from ._information import _Inputs as _Inputs
from ._information import _inputs as _inputs
from ._information import _jacobian as _jacobian
from ._information import _n_nuisances as _n_nuisances
from ._information import _nuisance_rows as _nuisance_rows
from ._information import _pad as _pad
from ._information import _physical_covariance as _physical_covariance
from ._information import _physical_labels as _physical_labels
from ._information import _physical_logs as _physical_logs
from ._information import _placed as _placed
from ._information import _Problem as _Problem
from ._information import _problem as _problem
from ._information import _rows as _rows
from ._information import _signals as _signals
from ._information import _states as _states
from ._information import _to_physical as _to_physical
from ._information import _weighted as _weighted
from ._information import fisher_information as fisher_information
from ._optimal import CRITERIA as CRITERIA
from ._optimal import DesignLimits as DesignLimits
from ._optimal import DesignResult as DesignResult
from ._optimal import _criterion_of as _criterion_of
from ._optimal import _Design as _Design
from ._optimal import _design_problem as _design_problem
from ._optimal import _fixed_rows as _fixed_rows
from ._optimal import _free_block as _free_block
from ._optimal import _knots as _knots
from ._optimal import _objective as _objective
from ._optimal import _offsets as _offsets
from ._optimal import _pull_in_table as _pull_in_table
from ._optimal import _pull_in_voltages as _pull_in_voltages
from ._optimal import _stack as _stack
from ._optimal import _unconstrained as _unconstrained
from ._optimal import _value_and_grad as _value_and_grad
from ._optimal import design_campaign as design_campaign
from ._optimal import limit_point as limit_point
