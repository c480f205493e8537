import os
import random
import tempfile

import jax
import pytest

import jaxdea  # noqa: F401  (turns on float64)

jax.config.update("jax_numpy_rank_promotion", "raise")
# one compilation cache for all pytest-xdist workers of a run (and later runs): the same
# jitted simulations compile in several test files; the key is the compiled program itself,
# so a changed function never hits an old entry
jax.config.update("jax_compilation_cache_dir",
                  os.environ.get("JAXDEA_TEST_CACHE", os.path.join(tempfile.gettempdir(), "jaxdea-test-jax-cache")))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


@pytest.fixture
def getkey():
    """A JAX key factory whose seed is printed, so a random failure can be reproduced."""
    seed = random.randint(0, 2**31 - 1)
    print(f"getkey seed: {seed}")
    key = [jax.random.PRNGKey(seed)]

    def _get():
        key[0], sub = jax.random.split(key[0])
        return sub

    return _get


# the files that take longest, longest first (the rest follow in their own order)
LONGEST_FIRST = ("test_reproduce.py", "test_design.py", "test_deploy.py", "test_notebook.py", "test_cli.py",
                 "test_simulate.py", "test_kernels.py", "test_control.py", "test_identify.py", "test_heart.py",
                 "test_foreign_records.py", "test_integrate.py", "test_disturbance.py", "test_rig.py")


def pytest_collection_modifyitems(config, items):
    """Longest file first (`--dist loadfile`, with xdist's reordering by test count
    switched off in pyproject.toml): the end-to-end `reproduce --quick` run starts at once
    on one worker while the others take the rest, longest first, so that no long file
    starts late and finishes alone."""
    def rank(item):
        name = item.nodeid.split("::")[0].rsplit("/", 1)[-1]
        return LONGEST_FIRST.index(name) if name in LONGEST_FIRST else len(LONGEST_FIRST)

    items.sort(key=rank)
