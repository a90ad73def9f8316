"""The human–manipulator plant as a state space built from the equations of motion.

Figure 2-2: the manipulator (Mm, bm) touches the finger (kf, bf), which is in
series with the arm (Ma, ba, ka). With x_m the manipulator (handle) position and
x_h the arm position,

    F_h = bf·(ẋ_m − ẋ_h) + kf·(x_m − x_h)            (eq. 2-1)
    Mm·ẍ_m = F_m − bm·ẋ_m − F_h                      (eq. 2-2, F_m = −F_d)
    Ma·ẍ_h = F_h − ba·(ẋ_h − ẋ_hv) − ka·(x_h − x_hv)  (eq. 2-3)

The printed eq. 2-3 flips the signs of its arm terms; the form above is the one
whose transfer functions are the thesis's eqs. 2-5 and 2-7. The position the
environment sees, "X_h" in the thesis's loop diagrams, is the handle position x_m:
Y_h of eq. 2-7 is X_m/F_h.

The state is x = [x_m, ẋ_m, x_h, ẋ_h] [m, m/s]; inputs [F_m [N], X_hv [m]];
outputs [F_h [N], X_m [m]]. All functions are batched over P parameter sets.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, fields
from typing import TYPE_CHECKING

import numpy as np

from compdesign.errors import ProblemError
from compdesign.lti import StateSpaceBatch

if TYPE_CHECKING:
    from compdesign.model.problem import Problem

#: output rows of the plant
FORCE, POSITION = 0, 1


@dataclass(frozen=True)
class PlantParameters:
    """Physical parameters of P plants, each an array of shape (P,) in SI units."""

    Ma: np.ndarray  #: arm inertia [kg]
    ba: np.ndarray  #: arm damping [N·s/m]
    ka: np.ndarray  #: arm stiffness [N/m]
    bf: np.ndarray  #: finger damping [N·s/m]
    kf: np.ndarray  #: finger stiffness [N/m]
    Mm: np.ndarray  #: manipulator inertia [kg]
    bm: np.ndarray  #: manipulator damping [N·s/m]
    # optional on construction (None: an ideal actuator); always (P,) arrays after __post_init__
    actuator_bandwidth_hz: np.ndarray = None  # type: ignore[assignment]  #: first-order actuator lag [Hz]; inf = ideal
    delay_s: np.ndarray = None  # type: ignore[assignment]  #: transport delay of the force command [s]
    force_gain: np.ndarray = None  # type: ignore[assignment]  #: static gain from commanded to applied force [-]

    def __post_init__(self) -> None:
        shape = np.shape(self.Ma)
        for name, default in (("actuator_bandwidth_hz", np.inf), ("delay_s", 0.0), ("force_gain", 1.0)):
            value = getattr(self, name)
            object.__setattr__(self, name, np.broadcast_to(default if value is None else value, shape).astype(float))

    @classmethod
    def from_problems(cls, problems: Iterable[Problem]) -> PlantParameters:
        """Stack the plants of a sequence of :class:`~compdesign.model.problem.Problem`."""
        cols: dict[str, list[float]] = {f.name: [] for f in fields(cls)}
        for prob in problems:
            for name in ("Ma", "ba", "ka", "bf", "kf"):
                cols[name].append(getattr(prob.human, name))
            cols["Mm"].append(prob.manipulator.Mm)
            cols["bm"].append(prob.manipulator.bm)
            cols["actuator_bandwidth_hz"].append(prob.actuator.bandwidth_hz)
            cols["delay_s"].append(prob.actuator.delay_s)
            cols["force_gain"].append(prob.actuator.force_gain)
        return cls(**{k: np.asarray(v, dtype=float) for k, v in cols.items()})

    @property
    def has_actuator_lag(self) -> bool:
        """Whether the batch models the actuator lag (all or none of its plants)."""
        finite = np.isfinite(self.actuator_bandwidth_hz)
        if finite.any() and not finite.all():
            raise ProblemError("a batch of plants must all have, or all lack, actuator.bandwidth_hz")
        return bool(finite.any())

    @property
    def batch(self) -> int:
        return self.Ma.shape[0]


def human_manipulator(p: PlantParameters) -> StateSpaceBatch:
    """Continuous plant with inputs [F_m, X_hv] and outputs [F_h, X_m] (eqs. 2-1 to 2-3).

    F_h/F_m is G_m (eq. 2-5), F_h/X_hv is G_hv (eq. 2-6) and X_m/F_m = G_m·Y_h.
    """
    n = p.batch
    a = np.zeros((n, 4, 4))
    a[:, 0, 1] = 1.0
    a[:, 1, 0] = -p.kf / p.Mm
    a[:, 1, 1] = -(p.bf + p.bm) / p.Mm
    a[:, 1, 2] = p.kf / p.Mm
    a[:, 1, 3] = p.bf / p.Mm
    a[:, 2, 3] = 1.0
    a[:, 3, 0] = p.kf / p.Ma
    a[:, 3, 1] = p.bf / p.Ma
    a[:, 3, 2] = -(p.ka + p.kf) / p.Ma
    a[:, 3, 3] = -(p.ba + p.bf) / p.Ma
    b = np.zeros((n, 4, 2))
    b[:, 1, 0] = 1.0 / p.Mm
    c = np.zeros((n, 2, 4))
    c[:, FORCE] = np.stack([p.kf, p.bf, -p.kf, -p.bf], axis=1)
    c[:, POSITION, 0] = 1.0
    d = np.zeros((n, 2, 2))
    # X_hv enters eq. 2-3 as ka·x_hv + ba·ẋ_hv. The derivative is removed by the
    # change of state ξ = ẋ_h − g·x_hv with g = ba/Ma: ξ̇ then sees only ka·x_hv/Ma,
    # and every use of ẋ_h (state column 3) becomes ξ + g·x_hv.
    g = p.ba / p.Ma
    b[:, 3, 1] = p.ka / p.Ma
    b[:, :, 1] += a[:, :, 3] * g[:, None]
    d[:, :, 1] += c[:, :, 3] * g[:, None]
    return StateSpaceBatch(a, b, c, d)


def human_admittance(p: PlantParameters) -> StateSpaceBatch:
    """Y_h = X_m/F_h, the operator seen from the handle (eq. 2-7).

    States [x_h, ẋ_h, δ] with δ = x_m − x_h the finger deflection:
    bf·δ̇ = F − kf·δ, Ma·ẍ_h = F − ba·ẋ_h − ka·x_h, X_m = x_h + δ.
    """
    n = p.batch
    a = np.zeros((n, 3, 3))
    a[:, 0, 1] = 1.0
    a[:, 1, 0] = -p.ka / p.Ma
    a[:, 1, 1] = -p.ba / p.Ma
    a[:, 2, 2] = -p.kf / p.bf
    b = np.zeros((n, 3, 1))
    b[:, 1, 0] = 1.0 / p.Ma
    b[:, 2, 0] = 1.0 / p.bf
    c = np.zeros((n, 1, 3))
    c[:, 0, 0] = 1.0
    c[:, 0, 2] = 1.0
    return StateSpaceBatch(a, b, c, np.zeros((n, 1, 1)))


def force_input_plant(p: PlantParameters) -> StateSpaceBatch:
    """The loop's plant: input the force command, outputs [F_h, X_m] (X_hv = 0 as in §III).

    The command reaches the manipulator through the static ``force_gain`` and, when
    ``actuator_bandwidth_hz`` is finite, a first-order lag ω_a/(s + ω_a) realised as
    a fifth state (the applied force). The transport delay is not part of this
    state space: each loop kind models it (:mod:`compdesign.analysis.loops`).
    """
    sys = human_manipulator(p)
    a, b, c, d = sys.a, sys.b[:, :, :1] * p.force_gain[:, None, None], sys.c, sys.d[:, :, :1]
    if not p.has_actuator_lag:
        return StateSpaceBatch(a, b, c, d)
    w_a = 2 * np.pi * p.actuator_bandwidth_hz
    n = p.batch
    a5 = np.zeros((n, 5, 5))
    a5[:, :4, :4] = a
    a5[:, :4, 4] = b[:, :, 0]  # the applied force drives the manipulator
    a5[:, 4, 4] = -w_a
    b5 = np.zeros((n, 5, 1))
    b5[:, 4, 0] = w_a
    c5 = np.concatenate([c, np.zeros((n, 2, 1))], axis=2)
    return StateSpaceBatch(a5, b5, c5, d)


def human_zeros(p: PlantParameters) -> np.ndarray:
    """Zeros of G_m and of X_m/F_m [rad/s, complex], (P, 5): roots of Z_f·Z_a and Z_a + Z_f.

    Used to place extra frequency-grid points at sharp anti-resonances.
    """
    roots = [
        -p.kf / p.bf + 0j,
        *_quadratic_roots(p.Ma, p.ba, p.ka),
        *_quadratic_roots(p.Ma, p.ba + p.bf, p.ka + p.kf),
    ]
    return np.stack(roots, axis=1)


def _quadratic_roots(a2: np.ndarray, a1: np.ndarray, a0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    disc = np.sqrt((a1**2 - 4 * a2 * a0).astype(complex))
    return (-a1 + disc) / (2 * a2), (-a1 - disc) / (2 * a2)
