"""Z-width throughput: a 56-point boundary for one design, nominal human and 64 humans.

    python benchmarks/bench_zwidth.py [--repeat 3] [--baseline-points 8]

The boundary is the issue's: phi, closed, the design in results/phi-closed.json,
criterion ``stable``, the damping grid −5:50:56 N·s/m; the population is the
nominal human and 63 Sobol draws of ``thesis-neighbourhood`` (seed 0). Required:
nominal ≤ 5 s, 64 humans ≤ 30 s. Each is timed as the library call
(:func:`compdesign.studies.zwidth.zwidth`) and end to end (``compdesign zwidth`` as a
subprocess: start-up, JSON and figure included); every figure is the best of
``--repeat`` runs (the machine is shared), with the median beside it.

Baseline, in the same process: the same search (same scan, bisection and
verification, same exact-loop stability check) run one damping value and one human
at a time, on ``--baseline-points`` damping values; its time per boundary point is
set against the vectorised run's, and its K_max must agree with the vectorised one.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DESIGN = ROOT / "results" / "phi-closed.json"
NOMINAL_S, POPULATION_S = 5.0, 30.0


def best_of(repeat: int, fn) -> tuple[float, float, object]:
    """(best, median) wall time of ``repeat`` calls [s] and the last result."""
    times, out = [], None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return min(times), statistics.median(times), out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--baseline-points", type=int, default=8)
    args = parser.parse_args()

    from compdesign import load_problem
    from compdesign.optimize.robust import scenario_request
    from compdesign.optimize.stored import read_design_file
    from compdesign.studies import zwidth as zw

    problem = load_problem("phi")
    comp = read_design_file(DESIGN, "closed").compensator
    damping = np.linspace(-5.0, 50.0, 56)
    humans = scenario_request(problem, "thesis-neighbourhood", 64, 1000, 0)["scenarios"]

    print(f"phi closed, {DESIGN.relative_to(ROOT)}, criterion stable, damping -5:50:56 N·s/m")
    print(f"{'case':34s} {'best s':>8s} {'median s':>9s} {'required':>9s}  K_max(B=0) N/m")
    runs = {}
    for label, pop, limit in (
        ("nominal human, library", None, NOMINAL_S),
        ("64 humans, library", humans, POPULATION_S),
    ):
        best, median, r = best_of(args.repeat, lambda pop=pop: zw.zwidth(problem, "closed", comp, damping, humans=pop))
        runs[label] = (best, r)
        ok = "ok" if best <= limit else "TOO SLOW"
        print(
            f"{label:34s} {best:8.2f} {median:9.2f} {limit:8.0f}s  {r.k_max_at_zero_damping:.6g} "
            f"({'verified' if r.verified.all() else 'NOT verified'}; {ok})"
        )

    with tempfile.TemporaryDirectory() as tmp:
        for label, extra, limit in (
            ("nominal human, CLI end to end", [], NOMINAL_S),
            ("64 humans, CLI end to end", ["--human", "thesis-neighbourhood"], POPULATION_S),
        ):
            cmd = [
                sys.executable,
                "-m",
                "compdesign",
                "zwidth",
                "--axis",
                "phi",
                "--arch",
                "closed",
                "--design",
                str(DESIGN),
                "--damping",
                "-5:50:56",
                "--out",
                tmp,
                *extra,
            ]
            best, median, _ = best_of(args.repeat, lambda cmd=cmd: subprocess.run(cmd, check=True, capture_output=True))
            print(f"{label:34s} {best:8.2f} {median:9.2f} {limit:8.0f}s  {'ok' if best <= limit else 'TOO SLOW'}")

    # baseline: one damping value and one human at a time
    pick = np.linspace(0, damping.size - 1, args.baseline_points).round().astype(int)
    for label, pop, count in (("nominal human", None, 1), ("64 humans", humans, 4)):
        t0 = time.perf_counter()
        worst = np.full(pick.size, np.inf)
        for h in range(count):
            one = None if pop is None else {k: v[h : h + 1] for k, v in pop.items()}
            for i, j in enumerate(pick):
                r = zw.zwidth(problem, "closed", comp, damping[j : j + 1], humans=one)
                worst[i] = min(worst[i], r.k_max_n_per_m[0])
        per_point = (time.perf_counter() - t0) / (pick.size * count)
        best, vector = runs[f"{label}, library"]
        n_humans = 1 if pop is None else len(next(iter(pop.values())))
        vector_per_point = best / (damping.size * n_humans)
        agree = ""
        if pop is None:
            err = np.max(np.abs(worst / vector.k_max_n_per_m[pick] - 1))
            agree = f"; K_max agrees to {err:.1e} rel"
        print(
            f"baseline {label}: {per_point * 1e3:.1f} ms per (damping, human) point one at a time, "
            f"vectorised {vector_per_point * 1e3:.2f} ms: {per_point / vector_per_point:.0f}x{agree}"
        )


if __name__ == "__main__":
    main()
