"""`reproduce`: the steps, then the report and `results.json`. The steps that need no
result of the ones they run beside go on a second thread, so that the machine's second
core compiles and runs them meanwhile: the heartbeat beside the campaigns and the fits;
beside the first fit, which needs only the Θ1 ramp, the other campaigns, the joint
refinement's programs and the PID grid on the rig; and three of the control studies
beside the others.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Callable

import jax

from .._heart import heartbeat_study
from .._misc import (
    is_incomplete,
    mark_complete,
    mark_incomplete,
    write_text,
)
from .._params import params_to_dict, save_params
from .._plot import plot_heartbeat
from .._rig import VirtualRig
from ..constants import PAPER_CQ, PAPER_DELTA
from ._identification import (
    _campaign_runs,
    _campaigns_message,
    _compile_fits_ahead,
    _fit_figure,
    _identification,
    _identification_figures,
    _of,
    _table2,
    _write_campaigns,
)
from ._report import FIGURES, markdown_to_html, report
from ._settings import (
    PAPER_TABLE2,
    PAPER_TABLE2_CURRENT,
    Settings,
    _command,
    _json_ready,
    _Steps,
    check_outputs,
)
from ._studies import DEPLOYABLE, OBSERVER, PID_GRID, PRESSURE_STEP, SWEEP, _control_studies, _pid_grid, _studies_beside

HEARTBEAT = "heartbeat: the tube in a Windkessel circulation"
OTHER_CAMPAIGNS = "campaigns: the Θ2 steps and the validation, and every record written"
AHEAD = "the joint refinement's programs, compiled while the staged fits run"
# the steps, numbered in this order; those beside the others (`_Steps.background`) print
# their number when they start
STEPS = ("campaigns: the Θ1 ramp", "identification", "validation (Table 2)", "IDA-PBC design and certificates",
         "tuning C_Q, δ", DEPLOYABLE, "PID vs IDA-PBC on the rig", SWEEP, OBSERVER, PRESSURE_STEP,
         HEARTBEAT, PID_GRID, OTHER_CAMPAIGNS, AHEAD, "report")


def _write_report(out_dir: str, res: dict, run: _Steps, overwrite: bool) -> dict:
    """The report (Markdown and HTML) from the results, then `results.json` with the
    report's own time in it."""
    res["timing_s"], res["seconds"] = dict(run.timing), run.seconds()
    res = _json_ready(res)
    md = report(res)
    write_text(os.path.join(out_dir, "report.md"), md, overwrite=overwrite)
    write_text(os.path.join(out_dir, "report.html"), markdown_to_html(md, out_dir), overwrite=overwrite)
    run.finish()
    res["timing_s"], res["seconds"] = dict(run.timing), run.seconds()
    write_text(os.path.join(out_dir, "results.json"), json.dumps(_json_ready(res), indent=2) + "\n",
               overwrite=overwrite)
    return res


def reproduce(out_dir: str, *, quick: bool = False, seed: int = 0, overwrite: bool = False,
              progress: Callable[[str], None] | None = None, settings: Settings | None = None) -> dict:
    """Run the paper's workflow on the virtual rig and write the report into `out_dir`
    (see the module docstring). Returns the results (also in `results.json`)."""
    from .. import __version__

    s = settings or (Settings.quick() if quick else Settings())
    check_outputs(out_dir, overwrite)
    os.makedirs(out_dir, exist_ok=True)
    # the outputs of an unfinished run are replaced by the next one
    overwrite = overwrite or is_incomplete(out_dir)
    mark_incomplete(out_dir, "jaxdea reproduce")
    run = _Steps(progress, STEPS)
    say = run.say

    def figure(name):
        return os.path.join(out_dir, FIGURES[name])

    rig = VirtualRig()  # Table 1 tube, default sensors
    truth = rig.tube
    key = jax.random.key(seed)
    # the heartbeat needs nothing the run finds: it runs beside the campaigns and the fits
    heartbeat = run.background((HEARTBEAT, lambda: heartbeat_study(rig, beats=s.heart_beats,
                                                                   optimise_steps=s.heart_steps, progress=say)))
    run.step("campaigns: the Θ1 ramp")
    say(_campaigns_message(s, seed))
    ramp = _campaign_runs(rig, seed, s, ramp=True)
    ramp_recs = [r.record for r in ramp]
    # the first fit needs only the ramp: beside it, the other records are run and all of
    # them written, the joint refinement's programs compiled on them, and then the PID grid,
    # which needs only the rig
    every = {}  # the records, for the steps after theirs on the same thread

    def other_campaigns():
        runs = ramp + _campaign_runs(rig, seed, s, ramp=False)
        _write_campaigns(runs, rig, seed, out_dir, overwrite)
        every["records"] = [r.record for r in runs]
        return every["records"]

    rest = run.background((OTHER_CAMPAIGNS, other_campaigns),
                          (AHEAD, lambda: _compile_fits_ahead(every["records"], s)),
                          (PID_GRID, lambda: _pid_grid(rig, s, key)))
    run.step("identification")
    model, idn = _identification(ramp_recs, lambda: rest.value(0)[len(ramp_recs):], truth.params, s, say)
    recs = rest.value(0)
    save_params(os.path.join(out_dir, "identified.json"), model.params,
                {"identification": {k: idn[k] for k in ("parameters", "undetermined", "creep")}}, overwrite=overwrite)
    beside = _studies_beside(run, model, rig, s, seed, key)
    _identification_figures(figure, model, recs)
    run.step("validation (Table 2)")
    table2 = _table2(model, truth, recs, rig)
    _fit_figure(figure("fig09"), model, _of(recs, "validation"), "validation records (cf. Fig. 9)")
    studies = _control_studies(run, figure, model, rig, s, key, beside, lambda: rest.value(2))
    heart = heartbeat.result()[0]
    plot_heartbeat(figure("heartbeat"), heart, overwrite=overwrite)
    run.step("report")
    res = {
        "jaxdea_reproduce": 1, "version": __version__, "mode": "quick" if quick else "full", "seed": seed,
        "command": _command(quick, seed, settings),
        "machine": f"{os.cpu_count()} CPU core(s), JAX {jax.__version__} on {jax.default_backend()}",
        "settings": dataclasses.asdict(s), "truth": params_to_dict(truth.params), "identification": idn,
        "table2": table2, **studies, "heartbeat": heart["summary"],
        "paper": {"C_Q": PAPER_CQ, "delta": PAPER_DELTA, "table2_radius_m": PAPER_TABLE2,
                  "table2_current_A": PAPER_TABLE2_CURRENT},
    }
    res = _write_report(out_dir, res, run, overwrite)
    mark_complete(out_dir)
    say(f"wrote {out_dir}/report.md, report.html, results.json and {len(FIGURES)} figures")
    return res
