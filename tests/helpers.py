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
