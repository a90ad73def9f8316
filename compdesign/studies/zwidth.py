"""Z-width: the virtual environments K + B·s a device and its compensator render.

Z-width (Colgate & Brown 1994) is the range of virtual impedances a haptic device
renders stably. Here the environment Z_e of the loop (eqs. 2-14 and 2-20 of the thesis)
is a spring K [N/m] with a damper B [N·s/m], K + B·s on continuous loops and
K + B·(1 − z⁻¹)/T on the exact sampled-data loop
(:func:`~compdesign.analysis.loops.environment_response`). For each damping B of a grid,
:func:`zwidth` finds K_max(B), the edge of the stiffnesses that meet the criterion
starting from the search floor: the first failure of a geometric scan (``SCAN_POINTS``
over the search range, a factor of about 1.8 per step), closed by bisection. Criteria:

``stable``
    the exact sampled-data loop's closed-loop eigenvalues lie inside the unit circle;
``margins``
    stable, and every gain and phase crossover meets the design's GM/PM floors
    (exact discrete loop);
``passive``
    the device side alone (no human) is passive: its sampled driving-point impedance
    Z_s(z) = b + T·H(z)/(z − 1) has Re Z_s ≥ 0 on the unit circle up to Nyquist, with H
    the digital force law per sampled position and b the manipulator damping
    (Colgate & Schenkel 1997; docs/references.md §7). For a pure virtual wall
    H = K + B·(1 − z⁻¹)/T this is b ≥ K·T/2 + |B|.

Each boundary point is bracketed on a geometric scan of K and then bisected to a
relative width of ``BISECT_RTOL``; it is verified just inside (K_max·(1 − δ) passes)
and just outside (K_max·(1 + δ) fails). All damping values, and all humans of a
population, are evaluated together: rows are (damping, human) pairs, damping first.
"""

from __future__ import annotations

import copy
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from compdesign.analysis.evaluation import Evaluator
from compdesign.analysis.loops import HapticLoop, LoopConstants
from compdesign.analysis.metrics import LoopFactors
from compdesign.errors import ProblemError
from compdesign.model.compensator import Compensator
from compdesign.model.plant import PlantParameters

if TYPE_CHECKING:
    import numpy.typing as npt

    from compdesign.model.problem import Problem

CRITERIA = ("stable", "margins", "passive")
#: the stiffness search range [N/m]: floor (must pass, else no stiffness works) and ceiling
K_FLOOR_N_PER_M, K_CEILING_N_PER_M = 1e-2, 1e6
#: geometric scan points over the search range, and the bisection's final relative bracket
SCAN_POINTS, BISECT_RTOL = 33, 1e-7
#: relative step of the verification just inside and just outside each boundary point
VERIFY_STEP = 1e-5
#: the passivity check's grid on (0, π/T]: this many even and this many logarithmic points
#: (from ``PASSIVE_LOWEST`` × Nyquist), and golden-section steps at its minimum
PASSIVE_POINTS, PASSIVE_LOWEST, PASSIVE_REFINE = 2048, 1e-7, 60
#: ``humans`` value for the device alone (no human holds the handle)
NO_HUMAN = "none"

Check = Callable[[np.ndarray, np.ndarray], np.ndarray]


@dataclass(frozen=True)
class ZWidth:
    """The Z-width boundary of one compensator.

    Attributes
    ----------
    criterion : ``stable``, ``margins`` or ``passive``
    human : ``nominal``, ``none`` or the name of a range of humans
    humans : how many humans the criterion holds for at every boundary point
    damping_n_s_per_m : (D,) virtual damping B [N·s/m]
    k_max_n_per_m : (D,) largest stiffness K_max(B) [N/m]; NaN if the search floor already
        fails; the ceiling if nothing fails below it (``bounded`` false)
    bounded : (D,) a failing stiffness was found below the ceiling
    verified : (D,) K_max·(1 − VERIFY_STEP) passes and K_max·(1 + VERIFY_STEP) fails
        (true where there is no boundary to verify)
    k_max_at_zero_damping : K_max at B = 0 [N/m] (NaN if none)
    k_search_n_per_m : (floor, ceiling) of the search [N/m]
    label : what the compensator is (``none``, ``reference``, a result file)
    compensator : the compensator, ``None`` for C = 1
    seconds : wall time of the computation [s]
    """

    criterion: str
    human: str
    humans: int
    damping_n_s_per_m: np.ndarray
    k_max_n_per_m: np.ndarray
    bounded: np.ndarray
    verified: np.ndarray
    k_max_at_zero_damping: float
    k_search_n_per_m: tuple[float, float]
    label: str = ""
    compensator: Compensator | None = field(default=None, repr=False)
    seconds: float = 0.0

    @property
    def area(self) -> float:
        """Area of the region {(B, K): 0 ≤ K ≤ K_max(B)} over the damping grid [N²·s/m²], trapezoidal.

        A damping with no renderable stiffness counts as K_max = 0.
        """
        k = np.nan_to_num(self.k_max_n_per_m, nan=0.0)
        b = self.damping_n_s_per_m
        return float(np.sum(0.5 * (k[1:] + k[:-1]) * np.diff(b))) if b.size > 1 else 0.0

    def to_dict(self) -> dict:
        """The JSON object of ``compdesign zwidth`` (``k_max`` null where nothing works)."""

        def num(x: float) -> float | None:
            return float(x) if np.isfinite(x) else None

        return {
            "criterion": self.criterion,
            "human": self.human,
            "humans": self.humans,
            "label": self.label,
            "compensator": self.compensator.to_dict() if self.compensator else None,
            "boundary": [
                {"damping": float(b), "k_max": num(k), "bounded": bool(bd), "verified": bool(v)}
                for b, k, bd, v in zip(self.damping_n_s_per_m, self.k_max_n_per_m, self.bounded, self.verified)
            ],
            "k_max_at_zero_damping": num(self.k_max_at_zero_damping),
            "area": self.area,
            "units": {"damping": "N*s/m", "k_max": "N/m", "area": "N^2*s/m^2"},
            "k_search": list(self.k_search_n_per_m),
            "verified": bool(self.verified.all()),
            "seconds": round(self.seconds, 4),
        }


def damping_grid(text: str) -> np.ndarray:
    """``LOW:HIGH:N`` → N evenly spaced dampings [N·s/m] (``--damping``)."""
    parts = text.split(":")
    try:
        low, high, count = float(parts[0]), float(parts[1]), int(parts[2])
        if len(parts) != 3:
            raise ValueError
    except (ValueError, IndexError):
        raise ProblemError(f"--damping {text}: expected LOW:HIGH:N, e.g. -5:50:56") from None
    if not (np.isfinite(low) and np.isfinite(high) and low < high and count >= 2):
        raise ProblemError(f"--damping {text}: needs finite LOW < HIGH and N >= 2")
    return np.linspace(low, high, count)


def zwidth(
    problem: Problem,
    arch: str,
    compensator: Compensator | None,
    damping_n_s_per_m: npt.ArrayLike,
    criterion: str = "stable",
    humans: dict | str | None = None,
    human: str = "nominal",
    label: str = "",
    min_gm_db: float | None = None,
    min_pm_deg: float | None = None,
    k_search_n_per_m: tuple[float, float] = (K_FLOOR_N_PER_M, K_CEILING_N_PER_M),
    progress: Callable[[], None] | None = None,
) -> ZWidth:
    """K_max(B) over a damping grid for one compensator (module docstring).

    Parameters
    ----------
    problem : Problem; its environment is replaced by each (K, B)
    arch : ``open`` or ``closed``
    compensator : C(s), ``None`` for C = 1
    damping_n_s_per_m : (D,) virtual damping B [N·s/m]
    criterion : ``stable``, ``margins`` or ``passive``
    humans : ``None`` (the problem's human), ``"none"`` (the device alone) or a population,
        dotted key → (H,) values as for :meth:`HapticLoop.from_values`
    human : how to name ``humans`` in the result
    min_gm_db, min_pm_deg : floors of ``margins`` [dB, deg]; default the problem's ``[design]``
    k_search_n_per_m : (floor, ceiling) of the stiffness search [N/m]
    progress : called after every evaluation of the criterion on all rows (a progress bar)
    """
    if criterion not in CRITERIA:
        raise ProblemError(f"--criterion {criterion}: unknown (known: {', '.join(CRITERIA)})")
    floor, ceiling = (float(v) for v in k_search_n_per_m)
    if not 0 < floor < ceiling:
        raise ProblemError(f"stiffness search range {floor:g}..{ceiling:g} N/m: needs 0 < floor < ceiling")
    t0 = time.perf_counter()
    damping = np.asarray(damping_n_s_per_m, float)
    rows_b = damping if np.any(damping == 0) else np.append(damping, 0.0)
    n_humans = 1 if humans is None or isinstance(humans, str) else len(next(iter(humans.values())))
    single = criterion == "passive" or (criterion == "stable" and n_humans == 1)
    loop = _loop(problem, arch, humans, 1 if single else rows_b.size)
    comp = compensator or Compensator(1.0)
    if criterion == "passive":
        check = passive_check(loop, comp)
    elif criterion == "stable":
        check = stable_check(loop, comp, n_humans)
    else:
        d = problem.design
        check = margins_check(
            loop,
            comp,
            n_humans,
            problem.f_min_hz,
            problem.band_db,
            d.min_gm_db if min_gm_db is None else min_gm_db,
            d.min_pm_deg if min_pm_deg is None else min_pm_deg,
        )
    if progress is not None:
        inner, report = check, progress

        def check(k: np.ndarray, b: np.ndarray) -> np.ndarray:
            ok = inner(k, b)
            report()
            return ok

    k_max, bounded, verified = boundary(check, rows_b, floor, ceiling)
    zero = int(np.flatnonzero(rows_b == 0)[0])
    keep = slice(0, damping.size)
    return ZWidth(
        criterion,
        human,
        n_humans,
        damping,
        k_max[keep],
        bounded[keep],
        verified[keep],
        float(k_max[zero]),
        (floor, ceiling),
        label,
        compensator,
        time.perf_counter() - t0,
    )


def stable_stiffness_limit(problem: Problem, arch: str, compensator: Compensator | None) -> float:
    """The largest stable stiffness at B = 0 with the problem's human [N/m]; NaN if none."""
    return zwidth(problem, arch, compensator, np.array([0.0])).k_max_at_zero_damping


def report_summary(problem: Problem, arch: str, compensator: Compensator | None) -> dict:
    """The ``zwidth`` entry of the ``design`` and ``evaluate`` JSON: :func:`stable_stiffness_limit`."""
    k = stable_stiffness_limit(problem, arch, compensator)
    return {
        "criterion": "stable",
        "human": "nominal",
        "damping": 0.0,
        "k_max_at_zero_damping": float(k) if np.isfinite(k) else None,
    }


# --------------------------------------------------------------------------- search
def boundary(
    check: Check, damping: np.ndarray, floor: float, ceiling: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """K_max for every damping: a geometric scan brackets the first failure, bisection closes it.

    ``check(k (D,), b (D,)) -> (D,) bool``. Returns K_max (D,) [N/m] (NaN if ``floor``
    fails, ``ceiling`` if nothing fails), bounded (D,) and verified (D,).
    """
    scan = np.geomspace(floor, ceiling, SCAN_POINTS)
    n = damping.size
    first_fail = np.full(n, SCAN_POINTS)
    for j, k in enumerate(scan):
        todo = first_fail == SCAN_POINTS
        if not todo.any():
            break
        ok = check(np.full(n, k), damping)
        first_fail = np.where(todo & ~ok, j, first_fail)
    bounded = first_fail < SCAN_POINTS
    inside = first_fail > 0
    active = bounded & inside
    lo = np.where(active, scan[np.maximum(first_fail - 1, 0)], floor)
    hi = np.where(active, scan[np.minimum(first_fail, SCAN_POINTS - 1)], floor)
    steps = int(np.ceil(np.log2(np.log(scan[1] / scan[0]) / np.log1p(BISECT_RTOL)))) + 1
    for _ in range(steps if active.any() else 0):
        mid = np.sqrt(lo * hi)
        ok = check(mid, damping)
        lo, hi = np.where(active & ok, mid, lo), np.where(active & ~ok, mid, hi)
    k_max = np.where(~inside, np.nan, np.where(bounded, lo, ceiling))
    verified = np.ones(n, bool)
    if active.any():
        edge = np.where(active, lo, floor)
        verified = ~active | (check(edge * (1 - VERIFY_STEP), damping) & ~check(edge * (1 + VERIFY_STEP), damping))
    return k_max, bounded & inside, verified


# --------------------------------------------------------------------------- criteria
def _loop(problem: Problem, arch: str, humans: dict | str | None, copies: int) -> HapticLoop:
    """The exact discrete loop of the humans repeated ``copies`` times (rows damping-first, human last)."""
    if isinstance(humans, str):
        if humans != NO_HUMAN:
            raise ProblemError(f"--human {humans}: expected nominal, none or a range name")
        base = PlantParameters.from_problems([problem])
        cols = {k: np.repeat(v, copies) for k, v in base.__dict__.items()}
        params = PlantParameters(**{**cols, "kf": np.zeros(copies), "bf": np.zeros(copies)})
        consts = LoopConstants(*(np.full(copies, float(getattr(problem, k))) for k in ("Ze", "Kp", "Ki", "Be")))
        return HapticLoop(params, consts, problem.T, arch, "discrete")
    values = {k: np.tile(np.asarray(v, float), copies) for k, v in (humans or {}).items()}
    if not values and copies > 1:  # copies of the problem's own human
        values = {"environment.Ze": np.full(copies, problem.Ze)}
    return HapticLoop.from_values(problem, arch, "discrete", values)


def _repeat(comp: Compensator, rows: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    g, z, p = comp.arrays()
    return np.repeat(g, rows), np.repeat(z, rows, axis=0), np.repeat(p, rows, axis=0)


def stable_check(loop: HapticLoop, comp: Compensator, humans: int) -> Check:
    """Closed-loop eigenvalues of the exact sampled-data loop, every human stable."""

    def check(k: np.ndarray, b: np.ndarray) -> np.ndarray:
        env = loop.with_environment(np.repeat(k, humans), np.repeat(b, humans))
        stable, _ = env.stability(*_repeat(comp, k.size * humans))
        return np.asarray(np.asarray(stable).reshape(k.size, humans).all(axis=1))

    return check


def margins_check(
    loop: HapticLoop,
    comp: Compensator,
    humans: int,
    f_min_hz: float,
    band_db: float,
    min_gm_db: float,
    min_pm_deg: float,
) -> Check:
    """Stable, |GM| ≥ ``min_gm_db`` and PM ≥ ``min_pm_deg`` at every crossover, exact discrete loop, every human.

    L/C is linear in the environment and the interval grid depends only on the plant, so
    the grid and the loop factor are computed once with Z_e = 1 and each check multiplies
    the factor by Z_e(e^{jωT}) of its rows; crossings are then refined, and stability
    taken, on the loop with the rows' own environment. Only the margins of these
    evaluators are read (their transparency band is not the point here).
    """
    rows = loop.batch
    base = Evaluator(loop.with_environment(np.ones(rows), np.zeros(rows)), f_min_hz, band_db)
    omega = base.factors.omega
    flat = omega.reshape(rows, -1)

    def check(k: np.ndarray, b: np.ndarray) -> np.ndarray:
        env = loop.with_environment(np.repeat(k, humans), np.repeat(b, humans))
        ev = copy.copy(base)
        ev.loop = env
        scale = env.environment_response(flat).reshape(omega.shape)
        ev.factors = LoopFactors.build(
            omega, base.factors.comp_omega, base.factors.transparency, base.factors.loop * scale
        )
        r = ev(*_repeat(comp, k.size * humans))
        with np.errstate(invalid="ignore"):
            ok = r.stable & (np.abs(r.gm_db) >= min_gm_db) & (r.pm_deg >= min_pm_deg)
        return np.asarray(ok.reshape(k.size, humans).all(axis=1))

    return check


def passive_check(loop: HapticLoop, comp: Compensator) -> Check:
    """Re Z_s(e^{jωT}) ≥ 0 for 0 < ω ≤ π/T on every plant of ``loop`` (Colgate & Schenkel 1997).

    Z_s(z) = b_m + T·H(z)/(z − 1) with H(z) = g·C(z)·z^{−k}·(K + B·(1 − z⁻¹)/T): the held
    force per sampled handle position, g the actuator's force gain and k its whole
    samples of delay. Its real part is b_m + K·a(ω) + B·c(ω) with a = Re{T·H₁/(z − 1)} and
    c = Re{H₁/z}, H₁ = g·C(z)·z^{−k}. The accounting needs the held force to act on the
    mass–damper itself: the open architecture, no actuator lag, whole-sample delays.
    """
    p = loop.params
    if loop.arch != "open":
        raise ProblemError(
            "--criterion passive: needs --arch open (a sampled force loop on the port force "
            "is not passive in the Colgate-Schenkel sense)"
        )
    if p.has_actuator_lag:
        raise ProblemError(
            "--criterion passive: actuator.bandwidth_hz must be none (the held force must act "
            "directly on the manipulator)"
        )
    samples = np.asarray(p.delay_s) / loop.T
    if np.any(np.abs(samples - np.round(samples)) > 1e-9):
        raise ProblemError("--criterion passive: actuator.delay_s must be a whole number of samples")
    delay = np.round(samples)
    g, zeros, poles = comp.arrays()
    T = loop.T

    def coefficients(omega: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """a (P, F) [s] and c (P, F) [-] at ω (P, F) [rad/s]."""
        z = np.exp(1j * omega * T)
        z_minus_1 = 2j * np.sin(omega * T / 2) * np.exp(0.5j * omega * T)  # e^{jωT} − 1 without cancellation
        h1 = (
            loop.compensator_response(omega, g, zeros, poles) * np.asarray(p.force_gain)[:, None] * z ** -delay[:, None]
        )
        return (T * h1 / z_minus_1).real, (h1 / z).real

    nyquist = np.pi / T
    grid = nyquist * np.unique(
        np.concatenate(
            [np.linspace(0.0, 1.0, PASSIVE_POINTS + 1)[1:], np.geomspace(PASSIVE_LOWEST, 1.0, PASSIVE_POINTS)]
        )
    )
    a, c = coefficients(np.broadcast_to(grid, (p.batch, grid.size)))
    bm = p.bm[:, None]

    def re_z(k: np.ndarray, b: np.ndarray, w: np.ndarray) -> np.ndarray:
        """Re Z_s at ω = w (D, P) [rad/s] for the rows' K (D,), B (D,): (D, P) [N·s/m]."""
        a_w, c_w = coefficients(np.ascontiguousarray(w.T))
        return bm[:, 0] + k[:, None] * a_w.T + b[:, None] * c_w.T

    def check(k: np.ndarray, b: np.ndarray) -> np.ndarray:
        re = bm[None] + k[:, None, None] * a[None] + b[:, None, None] * c[None]  # (D, P, F)
        worst = np.argmin(re, axis=2)  # (D, P)
        best = re.min(axis=2)
        # golden-section search for the minimum between the neighbours of the worst grid point
        lo = np.where(worst > 0, grid[np.maximum(worst - 1, 0)], 0.5 * grid[0])
        hi = grid[np.minimum(worst + 1, grid.size - 1)]
        ratio = (np.sqrt(5.0) - 1) / 2
        for _ in range(PASSIVE_REFINE):
            x1, x2 = hi - ratio * (hi - lo), lo + ratio * (hi - lo)
            f1, f2 = re_z(k, b, x1), re_z(k, b, x2)
            best = np.minimum(best, np.minimum(f1, f2))
            left = f1 < f2
            hi, lo = np.where(left, x2, hi), np.where(left, lo, x1)
        return (best >= 0).all(axis=1)

    return check
