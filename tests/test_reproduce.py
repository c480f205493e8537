"""End to end: `jaxdea reproduce --quick` on the virtual rig, and the numbers of its report.

One run per module (a few minutes on 2 cores), after two runs interrupted by Ctrl-C in the
same folder; every test below reads its outputs.
"""

import json
import math
import os
import re

import pytest
from helpers import interrupted

from jaxdea import cli
from jaxdea._misc import is_incomplete


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("reproduce") / "study"
    out.mkdir()
    (out / "my-notes.txt").write_text("a user's file that the run must leave alone\n")
    args = ["reproduce", "--quick", "--out", str(out), "--seed", "0"]
    # Ctrl-C first, while the rig compiles and once the records are written (the step after
    # theirs has begun): each time the folder is left marked, and the same command then
    # finishes without --force (the run below)
    for started, delay in (("campaigns on the virtual rig", 0.5), ("the joint refinement's programs", 1.0)):
        interrupted(args, started, delay)
        assert not [p for p in out.rglob("*") if ".partial" in p.name]
        assert is_incomplete(str(out)), sorted(p.name for p in out.iterdir())
        assert (out / "my-notes.txt").read_text().startswith("a user's file")
    assert (out / "records" / "manifest.json").exists()
    rc = cli.main(args)
    assert rc == 0
    assert not is_incomplete(str(out))
    with open(out / "results.json") as f:
        res = json.load(f)
    return out, res


def test_writes_the_report_figures_records_and_leaves_other_files(run):
    out, res = run
    from jaxdea._reproduce import FIGURES

    for name in ("report.md", "report.html", "results.json", "identified.json", *FIGURES.values()):
        assert (out / name).stat().st_size > 0, name
    assert (out / "records" / "manifest.json").exists()
    assert len(list((out / "records").glob("*.csv"))) == 8
    assert (out / "my-notes.txt").read_text().startswith("a user's file")
    html = (out / "report.html").read_text()
    assert html.count("data:image/png;base64,") == len(FIGURES)  # figures inline


def test_the_report_is_filled_from_results_json_alone(run):
    """Rebuilt from the saved results, the report is the run's own, but for the total time
    and the report step's time, which results.json records after the report is written."""
    out, res = run
    from jaxdea._reproduce import report

    written = (out / "report.md").read_text().splitlines()
    rebuilt = report(res).splitlines()
    timing = written.index("## Timing")
    assert rebuilt[:timing] == [re.sub(r", \d+ s on ", f", {res['seconds']:.0f} s on ",
                                       line) for line in written[:timing]]
    assert rebuilt[timing:-2] == written[timing:-1] and rebuilt[-2].startswith("| report |") and rebuilt[-1] == ""


def test_refuses_to_overwrite_without_force(run, capsys):
    out, _ = run
    before = (out / "report.md").read_text()
    rc = cli.main(["reproduce", "--quick", "--out", str(out)])
    assert rc == 2
    assert "refusing to overwrite" in capsys.readouterr().err
    assert (out / "report.md").read_text() == before


def test_identification_recovers_the_rig_tube(run):
    """Noisy rig (Table 1 tube), start 20 % off: the determined parameters within 0.5 %
    and within 4 reported standard errors; the undetermined ones are named."""
    _, res = run
    p = res["identification"]["parameters"]
    for k in ("C1", "eps_r", "rho_s"):
        assert p[k]["determined"], k
        assert abs(p[k]["relative_error"]) < 5e-3, (k, p[k])
        assert abs(p[k]["relative_error"]) < 4 * p[k]["relative_std_error"] + 1e-4, (k, p[k])
    assert not p["K1"]["determined"] and "K1" in res["identification"]["undetermined"]
    assert not p["rho_p"]["determined"] and "rho_p" in res["identification"]["undetermined"]
    taus = res["identification"]["creep"]["time_constants_estimated_s"]
    assert any(0.15 < t < 0.3 for t in taus) and any(3.0 < t < 6.0 for t in taus)  # 0.21 s and the ~4 s pair


def test_validation_rmse_at_the_noise_floor(run):
    _, res = run
    rows = res["table2"]["rows"]
    assert len(rows) == 5
    for r in rows:
        # the true model's RMSE on the same noisy records is the floor
        assert r["rmse_radius_m"] < 1.5 * r["rmse_radius_true_model_m"], r
        assert r["rmse_radius_true_model_m"] < 1.5 * res["table2"]["radius_noise_m"]


def test_certificates_and_loops(run):
    _, res = run
    for name in ("1.88cm", "1.95cm"):
        v = res["idapbc"][name]
        assert v["certificate"]["strict_minimum"]
        assert min(v["certificate"]["hessian_eigenvalues_scaled"]) > 0
        assert abs(v["certificate"]["H_d_at_target_J"]) < 1e-12
        assert v["metrics"]["stable"] and v["H_d_decreasing_after_reference"]
        obs = res["pid"]["idapbc_observer"][name]
        assert obs["stable"] and not obs["tripped"]
    assert res["cq_delta"]["larger_C_Q_lower_peak"] and res["cq_delta"]["larger_C_Q_slower"]


def test_tuning_lowers_the_cost_and_the_gradient_reaches_nelder_mead(run):
    _, res = run
    t = res["tuning"]
    start_cost = t["gradient"]["history"][0]["cost"]
    for m in ("gradient", "nelder-mead"):
        assert math.isfinite(t[m]["cost"]) and t[m]["cost"] < start_cost
    assert t["gradient_cost_ratio"] > 0  # a timing (1.8-2.3 alone; noisy beside other tests): not tested further
    # both converge on cost (30)'s minimum; the gradient one reaches Nelder-Mead's cost
    assert t["gradient_reaches_nelder_mead"], (t["gradient"]["cost"], t["nelder-mead"]["cost"])
    # each tuned point was run on the rig (cost (30) knows nothing of the breakdown field:
    # its 1 s minimiser charges fast enough to trip the guard, which the report says)
    for m in ("gradient", "nelder-mead"):
        v = res["pid"]["tuned_gains_on_rig_1.95cm"][m]
        assert isinstance(v["tripped"], bool) and v["peak_voltage_V"] > 0


def test_tuning_within_the_rig_limits_runs_at_both_targets_without_a_trip(run):
    out, res = run
    d = res["deployable_tuning"]
    for target in ("1.95cm", "1.88cm"):
        tuned = d["targets"][target]["nominal tuning"]
        assert tuned["tripped"] is False and tuned["stable"] is True
        assert tuned["peak_field_V_per_m"] <= d["max_field_V_per_m"]
    # from the paper's point, by the tuned measure: never worse than where it started
    assert d["targets"]["1.95cm"]["nominal tuning"]["cost"] <= d["targets"]["1.95cm"]["paper"]["cost"]
    assert all(m >= 0 for m in d["margins"]["tuned"].values())
    assert d["check"]["nominal tuning"]["fraction_tripped"] == 0.0
    assert "## Tuning that can be deployed" in (out / "report.md").read_text()


def test_sweep_and_observer(run):
    _, res = run
    sw = res["sweep"]
    assert sw["most_sensitive"] == "eps_r"  # the paper's Fig. 14 finding
    assert sw["all_stable"] and sw["all_below_breakdown"]
    ob = res["observer"]
    assert ob["all_stable"] and ob["no_trips"]
    for v in ob["runs"].values():
        assert abs(v["observer"]["static_error_m"]) < 2e-4


def test_beyond_the_paper_sections(run):
    """Issue 8 in the report: the nonlinear observer's static error >= 10x below the
    linear one's, feed-forward >= 5x less radius shift on +10 mmHg, ten beats without
    trips and the gradient-optimised timing above the hand-picked one per joule."""
    out, res = run
    ob = res["observer"]
    assert ob["nonlinear_all_stable"]
    assert ob["min_static_error_ratio"] >= 10
    ps = res["pressure_step"]
    assert ps["shift_ratio"] >= 5 and ps["peak_ratio"] >= 5
    assert not any(v["tripped"] for v in ps["runs"].values())
    hb = res["heartbeat"]
    assert hb["beats"] == 10 and not any(hb["tripped"].values())
    lb = hb["last_beat"]["hand-picked"]  # the quick run does not optimise (tests/test_heart.py does)
    assert lb["heart_work_saved_J"] > 0 and lb["end_diastolic_change_percent"] < 0
    md = (out / "report.md").read_text()
    for title in ("a nonlinear observer", "pressure feed-forward", "the heartbeat"):
        assert f"## Beyond the paper: {title}" in md
    for name in ("fig17b_nonlinear_observer.png", "pressure_step.png", "heartbeat.png"):
        assert (out / name).stat().st_size > 10_000


def test_report_states_the_measured_numbers(run):
    out, res = run
    md = (out / "report.md").read_text()
    p = res["identification"]["parameters"]
    assert f"{p['eps_r']['relative_error'] * 100:+.3f} %" in md
    assert "## Paper vs jaxdea" in md
    # the paper-vs-jaxdea table says which claims hold
    assert re.search(r"most sensitive parameter \(Fig\. 14\) \| ε_r \| eps_r", md)
    assert f"{res['sweep']['most_sensitive']}" in md
    assert os.path.basename(str(out / "fig14_robustness.png")) in md


def _chromium():
    import shutil

    for name in ("chromium", "chromium-browser", "google-chrome"):
        if path := shutil.which(name):
            return path
    from helpers import required_tool_missing

    required_tool_missing("Chromium", "install Debian's `chromium` package (.ci/run does)")


def _headless(browser, *args, timeout=120):
    import subprocess

    flags = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
             "--disable-background-networking", "--disable-component-update", "--disable-sync",
             "--hide-scrollbars", "--virtual-time-budget=10000"]
    return subprocess.run([browser, *flags, *args], capture_output=True, text=True, timeout=timeout, check=True)


def test_report_html_renders_in_chromium_with_every_figure(run, tmp_path):
    """Open `report.html` in headless Chromium: every figure decodes (no broken images),
    the page has its text, and a screenshot of it is not blank (saved as a test artefact)."""
    from helpers import artifact_dir
    from matplotlib.image import imread

    from jaxdea._reproduce import FIGURES

    out, _ = run
    browser = _chromium()
    probe = ("<script>window.addEventListener('load', () => { const im = [...document.images];"
             " document.title = 'images=' + im.length + ' broken=' +"
             " im.filter(i => !(i.complete && i.naturalWidth > 0)).length +"
             " ' text=' + document.body.innerText.length; });</script>")
    page = (out / "report.html").read_text()
    assert page.count("</body>") == 1
    check = tmp_path / "check.html"
    check.write_text(page.replace("</body>", probe + "</body>"))
    dom = _headless(browser, f"--user-data-dir={tmp_path / 'profile-a'}", "--dump-dom", check.as_uri()).stdout
    m = re.search(r"<title>images=(\d+) broken=(\d+) text=(\d+)</title>", dom)
    assert m, f"the page's load handler did not run; the DOM starts: {dom[:300]!r}"
    images, broken, text = map(int, m.groups())
    assert images == len(FIGURES) and broken == 0, (images, broken)
    assert text > 2000, text
    shot = artifact_dir() / "report-html.png"
    shot.unlink(missing_ok=True)
    _headless(browser, f"--user-data-dir={tmp_path / 'profile-b'}", f"--screenshot={shot}",
              "--window-size=1280,2000", (out / "report.html").as_uri())
    pixels = imread(shot)[..., :3]
    assert pixels.shape[:2] == (2000, 1280)
    # a page with text, tables and figures, not a blank or single-colour one
    assert pixels.std() > 0.05 and (pixels.mean(axis=-1) < 0.5).mean() > 0.005


def test_steps_beside_the_run_keep_their_numbers_and_hand_back_values_and_errors():
    """`_Steps.background`: steps on a second thread print their own numbers, report
    their times in the steps' order, return their values in turn, and hand a failure
    to the thread that waits for them."""
    from jaxdea._reproduce._settings import _Steps

    lines = []
    run = _Steps(lines.append, ("first", "second", "third"))
    beside = run.background(("third", lambda: 3), ("second", lambda: 2))
    run.step("first")
    run.finish()
    assert beside.result() == [3, 2]
    assert list(run.timing) == ["first", "second", "third"] and all(v >= 0 for v in run.timing.values())
    assert sum("step 3/3: third" in line for line in lines) == 1
    with pytest.raises(ZeroDivisionError):
        run.background(("first", lambda: 1 / 0)).result()
    with pytest.raises(ValueError, match="'fourth' is not one of the run's steps"):
        run.step("fourth")


def test_a_step_beside_the_run_hands_its_value_before_the_later_ones_finish():
    """`_Background.value(i)`: step i's value as soon as it is done, while a later step
    still runs; a step's failure reaches a wait for a step after it."""
    import threading

    from jaxdea._reproduce._settings import _Steps

    release = threading.Event()
    run = _Steps(None, ("first", "second"))
    beside = run.background(("first", lambda: "ready"), ("second", lambda: release.wait(30)))
    assert beside.value(0) == "ready"
    assert not release.is_set()  # the second step is still waiting
    release.set()
    assert beside.result() == ["ready", True] and beside.value(1) is True
    failing = run.background(("first", lambda: 1 / 0), ("second", lambda: 2))
    with pytest.raises(ZeroDivisionError):
        failing.value(1)
