"""The virtual experiment: 4 trials × 60 s at 1 kHz, vectorised over trials.

    python benchmarks/bench_simulate.py [--design results/phi-closed.json] [--repeat 3]

Times the real code path of ``compdesign simulate --axis phi --arch closed --design
results/phi-closed.json --excitation human-noise --duration 60 --trials 4``: the exported
float32 DF2T realisation (verified by the export, timed once, apart), the simulation with
default sensor noise, and the Parquet logs. Baseline in the same process: the same four
trials run one after another (a batch of one each), which is what the vectorisation over
trials saves. The requirement is ≤ 2 s for the simulation of the four trials.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from compdesign.measure.logs import write_logs
from compdesign.measure.simulate import Sensors, controller_for, experiment_meta, parse_excitation, simulate
from compdesign.optimize.stored import read_design_file

ROOT = Path(__file__).resolve().parents[1]


def best(fn, repeat: int) -> tuple[float, object]:
    times, out = [], None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return min(times), out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--design", default=str(ROOT / "results" / "phi-closed.json"))
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--trials", type=int, default=4)
    ap.add_argument("--duration", type=float, default=60.0)
    args = ap.parse_args()

    design = read_design_file(args.design, "closed")
    problem = design.problem
    t0 = time.perf_counter()
    ctl = controller_for(problem, "closed", design.compensator, design, "float32")
    t_realise = time.perf_counter() - t0
    exc, sensors = parse_excitation("human-noise"), Sensors.preset("default")
    simulate(problem, "closed", ctl, exc, sensors, 1.0, args.trials, 1)  # warm-up: imports, caches

    t_batch, run = best(
        lambda: simulate(problem, "closed", ctl, exc, sensors, args.duration, args.trials, 1), args.repeat
    )
    t_one, _ = best(
        lambda: [simulate(problem, "closed", ctl, exc, sensors, args.duration, 1, 1 + i) for i in range(args.trials)],
        max(1, args.repeat - 1),
    )
    with tempfile.TemporaryDirectory() as tmp:
        meta = experiment_meta(problem, "closed", "phi", design.compensator, design, run)
        t_write, _ = best(lambda: write_logs(run, tmp, meta), args.repeat)
    x = run.signals["x_m_m"]
    print(
        f"{args.trials} trials × {args.duration:g} s at T = {problem.T:g} s, closed, exported float32 stages "
        f"of {Path(args.design).name}, human-noise, default sensors"
    )
    print(
        f"  simulate (vectorised over trials): {t_batch:.3f} s  (requirement ≤ 2 s: "
        f"{'met' if t_batch <= 2.0 else 'NOT met'})"
    )
    print(f"  baseline, trials one at a time:    {t_one:.3f} s  (vectorised / baseline = {t_batch / t_one:.2f})")
    print(f"  Parquet logs + simulation.json:    {t_write:.3f} s")
    print(f"  export realisation and verification (once): {t_realise:.3f} s")
    print(f"  per sample and trial: {t_batch / (x.size) * 1e6:.2f} µs; |x_m| max {np.abs(x).max():.4g} m")


if __name__ == "__main__":
    main()
