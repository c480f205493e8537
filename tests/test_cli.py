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


def test_rig_campaign_records_manifest_and_overwrite(tmp_path, capsys):
    import json

    out = tmp_path / "rig"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    assert main(["rig", "theta2", "--quick", "--out", str(out), "--seed", "3"]) == 0
    printed = capsys.readouterr().out
    assert "theta2-5kV" in printed and "nF" in printed
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["seed"] == 3 and manifest["tube"]["params"]["eps_r"] == pytest.approx(2.74)
    assert manifest["rig"]["radius_sensor_m"]["noise"] == pytest.approx(1e-6)
    entry = {e["file"]: e for e in manifest["records"]}["theta2-5kV.csv"]
    lo, hi = entry["C_nF"]
    assert 17.0 < lo < 17.6 and 19.0 < hi < 20.5  # beside Fig. 8's 17.3-20.4 nF
    assert entry["paper_fig8"]["C_nF"] == [17.3, 20.4]
    assert entry["breakdown_trips"] == 0
    rec = jaxdea.read_record(out / "theta2-5kV.csv")
    assert rec.metadata["voltage_hold"] == "zoh" and rec.metadata["syringe"] == "blocked"
    assert rec.has("current_A") and rec.has("command_V")
    assert (out / "theta2-5kV.png").stat().st_size > 10_000
    before = (out / "theta2-5kV.csv").read_bytes()
    # refuses to overwrite, before running anything; the user's other file is untouched
    assert main(["rig", "theta2", "--quick", "--out", str(out), "--seed", "4"]) == 2
    assert "refusing to overwrite" in capsys.readouterr().err
    assert (out / "theta2-5kV.csv").read_bytes() == before
    # the same seed gives the same record
    assert main(["rig", "theta2", "--quick", "--out", str(out), "--seed", "3", "--force"]) == 0
    assert (out / "theta2-5kV.csv").read_bytes() == before
    assert (out / "notes.txt").read_text() == "mine"


def test_control_writes_record_with_reference_and_metrics(tmp_path, capsys):
    import json

    out = tmp_path / "loop.csv"
    assert main(["control", "--controller", "idapbc", "--target", "1.95cm", "--prestretch", "1.85cm",
                 "--rise", "0.3s", "--duration", "1.5s", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "peak voltage" in printed and "stable" in printed
    rec = jaxdea.read_record(out)
    assert rec.has("reference_m") and rec["reference_m"][-1] == pytest.approx(0.0195)
    assert abs(rec.radius[-1] - 0.0195) < 1e-4
    metrics = json.loads((tmp_path / "loop.json").read_text())["metrics"]
    assert metrics["stable"] and metrics["peak_voltage_V"] == pytest.approx(rec.voltage.max())
    assert (tmp_path / "loop.png").exists()
    assert main(["control", "--target", "1.95cm", "--duration", "1.5s", "--out", str(out)]) == 2
    assert "refusing to overwrite" in capsys.readouterr().err
    assert main(["control", "--target", "1.80cm", "--out", str(tmp_path / "x.csv")]) == 2
    assert "unreachable" in capsys.readouterr().err
    assert not (tmp_path / "x.csv").exists()


@pytest.mark.parametrize("args, message", [
    (["sweep", "--spread", "10", "--out", "x"], "write it with %"),
    (["sweep", "--spread", "nan%", "--out", "x"], "not a percentage"),
    (["sweep", "--spread", "150%", "--out", "x"], "[0%, 100%)"),
    (["rig", "theta2", "--spread=-10%", "--out", "x"], "[0%, 100%)"),
    (["sweep", "--samples=-5", "--out", "x"], "must be >= 0"),
    (["tune", "--duration", "0s", "--out", "x.json"], "must be > 0"),
    (["simulate", "--duration=-1s", "--out", "x.csv"], "must be > 0"),
    (["control", "--kp", "nan", "--out", "x.csv"], "not a finite value"),
    (["control", "--cq=-1nF", "--out", "x.csv"], "must be > 0"),
    (["heartbeat", "--beats", "0", "--out", "x"], "must be >= 1"),
    (["tune", "--steps", "2.5", "--out", "x.json"], "not an integer"),
    (["identify", "r.csv", "--radius-noise=-1um", "--out", "p.json"], "must be >= 0"),
    (["identify", "r.csv", "--current-noise", "2", "--out", "p.json"], "has no unit"),
])
def test_bad_values_are_refused_when_parsed_naming_the_value_and_the_range(args, message, capsys, tmp_path,
                                                                             monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as e:
        main(args)
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert message in err, err
    assert not list(tmp_path.iterdir())  # refused before any work: nothing written


def _setup_outputs(tmp_path):
    (tmp_path / "afile").write_text("mine")
    (tmp_path / "folder.json").mkdir()
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    rec = jaxdea.Record({"time_s": np.arange(3) * 1e-3, "pressure_Pa": np.full(3, 1.4e4),
                         "voltage_V": np.zeros(3), "radius_m": np.full(3, 0.0188)})
    for d in ("a", "b"):
        jaxdea.write_record(tmp_path / d / "r.csv", rec)


@pytest.mark.parametrize("args, message", [
    (["tune", "--out", "nodir/t.json"], "folder"),
    (["tune", "--out", "folder.json"], "is a folder"),
    (["sweep", "--samples", "0", "--out", "afile"], "is a file"),
    (["heartbeat", "--out", "afile"], "is a file"),
    (["rig", "theta1", "--quick", "--out", "afile"], "is a file"),
    (["reproduce", "--quick", "--out", "afile"], "is a file"),
    (["reproduce", "--quick", "--out", "nodir/run"], "does not exist"),
    (["identify", "a/r.csv", "b/r.csv", "--stage", "theta1", "--out", "p.json"], "share the name 'r'"),
    (["identify", "a/r.csv", "--stage", "theta1", "--out", "nodir/p.json"], "does not exist"),
    (["simulate", "--inputs", "a", "--out", "s.csv"], "a: is a folder, not a record"),
    (["simulate", "--params", "a", "--out", "s.csv"], "a: is a folder, not a parameter file"),
])
def test_output_and_input_paths_are_checked_before_any_work(args, message, capsys, tmp_path, monkeypatch):
    """A path that cannot be written or read ends the command at once with one line
    naming it, and nothing is written."""
    monkeypatch.chdir(tmp_path)
    _setup_outputs(tmp_path)
    before = sorted(str(p.relative_to(tmp_path)) for p in tmp_path.rglob("*"))
    assert main(args) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert sorted(str(p.relative_to(tmp_path)) for p in tmp_path.rglob("*")) == before


def test_writes_are_atomic_and_leave_nothing_on_failure(tmp_path):
    """A writer that fails halfway leaves neither the file nor a temporary one; a file
    that appears meanwhile is not overwritten."""
    from jaxdea._misc import write_atomically, write_text

    def broken(tmp):
        with open(tmp, "w") as f:
            f.write("half")
        raise RuntimeError("disk on fire")

    with pytest.raises(RuntimeError):
        write_atomically(str(tmp_path / "x.json"), broken)
    assert not list(tmp_path.iterdir())

    def sneaky(tmp):
        (tmp_path / "y.json").write_text("someone else's")
        with open(tmp, "w") as f:
            f.write("mine")

    with pytest.raises(jaxdea.OverwriteError, match="appeared"):
        write_atomically(str(tmp_path / "y.json"), sneaky)
    assert (tmp_path / "y.json").read_text() == "someone else's"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["y.json"]
    write_text(str(tmp_path / "y.json"), "replaced", overwrite=True)
    assert (tmp_path / "y.json").read_text() == "replaced"


def test_an_unfinished_reproduce_folder_is_replaced_without_force(tmp_path):
    """A reproduce run marks its folder until it has finished: the outputs of a run that
    failed or was interrupted do not block the rerun, a finished run's do."""
    from jaxdea._reproduce import INCOMPLETE, check_outputs

    (tmp_path / "report.md").write_text("an earlier run")
    with pytest.raises(jaxdea.OverwriteError, match="refusing to overwrite"):
        check_outputs(str(tmp_path), False)
    (tmp_path / INCOMPLETE).write_text("")
    check_outputs(str(tmp_path), False)


@pytest.mark.parametrize("delay", [0.2, 1.0, 3.0])
def test_ctrl_c_prints_one_line_and_leaves_no_partial_file(tmp_path, delay):
    """Ctrl-C at several points of a run (compiling, running): one line, exit 130, no
    partial file, and the rerun is not refused."""
    import signal
    import time

    out = tmp_path / "rig"
    # a test worker may ignore SIGINT, and a child inherits that (Python then leaves
    # Ctrl-C ignored): the child restores Python's own handler first, as in a terminal
    launch = ("import runpy, signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
              "sys.argv = ['jaxdea'] + sys.argv[1:]; runpy.run_module('jaxdea', run_name='__main__')")
    proc = subprocess.Popen([sys.executable, "-c", launch, "rig", "theta1", "--quick", "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 60
    while time.time() < deadline and "rig campaigns" not in (line := proc.stderr.readline()):
        assert line, "the command ended before it started its work"
    time.sleep(delay)
    for _ in range(3):  # as a user presses Ctrl-C again when the first seems lost
        proc.send_signal(signal.SIGINT)
        try:
            _, err = proc.communicate(timeout=10)
            break
        except subprocess.TimeoutExpired:
            continue
    else:
        _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "interrupted" in err and "Traceback" not in err, err
    assert not [p for p in tmp_path.rglob("*") if ".partial" in p.name]
    from jaxdea._campaigns import check_outputs, conditions

    check_outputs(str(out), conditions("theta1", quick=True))  # the rerun is not refused
