"""``compdesign summarize``: the results folder's README."""

from __future__ import annotations

import argparse


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "summarize",
        help="tabulate the design results of a folder into its README.md",
        description="Read DIR/<axis>-<arch>.json design results and sweep summaries and write "
        "DIR/README.md: one table of our designs against each problem's own "
        "(the thesis's) compensator.",
    )
    p.add_argument("dir", nargs="?", default="results", help="results folder (default results/)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from compdesign._util import check_output, shown, write_atomic
    from compdesign.errors import CompdesignError
    from compdesign.report.summary import collect, collect_zwidth, summary_markdown

    folder = Path(args.dir)
    if not folder.is_dir():
        raise CompdesignError(f"{shown(folder)}: not a folder of results")
    check_output(folder / "README.md", "summarize", "file")
    results, sweeps = collect(folder)
    path = write_atomic(folder / "README.md", summary_markdown(results, sweeps, collect_zwidth(folder)))
    print(f"wrote {path} ({len(results)} designs)")
    return 0
