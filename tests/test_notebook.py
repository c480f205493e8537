"""`experiments/tuning.ipynb` runs on a short horizon (JAXDEA_QUICK=1) and its numbers
hold: the exact gradient of cost (30) equals central differences, the tuner's fast
gradient is close, both tuners lower the cost and the gradient one reaches
Nelder–Mead's, and PID gains tune
through the same machinery (the Fig. 14 cell is skipped on the short run: test_tuning.py)."""

import json
from pathlib import Path

import numpy as np

from jaxdea.cli import main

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


def test_cli_tune_pid_writes_history_and_refuses_to_overwrite(tmp_path, capsys):
    """`jaxdea tune --controller pid` end to end (the notebook's scenario and PID start:
    the same compiled loops)."""
    out = tmp_path / "pid.json"
    args = ["tune", "--controller", "pid", "--duration", "0.3s", "--steps", "4", "--method", "both", "--out", str(out)]
    assert main(args) == 0
    d = json.loads(out.read_text())
    assert d["controller"] == "pid" and set(d["results"]) == {"gradient", "nelder-mead"}
    for r in d["results"].values():
        assert set(r["values"]) == {"kp", "ki", "kd"} and r["cost"] <= r["history"][0]["cost"]
    assert (tmp_path / "pid.png").stat().st_size > 10_000
    before = out.read_bytes()
    assert main(args) == 2 and "refusing to overwrite" in capsys.readouterr().err
    assert out.read_bytes() == before
    assert main(["tune", "--controller", "pid", "--start-kp", "-1", "--out", str(tmp_path / "bad.json")]) == 2
    assert "must be finite and > 0" in capsys.readouterr().err
