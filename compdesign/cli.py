"""Command line: ``compdesign <command> …``. Thin: parse, call, print.

Every user error prints one line ``compdesign: …`` on stderr and exits with code
2 (bad input) or 3 (infeasible or unsafe result); there is no traceback.
Heavy modules are imported inside the commands, so ``--help`` starts fast.
"""

from __future__ import annotations

import argparse
import sys

from .errors import CompdesignError

EPILOG = """\
Problems live in problems/<axis>.toml (SI units; see problems/phi.toml).
Exit codes: 0 success, 1 a check failed, 2 bad input, 3 infeasible or unsafe result.
"""


class Parser(argparse.ArgumentParser):
    """argparse with one-line errors."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def _floats(flag: str):
    def parse(text: str) -> list[float]:
        if text.strip() == "":
            return []
        try:
            return [float(v) for v in text.split(",")]
        except ValueError:
            raise argparse.ArgumentTypeError(f"{flag} expects comma-separated numbers, got {text!r}") from None

    return parse


def add_problem_args(p: argparse.ArgumentParser, arch: bool = True) -> None:
    group = p.add_mutually_exclusive_group()
    group.add_argument("--axis", default=None,
                       help="device axis: loads problems/AXIS.toml (default: phi, the seed's simulation model)")
    group.add_argument("--problem", metavar="PATH", help="load any problem file instead of --axis")
    p.add_argument("--set", dest="overrides", metavar="TABLE.KEY=VALUE", action="append", default=[],
                   help="override a problem value, validated like the file (repeatable), e.g. human.kf=120")
    if arch:
        p.add_argument("--arch", choices=("open", "closed"), required=True,
                       help="open- or closed-loop force control (seed Figure 2-5)")


def load_from_args(args):
    from .problem import load_problem

    return load_problem(args.problem or args.axis or "phi", args.overrides)


def axis_name(args, problem) -> str:
    return args.axis or problem.name


# --------------------------------------------------------------------------- evaluate
def cmd_evaluate(args) -> int:
    from .compensator import Compensator
    from .evaluation import evaluate
    from .report import format_evaluation, to_json

    problem = load_from_args(args)
    if args.gain is not None:
        comp = Compensator.from_values(args.gain, args.zeros, args.poles, "--gain/--zeros/--poles")
    elif args.zeros or args.poles:
        raise CompdesignError("--zeros/--poles need --gain")
    elif args.compensator == "reference":
        comp = problem.reference(args.arch)
    else:
        comp = None
    result = evaluate(problem, args.arch, comp).to_dict(axis_name(args, problem))
    print(to_json(result) if args.json else format_evaluation(result))
    return 0


def cmd_reproduce(args) -> int:
    from .problem import load_problem
    from .report import to_json
    from .reproduce import format_table, reproduce

    problem = load_problem("phi", args.overrides)
    rows = reproduce(problem)
    print(to_json({"axis": "phi", "cases": rows}) if args.json else format_table(rows))
    if args.plot:
        from .plots import plot_seed_cases

        path = plot_seed_cases(problem, rows, args.plot)
        if not args.json:
            print(f"\nfigure: {path}")
    return 0 if all(r["pass"] for r in rows) else 1


# --------------------------------------------------------------------------- parser
def build_parser() -> argparse.ArgumentParser:
    parser = Parser(
        prog="compdesign",
        description="Design and verify lead/lag compensators for haptic interfaces: the ±3 dB transparency "
                    "band against gain and phase margins, on continuous, Padé and exact sampled-data loops.",
        epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    from . import __version__

    parser.add_argument("--version", action="version", version=f"compdesign {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=Parser)
    sub.required = True

    p = sub.add_parser("evaluate", help="band, margins and stability of one compensator on every loop",
                       description="Evaluate one compensator (or none) on the continuous, Padé-ZOH and exact "
                                   "discrete loops: ±3 dB transparency band, every gain and phase crossover "
                                   "(GM/PM/delay margin), and closed-loop stability from eigenvalues. Every "
                                   "figure is re-checked on a 40× denser grid.",
                       epilog="example: compdesign evaluate --axis phi --arch closed --compensator reference",
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    add_problem_args(p)
    p.add_argument("--compensator", choices=("none", "reference"), default="none",
                   help="none: C = 1 (default); reference: the problem's [reference.ARCH] (the seed's)")
    p.add_argument("--gain", type=float, help="compensator gain K (overrides --compensator)")
    p.add_argument("--zeros", type=_floats("--zeros"), default=[], metavar="Z1,Z2",
                   help="zeros z_i [rad/s]: roots at s = -z_i")
    p.add_argument("--poles", type=_floats("--poles"), default=[], metavar="P1,P2",
                   help="poles p_i [rad/s]: roots at s = -p_i")
    p.add_argument("--json", action="store_true", help="print one strict-JSON object instead of the table")
    p.set_defaults(func=cmd_evaluate)

    p = sub.add_parser("reproduce", help="the seed's simulation cases A-D side by side with ours",
                       description="Reproduce the seed's Tables 2-2 and 2-3 on the phi model: band and PM on the "
                                   "continuous loop, GM on the exact discrete loop, with deviations. Exits 1 if a "
                                   "case is outside tolerance (band 10 %, PM 2°, GM 1.5 dB).")
    p.add_argument("--set", dest="overrides", metavar="TABLE.KEY=VALUE", action="append", default=[],
                   help="override a value of problems/phi.toml")
    p.add_argument("--json", action="store_true", help="print one strict-JSON object")
    p.add_argument("--plot", metavar="PNG", help="also draw the four transparencies (seed Figure 2-26) to PNG")
    p.set_defaults(func=cmd_reproduce)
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
    sys.exit(main())
