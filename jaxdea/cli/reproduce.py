"""`jaxdea reproduce`."""

from __future__ import annotations

import argparse
import os

from ._args import _stderr_line, add_output, add_seed


def register(sub) -> None:
    p = sub.add_parser(
        "reproduce",
        help="the paper's whole workflow on the virtual rig: campaigns, identification, control, tuning, "
             "robustness, report",
        description="Run the paper's workflow end to end on the built-in virtual rig (Table 1 tube, default sensor "
        "noise): Θ1/Θ2/validation campaigns → staged identification → Table 2 → IDA-PBC certificates → tuning of "
        "C_Q, δ (gradient and Nelder–Mead) → PID comparison → ±10 %% robustness → observer loop on a second tube. "
        "Writes DIR/report.md, DIR/report.html (figures inline), DIR/results.json, one PNG per paper figure, "
        "DIR/identified.json and DIR/records/. Refuses to overwrite an earlier run unless --force; other files "
        "in DIR are left alone.",
        epilog="examples:\n  jaxdea reproduce --out paper-run            # the full study (the README gives its time)\n"
        "  jaxdea reproduce --quick --out first-look   # short horizons, a first look",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_output(p, "DIR", "output folder (default jaxdea-reproduce)", default="jaxdea-reproduce")
    p.add_argument("--quick", action="store_true", help="short records and horizons, fewer gain sets (CI, first look)")
    add_seed(p, "the rig's sensor noise and of the second tube")
    p.set_defaults(func=run)


def run(args) -> int:
    from .._reproduce import reproduce

    # reproduce's own progress lines carry the time since it began
    res = reproduce(args.out, quick=args.quick, seed=args.seed, overwrite=args.force,
                    progress=lambda msg: _stderr_line(f"[jaxdea] {msg}"))
    idn = res["identification"]["parameters"]
    print(f"identified eps_r {idn['eps_r']['relative_error'] * 100:+.3f} %, C1 "
          f"{idn['C1']['relative_error'] * 100:+.3f} %, "
          f"rho_s {idn['rho_s']['relative_error'] * 100:+.3f} % from the truth; "
          f"{res['identification']['creep']['chosen_branches']} creep branch(es) chosen")
    worst = max(r["rmse_radius_m"] for r in res["table2"]["rows"])
    print(f"validation radius RMSE <= {worst:.3g} m; certificates: "
          + ", ".join(f"{k} {'strict minimum' if v['certificate']['strict_minimum'] else 'FAILS'}"
                      for k, v in res["idapbc"].items()))
    print(f"wrote {os.path.join(args.out, 'report.md')} (and report.html, results.json, figures) in "
          f"{res['seconds']:.0f} s")
    return 0
