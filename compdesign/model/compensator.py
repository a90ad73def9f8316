"""Lead/lag compensators C(s) = K·∏(s + z_i)/(s + p_i) (eqs. 2-12 and 2-21).

Zeros and poles are given as positive numbers [rad/s]: the roots are at −z_i and
−p_i. A section with z_i < p_i is a phase lead, one with z_i > p_i a phase lag.

Batched kernels take ``gain`` (B,), ``zeros`` (B, n) and ``poles`` (B, n) and
broadcast against a Laplace variable ``s`` of shape (B, F) or (1, F).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from compdesign.errors import ProblemError

#: the gains [-] and root magnitudes [rad/s] a compensator may have: 160 dB either way, and roots from
#: far below any band to far above any sampling rate (outside them the loop's figures lose their digits)
GAIN_RANGE = (1e-8, 1e8)
ROOT_RANGE_RAD_S = (1e-6, 1e7)


@dataclass(frozen=True)
class Compensator:
    """One lead/lag compensator.

    Attributes
    ----------
    gain : float
        K [-], positive.
    zeros : tuple of float
        z_i [rad/s], positive; the zeros of C are at s = −z_i.
    poles : tuple of float
        p_i [rad/s], positive, as many as ``zeros``.
    """

    gain: float
    zeros: tuple[float, ...] = ()
    poles: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "gain", float(self.gain))
        object.__setattr__(self, "zeros", tuple(float(v) for v in self.zeros))
        object.__setattr__(self, "poles", tuple(float(v) for v in self.poles))

    @classmethod
    def from_values(
        cls, gain: float, zeros: Iterable[float], poles: Iterable[float], where: str = "compensator"
    ) -> Compensator:
        """Validate raw values and build a compensator; errors name ``where``."""
        try:
            gain_f = float(gain)
            zeros_t = tuple(float(v) for v in zeros)
            poles_t = tuple(float(v) for v in poles)
        except (TypeError, ValueError):
            raise ProblemError(f"{where}: gain, zeros and poles must be numbers") from None
        if not (np.isfinite(gain_f) and GAIN_RANGE[0] <= gain_f <= GAIN_RANGE[1]):
            raise ProblemError(
                f"{where}.gain: must be a positive finite number in [{GAIN_RANGE[0]:g}, "
                f"{GAIN_RANGE[1]:g}], got {gain!r}"
            )
        if len(zeros_t) != len(poles_t):
            raise ProblemError(
                f"{where}: zeros and poles must come in equal counts, got {len(zeros_t)} zeros and {len(poles_t)} poles"
            )
        for key, values in (("zeros", zeros_t), ("poles", poles_t)):
            if not all(np.isfinite(v) and ROOT_RANGE_RAD_S[0] <= v <= ROOT_RANGE_RAD_S[1] for v in values):
                raise ProblemError(
                    f"{where}.{key}: every value must be positive [rad/s] (roots at s = -value), in "
                    f"[{ROOT_RANGE_RAD_S[0]:g}, {ROOT_RANGE_RAD_S[1]:g}], got {list(values)}"
                )
        return cls(gain_f, zeros_t, poles_t)

    @property
    def sections(self) -> int:
        """Number of first-order sections n."""
        return len(self.zeros)

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Batch-of-one arrays: gain (1,), zeros (1, n), poles (1, n)."""
        return (
            np.array([self.gain]),
            np.array([self.zeros], dtype=float).reshape(1, -1),
            np.array([self.poles], dtype=float).reshape(1, -1),
        )

    def to_dict(self) -> dict:
        return {"gain": self.gain, "zeros": list(self.zeros), "poles": list(self.poles)}

    def describe_sections(self) -> list[str]:
        """One line per section, e.g. ``lead (s+14)/(s+84): max +46.2° at 5.5 Hz``."""
        lines = []
        for z, p in zip(self.zeros, self.poles):
            kind = "lead" if z < p else ("lag" if z > p else "flat")
            w_mid = np.sqrt(z * p)
            phase = np.degrees(np.arctan(w_mid / z) - np.arctan(w_mid / p))
            lines.append(f"{kind:4s} (s+{z:.4g})/(s+{p:.4g}): {phase:+.1f}° at {w_mid / (2 * np.pi):.3g} Hz")
        return lines

    def zpk_string(self) -> str:
        """The compensator in zpk form, e.g. ``6.75 (s+14)(s+94) / ((s+84)(s+122))``."""
        if not self.zeros:
            return f"{self.gain:.6g}"
        num = "".join(f"(s+{z:.6g})" for z in self.zeros)
        den = "".join(f"(s+{p:.6g})" for p in self.poles)
        return f"{self.gain:.6g} {num} / ({den})"


def as_batch(
    gain: npt.ArrayLike, zeros: npt.ArrayLike, poles: npt.ArrayLike
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Coerce compensator parameters to ``gain`` (B,), ``zeros`` (B, n), ``poles`` (B, n)."""
    gain = np.atleast_1d(np.asarray(gain, dtype=float))
    zeros = np.asarray(zeros, dtype=float)
    poles = np.asarray(poles, dtype=float)
    if zeros.ndim == 1:
        zeros = np.broadcast_to(zeros, (gain.shape[0], zeros.shape[0]))
    if poles.ndim == 1:
        poles = np.broadcast_to(poles, (gain.shape[0], poles.shape[0]))
    if zeros.shape != poles.shape or zeros.shape[0] != gain.shape[0] or gain.ndim != 1:
        raise ValueError(
            f"expected gain (B,), zeros (B, n) and poles (B, n); got {gain.shape}, {zeros.shape}, {poles.shape}"
        )
    return gain, zeros, poles


def rows_of(
    rows: np.ndarray, gain: np.ndarray, zeros: np.ndarray, poles: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The compensators ``rows`` (R,) of a batch; a batch of one is returned as it is (it broadcasts)."""
    if gain.shape[0] == 1:
        return gain, zeros, poles
    return gain[rows], zeros[rows], poles[rows]


def response(s: np.ndarray, gain: np.ndarray, zeros: np.ndarray, poles: np.ndarray) -> np.ndarray:
    """C(s) section by section (eq. 2-12).

    Parameters
    ----------
    s : (B, F) or (1, F) complex
        Laplace variable [rad/s].
    gain : (B,)
    zeros, poles : (B, n) [rad/s]

    Returns
    -------
    (B, F) complex
    """
    if zeros.shape[1] == 0:
        return np.broadcast_to(gain[:, None].astype(complex), np.broadcast_shapes(s.shape, gain[:, None].shape)).copy()
    out = gain[:, None] * ((s + zeros[:, :1]) / (s + poles[:, :1]))
    for i in range(1, zeros.shape[1]):
        out *= (s + zeros[:, i : i + 1]) / (s + poles[:, i : i + 1])
    return out


def peak_gain(gain: np.ndarray, zeros: np.ndarray, poles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact sup over ω ≥ 0 of |C(jω)| and where it is reached.

    |C(jω)|² = K²·∏(x + z_i²)/(x + p_i²) with x = ω². Its stationary points are the
    non-negative real roots of Σ 1/(x + z_i²) − 1/(x + p_i²) = 0; the supremum is the
    largest of those, of x = 0 (DC) and of x → ∞ (gain K). The Tustin map
    ω ↦ (2/T)·tan(ωT/2) sends [0, π/T] onto [0, ∞), so this is also the peak of the
    Tustin-discretised compensator on the unit circle.

    Returns
    -------
    peak : (B,) [-], linear gain
    omega : (B,) [rad/s]; ``inf`` when the peak is the high-frequency asymptote
    """
    gain, zeros, poles = as_batch(gain, zeros, poles)
    nb = gain.shape[0]
    z2, p2 = zeros**2, poles**2

    def mag2(x: np.ndarray) -> np.ndarray:
        return gain[:, None] ** 2 * np.prod((x[..., None] + z2[:, None, :]) / (x[..., None] + p2[:, None, :]), axis=-1)

    cand = [np.zeros((nb, 1)), np.full((nb, 1), np.inf)]
    if zeros.shape[1]:
        cand.append(_stationary_points(z2, p2))
    x = np.concatenate(cand, axis=1)
    vals = np.where(np.isinf(x), (gain**2)[:, None], mag2(np.where(np.isinf(x), 0.0, x)))
    vals = np.where(np.isnan(x), -np.inf, vals)
    k = np.argmax(vals, axis=1)
    rows = np.arange(nb)
    return np.sqrt(vals[rows, k]), np.sqrt(x[rows, k])


def _stationary_points(z2: np.ndarray, p2: np.ndarray) -> np.ndarray:
    """Non-negative real roots x of Σ (p_i² − z_i²)/((x + z_i²)(x + p_i²)), NaN elsewhere.

    The numerator over the common denominator has degree 2n − 2; its roots come from
    the eigenvalues of a batched companion matrix. Returns (B, 2n − 2).
    """
    nb, n = z2.shape
    quad = np.stack([np.ones_like(z2), z2 + p2, z2 * p2], axis=-1)  # (B, n, 3): (x+z²)(x+p²)
    num = np.zeros((nb, 2 * n - 1))
    for i in range(n):
        term = (p2[:, i] - z2[:, i])[:, None]
        for j in range(n):
            if j != i:
                term = _polymul(term, quad[:, j])
        num[:, -term.shape[1] :] += term
    deg = 2 * n - 2
    if deg == 0:
        return np.full((nb, 0), np.nan)
    lead = num[:, 0]
    safe = np.where(lead == 0, 1.0, lead)
    companion = np.zeros((nb, deg, deg))
    companion[:, 0, :] = -num[:, 1:] / safe[:, None]
    companion[:, np.arange(1, deg), np.arange(deg - 1)] = 1.0
    roots = np.linalg.eigvals(companion)
    real = np.abs(roots.imag) <= 1e-9 * np.maximum(1.0, np.abs(roots.real))
    ok = real & (roots.real >= 0) & (lead != 0)[:, None]
    return np.where(ok, roots.real, np.nan)


def _polymul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Batched polynomial product, highest power first: (B, m) × (B, k) → (B, m + k − 1)."""
    out = np.zeros((a.shape[0], a.shape[1] + b.shape[1] - 1))
    for k in range(b.shape[1]):
        out[:, k : k + a.shape[1]] += a * b[:, k : k + 1]
    return out


# --------------------------------------------------------------------------- discretisation
def discretize(zeros: np.ndarray, poles: np.ndarray, T: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Tustin sections (b0·z + b1)/(z + a1), one per (s + z_i)/(s + p_i).

    s = (2/T)(z − 1)/(z + 1), so with c = 2/T: b0 = (c + z_i)/(c + p_i),
    b1 = (z_i − c)/(c + p_i), a1 = (p_i − c)/(c + p_i). The overall gain K stays
    outside the sections.

    Returns
    -------
    b0, b1, a1 : (B, n)
    """
    c = 2.0 / T
    return (c + zeros) / (c + poles), (zeros - c) / (c + poles), (poles - c) / (c + poles)


def discrete_response(z: np.ndarray, gain: np.ndarray, b0: np.ndarray, b1: np.ndarray, a1: np.ndarray) -> np.ndarray:
    """K·∏(b0·z + b1)/(z + a1) at points ``z`` (R, F): (R, F) complex."""
    out = np.broadcast_to(gain[:, None].astype(complex), np.broadcast_shapes(z.shape, gain[:, None].shape)).copy()
    for i in range(b0.shape[1]):
        out *= (b0[:, i : i + 1] * z + b1[:, i : i + 1]) / (z + a1[:, i : i + 1])
    return out


def continuous_sections(zeros: np.ndarray, poles: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(α, β, δ) of each section as x' = αx + u, y = βx + δu: (s+z)/(s+p) = 1 + (z−p)/(s+p)."""
    return -poles, zeros - poles, np.ones_like(zeros)


def discrete_sections(zeros: np.ndarray, poles: np.ndarray, T: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(α, β, δ) of each Tustin section: x⁺ = −a1·x + u, y = (b1 − b0·a1)·x + b0·u."""
    b0, b1, a1 = discretize(zeros, poles, T)
    return -a1, b1 - b0 * a1, b0


def dc_gain(gain: np.ndarray, zeros: np.ndarray, poles: np.ndarray) -> np.ndarray:
    """C(0) = K·∏ z_i/p_i: (B,)."""
    return gain * (zeros / poles).prod(axis=1)
