"""``compdesign design`` end to end, the way a user waits for it, and its figure in-process.

    python benchmarks/bench_cli.py [--repeat 5]

Every figure is the best of ``--repeat`` runs (the machine is shared; the best is the
least disturbed), with the median beside it, and the CPU time (user + system, of the
command and every process it starts: the figure's worker included), which load inflates
less than wall time. Sections:

* ``compdesign design --axis phi --arch closed`` as a subprocess: with the figure
  (required ≤ 1.2 s, target ≤ 0.8 s), with ``--no-plot``, and the floor every command
  pays before it does anything (the interpreter, numpy and ``compdesign --version``);
* the figure alone, in this process: :func:`compdesign.report.plots.plot_design` of the
  same design in one go (the baseline: what a command without a worker pays after the
  design), and the share left once the design is fixed when a worker has prepared the canvas
  (:func:`~compdesign.report.plots.draw_design_of` on a
  :func:`~compdesign.report.plots.design_canvas`: the figure's band and crossovers
  computed, the figure drawn with its fixed texts pasted in, :class:`compdesign._util.TextLayer`),
  the same without the pasted texts (every text drawn again), and the PNG at zlib level 6
  (Pillow's default) against :data:`compdesign._util.PNG_COMPRESS_LEVEL`: the same pixels;
* the multistart alone, in this process: the IPOPT solves of its rounds here (the baseline)
  against shared with a forked worker (:func:`compdesign.optimize.backends.casadi.solve_worker`),
  with a check that both give the same results to the bit.
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REQUIRED_S, TARGET_S = 1.2, 0.8
DESIGN = ["design", "--axis", "phi", "--arch", "closed"]


def best_of(repeat: int, fn) -> tuple[float, float]:
    """(best, median) wall time of ``repeat`` calls [s]."""
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times), statistics.median(times)


def _children_cpu() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def best_of_command(repeat: int, fn) -> tuple[float, float, float]:
    """(best, median) wall time and median CPU time of ``repeat`` subprocess runs [s]."""
    times, cpu = [], []
    for _ in range(repeat):
        c0, t0 = _children_cpu(), time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
        cpu.append(_children_cpu() - c0)
    return min(times), statistics.median(times), statistics.median(cpu)


def line(label: str, best: float, median: float, note: str = "") -> None:
    print(f"  {label:48s} {best:7.3f} s  (median {median:6.3f} s)  {note}")


def command_line(label: str, best: float, median: float, cpu: float, note: str = "") -> None:
    line(label, best, median, f"CPU {cpu:6.3f} s  {note}")


def command(args: list[str], cwd: str):
    def once():
        done = subprocess.run([sys.executable, *args], capture_output=True, text=True, cwd=cwd)
        if done.returncode != 0:
            raise SystemExit(done.stderr)

    return once


def section_cli(repeat: int) -> None:
    print("\ncompdesign design --axis phi --arch closed, end to end (start-up, design, verification, files)")
    with tempfile.TemporaryDirectory() as tmp:
        command_line(
            "python -c 'import numpy' (the floor)", *best_of_command(repeat, command(["-c", "import numpy"], tmp))
        )
        command_line("compdesign --version", *best_of_command(repeat, command(["-m", "compdesign", "--version"], tmp)))
        no_plot = best_of_command(repeat, command(["-m", "compdesign", *DESIGN, "--out", tmp, "--no-plot"], tmp))
        command_line("--no-plot", *no_plot)
        full = best_of_command(repeat, command(["-m", "compdesign", *DESIGN, "--out", tmp], tmp))
        verdict = (
            "meets the target"
            if full[0] <= TARGET_S
            else ("meets the requirement" if full[0] <= REQUIRED_S else "does NOT meet the requirement")
        )
        command_line("with the figure", *full, f"required ≤ {REQUIRED_S:g} s, target ≤ {TARGET_S:g} s: {verdict}")
        print(
            f"  the figure adds {full[0] - no_plot[0]:.3f} s (best against best), {full[2] - no_plot[2]:.3f} s of CPU"
        )


def section_figure(repeat: int) -> None:
    import numpy as np

    from compdesign import _util, load_problem
    from compdesign.optimize import design
    from compdesign.report.plots import DesignFigure, design_canvas, draw_design, draw_design_of, plot_design

    print("\nthe figure alone, in this process (the phi closed design)")
    problem = load_problem("phi")
    result = design(problem, "closed", axis="phi")
    data = DesignFigure.of(result)
    with tempfile.TemporaryDirectory() as tmp:
        plot_design(result, Path(tmp) / "warm.png")  # fonts, text caches and evaluators once
        one_go, after, unpasted = [], [], []
        for _ in range(repeat):  # interleaved, so that both see the same load
            t0 = time.perf_counter()
            plot_design(result, Path(tmp) / "one-go.png")
            one_go.append(time.perf_counter() - t0)
            canvas = design_canvas()  # a worker prepares this during the design
            t0 = time.perf_counter()
            draw_design_of(canvas, problem, result.spec, result.compensator, "phi", Path(tmp) / "after.png")
            after.append(time.perf_counter() - t0)
            canvas = design_canvas()
            canvas.pop("texts")
            t0 = time.perf_counter()
            draw_design(canvas, data, Path(tmp) / "unpasted.png")
            unpasted.append(time.perf_counter() - t0)
        line("plot_design in one go (baseline)", min(one_go), statistics.median(one_go))
        line("once the design is fixed, on a worker's canvas", min(after), statistics.median(after))
        line("the same, every text drawn again", min(unpasted), statistics.median(unpasted))
        same_figure = all(
            (Path(tmp) / f).read_bytes() == (Path(tmp) / "one-go.png").read_bytes()
            for f in ("after.png", "unpasted.png")
        )
        print(
            f"  worker's canvas / one go: ×{min(after) / min(one_go):.3f} (×{min(unpasted) / min(one_go):.3f} with "
            f"every text drawn again); the same PNG byte for byte: {same_figure}"
        )

        ours = _util.PNG_COMPRESS_LEVEL
        levels = (6, ours)
        times: dict[int, list[float]] = {level: [] for level in levels}
        for _ in range(repeat):
            for level in levels:
                _util.PNG_COMPRESS_LEVEL = level
                t0 = time.perf_counter()
                plot_design(result, Path(tmp) / f"level{level}.png")
                times[level].append(time.perf_counter() - t0)
        _util.PNG_COMPRESS_LEVEL = ours
        pixels = {}
        for level in levels:
            path = Path(tmp) / f"level{level}.png"
            pixels[level] = _png(path)
            line(
                f"PNG zlib level {level}" + (" (baseline)" if level == 6 else ""),
                min(times[level]),
                statistics.median(times[level]),
                f"{path.stat().st_size / 1e3:.0f} kB",
            )
    same = pixels[6].shape == pixels[ours].shape and bool(np.array_equal(pixels[6], pixels[ours]))
    print(f"  level {ours} / level 6: ×{min(times[ours]) / min(times[6]):.3f}; pixels identical: {same}")


def section_multistart(repeat: int) -> None:
    import pickle

    from compdesign import _util, load_problem
    from compdesign.optimize.backends import casadi
    from compdesign.optimize.search import screen
    from compdesign.optimize.spec import DesignSpec

    print("\nthe multistart alone, in this process (phi closed: its starts from one screening)")
    problem = load_problem("phi")
    spec = DesignSpec.from_problem(problem, "closed")
    d = casadi.designer(problem, spec)
    starts, tied = screen(problem, spec).starts(casadi.STARTS)
    serial, shared, same = [], [], True
    for _ in range(repeat):  # interleaved, so that both see the same load; the warm solver built each time
        d.solver._warm = None
        t0 = time.perf_counter()
        alone = d.polish(starts, tied)
        serial.append(time.perf_counter() - t0)
        d.solver._warm = None
        with _util.fork_workers():
            t0 = time.perf_counter()
            with casadi.solve_worker(d) as worker:
                beside = d.polish(starts, tied, worker)
            shared.append(time.perf_counter() - t0)
        same &= [pickle.dumps(r) for r in alone] == [pickle.dumps(r) for r in beside]
    line(f"{len(starts)} starts in this process (baseline)", min(serial), statistics.median(serial))
    line("their solves shared with a forked worker", min(shared), statistics.median(shared))
    print(f"  shared / alone: ×{min(shared) / min(serial):.3f}; results identical to the bit: {same}")


def _png(path: Path):
    import io

    import numpy as np
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(path.read_bytes())))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeat", type=int, default=5, help="runs per figure; the best is reported (default 5)")
    args = ap.parse_args()
    print(f"{os.cpu_count()} cores; load average {os.getloadavg()[0]:.2f} at the start")
    section_cli(args.repeat)
    section_multistart(args.repeat)
    section_figure(args.repeat)
    print(f"load average {os.getloadavg()[0]:.2f} at the end")


if __name__ == "__main__":
    main()
