"""The band-edge NLP of the casadi backend: symbolic loop, tracked structure, constraints and bounds.

Decision variables are θ = ln[K, z…, p…], the band edge u = ln ω_b, the log-frequency
of the compensator's interior peak and, per plant slot, one log-frequency per tracked
gain crossover, phase crossover and transparency extremum (:class:`Structure`). The
NLP (maximise u; the constraints are listed in :mod:`compdesign.optimize.backends.casadi`)
is built once per problem, spec and slot count; the plant data and the refinement points
enter as parameters and what is tracked only changes bounds (:meth:`BandEdgeNLP.bounds`).
CasADi has no complex type: every complex value is a pair of real expressions
(:class:`SymComplex`).
"""

from __future__ import annotations

from dataclasses import dataclass
from types import ModuleType
from typing import Any

import numpy as np

from compdesign.analysis.evaluation import DC_HZ, Evaluator
from compdesign.analysis.loops import HapticLoop, combine, environment_response, force_controller, impedance_factors
from compdesign.errors import CompdesignError
from compdesign.lti import FrequencyResponse
from compdesign.model.problem import Problem
from compdesign.optimize.spec import DesignSpec

#: band points of the moving grid, and parameter slots for refinement points
BAND_POINTS = 32
BAND_SLOTS = 8
PEAK_GRID_RAD_S = np.logspace(-3, 6, 24)
PEAK_SLOTS = 4
#: the NLP keeps this much further inside its constraints than the exact check,
#: so that IPOPT's feasibility tolerance never decides a corridor exit
NLP_INNER_DB, NLP_INNER_DEG = 1e-4, 1e-3
#: decision-variable slots for tracked points; unused slots are fixed and their constraints freed
GAIN_SLOTS, PHASE_SLOTS, EXTREMA_SLOTS = 2, 3, 4


class SymComplex:
    """A complex number as two casadi expressions (casadi has no complex type)."""

    __slots__ = ("re", "im")

    def __init__(self, re: Any, im: Any = 0.0) -> None:
        self.re, self.im = re, im

    @staticmethod
    def of(v: Any) -> SymComplex:
        """A number, or a real casadi expression, as a SymComplex."""
        if isinstance(v, SymComplex):
            return v
        if isinstance(v, (int, float, complex, np.number)):
            v = complex(v)
            return SymComplex(v.real, v.imag)
        return SymComplex(v, 0.0)

    def __add__(self, o: Any) -> SymComplex:
        o = SymComplex.of(o)
        return SymComplex(self.re + o.re, self.im + o.im)

    __radd__ = __add__

    def __sub__(self, o: Any) -> SymComplex:
        o = SymComplex.of(o)
        return SymComplex(self.re - o.re, self.im - o.im)

    def __rsub__(self, o: Any) -> SymComplex:
        return SymComplex.of(o) - self

    def __neg__(self) -> SymComplex:
        return SymComplex(-self.re, -self.im)

    def __mul__(self, o: Any) -> SymComplex:
        o = SymComplex.of(o)
        return SymComplex(self.re * o.re - self.im * o.im, self.re * o.im + self.im * o.re)

    __rmul__ = __mul__

    def __truediv__(self, o: Any) -> SymComplex:
        o = SymComplex.of(o)
        d = o.re * o.re + o.im * o.im
        return SymComplex((self.re * o.re + self.im * o.im) / d, (self.im * o.re - self.re * o.im) / d)

    def __rtruediv__(self, o: Any) -> SymComplex:
        return SymComplex.of(o) / self

    def abs2(self) -> Any:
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

    def __init__(self, loop: HapticLoop, spec: DesignSpec) -> None:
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
        cols: list[Any] = [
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

    def impedance_factors(self, ca: ModuleType, w: Any, par: Any) -> tuple[SymComplex, SymComplex]:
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

    def factors(self, ca: ModuleType, w: Any, par: Any) -> tuple[SymComplex, SymComplex]:
        """G_transp/C and L/C at ω = w [rad/s] for plant data ``par``, as :meth:`HapticLoop.factors`."""
        pf, px, cm, ze = self._command_path(ca, w, par)
        return combine(self.spec.arch, pf, px, cm, ze)

    def _command_path(
        self, ca: ModuleType, w: Any, par: Any
    ) -> tuple[SymComplex, SymComplex, SymComplex | None, SymComplex]:
        """P_f, P_x (hold and delay included), C_m (or None) and Z_e at ω = w for plant data ``par``."""
        n, m, T, discrete = self.n, self.m, self.T, self.loop.is_discrete
        lam = [SymComplex(par[i], par[n + i]) for i in range(n)]
        k = 2 * n
        size = 2 * m * n
        res = [SymComplex(par[k + j], par[k + size + j]) for j in range(size)]  # (2, m, n) flattened
        ze, kp, ki, tau, lag, be = (par[k + 2 * size + j] for j in range(6))
        x = SymComplex(ca.cos(w * T), ca.sin(w * T)) if discrete else SymComplex(0.0, w)

        def modal(out: int, inp: int) -> SymComplex:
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

    def function(self, ca: ModuleType) -> Any:
        """casadi Function (ω, plant data) → [ln|G_transp/C|², Re L/C, Im L/C, Ω] at ω [rad/s]."""
        w, par = ca.SX.sym("w"), ca.SX.sym("plant", self.n_par)
        t0, l0 = self.factors(ca, w, par)
        return ca.Function("loop_factors", [w, par], [ca.log(t0.abs2()), l0.re, l0.im, self.comp_omega(ca, w)])

    def impedance_function(self, ca: ModuleType) -> Any:
        """casadi Function (ω, plant data) → [Re a, Im a, Re b, Im b] of Z_t/Z_e = a·C + b at ω [rad/s]."""
        w, par = ca.SX.sym("w"), ca.SX.sym("plant", self.n_par)
        a, b = self.impedance_factors(ca, w, par)
        return ca.Function("impedance_factors", [w, par], [a.re, a.im, b.re, b.im])

    def comp_omega(self, ca: ModuleType, w: Any) -> Any:
        """The compensator's frequency variable Ω: ω, or the Tustin warp (2/T)·tan(ωT/2)."""
        return (2.0 / self.T) * ca.tan(w * self.T / 2) if self.loop.is_discrete else w


def compensator_function(ca: ModuleType, n: int) -> Any:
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


# --------------------------------------------------------------------------- structure and bounds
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

    def signature(self) -> tuple[int, tuple[int, ...], bool, tuple[int, ...]]:
        """What changes the active constraint set (frequencies aside)."""
        return (len(self.gains), tuple(s for _, s in self.phases), self.nyquist, tuple(s for _, s in self.extrema))


@dataclass(frozen=True)
class Slot:
    """The content of one plant slot: plant ``plant`` of the batch, its tracked ``structure``, band on or off."""

    plant: int
    structure: Structure
    band: bool


@dataclass(frozen=True)
class Bounds:
    """Bounds, slot starting values and parameters of one solve (casadi's ``lbx``…``p``), all 1-D arrays.

    ``x_slots``: starting values of the decision variables after θ and u (peak point, then per slot).
    """

    lbx: np.ndarray
    ubx: np.ndarray
    lbg: np.ndarray
    ubg: np.ndarray
    x_slots: np.ndarray
    params: np.ndarray


# --------------------------------------------------------------------------- NLP
class BandEdgeNLP:
    """The symbolic band-edge NLP of one problem and spec with ``slots`` plant slots sharing θ and u.

    ``nlp`` is casadi's problem dictionary (x, f, g, p); ``rows`` names the
    constraint rows of each block and ``lbg0``/``ubg0`` are their bounds with every
    tracked constraint freed, which :meth:`bounds` tightens for the slot contents.
    """

    def __init__(self, ca: ModuleType, problem: Problem, spec: DesignSpec, evaluator: Evaluator, slots: int) -> None:
        self.ca, self.problem, self.spec, self.slots = ca, problem, spec, slots
        loop = evaluator.loop
        self.sym = SymbolicLoop(loop, spec)
        self.plants = self.sym.parameters()
        self.lw_min = np.log(2 * np.pi * problem.f_min_hz)
        self.lw_cap = np.log(np.pi / problem.T)
        grid = evaluator.grid.coarse
        self.lw_lo, self.lw_hi = np.log(grid.min()), np.log(grid.max())
        self.nyquist_possible = loop.is_discrete
        self._build()

    def _build(self) -> None:
        ca, spec, sym = self.ca, self.spec, self.sym
        n = spec.sections
        loop_fn, comp_fn = sym.function(ca), compensator_function(ca, n)
        imp_fn = sym.impedance_function(ca) if sym.impedance else None
        theta, u, vk = ca.SX.sym("theta", 1 + 2 * n), ca.SX.sym("u"), ca.SX.sym("vk", 1)
        w_extra = ca.SX.sym("w_extra", PEAK_SLOTS)
        g: list[Any] = []
        lbg: list[float] = []
        ubg: list[float] = []
        rows: dict[Any, list[int]] = {}

        def add(key: Any, expr: Any, lo: float = -np.inf, hi: float = np.inf) -> None:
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
        xs: list[Any] = [theta, u, vk]
        ps: list[Any] = [w_extra]
        for q in range(self.slots):
            par, t_extra = ca.SX.sym(f"plant{q}", sym.n_par), ca.SX.sym(f"t_extra{q}", BAND_SLOTS)
            vg, vp, ve = (
                ca.SX.sym(f"{name}{q}", k)
                for name, k in (("vg", GAIN_SLOTS), ("vp", PHASE_SLOTS), ("ve", EXTREMA_SLOTS))
            )
            xs += [vg, vp, ve]
            ps += [par, t_extra]

            def transparency(logw: Any, par: Any = par) -> Any:
                log_t0, _, _, w_c = loop_fn(ca.exp(logw), par)
                if imp_fn is None:
                    return comp_fn(theta, w_c)[0] + log_t0
                a_re, a_im, b_re, b_im = imp_fn(ca.exp(logw), par)  # ln|a·C + b|²
                _, c_re, c_im, _ = comp_fn(theta, w_c)
                return ca.log((SymComplex(c_re, c_im) * SymComplex(a_re, a_im) + SymComplex(b_re, b_im)).abs2())

            def loop_at(logw: Any, par: Any = par) -> SymComplex:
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
        self.nlp = nlp
        self.rows = {k: np.array(v) for k, v in rows.items()}
        self.lbg0, self.ubg0 = np.array(lbg), np.array(ubg)
        self.n_theta = 1 + 2 * n
        self.cos_pm = np.cos(np.radians(spec.min_pm_deg + spec.pm_guard_deg + NLP_INNER_DEG))
        self.g_lin = 10 ** (-(spec.min_gm_db + spec.gm_guard_db + NLP_INNER_DB) / 20)
        if spec.max_dc_error_db is not None:
            self.ell_dc = 2 * (spec.max_dc_error_db - spec.band_guard_db - NLP_INNER_DB) * np.log(10) / 20

    def bounds(
        self,
        slots: list[Slot | None],
        peak: float | None,
        tied: bool,
        t_extra: dict[int, np.ndarray],
        w_extra: np.ndarray,
    ) -> Bounds:
        """Bounds, initial slot values and parameters for slot contents ``slots`` (None: unused).

        ``peak``: ln ω [rad/s] of the compensator's interior peak (None: not tracked);
        ``tied``: sections held equal; ``t_extra``: band refinement points (BAND_SLOTS,) in
        [0, 1] per plant index; ``w_extra``: peak refinement points (PEAK_SLOTS,) [rad/s].
        """
        lo_t, hi_t = self.spec.log_bounds()
        lbg, ubg = self.lbg0.copy(), self.ubg0.copy()

        def set_rows(key: Any, bounds: list[tuple[float, float]]) -> None:
            for r, (a, b) in zip(self.rows[key], bounds):
                lbg[r], ubg[r] = a, b

        if tied and "tie" in self.rows:
            lbg[self.rows["tie"]] = ubg[self.rows["tie"]] = 0.0
        lw_root = np.log(self.spec.root_bounds_rad_s)
        free_k = peak is not None and "peak_point" in self.rows
        if free_k:
            set_rows("peak_point", [(0.0, 0.0), (-np.inf, self.peak)])
        k_val = float(np.clip(peak if free_k and peak is not None else lw_root[1], lw_root[0] - 3.0, lw_root[1] + 3.0))
        lbx: list[Any] = [lo_t, [self.lw_min], [lw_root[0] - 3.0 if free_k else k_val]]
        ubx: list[Any] = [hi_t, [self.lw_cap], [lw_root[1] + 3.0 if free_k else k_val]]
        x0: list[Any] = [[k_val]]
        params: list[Any] = [w_extra]
        for q, content in enumerate(slots):
            vg = np.full(GAIN_SLOTS, self.lw_hi)
            vp = np.full(PHASE_SLOTS, self.lw_hi)
            ve = np.full(EXTREMA_SLOTS, self.lw_min)
            fg, fp, fe = np.zeros(GAIN_SLOTS, bool), np.zeros(PHASE_SLOTS, bool), np.zeros(EXTREMA_SLOTS, bool)
            plant = 0
            if content is not None:
                plant, st, band_on = content.plant, content.structure, content.band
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
        return Bounds(np.concatenate(lbx), np.concatenate(ubx), lbg, ubg, np.concatenate(x0), np.concatenate(params))
