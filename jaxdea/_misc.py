"""Small helpers shared by the modules."""

import contextlib
import os
import tempfile

import jax

from ._errors import OutputError, OverwriteError, RecordError


def is_traced(tree) -> bool:
    """True when any leaf of `tree` is a JAX tracer (under jit, vmap, grad)."""
    return any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(tree))


def strong_types(tree):
    """`tree` with every array's weak type made strong, its dtype kept. A compiled
    program is keyed on its arguments' weak types too: a problem assembled from Python
    scalars on one path and from arrays on another would otherwise compile twice."""
    import jax.numpy as jnp

    return jax.tree_util.tree_map(lambda a: jnp.asarray(a, a.dtype) if isinstance(a, jax.Array) else a, tree)


def batch_mode() -> str:
    """How the members of a batch run on this backend: `"map"` on the CPU (each member
    its own loop, one after the other on each device: adaptive members do not wait for
    the slowest, XLA:CPU gains nothing from running them in lock-step, and a program
    that maps compiles the member once, where a vmap makes every `lax.cond` of the
    member a select of both branches), `"vmap"` on accelerators (lock-step across the
    batch, which is what a GPU wants)."""
    return "map" if jax.default_backend() == "cpu" else "vmap"


def map_batch(member, batch):
    """`member(b)` for every `b` along the leading axis of `batch` (a pytree), stacked:
    `lax.map` or `vmap` as `batch_mode` says."""
    if batch_mode() == "map":
        return jax.lax.map(member, batch)
    return jax.vmap(member)(batch)


def check_overwrite(path: str, overwrite: bool) -> None:
    """Refuse to replace an existing file unless `overwrite`."""
    if not overwrite and os.path.exists(path):
        raise OverwriteError(f"{path} exists; refusing to overwrite it (use --force / overwrite=True)")


def _temporary_beside(path: str) -> str:
    """A fresh name in `path`'s folder, with its extension (for writers that read it)."""
    folder, name = os.path.split(os.path.abspath(path))
    stem, ext = os.path.splitext(name)
    fd, tmp = tempfile.mkstemp(prefix=f".{stem}.", suffix=f".partial{ext}", dir=folder)
    os.close(fd)
    return tmp


def write_atomically(path: str, write, *, overwrite: bool = False) -> None:
    """Call `write(tmp)` to write a temporary file beside `path`, then give it `path`'s
    name in one step: a reader never sees a half-written file, and a failure or an
    interrupt leaves no file behind. Without `overwrite` an existing file is refused, also
    one that appeared while `write` ran."""
    if os.path.isdir(path):
        raise OutputError(f"{path} is a folder; give a file name")
    check_overwrite(path, overwrite)
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise OutputError(f"{path}: folder {folder} does not exist")
    tmp = _temporary_beside(path)
    try:
        write(tmp)
        if overwrite:
            os.replace(tmp, path)
        else:
            try:
                os.link(tmp, path)  # fails if path exists
            except FileExistsError:
                raise OverwriteError(f"{path} appeared while it was being written; refusing to overwrite it "
                                     "(use --force / overwrite=True)") from None
            except OSError:  # a file system without hard links
                check_overwrite(path, overwrite)
                os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def write_text(path: str, text: str, *, overwrite: bool = False) -> None:
    """Write a text file atomically (`write_atomically`), refusing to replace an existing
    one unless `overwrite`."""

    def write(tmp):
        with open(tmp, "w", encoding="utf-8") as f:
            f.write(text)

    write_atomically(path, write, overwrite=overwrite)


def save_figure(fig, path: str, *, overwrite: bool = False, dpi: int = 120) -> None:
    """Save a Matplotlib figure atomically (`write_atomically`) and close it."""
    import matplotlib.pyplot as plt

    try:
        write_atomically(path, lambda tmp: fig.savefig(tmp, dpi=dpi), overwrite=overwrite)
    finally:
        plt.close(fig)


def check_output_folder(out_dir: str) -> None:
    """Check, before any work, that `out_dir` can hold a run's outputs: a writable folder,
    or a name whose parent folder exists (it is then created)."""
    if os.path.exists(out_dir) and not os.path.isdir(out_dir):
        raise OutputError(f"--out {out_dir} is a file; give a folder (it is created if missing)")
    parent = os.path.dirname(os.path.abspath(out_dir))
    if not os.path.isdir(out_dir) and not os.path.isdir(parent):
        raise OutputError(f"--out {out_dir}: folder {parent} does not exist")
    _check_writable(out_dir if os.path.isdir(out_dir) else parent, f"--out {out_dir}")


def check_outputs(paths, *, overwrite: bool = False) -> None:
    """Check, before any work, that a command can write every file in `paths`: no two
    the same, none a folder, each folder existing and writable, none existing unless
    `overwrite`. Raises `OutputError` (or `OverwriteError`) naming the path."""
    seen = {}
    for p in paths:
        key = os.path.normcase(os.path.abspath(p))
        if key in seen:
            raise OutputError(f"{p}: two outputs of this run would have the same name ({seen[key]!r} and {p!r}); "
                              "rename one of the inputs")
        seen[key] = p
        if os.path.isdir(p):
            raise OutputError(f"{p} is a folder; give a file name")
        folder = os.path.dirname(os.path.abspath(p))
        if not os.path.isdir(folder):
            raise OutputError(f"{p}: folder {folder} does not exist")
        _check_writable(folder, p)
        check_overwrite(p, overwrite)


def _check_writable(folder: str, what: str) -> None:
    if not os.access(folder, os.W_OK | os.X_OK):
        raise OutputError(f"{what}: folder {folder} is not writable")


# a run in progress, or one that failed or was interrupted, leaves this file in its output
# folder; a later run of the same command replaces such a folder's outputs without --force
INCOMPLETE = ".jaxdea-incomplete"


def is_incomplete(folder: str) -> bool:
    """Whether `folder` holds the outputs of a run that did not finish."""
    return os.path.exists(os.path.join(folder, INCOMPLETE))


def mark_incomplete(folder: str, command: str) -> None:
    """Mark `folder` as being written by `command` (until `mark_complete`)."""
    write_text(os.path.join(folder, INCOMPLETE), f"a {command} run that has not finished wrote this folder; "
               "rerunning it replaces its outputs\n", overwrite=True)


def mark_complete(folder: str) -> None:
    """Remove `mark_incomplete`'s mark: the run finished."""
    os.remove(os.path.join(folder, INCOMPLETE))


@contextlib.contextmanager
def all_or_nothing(paths):
    """A block that writes the files `paths`: if it fails or is interrupted, the ones it
    created are removed again (files that existed before it are left as they are), so
    that the same command reruns without `--force`."""
    before = {p for p in paths if os.path.exists(p)}
    try:
        yield
    except BaseException:
        for p in paths:
            if p not in before and os.path.isfile(p):
                os.remove(p)
        raise


def read_bytes(path: str, what: str = "record") -> bytes:
    """The bytes of the input file `path`; a missing, unreadable or folder path is a
    `RecordError` naming it."""
    try:
        with open(path, "rb") as f:
            return f.read()
    except FileNotFoundError:
        raise RecordError(f"{path}: no such {what}") from None
    except IsADirectoryError:
        raise RecordError(f"{path}: is a folder, not a {what}") from None
    except PermissionError:
        raise RecordError(f"{path}: not readable (permission denied)") from None
