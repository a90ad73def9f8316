"""Model responses of both transparency definitions for one problem (docs/transparency.md).

``thesis``: G_transp = C·G_m (eq. 2-13) or C·G_m' (eq. 2-19), the human passive.
``impedance``: Z_t/Z_e with Z_t = −F_h/X_m under the human's voluntary motion, the
quantity the spectral estimate S_xF/S_xx of chapter III measures (up to its sign,
see :func:`force_position_ratio`). On the discrete loop both are the exact
sampled-data responses at z = e^{jωT}.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from compdesign.analysis.loops import HapticLoop
from compdesign.model.compensator import Compensator

if TYPE_CHECKING:
    import numpy.typing as npt

    from compdesign.model.problem import Problem


def transparency_response(
    problem: Problem,
    arch: str,
    loop: str,
    definition: str,
    freq_hz: npt.ArrayLike,
    compensator: Compensator | None = None,
) -> np.ndarray:
    """The transparency of ``definition`` at ``freq_hz`` (F,) [Hz]: (F,) complex [-].

    ``loop``: ``continuous``, ``zoh``, ``pade`` or ``discrete``; ``compensator``
    ``None`` is the uncompensated architecture (C = 1).
    """
    comp = compensator or Compensator(1.0)
    omega = 2 * np.pi * np.atleast_1d(np.asarray(freq_hz, float))[None]
    return HapticLoop.from_problem(problem, arch, loop).transparency_response(definition, omega, *comp.arrays())[0]


def force_position_ratio(
    problem: Problem, arch: str, loop: str, freq_hz: npt.ArrayLike, compensator: Compensator | None = None
) -> np.ndarray:
    """F_h/X_m [N/m] under voluntary motion at ``freq_hz`` (F,) [Hz]: (F,) complex.

    What H1 = S_xF/S_xx of logged handle position and contact force converges to;
    it is −Z_t = −Z_e·(impedance transparency).
    """
    comp = compensator or Compensator(1.0)
    omega = 2 * np.pi * np.atleast_1d(np.asarray(freq_hz, float))[None]
    return HapticLoop.from_problem(problem, arch, loop).force_position_ratio(omega, *comp.arrays())[0]
