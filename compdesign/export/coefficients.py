"""Discrete coefficients of a lead/lag compensator for an embedded controller.

Pure kernels over arrays, in the coefficient conventions of docs/references.md §5:

- the discrete zeros, poles and gain of C(z) = k·∏(z − z_i)/(z − p_i), by Tustin (the
  design's own discretisation, :func:`compdesign.model.compensator.discretize`) or matched
  pole-zero;
- second-order sections in the scipy convention, rows ``[b0, b1, b2, 1, a1, a2]``, paired
  and ordered for a cascade by ``scipy.signal.zpk2sos``; a first-order section has
  b2 = a2 = 0;
- the CMSIS-DSP ``arm_biquad_cascade_df2T_f32`` layout ``{b0, b1, b2, −a1, −a2}`` per
  stage (CMSIS adds its feedback terms);
- rounding to float32 that keeps real roots real;
- the way back: a stage whose roots are real and inside (−1, 1) is the Tustin image of a
  continuous first-order section, so any such coefficients have an exactly equivalent
  :class:`~compdesign.model.compensator.Compensator`, which the exact discrete loop verifies.
"""

from __future__ import annotations

import numpy as np

from compdesign.model.compensator import Compensator, discretize


def discrete_zpk(comp: Compensator, T: float, method: str) -> tuple[np.ndarray, np.ndarray, float]:
    """C(z) = k·∏(z − z_i)/(z − p_i) of a compensator.

    ``tustin``: s = (2/T)(z − 1)/(z + 1), section by section: z_i = −b1/b0, p_i = −a1 and
    k = K·∏b0 (:func:`~compdesign.model.compensator.discretize`). ``matched``: z_i = e^{−z_i T},
    p_i = e^{−p_i T}, and k keeps the DC gain, C(z = 1) = C(s = 0) = K·∏z_i/p_i.

    Parameters
    ----------
    comp : the continuous compensator, zeros and poles [rad/s]
    T : sampling period [s]
    method : ``tustin`` or ``matched``

    Returns
    -------
    zeros, poles : (n,) real, in the z-plane
    k : float [-]
    """
    zeros, poles = np.asarray(comp.zeros, float), np.asarray(comp.poles, float)
    if method == "tustin":
        b0, b1, a1 = discretize(zeros, poles, T)
        return -b1 / b0, -a1, comp.gain * float(np.prod(b0))
    if method == "matched":
        dc = comp.gain * float(np.prod(zeros / poles))
        return np.exp(-zeros * T), np.exp(-poles * T), dc * float(np.prod(np.expm1(-poles * T) / np.expm1(-zeros * T)))
    raise ValueError(f"unknown discretisation method {method!r}")


def to_sos(zeros: np.ndarray, poles: np.ndarray, k: float) -> np.ndarray:
    """Second-order sections of k·∏(z − z_i)/(z − p_i), scipy convention.

    Pairing and ordering are those of ``scipy.signal.zpk2sos(pairing="nearest")``: poles
    closest to the unit circle go last, each with its nearest zeros, and the gain goes
    into the first section. An odd count leaves one first-order section (b2 = a2 = 0).

    Returns
    -------
    (S, 6) rows ``[b0, b1, b2, 1, a1, a2]``, S = ⌈n/2⌉
    """
    from scipy.signal import zpk2sos

    return zpk2sos(zeros, poles, k, pairing="nearest")


def first_order_sos(zeros: np.ndarray, poles: np.ndarray, k: float) -> np.ndarray:
    """One first-order stage per pole, rows ``[b0, b1, 0, 1, a1, 0]``, ordered like zpk2sos.

    Each pole, nearest the unit circle first, takes the nearest remaining zero; stages run
    the other way round, so that the poles nearest the unit circle come last, and the
    gain goes into the first stage. A first-order stage rounds its root directly, where a
    biquad's roots near z = 1 move by the square root of the coefficient rounding.

    Parameters
    ----------
    zeros, poles : (n,) real, in the z-plane
    k : float [-]

    Returns
    -------
    (n, 6); a gain alone is one stage ``[k, 0, 0, 1, 0, 0]``, as in zpk2sos
    """
    free = list(np.asarray(zeros, float))
    rows = [] if len(free) else [[1.0, 0.0, 0.0, 1.0, 0.0, 0.0]]
    for p in sorted(np.asarray(poles, float), key=abs, reverse=True):
        z = free.pop(int(np.argmin(np.abs(np.array(free) - p))))
        rows.append([1.0, -z, 0.0, 1.0, -p, 0.0])
    sos = np.array(rows[::-1]).reshape(-1, 6)
    sos[0, :3] *= k
    return sos


def cmsis_df2t(sos: np.ndarray) -> np.ndarray:
    """CMSIS-DSP ``arm_biquad_cascade_df2T_f32`` coefficients of scipy sections (docs/references.md §5).

    Row ``[b0, b1, b2, 1, a1, a2]`` becomes ``{b0, b1, b2, −a1, −a2}``: CMSIS computes
    y = b0·x + d1, d1 = b1·x + a1'·y + d2, d2 = b2·x + a2'·y with a' = −a.

    Parameters
    ----------
    sos : (S, 6), a0 = 1

    Returns
    -------
    (5·S,) stage after stage
    """
    sos = np.asarray(sos, float)
    # + 0.0 writes a negated zero coefficient as 0, not -0
    return np.column_stack([sos[:, 0], sos[:, 1], sos[:, 2], -sos[:, 4] + 0.0, -sos[:, 5] + 0.0]).ravel()


def from_cmsis_df2t(coeffs: np.ndarray) -> np.ndarray:
    """Inverse of :func:`cmsis_df2t`: (5·S,) → (S, 6) scipy rows."""
    c = np.asarray(coeffs, float).reshape(-1, 5)
    return np.column_stack([c[:, 0], c[:, 1], c[:, 2], np.ones(len(c)), -c[:, 3], -c[:, 4]])


def round_float32(sos: np.ndarray) -> np.ndarray:
    """Sections rounded to float32 so that real roots stay real.

    Rounding a double real root to nearest leaves the sign of its discriminant to chance:
    the pair becomes complex about half the time. Here b1 and a1 are rounded away from
    zero and b0, b2 and a2 toward zero, each by less than one float32 ulp, so that
    b1² − 4·b0·b2 and a1² − 4·a2 can only grow.

    Parameters
    ----------
    sos : (S, 6)

    Returns
    -------
    (S, 6) float64 holding float32 values exactly
    """
    sos = np.asarray(sos, float)
    out = sos.copy()
    for col in (1, 4):
        out[:, col] = _round_float32(sos[:, col], away=True)
    for col in (0, 2, 5):
        out[:, col] = _round_float32(sos[:, col], away=False)
    return out


def _round_float32(x: np.ndarray, away: bool) -> np.ndarray:
    """Round to the neighbouring float32 away from or toward zero: (N,) → (N,) float64."""
    nearest = x.astype(np.float32)
    if away:
        wrong, target = np.abs(nearest.astype(float)) < np.abs(x), np.copysign(np.inf, x)
    else:
        wrong, target = np.abs(nearest.astype(float)) > np.abs(x), np.zeros_like(x)
    return np.where(wrong, np.nextafter(nearest, target.astype(np.float32)), nearest).astype(float)


def equivalent_compensator(
    zeros: np.ndarray, poles: np.ndarray, k: float, T: float, labels: tuple[list[str], list[str]] | None = None
) -> Compensator:
    """The continuous compensator whose Tustin image is k·∏(z − z_i)/(z − p_i).

    A root s = −r maps to z_r = (1 − rT/2)/(1 + rT/2), so r = (2/T)(1 − z_r)/(1 + z_r),
    and z − z_r = (1 + z_r)(T/2)(s + r)/(1 − sT/2): the gain is K = k·∏(1 + z_i)/(1 + p_i).
    Every root must be real and inside (−1, 1), i.e. r > 0.

    Parameters
    ----------
    zeros, poles : (m,) complex or real, in the z-plane
    k : float [-]
    T : sampling period [s]
    labels : names of the zeros and poles for the error message (default ``zero i``/``pole i``)

    Raises
    ------
    ValueError
        naming the first root that is complex or outside (−1, 1)
    """
    zeros, poles = np.asarray(zeros), np.asarray(poles)
    zero_labels, pole_labels = labels or (
        [f"zero {i + 1}" for i in range(len(zeros))],
        [f"pole {i + 1}" for i in range(len(poles))],
    )
    for roots, names in ((zeros, zero_labels), (poles, pole_labels)):
        for root, name in zip(roots, names):
            if np.iscomplexobj(root) and root.imag != 0:
                raise ValueError(f"{name} at z = {complex(root):.9g} is complex")
            if not -1.0 < root.real < 1.0:
                raise ValueError(f"{name} at z = {root.real:.9g} is outside (-1, 1)")
    zr, pr = zeros.real.astype(float), poles.real.astype(float)
    gain = k * float(np.prod((1 + zr) / (1 + pr)))
    return Compensator.from_values(
        gain, 2 / T * (1 - zr) / (1 + zr), 2 / T * (1 - pr) / (1 + pr), "equivalent compensator"
    )


def sos_zpk(sos: np.ndarray) -> tuple[np.ndarray, np.ndarray, float, tuple[list[str], list[str]]]:
    """Zeros, poles and gain of a cascade, stage by stage.

    A biquad contributes the two roots of b0·z² + b1·z + b2 and of z² + a1·z + a2; a
    first-order stage (b2 = a2 = 0) contributes the roots of b0·z + b1 and z + a1. Roots
    come from the cancellation-free quadratic formula.

    Returns
    -------
    zeros, poles : (m,) complex
    k : ∏ b0 [-]
    labels : ``stage s zero`` / ``stage s pole`` names of every root
    """
    zeros, poles, zero_labels, pole_labels = [], [], [], []
    for s, (b0, b1, b2, a0, a1, a2) in enumerate(np.asarray(sos, float), start=1):
        if b2 == 0 and a2 == 0:
            num, den = [-b1 / b0 + 0j], [-a1 + 0j]
        else:
            num, den = _quadratic_roots(b0, b1, b2), _quadratic_roots(a0, a1, a2)
        zeros += num
        poles += den
        zero_labels += [f"stage {s} zero"] * len(num)
        pole_labels += [f"stage {s} pole"] * len(den)
    k = float(np.prod(np.asarray(sos, float)[:, 0]))
    return np.array(zeros), np.array(poles), k, (zero_labels, pole_labels)


def _quadratic_roots(a: float, b: float, c: float) -> list[complex]:
    """Both roots of a·x² + b·x + c, a ≠ 0, without cancellation (q = −(b + sign(b)·√Δ)/2)."""
    disc = b * b - 4 * a * c
    if disc < 0:
        re, im = -b / (2 * a), np.sqrt(-disc) / (2 * abs(a))
        return [complex(re, im), complex(re, -im)]
    q = -0.5 * (b + np.copysign(np.sqrt(disc), b))
    if q == 0:
        return [0j, 0j]
    return [complex(q / a), complex(c / q)]


def pi_sos(kp: float, ki: float, T: float) -> np.ndarray:
    """The Tustin PI force controller as one section (eq. 2-15).

    C_m(z) = Kp + Ki·(T/2)(z + 1)/(z − 1) = (b0·z + b1)/(z − 1) with b0 = Kp + Ki·T/2 and
    b1 = Ki·T/2 − Kp: a marginally stable integrator, pole at z = 1.

    Parameters
    ----------
    kp : [N/N]; ki : [N/(N·s)]; T : [s]

    Returns
    -------
    (1, 6) ``[[b0, b1, 0, 1, −1, 0]]``
    """
    return np.array([[kp + ki * T / 2, ki * T / 2 - kp, 0.0, 1.0, -1.0, 0.0]])


def pi_gains(sos: np.ndarray, T: float) -> tuple[float, float]:
    """Kp [N/N] and Ki [N/(N·s)] realised by a PI section of :func:`pi_sos`: Kp = (b0 − b1)/2, Ki = (b0 + b1)/T."""
    b0, b1 = float(sos[0, 0]), float(sos[0, 1])
    return (b0 - b1) / 2, (b0 + b1) / T


def environment_fir(ze: float, be: float, T: float) -> np.ndarray:
    """The sampled virtual environment as two taps: F_e[n] = b0·x[n] + b1·x[n−1].

    Z_e(z) = Ze + Be·(1 − z⁻¹)/T (backward-difference damper), so b0 = Ze + Be/T and
    b1 = −Be/T. Parameters Ze [N/m], Be [N·s/m], T [s]; returns (2,) [N/m].
    """
    return np.array([ze + be / T, -be / T])


def environment_values(taps: np.ndarray, T: float) -> tuple[float, float]:
    """Ze [N/m] and Be [N·s/m] realised by the taps of :func:`environment_fir`: Ze = b0 + b1, Be = −b1·T."""
    b0, b1 = float(taps[0]), float(taps[1])
    return b0 + b1, -b1 * T
