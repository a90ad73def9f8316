"""Sweep throughput: ``compdesign sweep evaluate`` end to end, in-process, and on Dask.

    python benchmarks/bench_sweep.py [--samples 10000] [--repeat 3] [--only cli,dask]

The sweep is the issue's: phi, closed, the design in results/phi-closed.json, the
thesis-neighbourhood range, Sobol with seed 1. Every figure is the best of
``--repeat`` runs (the machine is shared; the best is the least disturbed), with
the median beside it.

End-to-end runs also give the CPU time (user + system of the command and every process
it starts, median of the runs), which the machine's load inflates less than wall time.

Sections, one function each in :data:`SECTIONS` (add a ``name: function`` entry
for a new one; each takes the parsed arguments and prints its own table):

``cli``
    ``compdesign sweep evaluate`` as a subprocess, start-up, figures and files
    included: default workers (every core; required ≤ 3 s, target ≤ 2 s for
    10,000 samples), ``--workers 1`` (in-process), and ``--workers 1`` with a
    single-threaded BLAS (``OPENBLAS_NUM_THREADS=1``, what the pool's workers use).
``rows``
    the rows alone, in this process: CPU time per row of
    :func:`compdesign.sweep.run.evaluate_chunk` over the sample table (chunks of
    ``EVALUATE_CHUNK_ROWS``, no files), against the same chunks with each transparency
    definition's factors built from its own plant response (the evaluator without ``also``),
    interleaved; both give the same rows.
``figure``
    the sweep's figure of a ``--samples`` table (the ``rows`` sweep's), drawn after its data as the
    command's figure worker draws it: in one process, and with the band panels drawn in a forked
    process meanwhile (:func:`compdesign.sweep.plots.draw_in_two`), interleaved, wall and CPU time
    of this process; both give the same pixels (checked).
``dask``
    :func:`compdesign.sweep.run.sweep_evaluate` on a ``dask.distributed.LocalCluster``
    with 1 and then 2 worker processes of one thread (cluster start-up and worker
    warm-up excluded), and the ratio (required ≤ 0.6).

Robust designs and trade-off curves are benchmarked in ``bench_robust.py``.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DESIGN = ROOT / "results" / "phi-closed.json"
REQUIRED_S, TARGET_S, DASK_RATIO = 3.0, 2.0, 0.6


def sweep_args(samples: int, out: Path) -> list[str]:
    design = ["--design", str(DESIGN)] if DESIGN.is_file() else ["--compensator", "reference"]
    return [
        "sweep",
        "evaluate",
        "--axis",
        "phi",
        "--arch",
        "closed",
        *design,
        "--ranges",
        "thesis-neighbourhood",
        "--samples",
        str(samples),
        "--seed",
        "1",
        "--out",
        str(out),
        "--quiet",
    ]


def best_of(repeat: int, fn) -> tuple[float, float]:
    """(best, median) wall time of ``repeat`` calls [s]."""
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times), statistics.median(times)


def line(label: str, best: float, median: float, note: str = "") -> None:
    print(f"  {label:44s} {best:7.2f} s  (median {median:6.2f} s)  {note}")


def section_cli(args) -> None:
    """End-to-end subprocess runs: default workers, in-process, in-process with a single-threaded BLAS."""
    print(f"\ncompdesign sweep evaluate, {args.samples} samples, end to end (start-up, figures and files included)")
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "sweep.parquet"
        cases = (
            ("default workers (every core)", [], {}),
            ("--workers 1 (in-process)", ["--workers", "1"], {}),
            ("--workers 1, OPENBLAS_NUM_THREADS=1", ["--workers", "1"], {"OPENBLAS_NUM_THREADS": "1"}),
        )
        for label, extra, env in cases:
            cpu = []

            def once():
                cmd = [sys.executable, "-m", "compdesign", *sweep_args(args.samples, out), *extra]
                before = resource.getrusage(resource.RUSAGE_CHILDREN)
                done = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, **env}, cwd=tmp)
                after = resource.getrusage(resource.RUSAGE_CHILDREN)
                cpu.append(after.ru_utime + after.ru_stime - before.ru_utime - before.ru_stime)
                if done.returncode != 0:
                    raise SystemExit(done.stderr)

            best, median = best_of(args.repeat, once)
            note = ""
            if not extra:
                verdict = (
                    "meets the target"
                    if best <= TARGET_S
                    else ("meets the requirement" if best <= REQUIRED_S else "FAILS the requirement")
                )
                note = f"required ≤ {REQUIRED_S:g} s, target ≤ {TARGET_S:g} s: {verdict}"
            line(label, best, median, f"CPU {statistics.median(cpu):5.2f} s  {note}")
        summary = json.loads(out.with_suffix(".summary.json").read_text())
    band, frac = summary["metrics"]["band_hz"], summary["fraction"]
    print(
        f"  figures of the sweep: band min {band['min']:.3f} Hz, p5 {band['p5']:.3f} Hz, median "
        f"{band['median']:.3f} Hz; meets the constraints {frac['meets_constraints']:.1%}"
    )


def section_rows(args) -> None:
    """CPU per row of the sweep's chunks in this process: shared plant response against one per definition."""
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):  # as the pool's workers (unless
        os.environ.setdefault(var, "1")  # numpy was imported before: then the setting is the caller's)
    import numpy as np

    from compdesign import Compensator, load_problem
    from compdesign.analysis.evaluation import Evaluator
    from compdesign.model.problem import SWEEPABLE
    from compdesign.model.ranges import SampleSpace, load_ranges
    from compdesign.sweep.run import EVALUATE_CHUNK_ROWS, EvaluateTask, ProblemData, evaluate_chunk

    phi = load_problem("phi")
    comp = Compensator(**json.loads(DESIGN.read_text())["compensator"]) if DESIGN.is_file() else phi.reference("closed")
    rng = load_ranges("thesis-neighbourhood", SWEEPABLE)
    table = SampleSpace(rng.name, rng.parameters, "sobol", args.samples, 1).table()
    starts = range(0, args.samples, EVALUATE_CHUNK_ROWS)
    chunks = [{k: v[i : i + EVALUATE_CHUNK_ROWS] for k, v in table.items()} for i in starts]
    data = ProblemData.of(phi)

    def shared() -> list:
        return [evaluate_chunk(EvaluateTask(data, "closed", comp, 10.0, 45.0, i, c)) for i, c in zip(starts, chunks)]

    def separate() -> list:
        return [Evaluator.for_values(phi, "closed", "discrete", c).population(comp, both=True) for c in chunks]

    cpu: dict = {"shared": [], "separate": []}
    for _ in range(args.repeat):
        for name, fn in (("shared", shared), ("separate", separate)):
            t0 = time.process_time()
            out = fn()
            cpu[name].append(time.process_time() - t0)
            if name == "shared":
                band = np.concatenate([c["band_impedance_hz"] for c in out])
            else:
                other = np.concatenate([m.bands["impedance"].band_hz for m in out])
    best = {k: min(v) / args.samples * 1e3 for k, v in cpu.items()}
    print(
        f"\nthe rows alone, {args.samples} samples in chunks of {EVALUATE_CHUNK_ROWS}, CPU per row (best of {args.repeat})"
    )
    print(f"  shared plant response (the sweep)   {best['shared']:.3f} ms")
    print(
        f"  one per definition                  {best['separate']:.3f} ms  (ratio {best['shared'] / best['separate']:.2f})"
    )
    print(f"  largest relative change of the impedance band: {np.max(np.abs(band - other) / other):.1e}")


def section_figure(args) -> None:
    """The figure drawn in one process against drawn in two (band panels forked), interleaved."""
    import numpy as np

    from compdesign import Compensator, load_problem
    from compdesign.model.problem import SWEEPABLE
    from compdesign.model.ranges import SampleSpace, load_ranges
    from compdesign.sweep.plots import draw_evaluate_sweep, evaluate_canvas
    from compdesign.sweep.run import EVALUATE_CHUNK_ROWS, EvaluateTask, ProblemData, evaluate_chunk

    phi = load_problem("phi")
    comp = Compensator(**json.loads(DESIGN.read_text())["compensator"]) if DESIGN.is_file() else phi.reference("closed")
    rng = load_ranges("thesis-neighbourhood", SWEEPABLE)
    table = SampleSpace(rng.name, rng.parameters, "sobol", args.samples, 1).table()
    data = ProblemData.of(phi)
    chunks = [
        evaluate_chunk(
            EvaluateTask(
                data, "closed", comp, 10.0, 45.0, i, {k: v[i : i + EVALUATE_CHUNK_ROWS] for k, v in table.items()}
            )
        )
        for i in range(0, args.samples, EVALUATE_CHUNK_ROWS)
    ]
    columns = {k: np.concatenate([c[k] for c in chunks]) for k in chunks[0]}
    limits = {"min_gm_db": 10.0, "min_pm_deg": 45.0}
    times: dict = {False: [], True: []}
    pixels = {}
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(args.repeat):
            for split in (False, True):
                canvas = evaluate_canvas(len(rng.parameters), "a sweep")
                path = Path(tmp) / f"{split}.png"
                t0, c0 = time.perf_counter(), time.process_time()
                draw_evaluate_sweep(canvas, columns, rng.parameters, limits, path, split)
                times[split].append((time.perf_counter() - t0, time.process_time() - c0))
                pixels[split] = path.read_bytes()
    print(f"\nthe sweep's figure of {args.samples} rows, drawn after its data (best of {args.repeat})")
    for split, label in ((False, "in one process"), (True, "band panels in a forked process")):
        wall, cpu = min(t[0] for t in times[split]), min(t[1] for t in times[split])
        print(f"  {label:34s} {wall:6.3f} s  (CPU here {cpu:6.3f} s)")
    best = {k: min(t[0] for t in v) for k, v in times.items()}
    print(f"  ratio {best[True] / best[False]:.2f}; the same PNG: {pixels[False] == pixels[True]}")


def section_dask(args) -> None:
    """LocalCluster with 1 and 2 single-threaded worker processes; the time ratio."""
    from dask.distributed import LocalCluster

    from compdesign import Compensator, load_problem
    from compdesign.model.problem import SWEEPABLE
    from compdesign.model.ranges import SampleSpace, load_ranges
    from compdesign.sweep.run import sweep_evaluate
    from compdesign.sweep.scheduler import Execution

    phi = load_problem("phi")
    comp = Compensator(**json.loads(DESIGN.read_text())["compensator"]) if DESIGN.is_file() else phi.reference("closed")
    rng = load_ranges("thesis-neighbourhood", SWEEPABLE)
    print(f"\nDask LocalCluster, {args.samples} samples (no figures; cluster start-up and warm-up excluded)")
    times = {}
    with tempfile.TemporaryDirectory() as tmp:
        for workers in (1, 2):
            with LocalCluster(
                n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None, silence_logs=40
            ) as cluster:
                execution = Execution(scheduler=cluster.scheduler_address)

                def once(samples=args.samples):
                    sweep_evaluate(
                        phi,
                        "closed",
                        comp,
                        SampleSpace(rng.name, rng.parameters, "sobol", samples, 1),
                        Path(tmp) / f"dask-{workers}.parquet",
                        execution=execution,
                        plot=False,
                    )

                once(samples=200 * workers)  # every worker imports compdesign once
                times[workers] = best_of(args.repeat, once)
            line(f"{workers} worker{'s' if workers > 1 else ''}", *times[workers])
    ratio = times[2][0] / times[1][0]
    print(
        f"  2 workers / 1 worker: {ratio:.2f} (required ≤ {DASK_RATIO:g}: "
        f"{'met' if ratio <= DASK_RATIO else 'NOT met'})"
    )


#: every section, in the order they run; add a ``name: function(args)`` entry for a new one
SECTIONS = {"cli": section_cli, "rows": section_rows, "figure": section_figure, "dask": section_dask}


def run_sections(ap: argparse.ArgumentParser, sections: dict) -> None:
    """Add ``--only``, parse, print the machine's load and run the chosen sections in order."""
    ap.add_argument("--only", default=",".join(sections), help=f"sections to run (default {','.join(sections)})")
    args = ap.parse_args()
    print(f"{os.cpu_count()} cores; load average {os.getloadavg()[0]:.2f} at the start")
    for name in args.only.split(","):
        if name not in sections:
            raise SystemExit(f"--only {name}: unknown section (known: {', '.join(sections)})")
        sections[name](args)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--samples", type=int, default=10_000, help="rows of every sweep (default 10000)")
    ap.add_argument("--repeat", type=int, default=3, help="runs per figure; the best is reported (default 3)")
    run_sections(ap, SECTIONS)


if __name__ == "__main__":
    main()
