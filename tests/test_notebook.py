"""The notebooks of `experiments/` run on short horizons (JAXDEA_QUICK=1) and their numbers
hold.

- `tuning.ipynb`: the exact gradient of cost (30) equals central differences, the tuner's
  fast gradient is close, both tuners lower the cost and the gradient one reaches
  Nelder–Mead's, and PID gains tune through the same machinery (the Fig. 14 cell is
  skipped on the short run: test_tuning.py).
- `identification.ipynb`: a lab export reads back exactly, the staged fit recovers the
  rig's tube within its standard errors, ρ_p is named as not determined, and the
  validation RMSE is the true tube's.
- `robustness.ipynb`: Fig. 14 ranks ε_r first, the Monte Carlo runs, and the autodiff
  sensitivities match the sweep's differences.
"""

import json
import time
from pathlib import Path

import numpy as np
import pytest

from jaxdea.cli import main

EXPERIMENTS = Path(__file__).resolve().parents[1] / "experiments"
NOTEBOOK = EXPERIMENTS / "tuning.ipynb"


def run_notebook(path: Path, monkeypatch) -> dict:
    """Execute a notebook's code cells in one namespace, as a kernel would, and print
    how long it took."""
    monkeypatch.setenv("JAXDEA_QUICK", "1")
    cells = [c for c in json.loads(path.read_text())["cells"] if c["cell_type"] == "code"]
    assert cells, f"no code cells in {path.name}"
    ns: dict = {}
    t0 = time.perf_counter()
    for i, cell in enumerate(cells):
        exec(compile("".join(cell["source"]), f"{path.name}, code cell {i}", "exec"), ns)
    print(f"{path.name}: {time.perf_counter() - t0:.1f} s on the short run")
    return ns


def test_tuning_notebook_runs_on_a_short_horizon(monkeypatch):
    ns = run_notebook(NOTEBOOK, monkeypatch)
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
    args = ["tune", "--controller", "pid", "--duration", "0.3s", "--steps", "4", "--method", "both", "--paper",
            "--out", str(out)]
    assert main(args) == 0
    d = json.loads(out.read_text())
    assert d["controller"] == "pid" and set(d["results"]) == {"gradient", "nelder-mead"}
    for r in d["results"].values():
        assert set(r["values"]) == {"kp", "ki", "kd"} and r["cost"] <= r["history"][0]["cost"]
    assert (tmp_path / "pid.png").stat().st_size > 10_000
    before = out.read_bytes()
    assert main(args) == 2 and "refusing to overwrite" in capsys.readouterr().err
    assert out.read_bytes() == before
    with pytest.raises(SystemExit) as bad:  # refused when parsed, before any work
        main(["tune", "--controller", "pid", "--start-kp=-1", "--out", str(tmp_path / "bad.json")])
    assert bad.value.code == 2 and "'-1' must be > 0" in capsys.readouterr().err


def test_identification_notebook_recovers_the_rig_tube(monkeypatch):
    import jaxdea

    ns = run_notebook(EXPERIMENTS / "identification.ipynb", monkeypatch)
    # the lab export (';', decimal commas, mm, own header names) reads back as written
    np.testing.assert_allclose(ns["mine"].radius, ns["rec"].radius, rtol=0, atol=1e-15)
    truth = ns["truth"].params
    for fit in (ns["theta2"], ns["rho"]):
        values = fit.summary()["parameters"]
        for label in fit.labels:
            if label in fit.unidentifiable:
                continue
            z = (values[label] / ns["true_value"](truth, label) - 1) / fit.summary()["relative_std_error"][label]
            assert abs(z) < 5, (fit.stage, label, z)
    assert "rho_p" in ns["rho"].unidentifiable
    for f, t in zip(ns["fit_rows"], ns["true_rows"]):
        assert f["rmse_radius_m"] < 1.05 * t["rmse_radius_m"], (f, t)
    saved = jaxdea.load_params(ns["out"])
    assert float(saved.rho_p) == float(ns["start"].params.rho_p)


def test_robustness_notebook_ranks_eps_r_and_its_sensitivities_match_the_sweep(monkeypatch):
    ns = run_notebook(EXPERIMENTS / "robustness.ipynb", monkeypatch)
    assert ns["most_sensitive"] == "eps_r"
    assert len(ns["m"]["steady_state_error_m"]) == ns["n_plants"]
    J, d_sweep = ns["J"], ns["d_sweep"]
    for j, p in enumerate(ns["sens"]["params"]):
        # the ±10 % difference quotient of a smooth metric: within a few % of the derivative
        assert abs(J[0, j] - d_sweep[p]) <= 0.03 * abs(J[0, j]) + 1e-8, (p, J[0, j], d_sweep[p])
    assert ns["fig"] is not None
