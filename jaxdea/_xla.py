"""XLA:CPU's small-while-loop option and its host device count, set when jaxdea is imported.

XLA:CPU runs each fused operation of a loop body as a separate task unless it compiles
the whole loop as one kernel, which it does only for loops whose cost analysis reads
fewer bytes than `xla_cpu_small_while_loop_byte_threshold` (default 1024) and which
contain no custom call. A Rosenbrock step on the tube is a few hundred small fused
operations, so with the default every step pays for hundreds of dispatches. jaxdea's
time loops contain no custom call (their linear algebra is `jaxdea._linalg`), and with
the threshold raised each of them is compiled as one kernel.

The option is an XLA flag, read once when JAX starts its CPU backend. jaxdea therefore
adds it to the `XLA_FLAGS` environment variable at import, with these rules:

- not when the environment variable `JAXDEA_XLA_SMALL_LOOPS` is `0` (the opt-out);
- not when `XLA_FLAGS` already names the option (the user's value wins);
- not with jaxlib 0.12 or newer, whose XLA:CPU compiles such loops without it;
- a warning when JAX's backend was started before jaxdea was imported (the flag can no
  longer take effect: import jaxdea first, or set `XLA_FLAGS` yourself).

JAX's CPU backend has one device unless told otherwise, and a program runs on one device
at a time, so a batch of closed loops would use one core of a multi-core machine.
jaxdea's batches (`jaxdea._tuning._sweeps._sharded_vmap`) split their members over the
devices, so jaxdea also gives the CPU backend one device per core available to the
process (`jax_num_cpu_devices`), with these rules:

- `JAXDEA_CPU_DEVICES=N` asks for N devices, `=1` keeps JAX's single device, `auto`
  (the default) is one per core;
- not when the user chose a count (`JAX_NUM_CPU_DEVICES`, `jax_num_cpu_devices`, or
  `--xla_force_host_platform_device_count` in `XLA_FLAGS`);
- not when JAX's backend was started before jaxdea was imported.

Programs that are not batches run on the first device as before.
"""

from __future__ import annotations

import os
import warnings

OPTION = "xla_cpu_small_while_loop_byte_threshold"
THRESHOLD = 1_000_000_000
OPT_OUT = "JAXDEA_XLA_SMALL_LOOPS"
DEVICES_ENV = "JAXDEA_CPU_DEVICES"


def _jaxlib_needs_option() -> bool:
    import jaxlib

    try:
        major, minor = (int(p) for p in jaxlib.__version__.split(".")[:2])
    except ValueError:  # an unusual version string: apply the option, it is harmless
        return True
    return (major, minor) < (0, 12)


def _backend_started() -> bool:
    try:
        from jax._src import xla_bridge
    except ImportError:  # pragma: no cover
        return False
    return bool(getattr(xla_bridge, "_backends", None))


def with_option(flags: str) -> str:
    """`flags` (an `XLA_FLAGS` string) with the small-loop threshold added: into an
    existing `--xla_backend_extra_options=...` list, or as a new flag."""
    entry = f"{OPTION}={THRESHOLD}"
    parts = flags.split()
    for i, part in enumerate(parts):
        if part.startswith("--xla_backend_extra_options="):
            value = part.split("=", 1)[1]
            parts[i] = f"--xla_backend_extra_options={value + ',' if value else ''}{entry}"
            return " ".join(parts)
    return " ".join(parts + [f"--xla_backend_extra_options={entry}"])


def apply() -> str:
    """Set the option if the rules above allow it; returns what was done: `"set"`,
    `"user"` (already in `XLA_FLAGS`), `"opted-out"`, `"not-needed"` or `"too-late"`."""
    if os.environ.get(OPT_OUT, "1").strip() == "0":
        return "opted-out"
    flags = os.environ.get("XLA_FLAGS", "")
    if OPTION in flags:
        return "user"
    if not _jaxlib_needs_option():
        return "not-needed"
    if _backend_started():
        warnings.warn(
            "jaxdea: JAX's CPU backend was started before jaxdea was imported, so XLA:CPU's "
            f"{OPTION} could not be raised and jaxdea's time loops run several times slower. "
            "Import jaxdea before creating any JAX array, or set "
            f"XLA_FLAGS='--xla_backend_extra_options={OPTION}={THRESHOLD}' yourself "
            f"({OPT_OUT}=0 silences this).", RuntimeWarning, stacklevel=3)
        return "too-late"
    os.environ["XLA_FLAGS"] = with_option(flags)
    return "set"


def cores() -> int:
    """The CPU cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # not Linux
        return os.cpu_count() or 1


def requested_devices(value: str | None) -> int:
    """The host device count `JAXDEA_CPU_DEVICES` asks for: `auto` (or unset) is one per core."""
    value = (value or "auto").strip().lower()
    if value == "auto":
        return cores()
    try:
        count = int(value)
    except ValueError:
        count = 0
    if count < 1:
        raise ValueError(f"{DEVICES_ENV}={value!r}: expected 'auto' or a whole number of CPU devices >= 1")
    return count


def apply_devices() -> str:
    """Give JAX's CPU backend the devices `JAXDEA_CPU_DEVICES` asks for (one per core by
    default) if the rules above allow it; returns what was done: `"set"`, `"user"` (the
    user chose a count), `"single"` (one device asked for, or one core) or `"too-late"`."""
    import jax

    count = requested_devices(os.environ.get(DEVICES_ENV))
    if "xla_force_host_platform_device_count" in os.environ.get("XLA_FLAGS", "") or \
            jax.config.jax_num_cpu_devices >= 0:
        return "user"
    if count == 1:
        return "single"
    if _backend_started():
        return "too-late"
    jax.config.update("jax_num_cpu_devices", count)
    return "set"


def loops_outside_kernels(hlo_text: str) -> tuple[int, int]:
    """`(loops, not_kernels)` of an optimised HLO module's text (`compiled.as_text()`):
    how many while loops it has, and how many of them XLA:CPU did not compile into a
    single kernel (those not inside a computation marked `xla_cpu_small_call`)."""
    import re

    calls: dict[str, set[str]] = {}
    loops: list[str] = []
    kernels: set[str] = set()
    current = None
    for line in hlo_text.splitlines():
        if line and not line[0].isspace() and line.rstrip().endswith("{"):
            head = line.split()[1] if line.startswith("ENTRY") else line.split()[0]
            current = head.lstrip("%")
            calls.setdefault(current, set())
            continue
        if current is None:
            continue
        refs = re.findall(r"(?:body|condition|to_apply|calls|true_computation|false_computation)=%([\w.\-]+)", line)
        for group in re.findall(r"branch_computations=\{([^}]*)\}", line):
            refs += [g.strip().lstrip("%") for g in group.split(",")]
        calls[current].update(refs)
        if re.search(r"\swhile\(", line):
            loops.append(current)
        if 'xla_cpu_small_call="true"' in line:
            kernels.update(re.findall(r"to_apply=%([\w.\-]+)", line))
    inside, todo = set(), list(kernels)
    while todo:
        name = todo.pop()
        if name not in inside:
            inside.add(name)
            todo.extend(calls.get(name, ()))
    return len(loops), sum(1 for comp in loops if comp not in inside)
