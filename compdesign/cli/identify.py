"""``compdesign identify``: a device model from the frequency responses measured in logs."""

from __future__ import annotations

import argparse

from compdesign.cli.common import RAW, add_problem_args, key_list, load_from_args, parse_bounds, progress_bars, seed
from compdesign.errors import CompdesignError


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "identify",
        help="fit problem values to the frequency responses measured in log folders",
        description="Estimate, from each log folder, the impedance transparency (human-noise logs) or the loop "
        "FRF (loop-noise logs) with its coherence, and fit the --free parameters (any sweepable key, the "
        "human's included) by weighted least squares of log-magnitude and phase on the exact discrete-"
        "loop model, each point weighted by its coherence-based standard error, from several starts. "
        "Prints the estimates with 95 %% intervals; --out writes the problem file with the identified "
        "values (comments say where each came from) and its confidence region, and a report (.md, "
        ".json, .png: measured against identified responses, residuals against frequency) beside it.",
        epilog="example:\n  compdesign identify logs/y-human logs/y-loop --problem start.toml \\\n"
        "      --free manipulator.Mm,manipulator.bm,actuator.bandwidth_hz,actuator.delay_s,actuator.force_gain \\\n"
        "      --out identified.toml\n"
        "Each folder's simulation.json (or one written next to device logs) gives arch, compensator and\n"
        "excitation.kind; nothing else of it is read.",
        formatter_class=RAW,
    )
    p.add_argument("dirs", nargs="+", metavar="DIR", help="log folders (trial-*.parquet or *.csv with simulation.json)")
    add_problem_args(p, arch=False)
    p.add_argument(
        "--free",
        type=key_list("--free"),
        required=True,
        metavar="KEY,KEY",
        help="parameters to identify, any sweepable key (e.g. manipulator.Mm,actuator.delay_s,human.kf)",
    )
    p.add_argument(
        "--bounds",
        action="append",
        default=[],
        metavar="KEY=LOW:HIGH",
        help="bounds of a free parameter (repeatable); default the start problem's [calibration.bounds], "
        "and for human.* keys the literature range",
    )
    p.add_argument(
        "--min-coherence",
        type=float,
        default=0.9,
        metavar="G2",
        help="fit only points whose coherence γ² reaches this (default 0.9)",
    )
    p.add_argument("--segment", type=float, default=16.0, metavar="S", help="Welch segment length [s] (default 16)")
    p.add_argument(
        "--starts",
        type=int,
        default=4,
        help="local fits: the start problem's values and the best distinct screening points (default 4)",
    )
    p.add_argument("--seed", type=seed, default=0, help="random seed of the screening (default 0)")
    p.add_argument(
        "--out",
        metavar="FILE.toml",
        help="write the identified problem file, and FILE.md, FILE.json and FILE.png beside it",
    )
    p.add_argument(
        "--plot", action=argparse.BooleanOptionalAction, default=True, help="with --out, write the figure (default on)"
    )
    p.add_argument(
        "--json",
        action="store_true",
        help="print one JSON object: parameters, intervals, determined, cost (and the full uncertainty)",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import sys
    from pathlib import Path

    from compdesign._util import to_json, write_atomic
    from compdesign.studies.identify import identify, markdown, plot, problem_text

    if not 0 < args.min_coherence < 1:
        raise CompdesignError(f"--min-coherence {args.min_coherence}: must be in (0, 1)")
    if args.out and not args.out.endswith(".toml"):
        raise CompdesignError(f"--out {args.out}: must name a .toml problem file")
    start = load_from_args(args)
    if args.out:  # every output is checked before the fit
        from compdesign._util import check_output

        out = Path(args.out)
        for suffix in (".toml", ".md", ".json", *((".png",) if args.plot else ())):
            check_output(out.with_suffix(suffix), "--out", "file")
    result = identify(
        start,
        args.dirs,
        args.free,
        parse_bounds(args.bounds),
        args.min_coherence,
        args.starts,
        args.seed,
        args.segment,
        progress_bars(not args.json),
    )
    data = result.to_dict()
    paths = []
    if args.out:
        import tomllib

        from compdesign.model.problem import from_dict

        out = Path(args.out)
        source = Path(start.source)
        text = problem_text(source.read_text(encoding="utf-8") if source.is_file() else "", result, args.dirs)
        from_dict(tomllib.loads(text), str(out), out.stem)  # never write a file that would not load
        paths.append(write_atomic(out, text))
        paths.append(write_atomic(out.with_suffix(".md"), markdown(result, args.dirs)))
        paths.append(write_atomic(out.with_suffix(".json"), to_json(data) + "\n"))
        if args.plot:
            paths.append(plot(result, start, out.with_suffix(".png")))
    if args.json:
        print(to_json(data))
        return 0
    print(markdown(result, args.dirs))
    for key, side, near in zip(result.estimate.keys, result.estimate.bound, result.estimate.near):
        if side or near:
            print(f"{'on' if side else 'near'} a bound: {key} ({side or near} bound)", file=sys.stderr)
    print("\n".join(f"wrote {p}" for p in paths))
    return 0
