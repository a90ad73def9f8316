"""Space-filling screening of the parameter box, shared by the backends.

A randomly shifted Halton sample of θ = ln[K, z…, p…] over the box (low
discrepancy, seeded; it avoids importing scipy.stats, which alone takes about a
second), plus the problem's reference compensator and the uncompensated loop when
they fit, is assessed exactly in one batch. The best distinct candidates seed
the local searches.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .spec import Assessment, DesignSpec, assess, design_evaluator

#: default screening sample
SCREEN_SAMPLES = 1024
PRIMES = (2, 3, 5, 7, 11, 13, 17, 19, 23, 29, 31, 37, 41, 43, 47)
#: starts closer than this in θ (sections sorted by zero) count as one
MIN_START_DISTANCE = 0.5


@dataclass(frozen=True)
class Screen:
    """Screened candidates: θ (N, 1 + 2n) and their exact assessment on the design loop."""

    theta: np.ndarray
    assessment: Assessment

    def starts(self, count: int) -> np.ndarray:
        """Up to ``count`` distinct candidates, best merit first: (k, 1 + 2n)."""
        order = np.argsort(self.assessment.merit(), kind="stable")
        chosen: list[np.ndarray] = []
        for i in order:
            key = canonical(self.theta[i])
            if all(np.linalg.norm(key - canonical(c)) >= MIN_START_DISTANCE for c in chosen):
                chosen.append(self.theta[i])
            if len(chosen) == count:
                break
        return np.array(chosen)


def canonical(theta: np.ndarray) -> np.ndarray:
    """θ with its sections sorted by zero (sections commute)."""
    n = (theta.size - 1) // 2
    order = np.argsort(theta[1 : 1 + n])
    return np.concatenate([theta[:1], theta[1 : 1 + n][order], theta[1 + n :][order]])


def halton(count: int, dim: int, seed: int) -> np.ndarray:
    """Halton points in [0, 1)^dim with a seeded Cranley–Patterson shift: (count, dim)."""
    if dim > len(PRIMES):
        raise ValueError(f"halton: at most {len(PRIMES)} dimensions")
    idx = np.arange(1, count + 1)
    out = np.zeros((count, dim))
    for j, base in enumerate(PRIMES[:dim]):
        k, f = idx.copy(), 1.0
        while np.any(k > 0):
            f /= base
            out[:, j] += f * (k % base)
            k //= base
    return (out + np.random.default_rng(seed).random(dim)) % 1.0


def screen(problem, spec: DesignSpec, samples: int = SCREEN_SAMPLES) -> Screen:
    """Assess a seeded Sobol sample of the box (plus the reference designs) on the design loop."""
    lo, hi = spec.log_bounds()
    theta = lo + halton(samples, spec.dim, spec.seed) * (hi - lo)
    extra = []
    for _, comp in problem.references:
        if comp.sections == spec.sections:
            extra.append(np.clip(spec.theta(comp), lo, hi))
    flat = np.full(spec.dim, np.log(np.sqrt(spec.root_bounds_rad_s[0] * spec.root_bounds_rad_s[1])))
    flat[0] = np.clip(0.0, lo[0], hi[0])  # K = 1 with z = p: the uncompensated loop
    extra.append(flat)
    theta = np.vstack([theta, *extra])
    return Screen(theta, assess(design_evaluator(problem, spec), spec, theta))
