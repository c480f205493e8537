"""`jaxdea statics`."""

from __future__ import annotations

import argparse

from .. import units
from ._args import _progress, _quantity


def register(sub) -> None:
    p = sub.add_parser(
        "statics",
        help="equilibrium radius and the pull-in point at a pressure",
        epilog="example:\n  jaxdea statics --pressure 107.4mmHg --voltage 4kV",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--pressure", type=_quantity("pressure"), default=units.parse("107.4mmHg"),
                   help="transmural pressure (default 107.4mmHg)")
    p.add_argument("--voltage", type=_quantity("voltage"), default=0.0, help="held voltage (default 0kV)")
    p.add_argument("--params", metavar="FILE", help="parameter file (JSON, SPEC §7); default Table 1")
    p.set_defaults(func=run)


def run(args) -> int:
    from .._model import Tube
    from .._params import TubeParams, load_params
    from .._statics import equilibrium, pull_in

    tube = Tube(load_params(args.params) if args.params is not None else TubeParams())
    _progress(f"equilibrium at {units.format(args.pressure, 'pressure')}, {units.format(args.voltage, 'voltage')}")
    x = equilibrium(tube, args.pressure, args.voltage)
    R = float(x[0] + tube.geometry.r0)
    print(f"equilibrium at P={units.format(args.pressure, 'pressure')}, u={units.format(args.voltage, 'voltage')}: "
          f"R = {units.format(R, 'length', 'cm')}, C = {float(tube.capacitance(x[0])) * 1e9:.4g} nF")
    _progress("pull-in voltage (the largest voltage with an equilibrium)")
    pi = pull_in(tube, args.pressure)
    print(f"pull-in at P={units.format(args.pressure, 'pressure')}: u = {units.format(pi.voltage, 'voltage')}, "
          f"R = {units.format(pi.radius, 'length', 'cm')}")
    return 0
