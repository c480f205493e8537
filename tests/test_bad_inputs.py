"""Bad input, over the command line and the Python API: each case is refused with a
non-zero exit (or the right exception type) and one line that names the value, the file
or the line, with no Python traceback, and no file is created or changed."""

import hashlib
import json

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxdea
from jaxdea import ControlError, OverwriteError, ParameterError, RecordError
from jaxdea._params import params_to_dict
from jaxdea.cli import main
from jaxdea.units import UnitError

TABLE1 = params_to_dict(jaxdea.TubeParams())
HEADER = "time_s,pressure_Pa,voltage_V,radius_m,current_A\n"


def _rows(n=6, dt=1e-3, t0=0.0):
    return "".join(f"{t0 + i * dt!r},14323.1,{250.0 * i},{0.0185 + 1e-7 * i},1e-3\n" for i in range(n))


GOOD = "# jaxdea-record: 1\n# campaign: theta2-step\n# sample_rate_hz: 1000\n" + HEADER + _rows()


def _record(body, meta="# sample_rate_hz: 1000\n"):
    return "# jaxdea-record: 1\n" + meta + HEADER + body


FILES = {
    "good.csv": GOOD,
    "a/r.csv": GOOD,
    "b/r.csv": GOOD,
    "afile": "mine",
    "still.csv": _record("".join(f"{i * 1e-3!r},14323.1,0.0,0.0185,0.0\n" for i in range(6))),
    "existing.csv": "an earlier run",
    "existing.json": "{}",
    "gap.csv": _record(_rows(4) + _rows(3, t0=20.0)),
    "ms.csv": _record("".join(f"{i}.0,14323.1,0.0,0.0185,0.0\n" for i in range(6))),
    "badrate.csv": _record(_rows(), meta="# sample_rate_hz: fast\n"),
    "nan.csv": _record(_rows(2) + "0.002,nan,0.0,0.0185,0.0\n"),
    "backwards.csv": _record("0.0,14323.1,0,0.0185,0\n0.002,14323.1,0,0.0185,0\n0.001,14323.1,0,0.0185,0\n",
                             meta=""),
    "nocolumn.csv": "time_s,pressure_Pa,voltage_V\n0,1,2\n0.001,1,2\n",
    "text.csv": _record("0.0,14323.1,0,0.0185,0\n0.001,abc,0,0.0185,0\n", meta=""),
    "short.csv": _record("0.0,14323.1,0,0.0185,0\n0.001,14323.1,0\n", meta=""),
    "onesample.csv": _record("0.0,14323.1,0,0.0185,0\n", meta=""),
    "cm.csv": _record("0.0,14323.1,0,1.85,0\n0.001,14323.1,0,1.85,0\n", meta=""),
    "badmeta.csv": "# campaign theta2\n" + HEADER + _rows(),
    "dupcol.csv": "time_s,pressure_Pa,voltage_V,radius_m,radius_m\n0,14323.1,0,0.0185,0.0185\n",
    "empty.csv": "",
    "junk.mat": "MATLAB 5.0 MAT-file, but not really" * 8,
    "bad.json": '{"eps_r": 4.3,\n "C1": }',
    "list.json": "[1, 2, 3]",
    "negative.json": json.dumps({**TABLE1, "eps_r": -4.3}),
    "typo.json": json.dumps({("Eps_r" if k == "eps_r" else k): v for k, v in TABLE1.items()}),
    "nan.json": json.dumps({**TABLE1, "K1": float("nan")}),
    "branches.json": json.dumps({**TABLE1, "k": [1.0, 2.0], "eta": [3.0]}),
    "rig-done/manifest.json": "{}",
    "heart-done/heartbeat.json": "{}",
    "sweep-done/sweep.json": "{}",
    "run-done/report.md": "an earlier run",
}
FOLDERS = ("folder.json", "folder.csv", "emptydir")
LATIN = ("latin.csv", GOOD.replace("# campaign: theta2-step", "# operator: J. M\u00fcller").encode("cp1252"))


@pytest.fixture
def work(tmp_path, monkeypatch):
    for name, text in FILES.items():
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_text(text)
    (tmp_path / LATIN[0]).write_bytes(LATIN[1])
    for name in FOLDERS:
        (tmp_path / name).mkdir()
    monkeypatch.chdir(tmp_path)
    return tmp_path


def snapshot(root):
    """Every path under `root`, with a hash of each file's bytes."""
    return {str(p.relative_to(root)): (hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else "dir")
            for p in sorted(root.rglob("*"))}


def refused(args, root, capsys):
    """Run the command line; return its one error line after the checks every case shares."""
    before = snapshot(root)
    try:
        code = main(args)
    except SystemExit as e:  # argparse
        code = e.code
    captured = capsys.readouterr()
    err = captured.err
    assert code not in (0, None), (code, err)
    assert "Traceback" not in err and "Traceback" not in captured.out, err
    lines = [ln for ln in err.strip().splitlines() if not ln.startswith("[jaxdea")]  # progress lines aside
    assert len(lines) == 1, err
    assert lines[0].startswith("jaxdea") and "error:" in lines[0], err
    assert snapshot(root) == before, "a file was created or changed"
    return lines[0]


CLI_CASES = [
    # values with units, ranges, counts
    (["simulate", "--pressure", "107.4", "--out", "s.csv"], "'107.4' has no unit"),
    (["simulate", "--pressure", "5kV", "--out", "s.csv"], "5kV"),
    (["simulate", "--voltage", "abc", "--out", "s.csv"], "'abc'"),
    (["simulate", "--voltage", "5parsec", "--out", "s.csv"], "known units for voltage"),
    (["simulate", "--duration", "0s", "--out", "s.csv"], "'0s' must be > 0"),
    (["simulate", "--duration=-1s", "--out", "s.csv"], "must be > 0"),
    (["simulate", "--duration", "infs", "--out", "s.csv"], "infs"),
    (["simulate", "--rate", "0Hz", "--out", "s.csv"], "'0Hz' must be > 0"),
    (["simulate", "--rise=-1ms", "--out", "s.csv"], "'-1ms' must be > 0"),
    (["simulate", "--rise", "0s", "--out", "s.csv"], "'0s' must be > 0"),
    (["simulate", "--rtol", "0", "--out", "s.csv"], "'0' must be > 0"),
    (["simulate", "--rtol", "tight", "--out", "s.csv"], "'tight' is not a number"),
    (["simulate", "--method", "euler", "--out", "s.csv"], "unknown solver method 'euler'"),
    (["simulate", "--out", "s.txt"], "must end in .csv"),
    (["simulate", "--out", "existing.csv"], "refusing to overwrite"),
    (["simulate", "--out", "nodir/s.csv"], "does not exist"),
    (["simulate", "--out", "folder.csv"], "is a folder"),
    (["simulate", "--bogus", "1", "--out", "s.csv"], "unrecognized arguments: --bogus"),
    (["simulate"], "required: --out"),
    (["frobnicate"], "invalid choice: 'frobnicate'"),
    # parameter files
    (["simulate", "--params", "missing.json", "--out", "s.csv"], "missing.json"),
    (["simulate", "--params", "bad.json", "--out", "s.csv"], "bad.json: line 2"),
    (["simulate", "--params", "list.json", "--out", "s.csv"], "must hold a JSON object"),
    (["simulate", "--params", "negative.json", "--out", "s.csv"], "eps_r = -4.3 must be > 0"),
    (["simulate", "--params", "typo.json", "--out", "s.csv"], "eps_r"),
    (["simulate", "--params", "nan.json", "--out", "s.csv"], "K1"),
    (["simulate", "--params", "branches.json", "--out", "s.csv"], "creep branches"),
    (["simulate", "--params", "", "--out", "s.csv"], "an empty name"),
    (["simulate", "--params", "emptydir", "--out", "s.csv"], "is a folder, not a parameter file"),
    (["statics", "--params", "negative.json"], "eps_r = -4.3"),
    (["control", "--params", "typo.json", "--out", "c.csv"], "eps_r"),
    (["rig", "theta1", "--params", "bad.json", "--out", "rig"], "bad.json"),
    (["heartbeat", "--params", "list.json", "--out", "heart"], "JSON object"),
    # records given as inputs
    (["simulate", "--inputs", "missing.csv", "--out", "s.csv"], "missing.csv: no such record"),
    (["simulate", "--inputs", "emptydir", "--out", "s.csv"], "is a folder, not a record"),
    (["simulate", "--inputs", "gap.csv", "--out", "s.csv"], "gap.csv: line 8: time_s jumps from"),
    (["simulate", "--inputs", "ms.csv", "--out", "s.csv"], "units={'time_s': 'ms'}"),
    (["simulate", "--inputs", "badrate.csv", "--out", "s.csv"], "badrate.csv: line 2: sample_rate_hz = 'fast'"),
    (["simulate", "--inputs", "nan.csv", "--out", "s.csv"], "nan.csv: line 6: pressure_Pa = nan is not finite"),
    (["simulate", "--inputs", "backwards.csv", "--out", "s.csv"], "backwards.csv: line 5: time_s = 0.001"),
    (["simulate", "--inputs", "nocolumn.csv", "--out", "s.csv"], "missing required column(s) radius_m"),
    (["simulate", "--inputs", "text.csv", "--out", "s.csv"], "text.csv: line 4: pressure_Pa = 'abc'"),
    (["simulate", "--inputs", "short.csv", "--out", "s.csv"], "short.csv: line 4: 3 values for 5 columns"),
    (["simulate", "--inputs", "onesample.csv", "--out", "s.csv"], "at least two samples"),
    (["simulate", "--inputs", "cm.csv", "--out", "s.csv"], "someone wrote cm"),
    (["simulate", "--inputs", "badmeta.csv", "--out", "s.csv"], "badmeta.csv: line 1: metadata"),
    (["simulate", "--inputs", "dupcol.csv", "--out", "s.csv"], "'radius_m' appears twice"),
    (["simulate", "--inputs", "empty.csv", "--out", "s.csv"], "empty.csv: no header line"),
    (["simulate", "--inputs", "latin.csv", "--out", "s.csv"], "encoding='cp1252'"),
    (["simulate", "--inputs", "good.csv", "--encoding", "klingon", "--out", "s.csv"], "unknown encoding 'klingon'"),
    (["simulate", "--inputs", "junk.mat", "--out", "s.csv"], "junk.mat: not a readable MATLAB .mat file"),
    (["simulate", "--inputs", "good.csv", "--rename", "R=", "--out", "s.csv"], "'R=' is not COLUMN=NAME"),
    (["simulate", "--inputs", "good.csv", "--rename", "R [mm]=radius_m", "--out", "s.csv"],
     "rename names column 'R [mm]'"),
    (["simulate", "--inputs", "good.csv", "--units", "radius_m=parsec", "--out", "s.csv"], "units for 'radius_m'"),
    (["simulate", "--inputs", "good.csv", "--units", "charge_C=mC", "--out", "s.csv"], "'charge_C', which is not"),
    (["simulate", "--inputs", "good.csv", "--metadata", "sample_rate_hz=10", "--out", "s.csv"],
     "sample_rate_hz = 10 says a step of 0.1 s"),
    (["simulate", "--inputs", "good.csv", "--sep", "", "--out", "s.csv"], "give the column separator"),
    (["simulate", "--inputs", "good.csv", "--sep", ";", "--decimal", ";", "--out", "s.csv"],
     "other than the separator"),
    # runs too long to hold or to finish
    (["simulate", "--duration", "1000000s", "--out", "s.csv"], "1e+09 samples"),
    (["control", "--duration", "1000000s", "--out", "c.csv"], "at most 1e+07 fit in memory"),
    (["tune", "--duration", "1000s", "--out", "t.json"], "at most 30 s"),
    (["sweep", "--duration", "1000000s", "--out", "sweep"], "at most 30 s"),
    (["sweep", "--samples", "100000000", "--out", "sweep"], "at most 1e+06 plants"),
    (["heartbeat", "--beats", "100000", "--out", "heart"], "must lie in 2..1000"),
    (["simulate", "--step-at=-1s", "--out", "s.csv"], "'-1s' must be >= 0"),
    # statics
    (["statics", "--pressure", "abc"], "'abc'"),
    (["statics", "--voltage", "5mmHg"], "5mmHg"),
    # rig
    (["rig", "theta5", "--out", "rig"], "invalid choice: 'theta5'"),
    (["rig", "theta1", "--spread", "10", "--out", "rig"], "write it with %"),
    (["rig", "theta1", "--spread", "nan%", "--out", "rig"], "not a percentage"),
    (["rig", "theta2", "--spread=-10%", "--out", "rig"], "[0%, 100%)"),
    (["rig", "theta1", "--seed=-1", "--out", "rig"], "'-1' must be >= 0"),
    (["rig", "theta1", "--seed", "one", "--out", "rig"], "'one' is not an integer"),
    (["rig", "theta1", "--quick", "--out", "afile"], "is a file"),
    (["rig", "theta1", "--quick", "--out", "nodir/rig"], "does not exist"),
    (["rig", "theta1", "--quick", "--out", "rig-done"], "manifest.json exist"),
    # control
    (["control", "--controller", "lqr", "--out", "c.csv"], "invalid choice: 'lqr'"),
    (["control", "--target", "1.80cm", "--out", "c.csv"], "unreachable"),
    (["control", "--target", "5cm", "--out", "c.csv"], "beyond the pull-in radius"),
    (["control", "--kp", "nan", "--out", "c.csv"], "not a finite value"),
    (["control", "--kp=-3", "--out", "c.csv"], "'-3' must be >= 0"),
    (["control", "--cq=-1nF", "--out", "c.csv"], "must be > 0"),
    (["control", "--delta", "0", "--out", "c.csv"], "'0' must be > 0"),
    (["control", "--rise", "0s", "--out", "c.csv"], "'0s' must be > 0"),
    (["tune", "--rise", "0s", "--out", "t.json"], "'0s' must be > 0"),
    (["control", "--out", "c.json"], "must end in .csv"),
    (["control", "--u-max=-1kV", "--out", "c.csv"], "'-1kV' must be > 0"),
    (["control", "--u-max", "20kV", "--out", "c.csv"], "above the 10 kV"),
    (["control", "--out", "existing.csv"], "refusing to overwrite"),
    (["control", "--prestretch", "0cm", "--out", "c.csv"], "'0cm' must be > 0"),
    (["control", "--step-at=-1s", "--out", "c.csv"], "'-1s' must be >= 0"),
    (["control", "--ki=-1", "--out", "c.csv"], "'-1' must be >= 0"),
    (["control", "--kd", "nan", "--out", "c.csv"], "'nan' is not a finite value"),
    (["control", "--mode", "manual", "--out", "c.csv"], "invalid choice: 'manual'"),
    (["control", "--observer", "kalman", "--out", "c.csv"], "invalid choice: 'kalman'"),
    (["control", "--integral-bandwidth", "0", "--out", "c.csv"], "'0' must be > 0"),
    (["control", "--pressure-step", "5kV", "--out", "c.csv"], "5kV"),
    (["control", "--pressure-step-at=-1s", "--out", "c.csv"], "'-1s' must be >= 0"),
    (["control", "--pressure-step-rise=-1ms", "--out", "c.csv"], "'-1ms' must be >= 0"),
    (["control", "--voltage-offset", "abc", "--out", "c.csv"], "'abc'"),
    (["control", "--tube", "missing.json", "--out", "c.csv"], "missing.json"),
    (["control", "--seed=-1", "--out", "c.csv"], "'-1' must be >= 0"),
    (["control", "--integral", "--controller", "pid", "--out", "c.csv"], "IDA-PBC options"),
    # heartbeat
    (["heartbeat", "--lag=-1ms", "--out", "heart"], "'-1ms' must be >= 0"),
    (["heartbeat", "--rise", "0s", "--out", "heart"], "'0s' must be > 0"),
    (["heartbeat", "--steps", "0", "--out", "heart"], "'0' must be >= 1"),
    (["heartbeat", "--beats", "0", "--out", "heart"], "must be >= 1"),
    (["heartbeat", "--rate", "0bpm", "--out", "heart"], "'0bpm' must be > 0"),
    (["heartbeat", "--voltage", "20kV", "--out", "heart"], "above the 10 kV"),
    (["heartbeat", "--voltage=-1kV", "--out", "heart"], "'-1kV' must be >= 0"),
    (["heartbeat", "--lead", "soon", "--out", "heart"], "'soon'"),
    (["heartbeat", "--stroke-volume", "0mL", "--out", "heart"], "'0mL' must be > 0"),
    (["heartbeat", "--fall", "0s", "--out", "heart"], "'0s' must be > 0"),
    (["heartbeat", "--out", "afile"], "is a file"),
    (["heartbeat", "--out", "heart-done"], "heartbeat.json"),
    # identify
    (["identify", "good.csv", "--out", "p.txt"], "must end in .json"),
    (["identify", "good.csv", "--out", "existing.json"], "refusing to overwrite"),
    (["identify", "good.csv", "--out", "folder.json"], "is a folder"),
    (["identify", "good.csv", "--out", "nodir/p.json"], "does not exist"),
    (["identify", "a/r.csv", "b/r.csv", "--out", "p.json"], "share the name 'r'"),
    (["identify", "missing.csv", "--out", "p.json"], "missing.csv: no such record"),
    (["identify", "gap.csv", "--out", "p.json"], "time_s jumps from 0.003 to 20.0"),
    (["identify", "good.csv", "--stage", "theta3", "--out", "p.json"], "invalid choice: 'theta3'"),
    (["identify", "good.csv", "--orders", "5", "--out", "p.json"], "must lie in 1..4"),
    (["identify", "good.csv", "--orders", "a,b", "--out", "p.json"], "separated by commas"),
    (["identify", "good.csv", "--fix", "Eps_r", "--out", "p.json"], "did you mean eps_r?"),
    (["identify", "good.csv", "--fix", "C1", "--out", "p.json"], "fix C1, C2 and C3 together"),
    (["identify", "good.csv", "--max-steps", "0", "--out", "p.json"], "'0' must be >= 1"),
    (["identify", "good.csv", "--bootstrap=-1", "--out", "p.json"], "'-1' must be >= 0"),
    (["identify", "good.csv", "--optimizer", "bfgs", "--out", "p.json"], "invalid choice: 'bfgs'"),
    (["identify", "good.csv", "--jacobian", "approx", "--out", "p.json"], "invalid choice: 'approx'"),
    (["identify", "good.csv", "--radius-noise=-1um", "--out", "p.json"], "must be >= 0"),
    (["identify", "good.csv", "--current-noise", "2", "--out", "p.json"], "has no unit"),
    (["identify", "good.csv", "--start", "negative.json", "--out", "p.json"], "eps_r = -4.3"),
    (["identify", "still.csv", "--stage", "rho", "--out", "p.json"], "neither a ramp at u = 0 nor a voltage step"),
    (["identify", "good.csv", "--stage", "theta1", "--out", "p.json"], "stage theta1 needs a Θ1 record"),
    (["identify", "good.csv", "--encoding", "klingon", "--out", "p.json"], "unknown encoding 'klingon'"),
    (["identify", "good.csv", "--sep", "", "--out", "p.json"], "give the column separator"),
    (["identify", "good.csv", "--sep", ";", "--decimal", ";", "--out", "p.json"], "other than the separator"),
    (["identify", "good.csv", "--rename", "radius", "--out", "p.json"], "'radius' is not COLUMN=NAME"),
    (["identify", "good.csv", "--units", "radius_m=kV", "--out", "p.json"], "a length is expected"),
    (["identify", "good.csv", "--metadata", "campaign", "--out", "p.json"], "'campaign' is not KEY=VALUE"),
    (["identify", "good.csv", "--coordinates", "polar", "--out", "p.json"], "invalid choice: 'polar'"),
    (["identify", "good.csv", "--seed=-1", "--out", "p.json"], "'-1' must be >= 0"),
    # tune
    (["tune", "--target", "0cm", "--out", "t.json"], "'0cm' must be > 0"),
    (["tune", "--prestretch", "abc", "--out", "t.json"], "'abc'"),
    (["tune", "--start-delta=-1kOhm", "--out", "t.json"], "must be > 0"),
    (["tune", "--start-kp", "0", "--out", "t.json"], "'0' must be > 0"),
    (["tune", "--start-ki=-1", "--out", "t.json"], "'-1' must be > 0"),
    (["tune", "--start-kd", "nan", "--out", "t.json"], "'nan' is not a finite value"),
    (["tune", "--optimizer", "sgd", "--out", "t.json"], "invalid choice: 'sgd'"),
    (["tune", "--duration", "0s", "--out", "t.json"], "must be > 0"),
    (["tune", "--steps", "2.5", "--out", "t.json"], "not an integer"),
    (["tune", "--method", "simplex", "--out", "t.json"], "invalid choice: 'simplex'"),
    (["tune", "--controller", "lqr", "--out", "t.json"], "invalid choice: 'lqr'"),
    (["tune", "--start-cq=-1nF", "--out", "t.json"], "must be > 0"),
    (["tune", "--out", "nodir/t.json"], "folder"),
    (["tune", "--out", "folder.json"], "is a folder"),
    (["tune", "--out", "existing.json"], "refusing to overwrite"),
    (["tune", "--on", "sampled", "--out", "t.json"], "invalid choice: 'sampled'"),
    (["tune", "--observer", "kalman", "--out", "t.json"], "invalid choice: 'kalman'"),
    (["tune", "--robust", "10", "--out", "t.json"], "write it with %"),
    (["tune", "--samples", "64", "--out", "t.json"], "give the spread of the plants too"),
    (["tune", "--statistic", "median", "--out", "t.json"], "statistic 'median'"),
    (["tune", "--max-field", "90V/um", "--out", "t.json"], "above the film's breakdown field"),
    (["tune", "--max-voltage", "0kV", "--out", "t.json"], "'0kV' must be > 0"),
    (["tune", "--slew-rate", "5kV", "--out", "t.json"], "'5kV'"),
    (["tune", "--max-overshoot=-1um", "--out", "t.json"], "must be > 0"),
    (["tune", "--check-samples=-1", "--out", "t.json"], "'-1' must be >= 0"),
    (["tune", "--check-spread", "150%", "--out", "t.json"], "[0%, 100%)"),
    (["tune", "--seed=-1", "--out", "t.json"], "'-1' must be >= 0"),
    (["tune", "--method", "both", "--out", "t.json"], "add --paper"),
    # sweep
    (["sweep", "--spread", "10", "--out", "sweep"], "write it with %"),
    (["sweep", "--spread", "150%", "--out", "sweep"], "[0%, 100%)"),
    (["sweep", "--spread", "nan%", "--out", "sweep"], "not a percentage"),
    (["sweep", "--samples=-5", "--out", "sweep"], "must be >= 0"),
    (["sweep", "--samples", "many", "--out", "sweep"], "'many' is not an integer"),
    (["sweep", "--target", "abc", "--out", "sweep"], "'abc'"),
    (["sweep", "--samples", "0", "--out", "afile"], "is a file"),
    (["sweep", "--out", "sweep-done"], "refusing to overwrite"),
    (["sweep", "--seed=-1", "--out", "sweep"], "'-1' must be >= 0"),
    # reproduce
    (["reproduce", "--quick", "--out", "afile"], "is a file"),
    (["reproduce", "--quick", "--out", "nodir/run"], "does not exist"),
    (["reproduce", "--quick", "--out", "run-done"], "report.md"),
    (["reproduce", "--seed", "x", "--out", "run"], "'x' is not an integer"),
    # design, and the rig's designed campaigns
    (["design", "--budget", "30s", "--out", "D"], "give at least 40 s"),
    (["design", "--budget", "0s", "--out", "D"], "'0s' must be > 0"),
    (["design", "--params", "K9", "--out", "D"], "'K9'"),
    (["design", "--criterion", "Z", "--out", "D"], "invalid choice"),
    (["design", "--starts", "0", "--out", "D"], "'0' must be >= 1"),
    (["design", "--steps", "x", "--out", "D"], "'x' is not an integer"),
    (["design", "--max-field", "100V/um", "--out", "D"], "must be in (0, 80] V/um"),
    (["design", "--threshold", "200%", "--out", "D"], "'200%' must lie in [0%, 100%)"),
    (["design", "--axial-noise", "1kV", "--out", "D"], "'1kV'"),
    (["design", "--tube", "missing.json", "--out", "D"], "missing.json"),
    (["design", "--polish=-1", "--out", "D"], "'-1' must be >= 0"),
    (["design", "--prior", "150%", "--out", "D"], "'150%' must lie in [0%, 100%)"),
    (["design", "--prior", "10%", "--prior-samples", "0", "--out", "D"], "'0' must be >= 1"),
    (["design", "--start", "missing.json", "--out", "D"], "missing.json"),
    (["design", "--start", "list.json", "--out", "D"], "not a campaign file"),
    (["design", "--seed=-1", "--out", "D"], "'-1' must be >= 0"),
    (["design", "--out", "nodir/D"], "does not exist"),
    (["design", "--out", "afile"], "is a file"),
    (["rig", "design", "--out", "rig"], "needs the campaign file"),
    (["rig", "theta1", "good.csv", "--out", "rig"], "goes with 'jaxdea rig design'"),
    (["rig", "design", "missing.json", "--out", "rig"], "missing.json"),
    (["rig", "design", "list.json", "--out", "rig"], "not a campaign file"),
]


@pytest.mark.parametrize("args, message", CLI_CASES, ids=[" ".join(a)[:60] for a, _ in CLI_CASES])
def test_command_line_refuses_in_one_line_and_writes_nothing(args, message, work, capsys):
    line = refused(args, work, capsys)
    assert message in line, line


def _read(name, **kw):
    return lambda root: jaxdea.read_record(root / name, **kw)


def _mat(name, variables):
    def make(root):
        from scipy.io import savemat

        savemat(root / name, variables)
    return make


def _tree_at_tube(field, value):
    return jaxdea.Tube(eqx.tree_at(lambda p: getattr(p, field), jaxdea.TubeParams(), jnp.asarray(value)))


API_CASES = [
    # records
    ("read a missing record", _read("missing.csv"), RecordError, "missing.csv: no such record"),
    ("read a folder", _read("emptydir"), RecordError, "is a folder"),
    ("a gap", _read("gap.csv"), RecordError, "line 8"),
    ("time in ms", _read("ms.csv"), RecordError, "'time_s': 'ms'"),
    ("time in ms, declared", _read("ms.csv", units={"time_s": "ms"}), None, None),
    ("a rate that is not a number", _read("badrate.csv"), RecordError, "'fast'"),
    ("a radius in cm", _read("cm.csv"), RecordError, "units={'radius_m': 'cm'}"),
    ("a radius in cm, declared", _read("cm.csv", units={"radius_m": "cm"}), None, None),
    ("an unknown unit", _read("good.csv", units={"radius_m": "furlong"}), RecordError, "furlong"),
    ("a rename of no column", _read("good.csv", rename={"R": "radius_m"}), RecordError, "'R'"),
    ("cp1252 without the encoding", _read("latin.csv"), RecordError, "latin.csv: line 2"),
    ("cp1252 with the encoding", _read("latin.csv", encoding="cp1252"), None, None),
    ("the wrong separator", _read("good.csv", sep=";"), RecordError, "separated by ',', not ';'"),
    ("not a .mat file", _read("junk.mat"), RecordError, "junk.mat"),
    ("a .mat file without the columns", lambda r: (_mat("x.mat", {"t": np.arange(3.0)})(r),
                                                   jaxdea.read_record(r / "x.mat")),
     RecordError, "no variable for time_s"),
    ("a .mat file with unequal columns",
     lambda r: (_mat("y.mat", {"t": np.arange(3) * 1e-3, "P": np.full(3, 1.4e4), "u": np.zeros(3),
                              "R": np.full(4, 0.0185)})(r),
                jaxdea.read_record(r / "y.mat", rename={"t": "time_s", "P": "pressure_Pa", "u": "voltage_V",
                                                        "R": "radius_m"})),
     RecordError, "'radius_m' has 4 samples"),
    ("a .mat rename of no variable", lambda r: (_mat("z.mat", {"t": np.arange(3.0)})(r),
                                                jaxdea.read_record(r / "z.mat", rename={"time": "time_s"})),
     RecordError, "variable 'time'"),
    ("write over a record", lambda r: jaxdea.write_record(r / "existing.csv", jaxdea.read_record(r / "good.csv")),
     OverwriteError, "existing.csv exists"),
    ("write over a parameter file", lambda r: jaxdea.save_params(r / "existing.json", jaxdea.TubeParams()),
     OverwriteError, "existing.json exists"),
    ("write into a missing folder", lambda r: jaxdea.write_record(r / "nodir" / "x.csv",
                                                                  jaxdea.read_record(r / "good.csv")),
     jaxdea.OutputError, "does not exist"),
    ("write over a folder", lambda r: jaxdea.save_params(r / "folder.json", jaxdea.TubeParams()), jaxdea.OutputError,
     "is a folder"),
    ("write unequal columns", lambda r: jaxdea.write_record(r / "u.csv", jaxdea.Record(
        {"time_s": np.arange(3.0), "pressure_Pa": np.full(2, 1e4), "voltage_V": np.zeros(3),
         "radius_m": np.full(3, 0.0185)})),
     RecordError, "column pressure_Pa has shape (2,)"),
    # parameter files and parameters
    ("invalid JSON", lambda r: jaxdea.load_params(r / "bad.json"), RecordError, "line 2"),
    ("a misspelt key", lambda r: jaxdea.load_params(r / "typo.json"), RecordError, "eps_r"),
    ("a negative parameter", lambda r: jaxdea.TubeParams(eps_r=-1.0), ParameterError, "eps_r = -1.0"),
    ("a zero mass", lambda r: jaxdea.Geometry(m=0.0), ParameterError, "Geometry.m = 0.0"),
    ("an infinite Yeoh constant", lambda r: jaxdea.TubeParams(C3=np.inf), ParameterError, "C3"),
    ("branches that disagree", lambda r: jaxdea.TubeParams(k=[1.0, 2.0], eta=[1.0]), ParameterError,
     "2 creep branches"),
    ("a tube built around the checks", lambda r: jaxdea.simulate(_tree_at_tube("rho_s", -1.5), 1.4e4, 0.0,
                                                                   np.linspace(0, 1e-3, 3)),
     ParameterError, "rho_s = -1.5"),
    ("a tube of a dict", lambda r: jaxdea.Tube(params={"eps_r": 4.3}), ParameterError, "must be a TubeParams"),
    ("a prestretch radius below zero", lambda r: jaxdea.prestretch_pressure(jaxdea.Tube(), -0.01), ParameterError,
     "-0.01 m must be > 0"),
    # inputs
    ("a pressure as text", lambda r: jaxdea.simulate(jaxdea.Tube(), "107.4mmHg", 0.0, [0.0, 1.0]), ParameterError,
     "jaxdea.units.parse('107.4mmHg')"),
    ("a voltage as a list", lambda r: jaxdea.simulate(jaxdea.Tube(), 1.4e4, [0.0, 5e3], [0.0, 1.0]), ParameterError,
     "PiecewiseLinear(ts, values)"),
    ("a reference as text", lambda r: jaxdea.IDAPBC(jaxdea.Tube(), "1.95cm", 1.4e4), ParameterError, "'1.95cm'"),
    ("a ramp that ends first", lambda r: jaxdea.Ramp(1.0, 0.5, 0.0, 5e3), ParameterError, "t_end=0.5"),
    # units
    ("a number without a unit", lambda r: jaxdea.units.parse("5", "voltage"), UnitError, "'5'"),
    ("an unknown unit", lambda r: jaxdea.units.parse("5parsec", "length"), UnitError, "parsec"),
    ("a unit of another dimension", lambda r: jaxdea.units.parse("5kV", "pressure"), UnitError, "5kV"),
    # simulation options and save times
    ("an unknown solver", lambda r: jaxdea.SolverOptions(method="euler"), ParameterError, "'euler'"),
    ("a zero tolerance", lambda r: jaxdea.SolverOptions(rtol=0.0), ParameterError, "rtol=0.0"),
    ("a negative fixed step", lambda r: jaxdea.SolverOptions(dt=-1e-3), ParameterError, "dt = -0.001"),
    ("save times that go back", lambda r: jaxdea.simulate(jaxdea.Tube(), 1.4e4, 0.0, [0.0, 0.2, 0.1]),
     ParameterError, "strictly increasing"),
    ("one save time", lambda r: jaxdea.simulate(jaxdea.Tube(), 1.4e4, 0.0, [0.0]), ParameterError, "shape (1,)"),
    ("a start state of the wrong size", lambda r: jaxdea.simulate(jaxdea.Tube(), 1.4e4, 0.0, [0.0, 1.0],
                                                                  x0=np.zeros(3)),
     ParameterError, "x0 has shape (3,)"),
    ("no steps allowed", lambda r: jaxdea.SolverOptions(max_steps=0), ParameterError, "max_steps = 0"),
    # control
    ("a negative PID gain", lambda r: jaxdea.PID(-1.0, 0.0, 0.0, 0.0195), ControlError, "kp = -1.0"),
    ("PID limits the wrong way round", lambda r: jaxdea.PID(1.0, 0.0, 0.0, 0.0195, u_min=5e3, u_max=0.0), ControlError,
     "u_min must be below u_max"),
    ("a negative C_Q", lambda r: jaxdea.IDAPBC(jaxdea.Tube(), 0.0195, 1.4e4, C_Q=-1.0), ControlError, "C_Q = -1.0"),
    ("an unreachable target", lambda r: jaxdea.target_charge(jaxdea.Tube(), 0.0170, 14319.0), ControlError,
     "unreachable"),
    ("a reference without a rise", lambda r: jaxdea.SmoothStep(0.0185, 0.0195, 0.0, 0.0), ControlError,
     "rise time 0.0"),
    ("a closed loop that runs backwards",
     lambda r: jaxdea.simulate_closed_loop(jaxdea.Tube(), jaxdea.IDAPBC(jaxdea.Tube(), 0.0195, 1.4e4), 1.4e4, -1.0),
     ControlError, "duration = -1.0 s must be finite and > 0"),
    ("a rig loop of no length",
     lambda r: jaxdea.run_on_rig(jaxdea.VirtualRig(), jaxdea.SampledController(
         jaxdea.IDAPBC(jaxdea.Tube(), 0.0195, 1.4e4), None), 1.4e4, 0.0),
     ControlError, "duration = 0.0 s must be finite and > 0"),
    ("a closed loop of text",
     lambda r: jaxdea.simulate_closed_loop(jaxdea.Tube(), jaxdea.IDAPBC(jaxdea.Tube(), 0.0195, 1.4e4), 1.4e4, "3s"),
     ControlError, "duration = '3s' must be a number of s"),
]


@pytest.mark.parametrize("name, call, error, message", API_CASES, ids=[c[0] for c in API_CASES])
def test_api_refuses_with_the_right_error_and_writes_nothing(name, call, error, message, work):
    before = {k: v for k, v in snapshot(work).items() if not k.endswith(".mat")}
    if error is None:  # the documented way out of the case before it
        call(work)
        return
    with pytest.raises(error) as e:
        call(work)
    text = str(e.value)
    assert message in text and "\n" not in text.strip(), text
    assert {k: v for k, v in snapshot(work).items() if not k.endswith(".mat")} == before


def test_a_negative_parameter_under_jit_is_an_error_not_a_number():
    """Under `jit` the parameters' checks cannot see the values: the run checks them."""

    @eqx.filter_jit
    def radius(eps_r):
        return jaxdea.simulate(_tree_at_tube("eps_r", eps_r), 1.4e4, 0.0, jnp.linspace(0.0, 1e-3, 3)).radius

    assert np.all(np.isfinite(radius(jnp.asarray(4.0))))
    with pytest.raises(Exception, match="a tube parameter is out of range"):
        jax.block_until_ready(radius(jnp.asarray(-4.0)))


def test_a_bug_is_not_reported_as_bad_input(monkeypatch):
    """`main` turns jaxdea's errors about the input into one line; any other exception is
    a bug and keeps its traceback."""
    import jaxdea.cli.statics as statics

    def broken(args):
        raise ValueError("an internal inconsistency")

    monkeypatch.setattr(statics, "run", broken)  # the parser is built inside main
    with pytest.raises(ValueError, match="internal inconsistency"):
        main(["statics"])


def test_the_case_list_is_long_enough_and_covers_every_command_and_flag():
    import argparse

    from jaxdea.cli import build_parser

    assert len(CLI_CASES) + len(API_CASES) >= 80
    assert len({" ".join(a) for a, _ in CLI_CASES}) == len(CLI_CASES)
    used = {}
    for args, _ in CLI_CASES:
        used.setdefault(args[0], set()).update(a.split("=")[0] for a in args[1:] if a.startswith("--"))
    for name, parser in build_parser()._subparsers._group_actions[0].choices.items():
        takes_a_value = [a for a in parser._actions if a.option_strings and a.dest != "help"
                         and not isinstance(a, argparse._StoreTrueAction)]
        untried = [a.option_strings[0] for a in takes_a_value if not set(a.option_strings) & used.get(name, set())]
        assert not untried, (name, untried)


def test_mat_round_trip_and_a_simulink_export(tmp_path):
    """A record written as `.mat` reads back exactly, metadata included; a Simulink
    'Structure With Time' export reads through `rename` and `units`."""
    from scipy.io import savemat

    t = np.arange(200) * 1e-3
    rec = jaxdea.Record({"time_s": t, "pressure_Pa": 14323.1 + 0.1 * np.sin(t),
                         "voltage_V": 5e3 * np.minimum(t / 0.02, 1),
                         "radius_m": 0.0185 + 1e-5 * t, "current_A": 1e-6 * np.cos(t)},
                        metadata={"campaign": "theta2-step", "sample_rate_hz": "1000"})
    jaxdea.write_record(tmp_path / "r.mat", rec)
    back = jaxdea.read_record(tmp_path / "r.mat")
    assert back.metadata["campaign"] == "theta2-step" and list(back.columns) == list(rec.columns)
    for name, values in rec.columns.items():
        np.testing.assert_array_equal(back.columns[name], values)
    with pytest.raises(OverwriteError):
        jaxdea.write_record(tmp_path / "r.mat", rec)

    savemat(tmp_path / "sl.mat", {"yout": {"time": t, "signals": [
        {"values": rec.pressure / 133.322387415}, {"values": np.c_[rec.voltage / 1e3, rec.radius * 1e3]}]}})
    got = jaxdea.read_record(tmp_path / "sl.mat", rename={
        "yout.time": "time_s", "yout.signals(1).values": "pressure_Pa", "yout.signals(2).values(:,1)": "voltage_V",
        "yout.signals(2).values(:,2)": "radius_m"}, units={"pressure_Pa": "mmHg", "voltage_V": "kV", "radius_m": "mm"},
        metadata={"campaign": "theta2-step"})
    assert got.metadata == {"campaign": "theta2-step"} and not got.has("current_A")
    for name in ("time_s", "pressure_Pa", "voltage_V", "radius_m"):
        np.testing.assert_allclose(got.columns[name], rec.columns[name], rtol=1e-14, atol=1e-12)


def test_a_lab_export_reads_through_the_documented_options(tmp_path):
    """Semicolons, decimal commas, mm, kV, its own header names and Excel's BOM."""
    lines = ["Zeit [s];Druck [mmHg];U [kV];R [mm]"] + [
        f"{i * 1e-3:.3f};107,4;{min(i / 20, 1) * 5:.3f};{18.5 + i * 1e-4:.4f}".replace(".", ",") for i in range(50)]
    (tmp_path / "lab.csv").write_bytes(("\ufeff" + "\n".join(lines) + "\n").encode("utf-8"))
    rec = jaxdea.read_record(tmp_path / "lab.csv", sep=";", decimal=",",
                             rename={"Zeit [s]": "time_s", "Druck [mmHg]": "pressure_Pa", "U [kV]": "voltage_V",
                                     "R [mm]": "radius_m"},
                             units={"pressure_Pa": "mmHg", "voltage_V": "kV", "radius_m": "mm"},
                             metadata={"sample_rate_hz": "1000"})
    assert rec.pressure[0] == pytest.approx(107.4 * 133.322387415)
    assert rec.voltage[-1] == pytest.approx(5e3) and rec.radius[0] == pytest.approx(0.0185)
    assert json.dumps(rec.metadata) == '{"sample_rate_hz": "1000"}'
