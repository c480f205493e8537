"""`jaxdea design`."""

from __future__ import annotations

import argparse
import os

from .. import units
from .._misc import check_output_folder, check_outputs
from ._args import _number, _percent, _positive, _progress, _write_json, add_output, add_seed


def register(sub) -> None:
    p = sub.add_parser(
        "design",
        help="design the campaign that determines chosen parameters (Fisher information, by gradient): "
             "campaign file, predicted errors beside the paper's campaigns, figure",
        description="Design the rig campaign whose records determine the chosen parameters best: the paper's "
        "two Theta2 steps stay (creep and electrical parameters), the rest of the budget goes to a pressure curve "
        "at u = 0 and a pressure curve with a voltage curve, whose knots are moved by gradient on the Fisher "
        "information of the identification's joint fit, within the limit point's, the pull-in's and the "
        "breakdown field's margins. Writes OUT/campaign.json (run it with 'jaxdea rig design OUT/campaign.json'), "
        "OUT/design.json (the predicted relative standard error of every parameter, beside those of the paper's "
        "campaigns and with an axial-force sensor added; the information per experiment) and OUT/design.png.",
        epilog="examples:\n  jaxdea design --params K1,C3 --budget 140s --out D\n"
               "  jaxdea rig design D/campaign.json --out D/records --seed 1\n"
               "  jaxdea design --params C3 --criterion D --starts 1 --steps 20 --out quick-design\n"
               "  jaxdea design --params K1,C3 --prior 10% --start D/campaign.json --starts 1 --steps 0 --out bayes",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--params", default="K1,C3", type=lambda s: [x.strip() for x in s.split(",") if x.strip()],
                   help="the target parameters, comma-separated physical names (default K1,C3)")
    p.add_argument("--budget", type=_positive("time"), default=units.parse("140s"),
                   help="total duration of the campaign (default 140s, the paper's Theta1 + Theta2)")
    p.add_argument("--criterion", choices=["A", "D", "E"], default="A",
                   help="A: sum of the targets' relative variances (default); D: their covariance's log "
                        "determinant; E: its largest eigenvalue")
    p.add_argument("--starts", type=_number(minimum=1, integer=True), default=3, help="starts (default 3)")
    p.add_argument("--steps", type=_number(minimum=0, integer=True), default=100,
                   help="Adam steps per start, which explore (default 100)")
    p.add_argument("--polish", type=_number(minimum=0, integer=True), default=100,
                   help="L-BFGS iterations after them, at most, which converge (default 100; 0: none)")
    p.add_argument("--max-field", type=_positive("field"), default=units.parse("72V/um"),
                   help="peak electric field (default 72V/um, 0.9x the film's 80V/um)")
    p.add_argument("--threshold", type=_percent, default=0.1,
                   help="a parameter is determined when its relative standard error is below this (default 10%%)")
    p.add_argument("--axial-noise", type=_positive("force"), default=units.parse("1mN"),
                   help="noise of the axial-force sensor whose effect is predicted beside (default 1mN)")
    p.add_argument("--prior", type=_percent, metavar="SPREAD",
                   help="a Bayesian design: average the criterion over tubes whose every parameter is drawn "
                        "uniformly within +-SPREAD of the nominal tube's (e.g. 10%%), drawn from --seed; the limits "
                        "hold for every one of them")
    p.add_argument("--prior-samples", type=_number(minimum=1, integer=True), default=4,
                   help="tubes drawn for --prior (default 4)")
    p.add_argument("--start", metavar="FILE",
                   help="start from this campaign file (e.g. a design at the nominal tube, to go on with --prior) "
                        "instead of the layout of --budget")
    p.add_argument("--tube", metavar="FILE", help="the nominal tube's parameter file (JSON); default Table 1")
    add_output(p, "DIR", "folder for campaign.json, design.json and design.png (created if missing)")
    add_seed(p, "the perturbed starts and the prior's tubes")
    p.set_defaults(func=run)


def run(args) -> int:
    import jax
    import numpy as np

    from .._campaigns import perturbed_tube
    from .._design import (
        DesignLimits,
        Sensors,
        design_campaign,
        design_layout,
        fisher_information,
        paper_campaign,
        read_campaign,
        total_duration,
        write_campaign,
    )
    from .._errors import ParameterError
    from .._model import Tube
    from .._params import load_params
    from .._plot import plot_design
    from .._rig import VirtualRig

    paths = [os.path.join(args.out, n) for n in ("campaign.json", "design.json", "design.png")]
    check_output_folder(args.out)
    if os.path.isdir(args.out):
        check_outputs(paths, overwrite=args.force)
    tube = Tube(load_params(args.tube)) if args.tube else Tube()
    rig = VirtualRig(tube=tube)
    if args.start:
        layout = read_campaign(args.start)
        if abs(total_duration(layout) - args.budget) > 1e-9 * args.budget:
            raise ParameterError(f"the campaign of --start {args.start} lasts {total_duration(layout):g} s, the budget "
                                 f"is {args.budget:g} s: give --budget {total_duration(layout):g}s")
    else:
        layout = design_layout(args.budget, tube)
    limits = DesignLimits(max_field=args.max_field)
    prior = None
    if args.prior is not None:
        keys = jax.random.split(jax.random.key(args.seed), args.prior_samples)
        prior = [perturbed_tube(k, args.prior, tube) for k in keys]
        _progress(f"a Bayesian design over {len(prior)} tubes within +-{args.prior:.0%} of the nominal one")
    _progress(f"designing {', '.join(args.params)} ({args.criterion}) within {args.budget:g} s: "
              f"{args.starts} start(s) x ({args.steps} Adam steps + at most {args.polish} L-BFGS iterations)")
    res = design_campaign(tube, layout, args.params, criterion=args.criterion, limits=limits, rig=rig,
                          prior=prior, steps=args.steps, polish=args.polish, starts=args.starts, seed=args.seed,
                          progress=_progress)
    _progress("information of the paper's campaigns, and of the design with an axial-force sensor")
    paper_runs = paper_campaign(tube)
    paper = fisher_information(tube, paper_runs, rig=rig)
    axial = fisher_information(tube, res.campaign, rig=rig, sensors=Sensors.of_rig(rig, args.axial_noise))
    res.reference = paper
    out = res.summary()
    ours, ref, ax = res.information.relative_std(), paper.relative_std(), axial.relative_std()
    out["threshold"] = args.threshold
    out["budget_s"] = args.budget
    out["paper_total_duration_s"] = total_duration(paper_runs)
    out["undetermined_by_design"] = [t for t in args.params if not ours[t] < args.threshold]
    out["with_axial_force_sensor"] = {"noise_N": args.axial_noise, "relative_std_error": ax}
    os.makedirs(args.out, exist_ok=True)
    write_campaign(paths[0], res.campaign, {"targets": args.params, "criterion": args.criterion}, overwrite=args.force)
    _write_json(paths[1], out, args.force)
    inputs = []
    for e in res.campaign:
        t = np.linspace(0.0, e.duration, 400)
        inputs.append((e.name, t, np.asarray(jax.vmap(e.pressure_input())(t)),
                       np.asarray(jax.vmap(e.voltage_input())(t)), e.blocked))
    plot_design(paths[2], inputs, {"designed": ours, "paper's campaigns": ref,
                                   f"designed + axial force ({args.axial_noise * 1e3:g} mN)": ax},
                args.params, args.threshold, overwrite=args.force)
    for t in args.params:
        print(f"{t}: {ours[t]:.3g} relative standard error (paper's campaigns {ref[t]:.3g}; with an axial-force "
              f"sensor {ax[t]:.3g})")
    if res.prior_information:
        spread = out["prior_relative_std_error"]
        for t in args.params:
            print(f"{t} over the prior's {len(prior)} tubes: mean {spread[t]['mean']:.3g}, largest "
                  f"{spread[t]['largest']:.3g}")
    if out["undetermined_by_design"]:
        print(f"not determined within {args.threshold:.0%} by any campaign this design found: "
              f"{', '.join(out['undetermined_by_design'])}; an axial-force sensor of {args.axial_noise * 1e3:g} mN "
              "noise would give the errors above")
    print(f"wrote {', '.join(paths)}")
    return 0
