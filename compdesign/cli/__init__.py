"""Command line: ``compdesign <command> …``. One module per command; each only parses
its flags, calls the library and prints.

Every user error prints one line ``compdesign: …`` on stderr and exits with code
2 (bad input) or 3 (infeasible or unsafe result); there is no traceback.
Heavy modules are imported inside the commands, so ``--help`` starts fast.
"""

from __future__ import annotations

import argparse
import os
import sys

from compdesign.cli import (
    calibrate,
    design,
    evaluate,
    export,
    measure,
    regenerate,
    reproduce,
    simulate,
    summarize,
    sweep,
    zwidth,
)
from compdesign.cli.common import EPILOG, RAW, Parser
from compdesign.errors import CompdesignError

#: the commands in the order ``--help`` lists them
COMMANDS = (evaluate, design, export, sweep, zwidth, simulate, measure, calibrate, summarize, reproduce, regenerate)


def build_parser() -> argparse.ArgumentParser:
    from compdesign import __version__

    parser = Parser(
        prog="compdesign",
        description="Design and verify lead/lag compensators for haptic interfaces: the ±3 dB transparency "
                    "band against gain and phase margins, on continuous, Padé and exact sampled-data loops.",
        epilog=EPILOG, formatter_class=RAW)
    parser.add_argument("--version", action="version", version=f"compdesign {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=Parser)
    sub.required = True
    for command in COMMANDS:
        command.add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except CompdesignError as exc:
        print(f"compdesign: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print("compdesign: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 0


def entry() -> None:
    # every matrix here is tiny: BLAS threads only contend, with each other and with the
    # sweep's worker processes (set before numpy is first imported)
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    sys.exit(main())
