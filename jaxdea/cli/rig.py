"""`jaxdea rig`."""

from __future__ import annotations

import argparse
import time

from .._errors import JaxdeaError
from ._args import _percent, _progress, add_output, add_seed


def register(sub) -> None:
    p = sub.add_parser(
        "rig",
        help="run the paper's campaigns on the virtual rig: records (CSV), figures (PNG), manifest (JSON)",
        description="Run the campaigns of the paper on the virtual rig (1 kHz, zero-order hold, amplifier, "
        "sensor noise, blocked syringe, breakdown guard): theta1 = slow pressure ramp at u = 0; theta2 = "
        "blocked syringe at the 1.85 cm pre-stretch with 4 kV and 5 kV steps of 20 ms rise; validation = "
        "the Table 2 conditions; design FILE = a campaign file of 'jaxdea design'. Writes one record and one PNG "
        "per experiment and manifest.json (true parameters, seeds, conditions, C and R_s ranges).",
        epilog="examples:\n  jaxdea rig all --out rig-data --seed 0\n"
        "  jaxdea rig theta2 --out tube-b --spread 10% --seed 3\n"
        "  jaxdea rig validation --out mine --tube tube.json --no-noise\n"
        "  jaxdea rig design D/campaign.json --out designed --seed 1",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("campaign", choices=["theta1", "theta2", "validation", "all", "design"],
                   help="theta1: the slow pressure ramp; theta2: the voltage steps; validation: Table 2's runs; all; "
                        "design: the campaign file FILE")
    p.add_argument("file", nargs="?", metavar="FILE", help="with 'design': the campaign file (jaxdea design)")
    add_output(p, "DIR", "folder for the records (created if missing)")
    add_seed(p, "the sensor noise (and of --spread)")
    p.add_argument("--params", "--tube", dest="tube", metavar="FILE",
                   help="the true tube's parameter file (JSON, SPEC §7); default Table 1")
    p.add_argument("--spread", type=_percent, default=0.0,
                   help="draw every true parameter within ± this fraction from --seed (e.g. 10%%)")
    p.add_argument("--no-noise", action="store_true", help="ideal sensors")
    p.add_argument("--quick", action="store_true", help="short runs (for a first look)")
    p.set_defaults(func=run)


def run(args) -> int:
    import jax

    from .._campaigns import (
        CAMPAIGNS,
        check_outputs,
        conditions,
        perturbed_tube,
        run_campaigns,
        write_campaigns,
    )
    from .._model import Tube
    from .._params import TubeParams, load_params
    from .._rig import VirtualRig

    designed = None
    if args.campaign == "design":
        from .._design import read_campaign

        if not args.file:
            raise JaxdeaError("'jaxdea rig design' needs the campaign file: jaxdea rig design D/campaign.json "
                              "--out DIR")
        designed = read_campaign(args.file)
        conds = [e.condition() for e in designed]
    elif args.file:
        raise JaxdeaError(f"a campaign file ({args.file}) goes with 'jaxdea rig design', not with {args.campaign}")
    campaigns = CAMPAIGNS if args.campaign == "all" else (args.campaign,)
    if designed is None:
        conds = [c for name in campaigns for c in conditions(name, quick=args.quick)]
    check_outputs(args.out, conds, overwrite=args.force)
    base = Tube(load_params(args.tube) if args.tube else TubeParams())
    source = args.tube or "Table 1"
    if args.spread > 0:
        base = perturbed_tube(jax.random.key(args.seed + 1_000_003), args.spread, base)
        source += f", every parameter drawn within ±{args.spread * 100:g} % (seed {args.seed})"
    rig = VirtualRig(tube=base)
    if args.no_noise:
        rig = rig.noiseless()
    _progress(f"rig campaigns {', '.join(campaigns)} on the tube of {source}; seed {args.seed}")
    t0 = time.perf_counter()
    if designed is None:
        results = run_campaigns(rig, campaigns, args.seed, quick=args.quick, tube_name=source, progress=_progress)
    else:
        from .._design import run_design_on_rig

        results = run_design_on_rig(rig, designed, args.seed, tube_name=source, progress=_progress)
    manifest = write_campaigns(args.out, results, rig, seed=args.seed, tube_source=source, spread=args.spread,
                               overwrite=args.force)
    for r in results:
        s = r.summary
        line = (f"{r.condition.name}: R {s['radius_cm'][0]:.4f}-{s['radius_cm'][1]:.4f} cm, "
                f"P {s['pressure_mmHg'][0]:.2f}-{s['pressure_mmHg'][1]:.2f} mmHg")
        if not r.condition.campaign.startswith("theta1"):
            line += (f", C {s['C_nF'][0]:.2f}-{s['C_nF'][1]:.2f} nF, "
                     f"R_s {s['Rs_kOhm'][0]:.1f}-{s['Rs_kOhm'][1]:.1f} kOhm")
        if s["breakdown_trips"]:
            line += f", BREAKDOWN GUARD at {s['breakdown_time_s']:.4g} s"
        print(line)
    print(f"wrote {len(results)} records, figures and {manifest} in {time.perf_counter() - t0:.1f} s")
    return 0
