"""Figures (PNG) for records and runs. matplotlib is imported lazily, with the Agg backend."""

from __future__ import annotations

from ._misc import check_overwrite, save_figure
from .constants import ML, MMHG


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_record(record, path: str, title: str | None = None, *, overwrite: bool = False) -> None:
    """Radius, voltage (and current, when present) and pressure against time."""
    import numpy as np

    check_overwrite(path, overwrite)
    plt = _plt()
    has_current = record.has("current_A")
    rows = 4 if has_current else 3
    fig, axes = plt.subplots(rows, 1, figsize=(7, 2.3 * rows), sharex=True)
    t = record.time
    ax = axes[0]
    ax.plot(t, record.radius * 100, label="radius")
    if record.has("reference_m"):
        ax.plot(t, record["reference_m"] * 100, "k--", lw=1, label="reference")
        ax.legend(loc="best")
    ax.set_ylabel("radius R [cm]")
    axes[1].plot(t, record.voltage / 1e3, color="C1")
    axes[1].set_ylabel("voltage u [kV]")
    if has_current:
        axes[2].plot(t, record.current * 1e6, color="C2")
        axes[2].set_ylabel("current i [µA]")
    axes[-1].plot(t, np.asarray(record.pressure) / MMHG, color="C3")
    axes[-1].set_ylabel("pressure P [mmHg]")
    axes[-1].set_xlabel("time t [s]")
    for a in axes:
        a.grid(alpha=0.3)
    if title:
        axes[0].set_title(title)
    fig.tight_layout()
    save_figure(fig, path, overwrite=overwrite, dpi=120)


def plot_runs(path, runs: dict, title: str, energy: bool = False) -> None:
    """Closed-loop runs (`ClosedLoopRun`s by name) in one figure: radius with its
    reference, voltage, and optionally the shaped energy H_d (cf. Figs. 10-17)."""
    import numpy as np

    plt = _plt()
    rows = 3 if energy else 2
    fig, axes = plt.subplots(rows, 1, figsize=(7, 2.3 * rows), sharex=True)
    for i, (name, run) in enumerate(runs.items()):
        c = f"C{i % 10}"
        axes[0].plot(run.ts, np.asarray(run.radius) * 100, c, lw=1, label=name)
        axes[0].plot(run.ts, np.asarray(run.reference) * 100, c + "--", lw=0.7)
        axes[1].plot(run.ts, np.asarray(run.voltage) / 1e3, c, lw=1)
        if energy:
            axes[2].semilogy(run.ts, np.maximum(np.asarray(run.H_d), 1e-14), c, lw=1)
    axes[0].set_ylabel("radius R [cm]")
    axes[1].set_ylabel("voltage u [kV]")
    if energy:
        axes[2].set_ylabel("H_d [J]")
    axes[-1].set_xlabel("time t [s]")
    axes[0].set_title(title, fontsize=10)
    axes[0].legend(fontsize=7, loc="best")
    for a in axes:
        a.grid(alpha=0.3)
    fig.tight_layout()
    save_figure(fig, path, overwrite=True, dpi=110)


def plot_deployable_tuning(path: str, history: list, checks: dict, limits: dict, *, overwrite: bool = False) -> None:
    """The barrier method's objective per iteration, and over a check set of plants each
    gain set's cost (30) and peak electric field (empirical distributions, the field
    against its limit and the film's breakdown field)."""
    import numpy as np

    check_overwrite(path, overwrite)
    plt = _plt()
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    weights = sorted({h["barrier_weight"] for h in history}, reverse=True)
    k0 = 0
    for w in weights:
        rows = [h for h in history if h["barrier_weight"] == w]
        axes[0].plot(range(k0, k0 + len(rows)), [h["objective"] for h in rows], ".-", ms=3,
                     label=f"barrier weight {w:g}")
        k0 += len(rows)
    objective = [h["objective"] for h in history]
    if objective and max(objective) > 10 * min(objective) > 0:
        axes[0].set_yscale("log")
    axes[0].set_xlabel("L-BFGS iteration")
    axes[0].set_ylabel("barrier objective F_mu (cost in units of the start's)")
    axes[0].set_title("tuning", fontsize=10)
    for name, m in checks.items():
        c = np.sort(np.asarray(m["cost"]))
        c = c[np.isfinite(c)]
        axes[1].semilogx(c, np.arange(1, c.size + 1) / c.size, label=name)
        f = np.sort(np.asarray(m["peak_field_V_per_m"])) / 1e6
        axes[2].plot(f, np.arange(1, f.size + 1) / f.size, label=name)
    axes[1].set_xlabel("cost (30)")
    axes[1].set_ylabel("fraction of the check plants")
    axes[1].set_title("cost over a fresh Monte Carlo check set", fontsize=10)
    axes[2].axvline(limits["max_field"] / 1e6, color="k", ls="--", lw=1, label="limit")
    axes[2].axvline(limits["breakdown_field"] / 1e6, color="r", ls=":", lw=1, label="breakdown guard")
    axes[2].set_xlabel("peak field u/h_a [V/µm]")
    axes[2].set_title("peak field over the check set", fontsize=10)
    for a in axes:
        a.grid(alpha=0.3)
        a.legend(fontsize=7)
    fig.tight_layout()
    save_figure(fig, path, overwrite=overwrite, dpi=110)


# axis labels of tuned parameters
UNITS = {"C_Q": "C_Q [F]", "delta": "δ [Ω]", "kp": "k_p [V/m]", "ki": "k_i [V/(m s)]", "kd": "k_d [V s/m]"}


def plot_tuning_history(path: str, histories: dict, names: list, paper: dict | None = None, *,
                        overwrite: bool = False) -> None:
    """Each tuning method's cost against its forward-run equivalents, and its path in the
    plane of the two tuned parameters (the paper's Fig. 12), with the paper's point.
    `histories`: per method, its iterations (dicts with `evaluations`, `cost` and the
    tuned values by name)."""
    check_overwrite(path, overwrite)
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for m, history in histories.items():
        axes[0].semilogy([h["evaluations"] for h in history], [h["cost"] for h in history], ".-", ms=3, label=m)
        axes[1].loglog([h[names[0]] for h in history], [h[names[1]] for h in history], ".-", ms=3, label=m)
    if paper is not None:
        axes[1].loglog([paper[names[0]]], [paper[names[1]]], "k*", ms=12, label="paper")
    axes[0].set_xlabel("forward-run equivalents")
    axes[0].set_ylabel("cost (30)")
    axes[1].set_xlabel(UNITS.get(names[0], names[0]))
    axes[1].set_ylabel(UNITS.get(names[1], names[1]))
    axes[1].xaxis.set_minor_formatter(plt.NullFormatter())  # the decades only: minor labels overlap
    for a in axes:
        a.grid(alpha=0.3)
        a.legend()
    axes[0].set_title("tuning history (cf. Fig. 12)")
    fig.tight_layout()
    save_figure(fig, path, overwrite=overwrite)


def plot_sweep(path: str, labels: list, steady_state_error, nominal_error: float, spread: float, *,
               duration: float | None = None, overwrite: bool = False) -> None:
    """The one-at-a-time sweep (the paper's Fig. 14): each perturbed plant's steady-state
    error against the nominal one."""
    import numpy as np

    check_overwrite(path, overwrite)
    plt = _plt()
    fig, ax = plt.subplots(figsize=(8, 4))
    ax.bar(labels, np.asarray(steady_state_error) * 1e6, color=["C0", "C1"] * (len(labels) // 2 + 1))
    ax.axhline(nominal_error * 1e6, color="k", ls="--", lw=1, label="nominal plant")
    ax.set_ylabel("steady-state error [µm]")
    horizon = "" if duration is None else f", {duration:g} s"
    ax.set_title(f"plant parameters ±{spread * 100:g} %, controller nominal{horizon} (cf. Fig. 14)")
    ax.tick_params(axis="x", rotation=60)
    ax.legend()
    fig.tight_layout()
    save_figure(fig, path, overwrite=overwrite)


def plot_monte_carlo(path: str, metrics: dict, spread: float, *, overwrite: bool = False) -> None:
    """Histograms of a Monte Carlo study's steady-state error, overshoot and peak voltage."""
    import numpy as np

    check_overwrite(path, overwrite)
    plt = _plt()
    fig, axes = plt.subplots(1, 3, figsize=(11, 3.4))
    for a, (k, unit, factor) in zip(axes, (("steady_state_error_m", "µm", 1e6), ("overshoot_m", "µm", 1e6),
                                           ("peak_voltage_V", "kV", 1e-3))):
        v = np.asarray(metrics[k])
        a.hist(v[np.isfinite(v)] * factor, bins=50)
        a.set_xlabel(f"{k.rsplit('_', 1)[0].replace('_', ' ')} [{unit}]")
    n = len(np.asarray(metrics["steady_state_error_m"]))
    fig.suptitle(f"Monte Carlo, {n} plants within ±{spread * 100:g} %")
    fig.tight_layout()
    save_figure(fig, path, overwrite=overwrite)


def plot_design(path: str, inputs: list, errors: dict, targets: list, threshold: float, *,
                overwrite: bool = False) -> None:
    """A designed campaign: its pressure and voltage against time, experiment after
    experiment (`inputs`: name, t, P [Pa], u [V], blocked), and the predicted relative
    standard error of every parameter for each campaign of `errors` ({name: {param:
    error}}), the targets marked and the threshold drawn."""
    import numpy as np

    check_overwrite(path, overwrite)
    plt = _plt()
    fig = plt.figure(figsize=(13, 5.2))
    ax_p = fig.add_subplot(2, 2, 1)
    ax_u = fig.add_subplot(2, 2, 3, sharex=ax_p)
    ax_e = fig.add_subplot(1, 2, 2)
    t0 = 0.0
    for name, t, P, u, blocked in inputs:
        label = name + (" (syringe blocked)" if blocked else "")
        ax_p.plot(t0 + t, np.asarray(P) / MMHG, label=label)
        ax_u.plot(t0 + t, np.asarray(u) / 1e3, label=label)
        for a in (ax_p, ax_u):
            a.axvline(t0, color="0.7", lw=0.8)
        t0 += float(t[-1])
    ax_p.set_ylabel("pressure P [mmHg]\n(blocked: the pre-load)")
    ax_u.set_ylabel("voltage u [kV]")
    ax_u.set_xlabel("time along the campaign [s]")
    ax_p.legend(fontsize=7, loc="best")
    ax_p.set_title("designed inputs", fontsize=10)
    names = list(next(iter(errors.values())))
    x = np.arange(len(names))
    width = 0.8 / len(errors)
    for j, (campaign, err) in enumerate(errors.items()):
        vals = np.array([err[n] for n in names]) * 100
        ax_e.bar(x + (j - (len(errors) - 1) / 2) * width, np.clip(vals, 1e-6, 1e6), width, label=campaign)
    ax_e.axhline(threshold * 100, color="k", ls="--", lw=1, label=f"{threshold:.0%}")
    ax_e.set_yscale("log")
    ax_e.set_xticks(x)
    ax_e.set_xticklabels([f"[{n}]" if n in targets else n for n in names], rotation=60, fontsize=8)
    ax_e.set_ylabel("predicted relative standard error [%]")
    ax_e.set_title("every fitted parameter ([targets])", fontsize=10)
    ax_e.legend(fontsize=7)
    for a in (ax_p, ax_u, ax_e):
        a.grid(alpha=0.3)
    fig.tight_layout()
    save_figure(fig, path, overwrite=overwrite, dpi=110)


def plot_heartbeat(path: str, study: dict, *, overwrite: bool = False) -> None:
    """Aortic pressure, voltage and the tube's extra volume over the last two beats for
    each activation, and the optimisation's history."""
    import numpy as np

    check_overwrite(path, overwrite)
    plt = _plt()
    runs, s = study["runs"], study["summary"]
    k = 2 * s["samples_per_beat"]
    hist = s["history"]
    fig, axes = plt.subplots(4 if hist else 3, 1, figsize=(7.5, 10 if hist else 7.8))
    t = np.asarray(runs["inactive"].ts[-k:])
    t = t - t[0]
    V0 = np.asarray(runs["inactive"].volume[-k:])
    for name, run in runs.items():
        axes[0].plot(t, np.asarray(run.P_ao[-k:]) / MMHG, label=name)
        axes[1].plot(t, np.asarray(run.voltage[-k:]) / 1e3, label=name)
        axes[2].plot(t, (np.asarray(run.volume[-k:]) - V0) / ML, label=name)
    ax2 = axes[0].twinx()
    ax2.plot(t, np.asarray(runs["inactive"].flow[-k:]) / ML, "k:", lw=0.8)
    ax2.set_ylabel("ventricular flow [mL/s] (dotted)")
    axes[0].set_ylabel("aortic pressure [mmHg]")
    axes[0].legend(loc="upper right", fontsize=8)
    axes[1].set_ylabel("voltage [kV]")
    axes[2].set_ylabel("tube volume − inactive [mL]")
    axes[2].set_xlabel("time over the last two beats [s]")
    lb = s["last_beat"]
    title = ", ".join(f"{n}: {lb[n]['heart_work_saved_percent']:.2f} % heart work, "
                      f"{lb[n]['work_saved_per_joule']:.3f} J/J" for n in lb)
    axes[0].set_title(f"{s['heart']['rate_bpm']:.0f} bpm — " + title, fontsize=8)
    if hist:
        axes[3].plot([h["step"] for h in hist], [h["saved_per_joule"] for h in hist], "o-", ms=3)
        axes[3].set_xlabel("Adam step")
        axes[3].set_ylabel("heart work saved per J")
        axes[3].set_title("gradient optimisation of the timing (objective: periodic beat)", fontsize=8)
    fig.tight_layout()
    save_figure(fig, path, overwrite=overwrite, dpi=110)


def plot_fits(path: str, panels: list, title: str | None = None, *, sharex: bool = False, overwrite: bool = False,
              dpi: int = 120) -> None:
    """Measured against modelled signals, one panel each (cf. the paper's Figs. 5b, 6b, 7, 9).

    **Arguments:**

    - `panels`: dicts with `t` [s], `measured` and `model` (in the units of `ylabel`),
      `ylabel`, and optionally `title`.
    - `title`: the figure's title; `sharex`: one time axis for all panels.
    """
    check_overwrite(path, overwrite)
    plt = _plt()
    fig, axes = plt.subplots(len(panels), 1, figsize=(7, 2.5 * len(panels)), sharex=sharex, squeeze=False)
    for ax, pn in zip(axes[:, 0], panels):
        ax.plot(pn["t"], pn["measured"], ".", ms=1.5, alpha=0.5, color="0.5", label="measured")
        ax.plot(pn["t"], pn["model"], "C0-", lw=1, label="identified model")
        ax.set_ylabel(pn["ylabel"])
        if pn.get("title"):
            ax.set_title(pn["title"], fontsize=9)
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=7, loc="best")
    axes[-1, 0].set_xlabel("time t [s]")
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    save_figure(fig, path, overwrite=overwrite, dpi=dpi)
