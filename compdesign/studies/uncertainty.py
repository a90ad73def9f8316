"""Free parameters of a fit and their uncertainty: standard errors, intervals, a confidence region.

Both :mod:`~compdesign.studies.calibrate` (the thesis's margins) and
:mod:`~compdesign.studies.identify` (measured frequency responses) fit problem values
by weighted least squares, residuals r(θ) scaled by the measurement's standard
deviation. Near the optimum θ̂ the residuals are linear in θ, so (Gauss–Newton)

    cov(θ̂) = s²·(JᵀJ)⁻¹,   s² = max(1, Σr²/(n − p))

with J the Jacobian of the scaled residuals at θ̂ (Seber & Wild, *Nonlinear
Regression*, 1989, §2.1). s² = 1 when the residual scales are the measurement's
standard deviations and the model fits within them; a larger misfit inflates the
covariance rather than being ignored. The covariance is taken in the fit's own
coordinates — ln θ for a parameter whose bounds span more than a decade, θ for
the others — where the linearisation holds best, so intervals of positive
parameters are multiplicative and never cross zero.

A parameter at a bound is an active constraint, not an estimate: it is held there,
flagged, and left out of the covariance. Directions of J with singular values
below ``RCOND``·σ_max are not determined by the data; every parameter they move
gets an infinite standard error instead of the false precision a pseudo-inverse
would give.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from compdesign.errors import ProblemError
from compdesign.model.problem import SCHEMA, SWEEPABLE

if TYPE_CHECKING:
    from compdesign.model.problem import Problem

#: two-sided 95 % quantile of the standard normal
Z95 = 1.959963984540054
#: a parameter is *determined* when its relative standard error is at most this (95 % interval within ~±5 %)
DETERMINED_RSE = 0.025
#: and *loosely determined* up to this (95 % interval within about ×/÷ 1.6)
LOOSE_RSE = 0.25
#: a value within this fraction of its (searched) range from a bound is on the bound
BOUND_TOL = 1e-3
#: a value within this fraction of its searched range from a bound is reported as near it
NEAR_BOUND = 0.02
#: singular values of J below RCOND·σ_max are not determined by the data
RCOND = 1e-8


@dataclass(frozen=True)
class ParameterSpace:
    """Free parameters: dotted problem keys, their bounds, and the unit box ↔ value map.

    Ranges spanning more than a decade with a positive lower bound are searched
    logarithmically (coordinate ln θ), the others linearly (coordinate θ).

    Attributes
    ----------
    keys : dotted keys, e.g. ``manipulator.Mm`` (each sweepable)
    low, high : (d,) bounds [the key's unit]
    """

    keys: tuple[str, ...]
    low: np.ndarray
    high: np.ndarray

    @classmethod
    def from_bounds(cls, bounds: dict, where: str) -> ParameterSpace:
        """From ``{key: (low, high)}``; an unknown key or empty range is an error naming ``where``."""
        for key, (lo, hi) in bounds.items():
            if key not in SWEEPABLE:
                raise ProblemError(f"{where}: {key} cannot be fitted (free parameters: {', '.join(SWEEPABLE)})")
            if not (np.isfinite(lo) and np.isfinite(hi) and 0 <= lo < hi):
                raise ProblemError(f"{where}: {key}: bounds must satisfy 0 <= low < high, got [{lo}, {hi}]")
            table, name = key.split(".")
            reason = SCHEMA[table][name].check(float(hi))
            if reason:
                raise ProblemError(f"{where}: {key}: upper bound {reason}, got {hi}")
        if not bounds:
            raise ProblemError(f"{where}: no free parameters")
        keys = tuple(bounds)
        return cls(keys, np.array([bounds[k][0] for k in keys], float), np.array([bounds[k][1] for k in keys], float))

    @property
    def dim(self) -> int:
        return len(self.keys)

    @property
    def logarithmic(self) -> np.ndarray:
        """(d,) bool: searched in ln θ."""
        return (self.low > 0) & (self.high / np.where(self.low > 0, self.low, 1.0) > 10)

    def scale(self) -> tuple[np.ndarray, np.ndarray]:
        """Per parameter the coordinate's low end and span (ln for logarithmic ones), each (d,)."""
        log = self.logarithmic
        lo = np.where(log, np.log(np.where(log, self.low, 1.0)), self.low)
        hi = np.where(log, np.log(np.where(log, self.high, 1.0)), self.high)
        return lo, hi - lo

    def coordinates(self, values: np.ndarray) -> np.ndarray:
        """Values (..., d) → coordinates (ln θ or θ), same shape."""
        log = self.logarithmic
        return np.where(log, np.log(np.where(log, values, 1.0)), values)

    def from_coordinates(self, coords: np.ndarray) -> np.ndarray:
        """Coordinates (..., d) → values, same shape."""
        log = self.logarithmic
        return np.where(log, np.exp(np.where(log, coords, 0.0)), coords)

    def values(self, unit: np.ndarray) -> np.ndarray:
        """Unit-box points (B, d) → parameter values (B, d), within the bounds (exp(ln b) can round past b)."""
        lo, span = self.scale()
        return np.clip(self.from_coordinates(lo + unit * span), self.low, self.high)

    def unit(self, values: np.ndarray) -> np.ndarray:
        """Parameter values (d,) → unit-box point (d,), clipped to the box."""
        lo, span = self.scale()
        return np.clip((self.coordinates(values) - lo) / span, 0.0, 1.0)

    def columns(self, values: np.ndarray) -> dict:
        """Values (B, d) → {key: (B,)} for :meth:`Evaluator.for_values`."""
        return {key: values[:, j] for j, key in enumerate(self.keys)}


def current_values(problem: Problem, keys: Iterable[str]) -> np.ndarray:
    """The problem's values of dotted ``keys``, (d,)."""
    return np.array([float(problem.data[k.split(".")[0]][k.split(".")[1]]) for k in keys])


@dataclass(frozen=True)
class Estimate:
    """Fitted values with their uncertainty; arrays (d,) in the order of ``keys``.

    Attributes
    ----------
    keys : dotted problem keys
    values : estimates [the key's unit]
    std : standard errors [the key's unit] (delta method for ln-coordinates); ``inf`` if undetermined,
        0 for a value held on a bound
    rse : relative standard error (the standard error of ln θ for logarithmic coordinates)
    low, high : 95 % intervals [the key's unit], clipped to the bounds
    bound : "low", "high" or "" per parameter
    near : "low", "high" or "" per parameter: within ``NEAR_BOUND`` of its range from a bound (not on it)
    status : "determined", "loose", "undetermined" or "on bound" (module constants)
    logarithmic : coordinates are ln θ (else θ)
    covariance : (d, d) covariance of the coordinates; rows and columns of bound values are 0,
        undetermined directions carry ``inf`` on the diagonal
    s2 : the variance factor applied (≥ 1)
    residuals, parameters : number of residuals n and of estimated (not bound) parameters
    """

    keys: tuple[str, ...]
    values: np.ndarray
    std: np.ndarray
    rse: np.ndarray
    low: np.ndarray
    high: np.ndarray
    bound: tuple[str, ...]
    near: tuple[str, ...]
    status: tuple[str, ...]
    logarithmic: np.ndarray
    covariance: np.ndarray
    s2: float
    residuals: int
    parameters: int

    @property
    def determined(self) -> np.ndarray:
        return np.array([s == "determined" for s in self.status])

    @property
    def on_bound(self) -> list[str]:
        return [k for k, b in zip(self.keys, self.bound) if b]

    @property
    def near_bound(self) -> list[str]:
        return [k for k, b in zip(self.keys, self.near) if b]

    def to_dict(self) -> dict:
        def num(x: float) -> float | None:
            return float(x) if np.isfinite(x) else None

        return {
            "parameters": {k: float(v) for k, v in zip(self.keys, self.values)},
            "std": {k: num(s) for k, s in zip(self.keys, self.std)},
            "rse": {k: num(r) for k, r in zip(self.keys, self.rse)},
            "intervals": {k: [float(lo), float(hi)] for k, lo, hi in zip(self.keys, self.low, self.high)},
            "determined": {k: bool(d) for k, d in zip(self.keys, self.determined)},
            "status": dict(zip(self.keys, self.status)),
            "on_bound": {k: b for k, b in zip(self.keys, self.bound) if b},
            "near_bound": {k: b for k, b in zip(self.keys, self.near) if b},
            "coordinates": {k: ("ln" if g else "linear") for k, g in zip(self.keys, self.logarithmic)},
            "covariance": [[num(x) for x in row] for row in self.covariance],
            "variance_factor": self.s2,
            "residuals": self.residuals,
            "estimated_parameters": self.parameters,
            "rules": {"confidence": 0.95, "determined_rse": DETERMINED_RSE, "loose_rse": LOOSE_RSE},
        }


def estimate(space: ParameterSpace, unit: np.ndarray, jac_unit: np.ndarray, residual: np.ndarray) -> Estimate:
    """Standard errors and 95 % intervals at the optimum (module docstring).

    Parameters
    ----------
    space : the free parameters
    unit : (d,) the optimum in the unit box
    jac_unit : (n, d) Jacobian of the scaled residuals with respect to the unit coordinates
    residual : (n,) scaled residuals at the optimum
    """
    d, n = space.dim, residual.size
    lo_c, span = space.scale()
    bound = tuple("low" if u <= BOUND_TOL else "high" if u >= 1 - BOUND_TOL else "" for u in unit)
    near = tuple(
        "" if b else "low" if u <= NEAR_BOUND else "high" if u >= 1 - NEAR_BOUND else "" for u, b in zip(unit, bound)
    )
    free = np.array([not b for b in bound])
    jac = jac_unit[:, free] / span[free]  # with respect to the coordinates
    p = int(free.sum())
    s2 = max(1.0, float(residual @ residual) / (n - p)) if n > p else 1.0
    cov = np.zeros((d, d))
    if p:
        _, sv, vt = np.linalg.svd(jac, full_matrices=False)
        good = sv > RCOND * max(sv[0], 1e-300)
        sub = (vt[good].T / sv[good] ** 2) @ vt[good] * s2
        loose = np.any(np.abs(vt[~good]) > 1e-6, axis=0) if (~good).any() else np.zeros(p, bool)
        sub[loose, :] = np.where(np.eye(p, dtype=bool)[loose], np.inf, 0.0)
        sub[:, loose] = np.where(np.eye(p, dtype=bool)[:, loose], np.inf, 0.0)
        idx = np.flatnonzero(free)
        cov[np.ix_(idx, idx)] = sub
    coords = lo_c + unit * span
    values = space.from_coordinates(coords)
    sd_c = np.sqrt(np.diag(cov))
    log = space.logarithmic
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        std = np.where(log, values * sd_c, sd_c)
        rse = np.where(log, sd_c, sd_c / np.abs(values))
        low = np.maximum(space.from_coordinates(coords - Z95 * sd_c), space.low)
        high = np.minimum(space.from_coordinates(coords + Z95 * sd_c), space.high)
    low = np.where(np.isnan(low), space.low, low)
    high = np.where(np.isnan(high), space.high, high)
    status = tuple(
        "on bound" if b else "determined" if r <= DETERMINED_RSE else "loose" if r <= LOOSE_RSE else "undetermined"
        for b, r in zip(bound, np.nan_to_num(rse, nan=np.inf))
    )
    return Estimate(space.keys, values, std, rse, low, high, bound, near, status, log, cov, s2, n, p)


def jacobian(fun_batch: Callable[[np.ndarray], np.ndarray], unit: np.ndarray, step: float = 1e-3) -> np.ndarray:
    """Central differences of batched residuals ``fun_batch((B, d)) -> (B, n)`` at ``unit``: (n, d).

    All 2d points are evaluated in one batch; at a box edge the difference is one-sided, inward.
    """
    d = unit.size
    up = np.minimum(unit + step, 1.0)
    down = np.maximum(unit - step, 0.0)
    pts = np.vstack(
        [unit[None], np.where(np.eye(d, dtype=bool), up, unit), np.where(np.eye(d, dtype=bool), down, unit)]
    )
    r = fun_batch(pts)
    return ((r[1 : d + 1] - r[d + 1 :]) / (up - down)[:, None]).T


def bootstrap(
    fun: Callable[[np.ndarray], np.ndarray],
    jac: Callable[[np.ndarray], np.ndarray],
    unit: np.ndarray,
    est: Estimate,
    space: ParameterSpace,
    samples: int,
    seed: int,
    progress: Callable[[int, int], None] | None = None,
    max_nfev: int = 40,
) -> dict:
    """Parametric bootstrap of the fit: the standard errors it finds beside the Jacobian's.

    Each replicate perturbs the scaled residuals by ε ~ N(0, s²) — new measurements
    with the assumed noise — and refits from the optimum, bounded as the fit was.
    Returns, per key, the bootstrap standard error of the coordinate and its ratio
    to the Jacobian's (1 where the linearisation holds; ``None`` where either is not
    finite or the value sits on a bound).
    """
    from scipy.optimize import least_squares

    rng = np.random.default_rng(seed)
    base = fun(unit)
    lo_c, span = space.scale()
    coords = np.zeros((samples, unit.size))
    for i in range(samples):
        eps = rng.normal(0.0, np.sqrt(est.s2), base.size)
        res = least_squares(
            lambda u, eps=eps: fun(u) - eps, unit, jac=jac, bounds=(0.0, 1.0), method="trf", max_nfev=max_nfev
        )
        coords[i] = lo_c + res.x * span
        if progress:
            progress(i + 1, samples)
    sd_boot = coords.std(axis=0, ddof=1)
    sd_jac = np.sqrt(np.diag(est.covariance))
    out = {}
    for j, key in enumerate(space.keys):
        ok = np.isfinite(sd_jac[j]) and sd_jac[j] > 0 and not est.bound[j]
        out[key] = {
            "std_coordinate": float(sd_boot[j]),
            "std_coordinate_jacobian": float(sd_jac[j]) if np.isfinite(sd_jac[j]) else None,
            "ratio": float(sd_boot[j] / sd_jac[j]) if ok else None,
        }
    return {"samples": samples, "seed": seed, "parameters": out}


def with_bootstrap(est: Estimate, boot: dict) -> Estimate:
    """``est`` with each status judged by the larger of the Jacobian's and the bootstrap's relative
    standard error: a parameter is only *determined* when both say so."""
    import dataclasses

    status = []
    for j, key in enumerate(est.keys):
        sd_boot = boot["parameters"][key]["std_coordinate"]
        rse_boot = sd_boot if est.logarithmic[j] else sd_boot / max(abs(float(est.values[j])), 1e-300)
        rse = max(float(np.nan_to_num(est.rse[j], nan=np.inf)), rse_boot)
        status.append(
            "on bound"
            if est.bound[j]
            else "determined"
            if rse <= DETERMINED_RSE
            else "loose"
            if rse <= LOOSE_RSE
            else "undetermined"
        )
    return dataclasses.replace(est, status=tuple(status))


#: walkers of the region sampler, its stretch-move scale, burn-in steps and thinning (steps between draws kept)
REGION_WALKERS, STRETCH_SCALE, REGION_BURN_IN, REGION_THIN = 64, 2.0, 150, 10
#: scales c of the sampler's starting draws N(û, c²Σ), widest first
START_SCALES = (1.0, 0.3, 0.1, 0.03, 0.01, 0.003)


def _region_start(
    logp: Callable[[np.ndarray], np.ndarray],
    unit: np.ndarray,
    covariance: np.ndarray | None,
    walkers: int,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray]:
    """Starting walkers (walkers, d) inside the region and their log densities (walkers,):
    :func:`region_draws`. Undetermined (infinite-variance) coordinates are spread
    uniformly over ±c of the unit box; the rest from N(0, c²Σ) through its eigen-square-root."""
    d = unit.size
    cov = np.eye(d) * 1e-6 if covariance is None else np.array(covariance, float)
    inf = ~np.isfinite(np.diag(cov))
    sub = np.where(np.outer(~inf, ~inf), np.nan_to_num(cov, posinf=0.0, neginf=0.0), 0.0)
    lam, vec = np.linalg.eigh(0.5 * (sub + sub.T))
    root = vec * np.sqrt(np.clip(lam, 0.0, None))
    x_all, lp_all = [], []
    for c in START_SCALES:
        step = c * (rng.standard_normal((walkers, d)) @ root.T)
        step[:, inf] = c * (2 * rng.random((walkers, int(inf.sum()))) - 1)
        y = unit + step
        lp = logp(y)
        x_all.append(y[np.isfinite(lp)])
        lp_all.append(lp[np.isfinite(lp)])
        if sum(len(v) for v in lp_all) >= walkers:
            break
    x, lp = np.vstack([*x_all, unit[None]]), np.concatenate([*lp_all, np.zeros(1)])
    pick = np.arange(walkers) % len(lp)  # the widest scale's walkers first; the optimum repeats if none landed
    return x[pick].copy(), lp[pick].copy()


def region_draws(
    fun_batch: Callable[[np.ndarray], np.ndarray],
    unit: np.ndarray,
    s2: float,
    samples: int,
    seed: int,
    covariance: np.ndarray | None = None,
    confidence: float = 0.95,
    walkers: int = REGION_WALKERS,
    burn_in: int = REGION_BURN_IN,
    thin: int = REGION_THIN,
) -> tuple[np.ndarray, dict]:
    """Draws from the likelihood confidence region of a least-squares fit, in the unit box.

    The region is {u : Σr(u)² − Σr(û)² ≤ s²·χ²_p(confidence)} inside the box — the
    Gauss–Newton ellipsoid of :func:`estimate` without the linearisation (in the linear
    limit the two coincide). Draws follow the density ∝ exp(−(Σr² − Σr̂²)/(2s²)) (a flat
    prior on the fit's coordinates) cut to the region, as the Gaussian draws of the
    linearised region are N(θ̂, Σ) cut to the ellipsoid. Sampler: an ensemble of
    ``walkers`` chains alternating the affine-invariant stretch move (Goodman & Weare
    2010) and the differential-evolution move (ter Braak 2006), which both adapt to a
    long, correlated region; every step evaluates ``fun_batch`` ((B, d) → (B, n)
    scaled residuals) on half the walkers at a time. The chains start inside the
    region, spread along it: draws of N(û, c²·``covariance``) (the linearised region in
    unit coordinates, (d, d), ``inf`` where undetermined) at the widest of the scales
    ``START_SCALES`` that lands inside; without it, a small ball at the optimum. Then
    ``burn_in`` steps are discarded and every ``thin``-th ensemble kept.

    Returns the draws (samples, d) and diagnostics: the threshold, acceptance rate and
    the quantiles of Σr² − Σr̂² over the draws.
    """
    from scipy.stats import chi2

    d = unit.size
    walkers = max(walkers + walkers % 2, 2 * d + 2)
    base = fun_batch(unit[None])[0]
    ss0 = float(base @ base)
    limit = s2 * float(chi2.ppf(confidence, d))
    rng = np.random.default_rng(seed)

    def logp(u: np.ndarray) -> np.ndarray:
        out = np.full(u.shape[0], -np.inf)
        inside = np.all((u >= 0.0) & (u <= 1.0), axis=1)
        if inside.any():
            r = fun_batch(u[inside])
            excess = np.sum(r**2, axis=1) - ss0
            out[inside] = np.where(excess <= limit, -0.5 * excess / s2, -np.inf)
        return out

    x, lp = _region_start(logp, unit, covariance, walkers, rng)
    half = walkers // 2
    kept: list[np.ndarray] = []
    kept_lp: list[np.ndarray] = []
    accepted = proposed = 0
    step = 0
    while sum(k.shape[0] for k in kept) < samples:
        for first in (True, False):
            move = slice(0, half) if first else slice(half, walkers)
            other = x[half:] if first else x[:half]
            if step % 2 == 0:  # stretch move
                z = ((STRETCH_SCALE - 1.0) * rng.random(half) + 1.0) ** 2 / STRETCH_SCALE
                partner = other[rng.integers(0, other.shape[0], half)]
                y = partner + z[:, None] * (x[move] - partner)
                log_z = (d - 1) * np.log(z)
            else:  # differential-evolution move: a scaled difference of two other walkers
                a = rng.integers(0, other.shape[0], half)
                b = (a + rng.integers(1, other.shape[0], half)) % other.shape[0]
                gamma = 1.0 if step % 10 == 1 else 2.38 / np.sqrt(2 * d)
                y = x[move] + gamma * (1 + 1e-2 * rng.standard_normal((half, 1))) * (other[a] - other[b])
                log_z = np.zeros(half)
            lp_y = logp(y)
            with np.errstate(invalid="ignore"):
                ok = np.log(rng.random(half)) < log_z + lp_y - lp[move]
            x[move] = np.where(ok[:, None], y, x[move])
            lp[move] = np.where(ok, lp_y, lp[move])
            if step >= burn_in:
                accepted, proposed = accepted + int(ok.sum()), proposed + half
        step += 1
        if step > burn_in and (step - burn_in) % thin == 0:
            kept.append(x.copy())
            kept_lp.append(lp.copy())
    draws = np.vstack(kept)[:samples]
    excess = -2.0 * s2 * np.concatenate(kept_lp)[:samples]
    info = {
        "threshold": limit,
        "variance_factor": s2,
        "walkers": walkers,
        "burn_in": burn_in,
        "thin": thin,
        "acceptance": accepted / max(proposed, 1),
        "excess_quantiles": [float(q) for q in np.percentile(excess, [5, 50, 95, 100])],
    }
    return draws, info
