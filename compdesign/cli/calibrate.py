"""``compdesign calibrate``: fit a device axis's model to the thesis's measured margins."""

from __future__ import annotations

import argparse
import sys

from compdesign.cli.common import RAW, seed
from compdesign.errors import CompdesignError


def add_parser(sub) -> None:
    p = sub.add_parser(
        "calibrate", help="fit a device axis's model to the thesis's measured margins (cases A and C)",
        description="Fit the free parameters of the problem's [calibration] table (manipulator, actuator lag, "
                    "transport delay, force gain, ...) by bounded least squares, from several starts, to the "
                    "thesis's uncompensated measurements (cases A and C) on the exact discrete loop. Reports "
                    "target vs model for all four cases A-D (B and D are validation) and writes "
                    "DIR/calibration-<axis>.json and .md. Exit 1 if the required fit (A and C within PM ±10°, "
                    "GM ±3 dB) is not met.",
        epilog="example: compdesign calibrate --axis y --write",
        formatter_class=RAW)
    group = p.add_mutually_exclusive_group(required=True)
    group.add_argument("--axis", help="device axis: problems/AXIS.toml")
    group.add_argument("--problem", metavar="PATH", help="any problem file with a [calibration] table")
    p.add_argument("--starts", type=int, help="least-squares starts (default: [calibration].starts)")
    p.add_argument("--seed", type=seed, default=0, help="random seed of the space-filling starts (default 0)")
    p.add_argument("--out", default="results", metavar="DIR", help="where to write the reports (default results/; '-' writes none)")
    p.add_argument("--write", action="store_true",
                   help="write the fitted values into the problem file (comments kept)")
    p.add_argument("--json", action="store_true", help="print the calibration JSON instead of the table")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from compdesign._util import check_output, to_json, write_all_atomic
    from compdesign.model.problem import load_problem, resolve
    from compdesign.studies.calibrate import calibrate, markdown, write_problem

    if args.starts is not None and args.starts < 1:
        raise CompdesignError(f"--starts {args.starts}: need at least one start")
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

    def progress(i: int, n: int) -> None:
        if not args.json:
            print(f"\r  start {i}/{n}", end="", file=sys.stderr, flush=True)

    result = calibrate(problem, args.starts, args.seed, progress)
    if not args.json:
        print(file=sys.stderr)
    paths = []
    if args.out != "-":
        paths = write_all_atomic({reports[0]: to_json(result.to_dict()) + "\n", reports[1]: markdown(result)})
    if args.write:
        paths.append(write_problem(path, result))
    if args.json:
        print(to_json(result.to_dict()))
    else:
        print(markdown(result))
        print("\n".join(f"wrote {p}" for p in paths))
    return 0 if result.passed else 1
