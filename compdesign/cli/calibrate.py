"""``compdesign calibrate``: fit a device axis's model to the thesis's measured margins and bands."""

from __future__ import annotations

import argparse

from compdesign.cli.common import RAW, key_list, parse_bounds, progress_bars, seed
from compdesign.errors import CompdesignError


def _cases(text: str) -> list[str]:
    cases = [c.strip().upper() for c in text.split(",") if c.strip()]
    if not cases or any(c not in ("A", "B", "C", "D") for c in cases) or len(set(cases)) != len(cases):
        raise argparse.ArgumentTypeError(f"--cases expects distinct letters of A,B,C,D, got {text!r}")
    return cases


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "calibrate",
        help="fit a device axis's model to the thesis's measured margins and bands (cases A-D)",
        description="Fit free problem values (those of [calibration.bounds], or --free; the human's included) by "
        "bounded least squares — a space-filling screening, then trust-region fits from the best "
        "starts — to the thesis's measurements of cases A-D (PM, GM, crossovers, bands) on the exact "
        "discrete loop. Reports every case, standard errors and 95 %% intervals from the Jacobian "
        "(checked by a parametric bootstrap), values on a bound, and a leave-one-case-out validation; "
        "writes DIR/calibration-<axis>.json and .md. Exit 1 if a fitted case misses PM ±10° or "
        "GM ±3 dB.",
        epilog="examples:\n  compdesign calibrate --axis y --cases A,B,C,D --write\n"
        "  compdesign calibrate --axis x --free manipulator.Mm,human.kf --bounds human.kf=100:1000\n"
        "  compdesign calibrate --axis x --global-search 200",
        formatter_class=RAW,
    )
    group = p.add_mutually_exclusive_group(required=True)
    group.add_argument("--axis", help="device axis: problems/AXIS.toml")
    group.add_argument("--problem", metavar="PATH", help="any problem file with a [calibration] table")
    p.add_argument(
        "--cases",
        type=_cases,
        metavar="A,B,C,D",
        help="cases to fit (default: every case with targets); the others are reported as validation",
    )
    p.add_argument(
        "--free",
        type=key_list("--free"),
        metavar="KEY,KEY",
        help="free parameters, any sweepable key (default: those of [calibration.bounds])",
    )
    p.add_argument(
        "--bounds",
        action="append",
        default=[],
        metavar="KEY=LOW:HIGH",
        help="bounds of a free parameter (repeatable); default [calibration.bounds], and for human.* "
        "keys the --human-range",
    )
    p.add_argument(
        "--human-range",
        default="literature",
        metavar="NAME",
        help="named range (problems/human-ranges.toml, or FILE:NAME) bounding free human.* keys that "
        "[calibration.bounds] leaves out (default literature)",
    )
    p.add_argument("--starts", type=int, help="local least-squares fits (default: [calibration].starts)")
    p.add_argument("--seed", type=seed, default=0, help="random seed of the screening and the bootstrap (default 0)")
    p.add_argument(
        "--screen",
        type=int,
        default=4096,
        metavar="N",
        help="space-filling (scrambled Sobol) points screened for the starts (default 4096)",
    )
    p.add_argument(
        "--bootstrap",
        type=int,
        default=32,
        metavar="N",
        help="parametric bootstrap replicates checking the standard errors (default 32; 0: none)",
    )
    p.add_argument(
        "--global-search",
        type=int,
        default=0,
        metavar="GENERATIONS",
        help="also minimise the largest violation of PM ±10° / GM ±3 dB over the whole box by differential "
        "evolution for this many generations (default 0: none): the smallest found is reported beside the fit",
    )
    p.add_argument(
        "--validate",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="leave-one-case-out validation: each case predicted by a fit on the others (default on)",
    )
    p.add_argument(
        "--out", default="results", metavar="DIR", help="where to write the reports (default results/; '-' writes none)"
    )
    p.add_argument(
        "--write",
        action="store_true",
        help="write the fitted values and their confidence region ([calibration.region]) into the "
        "problem file (comments kept)",
    )
    p.add_argument("--json", action="store_true", help="print the calibration JSON instead of the report")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import sys
    from pathlib import Path

    from compdesign._util import check_output, to_json, write_all_atomic
    from compdesign.model.problem import load_problem, resolve
    from compdesign.studies.calibrate import calibrate, markdown, write_problem

    if args.starts is not None and args.starts < 1:
        raise CompdesignError(f"--starts {args.starts}: need at least one start")
    if args.screen < 1:
        raise CompdesignError(f"--screen {args.screen}: need at least one point")
    if args.global_search < 0:
        raise CompdesignError(f"--global-search {args.global_search}: need 0 (none) or a number of generations")
    if args.bootstrap < 0 or args.bootstrap == 1:
        raise CompdesignError(f"--bootstrap {args.bootstrap}: need 0 (none) or at least 2 replicates")
    path = resolve(args.problem or args.axis)
    problem = load_problem(path)
    out = Path(args.out)
    reports = [out / f"calibration-{problem.name}.json", out / f"calibration-{problem.name}.md"]
    if args.out != "-":  # every output is checked before the fit
        check_output(out, "--out", "dir")
        for report in reports:
            check_output(report, "--out", "file")
    if args.write:
        check_output(path, "--write", "file")
    result = calibrate(
        problem,
        args.cases,
        args.free,
        parse_bounds(args.bounds),
        args.starts,
        args.seed,
        args.human_range,
        args.validate,
        args.bootstrap,
        args.screen,
        progress_bars(not args.json),
        args.global_search,
    )
    paths = []
    if args.out != "-":
        paths = write_all_atomic({reports[0]: to_json(result.to_dict()) + "\n", reports[1]: markdown(result)})
    if args.write:
        paths.append(write_problem(path, result))
    if args.json:
        print(to_json(result.to_dict()))
    else:
        print(markdown(result))
        for key, value, side, near in zip(result.keys, result.values, result.estimate.bound, result.estimate.near):
            if side or near:
                lo, hi = result.bounds[key]
                print(
                    f"{'on' if side else 'near'} a bound: {key} = {value:.6g} "
                    f"({side or near} bound {lo if (side or near) == 'low' else hi:g})",
                    file=sys.stderr,
                )
        print("\n".join(f"wrote {p}" for p in paths))
    return 0 if result.passed else 1
