"""Transparency band and stability margins on interval grids, with certified bounds.

The response of a compensated loop is C·X, where X (G_m, G_m', Z_e·G_m·Y_h, …)
does not depend on the compensator and C = K·∏(jΩ + z_i)/(jΩ + p_i) with Ω = ω
on continuous loops and the bilinear warp Ω = (2/T)·tan(ωT/2) on discrete ones.

On each coarse interval [Ω_a, Ω_b] of an :class:`~compdesign.analysis.grid.IntervalGrid`:

* each root factor |jΩ + r| is monotone in Ω, so |C|² lies between the products
  of the per-section endpoint extremes;
* each root factor's phase atan(Ω/r) rises by atan((Ω_b − Ω_a)·r/(r² + Ω_aΩ_b))
  ≤ (Ω_b − Ω_a)·r/(r² + Ω_aΩ_b), and a section's phase, the difference of its zero's
  and its pole's, moves by at most the larger rise: this bounds how far ∠C can move;
* |X| and ∠X are bounded by their dense samples, computed once per problem;
* for a block of compensators, a section's phase at Ω_a lies between its values at the
  block's extreme zero and pole (it falls with z and rises with p): one test per interval
  and block of rows clears, before any row's C is computed, the intervals where no row's ∠L
  can come near −180° (:func:`_phase_candidates`).

A transparency that is affine in C, a·C + b (the impedance definition,
:func:`~compdesign.analysis.loops.impedance_factors`), is bounded by the triangle inequality:
| |a||C| − |b| | ≤ |a·C + b| ≤ |a||C| + |b|, each factor by its own interval bounds.

An interval whose bounds clear the ±3 dB corridor, |L| = 1 or ∠L = −180° holds
no crossing. Only the others are evaluated on their dense points, and crossings
found there are refined by root-finding on the exact response, so figures do not
depend on the grid once its dense points resolve X. A batch of a few compensators is
searched on every dense point instead (:func:`searches`): the same brackets, for less
than the tests' fixed cost.

Conventions (docs/references.md §1, MATLAB ``allmargin``):

* L is closed with negative feedback;
* at each gain crossover |L| = 1: PM = 180° + ∠L, wrapped to (−180°, 180°];
* at each phase crossover ∠L = −180°: GM = −20·log10|L| [dB], signed, so that a
  gain-reduction margin shows as negative; where L passes through zero on the jω axis
  (a hold's zero), ∠L jumps by π and no crossover is counted: a bracket across a hold's
  known zero is split there (:meth:`CrossingSearch.split_at_axis_zeros`), any other is
  refined and dropped where L is not real (``PHASE_ROOT_TOL``);
* the summary is the smallest PM and the GM of smallest magnitude.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace
from functools import cached_property

import numpy as np
import numpy.typing as npt

from compdesign.model import compensator as comp_mod

#: ``exact(rows (M,), omega (M,)) -> (M,) complex``: the response at arbitrary points
Exact = Callable[[np.ndarray, np.ndarray], np.ndarray]
#: ``h(sel (K,), omega (K,)) -> (K,) float``: functions ``sel`` of a root refinement at ``omega`` [rad/s]
Functions = Callable[[np.ndarray, np.ndarray], np.ndarray]

#: masks of at least this many elements take the flat way of :func:`_nonzero_2d`
NONZERO_FLAT_SIZE = 1024
#: iterations of the bracketing root refinement (Illinois); converges to ~1e-13
REFINE_ITERATIONS = 40
REFINE_RTOL = 1e-13
#: relative offsets (in log-frequency) of the probes :func:`refine_roots` evaluates on both
#: sides of each iterate; the smallest is below REFINE_RTOL, so that it closes a bracket
REFINE_PROBES = np.array([4e-14, 1e-11, 1e-9, 1e-7, 1e-5])
#: the offsets of the points of one bracket in a call of h: −p_1, +p_1, −p_2, +p_2, …, then x itself (0)
_PROBE_OFFSETS = np.append(np.stack([-REFINE_PROBES, REFINE_PROBES], axis=1).ravel(), 0.0)
#: at most this many brackets are refined in Python floats (:func:`_refine_few`): for a few roots a
#: numpy call on arrays of a few elements costs more than the arithmetic it does
REFINE_FEW = 4
#: a refined phase crossover is kept where |Im L| ≤ PHASE_ROOT_TOL·|L|: at the crossings of the
#: negative real axis it is below 1e-10; a zero of L on the jω axis (the Padé hold's at √42/T,
#: the exact hold's at multiples of 1/T) refines to a jump of ∠L by π, where it stays near the
#: sine of ∠L beside the zero (0.02–0.97 seen)
PHASE_ROOT_TOL = 1e-6
#: a phase bracket across a zero of L on the jω axis is split into the sides at ω0·(1 ∓ this)
#: (:meth:`CrossingSearch.split_at_axis_zeros`): close enough that no crossover lies between, far
#: enough that |L| there is well above the round-off of L near its zero
AXIS_ZERO_OFFSET = 1e-9
#: the probes are evaluated while at most this many brackets are open: for a large batch a call's
#: cost grows with its points, and plain Illinois steps are cheaper
REFINE_PROBE_LIMIT = 64
#: a batch with at most this many dense points in all (rows × points per row) is searched on every
#: dense point instead of through the interval tests (:func:`searches`): for a few rows the tests' fixed
#: cost, some hundred numpy calls, is more than computing C everywhere (measured: faster up to 16 rows
#: of the default grid's 661 points, slower from 24)
DENSE_SEARCH_POINTS = 10_000
#: intervals the band search examines per pass over its pending rows (at least one per row): a
#: single compensator settles its band in one or two passes instead of one pass per interval
BAND_SCAN_INTERVALS = 16


def refine_roots(h: Functions, lo: np.ndarray, hi: np.ndarray, h_lo: np.ndarray, h_hi: np.ndarray) -> np.ndarray:
    """Roots of M scalar functions in brackets [lo, hi] with h(lo)·h(hi) ≤ 0, vectorised.

    Illinois (modified regula falsi) in log-frequency: superlinear, and it never
    leaves the bracket. While at most ``REFINE_PROBE_LIMIT`` brackets are open, each call also
    evaluates probes at x ± ``REFINE_PROBES``·max(1, |x|) around the new iterate x (clipped to
    the bracket); when one of them brackets the root with x, the tightest such one becomes the
    other end. The bracket then shrinks to the probe's offset at once, where Illinois would need
    more calls: for a few roots a call costs about the same for one point or a dozen. ``h(sel, omega)`` evaluates the functions with indices ``sel``
    (K,), non-decreasing, at ``omega`` (K,) [rad/s]; each index's iterate x comes last among
    its points. Returns (M,) [rad/s], the last iterate of each bracket. At most ``REFINE_FEW``
    brackets go through :func:`_refine_few`, the same steps in Python floats.
    """
    if lo.size <= REFINE_FEW:
        return _refine_few(h, lo, hi, h_lo, h_hi)
    a, b = np.log(lo), np.log(hi)
    fa, fb = np.array(h_lo, float), np.array(h_hi, float)
    everyone = np.arange(a.size)
    for _ in range(REFINE_ITERATIONS):
        still = np.abs(b - a) > REFINE_RTOL * np.maximum(1.0, np.abs(b))
        still &= fb != 0
        # no gathering while every bracket is open (most of the cost is overhead)
        whole = bool(still.all()) and a.size > 0
        if whole:
            active, aa, bb, ffa, ffb = everyone, a, b, fa, fb
        else:
            active = still.nonzero()[0]
            if not active.size:
                break
            aa, bb, ffa, ffb = a[active], b[active], fa[active], fb[active]
        left, right = np.minimum(aa, bb), np.maximum(aa, bb)
        x = bb - ffb * (bb - aa) / (ffb - ffa)
        np.minimum(np.maximum(x, left, out=x), right, out=x)
        if active.size > REFINE_PROBE_LIMIT:
            fx = np.asarray(h(active, np.exp(x)), float)
            close = np.zeros(x.size, bool)
            probe = probe_f = x  # unused where nothing closes
        else:
            points = x[:, None] + _PROBE_OFFSETS * np.maximum(1.0, np.abs(x))[:, None]
            np.minimum(np.maximum(points, left[:, None], out=points), right[:, None], out=points)
            f = np.asarray(h(active.repeat(_PROBE_OFFSETS.size), np.exp(points).ravel()), float)
            f = f.reshape(points.shape)
            fx = f[:, -1]
            # the tightest probe across which the sign changes: the first in the order of the offsets
            # (tightest first, the side below x before the one above)
            change = f[:, :-1] * fx[:, None] <= 0
            i, j = np.arange(x.size), change.argmax(axis=1)
            close = change[i, j]
            close &= fx != 0
            probe, probe_f = points[i, j], f[i, j]
        flip = fx * ffb < 0
        new_a = np.where(close, probe, np.where(flip, bb, aa))
        new_fa = np.where(close, probe_f, np.where(flip, ffb, 0.5 * ffa))
        if whole:
            a, fa, b, fb = new_a, new_fa, x, fx
        else:
            a[active], fa[active], b[active], fb[active] = new_a, new_fa, x, fx
    return np.exp(b)


def _refine_few(h: Functions, lo: np.ndarray, hi: np.ndarray, h_lo: np.ndarray, h_hi: np.ndarray) -> np.ndarray:
    """:func:`refine_roots` of a few brackets, its steps with probes done bracket by bracket in Python floats.

    The same operations in the same order, so the same roots to the bit; only the calls of ``h`` and
    the logarithms and exponentials are numpy's.
    """
    a, b = np.log(lo).tolist(), np.log(hi).tolist()
    fa, fb = np.asarray(h_lo, float).tolist(), np.asarray(h_hi, float).tolist()
    offsets = _PROBE_OFFSETS.tolist()
    per_bracket = len(offsets)
    for _ in range(REFINE_ITERATIONS):
        active = [i for i in range(len(a)) if abs(b[i] - a[i]) > REFINE_RTOL * max(1.0, abs(b[i])) and fb[i] != 0]
        if not active:
            break
        steps: list[float] = []
        points: list[float] = []
        for i in active:
            left, right = min(a[i], b[i]), max(a[i], b[i])
            x = min(max(b[i] - fb[i] * (b[i] - a[i]) / (fb[i] - fa[i]), left), right)
            scale = max(1.0, abs(x))
            steps.append(x)
            points.extend([min(max(x + off * scale, left), right) for off in offsets])
        sel = np.repeat(np.array(active), per_bracket)
        values = np.asarray(h(sel, np.exp(np.array(points))), dtype=np.float64).tolist()
        for n, (i, x) in enumerate(zip(active, steps)):
            f = values[n * per_bracket : (n + 1) * per_bracket]
            fx = f[-1]
            # the tightest probe across which the sign changes, in the order of the offsets
            j = next((k for k in range(per_bracket - 1) if f[k] * fx <= 0), None)
            if j is not None and fx != 0:
                a[i], fa[i] = points[n * per_bracket + j], f[j]
            elif fx * fb[i] < 0:
                a[i], fa[i] = b[i], fb[i]
            else:
                fa[i] = 0.5 * fa[i]
            b[i], fb[i] = x, fx
    return np.exp(np.array(b))


# --------------------------------------------------------------------------- factors
@dataclass(frozen=True)
class LoopFactors:
    """Compensator-independent data on an interval grid, computed once per problem.

    Attributes
    ----------
    omega : (G, K, m+1) dense points [rad/s]
    comp_omega : (G, K, m+1) the compensator's frequency variable Ω [rad/s]
    transparency : (G, K, m+1) complex, G_transp/C
    loop : (G, K, m+1) complex, L/C
    transparency_mag2 : (G, K, 2) min and max of |G_transp/C|² over each interval
    loop_mag2 : (G, K, 2) min and max of |L/C|² over each interval
    loop_phase_var : (G, K) max |∠(L/C) − ∠(L/C)(ω_k)| over each interval [rad]
    loop_phase : (G, K) ∠(L/C)(ω_k) at each interval's left end [rad], unwrapped
    offset : (G, K, m+1) complex or None, b of a transparency a·C + b (``transparency`` is a);
        None for the thesis definition (b = 0)
    offset_mag2 : (G, K, 2) min and max of |b|² over each interval, or None
    """

    omega: np.ndarray
    comp_omega: np.ndarray
    transparency: np.ndarray
    loop: np.ndarray
    transparency_mag2: np.ndarray
    loop_mag2: np.ndarray
    loop_phase_var: np.ndarray
    loop_phase: np.ndarray
    offset: np.ndarray | None = None
    offset_mag2: np.ndarray | None = None
    #: (ω_min, ω_cap) → :meth:`dense_band_points`
    _band_points: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    @classmethod
    def build(
        cls,
        omega: np.ndarray,
        comp_omega: np.ndarray,
        transparency: np.ndarray,
        loop: np.ndarray,
        offset: np.ndarray | None = None,
    ) -> LoopFactors:
        t2, l2 = np.abs(transparency) ** 2, np.abs(loop) ** 2
        phase = np.unwrap(np.angle(_flat(loop)), axis=1)
        k, m1 = loop.shape[1], loop.shape[2]
        idx = np.arange(k)[:, None] * (m1 - 1) + np.arange(m1)[None, :]
        ph = phase[:, idx]  # (G, K, m+1)
        var = _reduce_last(np.maximum, np.abs(ph - ph[:, :, :1]))
        return cls(
            omega,
            comp_omega,
            transparency,
            loop,
            _extremes(t2),
            _extremes(l2),
            var,
            ph[:, :, 0],
            offset,
            None if offset is None else _extremes(np.abs(offset) ** 2),
        )

    def with_transparency(self, transparency: np.ndarray, offset: np.ndarray | None = None) -> LoopFactors:
        """The same grid and L with another transparency a (and offset b), e.g. another definition's."""
        return replace(
            self,
            transparency=transparency,
            transparency_mag2=_extremes(np.abs(transparency) ** 2),
            offset=offset,
            offset_mag2=None if offset is None else _extremes(np.abs(offset) ** 2),
        )

    @cached_property
    def coarse_comp_omega(self) -> np.ndarray:
        """(G, K+1) Ω at the coarse points: each interval's left end, then the last right end [rad/s]."""
        return np.concatenate([self.comp_omega[:, :, 0], self.comp_omega[:, -1:, -1]], axis=1)

    def dense_band_points(self, omega_min: float, omega_cap: float) -> tuple[np.ndarray, np.ndarray]:
        """The dense points the band search examines, (G, F) bool, and the first of them, (G,) int.

        They are the points of the intervals :func:`_band_intervals` keeps, ends included; made once
        per band.
        """
        key = (omega_min, omega_cap)
        if key not in self._band_points:
            in_range = _band_intervals(self, omega_min, omega_cap)  # (G, K)
            m = self.omega.shape[2] - 1
            checked = np.zeros(self.dense.omega.shape, bool)
            checked[:, :-1] = in_range.repeat(m, axis=1)
            checked[:, m::m] |= in_range
            self._band_points[key] = (checked, checked.argmax(axis=1))
        return self._band_points[key]

    @cached_property
    def dense(self) -> DensePoints:
        """Every dense point once, in order (:class:`DensePoints`)."""
        return DensePoints(
            _flat(self.omega),
            1j * _flat(self.comp_omega),
            _flat(self.transparency),
            _flat(self.loop),
            None if self.offset is None else _flat(self.offset),
        )


@dataclass(frozen=True)
class DensePoints:
    """The dense points of an interval grid, each once: intervals share their ends.

    Attributes (each (G, F), F = K·m + 1; point k·m + j is point j of interval k)
    ----------
    omega : dense points [rad/s]
    s : complex, jΩ there [rad/s], where C is evaluated
    transparency, loop : complex, G_transp/C (or a) and L/C there
    offset : complex, b of a transparency a·C + b there, or None
    """

    omega: np.ndarray
    s: np.ndarray
    transparency: np.ndarray
    loop: np.ndarray
    offset: np.ndarray | None


def _flat(x: np.ndarray) -> np.ndarray:
    """(G, K, m+1) per interval → (G, K·m + 1), each interval's right end (the next one's left end) once."""
    return np.concatenate([x[:, :, :-1].reshape(x.shape[0], -1), x[:, -1:, -1]], axis=1)


def _extremes(x: np.ndarray) -> np.ndarray:
    """Min and max over each interval's dense points: (G, K, m+1) → (G, K, 2)."""
    return np.stack([_reduce_last(np.minimum, x), _reduce_last(np.maximum, x)], axis=-1)


def _reduce_last(ufunc: np.ufunc, x: np.ndarray) -> np.ndarray:
    """``ufunc`` over a short last axis, slice by slice (4× faster than ``axis=-1`` here)."""
    out = x[..., 0].copy()
    for j in range(1, x.shape[-1]):
        ufunc(out, x[..., j], out=out)
    return out


#: rows per block of :func:`interval_tests`, so that their temporaries
#: stay in cache (about 3× faster than one block of 1000 rows here)
BOUNDS_BLOCK = 128


def _row_blocks(nb: int) -> list[slice]:
    """Slices of at most ``BOUNDS_BLOCK`` rows that cover a batch of ``nb``.

    The interval tests run block by block, so that their temporaries (B, K) stay in cache.
    """
    return [slice(start, start + BOUNDS_BLOCK) for start in range(0, nb, BOUNDS_BLOCK)]


def _rows_of(arr: np.ndarray, blk: slice) -> np.ndarray:
    """The rows of a per-plant array (G, ...) for the compensators ``blk``; one plant's row broadcasts."""
    return arr if arr.shape[0] == 1 else arr[blk]


def _bounds_block(
    w: np.ndarray,
    gain: np.ndarray,
    zeros: np.ndarray,
    poles: np.ndarray,
    c: np.ndarray | None,
    lo: np.ndarray,
    hi: np.ndarray,
) -> None:
    """C at the coarse points ``w`` (b, K+1) [rad/s] of one block into ``c`` (unless ``None``), and bounds of
    |C|² over each interval into ``lo`` and ``hi`` (b, K), in real arithmetic.

    Per section, with w = Ω: (jw + z)/(jw + p) = ((zp + w²) + jw(p − z))/(p² + w²)
    and |·|² = (w² + z²)/(w² + p²), monotone in w.
    """
    w2 = w * w
    k = gain[:, None]
    k2 = k * k
    if zeros.shape[1] == 0:
        lo[...] = k2
        hi[...] = k2
    tmp = np.empty(lo.shape[0] * (lo.shape[1] + 1))
    ends = tmp.reshape(lo.shape[0], -1)[:, :-1]  # (b, K) view: the extremes of each interval's ends
    invs = []
    for i in range(zeros.shape[1]):
        z, p = zeros[:, i : i + 1], poles[:, i : i + 1]
        inv = w2 + p * p
        np.divide(1.0, inv, out=inv)  # faster than np.reciprocal here, and the same
        invs.append(inv)
        m2 = w2 + z * z
        m2 *= inv
        # K² times the product of the sections' extremes (the first section's product starts it);
        # the extremes of neighbours over the flat (b, K+1) m2, faster than row by row (the pair
        # that straddles two rows is dropped)
        flat = m2.ravel()
        np.minimum(flat[:-1], flat[1:], out=tmp[:-1])
        np.multiply(lo if i else k2, ends, out=lo)
        np.maximum(flat[:-1], flat[1:], out=tmp[:-1])
        np.multiply(hi if i else k2, ends, out=hi)
    if c is not None:
        c.real, c.imag = _response_parts(w, w2, k, zeros, poles, invs)


def _response_parts(
    w: np.ndarray,
    w2: np.ndarray,
    k: np.ndarray,
    zeros: np.ndarray,
    poles: np.ndarray,
    invs: list[np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Re C(jw) and Im C(jw), C = k·∏(jw + z_i)/(jw + p_i), in real arithmetic: each (b, F).

    Per section, (jw + z)/(jw + p) = ((zp + w²) + jw(p − z))/(p² + w²). ``w`` and ``w2`` = w²
    (b or 1, F) [rad/s] against ``k`` (b, 1), ``zeros`` and ``poles`` (b, n): the same operations
    in the same order at every point, so that C on some of the coarse points is C on all of them
    to the bit. ``invs``: each section's 1/(w² + p_i²), if already computed.
    """
    shape = np.broadcast_shapes(k.shape, w.shape)
    if zeros.shape[1] == 0:
        return np.broadcast_to(k, shape), np.zeros(shape)
    for i in range(zeros.shape[1]):
        z, p = zeros[:, i : i + 1], poles[:, i : i + 1]
        if invs is None:
            inv = w2 + p * p
            np.divide(1.0, inv, out=inv)
        else:
            inv = invs[i]
        nr = w2 + z * p
        nr *= inv
        ni = w * (p - z)
        ni *= inv
        if i == 0:
            re, im = k * nr, k * ni
        else:
            t = re * ni
            re *= nr
            re -= im * ni
            im *= nr
            im += t
    return re, im


def phase_variation(
    factors: LoopFactors, zeros: np.ndarray, poles: np.ndarray, rows: np.ndarray, k: np.ndarray
) -> np.ndarray:
    """Bound on |∠C − ∠C(Ω_a)| over interval k of compensator ``rows``: (N,) [rad] for (N,) pairs.

    Over [Ω_a, Ω_b] each root factor's phase atan(Ω/r) rises by
    atan(Δ·r/(r² + Ω_aΩ_b)) ≤ Δ·r/(r² + Ω_aΩ_b), Δ = Ω_b − Ω_a. A section's phase
    atan(Ω/z) − atan(Ω/p) is the difference of two such increasing functions, so it moves
    by at most the larger of their rises.
    """
    g = rows if factors.comp_omega.shape[0] > 1 else np.zeros_like(rows)
    w_a, w_b = factors.comp_omega[g, k, 0], factors.comp_omega[g, k, -1]
    return _section_phase_rates(w_a * w_b, zeros[rows], poles[rows]) * (w_b - w_a)


def _section_phase_rates(prod: np.ndarray, zeros: np.ndarray, poles: np.ndarray) -> np.ndarray:
    """Σ_i max(z_i/(P + z_i²), p_i/(P + p_i²)) for P = Ω_aΩ_b: (N,) or (B, K).

    ``prod`` (N,) with ``zeros``, ``poles`` (N, n), or (G, K) against (B, n) (a row of sections
    per row of the result).
    """
    if prod.ndim == 2:
        zeros, poles = zeros[:, :, None], poles[:, :, None]
    total = np.zeros(np.broadcast_shapes(prod.shape, zeros.shape[:1] + prod.shape[1:]))
    for i in range(zeros.shape[1]):
        z, p = zeros[:, i], poles[:, i]
        total += np.maximum(z / (prod + z * z), p / (prod + p * p))
    return total


def phase_variation_bound(factors: LoopFactors, sections: int) -> np.ndarray:
    """A compensator-independent bound on :func:`phase_variation` for any ``sections`` sections: (G, K) [rad].

    r/(r² + Ω_aΩ_b) ≤ 1/(2·√(Ω_aΩ_b)) for every r > 0, so the bound is sections·Δ/(2·√(Ω_aΩ_b)).
    """
    w_a, w_b = factors.comp_omega[:, :, 0], factors.comp_omega[:, :, -1]
    return sections * (w_b - w_a) / (2 * np.sqrt(w_a * w_b))


def _gather(
    factors: LoopFactors,
    rows: np.ndarray,
    k: np.ndarray,
    gain: np.ndarray,
    zeros: np.ndarray,
    poles: np.ndarray,
    which: str,
) -> tuple[np.ndarray, np.ndarray]:
    """Dense points (R, m+1) [rad/s] and the response there for intervals (rows, k)."""
    at = (rows, k) if factors.omega.shape[0] > 1 else (0, k)  # one plant's grid serves every row
    c = comp_mod.response(1j * factors.comp_omega[at], *comp_mod.rows_of(rows, gain, zeros, poles))
    out = c * getattr(factors, which)[at]
    if which == "transparency" and factors.offset is not None:
        out += factors.offset[at]
    return factors.omega[at], out


def transparency_mag2_bounds(
    factors: LoopFactors, mag2_lo: np.ndarray, mag2_hi: np.ndarray, blk: slice = slice(None)
) -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper bounds of |transparency|² over each interval: each (B, K).

    ``mag2_lo``, ``mag2_hi`` (B, K) bound |C|² over each interval for the compensators ``blk`` of
    the batch (for a batch of plants, the factors' rows ``blk``). |C|²·|a|² for the thesis
    definition; for a·C + b the triangle inequality on the per-interval bounds of |a·C| and |b|.
    """
    t_m2 = _rows_of(factors.transparency_mag2, blk)
    lo, hi = mag2_lo * t_m2[..., 0], mag2_hi * t_m2[..., 1]
    if factors.offset is None:
        return lo, hi
    assert factors.offset_mag2 is not None  # built with the offset
    b_m2 = _rows_of(factors.offset_mag2, blk)
    p_lo, p_hi, b_lo, b_hi = np.sqrt(lo), np.sqrt(hi), np.sqrt(b_m2[..., 0]), np.sqrt(b_m2[..., 1])
    lower = np.maximum(0.0, np.maximum(p_lo - b_hi, b_lo - p_hi))
    return lower * lower, (p_hi + b_hi) ** 2


def _per_row(arr: np.ndarray, nb: int) -> np.ndarray:
    return np.broadcast_to(arr, (nb,) + arr.shape[1:])


@dataclass(frozen=True)
class IntervalTests:
    """The intervals of a batch that the interval bounds cannot clear.

    Attributes
    ----------
    band : (B, K) bool, intervals in [ω_min, ω_cap) where the transparency may leave the corridor
        (``None`` when not tested)
    gain, phase : (rows, k), each (N,) int, ordered by row then interval: the intervals where |L|
        may reach 1 and where ∠L may reach ±180° (empty when not tested)
    """

    band: np.ndarray | None
    gain: tuple[np.ndarray, np.ndarray]
    phase: tuple[np.ndarray, np.ndarray]


#: slack of the phase pre-test (:func:`_phase_candidates`) against rounding [rad]
PHASE_PRETEST_SLACK = 1e-9
#: batches of at least this many rows on one plant's grid run the phase pre-test: for a few rows its
#: fixed cost (some twenty-five numpy calls) is more than the phase test it saves
PHASE_PRETEST_ROWS = 80


def interval_tests(
    factors: LoopFactors,
    gain: np.ndarray,
    zeros: np.ndarray,
    poles: np.ndarray,
    band: tuple[float, float, float] | None,
    crossings: bool = True,
) -> IntervalTests:
    """The band's and the crossovers' interval tests of B compensators, one block of rows at a time.

    ``band`` = (ω_min [rad/s], ω_cap [rad/s], band_db), or ``None`` for no band test. Each block's
    bounds of |C|² are made and used before the next block's, so that no temporary spans the
    whole batch; C itself is computed only where the phase test needs it (:func:`_crossing_tests`).
    """
    nb, n_int = gain.shape[0], factors.omega.shape[1]
    w = factors.coarse_comp_omega
    candidate = None if band is None else np.empty((nb, n_int), bool)
    if band is not None:
        omega_min, omega_cap, band_db = band
        in_range = _band_intervals(factors, omega_min, omega_cap)
        lim_hi = 10 ** (band_db / 10)
        lim_lo = 1.0 / lim_hi
    pairs: list[tuple[np.ndarray, ...]] = []
    blocks = _row_blocks(nb)
    # the pre-test for a large batch on one plant's grid (for a batch of plants, ∠(L/C) differs by row)
    pretest = crossings and nb >= PHASE_PRETEST_ROWS and factors.comp_omega.shape[0] == 1
    keep = _phase_candidates(factors, blocks, gain, zeros, poles) if pretest else None
    for j, blk in enumerate(blocks):
        rows_blk = gain[blk].shape[0]
        lo, hi = np.empty((rows_blk, n_int)), np.empty((rows_blk, n_int))
        # C on the coarse points, when the phase test runs on every interval
        c = np.empty((rows_blk, n_int + 1), complex) if crossings and keep is None else None
        _bounds_block(_rows_of(w, blk), gain[blk], zeros[blk], poles[blk], c, lo, hi)
        if candidate is not None:
            t_lo, t_hi = transparency_mag2_bounds(factors, lo, hi, blk)
            inside = (t_hi <= lim_hi) & (t_lo >= lim_lo)  # inside the corridor, then inverted in place
            np.logical_not(inside, out=inside)
            np.logical_and(inside, _rows_of(in_range, blk), out=candidate[blk])
        if crossings:
            cols = None if keep is None else np.flatnonzero(keep[j])
            pairs.append(_crossing_tests(factors, lo, hi, blk, cols, c, gain, zeros, poles))
    empty = np.zeros(0, int)
    rows_gain, k_gain, rows, k = (np.concatenate(x) for x in zip(*pairs)) if pairs else (empty,) * 4
    return IntervalTests(candidate, (rows_gain, k_gain), (rows, k))


def _band_intervals(factors: LoopFactors, omega_min: float, omega_cap: float) -> np.ndarray:
    """(G, K) bool: the intervals the band search examines, those that start in [ω_min, ω_cap) [rad/s]."""
    start = factors.omega[:, :, 0]
    return (start >= omega_min * (1 - 1e-12)) & (start < omega_cap * (1 - 1e-12))


def _crossing_tests(
    factors: LoopFactors,
    lo: np.ndarray,
    hi: np.ndarray,
    blk: slice,
    cols: np.ndarray | None,
    c: np.ndarray | None,
    gain: np.ndarray,
    zeros: np.ndarray,
    poles: np.ndarray,
) -> tuple[np.ndarray, ...]:
    """The gain and phase tests of the rows ``blk`` of the batch.

    ``lo``, ``hi`` (b, K) bound |C|² over each interval of those rows; the phase test runs on the
    intervals ``cols`` (those the pre-test keeps, :func:`_phase_candidates`), or on every interval
    with ``cols`` ``None`` and ``c`` (b, K+1) C on the coarse points; ``gain``, ``zeros`` and
    ``poles`` are the whole batch's. Returns (rows, k) of the intervals where |L|² may reach 1,
    then (rows, k) of those where ∠L may reach ±180°, rows counted in the whole batch.
    """
    # gain crossovers: intervals where |L|² may reach 1
    l_m2 = _rows_of(factors.loop_mag2, blk)
    maybe = hi * l_m2[..., 1] >= 1
    maybe &= lo * l_m2[..., 0] <= 1
    rows_gain, k_gain = _nonzero_2d(maybe)
    # phase crossovers: intervals whose phase may come within v of ±180°, v the bound on how far ∠L
    # moves over the interval from its left end (:func:`phase_variation`). The pre-test's ``cols``
    # are a superset of them; on those, for v < π/2, π − |∠L| ≤ v needs Re L < 0 and
    # |Im L| ≤ tan(v)·|Re L| there, with tan v < π²·v/(π² − 4v²) (Becker–Stark; v widened by 1e-12
    # against rounding): that cheap test keeps a smaller superset, and the exact one runs on it.
    # v and L at the left ends are computed on the intervals the pre-test keeps only.
    zeros, poles = zeros[blk], poles[blk]
    sel = slice(None) if cols is None else cols
    w_a, w_b = _rows_of(factors.comp_omega[:, sel, 0], blk), _rows_of(factors.comp_omega[:, sel, -1], blk)
    v = _section_phase_rates(w_a * w_b, zeros, poles)
    v *= w_b - w_a
    v += _rows_of(factors.loop_phase_var[:, sel], blk)
    vs = v + 1e-12
    if c is None:
        c = np.empty(v.shape, complex)  # C at the left ends
        c.real, c.imag = _response_parts(w_a, w_a * w_a, gain[blk, None], zeros, poles)
    else:
        c = c[:, :-1]
    lc = c * _rows_of(factors.loop[:, sel, 0], blk)  # L at the left ends
    x, y = lc.real, lc.imag
    maybe = np.abs(y) * (np.pi**2 - 4 * vs * vs) <= (np.pi**2 * vs) * np.abs(x)
    maybe &= x < 0
    maybe |= vs >= np.pi / 2
    rows, k = _nonzero_2d(maybe)
    near = np.pi - np.abs(np.angle(lc[rows, k])) <= v[rows, k]
    k = k[near] if cols is None else cols[k[near]]
    return rows_gain + blk.start, k_gain, rows[near] + blk.start, k


def _phase_candidates(
    factors: LoopFactors, blocks: list[slice], gain: np.ndarray, zeros: np.ndarray, poles: np.ndarray
) -> np.ndarray:
    """The phase pre-test of each block of rows on one plant's grid: (blocks, K) bool, False where
    no row of the block can have ∠L reach ±180°.

    It tests each interval once per block, on the ranges of the block's roots. For Ω > 0 a
    section's phase atan(Ω/z) − atan(Ω/p) falls with z and rises with p, so at each interval's
    left end Ω_a, ∠C lies in
    Σ_i [atan(Ω_a/z_i,max) − atan(Ω_a/p_i,min), atan(Ω_a/z_i,min) − atan(Ω_a/p_i,max)] (π more for
    K < 0). The bound v of :func:`phase_variation` is at most Σ_i max(f(z_i), f(p_i))·Δ +
    ``loop_phase_var``, f(r) = r/(P + r²) with P = Ω_aΩ_b: f rises up to r = √P, where it is
    1/(2√P), and falls beyond, so its largest value over a range of r is at an end of the range
    or at √P. With ∠L = ∠C + ∠(L/C), an interval where ∠(L/C)(Ω_a) plus that range of ∠C stays
    farther than that bound from ±180° has π − |∠L(Ω_a)| > v for every row of the block: the
    exact test could not keep it. A block whose gains are zero, of both signs or not finite, or
    whose roots are not positive and finite, keeps every interval.
    """
    starts = np.array([blk.start for blk in blocks])
    n = zeros.shape[1]
    roots = np.concatenate([zeros, poles], axis=1)
    r_min, r_max = np.minimum.reduceat(roots, starts), np.maximum.reduceat(roots, starts)  # (blocks, 2n)
    g_min, g_max = np.minimum.reduceat(gain, starts), np.maximum.reduceat(gain, starts)
    with np.errstate(invalid="ignore", over="ignore"):  # NaN and overflow make a block not ok
        ok = (g_min * g_max > 0) & (np.abs(g_min) + np.abs(g_max) < np.inf)
        ok &= np.all((r_min > 0) & (r_max < np.inf), axis=1)
    # the ranges as (4, n, U, 1): z_min, z_max, p_min, p_max of each section, U blocks
    ranges = np.stack([r_min[:, :n], r_max[:, :n], r_min[:, n:], r_max[:, n:]]).transpose(0, 2, 1)[..., None]
    w_a, w_b = factors.comp_omega[:, :, 0], factors.comp_omega[:, :, -1]  # (1, K)
    prod = w_a * w_b
    root = np.sqrt(prod)
    with np.errstate(invalid="ignore", divide="ignore"):  # the blocks that are not ok may hold anything
        phase = np.arctan(w_a / ranges)  # atan(Ω_a/r) at each end of each range, (4, n, U, K)
        angle_lo = np.sum(phase[1] - phase[2], axis=0)  # the range of ∠C(Ω_a), (U, K)
        angle_hi = np.sum(phase[0] - phase[3], axis=0)
        angle_lo += np.where(g_min < 0, np.pi, 0.0)[:, None]
        angle_hi += np.where(g_min < 0, np.pi, 0.0)[:, None]
        rates = ranges / (prod + ranges * ranges)  # f at each end of each range
        inside = (ranges[0::2] <= root) & (root <= ranges[1::2])  # √P within the range of z or of p
        peak = np.where(inside.any(axis=0), 0.5 / root, 0.0)
        rate = np.maximum(rates.max(axis=0), peak).sum(axis=0)  # the bound of the sections' phase rates
        reach = rate * (w_b - w_a) + factors.loop_phase_var + PHASE_PRETEST_SLACK
        reach += 0.5 * (angle_hi - angle_lo)
        # ∠(L/C) + the centre of the range of ∠C, in [0, 2π)
        off = np.remainder(factors.loop_phase + 0.5 * (angle_lo + angle_hi), 2 * np.pi)
    return (np.abs(off - np.pi) <= reach) | ~ok[:, None]


# --------------------------------------------------------------------------- band
@dataclass(frozen=True)
class Band:
    """Transparency band of a batch (arrays of shape (B,)).

    Attributes
    ----------
    band_hz : highest f_b with |20·log10|G(j2πf)|| ≤ band_db on [f_min, f_b] [Hz]
    capped : the corridor holds up to the cap (Nyquist) and the band was cut there
    dc_db : transparency at DC [dB]
    exit_db : +band_db or −band_db, the side the response leaves through (0 if capped)
    """

    band_hz: np.ndarray
    capped: np.ndarray
    dc_db: np.ndarray
    exit_db: np.ndarray


@dataclass(frozen=True)
class BandSearch:
    """A band search whose exits are bracketed but not yet refined.

    Attributes
    ----------
    band : (B,) [rad/s] the band where it is settled (the cap, 0, or an exit on a coarse point)
    capped, exit_db : (B,) as in :class:`Band`
    rows, side : (N,) the row of each bracketed exit and the side it leaves through (±1)
    brackets : (lo, hi, h_lo, h_hi), each (N,): the exit's bracket [rad/s] and the values of
        :meth:`value` at its ends
    limit : band_db in natural-log units
    """

    band: np.ndarray
    capped: np.ndarray
    exit_db: np.ndarray
    rows: np.ndarray
    side: np.ndarray
    brackets: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]
    limit: float

    def value(self, sel: np.ndarray, g: np.ndarray) -> np.ndarray:
        """The function whose root is exit ``sel`` (K,): side·ln|G| − limit, from the transparency G (K,)."""
        return self.side[sel] * np.log(np.abs(g)) - self.limit

    def finish(self, exits: np.ndarray, dc: np.ndarray) -> Band:
        """The band with the refined exits (N,) [rad/s] and the DC transparency (B,)."""
        band = self.band.copy()
        band[self.rows] = exits
        return Band(band / (2 * np.pi), self.capped, 20 * np.log10(np.abs(dc)), self.exit_db)


def transparency_band(
    factors: LoopFactors,
    gain: np.ndarray,
    zeros: np.ndarray,
    poles: np.ndarray,
    exact: Exact,
    omega_min: float,
    omega_cap: float,
    band_db: float,
    dc: np.ndarray,
) -> Band:
    """±``band_db`` band of the transparency (the thesis's ±3 dB band, §II), either definition.

    :func:`searches`, then its exits refined on ``exact``, the transparency.
    """
    search = searches(factors, gain, zeros, poles, (omega_min, omega_cap, band_db), crossings=False)[0]
    assert search is not None  # searched with the band
    r = search.rows
    return search.finish(refine_roots(lambda sel, w: search.value(sel, exact(r[sel], w)), *search.brackets), dc)


def band_search(
    factors: LoopFactors,
    candidate: np.ndarray,
    gain: np.ndarray,
    zeros: np.ndarray,
    poles: np.ndarray,
    omega_min: float,
    omega_cap: float,
    band_db: float,
) -> BandSearch:
    """Where the transparency first leaves the ±``band_db`` corridor above ``omega_min``, bracketed.

    ``candidate`` (B, K) bool: the intervals the bounds cannot clear (:func:`interval_tests`),
    cleared in place as the search settles them. ``omega_min`` [rad/s] must be a coarse point;
    the band is capped at ``omega_cap`` [rad/s], which must be a coarse point or lie above the grid.
    """
    nb = gain.shape[0]
    band = np.full(nb, omega_cap)
    exit_db = np.zeros(nb)
    capped = np.ones(nb, bool)
    limit = band_db * np.log(10) / 20
    pending = np.asarray(candidate.any(axis=1))
    brackets = []  # per pass: rows, side, bracket ends and function values
    while pending.any():
        # each pending row examines its first intervals that the bounds did not clear, in order;
        # the intervals up to its first hit are settled, those after it are never needed
        rows, k = _first_candidates(candidate, pending.nonzero()[0])
        omega, g = _gather(factors, rows, k, gain, zeros, poles, "transparency")
        lg = np.log(np.abs(g))
        out = np.abs(lg) > limit
        hit = out.any(axis=1)
        settled = _before_first_hit(rows, hit)
        clear = settled & ~hit
        candidate[rows[clear], k[clear]] = False
        hit &= settled
        r, j = rows[hit], out[hit].argmax(axis=1)
        i = np.arange(r.size)
        # a left end outside the corridor can only be the band's start
        exits = _record_exits(band, capped, exit_db, r, i, j, j == 0, omega[hit], lg[hit], omega_min, band_db)
        brackets.append(exits)
        pending[rows[hit]] = False
        if rows.size < nb:  # only the rows examined can have run out of candidates
            pending[rows] &= candidate[rows].any(axis=1)
        else:
            pending &= candidate.any(axis=1)
    if len(brackets) == 1:  # a single pass: nothing to join
        r, side, a, b, ha, hb = brackets[0]
    else:
        empty = np.zeros(0)
        r, side, a, b, ha, hb = (
            (np.concatenate(x) for x in zip(*brackets)) if brackets else (np.zeros(0, int),) + (empty,) * 5
        )
    return BandSearch(band, capped, exit_db, r, side, (a, b, ha, hb), limit)


def _record_exits(
    band: np.ndarray,
    capped: np.ndarray,
    exit_db: np.ndarray,
    r: np.ndarray,
    q: np.ndarray,
    j: np.ndarray,
    start: np.ndarray,
    omega: np.ndarray,
    lg: np.ndarray,
    omega_min: float,
    band_db: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Rows ``r`` (N,) leave the corridor at point ``j`` of row ``q`` of ``lg`` = ln|G| over ``omega`` [rad/s]
    (each (·, P); one row of ``omega`` serves every row).

    Records each exit's side in ``capped`` and ``exit_db`` (B,); an exit on the band's first point
    (``start``) sets ``band`` (B,) to 0 (at ω_min) or to that point. Returns the brackets of the others:
    (rows, side, ω_{j−1}, ω_j, and :meth:`BandSearch.value` there).
    """
    limit = band_db * np.log(10) / 20
    side = np.sign(lg[q, j])
    capped[r] = False
    exit_db[r] = side * band_db
    if start.any():
        w_start = _at(omega, q[start], j[start])
        band[r[start]] = np.where(w_start <= omega_min * (1 + 1e-12), 0.0, w_start)
        r, q, j, side = r[~start], q[~start], j[~start], side[~start]
    return r, side, _at(omega, q, j - 1), _at(omega, q, j), side * lg[q, j - 1] - limit, side * lg[q, j] - limit


def _at(values: np.ndarray, q: np.ndarray, j: np.ndarray) -> np.ndarray:
    """``values`` (R, P) at rows ``q`` and points ``j``, each (N,); a single row (1, P) serves every row."""
    return values[0, j] if values.shape[0] == 1 else values[q, j]


def _first_candidates(candidate: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each row's first max(1, ``BAND_SCAN_INTERVALS`` // R) candidate intervals: (row, interval) pairs.

    ``candidate`` (B, K) bool; ``rows`` (R,) with at least one candidate each. The pairs are
    ordered by row, then by interval.
    """
    scan = max(1, BAND_SCAN_INTERVALS // rows.size)
    if scan == 1:
        return rows, np.argmax(candidate[rows], axis=1)
    if rows.size == 1:
        k = candidate[rows[0]].nonzero()[0][:scan]
        return rows.repeat(k.size), k
    sub = candidate[rows]
    order = np.argsort(~sub, axis=1, kind="stable")[:, :scan]
    valid = np.take_along_axis(sub, order, axis=1)
    return np.broadcast_to(rows[:, None], order.shape)[valid], order[valid]


def _before_first_hit(rows: np.ndarray, hit: np.ndarray) -> np.ndarray:
    """Pairs (ordered by row) with no hit before them in their row: (N,) bool."""
    before = hit.cumsum() - hit  # hits before each pair, over all rows
    if rows.size < 2 or rows[0] == rows[-1]:  # one row
        return before == 0
    start = np.r_[True, rows[1:] != rows[:-1]]
    return before == before[start][np.cumsum(start) - 1]


# --------------------------------------------------------------------------- margins
@dataclass(frozen=True)
class Crossings:
    """Every gain and phase crossover of a batch, flattened (arrays of shape (N,)).

    Attributes
    ----------
    row : batch index of each crossing
    kind : ``"gain"`` (|L| = 1, carries a PM) or ``"phase"`` (∠L = −180°, carries a GM)
    freq_hz : crossing frequency [Hz]
    value : PM [deg] for gain crossings, GM [dB] for phase crossings
    delay_margin_s : PM/ω_c for gain crossings with PM > 0 [s] (NaN otherwise)
    """

    row: np.ndarray
    kind: np.ndarray
    freq_hz: np.ndarray
    value: np.ndarray
    delay_margin_s: np.ndarray

    def for_row(self, b: int) -> list[dict]:
        """The crossings of row ``b`` as dicts, sorted by frequency."""
        sel = np.flatnonzero(self.row == b)
        sel = sel[np.argsort(self.freq_hz[sel], kind="stable")]
        out = []
        for k in sel:
            if self.kind[k] == "gain":
                dm = self.delay_margin_s[k]
                out.append(
                    {
                        "type": "gain",
                        "freq_hz": float(self.freq_hz[k]),
                        "pm_deg": float(self.value[k]),
                        "delay_margin_s": float(dm) if np.isfinite(dm) else None,
                    }
                )
            else:
                out.append({"type": "phase", "freq_hz": float(self.freq_hz[k]), "gm_db": float(self.value[k])})
        return out


@dataclass(frozen=True)
class Margins:
    """Worst margins of a batch (arrays of shape (B,)); ``inf`` where there is no crossing.

    Attributes
    ----------
    gm_db : signed GM of smallest magnitude [dB]
    gm_hz : its phase-crossover frequency [Hz] (NaN if none)
    pm_deg : smallest PM [deg]
    pm_hz : its gain-crossover frequency [Hz] (NaN if none)
    crossings : every crossing
    """

    gm_db: np.ndarray
    gm_hz: np.ndarray
    pm_deg: np.ndarray
    pm_hz: np.ndarray
    crossings: Crossings


def _dense_brackets(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(interval, j) where ``values`` (R, m+1) changes sign between dense points j and j + 1.

    A zero at a dense point belongs to the bracket on its left only, so a root on
    a coarse point shared by two intervals is counted once.
    """
    s = np.sign(values)
    hit = (s[:, :-1] != 0) & (s[:, :-1] * s[:, 1:] <= 0)
    intervals, points = _nonzero_2d(hit)
    return intervals, points


@dataclass(frozen=True)
class CrossingSearch:
    """Every gain and phase crossover of a batch, bracketed but not yet refined.

    Attributes
    ----------
    rows : (N,) the row of each crossing, gain crossings first
    n_gain : how many of them are gain crossings (|L| = 1; the others are ∠L = −180°)
    brackets : (lo, hi, h_lo, h_hi), each (N,): the crossing's bracket [rad/s] and the
        values of :meth:`value` at its ends
    """

    rows: np.ndarray
    n_gain: int
    brackets: tuple[np.ndarray, ...]

    def value(self, sel: np.ndarray, loop: np.ndarray) -> np.ndarray:
        """The function whose root is crossing ``sel`` (K,), from L (K,): ln|L| or Im L/|L|."""
        mag = np.abs(loop)
        return np.where(sel < self.n_gain, np.log(mag), loop.imag / mag)

    def split_at_axis_zeros(self, zeros_rad_s: np.ndarray, exact: Exact) -> CrossingSearch:
        """The search with every phase bracket that holds a zero of L on the jω axis split there.

        Across such a zero (a hold's, ``zeros_rad_s`` (Z,) [rad/s]) ∠L jumps by π, so Im L/|L| changes
        sign with no crossover: refined, the bracket would close onto the jump, about one halving per
        call of the exact response, to be dropped in :meth:`finish`. Instead each side of the zero ω0,
        from its outer end to ω0·(1 ∓ ``AXIS_ZERO_OFFSET``), is bracketed by :func:`_sign_brackets`, the
        test of the search itself, on L from one call of ``exact``. Every other bracket is kept as it
        is, in its place.
        """
        n_g, (lo, hi, h_lo, h_hi) = self.n_gain, self.brackets
        inside = (lo[n_g:, None] < zeros_rad_s) & (zeros_rad_s < hi[n_g:, None])
        hit = n_g + np.flatnonzero(inside.any(axis=1))
        if not hit.size:
            return self
        w0 = zeros_rad_s[inside[hit - n_g].argmax(axis=1)]
        # the sides (2H, 2): below the zero [lo, ω0⁻], then above it [ω0⁺, hi]
        omega = np.stack(
            [
                np.concatenate([lo[hit], w0 * (1 + AXIS_ZERO_OFFSET)]),
                np.concatenate([w0 * (1 - AXIS_ZERO_OFFSET), hi[hit]]),
            ],
            axis=1,
        )
        loop = exact(np.tile(self.rows[hit], 4), omega.T.ravel()).reshape(2, -1).T
        value = loop.imag / np.abs(loop)
        ends = np.concatenate([h_lo[hit], h_hi[hit]])  # the outer ends keep the search's values
        value[: hit.size, 0], value[hit.size :, 1] = ends[: hit.size], ends[hit.size :]
        q, sides = _sign_brackets(value, omega, loop)
        keep = np.ones(lo.size, bool)
        keep[hit] = False
        parent = np.concatenate([keep.nonzero()[0], np.tile(hit, 2)[q]])
        order = np.argsort(parent, kind="stable")  # in the parent's place, the side below the zero first
        brackets = tuple(np.concatenate([whole[keep], side])[order] for whole, side in zip(self.brackets, sides))
        return CrossingSearch(self.rows[parent[order]], n_g, brackets)

    def finish(
        self,
        nb: int,
        omega: np.ndarray,
        exact: Exact,
        nyquist: float | None = None,
        known: tuple[np.ndarray, np.ndarray] | None = None,
        known_nyquist: np.ndarray | None = None,
    ) -> Margins:
        """The margins of the B = ``nb`` rows from the refined crossings ``omega`` (N,) [rad/s].

        ``exact`` evaluates L where ``known`` = (mask (N,) bool, L (N,) complex) does not
        already give it (the refinement's last evaluation). With ``nyquist`` [rad/s], the
        real L(z = −1) of each row is evaluated with them unless ``known_nyquist`` (B,) complex
        gives it; a negative value is a phase crossover at Nyquist.
        """
        n_g, rows = self.n_gain, self.rows
        have, loop = known if known is not None else (np.zeros(rows.size, bool), np.empty(rows.size, complex))
        need = (~have).nonzero()[0]
        at_rows, at_omega = rows[need], omega[need]
        if nyquist is not None and known_nyquist is None:
            at_rows = np.concatenate([at_rows, np.arange(nb)])
            at_omega = np.concatenate([at_omega, np.full(nb, nyquist)])
        l_nyq = np.zeros(0) if known_nyquist is None else known_nyquist.real
        if at_rows.size:  # else every L is known and no Nyquist point is left
            l_all = exact(at_rows, at_omega)
            loop = loop.copy()
            loop[need] = l_all[: need.size]
            if l_all.size > need.size:
                l_nyq = l_all[need.size :].real
        rows_g, rows_p = rows[:n_g], rows[n_g:]
        wg, wp, l_gain, l_phase = omega[:n_g], omega[n_g:], loop[:n_g], loop[n_g:]
        neg = -l_gain
        pm = np.degrees(np.arctan2(neg.imag, neg.real))  # 180° + ∠L wrapped to (−180°, 180°]
        pm = np.where(pm == -180.0, 180.0, pm)
        dm = np.where(pm > 0, np.radians(pm) / np.where(wg > 0, wg, np.inf), np.nan)
        if nyquist is not None:
            at_nyq = l_nyq < 0
            rows_p = np.concatenate([rows_p, at_nyq.nonzero()[0]])
            wp = np.concatenate([wp, np.full(int(at_nyq.sum()), nyquist)])
            l_phase = np.concatenate([l_phase, l_nyq[at_nyq] + 0j])
        # a phase crossover is where L is real and negative; a bracket across a zero of L (the
        # holds' zeros on the jω axis) refines to a jump of ∠L by π, where L is not real
        keep = l_phase.real < 0
        keep &= np.abs(l_phase.imag) <= PHASE_ROOT_TOL * np.abs(l_phase)
        rows_p, wp, l_phase = rows_p[keep], wp[keep], l_phase[keep]
        gm = -20 * np.log10(np.abs(l_phase))
        crossings = Crossings(
            row=np.concatenate([rows_g, rows_p]),
            kind=np.array(["gain"] * rows_g.size + ["phase"] * rows_p.size, dtype=object),
            freq_hz=np.concatenate([wg, wp]) / (2 * np.pi),
            value=np.concatenate([pm, gm]),
            delay_margin_s=np.concatenate([dm, np.full(rows_p.size, np.nan)]),
        )
        pm_deg, pm_hz = _worst(nb, rows_g, pm, wg, key=pm)
        gm_db, gm_hz = _worst(nb, rows_p, gm, wp, key=np.abs(gm))
        return Margins(gm_db, gm_hz, pm_deg, pm_hz, crossings)


def loop_margins(
    factors: LoopFactors,
    gain: np.ndarray,
    zeros: np.ndarray,
    poles: np.ndarray,
    exact: Exact,
    nyquist: float | None = None,
) -> Margins:
    """All gain and phase crossovers of L with refined frequencies, and the worst margins.

    :func:`searches`, then its crossings refined on ``exact``, the loop L.
    ``nyquist`` [rad/s] marks a discrete loop whose grid stops just short of
    Nyquist: L(z = −1) is real, and a negative value is a phase crossover there
    (as MATLAB's ``allmargin`` reports it).
    """
    search = searches(factors, gain, zeros, poles, None)[1]
    assert search is not None  # searched with the crossings
    r = search.rows
    omega = refine_roots(lambda sel, w: search.value(sel, exact(r[sel], w)), *search.brackets)
    return search.finish(gain.shape[0], omega, exact, nyquist)


def crossing_search(
    factors: LoopFactors, tests: IntervalTests, gain: np.ndarray, zeros: np.ndarray, poles: np.ndarray
) -> CrossingSearch:
    """Brackets of every gain and phase crossover of L between dense points.

    Only the intervals whose bounds may reach |L| = 1 or ∠L = ±180° (``tests``, from
    :func:`interval_tests`) are evaluated densely.
    """
    (rows_gain, k_gain), (rows, k) = tests.gain, tests.phase
    n_gain = rows_gain.size
    # L on the dense points of both kinds of interval at once
    omega_all, lo_all = _gather(factors, _join(rows_gain, rows), _join(k_gain, k), gain, zeros, poles, "loop")
    lo = lo_all[:n_gain]
    q, brackets = _sign_brackets(np.log(np.abs(lo)), omega_all[:n_gain])
    found = rows_gain[q]
    n_found = found.size
    if rows.size:  # phase crossovers
        lo = lo_all[n_gain:]
        q, phase = _sign_brackets(lo.imag / np.abs(lo), omega_all[n_gain:], lo)
        found = _join(found, rows[q])
        brackets = tuple(_join(a, b) for a, b in zip(brackets, phase))
    return CrossingSearch(found, n_found, brackets)


def _sign_brackets(
    values: np.ndarray, omega: np.ndarray, loop: np.ndarray | None = None
) -> tuple[np.ndarray, tuple[np.ndarray, ...]]:
    """Where ``values`` (R, P) changes sign between neighbouring points (:func:`_dense_brackets`) over
    ``omega`` (R or 1, P) [rad/s]: the rows (N,) and the brackets (ω_j, ω_{j+1}, v_j, v_{j+1}).

    With ``loop`` (R, P), L there, only the brackets where Re L < 0 at an end: ∠L crossing ±180°
    rather than 0° (``values`` = Im L/|L|).
    """
    q, j = _dense_brackets(values)
    if loop is not None:
        neg = np.minimum(loop.real[q, j], loop.real[q, j + 1]) < 0
        q, j = q[neg], j[neg]
    return q, (_at(omega, q, j), _at(omega, q, j + 1), values[q, j], values[q, j + 1])


def searches(
    factors: LoopFactors,
    gain: np.ndarray,
    zeros: np.ndarray,
    poles: np.ndarray,
    band: tuple[float, float, float] | None,
    crossings: bool = True,
) -> tuple[BandSearch | None, CrossingSearch | None]:
    """The band's exits and every crossover of B compensators, bracketed: (band or None, crossings or None).

    ``band`` = (ω_min [rad/s], ω_cap [rad/s], band_db), or ``None`` for no band. A batch of at most
    ``DENSE_SEARCH_POINTS`` dense points in all is searched on every dense point
    (:func:`dense_band_search`, :func:`dense_crossing_search`); a larger one through
    :func:`interval_tests`, :func:`band_search` and :func:`crossing_search`. Both give the same
    brackets: an interval whose bounds clear it holds no exit or crossing, so no sign change
    between its dense points either.
    """
    n_int, m1 = factors.omega.shape[1:]
    if gain.shape[0] * (n_int * (m1 - 1) + 1) <= DENSE_SEARCH_POINTS:
        c = comp_mod.response(factors.dense.s, gain, zeros, poles)
        return (
            None if band is None else dense_band_search(factors, c, *band),
            dense_crossing_search(factors, c) if crossings else None,
        )
    tests = interval_tests(factors, gain, zeros, poles, band, crossings)
    band_out = None
    if band is not None:
        assert tests.band is not None  # tested with the band
        band_out = band_search(factors, tests.band, gain, zeros, poles, *band)
    return band_out, crossing_search(factors, tests, gain, zeros, poles) if crossings else None


def dense_band_search(
    factors: LoopFactors, c: np.ndarray, omega_min: float, omega_cap: float, band_db: float
) -> BandSearch:
    """:func:`band_search` on every dense point: C there (B, F) (:class:`DensePoints`).

    The first dense point of the band's intervals (:func:`_band_intervals`) where the transparency
    lies outside the corridor is the exit, bracketed with the point before it; the band is 0 when it
    is the first one at ω_min, and capped at ``omega_cap`` when there is none.
    """
    dense, nb = factors.dense, c.shape[0]
    g = c * dense.transparency
    if dense.offset is not None:
        g += dense.offset
    lg = np.log(np.abs(g))
    limit = band_db * np.log(10) / 20
    checked, first = factors.dense_band_points(omega_min, omega_cap)
    out = np.abs(lg) > limit
    out &= checked
    r = out.any(axis=1).nonzero()[0]
    j = out[r].argmax(axis=1)
    band, exit_db, capped = np.full(nb, omega_cap), np.zeros(nb), np.ones(nb, bool)
    start = j == (first[0] if first.size == 1 else first[r])
    r, side, w_lo, w_hi, h_lo, h_hi = _record_exits(
        band, capped, exit_db, r, r, j, start, dense.omega, lg, omega_min, band_db
    )
    return BandSearch(band, capped, exit_db, r, side, (w_lo, w_hi, h_lo, h_hi), limit)


def dense_crossing_search(factors: LoopFactors, c: np.ndarray) -> CrossingSearch:
    """:func:`crossing_search` on every dense point: C there (B, F) (:class:`DensePoints`)."""
    dense = factors.dense
    lo = c * dense.loop
    mag = np.abs(lo)
    q, brackets = _sign_brackets(np.log(mag), dense.omega)
    qp, phase = _sign_brackets(lo.imag / mag, dense.omega, lo)
    return CrossingSearch(_join(q, qp), q.size, tuple(_join(a, b) for a, b in zip(brackets, phase)))


def _nonzero_2d(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``np.nonzero`` of a 2-D ``mask`` (R, K): (rows, columns), each (N,) int, in row-major order.

    A large mask goes through its flat indices: ``np.nonzero`` of a 2-D array costs some 4 ns per
    element here, several times more than ``np.flatnonzero``; for a small one, its fixed cost is less.
    """
    if mask.size < NONZERO_FLAT_SIZE:
        rows, cols = mask.nonzero()
    else:
        rows, cols = np.divmod(np.flatnonzero(mask), mask.shape[1])
    return rows, cols


def _join(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a`` and ``b`` (1-D) end to end; either one itself when the other is empty."""
    if not b.size:
        return a
    return b if not a.size else np.concatenate([a, b])


def _worst(
    nb: int, rows: np.ndarray, values: np.ndarray, omega: np.ndarray, key: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Per row, the value (and its frequency [Hz]) with the smallest ``key``."""
    out, freq = np.empty(nb), np.empty(nb)
    out.fill(np.inf)
    freq.fill(np.nan)
    if rows.size:
        best_key = out.copy()
        np.minimum.at(best_key, rows, key)
        match = key == best_key[rows]
        out[rows[match]] = values[match]
        freq[rows[match]] = omega[match] / (2 * np.pi)
    return out, freq


def stiffness_error_pct(dc_db: npt.ArrayLike) -> np.ndarray:
    """Rendered static stiffness error [%] from the DC transparency [dB]: 100·(10^(dc/20) − 1).

    At DC the interface renders |G_transp(0)|·Ze instead of Ze (eq. 2-13 of the thesis).
    """
    return 100.0 * (10.0 ** (np.asarray(dc_db, float) / 20.0) - 1.0)
