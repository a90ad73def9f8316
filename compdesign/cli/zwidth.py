"""``compdesign zwidth``: the virtual environments K + B·s a compensator renders."""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from compdesign.cli.common import (
    RAW,
    add_compensator_args,
    add_problem_args,
    axis_name,
    compensator_from_args,
    load_from_args,
    seed,
)
from compdesign.errors import CompdesignError

if TYPE_CHECKING:
    from compdesign.model.compensator import Compensator
    from compdesign.model.problem import Problem
    from compdesign.optimize.spec import DesignSpec

DEFAULT_DAMPING = "-5:50:56"
#: humans of ``--human RANGE``: the nominal and this many less one Sobol draws
DEFAULT_SAMPLES = 64
#: the fresh population :func:`~compdesign.optimize.robust.scenario_request` also draws (unused here)
MIN_POPULATION = 1000


def add_parser(sub: argparse._SubParsersAction) -> None:
    from compdesign.studies.zwidth import CRITERIA, K_CEILING_N_PER_M, K_FLOOR_N_PER_M

    p = sub.add_parser(
        "zwidth",
        help="Z-width: the largest stiffness K at each virtual damping B a compensator renders",
        description="For each virtual damping B of a grid, find the largest environment stiffness K_max with "
        "which the loop still meets the criterion (environment K + B*s; K + B*(1 - 1/z)/T on the "
        "exact sampled-data loop), by bisection on the exact loop, each boundary point verified just "
        "inside and just outside. Prints the (B, K_max) table, K_max at B = 0 and the area of the "
        "region; writes DIR/zwidth-<axis>-<arch>-<criterion>-<human>.json and .png (one outline per "
        "compensator compared).",
        epilog="example: compdesign zwidth --axis phi --arch closed --design results/phi-closed.json \\\n"
        "           --compare none,reference --human thesis-neighbourhood\n"
        "stable: closed-loop eigenvalues of the exact sampled-data loop; margins: stable and the GM/PM\n"
        "floors (the design's, else the problem's [design]); passive: the device side alone, Colgate &\n"
        "Schenkel's sampled driving-point impedance Re Z_s >= 0 up to Nyquist (open architecture).",
        formatter_class=RAW,
    )
    # a damping grid may start below zero (--damping -5:50:56): such a word is a value, not a flag
    p._negative_number_matcher = re.compile(r"^-\d[\d.eE:+-]*$")
    add_problem_args(p)
    add_compensator_args(p, design=True)
    p.add_argument(
        "--human",
        default="nominal",
        metavar="nominal|none|RANGE",
        help="nominal: the problem's human (default); none: the device alone (no human holds it); "
        "RANGE: every human of a named range (problems/human-ranges.toml, or FILE:NAME)",
    )
    p.add_argument(
        "--samples",
        type=int,
        default=DEFAULT_SAMPLES,
        help=f"humans of --human RANGE: the nominal and Sobol draws (default {DEFAULT_SAMPLES})",
    )
    p.add_argument(
        "--seed", type=seed, default=0, help="seed of the Sobol draws of --human RANGE, 0 to 2**32-1 (default 0)"
    )
    p.add_argument(
        "--criterion", choices=CRITERIA, default="stable", help="stable (default), margins or passive (see below)"
    )
    p.add_argument(
        "--damping",
        default=DEFAULT_DAMPING,
        metavar="LOW:HIGH:N",
        help=f"virtual damping grid B [N*s/m], N evenly spaced values (default {DEFAULT_DAMPING})",
    )
    p.add_argument(
        "--k-range",
        default=f"{K_FLOOR_N_PER_M:g}:{K_CEILING_N_PER_M:g}",
        metavar="FLOOR:CEILING",
        help="stiffness search range [N/m]: k_max is null if FLOOR fails, CEILING if nothing fails "
        f"(default {K_FLOOR_N_PER_M:g}:{K_CEILING_N_PER_M:g})",
    )
    p.add_argument(
        "--compare",
        default="",
        metavar="none,reference,RESULT.json",
        help="more compensators, drawn as more outlines: none, reference or design result files",
    )
    p.add_argument(
        "--out",
        default="results",
        metavar="DIR",
        help="write DIR/zwidth-<axis>-<arch>-<criterion>-<human>.json and .png (default results/; '-' writes nothing)",
    )
    p.add_argument(
        "--plot",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="write the K-B figure next to the JSON (default on)",
    )
    p.add_argument("--json", action="store_true", help="print one strict-JSON object instead of the table")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from compdesign._util import check_output, provenance, to_json, write_atomic
    from compdesign.studies.zwidth import NO_HUMAN, damping_grid, zwidth

    problem = load_from_args(args)
    if args.out != "-":
        check_output(args.out, "--out", "dir")  # before the bisections
    damping = damping_grid(args.damping)
    k_range = _k_range(args.k_range)
    comp, _ = compensator_from_args(args, problem)
    if args.design:
        main = _compensator(args.design, problem, args.arch, "--design")
    elif args.gain is not None:
        main = (comp, "C(s) of --gain/--zeros/--poles", None)
    else:
        main = _compensator(args.compensator, problem, args.arch)
    entries = [main] + [
        _compensator(item.strip(), problem, args.arch) for item in args.compare.split(",") if item.strip()
    ]
    spec = main[2]
    humans, human = _humans(args, problem)
    from tqdm import tqdm

    with tqdm(unit="check", desc="zwidth", file=sys.stderr, disable=args.json, dynamic_ncols=True, delay=1.0) as bar:
        results = [
            zwidth(
                problem,
                args.arch,
                c,
                damping,
                args.criterion,
                humans,
                human,
                label,
                spec.min_gm_db if spec else None,
                spec.min_pm_deg if spec else None,
                k_range,
                progress=bar.update,
            )
            for c, label, _ in entries
        ]
    axis = axis_name(args, problem)
    data = {
        "axis": axis,
        "arch": args.arch,
        **results[0].to_dict(),
        "compare": [r.to_dict() for r in results[1:]],
        "files": [],
        "sampling": None
        if humans is None or isinstance(humans, str)
        else {"sampler": "sobol", "samples": args.samples, "seed": args.seed, "nominal_first": True},
        "problem": {"name": problem.name, "hash": problem.hash, "echo": problem.to_dict()},
        "provenance": provenance(),
    }
    if human == NO_HUMAN:
        data["note"] = "the device alone: no human holds the handle"
    if args.out != "-":
        stem = f"zwidth-{axis}-{args.arch}-{args.criterion}-{_slug(human)}"
        if args.overrides:  # a modified problem never overwrites the figures of the unmodified one
            stem += f"-{problem.hash[:8]}"
        json_path = Path(args.out) / f"{stem}.json"
        if args.plot:
            from compdesign.report.plots import plot_zwidth

            title = (
                f"Z-width, {axis} {args.arch}, criterion {args.criterion}, human {human} "
                f"({results[0].humans} human{'s' if results[0].humans != 1 else ''})"
            )
            data["files"].append(str(plot_zwidth(results, json_path.with_suffix(".png"), title)))
        data["files"].insert(0, str(json_path))
        write_atomic(json_path, to_json(data) + "\n")
    print(to_json(data) if args.json else format_zwidth(data))
    return 0


def _k_range(text: str) -> tuple[float, float]:
    try:
        floor, ceiling = (float(v) for v in text.split(":"))
    except ValueError:
        raise CompdesignError(f"--k-range {text}: expected FLOOR:CEILING in N/m, e.g. 0.01:1e6") from None
    if not 0 < floor < ceiling < float("inf"):
        raise CompdesignError(f"--k-range {text}: needs 0 < FLOOR < CEILING")
    return floor, ceiling


def _compensator(
    item: str, problem: Problem, arch: str, flag: str = "--compare"
) -> tuple[Compensator | None, str, DesignSpec | None]:
    """(compensator, label, design spec or None) of ``none``, ``reference`` or a design result file."""
    if item == "none":
        return None, "no compensator", None
    if item == "reference":
        return problem.reference(arch), f"[reference.{arch}] compensator", None
    from compdesign.optimize.stored import read_design_file

    design = read_design_file(item, arch, flag)
    return design.compensator, Path(item).stem, design.spec


def _humans(args: argparse.Namespace, problem: Problem) -> tuple[dict | str | None, str]:
    """The ``humans`` argument of :func:`~compdesign.studies.zwidth.zwidth` and its name."""
    if args.human in ("nominal", "none"):
        return (None if args.human == "nominal" else args.human), args.human
    if args.samples < 2:
        raise CompdesignError(f"--samples {args.samples}: need at least 2 (the nominal human and one more)")
    from compdesign.optimize.robust import scenario_request

    request = scenario_request(problem, args.human, args.samples, MIN_POPULATION, args.seed)
    return request["scenarios"], request["range"]


def _slug(text: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "-" for c in Path(text).name)


def format_zwidth(data: dict) -> str:
    """The readable table of ``compdesign zwidth``: one K_max column per compensator."""
    from compdesign._util import fmt

    runs = [data, *data["compare"]]
    lines = [
        f"Z-width · axis {data['axis']} · arch {data['arch']} · criterion {data['criterion']} · human "
        f"{data['human']} ({data['humans']} human{'s' if data['humans'] != 1 else ''})",
        f"  environment K + B·s (K + B·(1 − z⁻¹)/T sampled); stiffness searched over "
        f"{data['k_search'][0]:g}..{data['k_search'][1]:g} N/m",
    ]
    for i, r in enumerate(runs):
        k0 = r["k_max_at_zero_damping"]
        lines.append(
            f"  [{i + 1}] {r['label']}: K_max at B = 0 {fmt(k0, '.6g') if k0 is not None else 'none'} "
            f"N/m, area {r['area']:.4g} N²·s/m², boundary {'verified' if r['verified'] else 'NOT verified'}"
        )
    lines.append("")
    lines.append("  " + f"{'B N·s/m':>9s}" + "".join(f"{f'[{i + 1}] K_max N/m':>16s}" for i in range(len(runs))))
    for j, point in enumerate(data["boundary"]):
        cells = []
        for r in runs:
            p = r["boundary"][j]
            text = "none" if p["k_max"] is None else f"{p['k_max']:.6g}" + ("" if p["bounded"] else "+")
            cells.append(f"{text:>16s}")
        lines.append(f"  {point['damping']:9.3f}" + "".join(cells))
    if any(not p["bounded"] and p["k_max"] is not None for r in runs for p in r["boundary"]):
        lines.append("  + the search ceiling: no failure below it")
    lines += [f"  wrote {f}" for f in data["files"]]
    return "\n".join(lines)
