"""Does ``auto`` find the global optimum on humans it was not tuned on?

    python benchmarks/bench_globality.py [--humans 8] [--seed 11] [--arch open,closed]

For humans drawn log-uniformly with each Table 2-1 value ×/÷ up to 2, it compares
the design-loop band of ``auto``'s multistart with a reference: the best of a
48-start casadi multistart and a full differential evolution (population 30 ×
300 generations) on the same problem. It prints each human's ratio and the worst.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from compdesign import load_problem
from compdesign.optimize.backends import casadi as casadi_backend
from compdesign.optimize.backends import scipy as scipy_backend
from compdesign.optimize.search import screen
from compdesign.optimize.spec import DesignSpec, assess, design_evaluator

NOMINAL = {"Ma": 3.25, "ba": 93.0, "ka": 4.3, "bf": 9.8, "kf": 46.0}
REFERENCE_STARTS = 48


def best_band(results) -> float:
    return max((r.assessment.band_hz[0] for r in results if r.assessment.feasible[0]), default=0.0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--humans", type=int, default=8)
    ap.add_argument("--seed", type=int, default=11)
    ap.add_argument("--arch", default="open,closed")
    args = ap.parse_args()
    phi = load_problem("phi")
    rng = np.random.default_rng(args.seed)
    humans = [{k: v * 2 ** rng.uniform(-1, 1) for k, v in NOMINAL.items()} for _ in range(args.humans)]
    for arch in args.arch.split(","):
        worst = 1.0
        print(f"\n{arch}: auto's multistart against the best of {REFERENCE_STARTS} starts and a full DE")
        for i, human in enumerate(humans):
            prob = phi.with_overrides([f"human.{k}={v!r}" for k, v in human.items()])
            spec = DesignSpec.from_problem(prob, arch)
            t0 = time.perf_counter()
            scr = screen(prob, spec)
            ours = best_band(casadi_backend.polish_all(prob, spec, scr)[0])
            t_ours = time.perf_counter() - t0
            reference = best_band(casadi_backend.designer(prob, spec).polish(scr.starts(REFERENCE_STARTS)[0]))
            theta, _ = scipy_backend.run(prob, spec)
            de = assess(design_evaluator(prob, spec), spec, theta[None])
            reference = max(reference, float(de.band_hz[0]) if de.feasible[0] else 0.0)
            ratio = ours / reference if reference > 0 else 1.0
            worst = min(worst, ratio)
            print(
                f"  human {i}: "
                + ", ".join(f"{k} {v:.3g}" for k, v in human.items())
                + f" — auto {ours:.3f} Hz in {t_ours:.2f} s, reference {reference:.3f} Hz, ratio {ratio:.4f}"
            )
        print(f"  worst ratio {worst:.4f} (required ≥ 0.99)")


if __name__ == "__main__":
    main()
