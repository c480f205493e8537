"""JAX's persistent compilation cache, switched on for the `jaxdea` command line.

Most of a short `jaxdea` command's time is compilation: the simulations, fits and
sweeps are large programs (a Rosenbrock step differentiated in every parameter,
inside a loop over a record). JAX can keep compiled programs on disk and load them in
a later process whose program is the same (the key is the program itself, with the
versions of jax, jaxlib and XLA's flags), so a second run of a command — another
record of the same length, another seed — starts at once.

`enable_compilation_cache()` turns it on for this process, with these rules:

- not when `JAXDEA_COMPILATION_CACHE=0` (the opt-out);
- not when a cache folder is already configured (`jax_compilation_cache_dir`: the
  user's choice wins);
- the folder is `JAXDEA_COMPILATION_CACHE` when set to a path, else
  `$XDG_CACHE_HOME/jaxdea/jax` (`~/.cache/jaxdea/jax`);
- only programs that took at least a second to compile are written.

The cache only ever saves time: an entry is used only for an identical program.
Delete the folder to reclaim its space.
"""

from __future__ import annotations

import os
import warnings

ENV = "JAXDEA_COMPILATION_CACHE"


def default_dir() -> str:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "jaxdea", "jax")


def enable_compilation_cache(path: str | None = None) -> str | None:
    """Keep compiled programs in `path` (default: see the module's rules) for later
    processes; returns the folder in use, or None when the cache stays off."""
    import jax

    setting = os.environ.get(ENV, "").strip()
    if setting == "0":
        return None
    configured = jax.config.jax_compilation_cache_dir
    if configured:
        return configured
    path = path or setting or default_dir()
    try:
        os.makedirs(path, exist_ok=True)
    except OSError as e:
        warnings.warn(f"jaxdea: compilation cache {path!r} could not be created ({e}); compiling afresh "
                      f"(set {ENV} to another folder, or to 0)", RuntimeWarning, stacklevel=2)
        return None
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    return path
