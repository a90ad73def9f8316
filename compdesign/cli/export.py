"""``compdesign export``: verified discrete coefficients for a real-time controller."""

from __future__ import annotations

import argparse

from compdesign.cli.common import RAW
from compdesign.export.formats import DEFAULT_PREFIX, FORMATS, METHODS, STAGES


def format_list(text: str) -> list[str]:
    """argparse type of ``--format`` and ``design --export``: comma-separated formats."""
    formats = [f.strip() for f in text.split(",") if f.strip()]
    unknown = [f for f in formats if f not in FORMATS]
    if unknown or not formats:
        raise argparse.ArgumentTypeError(f"unknown format {','.join(unknown) or text!r} (known: {', '.join(FORMATS)})")
    return list(dict.fromkeys(formats))


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Register ``compdesign export`` on the CLI's subparsers."""
    p = sub.add_parser(
        "export",
        help="write verified discrete coefficients (JSON, CSV, C header) of a design result",
        description="Re-verify a design result on the exact discrete loop at float64 and with its coefficients "
        "rounded to float32, then write them: RESULT's <name>.coeffs.json (documented schema), "
        "<name>.sos.csv (scipy rows b0,b1,b2,a0,a1,a2) or <name>.h (C99, CMSIS-DSP "
        "arm_biquad_cascade_df2T_f32 order {b0,b1,b2,-a1,-a2}). Exit 3 and nothing written if the "
        "realisation fails a constraint; exit 2 for a malformed or edited result.",
        epilog="example: compdesign export results/phi-closed.json --format json,c --prefix PHI",
        formatter_class=RAW,
    )
    p.add_argument("result", metavar="RESULT.json", help="a result written by compdesign design")
    p.add_argument(
        "--format", type=format_list, required=True, metavar="json|csv|c", help="one or more formats, comma-separated"
    )
    p.add_argument("--out", metavar="DIR", help="output folder (default: the result's folder)")
    p.add_argument(
        "--prefix",
        default=DEFAULT_PREFIX,
        help=f"prefix of the C header's names, an upper-case C identifier (default {DEFAULT_PREFIX})",
    )
    p.add_argument(
        "--method",
        choices=METHODS,
        default="tustin",
        help="tustin: the design's own discretisation (default); matched: matched pole-zero, DC gain "
        "kept (verified as exported)",
    )
    p.add_argument(
        "--stages",
        choices=STAGES,
        default="first-order",
        help="first-order: one CMSIS stage per lead/lag section (default); biquad: zpk2sos pairs them, "
        "half the stages but ill-conditioned in float32 for roots far below Nyquist",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from compdesign.export.formats import realise_and_write
    from compdesign.report.text import format_export_summary

    if args.out == "-":
        from compdesign.errors import CompdesignError

        raise CompdesignError("--out -: export writes coefficient files: give a folder")
    export, paths = realise_and_write(args.result, args.format, args.out, args.prefix, args.method, args.stages)
    print(format_export_summary(export, paths))
    return 0
