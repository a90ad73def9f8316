"""``compdesign reproduce``: the thesis's simulation cases A-D beside ours."""

from __future__ import annotations

import argparse


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "reproduce",
        help="the thesis's simulation cases A-D side by side with ours",
        description="Reproduce Tables 2-2 and 2-3 of the thesis on the phi model: band and PM on "
        "the continuous loop, GM on the exact discrete loop, with deviations. Exits 1 if "
        "a case is outside tolerance (band 10 %, PM 2°, GM 1.5 dB).",
    )
    p.add_argument(
        "--set",
        dest="overrides",
        metavar="TABLE.KEY=VALUE",
        action="append",
        default=[],
        help="override a value of problems/phi.toml",
    )
    p.add_argument(
        "--transparency",
        choices=("thesis", "impedance"),
        default="thesis",
        help="the band in the 'ours' column: thesis = G_transp (default, checked against the thesis), "
        "impedance = Z_t/Z_e (docs/transparency.md; not checked: the thesis published G_transp only). "
        "Both bands are always listed",
    )
    p.add_argument("--json", action="store_true", help="print one strict-JSON object")
    p.add_argument("--plot", metavar="PNG", help="also draw the four transparencies (Figure 2-26 of the thesis)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from compdesign._util import to_json
    from compdesign.model.problem import load_problem
    from compdesign.report.text import format_reproduction
    from compdesign.studies.reproduce import reproduce

    if args.plot:
        from compdesign._util import check_output
        from compdesign.errors import CompdesignError

        if args.plot == "-":
            raise CompdesignError("--plot -: the figure needs a file name, e.g. --plot results/reproduce-phi.png")
        check_output(args.plot, "--plot", "file")
    problem = load_problem("phi", args.overrides)
    rows = reproduce(problem, args.transparency)
    print(to_json({"axis": "phi", "cases": rows}) if args.json else format_reproduction(rows))
    if args.plot:
        from compdesign.report.plots import plot_thesis_cases

        path = plot_thesis_cases(problem, rows, args.plot)
        if not args.json:
            print(f"\nfigure: {path}")
    return 0 if all(r["pass"] for r in rows) else 1
