"""What every command shares: the one-line-error parser, problem and compensator flags."""

from __future__ import annotations

import argparse
import re
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, NoReturn

from compdesign.errors import CompdesignError

if TYPE_CHECKING:
    from compdesign.model.compensator import Compensator
    from compdesign.model.problem import Problem

EPILOG = """\
Problems live in problems/<axis>.toml (SI units; see problems/phi.toml).
Exit codes: 0 success, 1 a check failed, 2 bad input, 3 infeasible or unsafe result.
"""

RAW = argparse.RawDescriptionHelpFormatter


class Parser(argparse.ArgumentParser):
    """argparse with one-line errors; a value such as ``-14,94`` or ``-1e3`` is a value, not a flag."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        # argparse takes "-14,94" for an unknown option ("expected one argument"): numbers, lists of numbers
        self._negative_number_matcher = re.compile(r"^-\.?\d[\d.,eE+-]*$")

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


#: seeds are the 32-bit integers numpy's generators take
MAX_SEED = 2**32 - 1


def seed(text: str) -> int:
    """argparse type of ``--seed``: an integer in [0, 2**32 − 1]."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--seed expects an integer, got {text!r}") from None
    if not 0 <= value <= MAX_SEED:
        raise argparse.ArgumentTypeError(f"--seed {value}: must be in [0, {MAX_SEED}]")
    return value


def count(flag: str, low: int = 1, high: int | None = None, why: str = "") -> Callable[[str], int]:
    """argparse type: an integer count of at least ``low`` (and at most ``high``) for ``flag``.

    ``why`` replaces the message's "must be at least LOW" (e.g. "need at least one sample").
    """

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{flag} expects an integer, got {text!r}") from None
        if value < low or high is not None and value > high:
            bound = f"at least {low}" if high is None else f"in [{low}, {high}]"
            raise argparse.ArgumentTypeError(f"{flag} {value}: {why or 'must be ' + bound}")
        return value

    return parse


def check_flag(flag: str, dotted: str, value: Any) -> Any:
    """``value`` of ``flag``, validated like the problem file's ``dotted`` (e.g. ``design.min_gm_db``).

    ``None`` (flag not given) passes through. The message names the flag and the documented range.
    """
    from compdesign.model.problem import value_range

    if value is None:
        return None
    limits = value_range(dotted)
    reason = limits(value) if limits is not None else None
    if reason:
        raise CompdesignError(f"{flag} {value}: {reason} (like {dotted} in a problem file)")
    return value


def float_list(flag: str) -> Callable[[str], list[float]]:
    """argparse type: comma-separated numbers for ``flag``."""

    def parse(text: str) -> list[float]:
        if text.strip() == "":
            return []
        try:
            return [float(v) for v in text.split(",")]
        except ValueError:
            raise argparse.ArgumentTypeError(f"{flag} expects comma-separated numbers, got {text!r}") from None

    return parse


def max_gain_db(text: str) -> float | str:
    """argparse type of ``--max-gain-db``: a number [dB] or ``none``."""
    if text.strip().lower() == "none":
        return "none"
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f'--max-gain-db expects a number [dB] or "none", got {text!r}') from None


def add_problem_args(p: argparse.ArgumentParser, arch: bool = True) -> None:
    """``--axis`` | ``--problem``, ``--set`` and (optionally) ``--arch``."""
    group = p.add_mutually_exclusive_group()
    group.add_argument(
        "--axis",
        default=None,
        help="device axis: loads problems/AXIS.toml (default: phi, the thesis's simulation model)",
    )
    group.add_argument("--problem", metavar="PATH", help="load any problem file instead of --axis")
    p.add_argument(
        "--set",
        dest="overrides",
        metavar="TABLE.KEY=VALUE",
        action="append",
        default=[],
        help="override a problem value, validated like the file (repeatable), e.g. human.kf=120",
    )
    if arch:
        p.add_argument(
            "--arch",
            choices=("open", "closed"),
            required=True,
            help="open- or closed-loop force control (Figure 2-5 of the thesis)",
        )


def add_compensator_args(p: argparse.ArgumentParser, design: bool = False) -> None:
    """``--compensator none|reference``, ``--gain/--zeros/--poles`` and (optionally) ``--design``."""
    p.add_argument(
        "--compensator",
        choices=("none", "reference"),
        default="none",
        help="none: C = 1 (default); reference: the problem's [reference.ARCH] (the thesis's)",
    )
    p.add_argument("--gain", type=float, help="compensator gain K (overrides --compensator)")
    p.add_argument(
        "--zeros", type=float_list("--zeros"), default=[], metavar="Z1,Z2", help="zeros z_i [rad/s]: roots at s = -z_i"
    )
    p.add_argument(
        "--poles", type=float_list("--poles"), default=[], metavar="P1,P2", help="poles p_i [rad/s]: roots at s = -p_i"
    )
    if design:
        p.add_argument("--design", metavar="RESULT.json", help="the compensator of a design result (same --arch)")


def add_transparency_arg(p: argparse.ArgumentParser, what: str = "reported as band_hz") -> None:
    """``--transparency thesis|impedance``: the definition of the band (docs/transparency.md)."""
    p.add_argument(
        "--transparency",
        choices=("thesis", "impedance"),
        default="thesis",
        help=f"the transparency whose ±3 dB band is {what}: thesis = G_transp = C·G_m (eqs. 2-13, "
        "2-19; default), impedance = Z_t/Z_e, the impedance a force/position measurement sees "
        "(Z_t = -F_h/x_m under the human's voluntary motion). Both bands are always reported",
    )


def load_from_args(args: argparse.Namespace) -> Problem:
    """The problem of ``--axis``/``--problem`` with ``--set``; warns if every evaluation will be slow."""
    from compdesign._util import warn
    from compdesign.model.problem import SLOW_DELAY_SAMPLES, load_problem

    problem = load_problem(args.problem or args.axis or "phi", args.overrides)
    samples = problem.actuator.delay_s / problem.T
    if samples > SLOW_DELAY_SAMPLES:
        warn(
            f"actuator.delay_s = {problem.actuator.delay_s:g} s is {samples:.0f} sampling periods: the exact "
            f"discrete loop grows by one state per period, each evaluation takes seconds"
        )
    return problem


def axis_name(args: argparse.Namespace, problem: Problem) -> str:
    """The axis name of the outputs: ``--axis NAME``, or the file stem of ``--axis PATH`` / ``--problem PATH``."""
    from pathlib import Path

    axis = args.axis
    if axis and (axis.endswith(".toml") or "/" in axis):
        return Path(axis).stem
    return axis or problem.name


def compensator_from_args(args: argparse.Namespace, problem: Problem) -> tuple[Compensator | None, str]:
    """The compensator the flags of :func:`add_compensator_args` name, and a label for it."""
    from compdesign.model.compensator import Compensator

    design = getattr(args, "design", None)
    if args.gain is not None:
        if design:
            raise CompdesignError("--gain/--zeros/--poles and --design: give one compensator")
        return Compensator.from_values(args.gain, args.zeros, args.poles, "--gain/--zeros/--poles"), "flags"
    if args.zeros or args.poles:
        raise CompdesignError("--zeros/--poles need --gain")
    if design:
        from compdesign.optimize.stored import design_compensator

        return design_compensator(design, args.arch), f"design {design}"
    if args.compensator == "reference":
        return problem.reference(args.arch), "reference"
    return None, "none"


def key_list(flag: str) -> Callable[[str], list[str]]:
    """argparse type: comma-separated dotted problem keys (``human.kf,manipulator.Mm``)."""

    def parse(text: str) -> list[str]:
        keys = [k.strip() for k in text.split(",") if k.strip()]
        bad = [k for k in keys if k.count(".") != 1]
        if not keys or bad:
            raise argparse.ArgumentTypeError(f"{flag} expects comma-separated TABLE.KEY names, got {text!r}")
        return keys

    return parse


def parse_bounds(texts: list[str]) -> dict[str, tuple[float, float]]:
    """``--bounds KEY=LOW:HIGH`` (repeatable) → {key: (low, high)}."""
    out = {}
    for text in texts:
        key, eq, rest = (part.strip() for part in text.partition("="))
        low, colon, high = rest.partition(":")
        try:
            pair = (float(low), float(high))
        except ValueError:
            pair = None
        if not eq or not colon or pair is None or key.count(".") != 1:
            raise CompdesignError(f"--bounds {text}: expected KEY=LOW:HIGH, e.g. manipulator.Mm=0.05:2")
        if not 0 <= pair[0] < pair[1]:
            raise CompdesignError(f"--bounds {text}: needs 0 <= LOW < HIGH")
        out[key] = pair
    return out


def progress_bars(enabled: bool) -> Callable[[str, int, int], None] | None:
    """A ``progress(stage, i, n)`` callback drawing one tqdm bar per stage on stderr (None if disabled)."""
    if not enabled:
        return None
    from tqdm import tqdm

    bars: dict = {}

    def progress(stage: str, i: int, n: int) -> None:
        bar = bars.get(stage)
        if bar is None:
            bar = bars[stage] = tqdm(total=n, desc=f"  {stage}", leave=False, dynamic_ncols=True)
        bar.update(i - bar.n)
        if i >= n:
            bar.close()

    return progress
