import jaxdea

MMHG = jaxdea.units.MMHG
P_PRESTRETCH = 107.4 * MMHG
TUBE = jaxdea.Tube()


def required_tool_missing(what: str, why: str):
    """Skip a test whose tool is not installed, saying why; under CI
    (`JAXDEA_REQUIRE_TOOLS=1`, set by `.ci/run`) fail instead, so CI never skips it."""
    import os

    import pytest

    if os.environ.get("JAXDEA_REQUIRE_TOOLS") == "1":
        pytest.fail(f"{what} is required under CI: {why}")
    pytest.skip(f"{what} is not available: {why}")


def artifact_dir():
    """Where tests save what a person should look at (screenshots): `JAXDEA_TEST_ARTIFACTS`,
    or `test-artifacts/` at the repository root."""
    import os
    from pathlib import Path

    d = Path(os.environ.get("JAXDEA_TEST_ARTIFACTS", Path(__file__).resolve().parents[1] / "test-artifacts"))
    d.mkdir(parents=True, exist_ok=True)
    return d


def interrupted(args, started: str, delay: float, cwd=None):
    """Run `jaxdea args` in a child process, press Ctrl-C `delay` s after its progress
    printed `started`, and return the child's stderr after checking that it left with
    one line and exit 130."""
    import os
    import signal
    import subprocess
    import sys
    import time

    import jax

    # a test worker may ignore SIGINT, and a child inherits that (Python then leaves
    # Ctrl-C ignored): the child restores Python's own handler first, as in a terminal
    launch = ("import runpy, signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
              "sys.argv = ['jaxdea'] + sys.argv[1:]; runpy.run_module('jaxdea', run_name='__main__')")
    env = dict(os.environ, JAXDEA_COMPILATION_CACHE=jax.config.jax_compilation_cache_dir or "0",
               PYTHONIOENCODING="utf-8")
    proc = subprocess.Popen([sys.executable, "-c", launch, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, encoding="utf-8", cwd=cwd, env=env)
    deadline = time.time() + 300
    while time.time() < deadline and started not in (line := proc.stderr.readline()):
        assert line, "the command ended before it reached the point to interrupt"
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
    lines = [ln for ln in err.strip().splitlines() if not ln.startswith("[jaxdea")]  # progress aside
    assert "Traceback" not in err and len(lines) == 1 and "interrupted" in lines[0], err
    return err


class compile_count:
    """`with compile_count() as n:` counts the programs XLA compiles in the block (`n.value`),
    from `jax.monitoring`'s backend-compile events."""

    def __enter__(self):
        from jax import monitoring

        self.value = 0

        def listen(event, _duration, **_kw):
            if event.endswith("backend_compile_duration"):
                self.value += 1

        self._listen = listen
        monitoring.register_event_duration_secs_listener(listen)
        return self

    def __exit__(self, *exc):
        from jax import monitoring

        monitoring.unregister_event_duration_listener(self._listen)
        return False
