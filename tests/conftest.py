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


def pytest_collection_modifyitems(config, items):
    """Longest file first: with `--dist loadfile` the end-to-end `reproduce --quick` run
    (a few minutes) then starts at once on one worker while the other takes the rest,
    instead of starting late and finishing alone."""
    items.sort(key=lambda item: 0 if item.nodeid.startswith("tests/test_reproduce.py") else 1)
