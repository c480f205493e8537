"""Identification through the simulation (section 3.1 of the paper, SPEC §4).

Each record is replayed: its measured pressure (linear between samples) and voltage
(zero-order hold when the record says `voltage_hold: zoh`, as the rig writes, else
linear) drive the model from the equilibrium at the first sample, integrated by the
same fixed-step L-stable RODAS4 as the rig (`_integrate`), and the simulated radius and
current are compared with the measured ones. Records of one length are batched with
`vmap`. Residuals are weighted by the sensors' noise (`sigma_radius`, `sigma_current`),
so that at the optimum the loss per sample is ~1 and the Gauss–Newton covariance is
in the right units.

Stages (SPEC §4): Θ1 = [K1, C1, C2, C3] on the slow ramp (radius), through the Yeoh
re-parameterisation $C_\\alpha, C_\\beta, C_\\gamma > 0$; Θ2 = [η0, k_j, η_j, εr] on the
voltage steps (radius); ρ = [ρ_s, ρ_p] on the current over the first second after the
voltage comes on; `joint` = all of them on all records. Positive parameters are fitted
in log space.

The package, a module per concept: `_experiment` (records made ready to replay),
`_replay` (the replay itself), `_coordinates` (what a fit moves), `_residuals`,
`_uncertainty`, `_noise` (the sensors' noise), `_campaign` (which records a stage fits),
`_static` (Θ1's static start), `_optimise` (the least-squares loops), `_stages`
(`fit_stage`), `_branches` and `_order` (the creep model's order, `identify`).
"""

from ._branches import _BRANCH_LADDER as _BRANCH_LADDER
from ._branches import _grow as _grow
from ._branches import _with_branches as _with_branches
from ._branches import default_start as default_start
from ._branches import reduced_truth as reduced_truth
from ._campaign import guess_campaign as guess_campaign
from ._campaign import with_campaigns as with_campaigns
from ._coordinates import LINEAR_SCALE as LINEAR_SCALE
from ._coordinates import Layout as Layout
from ._coordinates import _via_log_coordinates as _via_log_coordinates
from ._coordinates import fit_values as fit_values
from ._coordinates import relative_std as relative_std
from ._experiment import FIT_RATE as FIT_RATE
from ._experiment import SETTLE_TIME as SETTLE_TIME
from ._experiment import Experiment as Experiment
from ._experiment import _smoothed_pressure as _smoothed_pressure
from ._experiment import _truncate as _truncate
from ._experiment import block_means as block_means
from ._experiment import experiment_from_record as experiment_from_record
from ._experiment import knot_basis as knot_basis
from ._experiment import noisy_signal as noisy_signal
from ._experiment import settled_blocks as settled_blocks
from ._experiment import smoothed_pressure as smoothed_pressure
from ._experiment import syringe_pressure as syringe_pressure
from ._noise import NOISE_FREE as NOISE_FREE
from ._noise import SENSOR_NOISE as SENSOR_NOISE
from ._noise import sensor_noise as sensor_noise
from ._noise import white_noise as white_noise
from ._optimise import CRAWL_WINDOW as CRAWL_WINDOW
from ._optimise import STOP_DECREMENT as STOP_DECREMENT
from ._optimise import AbstractOptimiser as AbstractOptimiser
from ._optimise import AdamLBFGS as AdamLBFGS
from ._optimise import LevenbergMarquardt as LevenbergMarquardt
from ._optimise import Minimum as Minimum
from ._optimise import Minpack as Minpack
from ._optimise import OptimistixLM as OptimistixLM
from ._optimise import _crawling as _crawling
from ._optimise import optimiser_from_name as optimiser_from_name
from ._order import OrderResult as OrderResult
from ._order import _more_branches as _more_branches
from ._order import _undetermined_branches as _undetermined_branches
from ._order import fit_creep_order as fit_creep_order
from ._order import identify as identify
from ._order import information_criteria as information_criteria
from ._order import joint_starts as joint_starts
from ._replay import plot_fit as plot_fit
from ._replay import replay as replay
from ._replay import replay_states as replay_states
from ._replay import replay_substeps as replay_substeps
from ._replay import substeps_for as substeps_for
from ._replay import validation_rmse as validation_rmse
from ._residuals import make_residuals as make_residuals
from ._stages import STAGE_PARAMS as STAGE_PARAMS
from ._stages import STAGE_SIGNALS as STAGE_SIGNALS
from ._stages import STAGES as STAGES
from ._stages import ReplayOptions as ReplayOptions
from ._stages import fit_stage as fit_stage
from ._static import creep_lag_force as creep_lag_force
from ._static import static_start as static_start
from ._uncertainty import FitResult as FitResult
from ._uncertainty import gauss_newton_decrement as gauss_newton_decrement
from ._uncertainty import uncertainty as uncertainty
