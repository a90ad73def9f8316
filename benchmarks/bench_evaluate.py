"""evaluate_batch against control.stability_margins, per loop, in one run.

    python benchmarks/bench_evaluate.py [--batch 1000] [--repeat 7]

For each architecture (open with C_h1, closed with C_h2) and each loop
(continuous, pade, discrete) it times, as CPU time of this process (other jobs on
the machine inflate it less than wall time; the load average is printed):

* python-control: ``control.stability_margins`` on the same loop as a transfer
  function (built once, outside the timing; for the discrete loop the sampled
  pieces are interconnected in state space first);
* "one compensator": ``evaluate_batch`` of a single compensator on that loop, the
  in-process evaluation of one compensator: the transparency band with its exit
  refined, every gain and phase crossover refined to 1e-13 on the exact response,
  and stability from the closed-loop eigenvalues, on the default interval grid (a
  batch this small is searched on every dense point, which brackets what the interval
  bounds would, and is refined in Python floats). It is what design and sweeps call per
  candidate; the plant factors are built once per problem and loop, outside the timing;
* "per loop in a batch": ``evaluate_batch`` of ``--batch`` perturbed compensators,
  divided by the batch size.

The figures of the batch are checked against the verification grid of ``evaluate``
(about 40× denser) within 0.5 dB / 0.5° / 2 % band. Last, it times the full report
``evaluate`` of the reference compensator (four loops, both transparency definitions,
each recomputed on that denser grid; both grids' evaluators are cached after the first call,
so this is the time of a repeated call in one process).

Then it times a compensator whose phase bracket holds a zero of the hold on the jω axis, split
there (the figures unchanged) against refined onto the jump, on the Padé and zoh loops.

The tables are Markdown; the README quotes them.
"""

from __future__ import annotations

import argparse
import os
import time
import warnings

import control as ct
import numpy as np

from compdesign import evaluate_batch, load_problem, to_control
from compdesign.analysis.evaluation import (
    VERIFY_POINTS_PER_DECADE,
    VERIFY_SUBDIVISIONS,
    Evaluator,
    cached_evaluator,
    evaluate,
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
    """Least CPU time of ``repeat`` calls of ``fn`` [s]."""
    times = []
    for _ in range(repeat):
        t0 = time.process_time()
        fn()
        times.append(time.process_time() - t0)
    return min(times)


def hold_zeros(args, rng) -> None:
    """Phase brackets across a hold's zero split there, against refining them onto the jump (the baseline).

    The z axis's open reference brackets the Padé hold's zero (√42/T, 1031 Hz) and the exact hold's
    (k/T); the baseline is the same evaluator with its loop's ``axis_zeros`` emptied, timed interleaved. Both
    must give the same figures and crossings (to 1e-12; the jump is dropped either way).
    """
    z_axis = load_problem("z")
    comp = z_axis.reference("open")
    g, z, p = comp.arrays()
    gb = g * 10 ** rng.uniform(-0.2, 0.2, args.batch)
    zb = z * 10 ** rng.uniform(-0.2, 0.2, (args.batch, z.shape[1]))
    pb = p * 10 ** rng.uniform(-0.2, 0.2, (args.batch, p.shape[1]))
    print()
    print("Phase brackets across the hold's zeros (z axis, open): split there, against refined onto the jump")
    print()
    print("| loop | compensators | refined onto the jump (per call) | split | ratio | same figures |")
    print("|---|---|---|---|---|---|")
    for loop in ("pade", "zoh"):
        split = Evaluator.for_problem(z_axis, "open", loop)
        refined = Evaluator.for_problem(z_axis, "open", loop)
        refined.loop.axis_zeros = np.zeros(0)
        for label, args_c in (("1 (reference)", (g, z, p)), (f"{args.batch} (perturbed)", (gb, zb, pb))):
            n = 20 if label.startswith("1 ") else 1
            t_split = t_refined = np.inf
            for _ in range(args.repeat):
                t_refined = min(t_refined, best_time(lambda: [refined(*args_c) for _ in range(n)], 1) / n)
                t_split = min(t_split, best_time(lambda: [split(*args_c) for _ in range(n)], 1) / n)
            a, b = split(*args_c), refined(*args_c)
            same = a.crossings.row.size == b.crossings.row.size and all(
                np.allclose(getattr(a, f), getattr(b, f), rtol=1e-12, equal_nan=True)
                for f in ("band_hz", "gm_db", "gm_hz", "pm_deg", "pm_hz")
            )
            print(
                f"| {loop} | {label} | {t_refined * 1e3:.3f} ms | {t_split * 1e3:.3f} ms |"
                f" {t_split / t_refined:.2f} | {'yes' if same else 'NO'} |"
            )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", type=int, default=1000)
    ap.add_argument("--repeat", type=int, default=7)
    args = ap.parse_args()
    warnings.filterwarnings("ignore", message="stability_margins: Falling back")
    problem = load_problem("phi")
    rng = np.random.default_rng(0)
    print(f"load average {os.getloadavg()[0]:.1f} (1 min), CPU time of this process")
    print()
    print(
        f"| arch | loop | python-control | one compensator | speed-up | per loop in a batch of {args.batch}"
        " | speed-up | batch vs dense grid |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for arch in ("open", "closed"):
        comp = problem.reference(arch)
        g, z, p = comp.arrays()
        # a batch of perturbed copies of the reference compensator
        gb = g * 10 ** rng.uniform(-0.2, 0.2, args.batch)
        zb = z * 10 ** rng.uniform(-0.2, 0.2, (args.batch, z.shape[1]))
        pb = p * 10 ** rng.uniform(-0.2, 0.2, (args.batch, p.shape[1]))
        for loop in ("continuous", "pade", "discrete"):
            tf = python_control_loop(problem, arch, comp, loop)
            n_ct = 20 if loop != "discrete" else 2
            cached_evaluator(problem, arch, loop)  # build the cached plant response once, as design does
            n_one = 20
            t_ct = t_one = t_batch = np.inf
            for _ in range(args.repeat):  # interleaved, so that a change of load hits all three alike
                t_ct = min(t_ct, best_time(lambda: [ct.stability_margins(tf) for _ in range(n_ct)], 1) / n_ct)
                t_one = min(
                    t_one,
                    best_time(lambda: [evaluate_batch(problem, arch, g, z, p, loop=loop) for _ in range(n_one)], 1)
                    / n_one,
                )
                t_batch = min(
                    t_batch, best_time(lambda: evaluate_batch(problem, arch, gb, zb, pb, loop=loop), 1) / args.batch
                )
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
                f"| {arch} | {loop} | {t_ct * 1e3:.3f} ms | {t_one * 1e3:.3f} ms | {t_ct / t_one:.1f}× |"
                f" {t_batch * 1e6:.2f} µs | {t_ct / t_batch:.0f}× | band {dev_band:.0e}, GM {dev_gm:.0e} dB,"
                f" PM {dev_pm:.0e}° {'ok' if ok else 'FAIL'} |"
            )
    hold_zeros(args, rng)
    print()
    for arch in ("open", "closed"):
        comp = problem.reference(arch)
        t_full = best_time(lambda: evaluate(problem, arch, comp), 3)
        t_plain = best_time(lambda: evaluate(problem, arch, comp, verify=False), 3)
        print(
            f"evaluate({arch}, reference): {t_full * 1e3:.1f} ms with the denser-grid verification,"
            f" {t_plain * 1e3:.1f} ms without (four loops, both definitions)"
        )


if __name__ == "__main__":
    main()
