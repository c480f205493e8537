"""The run's settings, the paper's reference values it is compared with, its outputs, and its progress lines.
"""

from __future__ import annotations

import dataclasses
import math
import os
import threading
import time
from collections.abc import Callable, Sequence

import jax
import numpy as np

from .._errors import OverwriteError
from .._misc import (
    check_output_folder,
    is_incomplete,
)
from ._report import FIGURES

PRESTRETCH = 0.0185


TARGETS = (0.0188, 0.0195)


SECOND_TUBE_RADIUS = 0.01626


# the paper's Table 2 (radius RMSE [m] per validation condition; current RMSE [A] per voltage)
PAPER_TABLE2 = {"validation-120mmHg-4kV": 1.818e-6, "validation-100mmHg-5kV": 1.736e-6,
                "validation-100mmHg-4kV": 9.220e-6, "validation-80mmHg-5kV": 6.344e-5,
                "validation-80mmHg-4kV": 1.252e-6}


PAPER_TABLE2_CURRENT = {"5kV": 1.412e-7, "4kV": 4.335e-7}


OUTPUTS = ("report.md", "report.html", "results.json", "identified.json", *FIGURES.values())


@dataclasses.dataclass(frozen=True)
class Settings:
    """How much of each study to run; `Settings.quick()` for CI and a first look."""

    quick_campaigns: bool = False
    orders: tuple[int, ...] = (1, 2)
    max_steps: int = 15
    joint_steps: int = 20  # per order: the joint refinement chooses the order (fit_creep_order(stage="joint"))
    rho_stage: bool = True  # the quick run leaves ρ to the joint refinement
    hold_k1: bool = False  # True holds K1 at its start value (the start is 20 % off)
    # the fits' coordinates for K1 and the Yeoh constants (fit_stage's `coordinates`). Θ1 in log
    # coordinates, as SPEC §4: with the start's creep the ramp's lag moves K1 along its valley in
    # linear ones. The joint refinement: log, then a linear polish, where log alone crawls along
    # the K1 valley
    theta1_coordinates: str = "log"
    joint_coordinates: str = "auto"
    # the fits' Jacobian through the integrator's frozen-Jacobian tangent: the same residuals and
    # optimum, no second derivatives of H; "exact" for the exact one
    jacobian: str = "frozen"
    loop_duration: float = 3.0  # Figs. 10, 11
    tune_duration: float = 3.0
    tune_steps: int = 50
    # tuning within the rig's limits on the rig loop: horizon, L-BFGS steps per barrier weight,
    # Monte Carlo plants of the robust tuning (0: nominal only) and of the fresh check
    deploy_duration: float = 3.0
    deploy_steps: int = 30
    deploy_batch: int = 16
    deploy_check: int = 1000
    pid_grid: tuple[tuple[float, float], ...] = tuple((kp, r) for kp in (3e6, 1e7, 3e7, 1e8)
                                                      for r in (0.0, 1e-3, 3e-3))
    rig_duration: float = 2.0  # Fig. 13
    sweep_duration: float = 1.0  # Fig. 14 (the paper's horizon)
    observer_steps: tuple[float, ...] = (0.2e-3, 0.3e-3, 0.4e-3, 0.5e-3)
    observer_duration: float = 4.0
    pressure_duration: float = 3.0  # the +10 mmHg step at 1.5 s
    heart_beats: int = 10
    heart_steps: int = 30  # 0: the hand-picked activation only (the quick run; tests/test_heart.py optimises)
    pressure_ekf: bool = True  # the pressure step also with the whole nonlinear loop

    @staticmethod
    def quick() -> Settings:
        # the Fig. 13 loops run for the observer study's horizon: IDA-PBC with its observer on
        # the rig is then one compiled program for both
        return Settings(quick_campaigns=True, orders=(2,), max_steps=12, joint_steps=15, rho_stage=False,
                        loop_duration=1.0, tune_duration=1.0,
                        tune_steps=30, deploy_duration=1.0, deploy_steps=8, deploy_batch=0, deploy_check=100,
                        pid_grid=((3e6, 1e-3), (3e7, 3e-3), (3e7, 0.0), (1e8, 1e-3)),
                        rig_duration=3.0, observer_steps=(0.2e-3, 0.5e-3), observer_duration=3.0,
                        pressure_duration=2.5, heart_steps=0, pressure_ekf=False)


def check_outputs(out_dir: str, overwrite: bool) -> None:
    """Refuse before anything runs if any file the run would write exists (unless
    `overwrite`, or the files are those of a run that did not finish); other files in
    `out_dir` are never touched."""
    check_output_folder(out_dir)
    if overwrite or not os.path.isdir(out_dir) or is_incomplete(out_dir):
        return
    existing = [n for n in OUTPUTS if os.path.exists(os.path.join(out_dir, n))]
    if os.path.isdir(os.path.join(out_dir, "records")):
        existing.append("records/")
    if existing:
        raise OverwriteError(f"{out_dir} already holds {', '.join(existing)} from an earlier run; refusing to "
                             "overwrite (add --force, or choose another --out)")


def _command(quick: bool, seed: int, settings) -> str:
    cmd = "jaxdea reproduce" + (" --quick" if quick else "") + f" --seed {seed}"
    return cmd if settings is None else cmd + " (with settings given in Python)"


def _json_ready(x):
    if isinstance(x, dict):
        return {str(k): _json_ready(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_json_ready(v) for v in x]
    if isinstance(x, np.ndarray | jax.Array):
        return _json_ready(np.asarray(x).tolist())
    if isinstance(x, np.bool_):
        return bool(x)
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.floating):
        x = float(x)
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


class _Steps:
    """The run's progress lines, each with the time since the start, and each step's time.

    The steps are numbered in the order of `names`. `step` starts the next step on the
    calling thread (and ends the one before); `background` runs steps in turn on a
    second thread, beside them: a step there needs no result of the steps it runs beside,
    and draws no figure (matplotlib is not thread-safe; its caller draws them). The two
    threads share the machine's cores, so overlapping steps' times overlap too; on a
    machine of one core they only interleave."""

    def __init__(self, progress: Callable[[str], None] | None, names: Sequence[str]):
        self.progress, self.names = progress, tuple(names)
        self.start = self.t = time.perf_counter()
        self.name = None
        self._seconds: dict = {}
        self._lock = threading.Lock()

    @property
    def total(self) -> int:
        return len(self.names)

    @property
    def timing(self) -> dict:
        """Each finished step's seconds, in the steps' order."""
        return {n: self._seconds[n] for n in self.names if n in self._seconds}

    def say(self, msg: str):
        if self.progress:
            with self._lock:  # whole lines from either thread
                self.progress(f"[{time.perf_counter() - self.start:6.1f} s] {msg}")

    def _begin(self, name: str) -> float:
        if name not in self.names:
            raise ValueError(f"step {name!r} is not one of the run's steps {list(self.names)}")
        self.say(f"step {self.names.index(name) + 1}/{self.total}: {name}")
        return time.perf_counter()

    def step(self, name: str):
        self.finish()
        self.t, self.name = self._begin(name), name

    def finish(self):
        """End the calling thread's step."""
        if self.name is not None:
            self._seconds[self.name] = time.perf_counter() - self.t
            self.name = None

    def background(self, *steps: tuple[str, Callable]) -> _Background:
        """Run `steps` ((name, function) pairs) in turn on a second thread."""
        return _Background(self, steps)

    def seconds(self) -> float:
        return time.perf_counter() - self.start


class _Background:
    """Steps on a second thread (`_Steps.background`). `result()` waits for them and
    returns their values in order, or raises the first step's error; `value(i)` waits
    for step `i` only. The thread is a daemon: a run interrupted on the main thread
    (Ctrl-C) does not wait for it."""

    def __init__(self, run: _Steps, steps):
        self._values: list = []
        self._error: BaseException | None = None
        self._done = threading.Condition()
        self._thread = threading.Thread(target=self._work, args=(run, steps), daemon=True,
                                        name="jaxdea-reproduce-" + "+".join(n for n, _ in steps))
        self._thread.start()

    def _work(self, run: _Steps, steps):
        try:
            for name, fn in steps:
                t = run._begin(name)
                value = fn()
                run._seconds[name] = time.perf_counter() - t
                with self._done:
                    self._values.append(value)
                    self._done.notify_all()
        except BaseException as e:  # handed to the main thread by result() and value()
            with self._done:
                self._error = e
                self._done.notify_all()

    def result(self) -> list:
        self._thread.join()
        if self._error is not None:
            raise self._error
        return self._values

    def value(self, i: int):
        """Step `i`'s value, as soon as that step is done (the later ones may still run)."""
        with self._done:
            self._done.wait_for(lambda: len(self._values) > i or self._error is not None)
            if len(self._values) > i:
                return self._values[i]
            raise self._error
