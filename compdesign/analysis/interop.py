"""python-control interop: the continuous transfer functions as ``control.StateSpace``.

Loops are closed with ``control.feedback`` on state spaces, never by multiplying
transfer-function polynomials (docs/references.md §1).
"""

from __future__ import annotations

from types import ModuleType
from typing import TYPE_CHECKING, Any

from compdesign.analysis.loops import pade_delay_ss
from compdesign.model.compensator import Compensator
from compdesign.model.plant import (
    FORCE,
    POSITION,
    PlantParameters,
    force_input_plant,
    human_admittance,
    human_manipulator,
)

if TYPE_CHECKING:
    from compdesign.lti import StateSpaceBatch
    from compdesign.model.problem import Problem


def to_control(problem: Problem, arch: str, compensator: Compensator | None = None) -> dict:
    """Continuous-time systems of one architecture as python-control objects.

    Returns a dict with ``Gm`` (F_h/F_m, eq. 2-5, with the actuator elements of
    ``[actuator]``: lag and force gain, and a transport delay as its (4, 4) Padé
    approximant), ``Ghv`` (F_h/X_hv, eq. 2-6, with X_hv positive in the direction of
    x_m), ``Yh`` (X_m/F_h, eq. 2-7), ``C`` (eq. 2-12), ``Cm`` (eq. 2-15, closed only),
    ``Gm_closed`` (G_m', eq. 2-18, closed only), ``transparency`` and ``loop`` (L,
    closed with negative feedback; the environment Ze + Be·s).
    """
    import control as ct

    params = PlantParameters.from_problems([problem])
    plant = _first(ct, force_input_plant(params))
    if problem.actuator.delay_s > 0:
        plant = plant * _first(ct, pade_delay_ss(params.delay_s))
    mechanics = _first(ct, human_manipulator(params))
    out = {"Gm": plant[FORCE, 0], "Ghv": mechanics[FORCE, 1], "Yh": _first(ct, human_admittance(params))}
    comp = compensator or Compensator(1.0)
    c_sys = ct.ss([], [], [], [[comp.gain]])
    for z, p in zip(comp.zeros, comp.poles):
        c_sys = c_sys * ct.ss([[-p]], [[1.0]], [[z - p]], [[1.0]])
    out["C"] = c_sys
    pf, px = plant[FORCE, 0], plant[POSITION, 0]
    if arch == "open":
        transparency, to_position = pf, px
    else:
        cm = ct.ss([[0.0]], [[1.0]], [[problem.Ki]], [[problem.Kp]])
        # u = C_m (F_d − F_h): close the force loop on the two-output plant, keep F_h and X_m
        closed = ct.feedback(plant[:, 0] * cm, ct.ss([], [], [], [[1.0, 0.0]]), sign=-1)
        out["Cm"] = cm
        transparency, to_position = closed[FORCE, 0], closed[POSITION, 0]
        out["Gm_closed"] = transparency
    out["transparency"] = c_sys * transparency
    # Z_e = Ze + Be·s; s·X_m is the state-space derivative C·A (X_m does not see the input directly)
    to_velocity = ct.ss(to_position.A, to_position.B, to_position.C @ to_position.A, to_position.C @ to_position.B)
    out["loop"] = (
        c_sys * (problem.Ze * to_position + problem.Be * to_velocity)
        if problem.Be
        else problem.Ze * c_sys * to_position
    )
    return out


def _first(ct: ModuleType, sys: StateSpaceBatch) -> Any:
    """The first system of a :class:`~compdesign.lti.StateSpaceBatch` as ``control.StateSpace``."""
    return ct.ss(sys.a[0], sys.b[0], sys.c[0], sys.d[0])
