"""Small helpers shared by the modules."""

import os

import jax

from ._errors import OverwriteError


def is_traced(tree) -> bool:
    """True when any leaf of `tree` is a JAX tracer (under jit, vmap, grad)."""
    return any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(tree))


def check_overwrite(path: str, overwrite: bool) -> None:
    """Refuse to replace an existing file unless `overwrite`."""
    if not overwrite and os.path.exists(path):
        raise OverwriteError(f"{path} exists; refusing to overwrite it (use --force / overwrite=True)")


def write_text(path: str, text: str, *, overwrite: bool = False) -> None:
    """Write a file, refusing to replace an existing one unless `overwrite` (the exclusive
    open also refuses a file that appeared after the check)."""
    check_overwrite(path, overwrite)
    with open(path, "w" if overwrite else "x") as f:
        f.write(text)
