"""End-to-end runs of the `jaxdea` command line (in-process, sharing compilation)."""

import dataclasses
import subprocess
import sys

import numpy as np
import pytest
from helpers import interrupted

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


def test_every_command_says_what_it_does_with_an_example_and_every_option_has_help():
    from jaxdea.cli import build_parser

    commands = build_parser()._subparsers._group_actions[0].choices
    assert len(commands) == 10
    for name, parser in commands.items():
        assert parser.description and "example" in parser.epilog, name
        assert not [a.option_strings or a.dest for a in parser._actions if not a.help], name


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
    from jaxdea._misc import INCOMPLETE
    from jaxdea._reproduce import check_outputs

    (tmp_path / "report.md").write_text("an earlier run")
    with pytest.raises(jaxdea.OverwriteError, match="refusing to overwrite"):
        check_outputs(str(tmp_path), False)
    (tmp_path / INCOMPLETE).write_text("")
    check_outputs(str(tmp_path), False)


@pytest.mark.parametrize("delay", [0.2, 1.0, 3.0])
def test_ctrl_c_during_rig_all_leaves_nothing_half_written_and_the_rerun_finishes(tmp_path, delay, capsys):
    """Ctrl-C at several points of `rig all` (compiling, running): one line, exit 130, no
    partial file; the folder is clean or marked, and the same command finishes."""
    from jaxdea._campaigns import check_outputs, conditions
    from jaxdea._misc import is_incomplete

    out = tmp_path / "rig"
    interrupted(["rig", "all", "--quick", "--out", str(out)], "rig campaigns", delay)
    assert not [p for p in tmp_path.rglob("*") if ".partial" in p.name]
    assert not out.exists() or is_incomplete(str(out)) or not list(out.iterdir())
    conds = [c for name in ("theta1", "theta2", "validation") for c in conditions(name, quick=True)]
    check_outputs(str(out), conds)  # the rerun is not refused
    if delay == 3.0:
        assert main(["rig", "all", "--quick", "--out", str(out)]) == 0
        assert (out / "manifest.json").exists() and not is_incomplete(str(out))


def test_an_interrupted_rig_write_is_marked_and_replaced_without_force(tmp_path, monkeypatch):
    """The manifest is the rig's last file: a write interrupted before it leaves the
    folder marked, and the next write replaces the records without --force."""
    import jaxdea._campaigns as campaigns
    from jaxdea import VirtualRig
    from jaxdea._campaigns import CampaignRecord, conditions, write_campaigns
    from jaxdea._misc import is_incomplete

    t = np.arange(50) * 1e-3
    rec = jaxdea.Record({"time_s": t, "pressure_Pa": np.full(50, 1.4e4), "voltage_V": np.full(50, 5e3),
                         "radius_m": np.full(50, 0.0188)}, {"sample_rate_hz": "1000"})
    results = [CampaignRecord(dataclasses.replace(c, pressure_Pa=1.4e4), rec, None, {})
               for c in conditions("theta2", quick=True)]
    calls = []

    def write_then_interrupt(path, record, overwrite=False):
        calls.append(path)
        if len(calls) == 2:
            raise KeyboardInterrupt
        jaxdea.write_record(path, record, overwrite=overwrite)

    monkeypatch.setattr(campaigns, "write_record", write_then_interrupt)
    out = str(tmp_path / "rig")
    with pytest.raises(KeyboardInterrupt):
        write_campaigns(out, results, VirtualRig(), seed=0, tube_source="test", figures=False)
    assert is_incomplete(out) and not (tmp_path / "rig" / "manifest.json").exists()
    monkeypatch.setattr(campaigns, "write_record", jaxdea.write_record)
    write_campaigns(out, results, VirtualRig(), seed=0, tube_source="test", figures=False)
    assert (tmp_path / "rig" / "manifest.json").exists() and not is_incomplete(out)
    with pytest.raises(jaxdea.OverwriteError):  # a finished write is not replaced without --force
        write_campaigns(out, results, VirtualRig(), seed=0, tube_source="test", figures=False)


def test_an_interrupted_multi_file_write_removes_what_it_created(tmp_path):
    """`all_or_nothing`: the files a failed block created are gone, the ones that were
    there before stay."""
    from jaxdea._misc import all_or_nothing, write_text

    (tmp_path / "old.png").write_text("an earlier figure")
    paths = [str(tmp_path / n) for n in ("p.json", "p-report.md", "old.png")]
    with pytest.raises(KeyboardInterrupt):
        with all_or_nothing(paths):
            write_text(paths[1], "report")
            write_text(paths[2], "new figure", overwrite=True)
            raise KeyboardInterrupt
    assert sorted(p.name for p in tmp_path.iterdir()) == ["old.png"]


def test_ctrl_c_during_identify_leaves_no_output_and_the_rerun_finishes(tmp_path, capsys):
    """Ctrl-C at several points of `identify` (reading, compiling, fitting): one line,
    exit 130, none of its files; then the same command finishes."""
    assert main(["rig", "theta1", "--quick", "--out", str(tmp_path / "rig")]) == 0
    args = ["identify", str(tmp_path / "rig" / "theta1-ramp.csv"), "--stage", "theta1", "--out",
            str(tmp_path / "p.json")]
    for delay in (0.0, 2.0, 6.0):
        interrupted(args, "[jaxdea ", delay)
        assert sorted(p.name for p in tmp_path.iterdir()) == ["rig"], delay
    capsys.readouterr()
    assert main(args) == 0
    assert jaxdea.load_params(tmp_path / "p.json").K1 > 0
    assert (tmp_path / "p-report.md").exists() and (tmp_path / "p-theta1-ramp.png").exists()
