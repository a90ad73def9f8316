"""Space-filling screening of the parameter box, shared by the backends.

A randomly shifted Halton sample of θ = ln[K, z…, p…] over the box (low
discrepancy, seeded; it avoids importing scipy.stats, which alone takes about a
second), the same roots with K at the peak-gain limit, a grid of equal-section designs,
and the problem's reference compensator and the uncompensated loop when they fit, are assessed
exactly in one batch. Distinct candidates covering the root orderings seed the
local searches.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from compdesign.model.compensator import peak_gain
from compdesign.model.sampling import halton
from compdesign.optimize.spec import Assessment, DesignSpec, assess, design_evaluator

if TYPE_CHECKING:
    from compdesign.model.problem import Problem

#: default screening sample
SCREEN_SAMPLES = 1024
#: starts closer than this in θ (sections sorted by zero) count as one
MIN_START_DISTANCE = 0.5
#: grid of the equal-section family per axis, and how many of them always start
EQUAL_GRID, EQUAL_STARTS = 24, 3


@dataclass(frozen=True)
class Screen:
    """Screened candidates: θ (N, 1 + 2n), their exact assessment on the design loop, and
    how many of the first rows are equal-section candidates (:func:`equal_sections`)."""

    theta: np.ndarray
    assessment: Assessment
    n_equal: int = 0

    def starts(self, count: int) -> tuple[np.ndarray, np.ndarray]:
        """Up to ``count`` distinct candidates (k, 1 + 2n), and which are equal-section ones (k,).

        Local searches from different orderings of the roots (which zero lies
        below which pole: lead or lag sections, and in which order) end in
        different basins. The first picks are the best equal-section candidates,
        then the best candidate of each ordering, best ordering first; the rest
        are the best remaining by merit.
        """
        merit = self.assessment.merit()
        order = np.argsort(merit, kind="stable")
        keys = canonical(self.theta)
        patterns = root_patterns(keys)
        first_of: dict[bytes, int] = {}
        for i in order.tolist():
            first_of.setdefault(patterns[i].tobytes(), i)
        equal = [i for i in order.tolist() if i < self.n_equal][:EQUAL_STARTS]
        lead = equal + [i for i in first_of.values() if i not in equal]
        taken = set(lead)
        ranked = lead + [i for i in order.tolist() if i not in taken]
        chosen: list[int] = []
        for i in ranked:
            if all(np.linalg.norm(keys[i] - keys[c]) >= MIN_START_DISTANCE for c in chosen):
                chosen.append(i)
            if len(chosen) == count:
                break
        return self.theta[chosen], np.array(chosen) < self.n_equal


def distinct_best(candidates: np.ndarray, merit: np.ndarray, count: int) -> list[int]:
    """Indices of up to ``count`` candidates (N, d), best ``merit`` (N,) first, each farther
    than ``MIN_START_DISTANCE`` in θ from every one chosen before it."""
    chosen: list[int] = []
    for i in np.argsort(merit, kind="stable"):
        if all(np.linalg.norm(candidates[i] - candidates[j]) > MIN_START_DISTANCE for j in chosen):
            chosen.append(int(i))
        if len(chosen) == count:
            break
    return chosen


def root_patterns(keys: np.ndarray) -> np.ndarray:
    """The ordering of the roots along the frequency axis of each :func:`canonical` θ (N, 1 + 2n):
    (N, 2n) bool, True where a pole comes."""
    n = (keys.shape[-1] - 1) // 2
    return np.argsort(keys[:, 1:], axis=-1, kind="stable") >= n


def canonical(theta: np.ndarray) -> np.ndarray:
    """θ (N, 1 + 2n) with the sections of each row sorted by zero (sections commute)."""
    n = (theta.shape[-1] - 1) // 2
    order = np.argsort(theta[:, 1 : 1 + n], axis=-1)
    zeros = np.take_along_axis(theta[:, 1 : 1 + n], order, axis=-1)
    poles = np.take_along_axis(theta[:, 1 + n :], order, axis=-1)
    return np.concatenate([theta[:, :1], zeros, poles], axis=-1)


def screen(problem: Problem, spec: DesignSpec, samples: int = SCREEN_SAMPLES) -> Screen:
    """Assess a seeded Halton sample of the box (plus the reference designs) on the design loop."""
    lo, hi = spec.log_bounds()
    theta = lo + halton(samples, spec.dim, spec.seed) * (hi - lo)
    if spec.max_gain_db is not None:
        # the same roots with K raised to the peak-gain limit: band-optimal designs spend it
        g, z, p = spec.unpack(theta)
        saturated = theta.copy()
        saturated[:, 0] = np.clip(
            np.log(10 ** (spec.max_gain_db / 20) / peak_gain(np.ones_like(g), z, p)[0]), lo[0], hi[0]
        )
        theta = np.vstack([theta, saturated])
    extra = []
    for _, comp in problem.references:
        if comp.sections == spec.sections:
            extra.append(np.clip(spec.theta(comp), lo, hi))
    flat = np.full(spec.dim, np.log(np.sqrt(spec.root_bounds_rad_s[0] * spec.root_bounds_rad_s[1])))
    flat[0] = np.clip(0.0, lo[0], hi[0])  # K = 1 with z = p: the uncompensated loop
    extra.append(flat)
    theta = np.vstack([theta, *extra])
    equal = equal_sections(spec)
    return Screen(
        np.vstack([equal, theta]),
        assess(design_evaluator(problem, spec), spec, np.vstack([equal, theta])),
        equal.shape[0],
    )


def equal_sections(spec: DesignSpec) -> np.ndarray:
    """Compensators of n identical sections (z, p) on a log grid, K at the peak-gain limit (or 1).

    Band-optimal designs are often of this kind (a double lead at full gain), and
    its basin is narrow for a local search started elsewhere. (EQUAL_GRID², 1 + 2n).
    """
    lo, hi = spec.log_bounds()
    n = spec.sections
    r = np.linspace(lo[1], hi[1], EQUAL_GRID)
    zz, pp = (m.ravel() for m in np.meshgrid(r, r))
    theta = np.column_stack([np.zeros_like(zz), np.repeat(zz[:, None], n, 1), np.repeat(pp[:, None], n, 1)])
    if spec.max_gain_db is not None:
        g, z, p = spec.unpack(theta)
        theta[:, 0] = np.log(10 ** (spec.max_gain_db / 20) / peak_gain(np.ones_like(g), z, p)[0])
    theta[:, 0] = np.clip(theta[:, 0], lo[0], hi[0])
    return theta
