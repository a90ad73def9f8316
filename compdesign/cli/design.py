"""``compdesign design``: the widest verified band under the margins, then verification."""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING

from compdesign.cli.common import (
    RAW,
    add_problem_args,
    add_transparency_arg,
    axis_name,
    check_flag,
    count,
    load_from_args,
    max_gain_db,
    seed,
)
from compdesign.errors import CompdesignError

if TYPE_CHECKING:
    from compdesign.model.compensator import Compensator
    from compdesign.model.problem import Problem
    from compdesign.optimize.spec import DesignSpec

#: working memory of one human of a robust design's scenarios or fresh sample, about [B]
BYTES_PER_HUMAN = 64 * 1024


def add_parser(sub: argparse._SubParsersAction) -> None:
    from compdesign.cli.export import format_list

    p = sub.add_parser(
        "design",
        help="optimise the lead/lag compensator for the widest verified band",
        description="Maximise the ±3 dB transparency band over C(s) = K·∏(s+z_i)/(s+p_i) subject "
        "to GM/PM, closed-loop stability and a peak-gain limit, then verify on the exact "
        "discrete loop on a refined grid. Defaults come from the problem's [design] "
        "table; flags override them.",
        epilog="example: compdesign design --axis phi --arch closed --backend auto --seed 0\n"
        "writes DIR/<axis>-<arch>.json (the DesignResult) and .png; exit 3 if infeasible;\n"
        "with --transparency impedance DIR/<axis>-<arch>-impedance.json",
        formatter_class=RAW,
    )
    add_problem_args(p)
    p.add_argument(
        "--backend",
        choices=("auto", "casadi", "scipy", "cvxpy"),
        default="auto",
        help="auto (default): screening + multistart IPOPT + discrete polish; casadi: IPOPT only; "
        "scipy: differential evolution; cvxpy: convex numerator design",
    )
    from compdesign.model.problem import MAX_SECTIONS

    p.add_argument("--seed", type=seed, default=0, help="random seed of every random choice, 0 to 2**32-1 (default 0)")
    p.add_argument(
        "--sections",
        type=count("--sections", 1, MAX_SECTIONS),
        help=f"number of lead/lag sections n, 1 to {MAX_SECTIONS} (default: [design].sections)",
    )
    p.add_argument(
        "--min-gm",
        type=float,
        metavar="DB",
        help="minimum |GM| [dB] at every phase crossover, 0 to 60 (default: [design].min_gm_db)",
    )
    p.add_argument(
        "--min-pm",
        type=float,
        metavar="DEG",
        help="minimum PM [deg] at every gain crossover, 0 to below 180 (default: [design].min_pm_deg)",
    )
    p.add_argument(
        "--max-gain-db",
        type=max_gain_db,
        metavar="DB|none",
        help="peak |C(jω)| [dB], -100 to 200, or none (default: [design].max_gain_db)",
    )
    add_transparency_arg(p, "maximised (the objective)")
    p.add_argument(
        "--loop",
        choices=("zoh", "discrete", "continuous"),
        default=None,
        help="design loop: zoh = continuous × exact ZOH, the exact discrete loop, or the continuous loop "
        "(default: zoh for --transparency thesis and for --robust, continuous for impedance, whose "
        "band the hold's half-sample lag moves; see docs/transparency.md). Every design is verified "
        "on the exact discrete loop",
    )
    add_accuracy_args(p)
    p.add_argument(
        "--robust",
        metavar="RANGE",
        help="robust design over humans drawn from a named range (NAME in problems/human-ranges.toml, "
        "or FILE:NAME): stable on every scenario, margins on --coverage of the range, the widest band at "
        "--band-quantile; 'calibration' draws "
        "the scenarios from the problem's fitted confidence region ([calibration.region], written "
        "by calibrate --write or identify --out)",
    )
    p.add_argument(
        "--human-range",
        metavar="NAME",
        help="with --robust calibration: draw the human's values from this named range on top",
    )
    p.add_argument(
        "--scenarios",
        type=count("--scenarios", 2, why="need at least 2 (the nominal and one more)"),
        help="scenarios of --robust: space-filling (Sobol) draws, the nominal always included (default 64, "
        "or 256 with --coverage below 1: the required share of scenarios then sits closer to the coverage)",
    )
    p.add_argument(
        "--coverage",
        type=float,
        default=1.0,
        metavar="C",
        help="fraction of the range that must meet the margins (default 1: every scenario). Below 1 the "
        "margins are required on the fewest scenarios a range covered only C would reach with probability "
        "≤ 0.1, stability on all, and the fresh humans must reach C; the result reports the scenario bound "
        "(Campi & Garatti 2011) and the fresh humans' Clopper–Pearson bound",
    )
    p.add_argument(
        "--band-quantile",
        type=float,
        default=0.05,
        metavar="Q",
        help="band quantile that --robust maximises (default 0.05; 0 = the worst scenario): over the scenarios "
        "meeting their margins, with the narrowest band and the nominal's, at coverage 1; over every scenario, "
        "with the median, below",
    )
    p.add_argument(
        "--verify-samples",
        type=count("--verify-samples", 1000, why="at least 1000 humans verify a robust design"),
        default=1000,
        help="fresh, independent humans that verify a --robust design (default 1000)",
    )
    p.add_argument(
        "--out",
        default="results",
        metavar="DIR",
        help="write DIR/<axis>-<arch>.json and .png (default results/; '-' writes nothing); with --set the "
        "names end in the modified problem's hash, <axis>-<arch>-<hash8>.json, so a result of the "
        "unmodified problem is never overwritten",
    )
    p.add_argument("--json", action="store_true", help="print the result JSON instead of the summary")
    p.add_argument(
        "--plot",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="write the Bode/Nyquist figure next to the JSON (default on)",
    )
    p.add_argument(
        "--export",
        type=format_list,
        default=[],
        metavar="json,csv,c",
        help="once verified, also export the coefficients next to the JSON (compdesign export)",
    )
    p.set_defaults(func=run)


def add_accuracy_args(p: argparse.ArgumentParser) -> None:
    """``--max-dc-error-db`` and ``--corridor-guard-db`` (shared with ``tradeoff``)."""
    p.add_argument(
        "--max-dc-error-db",
        type=float,
        metavar="DB",
        help="limit |G_transp(0)| to ± DB, the rendered static stiffness error (default: [design] "
        "max_dc_error_db, else only the band corridor); 1 dB is a 12 %% stiffness error",
    )
    p.add_argument(
        "--corridor-guard-db",
        type=float,
        metavar="DB",
        help="design inside the ±band_db corridor by this much (default: [design] corridor_guard_db, "
        "else 0.02 dB); a wider guard keeps the band when the model is slightly off (see the "
        "reported sensitivity)",
    )


def accuracy_overrides(args: argparse.Namespace) -> dict:
    """DesignSpec overrides of :func:`add_accuracy_args`."""
    return {"max_dc_error_db": args.max_dc_error_db, "band_guard_db": args.corridor_guard_db}


def run(args: argparse.Namespace) -> int:
    from contextlib import nullcontext
    from pathlib import Path

    from compdesign._util import check_output, fmt, fork_workers, to_json, write_atomic
    from compdesign.errors import InfeasibleError
    from compdesign.optimize import design
    from compdesign.optimize.result import seal
    from compdesign.report.text import format_design
    from compdesign.studies.zwidth import report_summary

    if args.export and args.out == "-":
        raise CompdesignError("--export needs --out DIR: the coefficient files go next to the result JSON")
    check_flag("--min-gm", "design.min_gm_db", args.min_gm)
    check_flag("--min-pm", "design.min_pm_deg", args.min_pm)
    if args.max_gain_db != "none":
        check_flag("--max-gain-db", "design.max_gain_db", args.max_gain_db)
    problem = load_from_args(args)
    overrides = {
        "loop": args.loop,
        "sections": args.sections,
        "min_gm_db": args.min_gm,
        "min_pm_deg": args.min_pm,
        "seed": args.seed,
        "transparency": args.transparency,
        **accuracy_overrides(args),
    }
    if args.max_gain_db is not None:  # "none" lifts the limit
        overrides["max_gain_db"] = None if args.max_gain_db == "none" else args.max_gain_db
    axis = axis_name(args, problem)
    stem = f"{axis}-{args.arch}" + (f"-robust-{robust_name(args.robust)}" if args.robust else "")
    if args.transparency != "thesis":  # never overwrites the thesis-objective result
        stem += f"-{args.transparency}"
    if args.overrides:  # a modified problem never overwrites the result of the unmodified one
        stem += f"-{problem.hash[:8]}"
    out = Path(args.out)
    if args.out != "-":  # every output is checked before the design starts
        check_output(out, "--out", "dir")
        from compdesign.export.formats import FORMATS

        for suffix in (".json", ".png", *(FORMATS[f] for f in args.export)):
            check_output(out / f"{stem}{suffix}", "--out", "file")
    robust = None
    if args.human_range and args.robust != "calibration":
        raise CompdesignError("--human-range: only with --robust calibration (a named range is given to --robust)")
    if args.robust:
        from compdesign._util import check_memory
        from compdesign.optimize.robust import scenario_request

        scenarios = args.scenarios or (64 if args.coverage >= 1 else 256)
        check_memory(
            (scenarios + args.verify_samples) * BYTES_PER_HUMAN,
            f"--scenarios {scenarios} --verify-samples {args.verify_samples}",
        )
        if args.robust == "calibration":
            from compdesign.studies.calibrate import robust_request

            robust = robust_request(problem, scenarios, args.verify_samples, args.seed, "worst", args.human_range)
            robust.pop("objective", None)
            robust.update(coverage=args.coverage, band_quantile=args.band_quantile)
        else:
            robust = scenario_request(
                problem, args.robust, scenarios, args.verify_samples, args.seed, args.coverage, args.band_quantile
            )
    figure, on_compensator = None, None
    png = out / f"{stem}.png"
    if args.plot and args.out != "-":  # matplotlib and the figure's layout in a worker, during the design
        from functools import partial

        from compdesign._util import FigureWorker
        from compdesign.report.plots import (
            DesignFigure,
            design_canvas,
            draw_design_of,
            prepare_design_figure,
            redraw_design,
        )

        prepare_design_figure(problem, args.arch, args.transparency)  # shared with the worker and the design
        figure = FigureWorker(partial(design_canvas, args.transparency), f"--out {png}")

        def on_compensator(problem: Problem, spec: DesignSpec, comp: Compensator) -> None:
            figure.submit(draw_design_of, problem, spec, comp, axis, png)  # drawn while the result is made

    with figure or nullcontext():
        with fork_workers():  # this command's own process: a worker may use the other core
            result = design(
                problem,
                args.arch,
                backend=args.backend,
                axis=axis,
                robust=robust,
                on_compensator=on_compensator,
                **overrides,
            )
        data = result.to_dict()
        data["zwidth"] = report_summary(problem, args.arch, result.compensator)
        data = seal(data)  # the result's own hash covers the Z-width summary too
        paths = []
        if args.out != "-":
            paths.append(str(write_atomic(out / f"{stem}.json", to_json(data) + "\n")))
        if figure:
            of_result = DesignFigure.of(result)  # while the worker draws
            drawn, shown = figure.result()
            if not shown.same_as(of_result):  # the figure shows the result's numbers
                figure.submit(redraw_design, of_result, png)
                drawn = figure.result()
            paths.append(str(drawn))
    print(to_json(data) if args.json else format_design(data, paths))
    if not result.verified or result.status != "optimal":
        failed = [k for k, v in data["verification"]["checks"].items() if not v]
        v = data["verification"]
        written = " (written with verified: false)" if paths else ""
        raise InfeasibleError(
            f"no design meets the constraints (binding: {', '.join(failed) or 'design-loop guards'}); best "
            f"infeasible design: band {v['band_hz']:.3f} Hz, GM {fmt(v['gm_db'])} dB, PM {fmt(v['pm_deg'])}°, "
            f"peak {v['peak_gain_db']:.2f} dB, {'stable' if v['stable'] else 'unstable'}{written}"
        )
    if args.export:
        from compdesign.export.formats import export_result

        for path in export_result(paths[0], args.export):
            if not args.json:
                print(f"  wrote {path}")
    return 0


def robust_name(spec: str) -> str:
    """The range name of ``--robust NAME`` or ``--robust FILE:NAME`` (as the result records it)."""
    return spec.rpartition(":")[2]
