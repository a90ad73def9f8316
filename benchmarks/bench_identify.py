"""Identification speed: ``compdesign identify`` on 4 × 60 s of logs (required ≤ 10 s).

    python benchmarks/bench_identify.py [--repeat 3] [--logs DIR]

Simulates (once, not timed) a human-noise and a loop-noise experiment of 4 trials ×
60 s at 1 kHz on problems/y.toml with device values the fit is not told, then times,
in this process:

``estimate``
    the baseline: reading both folders and the Welch H1 estimates of
    :mod:`compdesign.measure.estimators` (what any use of the logs costs);
``identify``
    :func:`compdesign.studies.identify.identify` on the same folders — reading,
    estimation, screening, every start's least squares and the uncertainty — with the
    five device parameters and the finger stiffness free;
``cli``
    ``compdesign identify`` as a subprocess, start-up and report files included, with and
    without the figure.

Each figure is the best of ``--repeat`` runs (the machine is shared) with the median, and
the identification is reported as a ratio to the estimation baseline. The identified
values' errors against the truth are printed too.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REQUIRED_S = 10.0
TRUTH = {
    "manipulator.Mm": 0.27,
    "manipulator.bm": 8.0,
    "actuator.bandwidth_hz": 18.0,
    "actuator.delay_s": 0.0025,
    "actuator.force_gain": 0.9,
}
FREE = (*TRUTH, "human.kf")


def best_of(repeat: int, fn) -> tuple[float, float, object]:
    """(best, median) wall time of ``repeat`` calls [s], and the last result."""
    times, out = [], None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return min(times), statistics.median(times), out


def cpu_of(fn) -> float:
    """CPU time of this process for one call [s] (the machine's load does not inflate it)."""
    t0 = time.process_time()
    fn()
    return time.process_time() - t0


def simulate(folder: Path, excitation: str) -> None:
    sets = [f"--set={k}={v}" for k, v in TRUTH.items()]
    subprocess.run(
        [
            sys.executable,
            "-m",
            "compdesign",
            "simulate",
            "--axis",
            "y",
            "--arch",
            "open",
            "--excitation",
            excitation,
            "--duration",
            "60",
            "--trials",
            "4",
            "--seed",
            "3",
            "--out",
            str(folder),
            "--quiet",
            *sets,
        ],
        check=True,
    )


def main() -> None:
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):  # as the CLI does: tiny matrices
        os.environ.setdefault(var, "1")
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--logs", type=Path, help="reuse (or create) the log folders here")
    args = parser.parse_args()

    from compdesign import load_problem
    from compdesign.measure.estimators import measure_loop, measure_transparency
    from compdesign.measure.logs import read_logs
    from compdesign.studies.identify import identify

    with tempfile.TemporaryDirectory() as tmp:
        root = args.logs or Path(tmp)
        folders = [root / "y-human", root / "y-loop"]
        for folder, excitation in zip(folders, ("human-noise", "loop-noise")):
            if not (folder / "simulation.json").is_file():
                simulate(folder, excitation)
        y = load_problem("y")

        def estimate():
            return (measure_transparency(read_logs(folders[0]), "impedance", y.Ze), measure_loop(read_logs(folders[1])))

        base, base_med, _ = best_of(args.repeat, estimate)
        best, med, result = best_of(args.repeat, lambda: identify(y, folders, FREE))
        cpu = cpu_of(lambda: identify(y, folders, FREE))
        cli = [
            sys.executable,
            "-m",
            "compdesign",
            "identify",
            *map(str, folders),
            "--axis",
            "y",
            "--free",
            ",".join(FREE),
            "--out",
            str(Path(tmp) / "identified.toml"),
        ]
        cli_best, cli_med, _ = best_of(args.repeat, lambda: subprocess.run(cli, check=True, capture_output=True))
        bare_best, bare_med, _ = best_of(
            args.repeat, lambda: subprocess.run([*cli, "--no-plot"], check=True, capture_output=True)
        )

    print(
        f"identification from 2 folders × 4 trials × 60 s at 1 kHz, {len(FREE)} free parameters "
        f"(best of {args.repeat}, median in brackets)"
    )
    print(f"  estimate (baseline: read + Welch H1)  {base:7.3f} s  [{base_med:.3f}]")
    print(
        f"  identify (library, end to end)        {best:7.3f} s  [{med:.3f}]   {best / base:5.2f} × baseline; "
        f"CPU {cpu:.3f} s"
    )
    print(
        f"  compdesign identify (CLI, files)      {cli_best:7.3f} s  [{cli_med:.3f}]   required ≤ {REQUIRED_S:g} s: "
        f"{'met' if cli_best <= REQUIRED_S else 'NOT met'}"
    )
    print(f"  the same, --no-plot                   {bare_best:7.3f} s  [{bare_med:.3f}]")
    print(f"  stages of the last library run: {result.seconds}")
    truth = {**TRUTH, "human.kf": load_problem("y").human.kf}
    est = result.estimate
    for j, key in enumerate(est.keys):
        print(
            f"  {key:24s} {est.values[j]:11.5g}  truth {truth[key]:9.4g}  error {100 * (est.values[j] / truth[key] - 1):+6.2f} %"
            f"  95 % [{est.low[j]:.4g}, {est.high[j]:.4g}]  {est.status[j]}"
        )


if __name__ == "__main__":
    main()
