"""Two-level frequency grids: coarse intervals, each subdivided into dense points.

A band or margin read off a coarse grid can be exploited by an optimiser: a
narrow excursion between two grid points breaks the ±3 dB corridor unseen. The
evaluation therefore works on intervals. For each coarse interval it bounds the
response over the whole interval (:mod:`.metrics`): the compensator part
analytically, the compensator-independent part from its dense samples. Only the
intervals the bounds cannot clear are evaluated on their dense points, and
crossings found there are refined by root-finding on the exact response.

The grid is logarithmic, with extra coarse points clustered at lightly damped
poles and zeros of the compensator-independent part of the loop (lead/lag
sections have real roots and create no narrow feature).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: default coarse density [intervals per decade] and subdivision of each interval
POINTS_PER_DECADE = 16
SUBDIVISIONS = 6
#: modes damped less than this get a cluster of coarse points
CLUSTER_DAMPING = 0.3
#: coarse points per cluster and their half-width in damping widths
CLUSTER_POINTS = 9
CLUSTER_HALF_WIDTH = 4.0


@dataclass(frozen=True)
class IntervalGrid:
    """Coarse intervals with their dense points.

    Attributes
    ----------
    omega : (G, K, m + 1) [rad/s]
        Dense points of each of the K coarse intervals, endpoints included:
        ``omega[:, k, 0]`` and ``omega[:, k, m]`` are the coarse points k, k + 1.
    """

    omega: np.ndarray

    @property
    def coarse(self) -> np.ndarray:
        """The K + 1 coarse points (G, K + 1) [rad/s]."""
        return np.concatenate([self.omega[:, :, 0], self.omega[:, -1:, -1]], axis=1)

    @property
    def points(self) -> int:
        """Distinct frequencies per row: K·m + 1."""
        return self.omega.shape[1] * (self.omega.shape[2] - 1) + 1

    def flat(self) -> np.ndarray:
        """All distinct dense points in order, (G, K·m + 1) [rad/s]."""
        return np.concatenate([self.omega[:, :, :-1].reshape(self.omega.shape[0], -1), self.omega[:, -1:, -1]], axis=1)


def log_grid_hz(f_lo_hz: float, f_hi_hz: float, points_per_decade: int) -> np.ndarray:
    """Logarithmic grid from ``f_lo_hz`` to ``f_hi_hz`` inclusive: (F,) [Hz]."""
    decades = np.log10(f_hi_hz / f_lo_hz)
    count = max(int(np.ceil(decades * points_per_decade)) + 1, 2)
    return np.logspace(np.log10(f_lo_hz), np.log10(f_hi_hz), count)


def build_grid(
    f_lo_hz: float,
    f_hi_hz: float,
    modes: np.ndarray,
    points_per_decade: int = POINTS_PER_DECADE,
    subdivisions: int = SUBDIVISIONS,
    include_hz: tuple[float, ...] = (),
) -> IntervalGrid:
    """Interval grid over [f_lo_hz, f_hi_hz] with clusters at lightly damped modes.

    Parameters
    ----------
    f_lo_hz, f_hi_hz : range [Hz], both included
    modes : (G, M) complex
        Poles and zeros [rad/s] of the compensator-independent loop, one row per
        plant. Every row gets the same number of points, so the grids of a batch of
        plants stack; unused cluster slots collapse onto ``f_lo_hz``.
    points_per_decade : coarse intervals per decade
    subdivisions : dense points per coarse interval (m)
    include_hz : frequencies [Hz] that must be coarse points (the band's lower edge)
    """
    lo, hi = 2 * np.pi * f_lo_hz, 2 * np.pi * f_hi_hz
    base = 2 * np.pi * np.concatenate([log_grid_hz(f_lo_hz, f_hi_hz, points_per_decade), include_hz])
    modes = np.atleast_2d(modes)
    wn = np.abs(modes)
    zeta = np.where(wn > 0, -modes.real / np.where(wn > 0, wn, 1.0), 1.0)
    light = (np.abs(zeta) < CLUSTER_DAMPING) & (wn > lo) & (wn < hi)
    width = np.clip(np.abs(zeta), 1e-6, CLUSTER_DAMPING)
    u = np.linspace(-CLUSTER_HALF_WIDTH, CLUSTER_HALF_WIDTH, CLUSTER_POINTS)
    # the lightly damped modes first, so that every row keeps the same number of
    # cluster points; rows with fewer light modes repeat f_lo_hz (zero-width intervals)
    order = np.argsort(~light, axis=1, kind="stable")
    keep = int(light.sum(axis=1).max(initial=0))
    rows = np.arange(modes.shape[0])[:, None]
    wn, width, light = (x[rows, order][:, :keep] for x in (wn, width, light))
    cluster = np.where(light[..., None], wn[..., None] * np.exp(width[..., None] * u), lo)
    coarse = np.concatenate(
        [np.broadcast_to(base, (modes.shape[0], base.size)), np.clip(cluster.reshape(modes.shape[0], -1), lo, hi)],
        axis=1,
    )
    coarse = np.sort(coarse, axis=1)
    t = np.linspace(0.0, 1.0, subdivisions + 1)
    log_a, log_b = np.log(coarse[:, :-1, None]), np.log(coarse[:, 1:, None])
    dense = np.exp(log_a + (log_b - log_a) * t)
    dense[:, :, 0], dense[:, :, -1] = coarse[:, :-1], coarse[:, 1:]
    return IntervalGrid(dense)
