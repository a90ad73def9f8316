"""``compdesign sweep evaluate|design``: batches over ranges of humans (or any values)."""

from __future__ import annotations

import argparse
from collections.abc import Collection
from typing import TYPE_CHECKING

from compdesign.cli.common import RAW, add_problem_args, add_transparency_arg, axis_name, count, load_from_args, seed
from compdesign.errors import CompdesignError

if TYPE_CHECKING:
    from compdesign.model.ranges import SampleSpace
    from compdesign.sweep.scheduler import Execution


def _execution(args: argparse.Namespace) -> Execution:
    from compdesign.sweep.scheduler import Execution

    # this command's own process, its BLAS single-threaded by the entry point: the pool's workers may be forked
    return Execution(workers=args.workers, scheduler=args.scheduler, progress=not (args.quiet or args.json), fork=True)


def _grid(args: argparse.Namespace, allowed: Collection[str]) -> SampleSpace:
    from compdesign.model.ranges import SampleSpace, parse_grid

    return SampleSpace.grid([parse_grid(text, allowed) for text in args.grid])


def _print(args: argparse.Namespace, summary: dict) -> None:
    from compdesign._util import to_json
    from compdesign.report.text import format_sweep_summary

    if args.json:
        print(to_json(summary))
    elif not args.quiet:
        print(format_sweep_summary(summary))


def run_evaluate(args: argparse.Namespace) -> int:
    from compdesign._util import fork_workers
    from compdesign.model.problem import SWEEPABLE
    from compdesign.model.ranges import SampleSpace, load_ranges
    from compdesign.sweep.run import DEFAULT_SAMPLES, sweep_evaluate

    problem = load_from_args(args)
    if args.grid:
        if args.samples is not None or args.seed is not None or args.sampler is not None:
            raise CompdesignError("--samples, --seed and --sampler go with --ranges, not --grid")
        space = _grid(args, SWEEPABLE)
    else:
        rng = load_ranges(args.ranges, SWEEPABLE)
        space = SampleSpace(
            rng.name,
            rng.parameters,
            args.sampler or "sobol",
            DEFAULT_SAMPLES if args.samples is None else args.samples,
            0 if args.seed is None else args.seed,
        )
    constraints = None
    if args.design:
        from compdesign.optimize.stored import read_design_file

        stored = read_design_file(args.design, args.arch)
        comp, label = stored.compensator, f"design {args.design}"
        constraints = {"min_gm_db": stored.spec.min_gm_db, "min_pm_deg": stored.spec.min_pm_deg}
    elif args.compensator == "reference":
        comp, label = problem.reference(args.arch), "reference"
    else:
        comp, label = None, "none"
    axis = axis_name(args, problem)
    out = args.out or f"results/sweep-{axis}-{args.arch}.parquet"
    with fork_workers():  # this command's own process: the figure's drawing may use the other core
        summary = sweep_evaluate(
            problem,
            args.arch,
            comp,
            space,
            out,
            axis=axis,
            label=label,
            constraints=constraints,
            execution=_execution(args),
            chunk_rows=args.chunk_size,
            resume=args.resume,
            plot=args.plot,
            transparency=args.transparency,
        )
    _print(args, summary)
    return 0


def run_design(args: argparse.Namespace) -> int:
    from compdesign.model.problem import SCHEMA
    from compdesign.sweep.run import sweep_design

    problem = load_from_args(args)
    space = _grid(args, [f"{table}.{key}" for table, fields in SCHEMA.items() for key in fields])
    axis = axis_name(args, problem)
    out = args.out or f"results/sweep-design-{axis}-{args.arch}.parquet"
    summary = sweep_design(
        problem,
        args.arch,
        space,
        out,
        axis=axis,
        backend=args.backend,
        seed=args.seed,
        execution=_execution(args),
        chunk_rows=args.chunk_size,
        resume=args.resume,
        plot=args.plot,
        transparency=args.transparency,
    )
    _print(args, summary)
    if summary["fraction"]["verified"] == 0:
        from compdesign.errors import InfeasibleError

        raise InfeasibleError(
            f"no grid point has a verified design ({summary['rows']} infeasible; the table "
            f"{summary['table']} records them)"
        )
    return 0


def _run_args(p: argparse.ArgumentParser, chunk_rows: int, default_out: str) -> None:
    """Outputs, execution, resume and verbosity: the same on both sweep commands."""
    p.add_argument(
        "--out", metavar="X.parquet", help=f"the table; X.summary.json and X.png go next to it (default {default_out})"
    )
    p.add_argument(
        "--chunk-size",
        type=count("--chunk-size", why="need at least one row per chunk"),
        default=chunk_rows,
        metavar="ROWS",
        help=f"rows per chunk: the unit of parallel work and of --resume (default {chunk_rows})",
    )
    where = p.add_mutually_exclusive_group()
    where.add_argument(
        "--workers",
        type=count("--workers", why="need at least one worker"),
        metavar="N",
        help="local worker processes (default: every core; 1 runs in this process)",
    )
    where.add_argument(
        "--scheduler", metavar="tcp://HOST:PORT", help="run the chunks on this Dask distributed scheduler instead"
    )
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue an interrupted sweep: reuse the finished chunks in X.chunks/ (same sweep only)",
    )
    p.add_argument(
        "--plot",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="write the figure X.png next to the table (default on)",
    )
    quiet = p.add_mutually_exclusive_group()
    quiet.add_argument("--json", action="store_true", help="print the summary JSON (no progress bar)")
    quiet.add_argument("--quiet", action="store_true", help="print nothing, no progress bar")


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Register ``compdesign sweep evaluate|design`` on the CLI's subparsers."""
    from compdesign.model.ranges import SAMPLERS
    from compdesign.sweep.run import DEFAULT_SAMPLES, DESIGN_CHUNK_ROWS, EVALUATE_CHUNK_ROWS

    top = sub.add_parser(
        "sweep",
        help="evaluate or design over ranges of human-operator (or any) values",
        description="Batch sweeps over problem values, e.g. the human operator's impedance "
        "(problems/human-ranges.toml). 'evaluate' checks one compensator on every "
        "sample; 'design' optimises one compensator per grid point.",
    )
    commands = top.add_subparsers(dest="sweep_command", metavar="COMMAND", parser_class=type(top))
    commands.required = True

    p = commands.add_parser(
        "evaluate",
        help="one compensator on every sample: band, margins, constraints",
        description="Evaluate one compensator (--design RESULT.json, or --compensator none|reference) on every "
        "sample of a named range (Sobol or Latin-hypercube, seeded) or of a grid, on the exact "
        "discrete loop. Writes a Parquet table (one row per sample: the swept values, band_hz, gm_db, "
        "pm_deg, stable, gm_ok, pm_ok, meets_constraints), X.summary.json (min, 5th percentile, "
        "median, fractions meeting the constraints, worst samples) and X.png (histograms of band and "
        "margins, band against each swept value).",
        epilog="example: compdesign sweep evaluate --axis phi --arch closed --design results/phi-closed.json \\\n"
        "           --ranges thesis-neighbourhood --samples 10000 --seed 1 "
        "--out results/sweep-phi-closed.parquet\n"
        "ranges: NAME from problems/human-ranges.toml (thesis-neighbourhood, literature) or FILE:NAME;\n"
        "grid: KEY=LOW:HIGH:N[:log|lin], log (geometric) by default when LOW > 0",
        formatter_class=RAW,
    )
    add_problem_args(p)
    which = p.add_mutually_exclusive_group()
    which.add_argument("--design", metavar="RESULT.json", help="the compensator of a design result (same --arch)")
    which.add_argument(
        "--compensator",
        choices=("none", "reference"),
        default="none",
        help="none: C = 1 (default); reference: the problem's [reference.ARCH]",
    )
    source = p.add_mutually_exclusive_group(required=True)
    source.add_argument("--ranges", metavar="NAME|FILE:NAME", help="a named range of parameters to sample")
    source.add_argument(
        "--grid",
        action="append",
        metavar="KEY=LOW:HIGH:N",
        help="a grid axis instead of --ranges (repeatable; the first varies slowest)",
    )
    p.add_argument(
        "--samples",
        type=count("--samples", why="need at least one sample"),
        help=f"rows drawn from --ranges (default {DEFAULT_SAMPLES}; refused if the table cannot fit in memory)",
    )
    p.add_argument("--seed", type=seed, help="seed of the sampler, 0 to 2**32-1 (default 0)")
    p.add_argument("--sampler", choices=SAMPLERS, help="sobol: scrambled Sobol (default); lhs: Latin hypercube")
    add_transparency_arg(p, "band_hz (both are tabulated)")
    _run_args(p, EVALUATE_CHUNK_ROWS, "results/sweep-AXIS-ARCH.parquet")
    p.set_defaults(func=run_evaluate)

    p = commands.add_parser(
        "design",
        help="one optimal design per grid point: gain-scheduling data",
        description="Run compdesign design at every point of a grid of problem values. Writes a Parquet table "
        "(the grid values, the compensator gain, z1..zn, p1..pn [rad/s], and its verified band_hz, "
        "gm_db, pm_deg, peak_gain_db, stable, verified), X.summary.json and X.png (the band over the "
        "grid, a heat map for two parameters). Design settings come from the problem's [design] table "
        "(--set design.min_pm_deg=50).",
        epilog="example: compdesign sweep design --axis phi --arch closed --grid human.kf=20:1000:8 "
        "--grid human.ba=5:120:6",
        formatter_class=RAW,
    )
    add_problem_args(p)
    p.add_argument(
        "--grid",
        action="append",
        required=True,
        metavar="KEY=LOW:HIGH:N[:log|lin]",
        help="a grid axis over any problem value (repeatable; the first varies slowest)",
    )
    p.add_argument("--backend", default="auto", help="design backend (default auto; see compdesign design)")
    p.add_argument("--seed", type=seed, default=0, help="seed of every design, 0 to 2**32-1 (default 0)")
    add_transparency_arg(p, "maximised at every grid point (both are tabulated)")
    _run_args(p, DESIGN_CHUNK_ROWS, "results/sweep-design-AXIS-ARCH.parquet")
    p.set_defaults(func=run_design)
