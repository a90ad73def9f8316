"""Robust designs and trade-off curves: speed end to end, and quality against cheap baselines.

    python benchmarks/bench_robust.py [--repeat 2] [--only speed,quality,literature,frontier,coverage] [--seeds 0,1,2]

Every figure is measured on this machine, which is shared: timings are the best of
``--repeat`` runs with the median beside it, and each is set against a baseline run
in the same process.

``speed``
    ``compdesign design --robust thesis-neighbourhood --scenarios 64`` end to end
    (required ≤ 10 s) against a nominal ``compdesign design`` end to end, and both in
    process (the robust design's verification on 1000 fresh humans included); and
    ``compdesign tradeoff --vary design.max_gain_db=6:30:6`` (6 points, required
    ≤ 30 s) against 6 independent nominal designs of the same points in one process.
``quality``
    phi, closed, 64 scenarios of thesis-neighbourhood for each ``--seeds`` (the
    scenario seed), every design judged on the same 2000 fresh humans (a Sobol
    scramble no design saw): the robust design against the baselines the search must
    not lose to — the previous search's robust design (scenario seed 0, its
    coefficients below), and the best of nominal designs made for 24 humans drawn
    from the range widened ×/÷ 1.25 (judged on the scenarios, as a user could) — and
    the required fresh p5 ≥ 6.2 Hz (target 6.5), min ≥ 2.4 Hz, every human within the
    margins, nominal band ≥ 50 Hz.
``literature``
    ``--coverage 0.75`` over the literature range (256 scenarios) against the thesis's
    C_h2 on the same 2000 fresh humans: required 100 % stable, ≥ 75 % within the
    margins, p5 and median each ≥ C_h2's and one of them ≥ 20 % higher.
``frontier``
    the same literature design (scenario seed 0) and C_h2 on three samples of 4000 fresh
    humans (Sobol seeds 7, 11, 13: the humans of ``compdesign sweep evaluate --ranges
    literature --samples 4000 --seed S``, judged as it judges them), the step its
    validation stage chose, then the compensators on that stage's line in θ = ln[K, z…, p…]
    (zeros and poles each sorted) from the search's design toward the lower-coverage
    design: the least fraction within the margins and the least gains of p5 and median over
    the samples, i.e. what a wider median costs in coverage.
``coverage``
    ``compdesign tradeoff --robust literature --vary coverage=0.5:1.0:6`` end to end
    (required ≤ 30 s) against one ``compdesign design --robust literature --coverage
    0.75`` end to end: wall and CPU time, with the load average (the machine is shared).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time

import numpy as np
from bench_sweep import best_of, run_sections

#: the fresh humans every design of the quality sections is judged on
FRESH_SAMPLES, FRESH_SEED = 2000, 424242
NOMINAL_HUMANS, WIDEN = 24, 1.25


def cli(*args: str) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        done = subprocess.run(
            [sys.executable, "-m", "compdesign", *args, "--out", tmp, "--no-plot"], capture_output=True, text=True
        )
        if done.returncode != 0:
            raise SystemExit(done.stderr)


def section_speed(args) -> None:
    from compdesign import load_problem
    from compdesign.optimize import design
    from compdesign.optimize.tradeoff import tradeoff

    print("\nspeed, end to end (start-up, verification on 1000 fresh humans, files)")
    nominal = best_of(args.repeat, lambda: cli("design", "--axis", "phi", "--arch", "closed"))
    robust = best_of(
        args.repeat,
        lambda: cli(
            "design", "--axis", "phi", "--arch", "closed", "--robust", "thesis-neighbourhood", "--scenarios", "64"
        ),
    )
    print(f"  nominal design (baseline)                 {nominal[0]:7.2f} s (median {nominal[1]:6.2f} s)  {load()}")
    print(
        f"  robust design, 64 scenarios               {robust[0]:7.2f} s (median {robust[1]:6.2f} s)  "
        f"{robust[0] / nominal[0]:.1f}× the nominal; required ≤ 10 s: {'met' if robust[0] <= 10 else 'NOT met'} "
        f"{load()}"
    )
    from compdesign.optimize.robust import scenario_request

    phi = load_problem("phi")
    request = scenario_request(phi, "thesis-neighbourhood", 64, 1000, 0)
    one = best_of(args.repeat, lambda: design(phi, "closed"))
    lib = best_of(args.repeat, lambda: design(phi, "closed", robust=request))
    print(
        f"  in process: nominal design {one[0]:.2f} s, robust design (64 scenarios, verified on 1000 fresh "
        f"humans) {lib[0]:.2f} s ({lib[0] / one[0]:.1f}× the nominal) {load()}"
    )
    curve = best_of(
        args.repeat, lambda: cli("tradeoff", "--axis", "phi", "--arch", "closed", "--vary", "design.max_gain_db=6:30:6")
    )
    values = np.linspace(6, 30, 6)
    cold = best_of(1, lambda: [design(phi, "closed", max_gain_db=float(v)) for v in values])
    warm = best_of(1, lambda: tradeoff(phi, "closed", "design.max_gain_db", values))
    print(
        f"  tradeoff, 6 points (CLI)                  {curve[0]:7.2f} s (median {curve[1]:6.2f} s)  "
        f"required ≤ 30 s: {'met' if curve[0] <= 30 else 'NOT met'}"
    )
    print(
        f"  in process: 6 cold designs {cold[0]:.2f} s, the warm-started curve {warm[0]:.2f} s "
        f"({warm[0] / cold[0]:.2f}×)"
    )


def fresh_humans(name: str) -> dict:
    from compdesign.model.problem import SWEEPABLE
    from compdesign.model.ranges import SampleSpace, load_ranges

    rng = load_ranges(name, SWEEPABLE)
    return SampleSpace(rng.name, rng.parameters, "sobol", samples=FRESH_SAMPLES, seed=FRESH_SEED).table()


def judged(problem, spec, comp, fresh: dict) -> dict:
    from compdesign.optimize.robust import population_check

    p = population_check(problem, spec, comp, fresh)
    nominal = population_check(
        problem, spec, comp, {k: np.array([float(problem.data[k.split(".")[0]][k.split(".")[1]])]) for k in fresh}
    )["band_min_hz"]
    return {**p, "nominal_band_hz": nominal}


def load() -> str:
    return f"(load {os.getloadavg()[0]:.1f})"


def row(label: str, p: dict, seconds: float | None = None) -> str:
    t = f"{seconds:6.1f} s" if seconds is not None else " " * 8
    return (
        f"  {label:34s} {t} stable {p['fraction_stable']:6.1%} margins {p['fraction_meeting_constraints']:6.1%}"
        f"  p5 {p['band_p5_hz']:5.2f}  p25 {p['band_p25_hz']:5.2f}  median {p['band_median_hz']:5.2f}  min "
        f"{p['band_min_hz']:5.2f}  nominal {p['nominal_band_hz']:5.1f} Hz"
    )


#: the robust design of the previous search (the scenario-exchange NLP, then a polish on half of the
#: scenarios; scenario seed 0), the committed design before the tied grid and the halves objective
PREVIOUS_ROBUST = (9.99988487113613, (26.92689496819896, 26.92689496819896), (98.73468885917126, 98.73468885917126))


def best_nominal(problem, spec, request, seed: int):
    """The best, on the scenarios, of nominal designs for humans drawn from the range widened ×/÷ WIDEN."""
    from compdesign.model.problem import SWEEPABLE
    from compdesign.model.ranges import load_ranges
    from compdesign.optimize.backends import auto
    from compdesign.optimize.robust import population_check

    rng = load_ranges(request["range"], SWEEPABLE)
    gen = np.random.default_rng(seed)
    best, best_key = None, None
    for _ in range(NOMINAL_HUMANS):
        sets = [
            f"{p.key}={np.exp(gen.uniform(np.log(p.low / WIDEN), np.log(p.high * WIDEN))):.6g}" for p in rng.parameters
        ]
        theta, _ = auto.run(problem.with_overrides(sets), spec)
        c = spec.compensator(theta)
        s = population_check(problem, spec, c, request["scenarios"])
        key = (s["fraction_meeting_constraints"], s["band_p5_hz"])
        if best_key is None or key > best_key:
            best, best_key = c, key
    return best


def section_quality(args) -> None:
    from compdesign import load_problem
    from compdesign.model.compensator import Compensator
    from compdesign.optimize import design
    from compdesign.optimize.robust import scenario_request
    from compdesign.optimize.spec import DesignSpec

    phi = load_problem("phi")
    spec = DesignSpec.from_problem(phi, "closed")
    fresh = fresh_humans("thesis-neighbourhood")
    print(
        f"\nquality, phi, closed, thesis-neighbourhood, 64 scenarios; {FRESH_SAMPLES} fresh humans "
        f"(seed {FRESH_SEED}); required p5 ≥ 6.2 Hz (target 6.5), min ≥ 2.4 Hz, 100 % margins, nominal ≥ 50 Hz"
    )
    for seed in args.seeds:
        request = scenario_request(phi, "thesis-neighbourhood", 64, 1000, seed)
        print(f" scenario seed {seed}")
        t0 = time.perf_counter()
        result = design(phi, "closed", robust=request, seed=seed)
        t_robust = time.perf_counter() - t0
        print(row("robust design", judged(phi, spec, result.compensator, fresh), t_robust), load())
        print(row("previous robust design (seed 0)", judged(phi, spec, Compensator(*PREVIOUS_ROBUST), fresh)))
        t0 = time.perf_counter()
        nom = best_nominal(phi, spec, request, seed)
        print(row(f"best of {NOMINAL_HUMANS} nominal designs", judged(phi, spec, nom, fresh), time.perf_counter() - t0))


def section_literature(args) -> None:
    from compdesign import load_problem
    from compdesign.optimize import design
    from compdesign.optimize.robust import scenario_request
    from compdesign.optimize.spec import DesignSpec

    phi = load_problem("phi")
    spec = DesignSpec.from_problem(phi, "closed")
    fresh = fresh_humans("literature")
    print(f"\nliterature, --coverage 0.75, 256 scenarios; {FRESH_SAMPLES} fresh humans (seed {FRESH_SEED})")
    ch2 = judged(phi, spec, phi.reference("closed"), fresh)
    print(row("thesis C_h2", ch2))
    for seed in args.seeds:
        request = scenario_request(phi, "literature", 256, 1000, seed, coverage=0.75)
        t0 = time.perf_counter()
        result = design(phi, "closed", robust=request, seed=seed)
        p = judged(phi, spec, result.compensator, fresh)
        print(row(f"robust, scenario seed {seed}", p, time.perf_counter() - t0))
        ok = (
            p["fraction_stable"] == 1
            and p["fraction_meeting_constraints"] >= 0.75
            and p["band_p5_hz"] >= ch2["band_p5_hz"]
            and p["band_median_hz"] >= ch2["band_median_hz"]
            and max(p["band_p5_hz"] / ch2["band_p5_hz"], p["band_median_hz"] / ch2["band_median_hz"]) >= 1.2
        )
        bound, own = result.robust["scenario_bound"], result.robust["fresh_sample"]
        print(
            f"    dominates C_h2: {'yes' if ok else 'NO'} (p5 {p['band_p5_hz'] / ch2['band_p5_hz'] - 1:+.1%}, median "
            f"{p['band_median_hz'] / ch2['band_median_hz'] - 1:+.1%}); {256 - bound['discarded']} of 256 scenarios "
            f"keep the margins, scenario bound ε = {bound['epsilon']:.3f} at confidence {1 - bound['beta']:g}; its own "
            f"fresh sample: coverage ≥ {own['coverage_lower_bound']:.1%} at confidence {own['coverage_confidence']:g}"
        )


#: the fresh samples of the frontier (as ``sweep evaluate --samples 4000 --seed S``) and the steps along its line
FRONTIER_SAMPLES, FRONTIER_SEEDS = 4000, (7, 11, 13)
FRONTIER_STEPS = (0.0, 0.02, 0.04, 0.06, 0.1, 0.2, 0.3, 0.5, 1.0)


def swept(problem, spec, comp, values: dict) -> dict:
    """Fraction stable, fraction within the margins, band p5 and median [Hz] as ``sweep evaluate`` reports them."""
    from compdesign.analysis.evaluation import Evaluator
    from compdesign.optimize.result import CONSTRAINT_SLACK
    from compdesign.sweep.run import percentiles

    n, parts = len(next(iter(values.values()))), []
    for s in range(0, n, 500):
        part = {k: np.asarray(v)[s : s + 500] for k, v in values.items()}
        parts.append(Evaluator.for_values(problem, spec.arch, "discrete", part).population(comp))
    band, gm, pm, stable = (
        np.concatenate([getattr(m, f) for m in parts]) for f in ("band_hz", "gm_db", "pm_deg", "stable")
    )
    within = stable & (np.abs(gm) >= spec.min_gm_db - CONSTRAINT_SLACK) & (pm >= spec.min_pm_deg - CONSTRAINT_SLACK)
    q = percentiles(band)
    return {"stable": float(stable.mean()), "within": float(within.mean()), "p5": q["p5"], "median": q["median"]}


def section_frontier(args) -> None:

    from compdesign import load_problem
    from compdesign.model.problem import SWEEPABLE
    from compdesign.model.ranges import SampleSpace, load_ranges
    from compdesign.optimize import design
    from compdesign.optimize.robust import scenario_request

    phi = load_problem("phi")
    result = design(phi, "closed", robust=scenario_request(phi, "literature", 256, 1000, 0, coverage=0.75))
    spec, rng = result.spec, load_ranges("literature", SWEEPABLE)
    samples = {
        seed: SampleSpace(rng.name, rng.parameters, "sobol", samples=FRONTIER_SAMPLES, seed=seed).table()
        for seed in FRONTIER_SEEDS
    }
    ch2 = {seed: swept(phi, spec, phi.reference("closed"), v) for seed, v in samples.items()}
    print(f"\nfrontier, literature, --coverage 0.75 (scenario seed 0) on {FRONTIER_SAMPLES} fresh humans per sample")
    for seed, p in ch2.items():
        o = swept(phi, spec, result.compensator, samples[seed])
        print(
            f"  seed {seed:3d}: design stable {o['stable']:6.1%} within margins {o['within']:6.1%} p5 {o['p5']:.3f} Hz "
            f"({o['p5'] / p['p5'] - 1:+.1%}) median {o['median']:.3f} Hz ({o['median'] / p['median'] - 1:+.1%}); "
            f"C_h2 stable {p['stable']:6.1%} within {p['within']:6.1%} p5 {p['p5']:.3f} median {p['median']:.3f} Hz"
        )
    val = result.robust["validation"]
    print(
        f"  validation stage ({val['samples']} humans, seed {val['seed']}): step {val['chosen_step']:g} toward the "
        f"coverage-{val['direction_coverage']:g} design, bound met: {val['bound_met']}"
    )

    def theta(c: dict) -> np.ndarray:
        return np.log([c["gain"], *sorted(c["zeros"]), *sorted(c["poles"])])

    a, b = theta(val["search_design"]), theta(val["direction_design"])
    print(
        "  the search's design toward that design: step, least over the samples of (within margins, p5 gain, median gain)"
    )
    for step in FRONTIER_STEPS:
        comp = spec.compensator((1 - step) * a + step * b)
        got = [(swept(phi, spec, comp, v), ch2[seed]) for seed, v in samples.items()]
        print(
            f"  {step:4.2f}: stable {min(o['stable'] for o, _ in got):6.1%} within {min(o['within'] for o, _ in got):6.1%}"
            f"  p5 {min(o['p5'] / p['p5'] for o, p in got) - 1:+6.1%}  median {min(o['median'] / p['median'] for o, p in got) - 1:+6.1%}"
        )


def cpu_wall(run) -> tuple[float, float]:
    """Wall and child-process CPU time [s] of one ``run()``."""
    import resource

    c0, t0 = resource.getrusage(resource.RUSAGE_CHILDREN), time.perf_counter()
    run()
    c1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    return time.perf_counter() - t0, (c1.ru_utime + c1.ru_stime) - (c0.ru_utime + c0.ru_stime)


def section_coverage(args) -> None:
    import os

    base = ("--axis", "phi", "--arch", "closed", "--robust", "literature")
    print("\ncoverage curve, literature, 256 scenarios, end to end (start-up, 1000 fresh humans per point, files)")
    for _ in range(args.repeat):
        load = os.getloadavg()[0]
        one = cpu_wall(lambda: cli("design", *base, "--coverage", "0.75"))
        curve = cpu_wall(lambda: cli("tradeoff", *base, "--vary", "coverage=0.5:1.0:6"))
        print(
            f"  load {load:4.1f}: one design {one[0]:6.1f} s wall ({one[1]:5.1f} s CPU); 6-point curve "
            f"{curve[0]:6.1f} s wall ({curve[1]:5.1f} s CPU, {curve[1] / one[1]:.1f}× the design); required ≤ 30 s: "
            f"{'met' if curve[0] <= 30 else 'NOT met'}"
        )


SECTIONS = {
    "speed": section_speed,
    "quality": section_quality,
    "literature": section_literature,
    "frontier": section_frontier,
    "coverage": section_coverage,
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeat", type=int, default=2, help="runs per timing; the best is reported (default 2)")
    ap.add_argument(
        "--seeds",
        type=lambda t: [int(v) for v in t.split(",")],
        default=[0, 1, 2],
        help="scenario seeds of the quality sections (default 0,1,2)",
    )
    run_sections(ap, SECTIONS)


if __name__ == "__main__":
    main()
