"""The `jaxdea` command line. Every value takes a unit (`107.4mmHg`, `5kV`, `1.95cm`,
`20ms`, `10s`, `1kHz`); every `--out` refuses to overwrite unless `--force`."""

from __future__ import annotations

import argparse
import os
import sys
import time

from .._cache import enable_compilation_cache
from .._errors import JaxdeaError
from . import control, design, heartbeat, identify, reproduce, rig, simulate, statics, sweep, tune
from ._args import _STARTED, _stderr_line

EPILOG_MAIN = """\
examples:
  jaxdea reproduce --quick --out first-look
  jaxdea simulate --pressure 107.4mmHg --voltage 5kV --rise 20ms --duration 10s --out run.csv
  jaxdea simulate --inputs run.csv --params tube.json --out replay.csv
  jaxdea statics --pressure 107.4mmHg
  jaxdea rig all --out rig-data --seed 0
  jaxdea control --controller idapbc --target 1.95cm --prestretch 1.85cm --rise 0.3s --out run.csv
  jaxdea heartbeat --rate 75bpm --voltage 4.5kV --lead 30ms --optimize --out heart
  jaxdea design --params K1,C3 --budget 140s --out D

Run 'jaxdea COMMAND --help' for the options of one command.
Compiled programs are kept in ~/.cache/jaxdea/jax, so a repeated command starts at once
(JAXDEA_COMPILATION_CACHE=DIR moves the folder, JAXDEA_COMPILATION_CACHE=0 turns it off).
"""


class _Parser(argparse.ArgumentParser):
    """argparse, with an error in one line (the value, what is allowed, where the help is)
    instead of the usage block."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see '{self.prog} --help')\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="jaxdea",
        description="Differentiable simulator, identifier and controller-design bench for the DEA tube.",
        epilog=EPILOG_MAIN,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    from .. import __version__

    parser.add_argument("--version", action="version", version=f"jaxdea {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for command in (reproduce, simulate, statics, rig, control, heartbeat, identify, tune, sweep, design):
        command.register(sub)
    for choice in sub._choices_actions:  # every command's --help opens with what it does
        sp = sub.choices[choice.dest]
        sp.description = sp.description or choice.help[:1].upper() + choice.help[1:] + "."
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    enable_compilation_cache()
    _STARTED[0] = time.perf_counter()
    default_hook = sys.unraisablehook

    def redeliver_interrupt(unraisable):
        # a Ctrl-C that arrives while a library callback runs (JAX's garbage-collection
        # hook) is swallowed there and printed; deliver it again to the command instead
        if unraisable.exc_type is not None and issubclass(unraisable.exc_type, KeyboardInterrupt):
            import _thread
            import threading

            threading.Timer(0.01, _thread.interrupt_main).start()  # once this hook has returned
            return
        default_hook(unraisable)

    sys.unraisablehook = redeliver_interrupt
    try:
        return args.func(args)
    except JaxdeaError as e:  # the user's input; any other exception is a bug, with its traceback
        _stderr_line(f"jaxdea {args.command}: error: {e}")
        return 2
    except OSError as e:  # permission, missing folder, is-a-directory, disk full...
        where = f": {e.filename}" if e.filename else ""
        _stderr_line(f"jaxdea {args.command}: error: {e.strerror or e}{where}")
        return 2
    except KeyboardInterrupt:
        _stderr_line(f"jaxdea {args.command}: interrupted (no file was left half-written)")
        if argv is None:
            # the program itself: leave at once, without waiting for (or tearing down under)
            # the compilations that the interrupt left running in XLA's threads
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(130)
        return 130
    finally:
        sys.unraisablehook = default_hook


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
