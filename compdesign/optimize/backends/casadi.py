"""casadi backend: IPOPT with automatic differentiation on a band-edge formulation.

Decision variables are θ = ln[K, z…, p…], the band edge u = ln ω_b and one
log-frequency per tracked crossover of L. The NLP is

    maximise u
    s.t.  |ln|G_transp(jω_j)|²| ≤ 2ℓ        at ω_j = ω_min·(ω_b/ω_min)^{t_j}, t_j ∈ [0, 1]
          ln|C(jω_k)|² ≤ 2·ln(peak)         on a fixed grid, at DC and at ω → ∞
          ln|L(jω_c)|² = 0,  Re L/|L| ≥ −cos(PM_min)        per gain crossover ω_c
          Im L/|L| = 0,  −10^{−GM/20} ≤ Re L ≤ 0             per phase crossover ω_p
          |ln|G_transp(j0)|²| ≤ 2ℓ_dc                        with a DC limit (max_dc_error_db)
          θ in its box

with ℓ the guarded corridor half-width (in nepers). The band grid moves with ω_b,
so the band edge is a smooth decision variable that a gradient method can climb.
CasADi has no complex type: every complex value is a pair of real expressions
(:class:`SymComplex`). The plant enters through its modal form, evaluated at the
symbolic frequency.

Semi-infinite refinement: after each solve the exact evaluator re-checks the
design on the full interval grid. A corridor exit between band points adds that
point, a peak-gain excess adds its frequency (both as parameters), and a change in
the set of crossovers or extrema moves them into or out of their variable slots
(by bounds: the NLP is built once); then the NLP is solved again, warm-started,
from where it stopped. A design is returned with its exact figures only.

For the impedance transparency (docs/transparency.md) the band points constrain
ln|a·C + b|² instead of ln|C·G_transp/C|², with a and b built from the same modal plant
data and the voluntary-motion path's.

Robust designs use the same NLP with several plant slots sharing θ and ω_b, each
filled with one scenario's plant data, exchanged until every scenario keeps the
band and the margins (:meth:`CasadiDesigner.polish_robust`).
"""

from __future__ import annotations

import time
from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np

from compdesign.analysis.evaluation import DC_HZ, Evaluator
from compdesign.analysis.loops import HapticLoop, combine, environment_response, force_controller, impedance_factors
from compdesign.errors import CompdesignError
from compdesign.lti import FrequencyResponse
from compdesign.model.compensator import peak_gain
from compdesign.optimize.spec import Assessment, DesignSpec, assess, design_evaluator

#: band points of the moving grid, and parameter slots for refinement points
BAND_POINTS = 32
BAND_SLOTS = 8
PEAK_GRID_RAD_S = np.logspace(-3, 6, 24)
PEAK_SLOTS = 4
#: refinement rounds per start, and scenario-exchange rounds of a robust design
EXCHANGE_ROUNDS, ROBUST_ROUNDS = 6, 14
#: transparency extrema this close to the corridor [dB] are tracked exactly, and phase
#: crossovers this far above the GM floor [dB] (the others cannot bind in one round)
EXTREMUM_DB, TRACK_GM_DB = 1.0, 20.0
#: the NLP keeps this much further inside its constraints than the exact check,
#: so that IPOPT's feasibility tolerance never decides a corridor exit
NLP_INNER_DB, NLP_INNER_DEG = 1e-4, 1e-3
#: later rounds restart from the previous round's primal-dual point
IPOPT_WARM = {
    "ipopt.warm_start_init_point": "yes",
    "ipopt.warm_start_bound_push": 1e-8,
    "ipopt.warm_start_mult_bound_push": 1e-8,
    "ipopt.mu_init": 1e-5,
}
IPOPT_OPTIONS = {
    "ipopt.print_level": 0,
    "print_time": False,
    "ipopt.sb": "yes",
    "ipopt.max_iter": 250,
    "ipopt.mu_strategy": "adaptive",
    "ipopt.tol": 1e-10,
    "ipopt.constr_viol_tol": 1e-10,
    "ipopt.acceptable_tol": 1e-8,
}


class SymComplex:
    """A complex number as two casadi expressions (casadi has no complex type)."""

    __slots__ = ("re", "im")

    def __init__(self, re, im=0.0):
        self.re, self.im = re, im

    @staticmethod
    def of(v) -> SymComplex:
        """A number, or a real casadi expression, as a SymComplex."""
        if isinstance(v, SymComplex):
            return v
        if isinstance(v, (int, float, complex, np.number)):
            v = complex(v)
            return SymComplex(v.real, v.imag)
        return SymComplex(v, 0.0)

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
    """G_transp/C and L/C at a symbolic frequency, for plant data given as parameters.

    The plant enters through its modal form; its poles, residues and loop
    constants are a parameter vector (:meth:`parameters`, one row per plant of the
    batch), so one NLP serves any plant of the same structure: the nominal one, or
    any scenario of a robust design. For the impedance transparency the continuous
    voluntary-motion path X_hv → [F_h, X_m] enters the same way (its poles,
    residues and feedthrough appended to the parameters).
    """

    def __init__(self, loop: HapticLoop, spec: DesignSpec):
        self.loop, self.spec, self.T = loop, spec, loop.T
        resp = loop._response
        self.impedance = spec.transparency == "impedance"
        voluntary = FrequencyResponse(loop.voluntary_plant) if self.impedance else None
        if not resp.modal.all() or (voluntary is not None and not voluntary.modal.all()):
            raise CompdesignError(
                "the plant is nearly defective (repeated modes): the casadi backend needs its "
                "modal form; use --backend scipy"
            )
        self.poles, self.residues = resp.poles, resp.residues  # (S, n), (S, 2, m, n)
        self.n, self.m = self.poles.shape[1], self.residues.shape[2]
        self.voluntary = voluntary
        self.n_hv = 0 if voluntary is None else voluntary.poles.shape[1]

    def parameters(self) -> np.ndarray:
        """Plant data per plant: poles, residues (Re, Im), Ze, Kp, Ki, τ [s], k [samples], Be: (S, n_par).

        For the impedance transparency, then the voluntary path's poles, residues
        (Re, Im) and feedthrough [F_h, X_m].
        """
        c, s = self.loop.constants, self.poles.shape[0]
        res = self.residues.reshape(s, -1)
        cols: list = [
            self.poles.real,
            self.poles.imag,
            res.real,
            res.imag,
            c.Ze,
            c.Kp,
            c.Ki,
            self.loop.params.delay_s,
            self.loop.delay_samples,
            c.Be,
        ]
        if self.voluntary is not None:
            hv = self.voluntary
            res_hv = hv.residues.reshape(s, -1)
            cols += [hv.poles.real, hv.poles.imag, res_hv.real, res_hv.imag, hv.sys.d.reshape(s, -1)]
        return np.column_stack(cols)

    @property
    def n_par(self) -> int:
        return 2 * self.n + 4 * self.m * self.n + 6 + (6 * self.n_hv + 2 if self.impedance else 0)

    def impedance_factors(self, ca, w, par):
        """a and b of the impedance transparency a·C + b at ω = w [rad/s], as :func:`impedance_factors`."""
        pf, px, cm, ze = self._command_path(ca, w, par)
        n_hv, base = self.n_hv, 2 * self.n + 4 * self.m * self.n + 6
        lam = [SymComplex(par[base + i], par[base + n_hv + i]) for i in range(n_hv)]
        res = [SymComplex(par[base + 2 * n_hv + j], par[base + 4 * n_hv + j]) for j in range(2 * n_hv)]
        s = SymComplex(0.0, w)  # the voluntary motion is continuous on every loop kind
        gf, gx = (
            sum((res[out * n_hv + i] / (s - lam[i]) for i in range(n_hv)), SymComplex(par[base + 6 * n_hv + out]))
            for out in (0, 1)
        )
        return impedance_factors(self.spec.arch, pf, px, gf, gx, cm, ze)

    def factors(self, ca, w, par):
        """G_transp/C and L/C at ω = w [rad/s] for plant data ``par``, as :meth:`HapticLoop.factors`."""
        pf, px, cm, ze = self._command_path(ca, w, par)
        return combine(self.spec.arch, pf, px, cm, ze)

    def _command_path(self, ca, w, par):
        """P_f, P_x (hold and delay included), C_m (or None) and Z_e at ω = w for plant data ``par``."""
        n, m, T, discrete = self.n, self.m, self.T, self.loop.is_discrete
        lam = [SymComplex(par[i], par[n + i]) for i in range(n)]
        k = 2 * n
        size = 2 * m * n
        res = [SymComplex(par[k + j], par[k + size + j]) for j in range(size)]  # (2, m, n) flattened
        ze, kp, ki, tau, lag, be = (par[k + 2 * size + j] for j in range(6))
        x = SymComplex(ca.cos(w * T), ca.sin(w * T)) if discrete else SymComplex(0.0, w)

        def modal(out, inp):
            return sum((res[(out * m + inp) * n + i] / (x - lam[i]) for i in range(n)), SymComplex(0.0))

        pf, px = modal(0, 0), modal(1, 0)
        if discrete and self.loop.delayed:  # (Γ0 + Γ1 z⁻¹)·z^{−k}
            z_inv = SymComplex(ca.cos(w * T), -ca.sin(w * T))
            shift = SymComplex(ca.cos(lag * w * T), -ca.sin(lag * w * T))
            pf, px = (pf + modal(0, 1) * z_inv) * shift, (px + modal(1, 1) * z_inv) * shift
        if self.loop.kind == "zoh":  # (1 − e^{−jωT})/(jωT) at the plant input, eq. 2-22
            hold = SymComplex(ca.sin(w * T) / (w * T), (ca.cos(w * T) - 1) / (w * T))
            pf, px = pf * hold, px * hold
        if not discrete and self.loop.delayed:  # e^{−jωτ}
            delay = SymComplex(ca.cos(w * tau), -ca.sin(w * tau))
            pf, px = pf * delay, px * delay
        cm = force_controller(SymComplex(kp), SymComplex(ki), x, T, discrete) if self.spec.arch == "closed" else None
        return pf, px, cm, environment_response(SymComplex(ze), SymComplex(be), x, T, discrete)

    def function(self, ca):
        """casadi Function (ω, plant data) → [ln|G_transp/C|², Re L/C, Im L/C, Ω] at ω [rad/s]."""
        w, par = ca.SX.sym("w"), ca.SX.sym("plant", self.n_par)
        t0, l0 = self.factors(ca, w, par)
        return ca.Function("loop_factors", [w, par], [ca.log(t0.abs2()), l0.re, l0.im, self.comp_omega(ca, w)])

    def impedance_function(self, ca):
        """casadi Function (ω, plant data) → [Re a, Im a, Re b, Im b] of Z_t/Z_e = a·C + b at ω [rad/s]."""
        w, par = ca.SX.sym("w"), ca.SX.sym("plant", self.n_par)
        a, b = self.impedance_factors(ca, w, par)
        return ca.Function("impedance_factors", [w, par], [a.re, a.im, b.re, b.im])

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
    """What the NLP tracks with decision variables for one plant at one point.

    ``gains``: log-frequencies of the gain crossovers; ``phases``: (log-frequency,
    side) of the phase crossovers, side +1 if |L| < 1 there (GM > 0) or −1 if
    |L| > 1 (a gain-reduction margin); ``nyquist``: a discrete loop whose L(−1)
    is negative (a phase crossover pinned at Nyquist); ``extrema``:
    (log-frequency, side) of local maxima (+1) and minima (−1) of |G_transp|
    inside the band and near the corridor, held at their stationary points so
    that the corridor is exact there (the local reduction of the semi-infinite
    problem). The compensator's interior peak-gain maximum is tracked the same
    way, once for all plants.
    """

    gains: tuple[float, ...]
    phases: tuple[tuple[float, int], ...]
    nyquist: bool
    extrema: tuple[tuple[float, int], ...]

    def signature(self) -> tuple:
        """What changes the active constraint set (frequencies aside)."""
        return (len(self.gains), tuple(s for _, s in self.phases), self.nyquist, tuple(s for _, s in self.extrema))


#: decision-variable slots for tracked points; unused slots are fixed and their constraints freed
GAIN_SLOTS, PHASE_SLOTS, EXTREMA_SLOTS = 2, 3, 4


@dataclass
class LocalResult:
    """One polished start: the best θ met (exactly assessed on the design loop) and solver statistics."""

    theta: np.ndarray
    assessment: Assessment
    iterations: int
    rounds: int
    statuses: list = field(default_factory=list)


class CasadiDesigner:
    """The band-edge NLP of one problem and spec, built once.

    It has ``slots`` plant slots sharing θ and the band edge u; each slot takes
    any plant of ``loop``'s batch through parameters (one slot for a nominal
    design, several for the scenarios of a robust one). The tracked structure of
    each slot only changes bounds, never the NLP.
    """

    def __init__(self, problem, spec: DesignSpec, loop: HapticLoop | None = None, slots: int = 1):
        import casadi as ca

        self.ca, self.problem, self.spec, self.slots = ca, problem, spec, slots
        if loop is None:
            self.evaluator = design_evaluator(problem, spec)
            loop = self.evaluator.loop
        else:
            self.evaluator = Evaluator(
                loop, problem.f_min_hz, problem.band_db - spec.band_guard_db, transparency=spec.transparency
            )
        self.sym = SymbolicLoop(loop, spec)
        self.plants = self.sym.parameters()
        self.lw_min = np.log(2 * np.pi * problem.f_min_hz)
        self.lw_cap = np.log(np.pi / problem.T)
        grid = self.evaluator.grid.coarse
        self.lw_lo, self.lw_hi = np.log(grid.min()), np.log(grid.max())
        self.nyquist_possible = loop.is_discrete
        t0 = time.perf_counter()
        self._build()
        self.build_seconds = time.perf_counter() - t0

    def _build(self) -> None:
        ca, spec, sym = self.ca, self.spec, self.sym
        n = spec.sections
        loop_fn, comp_fn = sym.function(ca), compensator_function(ca, n)
        imp_fn = sym.impedance_function(ca) if sym.impedance else None
        theta, u, vk = ca.SX.sym("theta", 1 + 2 * n), ca.SX.sym("u"), ca.SX.sym("vk", 1)
        w_extra = ca.SX.sym("w_extra", PEAK_SLOTS)
        g: list = []
        lbg: list = []
        ubg: list = []
        rows: dict = {}

        def add(key, expr, lo=-np.inf, hi=np.inf):
            rows.setdefault(key, []).append(len(g))
            g.append(expr)
            lbg.append(lo)
            ubg.append(hi)

        self.ell = 2 * (self.problem.band_db - spec.band_guard_db - NLP_INNER_DB) * np.log(10) / 20
        for i in range(1, n):  # tied sections: all equal to the first (freed unless polishing tied)
            add("tie", theta[1 + i] - theta[1])
            add("tie", theta[1 + n + i] - theta[1 + n])
        if spec.max_gain_db is not None:
            self.peak = 2 * (spec.max_gain_db - NLP_INNER_DB) * np.log(10) / 20
            add("peak", 2 * theta[0], -np.inf, self.peak)  # ω → ∞: |C| → K
            add("peak", 2 * theta[0] + 2 * ca.sum1(theta[1 : 1 + n] - theta[1 + n :]), -np.inf, self.peak)  # DC
            for w in [float(w) for w in PEAK_GRID_RAD_S] + [w_extra[i] for i in range(PEAK_SLOTS)]:
                add("peak", comp_fn(theta, w)[0], -np.inf, self.peak)
            log_mag2, _, _, slope = comp_fn(theta, ca.exp(vk[0]))
            add("peak_point", slope)
            add("peak_point", log_mag2)
        xs, ps = [theta, u, vk], [w_extra]
        for q in range(self.slots):
            par, t_extra = ca.SX.sym(f"plant{q}", sym.n_par), ca.SX.sym(f"t_extra{q}", BAND_SLOTS)
            vg, vp, ve = (
                ca.SX.sym(f"{name}{q}", k)
                for name, k in (("vg", GAIN_SLOTS), ("vp", PHASE_SLOTS), ("ve", EXTREMA_SLOTS))
            )
            xs += [vg, vp, ve]
            ps += [par, t_extra]

            def transparency(logw, par=par):
                log_t0, _, _, w_c = loop_fn(ca.exp(logw), par)
                if imp_fn is None:
                    return comp_fn(theta, w_c)[0] + log_t0
                a_re, a_im, b_re, b_im = imp_fn(ca.exp(logw), par)  # ln|a·C + b|²
                _, c_re, c_im, _ = comp_fn(theta, w_c)
                return ca.log((SymComplex(c_re, c_im) * SymComplex(a_re, a_im) + SymComplex(b_re, b_im)).abs2())

            def loop_at(logw, par=par):
                _, re0, im0, w_c = loop_fn(ca.exp(logw), par)
                _, c_re, c_im, _ = comp_fn(theta, w_c)
                return SymComplex(c_re, c_im) * SymComplex(re0, im0)

            for t in [float(t) for t in np.linspace(0.0, 1.0, BAND_POINTS)] + [t_extra[i] for i in range(BAND_SLOTS)]:
                add(("band", q), transparency(self.lw_min + t * (u - self.lw_min)))
            for i in range(EXTREMA_SLOTS):  # stationarity, value, inside the band
                expr = transparency(ve[i])
                add(("ext", q, i), ca.jacobian(expr, ve[i]))
                add(("ext", q, i), expr)
                add(("ext", q, i), ve[i] - u)
            for i in range(GAIN_SLOTS):
                lo = loop_at(vg[i])
                add(("gain", q, i), ca.log(lo.abs2()))
                add(("gain", q, i), lo.re / ca.sqrt(lo.abs2()))
            for i in range(PHASE_SLOTS):
                lo = loop_at(vp[i])
                add(("phase", q, i), lo.im / ca.sqrt(lo.abs2()))
                add(("phase", q, i), lo.re)
            if self.nyquist_possible:
                add(("nyquist", q), loop_at(np.log(np.pi / self.problem.T * (1 - 1e-9))).re)
            if spec.max_dc_error_db is not None:  # |G_transp(0)|: the rendered static stiffness
                add(("dc", q), transparency(np.log(2 * np.pi * DC_HZ)))
        nlp = {"x": ca.vertcat(*xs), "f": -u, "g": ca.vertcat(*g), "p": ca.vertcat(*ps)}
        self.solver = ca.nlpsol("band_edge", "ipopt", nlp, IPOPT_OPTIONS)
        self._nlp, self._warm = nlp, None
        self.rows = {k: np.array(v) for k, v in rows.items()}
        self.lbg0, self.ubg0 = np.array(lbg), np.array(ubg)
        self.n_theta = 1 + 2 * n
        self.cos_pm = np.cos(np.radians(spec.min_pm_deg + spec.pm_guard_deg + NLP_INNER_DEG))
        self.g_lin = 10 ** (-(spec.min_gm_db + spec.gm_guard_db + NLP_INNER_DB) / 20)
        if spec.max_dc_error_db is not None:
            self.ell_dc = 2 * (spec.max_dc_error_db - spec.band_guard_db - NLP_INNER_DB) * np.log(10) / 20

    @property
    def warm_solver(self):
        """The same NLP with IPOPT's warm start, built on first use."""
        if self._warm is None:
            self._warm = self.ca.nlpsol("band_edge_warm", "ipopt", self._nlp, {**IPOPT_OPTIONS, **IPOPT_WARM})
        return self._warm

    # ------------------------------------------------------------------ bounds and parameters
    def _problem(self, slots: list, peak: float | None, tied: bool, t_extra: dict, w_extra: np.ndarray):
        """Bounds, initial slot values and parameters for slot contents ``slots``.

        ``slots[q]`` is None (unused) or (plant index, Structure, band constrained).
        """
        lo_t, hi_t = self.spec.log_bounds()
        lbg, ubg = self.lbg0.copy(), self.ubg0.copy()

        def set_rows(key, bounds):
            for r, (a, b) in zip(self.rows[key], bounds):
                lbg[r], ubg[r] = a, b

        if tied and "tie" in self.rows:
            lbg[self.rows["tie"]] = ubg[self.rows["tie"]] = 0.0
        lw_root = np.log(self.spec.root_bounds_rad_s)
        free_k = peak is not None and "peak_point" in self.rows
        if free_k:
            set_rows("peak_point", [(0.0, 0.0), (-np.inf, self.peak)])
        k_val = float(np.clip(peak if free_k and peak is not None else lw_root[1], lw_root[0] - 3.0, lw_root[1] + 3.0))
        lbx: list = [lo_t, [self.lw_min], [lw_root[0] - 3.0 if free_k else k_val]]
        ubx: list = [hi_t, [self.lw_cap], [lw_root[1] + 3.0 if free_k else k_val]]
        x0: list = [[k_val]]
        params: list = [w_extra]
        for q, content in enumerate(slots):
            vg = np.full(GAIN_SLOTS, self.lw_hi)
            vp = np.full(PHASE_SLOTS, self.lw_hi)
            ve = np.full(EXTREMA_SLOTS, self.lw_min)
            fg, fp, fe = np.zeros(GAIN_SLOTS, bool), np.zeros(PHASE_SLOTS, bool), np.zeros(EXTREMA_SLOTS, bool)
            plant = 0
            if content is not None:
                plant, st, band_on = content
                if band_on:
                    set_rows(("band", q), [(-self.ell, self.ell)] * len(self.rows[("band", q)]))
                for i, w in enumerate(st.gains[:GAIN_SLOTS]):
                    vg[i], fg[i] = w, True
                    set_rows(("gain", q, i), [(0.0, 0.0), (-self.cos_pm, np.inf)])
                for i, (w, side) in enumerate(st.phases[:PHASE_SLOTS]):
                    vp[i], fp[i] = w, True
                    set_rows(
                        ("phase", q, i), [(0.0, 0.0), (-self.g_lin, 0.0) if side > 0 else (-np.inf, -1.0 / self.g_lin)]
                    )
                if st.nyquist:
                    set_rows(("nyquist", q), [(-self.g_lin, np.inf)])
                if ("dc", q) in self.rows:
                    set_rows(("dc", q), [(-self.ell_dc, self.ell_dc)])
                if band_on:
                    for i, (w, side) in enumerate(st.extrema[:EXTREMA_SLOTS]):
                        ve[i], fe[i] = w, True
                        set_rows(
                            ("ext", q, i),
                            [(0.0, 0.0), (-np.inf, self.ell) if side > 0 else (-self.ell, np.inf), (-np.inf, 0.0)],
                        )
            for vals, free, lo, hi in (
                (vg, fg, self.lw_lo, self.lw_hi),
                (vp, fp, self.lw_lo, self.lw_hi),
                (ve, fe, self.lw_min, self.lw_cap),
            ):
                vals = np.clip(vals, lo, hi)
                lbx.append(np.where(free, lo, vals))
                ubx.append(np.where(free, hi, vals))
                x0.append(vals)
            params += [self.plants[plant], t_extra.get(plant, np.ones(BAND_SLOTS))]
        return (np.concatenate(lbx), np.concatenate(ubx), lbg, ubg, np.concatenate(x0), np.concatenate(params))

    def _solve(self, theta, u, slots, peak, tied, t_extra, w_extra, duals):
        """One IPOPT solve; returns θ, u, duals, iterations and status."""
        lbx, ubx, lbg, ubg, x_slots, params = self._problem(slots, peak, tied, t_extra, w_extra)
        x0 = np.clip(np.concatenate([theta, [u], x_slots]), lbx, ubx)
        args = dict(x0=x0, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg, p=params)
        solver = self.solver
        if duals is not None:
            solver = self.warm_solver
            args.update(lam_x0=duals[0], lam_g0=duals[1])
        sol = solver(**args)
        stats = solver.stats()
        xs = np.array(sol["x"]).ravel()
        duals = (np.array(sol["lam_x"]).ravel(), np.array(sol["lam_g"]).ravel())
        return (
            xs[: self.n_theta],
            xs[self.n_theta],
            duals,
            stats["iter_count"],
            stats["return_status"],
            bool(np.all(np.isfinite(xs))),
        )

    # ------------------------------------------------------------------ structure
    def structures(self, theta: np.ndarray, band_hz: np.ndarray, assessment) -> list[Structure]:
        """Crossovers and transparency extrema of each row of θ (B, d), assessed on the design loop."""
        gain, zeros, poles = self.spec.unpack(theta)
        omega = self.evaluator.grid.flat()
        lg = np.log(
            np.abs(self.evaluator.loop.transparency_response(self.spec.transparency, omega, gain, zeros, poles)) ** 2
        )
        # on the discrete loop a crossover at Nyquist is pinned there (L(−1) is real)
        nyq_hz = 0.5 / self.problem.T * (1 - 1e-9) if self.nyquist_possible else np.inf
        gm_floor = self.spec.min_gm_db + self.spec.gm_guard_db
        out = []
        for b in range(theta.shape[0]):
            cross = assessment.evaluation.crossings.for_row(b)
            gains = sorted((c for c in cross if c["type"] == "gain"), key=lambda c: c["pm_deg"])
            phases = sorted(
                (
                    c
                    for c in cross
                    if c["type"] == "phase" and c["freq_hz"] < nyq_hz and abs(c["gm_db"]) < gm_floor + TRACK_GM_DB
                ),
                key=lambda c: abs(c["gm_db"]),
            )
            out.append(
                Structure(
                    gains=tuple(np.log(2 * np.pi * c["freq_hz"]) for c in gains),
                    phases=tuple((np.log(2 * np.pi * c["freq_hz"]), 1 if c["gm_db"] > 0 else -1) for c in phases),
                    nyquist=any(c["type"] == "phase" and c["freq_hz"] >= nyq_hz for c in cross),
                    extrema=self._extrema(omega[min(b, omega.shape[0] - 1)], lg[b], band_hz[b]),
                )
            )
        return out

    def peak_point(self, theta: np.ndarray) -> float | None:
        """ln ω of the interior peak of |C(jω)| (None at DC or ω → ∞, or without the constraint)."""
        if self.spec.max_gain_db is None:
            return None
        w = peak_gain(*self.spec.unpack(theta))[1][0]
        return float(np.log(w)) if 0 < w < np.inf else None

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

    def _peak_exchange(self, theta, peak_db, w_extra, n_w) -> int:
        """Add the exact peak-gain frequency as a peak point if the grid let it through."""
        if self.spec.max_gain_db is not None and peak_db > self.spec.max_gain_db and n_w < PEAK_SLOTS:
            w_pk = peak_gain(*self.spec.unpack(theta))[1][0]
            if 0 < w_pk < np.inf:
                w_extra[n_w] = w_pk
                return n_w + 1
        return n_w

    # ------------------------------------------------------------------ solve
    def polish(self, starts: np.ndarray, tied=None) -> list[LocalResult]:
        """Climb the band edge from each start θ (k, d) on the nominal plant, with refinement.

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
        t_extra = [{0: np.ones(BAND_SLOTS)} for _ in range(k)]
        w_extra = np.full((k, PEAK_SLOTS), PEAK_GRID_RAD_S[0])
        n_t, n_w = np.zeros(k, int), np.zeros(k, int)
        iterations, rounds = np.zeros(k, int), np.zeros(k, int)
        statuses: list[list] = [[] for _ in range(k)]
        structure = self.structures(theta, first.band_hz, first)
        best = [(theta[i].copy(), _row(first, i)) for i in range(k)]
        active = np.ones(k, bool)
        duals = [None] * k
        for _ in range(EXCHANGE_ROUNDS):
            idx = np.flatnonzero(active)
            if not idx.size:
                break
            peaks = {}
            for i in idx:
                peaks[i] = self.peak_point(theta[i])
                th, ui, duals[i], its, status, ok = self._solve(
                    theta[i], u[i], [(0, structure[i], True)], peaks[i], bool(tied[i]), t_extra[i], w_extra[i], duals[i]
                )
                iterations[i] += its
                statuses[i].append(status)
                rounds[i] += 1
                if ok:
                    theta[i], u[i] = th, ui
                else:
                    active[i] = False
            idx = idx[active[idx]]
            if not idx.size:
                break
            exact = assess(self.evaluator, spec, theta[idx])
            band_nlp = np.exp(u[idx]) / (2 * np.pi)
            new = self.structures(theta[idx], np.maximum(exact.band_hz, band_nlp), exact)
            for j, i in enumerate(idx):
                row = _row(exact, j)
                if row.merit()[0] <= best[i][1].merit()[0]:
                    best[i] = (theta[i].copy(), row)
                changed = new[j].signature() != structure[i].signature()
                changed |= (self.peak_point(theta[i]) is None) != (peaks[i] is None)
                structure[i] = new[j]
                if 0 < exact.band_hz[j] < band_nlp[j] * (1 - 1e-7) and n_t[i] < BAND_SLOTS:
                    # a corridor exit between band points: make it a band point
                    t_extra[i][0][n_t[i]] = (np.log(2 * np.pi * exact.band_hz[j]) - self.lw_min) / (u[i] - self.lw_min)
                    n_t[i] += 1
                    changed = True
                before = n_w[i]
                n_w[i] = self._peak_exchange(theta[i], exact.peak_db[j], w_extra[i], n_w[i])
                active[i] = changed or n_w[i] != before
        return [LocalResult(best[i][0], best[i][1], int(iterations[i]), int(rounds[i]), statuses[i]) for i in range(k)]

    def polish_robust(self, theta0: np.ndarray, objective, rounds: int = ROBUST_ROUNDS) -> LocalResult:
        """Climb the band of the scenarios that ``objective`` keeps, with the margins on the scenarios it keeps.

        ``objective`` (a :class:`~compdesign.optimize.robust.ScenarioObjective`) ranks
        the iterates by the narrowest band of the kept scenarios (``worst_merit``, what
        the NLP climbs), gives the band level to climb
        (``band``), the scenarios left out of the band constraint (``unbanded``) and
        those whose margins are discarded (``discarded``, never brought into a slot).
        Scenario exchange: the NLP carries the nominal plant (scenario 0) and the
        scenarios that currently limit the band or violate a margin, up to the slot
        count; after each solve every scenario is checked exactly in one batch, and
        the worst offenders replace the scenarios with the most slack.
        """
        spec, nsc = self.spec, self.plants.shape[0]
        theta = np.asarray(theta0, float)
        t_extra = {s: np.ones(BAND_SLOTS) for s in range(nsc)}
        n_t = dict.fromkeys(range(nsc), 0)
        w_extra, n_w = np.full(PEAK_SLOTS, PEAK_GRID_RAD_S[0]), 0
        a = assess(self.evaluator, spec, np.repeat(theta[None], nsc, 0))
        merit = objective.worst_merit(a)
        best = (theta.copy(), a, merit)
        active = [0] + [int(s) for s in np.argsort(a.band_hz) if s != 0][: max(0, min(self.slots, 3) - 1)]
        u = np.log(max(2 * np.pi * objective.band(a), np.exp(self.lw_min) * 1.01))
        iterations, duals, count = 0, None, 0
        statuses: list = []
        for count in range(1, rounds + 1):  # noqa: B007  (the rounds made are reported)
            skip = objective.unbanded(a)
            structure = self.structures(
                np.repeat(theta[None], nsc, 0), np.maximum(a.band_hz, np.exp(u) / (2 * np.pi)), a
            )
            slots = [(s, structure[s], s not in skip) for s in active] + [None] * (self.slots - len(active))
            th, un, duals_new, its, status, ok = self._solve(
                theta, u, slots, self.peak_point(theta), False, t_extra, w_extra, duals
            )
            iterations += its
            statuses.append(status)
            if not ok:
                break
            theta, u = th, un
            a = assess(self.evaluator, spec, np.repeat(theta[None], nsc, 0))
            merit = objective.worst_merit(a)
            if merit <= best[2]:
                best = (theta.copy(), a, merit)
            skip, dropped = objective.unbanded(a), objective.discarded(a)
            u_hz = np.exp(u) / (2 * np.pi)
            short = [s for s in range(nsc) if s not in skip and 0 < a.band_hz[s] < u_hz * (1 - 1e-7)]
            offenders = [s for s in range(nsc) if (a.violation[s] > 0 and s not in dropped) or s in short]
            changed = False
            for s in short:
                if s in active and n_t[s] < BAND_SLOTS:
                    t_extra[s][n_t[s]] = (np.log(2 * np.pi * a.band_hz[s]) - self.lw_min) / (u - self.lw_min)
                    n_t[s] += 1
                    changed = True
            newcomers = sorted((s for s in offenders if s not in active), key=lambda s: (-a.violation[s], a.band_hz[s]))
            for s in newcomers:
                if len(active) < self.slots:
                    active.append(s)
                else:  # replace the active scenario with the most slack (never the nominal)
                    slack = [(a.band_hz[x] * (a.violation[x] <= 0), x) for x in active[1:] if x not in offenders]
                    if not slack:
                        break
                    active[active.index(max(slack)[1])] = s
                changed, duals_new = True, None
            before = n_w
            n_w = self._peak_exchange(theta, float(a.peak_db[0]), w_extra, n_w)
            duals = duals_new
            if not (changed or n_w != before):
                break
        return LocalResult(best[0], best[1], iterations, count, statuses)


def _row(a, i: int):
    """Row ``i`` of an :class:`~compdesign.optimize.spec.Assessment` as a batch of one."""
    return Assessment(
        *(getattr(a, f)[i : i + 1] for f in ("band_hz", "gm_db", "pm_deg", "stable", "peak_db", "violation"))
    )


# --------------------------------------------------------------------------- backend
#: NLPs kept per process (least recently used dropped first): each holds casadi functions of a few MB
DESIGNER_CACHE = 8
_DESIGNERS: OrderedDict[tuple, CasadiDesigner] = OrderedDict()
#: starts of the multistart (equal-section ones included)
STARTS = 10


def designer(problem, spec: DesignSpec) -> CasadiDesigner:
    """A :class:`CasadiDesigner` cached per (problem, spec), the ``DESIGNER_CACHE`` most recent ones.

    NLPs are built once per problem and spec; designing for many humans in one
    process keeps the memory flat.
    """
    key = (problem.hash, spec)
    if key in _DESIGNERS:
        _DESIGNERS.move_to_end(key)
        return _DESIGNERS[key]
    d = _DESIGNERS[key] = CasadiDesigner(problem, spec)
    while len(_DESIGNERS) > DESIGNER_CACHE:
        _DESIGNERS.popitem(last=False)
    return d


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
    stats = {
        "starts": len(results),
        "ipopt_iterations": int(sum(r.iterations for r in results)),
        "refinement_rounds": [r.rounds for r in results],
        "ipopt_status": [r.statuses[-1] if r.statuses else "not run" for r in results],
        "nlp_build_s": round(d.build_seconds, 4) if fresh else 0.0,
    }
    return results, stats


def best_of(results: list[LocalResult]) -> LocalResult:
    """The best polished start by exact merit (feasible and widest band first)."""
    return min(results, key=lambda r: float(r.assessment.merit()[0]))


def run(problem, spec: DesignSpec):
    """Multistart IPOPT from the screened candidates. Returns θ and statistics."""
    from compdesign.optimize.search import screen

    scr = screen(problem, spec)
    results, stats = polish_all(problem, spec, scr)
    return best_of(results).theta, {"screened": int(scr.theta.shape[0]), **stats}
