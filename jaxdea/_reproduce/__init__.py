"""`jaxdea reproduce`: the paper's whole workflow on the virtual rig, one report.

In order: the Θ1/Θ2/validation campaigns on the rig (Table 1 tube, the rig's default
sensor noise) → staged identification from `default_start()` (Θ1, Θ2 with the
model-order loop, ρ) → Table 2 → the IDA-PBC certificates at 1.88 and 1.95 cm on the
identified model → tuning of C_Q, δ by gradient and by Nelder–Mead → the PID comparison
on the rig → the Fig. 14 robustness sweep → the observer-based loop on a second tube
(section 5). Everything the report says is measured in the run and written to
`results.json`; the figures are drawn from the same arrays.

The run's settings (`_settings`), the identification (`_identification`), the control
studies (`_studies`), the driver (`_run`) and the report from `results.json` (`_report`).
"""

from ._identification import _identification as _identification
from ._identification import _yeoh_relative_std as _yeoh_relative_std
from ._report import FIGURES as FIGURES
from ._report import markdown_to_html as markdown_to_html
from ._report import report as report
from ._run import reproduce as reproduce
from ._settings import OUTPUTS as OUTPUTS
from ._settings import PRESTRETCH as PRESTRETCH
from ._settings import TARGETS as TARGETS
from ._settings import Settings as Settings
from ._settings import check_outputs as check_outputs
