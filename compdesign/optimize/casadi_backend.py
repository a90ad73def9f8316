"""casadi backend: IPOPT with automatic differentiation on a band-edge formulation.

Decision variables are θ = ln[K, z…, p…], the band edge u = ln ω_b and one
log-frequency per tracked crossover of L. The NLP is

    maximise u
    s.t.  |ln|G_transp(jω_j)|²| ≤ 2ℓ        at ω_j = ω_min·(ω_b/ω_min)^{t_j}, t_j ∈ [0, 1]
          ln|C(jω_k)|² ≤ 2·ln(peak)         on a fixed grid, at DC and at ω → ∞
          ln|L(jω_c)|² = 0,  Re L/|L| ≥ −cos(PM_min)        per gain crossover ω_c
          Im L/|L| = 0,  −10^{−GM/20} ≤ Re L ≤ 0             per phase crossover ω_p
          θ in its box

with ℓ the guarded corridor half-width (in nepers). The band grid moves with ω_b,
so the band edge is a smooth decision variable that a gradient method can climb.
CasADi has no complex type: every complex value is a pair of real expressions
(:class:`SymComplex`). The plant enters through its modal form, evaluated at the
symbolic frequency.

Semi-infinite refinement: after each solve the exact evaluator re-checks the
design on the full interval grid. A corridor exit between band points adds that
point (as a parameter, with no rebuild), a peak-gain excess adds its frequency,
and a change in the set of crossovers rebuilds the crossing variables; then the
NLP is solved again from where it stopped. A design is returned with its exact
figures only.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from ..compensator import peak_gain
from ..errors import CompdesignError
from ..loops import HapticLoop, combine, force_controller
from .spec import DesignSpec, assess, design_evaluator

#: band points of the moving grid, and parameter slots for refinement points
BAND_POINTS = 32
BAND_SLOTS = 8
PEAK_GRID_RAD_S = np.logspace(-3, 6, 24)
PEAK_SLOTS = 4
#: refinement rounds per start
EXCHANGE_ROUNDS = 6
#: transparency extrema this close to the corridor [dB] are tracked exactly, and phase
#: crossovers this far above the GM floor [dB] (the others cannot bind in one round)
EXTREMUM_DB, TRACK_GM_DB = 1.0, 20.0
#: the NLP keeps this much further inside its constraints than the exact check,
#: so that IPOPT's feasibility tolerance never decides a corridor exit
NLP_INNER_DB, NLP_INNER_DEG = 1e-4, 1e-3
#: later rounds restart from the previous round's primal-dual point
IPOPT_WARM = {"ipopt.warm_start_init_point": "yes", "ipopt.warm_start_bound_push": 1e-8,
              "ipopt.warm_start_mult_bound_push": 1e-8, "ipopt.mu_init": 1e-5}
IPOPT_OPTIONS = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes", "ipopt.max_iter": 250,
                 "ipopt.mu_strategy": "adaptive",
                 "ipopt.tol": 1e-10, "ipopt.constr_viol_tol": 1e-10, "ipopt.acceptable_tol": 1e-8}


class SymComplex:
    """A complex number as two casadi expressions (casadi has no complex type)."""

    __slots__ = ("re", "im")

    def __init__(self, re, im=0.0):
        self.re, self.im = re, im

    @staticmethod
    def of(v) -> "SymComplex":
        if isinstance(v, SymComplex):
            return v
        v = complex(v)
        return SymComplex(v.real, v.imag)

    def __add__(self, o):
        o = SymComplex.of(o)
        return SymComplex(self.re + o.re, self.im + o.im)

    __radd__ = __add__

    def __sub__(self, o):
        o = SymComplex.of(o)
        return SymComplex(self.re - o.re, self.im - o.im)

    def __rsub__(self, o):
        return SymComplex.of(o) - self

    def __neg__(self):
        return SymComplex(-self.re, -self.im)

    def __mul__(self, o):
        o = SymComplex.of(o)
        return SymComplex(self.re * o.re - self.im * o.im, self.re * o.im + self.im * o.re)

    __rmul__ = __mul__

    def __truediv__(self, o):
        o = SymComplex.of(o)
        d = o.re * o.re + o.im * o.im
        return SymComplex((self.re * o.re + self.im * o.im) / d, (self.im * o.re - self.re * o.im) / d)

    def __rtruediv__(self, o):
        return SymComplex.of(o) / self

    def abs2(self):
        return self.re * self.re + self.im * self.im


# --------------------------------------------------------------------------- symbolic loop
class SymbolicLoop:
    """The design loop's G_transp and L at a symbolic frequency, from the plant's modal form."""

    def __init__(self, problem, spec: DesignSpec):
        self.loop = HapticLoop.from_problem(problem, spec.arch, spec.loop)
        resp = self.loop._response
        if not resp.modal.all():
            raise CompdesignError("the plant is nearly defective (repeated modes): the casadi backend needs its "
                                  "modal form; use --backend scipy")
        self.poles = resp.poles[0]
        self.residues = resp.residues[0]  # (2, m, n): F_h and X_m per input (m = 2: delayed hold)
        self.delay_s = float(problem.actuator.delay_s)
        self.delay_samples = int(self.loop.delay_samples[0])
        self.spec, self.T = spec, problem.T

    def factors(self, ca, w):
        """G_transp/C and L/C at ω = w (casadi scalar) [rad/s], as :meth:`HapticLoop.factors`."""
        T, discrete = self.T, self.loop.is_discrete
        x = SymComplex(ca.cos(w * T), ca.sin(w * T)) if discrete else SymComplex(0.0, w)

        def modal(res):
            return sum((complex(r) / (x - complex(lam)) for r, lam in zip(res, self.poles)), SymComplex(0.0))

        pf, px = (modal(row[0]) for row in self.residues)
        if discrete and self.loop.delayed:  # (Γ0 + Γ1 z⁻¹)·z^{−k}
            z_inv = SymComplex(ca.cos(w * T), -ca.sin(w * T))
            lag = SymComplex(ca.cos(self.delay_samples * w * T), -ca.sin(self.delay_samples * w * T))
            pf, px = ((p + modal(row[1]) * z_inv) * lag for p, row in zip((pf, px), self.residues))
        if self.loop.kind == "zoh":  # (1 − e^{−jωT})/(jωT) at the plant input, eq. 2-22
            hold = SymComplex(ca.sin(w * T) / (w * T), (ca.cos(w * T) - 1) / (w * T))
            pf, px = pf * hold, px * hold
        if not discrete and self.loop.delayed:  # e^{−jωτ}
            delay = SymComplex(ca.cos(w * self.delay_s), -ca.sin(w * self.delay_s))
            pf, px = pf * delay, px * delay
        c = self.loop.constants
        cm = force_controller(float(c.Kp[0]), float(c.Ki[0]), x, T, discrete) if self.spec.arch == "closed" else None
        return combine(self.spec.arch, pf, px, cm, float(c.Ze[0]))

    def function(self, ca):
        """casadi Function ω → [ln|G_transp/C|², Re L/C, Im L/C, Ω] at ω [rad/s]."""
        w = ca.SX.sym("w")
        t0, l0 = self.factors(ca, w)
        return ca.Function("loop_factors", [w], [ca.log(t0.abs2()), l0.re, l0.im, self.comp_omega(ca, w)])

    def comp_omega(self, ca, w):
        """The compensator's frequency variable Ω: ω, or the Tustin warp (2/T)·tan(ωT/2)."""
        return (2.0 / self.T) * ca.tan(w * self.T / 2) if self.loop.is_discrete else w


def compensator_function(ca, n: int):
    """casadi Function (θ, Ω) → [ln|C(jΩ)|², Re C, Im C, ∂ln|C|²/∂ln Ω] for θ = ln[K, z…, p…] (eq. 2-12)."""
    theta, w = ca.SX.sym("theta", 1 + 2 * n), ca.SX.sym("w")
    log_mag2, slope = 2 * theta[0], 0
    c = SymComplex(ca.exp(theta[0]))
    for i in range(n):
        z2, p2 = ca.exp(2 * theta[1 + i]), ca.exp(2 * theta[1 + n + i])
        log_mag2 += ca.log(w * w + z2) - ca.log(w * w + p2)
        slope += 2 * w * w / (w * w + z2) - 2 * w * w / (w * w + p2)
        c = c * (SymComplex(ca.exp(theta[1 + i]), w) / SymComplex(ca.exp(theta[1 + n + i]), w))
    return ca.Function("compensator", [theta, w], [log_mag2, c.re, c.im, slope])


# --------------------------------------------------------------------------- structure and NLP
@dataclass(frozen=True)
class Structure:
    """What the NLP tracks with decision variables at one point.

    ``gains``: log-frequencies of the gain crossovers; ``phases``: (log-frequency,
    side) of the phase crossovers, side +1 if |L| < 1 there (GM > 0) or −1 if
    |L| > 1 (a gain-reduction margin); ``nyquist``: a discrete loop whose L(−1)
    is negative (a phase crossover pinned at Nyquist); ``peak``: log-frequency of
    an interior maximum of |C(jω)|, held at its stationary point so that the
    peak-gain constraint is exact; ``extrema``: (log-frequency, side) of local
    maxima (+1) and minima (−1) of |G_transp| inside the band and near the
    corridor, held at their stationary points so that the corridor is exact there
    (the local reduction of the semi-infinite problem).
    """

    gains: tuple[float, ...]
    phases: tuple[tuple[float, int], ...]
    nyquist: bool
    peak: float | None
    extrema: tuple[tuple[float, int], ...]

    def signature(self) -> tuple:
        """What changes the active constraint set (frequencies aside)."""
        return (len(self.gains), tuple(s for _, s in self.phases), self.nyquist, self.peak is not None,
                tuple(s for _, s in self.extrema))


#: decision-variable slots for tracked points; unused slots are fixed and their constraints freed
GAIN_SLOTS, PHASE_SLOTS, EXTREMA_SLOTS = 2, 3, 4


@dataclass
class LocalResult:
    """One polished start: the best θ met (exactly assessed on the design loop) and solver statistics."""

    theta: np.ndarray
    assessment: object
    iterations: int
    rounds: int
    statuses: list = field(default_factory=list)


class CasadiDesigner:
    """The band-edge NLP of one problem and spec, built once; structure only changes bounds."""

    def __init__(self, problem, spec: DesignSpec):
        import casadi as ca

        self.ca, self.problem, self.spec = ca, problem, spec
        self.sym = SymbolicLoop(problem, spec)
        self.evaluator = design_evaluator(problem, spec)
        self.lw_min = np.log(2 * np.pi * problem.f_min_hz)
        self.lw_cap = np.log(np.pi / problem.T)
        grid = self.evaluator.grid.coarse
        self.lw_lo, self.lw_hi = np.log(grid.min()), np.log(grid.max())
        self.nyquist_possible = self.sym.loop.is_discrete
        t0 = time.perf_counter()
        self._build()
        self.build_seconds = time.perf_counter() - t0

    def _build(self) -> None:
        ca, spec, sym = self.ca, self.spec, self.sym
        n = spec.sections
        loop_fn, comp_fn = sym.function(ca), compensator_function(ca, n)
        theta = ca.SX.sym("theta", 1 + 2 * n)
        u = ca.SX.sym("u")
        vg, vp, vk, ve = (ca.SX.sym(name, k) for name, k in
                          (("vg", GAIN_SLOTS), ("vp", PHASE_SLOTS), ("vk", 1), ("ve", EXTREMA_SLOTS)))
        t_extra, w_extra = ca.SX.sym("t_extra", BAND_SLOTS), ca.SX.sym("w_extra", PEAK_SLOTS)
        g, lbg, ubg, rows = [], [], [], {}

        def add(key, expr, lo, hi):
            rows.setdefault(key, []).append(len(g))
            g.append(expr)
            lbg.append(lo)
            ubg.append(hi)

        def transparency(logw):
            log_t0, _, _, w_c = loop_fn(ca.exp(logw))
            return comp_fn(theta, w_c)[0] + log_t0

        def loop_at(logw):
            _, re0, im0, w_c = loop_fn(ca.exp(logw))
            _, c_re, c_im, _ = comp_fn(theta, w_c)
            return SymComplex(c_re, c_im) * SymComplex(re0, im0)

        self.ell = 2 * (self.problem.band_db - spec.band_guard_db - NLP_INNER_DB) * np.log(10) / 20
        for t in [float(t) for t in np.linspace(0.0, 1.0, BAND_POINTS)] + [t_extra[i] for i in range(BAND_SLOTS)]:
            add("band", transparency(self.lw_min + t * (u - self.lw_min)), -self.ell, self.ell)
        for i in range(1, n):  # tied sections: all equal to the first (freed unless polishing tied)
            add("tie", theta[1 + i] - theta[1], -np.inf, np.inf)
            add("tie", theta[1 + n + i] - theta[1 + n], -np.inf, np.inf)
        for i in range(EXTREMA_SLOTS):  # stationarity, value, inside the band
            expr = transparency(ve[i])
            add(("ext", i), ca.jacobian(expr, ve[i]), -np.inf, np.inf)
            add(("ext", i), expr, -np.inf, np.inf)
            add(("ext", i), ve[i] - u, -np.inf, np.inf)
        if spec.max_gain_db is not None:
            self.peak = 2 * (spec.max_gain_db - NLP_INNER_DB) * np.log(10) / 20
            add("peak", 2 * theta[0], -np.inf, self.peak)  # ω → ∞: |C| → K
            add("peak", 2 * theta[0] + 2 * ca.sum1(theta[1 : 1 + n] - theta[1 + n :]), -np.inf, self.peak)  # DC
            for w in [float(w) for w in PEAK_GRID_RAD_S] + [w_extra[i] for i in range(PEAK_SLOTS)]:
                add("peak", comp_fn(theta, w)[0], -np.inf, self.peak)
            log_mag2, _, _, slope = comp_fn(theta, ca.exp(vk[0]))
            add("peak_point", slope, -np.inf, np.inf)
            add("peak_point", log_mag2, -np.inf, np.inf)
        for i in range(GAIN_SLOTS):
            lo = loop_at(vg[i])
            add(("gain", i), ca.log(lo.abs2()), -np.inf, np.inf)
            add(("gain", i), lo.re / ca.sqrt(lo.abs2()), -np.inf, np.inf)
        for i in range(PHASE_SLOTS):
            lo = loop_at(vp[i])
            add(("phase", i), lo.im / ca.sqrt(lo.abs2()), -np.inf, np.inf)
            add(("phase", i), lo.re, -np.inf, np.inf)
        if self.nyquist_possible:
            add("nyquist", loop_at(np.log(np.pi / self.problem.T * (1 - 1e-9))).re, -np.inf, np.inf)
        x = ca.vertcat(theta, u, vg, vp, vk, ve)
        nlp = {"x": x, "f": -u, "g": ca.vertcat(*g), "p": ca.vertcat(t_extra, w_extra)}
        self.solver = ca.nlpsol("band_edge", "ipopt", nlp, IPOPT_OPTIONS)
        self.warm_solver = ca.nlpsol("band_edge_warm", "ipopt", nlp, {**IPOPT_OPTIONS, **IPOPT_WARM})
        self.rows = {k: np.array(v) for k, v in rows.items()}
        self.lbg0, self.ubg0 = np.array(lbg), np.array(ubg)
        self.n_theta = 1 + 2 * n
        self.cos_pm = np.cos(np.radians(spec.min_pm_deg + spec.pm_guard_deg + NLP_INNER_DEG))
        self.g_lin = 10 ** (-(spec.min_gm_db + spec.gm_guard_db + NLP_INNER_DB) / 20)

    # ------------------------------------------------------------------ bounds of a structure
    def _bounds(self, st: Structure, tied: bool = False):
        """Variable and constraint bounds, and initial slot values, that realise a structure."""
        lo_t, hi_t = self.spec.log_bounds()
        lbg, ubg = self.lbg0.copy(), self.ubg0.copy()
        if tied and "tie" in self.rows:
            lbg[self.rows["tie"]] = ubg[self.rows["tie"]] = 0.0
        slots_g = np.full(GAIN_SLOTS, self.lw_hi)
        slots_p = np.full(PHASE_SLOTS, self.lw_hi)
        slot_k = np.array([self.lw_hi])
        slots_e = np.full(EXTREMA_SLOTS, self.lw_min)
        free_g, free_p, free_e = np.zeros(GAIN_SLOTS, bool), np.zeros(PHASE_SLOTS, bool), np.zeros(EXTREMA_SLOTS, bool)

        def set_rows(key, bounds):
            for r, (a, b) in zip(self.rows[key], bounds):
                lbg[r], ubg[r] = a, b

        for i, w in enumerate(st.gains[:GAIN_SLOTS]):
            slots_g[i], free_g[i] = w, True
            set_rows(("gain", i), [(0.0, 0.0), (-self.cos_pm, np.inf)])
        for i, (w, side) in enumerate(st.phases[:PHASE_SLOTS]):
            slots_p[i], free_p[i] = w, True
            set_rows(("phase", i), [(0.0, 0.0), (-self.g_lin, 0.0) if side > 0 else (-np.inf, -1.0 / self.g_lin)])
        if st.nyquist:
            set_rows("nyquist", [(-self.g_lin, np.inf)])
        free_k = st.peak is not None and "peak_point" in self.rows
        if free_k:
            slot_k[0] = st.peak
            set_rows("peak_point", [(0.0, 0.0), (-np.inf, self.peak)])
        for i, (w, side) in enumerate(st.extrema[:EXTREMA_SLOTS]):
            slots_e[i], free_e[i] = w, True
            set_rows(("ext", i), [(0.0, 0.0), (-np.inf, self.ell) if side > 0 else (-self.ell, np.inf),
                                  (-np.inf, 0.0)])
        lw_root = np.log(self.spec.root_bounds_rad_s)
        slot_values = np.concatenate([slots_g, slots_p, slot_k, slots_e])
        free = np.concatenate([free_g, free_p, [free_k], free_e])
        slot_lo = np.concatenate([np.full(GAIN_SLOTS + PHASE_SLOTS, self.lw_lo), [lw_root[0] - 3.0],
                                  np.full(EXTREMA_SLOTS, self.lw_min)])
        slot_hi = np.concatenate([np.full(GAIN_SLOTS + PHASE_SLOTS, self.lw_hi), [lw_root[1] + 3.0],
                                  np.full(EXTREMA_SLOTS, self.lw_cap)])
        slot_values = np.clip(slot_values, slot_lo, slot_hi)
        lbx = np.concatenate([lo_t, [self.lw_min], np.where(free, slot_lo, slot_values)])
        ubx = np.concatenate([hi_t, [self.lw_cap], np.where(free, slot_hi, slot_values)])
        return lbx, ubx, lbg, ubg, slot_values

    # ------------------------------------------------------------------ structure
    def structures(self, theta: np.ndarray, band_hz: np.ndarray, assessment) -> list[Structure]:
        """Crossovers, peak and transparency extrema of each θ (B, d), assessed on the design loop."""
        gain, zeros, poles = self.spec.unpack(theta)
        _, w_peak = peak_gain(gain, zeros, poles)
        omega = self.evaluator.grid.flat()
        lg = np.log(np.abs(self.evaluator.loop.responses(omega, gain, zeros, poles)[0]) ** 2)
        # on the discrete loop a crossover at Nyquist is pinned there (L(−1) is real)
        nyq_hz = 0.5 / self.problem.T * (1 - 1e-9) if self.nyquist_possible else np.inf
        gm_floor = self.spec.min_gm_db + self.spec.gm_guard_db
        out = []
        for b in range(theta.shape[0]):
            cross = assessment.evaluation.crossings.for_row(b)
            gains = sorted((c for c in cross if c["type"] == "gain"), key=lambda c: c["pm_deg"])
            phases = sorted((c for c in cross if c["type"] == "phase" and c["freq_hz"] < nyq_hz
                             and abs(c["gm_db"]) < gm_floor + TRACK_GM_DB), key=lambda c: abs(c["gm_db"]))
            interior = self.spec.max_gain_db is not None and 0 < w_peak[b] < np.inf
            out.append(Structure(
                gains=tuple(np.log(2 * np.pi * c["freq_hz"]) for c in gains),
                phases=tuple((np.log(2 * np.pi * c["freq_hz"]), 1 if c["gm_db"] > 0 else -1) for c in phases),
                nyquist=any(c["type"] == "phase" and c["freq_hz"] >= nyq_hz for c in cross),
                peak=float(np.log(w_peak[b])) if interior else None,
                extrema=self._extrema(omega[0], lg[b], band_hz[b])))
        return out

    def _extrema(self, w: np.ndarray, lg: np.ndarray, band_hz: float):
        """Local extrema of ln|G_transp|² (``lg`` on ``w`` [rad/s]) inside the band, near the corridor first."""
        ell = 2 * (self.problem.band_db - self.spec.band_guard_db) * np.log(10) / 20
        near = 2 * EXTREMUM_DB * np.log(10) / 20
        inside = (w > 2 * np.pi * self.problem.f_min_hz) & (w < 2 * np.pi * band_hz)
        found = []
        for i in np.flatnonzero(inside[1:-1]) + 1:
            for side in (1, -1):
                a, b, c = side * lg[i - 1], side * lg[i], side * lg[i + 1]
                if b > a and b >= c and b > ell - near:
                    h0, h1 = np.log(w[i] / w[i - 1]), np.log(w[i + 1] / w[i])
                    den = h1 * (a - b) + h0 * (c - b)  # parabolic vertex in ln ω
                    shift = 0.5 * (h1**2 * (a - b) - h0**2 * (c - b)) / den if den else 0.0
                    found.append((ell - b, np.log(w[i]) + float(np.clip(shift, -h0, h1)), side))
        return tuple((logw, side) for _, logw, side in sorted(found))

    # ------------------------------------------------------------------ solve
    def polish(self, starts: np.ndarray, tied=None) -> list[LocalResult]:
        """Climb the band edge from each start θ (k, d), with semi-infinite refinement.

        The starts advance in lockstep so that the exact checks of a round are one
        batch. ``tied`` (k,) bool keeps the sections of a start equal to each other.
        Each result is the best θ met, with its exact design-loop figures.
        """
        spec = self.spec
        theta = np.array(starts, float, ndmin=2)
        k = theta.shape[0]
        tied = np.zeros(k, bool) if tied is None else np.asarray(tied, bool)
        if tied.any():  # start tied sections from their geometric means
            n = spec.sections
            theta[tied, 1 : 1 + n] = theta[tied, 1 : 1 + n].mean(axis=1, keepdims=True)
            theta[tied, 1 + n :] = theta[tied, 1 + n :].mean(axis=1, keepdims=True)
        first = assess(self.evaluator, spec, theta)
        u = np.log(np.maximum(2 * np.pi * first.band_hz, np.exp(self.lw_min) * 1.01))
        t_extra = np.ones((k, BAND_SLOTS))
        w_extra = np.full((k, PEAK_SLOTS), PEAK_GRID_RAD_S[0])
        n_t, n_w = np.zeros(k, int), np.zeros(k, int)
        iterations, statuses, rounds = np.zeros(k, int), [[] for _ in range(k)], np.zeros(k, int)
        structure = self.structures(theta, first.band_hz, first)
        best = [(theta[i].copy(), _row(first, i)) for i in range(k)]
        active = np.ones(k, bool)
        duals = [None] * k
        for _ in range(EXCHANGE_ROUNDS):
            idx = np.flatnonzero(active)
            if not idx.size:
                break
            for i in idx:
                lbx, ubx, lbg, ubg, slots = self._bounds(structure[i], bool(tied[i]))
                x0 = np.clip(np.concatenate([theta[i], [u[i]], slots]), lbx, ubx)
                args = dict(x0=x0, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg, p=np.concatenate([t_extra[i], w_extra[i]]))
                solver = self.solver
                if duals[i] is not None:
                    solver = self.warm_solver
                    args.update(lam_x0=duals[i][0], lam_g0=duals[i][1])
                sol = solver(**args)
                duals[i] = (np.array(sol["lam_x"]).ravel(), np.array(sol["lam_g"]).ravel())
                stats = solver.stats()
                iterations[i] += stats["iter_count"]
                statuses[i].append(stats["return_status"])
                rounds[i] += 1
                xs = np.array(sol["x"]).ravel()
                if np.all(np.isfinite(xs)):
                    theta[i], u[i] = xs[: self.n_theta], xs[self.n_theta]
                else:
                    active[i] = False
            idx = idx[active[idx]]
            if not idx.size:
                break
            exact = assess(self.evaluator, spec, theta[idx])
            band_nlp = np.exp(u[idx]) / (2 * np.pi)
            new = self.structures(theta[idx], np.maximum(exact.band_hz, band_nlp), exact)
            w_pk = peak_gain(*spec.unpack(theta[idx]))[1]
            for j, i in enumerate(idx):
                row = _row(exact, j)
                if row.merit()[0] <= best[i][1].merit()[0]:
                    best[i] = (theta[i].copy(), row)
                changed = new[j].signature() != structure[i].signature()
                structure[i] = new[j]
                if 0 < exact.band_hz[j] < band_nlp[j] * (1 - 1e-7) and n_t[i] < BAND_SLOTS:
                    # a corridor exit between band points: make it a band point
                    t_extra[i, n_t[i]] = (np.log(2 * np.pi * exact.band_hz[j]) - self.lw_min) / (u[i] - self.lw_min)
                    n_t[i] += 1
                    changed = True
                if (spec.max_gain_db is not None and exact.peak_db[j] > spec.max_gain_db and n_w[i] < PEAK_SLOTS
                        and 0 < w_pk[j] < np.inf):
                    w_extra[i, n_w[i]] = w_pk[j]
                    n_w[i] += 1
                    changed = True
                active[i] = changed
        return [LocalResult(best[i][0], best[i][1], int(iterations[i]), int(rounds[i]), statuses[i])
                for i in range(k)]


def _row(a, i: int):
    """Row ``i`` of an :class:`~compdesign.optimize.spec.Assessment` as a batch of one."""
    from .spec import Assessment

    return Assessment(*(getattr(a, f)[i : i + 1] for f in ("band_hz", "gm_db", "pm_deg", "stable", "peak_db",
                                                           "violation")), evaluation=None)


# --------------------------------------------------------------------------- backend
_DESIGNERS: dict[tuple, CasadiDesigner] = {}
#: starts of the multistart (equal-section ones included)
STARTS = 10


def designer(problem, spec: DesignSpec) -> CasadiDesigner:
    """A :class:`CasadiDesigner` cached per (problem, spec): NLPs are built once per process."""
    key = (problem.hash, spec)
    if key not in _DESIGNERS:
        _DESIGNERS[key] = CasadiDesigner(problem, spec)
    return _DESIGNERS[key]


def polish_all(problem, spec: DesignSpec, scr) -> tuple[list[LocalResult], dict]:
    """The multistart from a screening: equal-section starts tied, then released; statistics.

    The best equal-section candidates are polished with their sections tied (a
    double lead at full gain is often the optimum, and its basin is narrow), the
    pattern-diverse starts freely; the best tied result is then polished freely.
    """
    fresh = (problem.hash, spec) not in _DESIGNERS
    d = designer(problem, spec)
    starts, tied = scr.starts(STARTS)
    results = d.polish(starts, tied)
    if tied.any():
        best_tied = best_of([r for r, t in zip(results, tied) if t])
        results += d.polish(best_tied.theta[None])
    stats = {"starts": len(results), "ipopt_iterations": int(sum(r.iterations for r in results)),
             "refinement_rounds": [r.rounds for r in results],
             "ipopt_status": [r.statuses[-1] if r.statuses else "not run" for r in results],
             "nlp_build_s": round(d.build_seconds, 4) if fresh else 0.0}
    return results, stats


def best_of(results: list[LocalResult]) -> LocalResult:
    """The best polished start by exact merit (feasible and widest band first)."""
    return min(results, key=lambda r: float(r.assessment.merit()[0]))


def run(problem, spec: DesignSpec):
    """Multistart IPOPT from the screened candidates. Returns θ and statistics."""
    from .search import screen

    scr = screen(problem, spec)
    results, stats = polish_all(problem, spec, scr)
    return best_of(results).theta, {"screened": int(scr.theta.shape[0]), **stats}
