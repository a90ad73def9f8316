"""``compdesign regenerate``: every file in results/ from a clean tree, by the commands that make it."""

from __future__ import annotations

import argparse
import sys
import time

from compdesign.cli.common import RAW

#: the recipe: each step is one compdesign command line (split at spaces), DIR standing for the
#: output folder; steps that read an earlier step's output come after it
_ROBUST = "DIR/phi-closed-robust-thesis-neighbourhood.json"
#: the calibrations that also run the global search of the required fit
GLOBAL = {"x": " --global-search 300"}
STEPS: tuple[tuple[str, ...], ...] = tuple(
    tuple(line.split())
    for line in (
        "reproduce --plot DIR/reproduce-phi.png",
        # X's fit misses A and B: the global search bounds how close any device of the box comes
        *(f"calibrate --axis {axis} --seed 1 --out DIR" + GLOBAL.get(axis, "") for axis in ("x", "y", "z")),
        *(
            f"design --axis {axis} --arch {arch} --out DIR --export json,csv,c"
            for axis in ("phi", "x", "y", "z")
            for arch in ("open", "closed")
        ),
        *(f"design --axis phi --arch {arch} --transparency impedance --out DIR" for arch in ("open", "closed")),
        "evaluate --axis phi --arch closed --design DIR/phi-closed.json --plot DIR/transparency-phi-closed.png",
        "design --axis phi --arch closed --robust thesis-neighbourhood --scenarios 64 --out DIR",
        "design --axis phi --arch closed --robust literature --coverage 0.75 --out DIR",
        "tradeoff --axis phi --arch closed --robust literature --vary coverage=0.5:1.0:6 --out DIR",
        "design --axis y --arch closed --robust calibration --out DIR",
        *(
            f"sweep evaluate --axis phi --arch closed {which} --ranges thesis-neighbourhood --samples 10000"
            f" --seed 1 --out DIR/sweep-phi-closed{suffix}.parquet --quiet"
            for which, suffix in (
                ("--compensator none", "-none"),
                ("--design DIR/phi-closed.json", ""),
                (f"--design {_ROBUST}", "-robust"),
            )
        ),
        *(
            "zwidth --axis phi --arch closed --compensator none --compare"
            f" reference,DIR/phi-closed.json,{_ROBUST}{human} --out DIR"
            for human in ("", " --human thesis-neighbourhood")
        ),
        "summarize DIR",
    )
)


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "regenerate",
        help="rebuild every file of results/ with the commands that make it",
        description="Run, in order, every command whose output is committed in results/: the "
        "reproduction of the thesis's simulation cases, the calibration reports, the "
        "nominal designs of every axis and architecture with their coefficient "
        "exports, the impedance-definition designs, the robust designs (thesis-neighbourhood, "
        "literature at coverage 0.75 with its coverage trade-off, y over its calibration), the sweeps, the "
        "Z-width regions and the summary README. Stops at the first command that "
        "fails and exits with its code (a calibration that misses its tolerance is "
        "reported, not a failure).",
        epilog="example: compdesign regenerate            # about 15 minutes on 2 cores (calibration most)\n"
        "         compdesign regenerate --dry-run  # print the commands only",
        formatter_class=RAW,
    )
    p.add_argument("dir", nargs="?", default="results", help="output folder (default results/)")
    p.add_argument("--dry-run", action="store_true", help="print the commands without running them")
    p.add_argument(
        "--skip",
        action="append",
        default=[],
        metavar="COMMAND",
        help="leave out the steps of one command, e.g. --skip calibrate (repeatable)",
    )
    p.set_defaults(func=run)


def commands(folder: str) -> list[list[str]]:
    """The recipe with DIR replaced by ``folder``."""
    return [[arg.replace("DIR", folder) for arg in step] for step in STEPS]


def run(args: argparse.Namespace) -> int:
    from compdesign.cli import main

    steps = [argv for argv in commands(args.dir) if argv[0] not in args.skip]
    for i, argv in enumerate(steps, 1):
        line = "compdesign " + " ".join(argv)
        print(f"[{i}/{len(steps)}] {line}", file=sys.stderr if not args.dry_run else sys.stdout, flush=True)
        if args.dry_run:
            continue
        t0 = time.perf_counter()
        code = main(argv)
        # calibrate exits 1 when a fit misses the required tolerance: its report says so
        if code != 0 and not (code == 1 and argv[0] == "calibrate"):
            print(f"compdesign: regenerate: step {i} failed with exit {code}: {line}", file=sys.stderr)
            return code
        print(f"      {time.perf_counter() - t0:.1f} s", file=sys.stderr, flush=True)
    return 0
