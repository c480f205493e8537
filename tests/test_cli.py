"""End-to-end runs of the `jaxdea` command line (in-process, sharing compilation)."""

import subprocess
import sys

import numpy as np
import pytest

import jaxdea
from jaxdea.cli import main


def test_help_has_examples(capsys):
    with pytest.raises(SystemExit):
        main(["--help"])
    out = capsys.readouterr().out
    assert "jaxdea simulate --pressure 107.4mmHg" in out
    with pytest.raises(SystemExit):
        main(["simulate", "--help"])
    assert "example" in capsys.readouterr().out


def test_simulate_writes_record_and_figure(tmp_path, capsys):
    out = tmp_path / "run.csv"
    args = ["simulate", "--pressure", "107.4mmHg", "--voltage", "5kV", "--rise", "20ms",
            "--duration", "0.5s", "--out", str(out)]
    assert main(args) == 0
    rec = jaxdea.read_record(out)
    assert rec.metadata["sample_rate_hz"] == "1000"
    assert len(rec.time) == 501 and rec.time[-1] == pytest.approx(0.5)
    assert (tmp_path / "run.png").stat().st_size > 10_000
    # starts at the u = 0 equilibrium at 107.4 mmHg (R close to 1.85 cm) and expands
    assert rec.radius[0] == pytest.approx(0.0185, abs=5e-6)
    assert rec.radius[-1] > 0.0200
    assert rec.voltage[-1] == 5000.0
    printed = capsys.readouterr().out
    assert "C(r)" in printed and "wrote" in printed

    # never overwrites without --force, and leaves the file as it was
    before = out.read_bytes()
    assert main(args) == 2
    assert "refusing to overwrite" in capsys.readouterr().err
    assert out.read_bytes() == before

    # replaying the record's inputs reproduces its radius
    replay = tmp_path / "replay.csv"
    assert main(["simulate", "--inputs", str(out), "--out", str(replay)]) == 0
    np.testing.assert_allclose(jaxdea.read_record(replay).radius, rec.radius, atol=1e-9)


def test_bad_values_are_refused(tmp_path, capsys):
    with pytest.raises(SystemExit):
        main(["simulate", "--voltage", "5parsec", "--out", str(tmp_path / "x.csv")])
    assert "known units for voltage" in capsys.readouterr().err
    assert main(["simulate", "--voltage", "9kV", "--duration", "0.1s", "--out", str(tmp_path / "y.csv")]) == 2
    assert "beyond the pull-in voltage 5.54528kV" in capsys.readouterr().err
    assert not (tmp_path / "y.csv").exists()


def test_params_file(tmp_path, capsys):
    p = tmp_path / "tube.json"
    jaxdea.save_params(p, jaxdea.TubeParams(eps_r=3.0))
    assert main(["statics", "--pressure", "107.4mmHg", "--voltage", "4kV", "--params", str(p)]) == 0
    assert "pull-in" in capsys.readouterr().out


def test_console_script_runs():
    r = subprocess.run([sys.executable, "-m", "jaxdea", "--help"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "simulate" in r.stdout
