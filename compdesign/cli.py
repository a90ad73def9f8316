"""Command line: ``compdesign <command> …``. Thin: parse, call, print.

Every user error prints one line ``compdesign: …`` on stderr and exits with code
2 (bad input) or 3 (infeasible or unsafe result); there is no traceback.
Heavy modules are imported inside the commands, so ``--help`` starts fast.
"""

from __future__ import annotations

import argparse
import os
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


# --------------------------------------------------------------------------- design
def cmd_design(args) -> int:
    from .errors import InfeasibleError
    from .optimize import design
    from .report import format_design, to_json, write_atomic

    if args.export and args.out == "-":
        raise CompdesignError("--export needs --out DIR: the coefficient files go next to the result JSON")
    problem = load_from_args(args)
    overrides = {"loop": args.loop, "sections": args.sections, "min_gm_db": args.min_gm, "min_pm_deg": args.min_pm,
                 "seed": args.seed}
    if args.max_gain_db is not None:  # "none" lifts the limit
        overrides["max_gain_db"] = None if args.max_gain_db == "none" else args.max_gain_db
    axis = axis_name(args, problem)
    robust = robust_request(args, problem) if args.robust else None
    result = design(problem, args.arch, backend=args.backend, axis=axis, robust=robust, **overrides)
    data = result.to_dict()
    paths = []
    if args.out != "-":
        from pathlib import Path

        out = Path(args.out)
        stem = f"{axis}-{args.arch}" + (f"-robust-{data['robust']['range']}" if args.robust else "")
        paths.append(str(write_atomic(out / f"{stem}.json", to_json(data) + "\n")))
        if args.plot:
            from .plots import plot_design

            paths.append(str(plot_design(result, out / f"{stem}.png")))
    print(to_json(data) if args.json else format_design(data, paths))
    if not result.verified or result.status != "optimal":
        failed = [k for k, v in data["verification"]["checks"].items() if not v]
        v = data["verification"]
        raise InfeasibleError(
            f"no design meets the constraints (binding: {', '.join(failed) or 'design-loop guards'}); best "
            f"infeasible design: band {v['band_hz']:.3f} Hz, GM {v['gm_db']} dB, PM {v['pm_deg']}°, "
            f"peak {v['peak_gain_db']:.2f} dB, {'stable' if v['stable'] else 'unstable'} (written with verified: false)")
    if args.export:
        from .export import export_result

        for path in export_result(paths[0], args.export):
            if not args.json:
                print(f"  wrote {path}")
    return 0


def robust_request(args, problem) -> dict:
    """Scenarios (the nominal first) and a fresh population from ``--robust RANGE``."""
    import numpy as np

    from .loops import SWEEPABLE
    from .ranges import SampleSpace, load_ranges

    if args.scenarios < 2:
        raise CompdesignError(f"--scenarios {args.scenarios}: need at least 2 (the nominal and one more)")
    if args.verify_samples < 1000:
        raise CompdesignError(f"--verify-samples {args.verify_samples}: at least 1000 humans verify a robust design")
    rng = load_ranges(args.robust, SWEEPABLE)
    draws = SampleSpace(rng.name, rng.parameters, "sobol", samples=args.scenarios - 1, seed=args.seed).table()
    nominal = {k: float(problem.data[k.split(".")[0]][k.split(".")[1]]) for k in draws}
    scenarios = {k: np.concatenate([[nominal[k]], v]) for k, v in draws.items()}
    # an independent sample: another scramble of the sequence
    population = SampleSpace(rng.name, rng.parameters, "sobol", samples=args.verify_samples,
                             seed=args.seed + FRESH_SEED_OFFSET).table()
    return {"scenarios": scenarios, "population": population, "objective": args.robust_objective,
            "range": rng.name, "range_file": rng.path, "sampler": "sobol", "seed": args.seed,
            "fresh_seed": args.seed + FRESH_SEED_OFFSET}


#: the fresh verification sample of a robust design uses this seed offset
FRESH_SEED_OFFSET = 1_000_003


def cmd_calibrate(args) -> int:
    from pathlib import Path

    from .calibrate import calibrate, markdown, write_problem
    from .problem import load_problem, resolve
    from .report import to_json, write_atomic

    if args.starts is not None and args.starts < 1:
        raise CompdesignError(f"--starts {args.starts}: need at least one start")
    path = resolve(args.problem or args.axis)
    problem = load_problem(path)

    def progress(i, n):
        if not args.json:
            print(f"\r  start {i}/{n}", end="", file=sys.stderr, flush=True)

    result = calibrate(problem, args.starts, args.seed, progress)
    if not args.json:
        print(file=sys.stderr)
    out = Path(args.out)
    paths = [write_atomic(out / f"calibration-{problem.name}.json", to_json(result.to_dict()) + "\n"),
             write_atomic(out / f"calibration-{problem.name}.md", markdown(result))]
    if args.write:
        paths.append(write_problem(path, result))
    if args.json:
        print(to_json(result.to_dict()))
    else:
        print(markdown(result))
        print("\n".join(f"wrote {p}" for p in paths))
    return 0 if result.passed else 1


def cmd_summarize(args) -> int:
    import json
    from pathlib import Path

    from .report import summary_markdown, write_atomic

    folder = Path(args.dir)
    results = []
    for path in sorted(folder.glob("*-*.json")):
        if path.name.startswith(("calibration-", "sweep-")) or path.name.endswith(".coeffs.json"):
            continue
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError) as exc:
            raise CompdesignError(f"{path}: not a result JSON ({exc})") from None
        if "verification" in data and "arch" in data:
            results.append(data)
    if not results:
        raise CompdesignError(f"{folder}: no design results (<axis>-<arch>.json) to summarise")
    order = {"phi": 0, "x": 1, "y": 2, "z": 3}
    results.sort(key=lambda r: (order.get(r["axis"], 9), r["axis"], r["arch"] != "open", bool(r.get("robust"))))
    sweeps = []
    for path in sorted(folder.glob("*.summary.json")):
        try:
            sweeps.append((path.name.removesuffix(".summary.json"), json.loads(path.read_text(encoding="utf-8"))))
        except (OSError, json.JSONDecodeError) as exc:
            raise CompdesignError(f"{path}: not a sweep summary ({exc})") from None
    path = write_atomic(folder / "README.md", summary_markdown(results, sweeps))
    print(f"wrote {path} ({len(results)} designs)")
    return 0


def _max_gain(text: str):
    if text.strip().lower() == "none":
        return "none"
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f'--max-gain-db expects a number [dB] or "none", got {text!r}') from None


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

    p = sub.add_parser("design", help="optimise the lead/lag compensator for the widest verified band",
                       description="Maximise the ±3 dB transparency band over C(s) = K·∏(s+z_i)/(s+p_i) subject "
                                   "to GM/PM, closed-loop stability and a peak-gain limit, then verify on the exact "
                                   "discrete loop on a refined grid. Defaults come from the problem's [design] "
                                   "table; flags override them.",
                       epilog="example: compdesign design --axis phi --arch closed --backend auto --seed 0\n"
                              "writes DIR/<axis>-<arch>.json (the DesignResult) and .png; exit 3 if infeasible",
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    add_problem_args(p)
    p.add_argument("--backend", choices=("auto", "casadi", "scipy", "cvxpy"), default="auto",
                   help="auto (default): screening + multistart IPOPT + discrete polish; casadi: IPOPT only; "
                        "scipy: differential evolution; cvxpy: convex numerator design")
    p.add_argument("--seed", type=int, default=0, help="seed of every random choice (default 0)")
    p.add_argument("--sections", type=int, help="number of lead/lag sections n (default: [design].sections)")
    p.add_argument("--min-gm", type=float, metavar="DB", help="minimum |GM| [dB] at every phase crossover")
    p.add_argument("--min-pm", type=float, metavar="DEG", help="minimum PM [deg] at every gain crossover")
    p.add_argument("--max-gain-db", type=_max_gain, metavar="DB|none", help="peak |C(jω)| [dB], or none")
    p.add_argument("--loop", choices=("zoh", "discrete"), default="zoh",
                   help="design loop: zoh = continuous × exact ZOH (default) or the exact discrete loop")
    p.add_argument("--robust", metavar="RANGE",
                   help="robust design over humans drawn from a named range (NAME in problems/human-ranges.toml, "
                        "or FILE:NAME): the band every scenario keeps, margins on all of them")
    p.add_argument("--scenarios", type=int, default=64,
                   help="scenarios of --robust: space-filling (Sobol) draws, the nominal always included (default 64)")
    p.add_argument("--robust-objective", choices=("worst", "p5"), default="worst",
                   help="maximise the worst scenario's band (default) or the 5th percentile; p5 leaves out only "
                        "5%% of the scenarios less the design's dimension + 1 (none of 64; use --scenarios 256)")
    p.add_argument("--verify-samples", type=int, default=1000,
                   help="fresh, independent humans that verify a --robust design (default 1000)")
    p.add_argument("--out", default="results", metavar="DIR",
                   help="write DIR/<axis>-<arch>.json and .png (default results/; '-' writes nothing)")
    p.add_argument("--json", action="store_true", help="print the result JSON instead of the summary")
    p.add_argument("--plot", action=argparse.BooleanOptionalAction, default=True,
                   help="write the Bode/Nyquist figure next to the JSON (default on)")
    from .export import parse_formats

    p.add_argument("--export", type=parse_formats, default=[], metavar="json,csv,c",
                   help="once verified, also export the coefficients next to the JSON (compdesign export)")
    p.set_defaults(func=cmd_design)

    from .export import add_parser as add_export_parser
    from .sweep import add_parser as add_sweep_parser

    add_export_parser(sub)
    add_sweep_parser(sub)

    p = sub.add_parser(
        "calibrate", help="fit a device axis's model to the seed's measured margins (cases A and C)",
        description="Fit the free parameters of the problem's [calibration] table (manipulator, actuator lag, "
                    "transport delay, force gain, ...) by bounded least squares, from several starts, to the "
                    "seed's uncompensated measurements (cases A and C) on the exact discrete loop. Reports target "
                    "vs model for all four cases A-D (B and D are validation) and writes "
                    "DIR/calibration-<axis>.json and .md. Exit 1 if the required fit (A and C within PM ±10°, "
                    "GM ±3 dB) is not met.",
        epilog="example: compdesign calibrate --axis y --write",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    group = p.add_mutually_exclusive_group(required=True)
    group.add_argument("--axis", help="device axis: problems/AXIS.toml")
    group.add_argument("--problem", metavar="PATH", help="any problem file with a [calibration] table")
    p.add_argument("--starts", type=int, help="least-squares starts (default: [calibration].starts)")
    p.add_argument("--seed", type=int, default=0, help="seed of the space-filling starts (default 0)")
    p.add_argument("--out", default="results", metavar="DIR", help="where to write the reports (default results/)")
    p.add_argument("--write", action="store_true",
                   help="write the fitted values into the problem file (comments kept)")
    p.add_argument("--json", action="store_true", help="print the calibration JSON instead of the table")
    p.set_defaults(func=cmd_calibrate)

    p = sub.add_parser("summarize", help="tabulate the design results of a folder into its README.md",
                       description="Read DIR/<axis>-<arch>.json design results and write DIR/README.md: one table "
                                   "of our designs against each problem's own (the seed's) compensator.")
    p.add_argument("dir", nargs="?", default="results", help="results folder (default results/)")
    p.set_defaults(func=cmd_summarize)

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
    # every matrix here is tiny: BLAS threads only contend, with each other and with the
    # sweep's worker processes (set before numpy is first imported)
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    sys.exit(main())
