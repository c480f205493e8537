"""`experiments/tuning.ipynb` runs on a short horizon (JAXDEA_QUICK=1) and its numbers
hold: the exact gradient of cost (30) equals central differences, the tuner's fast
gradient is close, both tuners lower the cost and the gradient one reaches
Nelder–Mead's, PID gains tune
through the same machinery, and the Fig. 14 sweep is finite and stable."""

import json
from pathlib import Path

import numpy as np

NOTEBOOK = Path(__file__).resolve().parents[1] / "experiments" / "tuning.ipynb"


def test_tuning_notebook_runs_on_a_short_horizon(monkeypatch):
    monkeypatch.setenv("JAXDEA_QUICK", "1")
    cells = [c for c in json.loads(NOTEBOOK.read_text())["cells"] if c["cell_type"] == "code"]
    assert cells, "no code cells in the notebook"
    ns: dict = {}
    for i, cell in enumerate(cells):
        exec(compile("".join(cell["source"]), f"{NOTEBOOK.name}, code cell {i}", "exec"), ns)
    assert ns["sc"].duration == 0.3  # the short horizon was taken
    np.testing.assert_allclose(ns["exact"], ns["fd"], rtol=1e-5)
    bias = np.abs(np.asarray(ns["fast"]) - ns["exact"]) / np.abs(ns["exact"])
    assert np.all(bias < 3e-2), bias
    g, nm = ns["res"]["gradient"], ns["res"]["nelder-mead"]
    start_cost = g.history[0]["cost"]
    assert g.cost < start_cost and nm.cost < start_cost
    assert g.cost <= nm.cost * (1 + 1e-9), (g.cost, nm.cost)
    pid = ns["pid"]["gradient"]
    assert pid.cost < pid.history[0]["cost"] and set(pid.values) == {"kp", "ki", "kd"}
    m = ns["out"]["metrics"]
    assert np.all(np.isfinite(m["steady_state_error_m"])) and np.all(m["stable"])
