"""Design backends against the differential-evolution baseline, in one process.

    python benchmarks/bench_design.py [--quick]

For the phi axis, open and closed, with the default constraints, it runs:

* the baseline: differential evolution (the scipy backend) with population 30
  and 300 generations on the exact metrics, the run the issue's targets quote,
  vectorised (one batch per generation, our scipy backend: the ratios are against
  it); and the same run as scipy's default DE (one candidate per call, immediate
  updating: the classic algorithm, which the issue's ~16 s resembles);
* every backend through :func:`compdesign.optimize.design`: auto cold (first
  design of the process, NLP built) and warm (NLP cached), casadi, cvxpy;

and prints the verified band (exact discrete loop, dense grid), GM, PM, peak
gain, wall time and the time ratio against the baseline. A second table sets
the constraints to the thesis compensators' own discrete margins and peak gain
(designing on the exact discrete loop with no margin guards, so that the thesis's
compensator is itself feasible) and compares the band with the thesis's.
"""

from __future__ import annotations

import argparse
import time

from compdesign import evaluate, load_problem
from compdesign.model.compensator import peak_gain
from compdesign.optimize import design
from compdesign.optimize.backends import casadi as casadi_backend

BEST_KNOWN_HZ = {"open": 11.25, "closed": 59.4}


def timed(fn):
    t0 = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t0


def row(label, r, seconds, baseline_s, best=None):
    v = r.verification
    share = f"{r.band_hz / best:7.1%}" if best else "       "
    ratio = f"{seconds / baseline_s:6.3f}" if baseline_s else "     -"
    print(
        f"  {label:18s} band {r.band_hz:8.3f} Hz {share}  GM {v['gm_db']:6.2f} dB  PM {v['pm_deg']:7.2f}°  "
        f"peak {v['peak_gain_db']:6.2f} dB  {'verified' if r.verified else 'NOT VERIFIED'}  "
        f"{seconds:7.3f} s  ×{ratio} of DE"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument(
        "--quick", action="store_true", help="baseline with 60 generations instead of 300, and no scipy-default DE run"
    )
    args = ap.parse_args()
    phi = load_problem("phi")
    gens = 60 if args.quick else 300
    for arch in ("open", "closed"):
        print(f"\nphi · {arch} · default constraints (best known {BEST_KNOWN_HZ[arch]} Hz)")
        de, t_de = timed(lambda: _de(phi, arch, gens, vectorized=True))
        row(f"DE pop30×{gens}", de, t_de, t_de, BEST_KNOWN_HZ[arch])
        if not args.quick:
            classic, t_classic = timed(lambda: _de(phi, arch, gens, vectorized=False))
            row("  scipy default DE", classic, t_classic, t_de, BEST_KNOWN_HZ[arch])
        casadi_backend._DESIGNERS.clear()
        cold, t_cold = timed(lambda: design(phi, arch))
        row("auto (cold)", cold, t_cold, t_de, BEST_KNOWN_HZ[arch])
        warm, t_warm = timed(lambda: design(phi, arch))
        row("auto (warm)", warm, t_warm, t_de, BEST_KNOWN_HZ[arch])
        for backend in ("casadi", "cvxpy"):
            r, t = timed(lambda: design(phi, arch, backend=backend))
            row(backend, r, t, t_de, BEST_KNOWN_HZ[arch])
        if not args.quick:
            print(
                f"  auto against scipy's default DE ({t_classic:.1f} s, one candidate per call, immediate "
                f"updating): cold ×{t_cold / t_classic:.4f}, warm ×{t_warm / t_classic:.4f}"
            )

    print("\nconstraints set to the thesis compensators' own discrete margins and peak gain")
    for arch, seed_band in (("open", 4.6), ("closed", 35.6)):
        ref = phi.reference(arch)
        disc = evaluate(phi, arch, ref).loops["discrete"]
        pk = 20 * __import__("numpy").log10(peak_gain(*ref.arrays())[0][0])
        # on the exact discrete loop and without design guards, so that the thesis's design is itself feasible
        r, t = timed(
            lambda: design(
                phi,
                arch,
                loop="discrete",
                gm_guard_db=0.0,
                pm_guard_deg=0.0,
                min_gm_db=float(abs(disc.gm_db[0])) - 1e-6,
                min_pm_deg=float(disc.pm_deg[0]) - 1e-6,
                max_gain_db=float(pk) + 1e-6,
            )
        )
        print(
            f"  {arch:6s} seed C: band {disc.band_hz[0]:.3f} Hz (published {seed_band} Hz), GM "
            f"{disc.gm_db[0]:.2f} dB, PM {disc.pm_deg[0]:.2f}°, peak {pk:.2f} dB"
        )
        row(f"auto, {arch}", r, t, None)
        print(
            f"           compensator {r.compensator.zpk_string()}; band {r.band_hz / disc.band_hz[0]:.3f}× the thesis's"
        )


def _de(phi, arch, gens, vectorized):
    """One DE run of population 30 on the exact metrics, finalised like every design."""
    from compdesign.optimize.backends import scipy as scipy_backend
    from compdesign.optimize.result import finalize
    from compdesign.optimize.spec import DesignSpec

    spec = DesignSpec.from_problem(phi, arch)
    theta, stats = scipy_backend.run(phi, spec, maxiter=gens, vectorized=vectorized)
    return finalize(phi, "phi", spec, "scipy", theta, stats, {})


if __name__ == "__main__":
    main()
