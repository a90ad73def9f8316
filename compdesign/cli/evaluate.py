"""``compdesign evaluate``: band, margins and stability of one compensator on every loop."""

from __future__ import annotations

import argparse

from compdesign.cli.common import (
    RAW,
    add_compensator_args,
    add_problem_args,
    add_transparency_arg,
    axis_name,
    compensator_from_args,
    load_from_args,
)


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "evaluate",
        help="band, margins and stability of one compensator on every loop",
        description="Evaluate one compensator (or none) on the continuous, Padé-ZOH and exact "
        "discrete loops: ±3 dB transparency band, every gain and phase crossover "
        "(GM/PM/delay margin), and closed-loop stability from eigenvalues. Every "
        "figure is re-checked on a 40× denser grid; exit 1 if that check fails.",
        epilog="example: compdesign evaluate --axis phi --arch closed --compensator reference",
        formatter_class=RAW,
    )
    add_problem_args(p)
    add_compensator_args(p, design=True)
    add_transparency_arg(p)
    p.add_argument(
        "--plot",
        metavar="PNG",
        help="also draw both transparencies (thesis and impedance, compensated and uncompensated) to PNG",
    )
    p.add_argument("--json", action="store_true", help="print one strict-JSON object instead of the table")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from compdesign._util import to_json
    from compdesign.analysis.evaluation import evaluate
    from compdesign.report.text import format_evaluation
    from compdesign.studies.zwidth import report_summary

    problem = load_from_args(args)
    comp, _ = compensator_from_args(args, problem)
    if args.plot:
        from compdesign._util import check_output

        check_output(args.plot, "--plot", "file")
    axis = axis_name(args, problem)
    result = evaluate(problem, args.arch, comp, transparency=args.transparency).to_dict(axis)
    result["zwidth"] = report_summary(problem, args.arch, comp)
    print(to_json(result) if args.json else format_evaluation(result))
    if args.plot:
        from compdesign.report.plots import plot_transparencies

        path = plot_transparencies(problem, args.arch, comp, result, args.plot, axis)
        if not args.json:
            print(f"figure: {path}")
    return 0 if result["verified"] else 1  # the refined grid changed a figure: exit 1, a check failed
