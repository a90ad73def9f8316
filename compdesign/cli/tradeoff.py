"""``compdesign tradeoff``: the verified optimal band against one constraint."""

from __future__ import annotations

import argparse

from compdesign.cli.common import RAW, add_problem_args, axis_name, load_from_args


def add_parser(sub: argparse._SubParsersAction) -> None:
    from compdesign.cli.design import add_accuracy_args

    p = sub.add_parser(
        "tradeoff",
        help="design along one constraint: what each constraint costs in band",
        description="Design a verified compensator at every value of one constraint (or, with "
        "--robust, of the coverage or the band quantile), each point warm-started from "
        "its neighbour, and tabulate and plot the optimal band (robust: the band "
        "quantiles of fresh humans) against it.",
        epilog="examples:\n"
        "  compdesign tradeoff --axis phi --arch closed --vary design.min_pm_deg=30:70:9\n"
        "  compdesign tradeoff --axis phi --arch closed --robust literature "
        "--vary coverage=0.5:1.0:6\n"
        "writes DIR/<axis>-<arch>-tradeoff-<key>.json and .png; exit 3 if no point is "
        "feasible",
        formatter_class=RAW,
    )
    add_problem_args(p)
    p.add_argument(
        "--vary",
        required=True,
        metavar="KEY=LOW:HIGH:N",
        help="the varied value and N evenly spaced points: design.min_pm_deg, design.min_gm_db, "
        "design.max_gain_db, design.max_dc_error_db, design.corridor_guard_db, or (with --robust) "
        "coverage, band_quantile",
    )
    p.add_argument("--seed", type=int, default=0, help="random seed of every random choice (default 0)")
    p.add_argument("--sections", type=int, help="number of lead/lag sections n (default: [design].sections)")
    add_accuracy_args(p)
    p.add_argument("--robust", metavar="RANGE", help="robust designs over a range of humans (as design --robust)")
    p.add_argument(
        "--scenarios",
        type=int,
        help="scenarios of --robust (default 64, or 256 when the coverage is below 1 or varied)",
    )
    p.add_argument(
        "--coverage",
        type=float,
        default=1.0,
        metavar="C",
        help="coverage of --robust when it is not the varied value (default 1)",
    )
    p.add_argument(
        "--band-quantile",
        type=float,
        default=0.05,
        metavar="Q",
        help="band quantile of --robust when it is not the varied value (default 0.05)",
    )
    p.add_argument(
        "--verify-samples", type=int, default=1000, help="fresh humans that verify each --robust point (default 1000)"
    )
    p.add_argument(
        "--out",
        default="results",
        metavar="DIR",
        help="write DIR/<axis>-<arch>-tradeoff-<key>.json and .png (default results/; '-' writes nothing)",
    )
    p.add_argument("--json", action="store_true", help="print the curve's JSON instead of the table")
    p.add_argument(
        "--plot",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="write the figure next to the JSON (default on)",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from compdesign._util import fork_workers, to_json, write_atomic
    from compdesign.cli.design import accuracy_overrides
    from compdesign.errors import InfeasibleError
    from compdesign.optimize.tradeoff import parse_vary, tradeoff
    from compdesign.report.tradeoff import format_tradeoff, plot_tradeoff

    key, values = parse_vary(args.vary, bool(args.robust))
    problem = load_from_args(args)
    axis = axis_name(args, problem)
    robust = None
    if args.robust:
        from compdesign.optimize.robust import scenario_request

        below = args.coverage < 1 or (key == "coverage" and values.min() < 1)
        robust = scenario_request(
            problem,
            args.robust,
            args.scenarios or (256 if below else 64),
            args.verify_samples,
            args.seed,
            args.coverage,
            args.band_quantile,
        )
    progress = None
    if not args.json:
        from tqdm import tqdm

        bar = tqdm(total=len(values), desc="tradeoff", unit="design", leave=False)

        def progress(done: int, total: int) -> None:
            bar.update(done - bar.n)

    overrides = {"seed": args.seed, "sections": args.sections, **accuracy_overrides(args)}
    with fork_workers():  # this command's own process: a robust curve's upper half may use the other core
        curve = tradeoff(problem, args.arch, key, values, axis=axis, robust=robust, progress=progress, **overrides)
    if progress is not None:
        bar.close()
    data = curve.to_dict()
    paths = []
    if args.out != "-":
        from pathlib import Path

        stem = f"{axis}-{args.arch}-tradeoff-{key.replace('design.', '')}" + (f"-{args.robust}" if args.robust else "")
        if args.overrides:
            stem += f"-{problem.hash[:8]}"
        out = Path(args.out)
        paths.append(str(write_atomic(out / f"{stem}.json", to_json(data) + "\n")))
        if args.plot:
            paths.append(str(plot_tradeoff(data, out / f"{stem}.png")))
    print(to_json(data) if args.json else format_tradeoff(data, paths))
    if not any(p["verified"] for p in data["points"]):
        raise InfeasibleError(f"--vary {args.vary}: no point of the curve has a verified design")
    return 0
