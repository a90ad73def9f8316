"""The four architectures (Figure 2-5 of the thesis) on four loop kinds, batched.

For ``arch`` in {open, closed} and a compensator C (K = 1 and no sections for the
uncompensated cases):

* transparency G_transp = C·G_m (eq. 2-13) or C·G_m' (eq. 2-19),
  G_m' = C_m·G_m/(1 + C_m·G_m) (eq. 2-18);
* loop L = Z_e·C·G_m·Y_h (eq. 2-14) or Z_e·C·G_m'·Y_h (eq. 2-20), closed with
  negative feedback (the thesis's G_stab = −L, docs/references.md §1).

The impedance transparency Z_t/Z_e (``transparency="impedance"``, docs/transparency.md) is
what a force/position measurement sees: with the human's voluntary motion X_hv as the
excitation, Z_t = −F_h/X_m. It is affine in the compensator, a·C + b
(:func:`impedance_factors`); the thesis's G_transp is the special case C·X.

G_m·Y_h is the plant's X_m/F_m, so L = Z_e·C·P_x (open) or
Z_e·C·C_m·P_x/(1 + C_m·P_f) (closed), with P_f = F_h/F_m and P_x = X_m/F_m
evaluated pointwise from the state space: no polynomial is multiplied or cancelled.

Loop kinds:

``continuous``
    s = jω.
``zoh``
    continuous × the exact hold (1 − e^{−sT})/(sT) (eq. 2-22) at the plant input.
``pade``
    continuous × the hold with e^{−sT} replaced by its (4, 4) Padé approximant
    (eq. 2-23; MATLAB's ``pade(T, 4)``, which is what the thesis simulated).
``discrete``
    the exact sampled-data loop: the force command passes a ZOH into the plant,
    [F_h, X_m] are sampled, C and C_m are discrete (Tustin).
    Responses are evaluated on the unit circle up to Nyquist.

The hold sits at the plant input, where the digital command enters the
continuous plant, so inside the PI loop for ``closed``; this is the placement the
exact discrete loop has. Closed-loop stability comes from the eigenvalues of the
interconnected state space (for ``zoh`` and ``pade``, with the Padé hold).
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, fields, replace
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from compdesign.analysis import grid as grid_mod
from compdesign.errors import ProblemError
from compdesign.lti import (
    FrequencyResponse,
    StateSpaceBatch,
    delay_line,
    is_stable,
    series,
    zoh_discretize,
    zoh_discretize_delayed,
)
from compdesign.model import compensator as comp_mod
from compdesign.model.plant import (
    FORCE,
    POSITION,
    PlantParameters,
    force_input_plant,
    human_manipulator,
    human_zeros,
)
from compdesign.model.problem import check_swept

if TYPE_CHECKING:
    from compdesign.model.problem import Problem

Arch = Literal["open", "closed"]
LoopKind = Literal["continuous", "zoh", "pade", "discrete"]
LOOP_KINDS: tuple[str, ...] = ("continuous", "zoh", "pade", "discrete")
#: the two definitions of transparency (docs/transparency.md): the thesis's G_transp (eq. 2-13,
#: 2-19) and the impedance a force/position measurement sees, Z_t/Z_e
TRANSPARENCY_DEFINITIONS: tuple[str, ...] = ("thesis", "impedance")
#: the loops every evaluation reports
REPORTED_LOOPS: tuple[str, ...] = ("continuous", "pade", "discrete")
#: continuous loops are gridded up to this multiple of the Nyquist frequency
CONTINUOUS_SPAN = 10.0
#: the discrete grid stops this close below Nyquist (the Nyquist point is handled exactly)
NYQUIST_GAP = 1e-6

# (4, 4) Padé approximant of e^{−x}: denominator Σ c_k x^k; numerator is D(−x)
PADE4 = np.array([1.0, 1 / 2, 3 / 28, 1 / 84, 1 / 1680])
#: the plant index of every row when a loop has one plant
_ONE_PLANT = np.zeros(1, int)


def pade_hold(x: np.ndarray) -> np.ndarray:
    """(1 − P(x))/x with P the (4, 4) Padé approximant of e^{−x}, x = sT.

    D(x) − D(−x) = 2x·(c1 + c3·x²), so the hold is (1 + x²/42)/D(x): no cancellation.
    """
    den = PADE4[4]
    for coef in PADE4[3::-1]:  # Horner, so that symbolic complex values work too
        den = den * x + coef
    return 2 * (PADE4[1] + PADE4[3] * x * x) / den


def exact_hold(x: np.ndarray) -> np.ndarray:
    """(1 − e^{−x})/x (eq. 2-22) with x = sT, accurate as x → 0."""
    return -np.expm1(-x) / x


def pade_delay(x: np.ndarray) -> np.ndarray:
    """(4, 4) Padé approximant of e^{−x}: D(−x)/D(x), x = sτ."""
    num, den = PADE4[4], PADE4[4]
    for coef in PADE4[3::-1]:
        den = den * x + coef
        num = num * (-x) + coef
    return num / den


def pade_delay_ss(tau: np.ndarray) -> StateSpaceBatch:
    """State space of :func:`pade_delay` in s for delays τ (P,) [s], realised in x = sτ.

    A row with τ = 0 is the identity (D = 1, with decoupled stable states).
    """
    tau = np.asarray(tau, float)
    p = tau.size
    den = PADE4[::-1] / PADE4[4]
    num = np.array([PADE4[k] * (-1) ** k for k in range(4, -1, -1)]) / PADE4[4]
    a_x = np.zeros((4, 4))
    a_x[0, :] = -den[1:]
    a_x[1:, :-1] = np.eye(3)
    c_x = num[1:] - num[0] * den[1:]
    safe = np.where(tau > 0, tau, 1.0)
    a = np.where((tau > 0)[:, None, None], a_x / safe[:, None, None], -np.eye(4))
    b = np.zeros((p, 4, 1))
    b[tau > 0, 0, 0] = 1.0 / tau[tau > 0]
    c = np.where((tau > 0)[:, None, None], c_x[None, None, :], 0.0)
    d = np.where((tau > 0)[:, None, None], num[0], 1.0)
    return StateSpaceBatch(a, b, np.broadcast_to(c, (p, 1, 4)).copy(), np.broadcast_to(d, (p, 1, 1)).copy())


def pade_hold_ss(T: float) -> StateSpaceBatch:
    """State space of :func:`pade_hold` in s, a batch of one.

    Realised in the scaled variable x = sT (controllable canonical form), then
    A = A_x/T, B = B_x/T.
    """
    den = PADE4[::-1] / PADE4[4]  # monic in x, highest power first
    num = np.array([0.0, 0.0, 2 * PADE4[3], 0.0, 2 * PADE4[1]]) / PADE4[4]
    a = np.zeros((4, 4))
    a[0, :] = -den[1:]
    a[1:, :-1] = np.eye(3)
    b = np.zeros((4, 1))
    b[0, 0] = 1.0
    c = (num[1:] - num[0] * den[1:])[None, :]
    d = np.array([[num[0]]])
    return StateSpaceBatch(a[None] / T, b[None] / T, c[None], d[None])


def combine(arch: str, pf: Any, px: Any, cm: Any, ze: Any) -> tuple[Any, Any]:
    """G_transp/C and L/C from P_f = F_h/F_m, P_x = X_m/F_m and C_m.

    ``open``: G_m and Z_e·G_m·Y_h (eqs. 2-13, 2-14); ``closed``: G_m' and
    Z_e·G_m'·Y_h with G_m' = C_m·G_m/(1 + C_m·G_m) (eqs. 2-18 to 2-20). Works on
    numpy arrays and on the symbolic complex values of the casadi backend.
    """
    if arch == "open":
        return pf, ze * px
    sens = 1.0 / (1.0 + cm * pf)
    return cm * pf * sens, ze * cm * px * sens


def impedance_factors(arch: str, pf: Any, px: Any, gf: Any, gx: Any, cm: Any, ze: Any) -> tuple[Any, Any]:
    """The impedance transparency Z_t/Z_e = a·C + b: returns (a, b), compensator-independent.

    Z_t = −F_h/X_m with the voluntary motion X_hv as the excitation (docs/transparency.md).
    ``pf``, ``px``: F_h/F_m and X_m/F_m of the loop's command path (hold and delay
    included; on the discrete loop at z = e^{jωT}); ``gf``, ``gx``: F_h/X_hv and
    X_m/X_hv of the continuous plant at s = jω; ``cm``: C_m (closed); ``ze``: Z_e.
    With Δ = P_f·G_x − P_x·G_f,

        open:   a = Δ/G_x,                b = −G_f/(Z_e·G_x)
        closed: a = C_m·Δ/(G_x + C_m·Δ),  b = −G_f/(Z_e·(G_x + C_m·Δ))

    On a continuous loop G_f = −Z_m·G_x and P_f = A − Z_m·P_x (eq. 2-2, A the actuator
    path, Z_m = M_m s² + b_m s), so a = A, b = Z_m/Z_e (open) and the human drops out.
    Works on numpy arrays and on the symbolic complex values of the casadi backend.
    """
    delta = pf * gx - px * gf
    if arch == "open":
        return delta / gx, -gf / (ze * gx)
    den = gx + cm * delta
    return cm * delta / den, -gf / (ze * den)


def environment_response(ze: Any, be: Any, x: Any, T: float, discrete: bool) -> Any:
    """The virtual environment Z_e = Ze + Be·s at s = x, or Ze + Be·(1 − z⁻¹)/T at z = x [N/m].

    The spring of eq. 2-14 with a virtual damper; sampled, the damper acts on the
    backward-difference velocity (Colgate & Schenkel 1997). Works on numpy arrays and on
    the symbolic complex values of the casadi backend.
    """
    return ze + be * (x - 1.0) / (x * T) if discrete else ze + be * x


def force_controller(kp: Any, ki: Any, x: Any, T: float, discrete: bool) -> Any:
    """C_m = Kp + Ki/s (eq. 2-15) at s = x, or its Tustin form Kp + Ki·(T/2)(z + 1)/(z − 1) at z = x."""
    return kp + ki * (T / 2) * (x + 1.0) / (x - 1.0) if discrete else kp + ki / x


@dataclass(frozen=True)
class LoopConstants:
    """Per-plant constants of the loop, arrays of shape (P,)."""

    Ze: np.ndarray  #: environment stiffness [N/m]
    Kp: np.ndarray  #: PI proportional gain [N/N]
    Ki: np.ndarray  #: PI integral gain [N/(N·s)]
    Be: np.ndarray = field(default_factory=lambda: np.zeros(0))  #: environment damping [N·s/m]; empty is 0

    def __post_init__(self) -> None:
        be = np.asarray(self.Be, float)
        object.__setattr__(self, "Be", np.zeros_like(self.Ze, dtype=float) if be.size == 0 else be)


class HapticLoop:
    """One architecture on one loop kind for a batch of P plants.

    Build it with :meth:`from_problem` or :meth:`from_problems`. It holds the
    plant's pointwise evaluator; compensators come as arrays ``gain`` (B,),
    ``zeros`` (B, n), ``poles`` (B, n) with B = P, or any B when P = 1.
    """

    def __init__(self, params: PlantParameters, constants: LoopConstants, T: float, arch: str, kind: str):
        if arch not in ("open", "closed"):
            raise ProblemError(f"--arch {arch}: unknown architecture (known: open, closed)")
        if kind not in LOOP_KINDS:
            raise ProblemError(f"--loop {kind}: unknown loop (known: {', '.join(LOOP_KINDS)})")
        if arch == "closed" and np.any((constants.Kp == 0) & (constants.Ki == 0)):
            raise ProblemError("force_control: Kp and Ki are both 0, so the closed architecture has no force loop")
        self.params, self.constants, self.T = params, constants, float(T)
        self.arch, self.kind = arch, kind
        self.continuous_plant = force_input_plant(params)
        self.delayed = bool(np.any(params.delay_s > 0))
        self.delay_samples = np.zeros(params.batch, int)
        if kind != "discrete":
            self.plant = self.continuous_plant
        elif self.delayed:  # exact: whole samples plus the fractional part in the hold (lti docs)
            self.plant, self.delay_samples = zoh_discretize_delayed(self.continuous_plant, T, params.delay_s)
        else:
            self.plant = zoh_discretize(self.continuous_plant, T)
        self._response = FrequencyResponse(self.plant)
        #: the hold's zeros on the jω axis within the continuous grid [rad/s], where ∠L jumps by π and
        #: phase brackets are split (:meth:`~compdesign.analysis.metrics.CrossingSearch.split_at_axis_zeros`):
        #: ``zoh``: (1 − e^{−sT})/(sT) vanishes at ω = 2πk/T, k ≥ 1; ``pade``: 1 + (sT)²/42 at ω = √42/T
        #: (:func:`pade_hold`); other loops have none. (Z,)
        self.axis_zeros = {
            "zoh": 2 * np.pi * np.arange(1, int(CONTINUOUS_SPAN / 2) + 1) / self.T,
            "pade": np.array([np.sqrt(42.0) / self.T]),
        }.get(kind, np.zeros(0))
        self._command_plant: StateSpaceBatch | None = None
        self._closing_cache: tuple[LoopConstants, StateSpaceBatch, LoopConstants] | None = None

    # ------------------------------------------------------------------ constructors
    @classmethod
    def from_problem(cls, problem: Problem, arch: str, kind: str) -> HapticLoop:
        return cls.from_problems([problem], arch, kind)

    @classmethod
    def from_problems(cls, problems: Iterable[Problem], arch: str, kind: str) -> HapticLoop:
        """One loop over several problems that share the sampling period."""
        problems = list(problems)
        first = problems[0]
        if any(prob.T != first.T for prob in problems[1:]):
            raise ProblemError("a batch of problems must share sampling.T")
        constants = LoopConstants(
            *(np.array([getattr(p, k) for p in problems], float) for k in ("Ze", "Kp", "Ki", "Be"))
        )
        return cls(PlantParameters.from_problems(problems), constants, first.T, arch, kind)

    @classmethod
    def from_values(cls, problem: Problem, arch: str, kind: str, values: dict) -> HapticLoop:
        """A batch of N plants: ``problem`` with some values replaced by arrays.

        ``values`` maps dotted keys (``human.kf``, ``manipulator.Mm``,
        ``environment.Ze``, ``force_control.Ki``, ``actuator.delay_s``, …) to
        arrays (N,); each entry is checked like the problem file's.
        """
        n = len(next(iter(values.values()))) if values else 1
        base = PlantParameters.from_problems([problem])
        cols = {f.name: np.full(n, getattr(base, f.name)[0]) for f in fields(PlantParameters)}
        consts: dict[str, Any] = {"Ze": problem.Ze, "Kp": problem.Kp, "Ki": problem.Ki, "Be": problem.Be}
        consts = {k: np.full(n, float(v)) for k, v in consts.items()}
        for dotted, arr in values.items():
            arr = np.asarray(arr, float)
            if arr.shape != (n,):
                raise ProblemError(f"{dotted}: every swept value needs the same number of samples ({n})")
            field = check_swept(dotted, arr)
            (consts if field in consts else cols)[field] = arr
        return cls(PlantParameters(**cols), LoopConstants(**consts), problem.T, arch, kind)

    # ------------------------------------------------------------------ properties
    def with_environment(self, ze: np.ndarray, be: np.ndarray) -> HapticLoop:
        """The same plants with the environment Ze [N/m], Be [N·s/m] (P,) replaced; nothing is rebuilt."""
        out = copy.copy(self)
        out.constants = replace(self.constants, Ze=np.asarray(ze, float), Be=np.asarray(be, float))
        return out

    @property
    def is_discrete(self) -> bool:
        return self.kind == "discrete"

    @property
    def nyquist(self) -> float:
        """Nyquist frequency [rad/s]."""
        return np.pi / self.T

    @property
    def batch(self) -> int:
        return self.params.batch

    def grid(
        self,
        f_lo_hz: float,
        points_per_decade: int = grid_mod.POINTS_PER_DECADE,
        subdivisions: int = grid_mod.SUBDIVISIONS,
        include_hz: tuple[float, ...] = (),
    ) -> grid_mod.IntervalGrid:
        """Interval grid for this loop, one row per plant.

        It runs from ``f_lo_hz`` to just below Nyquist (discrete) or to
        ``CONTINUOUS_SPAN`` × Nyquist (Nyquist itself a coarse point), with clusters
        at lightly damped plant poles and zeros and, for ``closed``, PI-loop poles.
        """
        f_nyq = 0.5 / self.T
        extra: tuple[float, ...]
        if self.is_discrete:
            f_hi, extra = f_nyq * (1 - NYQUIST_GAP), ()
        else:
            f_hi, extra = CONTINUOUS_SPAN * f_nyq, (f_nyq,)
        modes = [np.linalg.eigvals(self.continuous_plant.a), human_zeros(self.params)]
        if self.arch == "closed":
            modes.append(self.force_loop_poles())
        include = tuple(f for f in (*include_hz, *extra) if f_lo_hz <= f <= f_hi)
        return grid_mod.build_grid(
            f_lo_hz, f_hi, np.concatenate(modes, axis=1), points_per_decade, subdivisions, include
        )

    def force_loop_poles(self) -> np.ndarray:
        """Continuous poles of the PI force loop closed around G_m: (P, 5) [rad/s]."""
        c = self.constants
        plant, no_sections = self.continuous_plant, _no_sections(1)
        return np.linalg.eigvals(
            closed_loop_state_matrix(plant, self.arch, no_sections, np.ones(1), c, None, pi_only=True)
        )

    # ------------------------------------------------------------------ responses
    def _variable(self, omega: np.ndarray) -> np.ndarray:
        """s = jω, or z = e^{jωT} for the discrete loop."""
        return np.exp(1j * omega * self.T) if self.is_discrete else 1j * omega

    def plant_response(
        self, omega: np.ndarray, rows: np.ndarray | None = None, x: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """P_f = F_h/F_m and P_x = X_m/F_m, hold and transport delay included: each (R, F).

        The delay τ is e^{−jωτ} on the continuous and zoh loops, its (4, 4) Padé
        approximant on the pade loop, and exact on the discrete loop: z^{−k} times
        the fractional hold (Γ0 + Γ1·z⁻¹) of :func:`~compdesign.lti.zoh_discretize_delayed`.
        """
        r = self._plant_rows(omega.shape[0], rows)
        x = self._variable(omega) if x is None else x
        h = self._response(x, r)  # (R, 2, m, F)
        if self.is_discrete:
            resp = h[:, :, 0, :]
            if self.delayed:
                resp = (resp + h[:, :, 1, :] / x[:, None, :]) * x[:, None, :] ** -self.delay_samples[r][:, None, None]
            return resp[:, FORCE], resp[:, POSITION]
        resp = h[:, :, 0, :]
        if self.kind in ("zoh", "pade"):
            resp = resp * (exact_hold if self.kind == "zoh" else pade_hold)(1j * omega * self.T)[:, None, :]
        if self.delayed:
            tau = self._column(self.params.delay_s, omega.shape[0], rows)
            delay = pade_delay(1j * omega * tau) if self.kind == "pade" else np.exp(-1j * omega * tau)
            resp = resp * delay[:, None, :]
        return resp[:, FORCE], resp[:, POSITION]

    def _plant_rows(self, count: int, rows: np.ndarray | None) -> np.ndarray:
        """The plant of each of ``count`` rows: ``rows``, or row r itself; (1,) zero for one plant (it broadcasts)."""
        if self.batch == 1:
            return _ONE_PLANT
        return np.arange(count) if rows is None else rows

    def _column(self, values: np.ndarray, count: int, rows: np.ndarray | None) -> np.ndarray:
        """A per-plant value (P,) for each of ``count`` rows as a column (R, 1); (1, 1) for one plant."""
        if self.batch == 1:
            return values[:1, None]
        return values[self._plant_rows(count, rows)][:, None]

    def compensator_frequency(self, omega: np.ndarray) -> np.ndarray:
        """The compensator's frequency variable Ω [rad/s]: C is evaluated at s = jΩ.

        Ω = ω on continuous loops. On the discrete loop the Tustin map
        s = (2/T)(z − 1)/(z + 1) sends z = e^{jωT} to s = j(2/T)·tan(ωT/2), so the
        discrete compensator is exactly C(jΩ) with Ω = (2/T)·tan(ωT/2).
        """
        return (2.0 / self.T) * np.tan(omega * self.T / 2) if self.is_discrete else omega

    def compensator_response(
        self, omega: np.ndarray, gain: np.ndarray, zeros: np.ndarray, poles: np.ndarray
    ) -> np.ndarray:
        """C(jω), or the Tustin-discretised C(e^{jωT}): (R, F)."""
        return comp_mod.response(1j * self.compensator_frequency(omega), gain, zeros, poles)

    def force_controller_response(
        self, omega: np.ndarray, rows: np.ndarray | None = None, x: np.ndarray | None = None
    ) -> np.ndarray:
        """C_m = Kp + Ki/s (eq. 2-15), Tustin on the discrete loop: (R, F)."""
        count = omega.shape[0]
        kp, ki = self._column(self.constants.Kp, count, rows), self._column(self.constants.Ki, count, rows)
        x = self._variable(omega) if x is None else x
        return force_controller(kp, ki, x, self.T, self.is_discrete)

    def factors(self, omega: np.ndarray, rows: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The compensator-independent parts: G_transp/C and L/C, each (R, F).

        ``open``: G_m and Z_e·G_m·Y_h (eqs. 2-13, 2-14); ``closed``: G_m' and
        Z_e·G_m'·Y_h with G_m' = C_m·G_m/(1 + C_m·G_m) (eqs. 2-18 to 2-20).
        """
        t0, l0, _ = self.transparency_factors("thesis", omega, rows)
        return t0, l0

    @property
    def voluntary_plant(self) -> StateSpaceBatch:
        """The continuous plant from the voluntary motion X_hv to [F_h, X_m] (eqs. 2-1 to 2-3)."""
        sys = human_manipulator(self.params)
        return StateSpaceBatch(sys.a, sys.b[:, :, 1:], sys.c, sys.d[:, :, 1:])

    def manipulator_impedance(self, omega: np.ndarray, rows: np.ndarray | None = None) -> np.ndarray:
        """Z_m = M_m s² + b_m s at s = jω (eq. 2-2), (R, F) [N·s/m·rad/s = N/m].

        With the command at zero, eq. 2-2 gives F_h = −Z_m·X_m for the continuous voluntary
        motion on every loop kind, so G_f = F_h/X_hv = −Z_m·G_x (G_x = X_m/X_hv).
        """
        count = omega.shape[0]
        s = 1j * omega
        return s * (self._column(self.params.Mm, count, rows) * s + self._column(self.params.bm, count, rows))

    def transparency_factors(
        self, definition: str, omega: np.ndarray, rows: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """Compensator-independent parts of either transparency definition and of L.

        Returns (a, L/C, b), each (R, F): the transparency is a·C + b, with
        ``thesis``: a = G_transp/C and b = None (:meth:`factors`); ``impedance``:
        Z_t/Z_e = a·C + b (:func:`impedance_factors`).
        """
        return self.definition_factors((definition,), omega, rows)[definition]

    def definition_factors(
        self, definitions: Iterable[str], omega: np.ndarray, rows: np.ndarray | None = None
    ) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray | None]]:
        """:meth:`transparency_factors` of several definitions, the plant's response computed once.

        a and b of ``impedance`` depend on the voluntary motion only through G_f/G_x = −Z_m
        (:meth:`manipulator_impedance`): :func:`impedance_factors` gets G_x = 1, G_f = −Z_m, and
        the human's response to X_hv cancels. Returns definition → (a, L/C, b), each (R, F).
        """
        definitions = tuple(definitions)
        for definition in definitions:
            if definition not in TRANSPARENCY_DEFINITIONS:
                raise ProblemError(
                    f"--transparency {definition}: unknown definition (known: {', '.join(TRANSPARENCY_DEFINITIONS)})"
                )
        x = self._variable(omega)
        pf, px = self.plant_response(omega, rows, x)
        cm = self.force_controller_response(omega, rows, x) if self.arch == "closed" else None
        if self.constants.Be.any():
            ze = self.environment_response(omega, rows, x)
        else:  # Z_e = Ze: each product with it the same to the bit as with Ze + 0j, at a column per row
            ze = self._column(self.constants.Ze, omega.shape[0], rows)
        t0, l0 = combine(self.arch, pf, px, cm, ze)
        out: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray | None]] = {}
        for definition in definitions:
            if definition == "thesis":
                out[definition] = (t0, l0, None)
            else:
                a, b = impedance_factors(self.arch, pf, px, -self.manipulator_impedance(omega, rows), 1.0, cm, ze)
                out[definition] = (a, l0, b)
        return out

    def environment_response(
        self, omega: np.ndarray, rows: np.ndarray | None = None, x: np.ndarray | None = None
    ) -> np.ndarray:
        """Z_e = Ze + Be·s, backward difference on the discrete loop (:func:`environment_response`): (R, F) [N/m]."""
        count, c = omega.shape[0], self.constants
        x = self._variable(omega) if x is None else x
        ze, be = self._column(c.Ze, count, rows), self._column(c.Be, count, rows)
        return environment_response(ze, be, x, self.T, self.is_discrete)

    def transparency_response(
        self,
        definition: str,
        omega: np.ndarray,
        gain: np.ndarray,
        zeros: np.ndarray,
        poles: np.ndarray,
        rows: np.ndarray | None = None,
    ) -> np.ndarray:
        """The transparency of either definition at ``omega``: (max(R, B), F) complex.

        ``thesis``: G_transp = C·G_m (eq. 2-13) or C·G_m' (eq. 2-19); ``impedance``:
        Z_t/Z_e with Z_t = −F_h/X_m under voluntary motion (docs/transparency.md), on the
        discrete loop the exact ratio of the sampled signals. Arguments as :meth:`responses`.
        """
        return self.responses(omega, gain, zeros, poles, rows, definition)[0]

    def force_position_ratio(
        self, omega: np.ndarray, gain: np.ndarray, zeros: np.ndarray, poles: np.ndarray, rows: np.ndarray | None = None
    ) -> np.ndarray:
        """F_h/X_m [N/m] under voluntary motion, (max(R, B), F): what S_xF/S_xx of the logs estimates.

        It is −Z_t: F_h is the handle's force on the finger (eq. 2-1), so a spring
        rendered perfectly gives −Z_e. Arguments as :meth:`responses`.
        """
        t = self.transparency_response("impedance", omega, gain, zeros, poles, rows)
        return -self.environment_response(np.broadcast_to(omega, t.shape), rows) * t

    def responses(
        self,
        omega: np.ndarray,
        gain: np.ndarray,
        zeros: np.ndarray,
        poles: np.ndarray,
        rows: np.ndarray | None = None,
        transparency: str = "thesis",
    ) -> tuple[np.ndarray, np.ndarray]:
        """Transparency G_transp and loop L at ``omega``.

        Parameters
        ----------
        omega : (R, F) [rad/s]
            Row r is evaluated with compensator ``rows[r]`` (default r); a single
            row broadcasts against every compensator when the loop has one plant.
        gain : (B,); zeros, poles : (B, n) [rad/s]
        rows : (R,) int, optional
            Batch index of each row of ``omega``.
        transparency : ``thesis`` (G_transp) or ``impedance`` (Z_t/Z_e)

        Returns
        -------
        transparency, loop : (max(R, B), F) complex
        """
        if rows is not None:
            gain, zeros, poles = comp_mod.rows_of(rows, gain, zeros, poles)
        rows_plant: np.ndarray | None
        if self.batch > 1 and rows is None:
            rows_plant = np.arange(max(omega.shape[0], gain.shape[0]))
            omega = np.broadcast_to(omega, (rows_plant.size, omega.shape[1]))
        else:
            rows_plant = rows
        t0, l0, offset = self.transparency_factors(transparency, omega, rows_plant)
        c = self.compensator_response(omega, gain, zeros, poles)
        return (c * t0 if offset is None else c * t0 + offset), c * l0

    def exact(
        self, gain: np.ndarray, zeros: np.ndarray, poles: np.ndarray, which: int, transparency: str = "thesis"
    ) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
        """An evaluator ``(rows (M,), omega (M,)) -> (M,)`` of the transparency (0) or L (1)."""

        def evaluate(rows: np.ndarray, omega: np.ndarray) -> np.ndarray:
            if rows.size == 0:
                return np.zeros(0, complex)
            return self.responses(omega[:, None], gain, zeros, poles, rows, transparency)[which][:, 0]

        return evaluate

    # ------------------------------------------------------------------ stability
    @property
    def command_plant(self) -> StateSpaceBatch:
        """The plant from the command F_m to [F_h, X_m] as the stability test closes it, built once.

        Discrete: the sampled plant with its whole-sample delay line; continuous: the plant
        after the Padé hold (``zoh``, ``pade``) and the Padé transport delay.
        """
        if self._command_plant is None:
            if self.is_discrete:
                plant = delay_line(self.plant, self.delay_samples) if self.delayed else self.plant
            else:
                plant = self.continuous_plant
                if self.kind in ("zoh", "pade"):
                    plant = series(pade_hold_ss(self.T), plant)
                if self.delayed:
                    plant = series(pade_delay_ss(self.params.delay_s), plant)
            self._command_plant = plant
        return self._command_plant

    def stability(self, gain: np.ndarray, zeros: np.ndarray, poles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Closed-loop stability from the eigenvalues of the interconnection.

        Returns ``stable`` (B,) and the spectral abscissa max Re λ [1/s] (continuous)
        or spectral radius max |λ| (discrete), (B,).
        """
        if self.is_discrete:
            sections = comp_mod.discrete_sections(zeros, poles, self.T)
        else:
            sections = comp_mod.continuous_sections(zeros, poles)
        plant, c = self._closing()
        dt = self.T if self.is_discrete else None
        return is_stable(closed_loop_state_matrix(plant, self.arch, sections, gain, c, dt), dt)

    def _closing(self) -> tuple[StateSpaceBatch, LoopConstants]:
        """The plant the stability test closes and the constants its controller uses, built once per constants.

        With a virtual damper (Be ≠ 0) the environment's dynamics become part of the plant's
        output (:func:`environment_plant`) and the controller sees Ze = 1.
        """
        cached = self._closing_cache
        if cached is None or cached[0] is not self.constants:
            plant, c = self.command_plant, self.constants
            if c.Be.any():
                plant = environment_plant(plant, c)
                c = replace(c, Ze=np.ones_like(c.Ze))
            if plant.d.any():  # closed_loop_state_matrix has no algebraic loop to solve
                raise ValueError("the stability test needs a strictly proper plant")
            cached = self._closing_cache = (self.constants, plant, c)
        return cached[1], cached[2]


def environment_plant(plant: StateSpaceBatch, c: LoopConstants) -> StateSpaceBatch:
    """``plant`` with its X_m output replaced by the environment's force Z_e(X_m) [N].

    Continuous: Ze·X_m + Be·Ẋ_m, with Ẋ_m = C_x A x since X_m does not see the input
    directly (C_x B = 0). Discrete: Ze·X_m[n] + Be·(X_m[n] − X_m[n−1])/T, with one
    state w[n+1] = X_m[n] holding the previous sample. Strictly proper, as before.
    """
    batch = max(plant.batch, c.Ze.shape[0])
    ze, be = np.broadcast_to(c.Ze, (batch,))[:, None], np.broadcast_to(c.Be, (batch,))[:, None]
    _, n, m = plant.b.shape
    a_p, b_p, c_p = (np.broadcast_to(x, (batch,) + x.shape[1:]) for x in (plant.a, plant.b, plant.c))
    d = np.broadcast_to(plant.d, (batch,) + plant.d.shape[1:])
    cx = c_p[:, POSITION, :]
    if plant.dt is None:
        if np.any(np.einsum("pn,pnm->pm", cx, b_p) != 0):
            raise ValueError("environment_plant: the position output must not see the input directly")
        out_c = c_p.copy()
        out_c[:, POSITION, :] = ze * cx + be * np.einsum("pn,pnk->pk", cx, a_p)
        return StateSpaceBatch(a_p, b_p, out_c, d)
    a = np.zeros((batch, n + 1, n + 1))
    a[:, :n, :n] = a_p
    a[:, n, :n] = cx
    b = np.zeros((batch, n + 1, m))
    b[:, :n] = b_p
    out_c = np.zeros((batch, c_p.shape[1], n + 1))
    out_c[:, :, :n] = c_p
    out_c[:, POSITION, :n] = (ze + be / plant.dt) * cx
    out_c[:, POSITION, n] = -be[:, 0] / plant.dt
    return StateSpaceBatch(a, b, out_c, d, plant.dt)


def _no_sections(batch: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    empty = np.zeros((batch, 0))
    return empty, empty, empty


def closed_loop_state_matrix(
    plant: StateSpaceBatch,
    arch: str,
    sections: tuple[np.ndarray, np.ndarray, np.ndarray],
    gain: np.ndarray,
    c: LoopConstants,
    dt: float | None,
    pi_only: bool = False,
) -> np.ndarray:
    """State matrix of the digital side u = K(y) closed around the plant y = P(u): (B, n_p + n (+ 1), same).

    The plant is strictly proper, from the command u = F_m to y = [F_h, X_m]. ``sections`` = (α, β, δ),
    each (B, n): section i is x' = α x + u_i, y_i = β x + δ u_i, fed in a chain from K·X_m, whose
    output is r·x + d·X_m. The outer loop is F_d = −Z_e·C(X_m); for ``closed`` the PI loop gives
    F_m = C_m(F_d − F_h) (eqs. 2-15, 2-18), with C_m continuous (x' = v, u = Ki x + Kp v) or Tustin
    (x⁺ = x + v, u = Ki·T·x + (Kp + Ki·T/2)·v). ``pi_only`` drops the outer loop. The states are the
    plant's, the chain's, then the PI integrator's; the blocks are written in place (no algebraic loop
    since the plant has no feedthrough): A_cl = [[A_p + B_p D_k C_p, B_p C_k], [B_k C_p, A_k]].
    """
    alpha, beta, delta = sections
    nb = max(alpha.shape[0], gain.shape[0], plant.batch)
    n_p, n = plant.order, alpha.shape[1]
    closed = arch == "closed"
    size = n_p + n + int(closed)
    out = np.zeros((nb, size, size))
    bp = plant.b[:, :, 0, None]  # (P, n_p, 1)
    cf, cx = plant.c[:, FORCE, None, :], plant.c[:, POSITION, None, :]  # (P, 1, n_p)
    ze = _per_row(c.Ze, nb)
    # the chain from X_m: section i's state row, its input's X_m coefficient b_i = d, then r and d advance
    r, d = np.zeros((nb, n)), np.empty(nb)
    d[:] = gain
    outer = 0.0 if pi_only else 1.0
    for i in range(n):
        row = out[:, n_p + i]
        row[:, n_p : n_p + n] = r
        row[:, n_p + i] += alpha[:, i]
        row[:, :n_p] = (outer * d)[:, None] * cx[:, 0]
        r = r * delta[:, i : i + 1]
        r[:, i] += beta[:, i]
        d = d * delta[:, i]
    chain = out[:, :n_p, n_p : n_p + n]
    if not closed:  # u = −Z_e·(r·x + d·X_m)
        out[:, :n_p, :n_p] = plant.a + bp * (-ze * d)[:, None, None] * cx
        chain[:] = bp * (-ze[:, None] * r)[:, None, :]
        return out
    kp, ki = _per_row(c.Kp, nb), _per_row(c.Ki, nb)
    if dt is None:
        a_i, b_i, d_i = 0.0, ki, kp
    else:
        a_i, b_i, d_i = 1.0, ki * dt, kp + ki * dt / 2
    # v = F_d − F_h = −Z_e·(r·x + d·X_m) − F_h; the integrator state x_i carries −∫v, u = −b_i·x_i + d_i·v
    v_x = outer * ze * d  # X_m's coefficient in −v
    y_v = cf + v_x[:, None, None] * cx  # −v = F_h + Z_e·(r·x + d·X_m): its plant part
    out[:, :n_p, :n_p] = plant.a - bp * (d_i[:, None, None] * y_v)
    chain[:] = bp * (-(d_i * outer * ze)[:, None] * r)[:, None, :]
    out[:, :n_p, -1] = bp[:, :, 0] * -b_i[:, None]
    pi_row = out[:, -1]  # x_i' = −v (continuous) or x_i⁺ = x_i − v (Tustin)
    pi_row[:, :n_p] = y_v[:, 0]
    pi_row[:, n_p : n_p + n] = (outer * ze)[:, None] * r
    pi_row[:, -1] = a_i
    return out


def _per_row(x: np.ndarray, nb: int) -> np.ndarray:
    """A per-plant constant (P,) for each of ``nb`` rows: itself, or its one plant broadcast."""
    return x if x.shape[0] == nb else np.broadcast_to(x, (nb,))
