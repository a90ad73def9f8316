"""Batched state-space kernels: frequency responses, ZOH discretisation, loop closing.

Systems are stacks of matrices with the batch axis first: ``a`` (P, n, n),
``b`` (P, n, m), ``c`` (P, p, n), ``d`` (P, p, m). Frequency responses are
evaluated pointwise, never through transfer-function polynomials, so closing a
high-order loop never multiplies and cancels polynomials (docs/references.md §1).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: eigenvector matrices worse conditioned than this fall back to a linear solve
#: (near-defective modes: the modal sum then loses ~cond·1e-13 of relative accuracy)
MODAL_COND_LIMIT = 1e4
#: rows × frequencies per block of a batch's modal sum, so that its (rows, n, F) temporaries stay in a core's
#: cache (a block of 16 plants on ~800 frequencies took two thirds of the time of one block of 250); a call on
#: a few frequencies per row (root refinement) takes many rows per block, since each block costs ~20 µs
MODAL_BLOCK_POINTS = 16 * 800


@dataclass(frozen=True)
class StateSpaceBatch:
    """A batch of P state-space systems (continuous, or discrete with period ``dt``).

    Attributes
    ----------
    a : (P, n, n)
    b : (P, n, m)
    c : (P, p, n)
    d : (P, p, m)
    dt : float or None
        Sampling period [s] for a discrete system, ``None`` for a continuous one.
    """

    a: np.ndarray
    b: np.ndarray
    c: np.ndarray
    d: np.ndarray
    dt: float | None = None

    @property
    def batch(self) -> int:
        return self.a.shape[0]

    @property
    def order(self) -> int:
        return self.a.shape[1]


class FrequencyResponse:
    """Pointwise evaluator of C (xI − A)⁻¹ B + D for a :class:`StateSpaceBatch`.

    The response is a sum of modal terms r_k/(x − λ_k) where the eigenvector matrix
    is well conditioned, and a batched linear solve elsewhere (defective or nearly
    defective systems).
    """

    def __init__(self, sys: StateSpaceBatch):
        self.sys = sys
        lam, vec = np.linalg.eig(sys.a)
        cond = np.linalg.cond(vec)
        self.modal = np.isfinite(cond) & (cond < MODAL_COND_LIMIT)
        self._all_modal = bool(self.modal.all())
        safe_vec = np.where(self.modal[:, None, None], vec, np.eye(sys.order))
        left = np.linalg.solve(safe_vec, sys.b.astype(complex))  # (P, n, m)
        right = sys.c @ safe_vec  # (P, p, n)
        #: residues (P, p, m, n) and poles (P, n)
        self.residues = right[:, :, None, :] * np.swapaxes(left, 1, 2)[:, None, :, :]
        self.poles = lam
        #: the residues as real matrices [[Re, −Im], [Im, Re]] (P, 2·p·m, 2n) for :func:`_modal_sum`
        flat = self.residues.reshape(sys.batch, -1, sys.order)
        self._stacked = np.block([[flat.real, -flat.imag], [flat.imag, flat.real]])
        #: one system: its residues as an (n, p·m) matrix, so that a call is one matrix product
        self._single = sys.batch == 1
        if self._single:
            self._residues_t = self.residues[0].reshape(-1, sys.order).T
            self._poles_single = lam[0]
            self._feedthrough = sys.d[0].reshape(-1)

    def __call__(self, x: np.ndarray, rows: np.ndarray | None = None) -> np.ndarray:
        """Evaluate at complex points ``x``.

        Parameters
        ----------
        x : (R, F) complex
            s [rad/s] for continuous systems, z for discrete ones.
        rows : (R,) int, optional
            Which system of the batch each row of ``x`` uses; by default row r uses
            system r (or system 0 when the batch holds one system).

        Returns
        -------
        (R, p, m, F) complex
        """
        if self._single:  # every row uses the one system, whatever ``rows`` says
            if not self._all_modal:
                return _solve_response(self.sys, x, np.zeros(x.shape[0], int))
            d = x[:, :, None] - self._poles_single  # (R, F, n)
            inv = d.conj()
            re, im = d.real, d.imag
            inv /= re * re + im * im
            out = inv @ self._residues_t + self._feedthrough  # (R, F, p·m)
            return out.reshape(x.shape + self.sys.d.shape[1:]).transpose(0, 2, 3, 1)
        if rows is None:
            rows = np.arange(x.shape[0])
        out = np.empty((rows.size, self._stacked.shape[1] // 2, x.shape[1]), complex)
        step = max(1, MODAL_BLOCK_POINTS // max(x.shape[1], 1))
        for start in range(0, rows.size, step):  # blocks whose temporaries stay in cache
            blk = slice(start, start + step)
            out[blk] = _modal_sum(self._stacked[rows[blk]], self.poles[rows[blk]], x[blk])
        out += self.sys.d[rows].reshape(rows.size, -1, 1)
        out = out.reshape((rows.size,) + self.sys.d.shape[1:] + (x.shape[1],))
        if self._all_modal:
            return out
        bad = ~self.modal[rows]
        if bad.any():
            out[bad] = _solve_response(self.sys, x[bad], rows[bad])
        return out


def _modal_sum(stacked: np.ndarray, poles: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Σ_k r_k/(x − λ_k) per row in real arithmetic: (R, p·m, F) complex.

    ``stacked`` (R, 2q, 2n) holds the residues r (R, q, n) as [[Re r, −Im r], [Im r, Re r]],
    ``poles`` λ (R, n), ``x`` (R, F). With x − λ = u + jv, 1/(x − λ) = (u − jv)/(u² + v²): its
    real and imaginary parts stacked (R, 2n, F), one real matrix product gives both parts of
    the sum (numpy's complex division and complex einsum are both slower).
    """
    n, q = poles.shape[1], stacked.shape[1] // 2
    u = x.real[:, None, :] - poles.real[:, :, None]
    v = poles.imag[:, :, None] - x.imag[:, None, :]  # −Im(x − λ)
    scale = u * u
    scale += v * v
    np.reciprocal(scale, out=scale)
    parts = np.empty((x.shape[0], 2 * n, x.shape[1]))
    np.multiply(u, scale, out=parts[:, :n])
    np.multiply(v, scale, out=parts[:, n:])
    both = stacked @ parts  # (R, 2q, F)
    out = np.empty((x.shape[0], q, x.shape[1]), complex)
    out.real, out.imag = both[:, :q], both[:, q:]
    return out


def _solve_response(sys: StateSpaceBatch, x: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """C (xI − A)⁻¹ B + D by batched solves: x (R, F) → (R, p, m, F)."""
    n = sys.order
    a = sys.a[rows][:, None]  # (R, 1, n, n)
    lhs = x[:, :, None, None] * np.eye(n) - a  # (R, F, n, n)
    rhs = np.broadcast_to(sys.b[rows][:, None], lhs.shape[:2] + sys.b.shape[1:]).astype(complex)
    sol = np.linalg.solve(lhs, rhs)  # (R, F, n, m)
    out = sys.c[rows][:, None] @ sol + sys.d[rows][:, None]  # (R, F, p, m)
    return np.moveaxis(out, 1, -1)


#: Padé (13, 13) coefficients b_0 … b_13 of e^x and the 1-norm up to which that approximant
#: is accurate to double precision (Higham 2005, Table 2.3)
_PADE13 = (
    64764752532480000.0,
    32382376266240000.0,
    7771770303897600.0,
    1187353796428800.0,
    129060195264000.0,
    10559470521600.0,
    670442572800.0,
    33522128640.0,
    1323241920.0,
    40840800.0,
    960960.0,
    16380.0,
    182.0,
    1.0,
)
_THETA13 = 5.371920351148152


def expm(a: np.ndarray) -> np.ndarray:
    """Matrix exponential of a batch (P, n, n) of real matrices, by scaling and squaring.

    Higham's algorithm (N. J. Higham, "The scaling and squaring method for the matrix
    exponential revisited", SIAM J. Matrix Anal. Appl. 26(4), 2005), the method of
    scipy.linalg.expm, with the (13, 13) Padé approximant for every matrix: each is scaled
    by 2^−s so that its 1-norm is at most θ13, then squared s times. Pure numpy, so that
    the commands need not import scipy.
    """
    a = np.asarray(a, float)
    if a.shape[-1] == 0:
        return a.copy()
    norm = np.max(np.sum(np.abs(a), axis=-2), axis=-1)  # 1-norm per matrix
    with np.errstate(divide="ignore"):
        s = np.maximum(0, np.ceil(np.log2(norm / _THETA13))).astype(int)
    x = a * np.ldexp(1.0, -s)[..., None, None]
    b = _PADE13
    ident = np.broadcast_to(np.eye(a.shape[-1]), a.shape)
    x2 = x @ x
    x4 = x2 @ x2
    x6 = x4 @ x2
    u = x @ (x6 @ (b[13] * x6 + b[11] * x4 + b[9] * x2) + b[7] * x6 + b[5] * x4 + b[3] * x2 + b[1] * ident)
    v = x6 @ (b[12] * x6 + b[10] * x4 + b[8] * x2) + b[6] * x6 + b[4] * x4 + b[2] * x2 + b[0] * ident
    r = np.linalg.solve(v - u, v + u)
    for i in range(int(s.max(initial=0))):
        r = np.where((i < s)[..., None, None], r @ r, r)
    return r


def zoh_discretize(sys: StateSpaceBatch, dt: float) -> StateSpaceBatch:
    """Exact zero-order-hold discretisation with the matrix exponential.

    [[A, B], [0, 0]]·dt → expm → [[A_d, B_d], [0, I]] (the standard result that
    scipy.signal.cont2discrete also uses), batched.
    """
    p, n, m = sys.b.shape
    block = np.zeros((p, n + m, n + m))
    block[:, :n, :n] = sys.a * dt
    block[:, :n, n:] = sys.b * dt
    e = expm(block)
    return StateSpaceBatch(e[:, :n, :n], e[:, :n, n:], sys.c, sys.d, dt)


def zoh_discretize_delayed(sys: StateSpaceBatch, dt: float, delay: np.ndarray) -> tuple[StateSpaceBatch, np.ndarray]:
    """Exact ZOH discretisation of a single-input system whose input is delayed by τ (P,) [s].

    With τ = (k + α)·T, 0 ≤ α < 1, the held input u[n] reaches the plant over
    [nT + τ, (n+1)T + τ), so (Åström & Wittenmark, Computer-Controlled Systems, §2.3)

        x[n+1] = A_d x[n] + Γ0 u[n−k] + Γ1 u[n−k−1],
        Γ0 = ∫_0^{(1−α)T} e^{Aσ} dσ B,   Γ1 = e^{A(1−α)T} ∫_0^{αT} e^{Aσ} dσ B,

    and the transfer function is C (zI − A_d)⁻¹ (Γ0 + Γ1 z⁻¹) z^{−k}.

    Returns
    -------
    sys_d : StateSpaceBatch with two inputs, [Γ0, Γ1]
    k : (P,) int, whole samples of delay
    """
    delay = np.asarray(delay, float)
    k = np.floor(delay / dt + 1e-9).astype(int)
    alpha = np.clip(delay / dt - k, 0.0, 1.0)
    p, n, _ = sys.b.shape
    ad = expm(sys.a * dt)
    gamma0 = _integral_b(sys, (1 - alpha) * dt)
    gamma1 = expm(sys.a * ((1 - alpha) * dt)[:, None, None]) @ _integral_b(sys, alpha * dt)
    b = np.concatenate([gamma0, gamma1], axis=2)
    return StateSpaceBatch(ad, b, sys.c, np.zeros(sys.c.shape[:2] + (2,)), dt), k


def _integral_b(sys: StateSpaceBatch, h: np.ndarray) -> np.ndarray:
    """∫_0^h e^{Aσ} dσ B per system, for steps h (P,) [s]: (P, n, 1)."""
    p, n, m = sys.b.shape
    block = np.zeros((p, n + m, n + m))
    block[:, :n, :n] = sys.a * h[:, None, None]
    block[:, :n, n:] = sys.b * h[:, None, None]
    return expm(block)[:, :n, n:]


def delay_line(sys_d: StateSpaceBatch, k: np.ndarray) -> StateSpaceBatch:
    """The delayed discrete plant of :func:`zoh_discretize_delayed` as one state space.

    A shift register w_1…w_K (K = max k + 1) holds past inputs, w_j[n] = u[n−j];
    x[n+1] = A_d x + Γ0 u[n−k] + Γ1 u[n−k−1]. Input u[n], outputs [F_h, X_m],
    strictly proper. Register taps beyond a row's delay are unused (stable modes at 0).
    """
    p, n, _ = sys_d.b.shape
    q = int(k.max()) + 1
    a = np.zeros((p, n + q, n + q))
    a[:, :n, :n] = sys_d.a
    b = np.zeros((p, n + q, 1))
    b[:, n, 0] = 1.0  # w_1[n+1] = u[n]
    a[:, n + 1 :, n : n + q - 1] = np.eye(q - 1)  # w_{j+1}[n+1] = w_j[n]
    rows = np.arange(p)
    for col, lag in ((0, k), (1, k + 1)):
        direct = lag == 0  # u[n] itself enters the state update
        b[direct, :n, 0] += sys_d.b[direct, :, col]
        tap = ~direct
        a[rows[tap], :n, n + lag[tap] - 1] += sys_d.b[tap, :, col]
    c = np.concatenate([sys_d.c, np.zeros((p, sys_d.c.shape[1], q))], axis=2)
    return StateSpaceBatch(a, b, c, np.zeros((p, sys_d.c.shape[1], 1)), sys_d.dt)


def series(first: StateSpaceBatch, second: StateSpaceBatch) -> StateSpaceBatch:
    """The cascade ``second ∘ first``: the output of ``first`` drives ``second``.

    A = [[A1, 0], [B2 C1, A2]], B = [B1; B2 D1], C = [D2 C1, C2], D = D2 D1.
    Batches of one broadcast against batches of P.
    """
    batch = max(first.batch, second.batch)
    n1, n2 = first.order, second.order
    m, p = first.b.shape[2], second.c.shape[1]
    a = np.zeros((batch, n1 + n2, n1 + n2))
    a[:, :n1, :n1] = first.a
    a[:, n1:, :n1] = second.b @ first.c
    a[:, n1:, n1:] = second.a
    b = np.zeros((batch, n1 + n2, m))
    b[:, :n1] = first.b
    b[:, n1:] = second.b @ first.d
    c = np.zeros((batch, p, n1 + n2))
    c[:, :, :n1] = second.d @ first.c
    c[:, :, n1:] = second.c
    d = np.broadcast_to(second.d @ first.d, (batch, p, m))
    return StateSpaceBatch(a, b, c, d, first.dt)


def is_stable(a_cl: np.ndarray, dt: float | None) -> tuple[np.ndarray, np.ndarray]:
    """Closed-loop stability from eigenvalues.

    Returns
    -------
    stable : (B,) bool
    abscissa : (B,)
        max Re λ [1/s] for continuous systems, max |λ| [-] for discrete ones.
    """
    lam = np.linalg.eigvals(a_cl)
    if dt is None:
        abscissa = lam.real.max(axis=-1)
        return abscissa < 0, abscissa
    radius = np.abs(lam).max(axis=-1)
    return radius < 1, radius
