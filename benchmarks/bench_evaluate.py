"""evaluate_batch against control.stability_margins, per loop, in one run.

    python benchmarks/bench_evaluate.py [--batch 1000] [--repeat 5]

For each architecture (open with C_h1, closed with C_h2) and each loop
(continuous, pade, discrete) it times:

* python-control: ``control.stability_margins`` on the same loop as a transfer
  function (built once, outside the timing; for the discrete loop the sampled
  pieces are interconnected in state space first);
* compdesign: ``evaluate_batch`` (band, every crossing, eigenvalue stability) for
  one compensator, and per compensator in a batch of ``--batch``.

It checks that the batch figures equal the dense-grid verification within
0.5 dB / 0.5° / 2 % band, and prints the speed-up per loop.
"""

from __future__ import annotations

import argparse
import time

import control as ct
import numpy as np

from compdesign import evaluate_batch, load_problem, to_control
from compdesign.analysis.evaluation import (
    VERIFY_POINTS_PER_DECADE,
    VERIFY_SUBDIVISIONS,
    Evaluator,
    cached_evaluator,
)
from compdesign.analysis.loops import PADE4
from compdesign.model.plant import PlantParameters, force_input_plant


def python_control_loop(problem, arch, comp, loop):
    """The same loop L as a python-control transfer function."""
    sys = to_control(problem, arch, comp)
    T = problem.T
    if loop == "continuous":
        return ct.ss2tf(sys["loop"])
    if loop == "pade":
        den = np.array([PADE4[k] * T**k for k in range(4, -1, -1)])
        hold = ct.tf(np.array([T**2 / 42, 0.0, 1.0]), den)
        return ct.ss2tf(sys["loop"]) * hold
    p = force_input_plant(PlantParameters.from_problems([problem]))
    plant = ct.sample_system(ct.ss(p.a[0], p.b[0], p.c[0], p.d[0]), T, "zoh")
    c = ct.sample_system(sys["C"], T, "tustin")
    if arch == "open":
        loop_ss = problem.Ze * c * plant[1, 0]
    else:
        cm = ct.sample_system(ct.ss([[0.0]], [[1.0]], [[problem.Ki]], [[problem.Kp]]), T, "tustin")
        closed = ct.feedback(plant * cm, ct.ss([], [], [], [[1.0, 0.0]], T), sign=-1)
        loop_ss = problem.Ze * c * closed[1, 0]
    return ct.ss2tf(loop_ss)


def best_time(fn, repeat):
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", type=int, default=1000)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    problem = load_problem("phi")
    rng = np.random.default_rng(0)
    print(
        f"{'arch':6s} {'loop':10s} {'python-control':>15s} {'ours B=1':>10s} {'ours/loop B=' + str(args.batch):>18s}"
        f" {'speed-up B=1':>12s} {'speed-up batch':>14s}  max deviation vs dense grid"
    )
    for arch in ("open", "closed"):
        comp = problem.reference(arch)
        g, z, p = comp.arrays()
        # a batch of perturbed copies of the reference compensator
        gb = g * 10 ** rng.uniform(-0.2, 0.2, args.batch)
        zb = z * 10 ** rng.uniform(-0.2, 0.2, (args.batch, z.shape[1]))
        pb = p * 10 ** rng.uniform(-0.2, 0.2, (args.batch, p.shape[1]))
        for loop in ("continuous", "pade", "discrete"):
            tf = python_control_loop(problem, arch, comp, loop)
            n_ct = 20
            t_ct = best_time(lambda: [ct.stability_margins(tf) for _ in range(n_ct)], args.repeat) / n_ct
            cached_evaluator(problem, arch, loop)  # build the cached plant response once, as design does
            n_one = 20
            t_one = (
                best_time(
                    lambda: [evaluate_batch(problem, arch, g, z, p, loop=loop) for _ in range(n_one)], args.repeat
                )
                / n_one
            )
            t_batch = best_time(lambda: evaluate_batch(problem, arch, gb, zb, pb, loop=loop), args.repeat) / args.batch
            ours = evaluate_batch(problem, arch, gb, zb, pb, loop=loop)
            dense = Evaluator.for_problem(problem, arch, loop, VERIFY_POINTS_PER_DECADE, VERIFY_SUBDIVISIONS)(
                gb, zb, pb
            )
            dev_band = np.max(np.abs(ours.band_hz - dense.band_hz) / np.maximum(dense.band_hz, 1e-12))
            fin = np.isfinite(dense.gm_db)
            dev_gm = np.max(np.abs(ours.gm_db[fin] - dense.gm_db[fin]), initial=0.0)
            dev_pm = np.max(np.abs(ours.pm_deg - dense.pm_deg))
            ok = dev_band <= 0.02 and dev_gm <= 0.5 and dev_pm <= 0.5 and np.all(ours.stable == dense.stable)
            print(
                f"{arch:6s} {loop:10s} {t_ct * 1e3:12.3f} ms {t_one * 1e3:7.3f} ms {t_batch * 1e6:15.2f} µs"
                f" {t_ct / t_one:11.1f}× {t_ct / t_batch:13.0f}×  band {dev_band:.1e}, GM {dev_gm:.1e} dB,"
                f" PM {dev_pm:.1e}° {'ok' if ok else 'FAIL'}"
            )


if __name__ == "__main__":
    main()
