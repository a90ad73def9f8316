"""Static accuracy and model-error sensitivity of a compensator.

- The rendered static stiffness: at DC the interface renders |G_transp(0)|·Ze instead
  of the environment's Ze (G_transp = Z_transmitted/Ze, eq. 2-13 of the thesis), an
  error of (|G_transp(0)| − 1)·100 %. A band-optimal design spends the whole ±3 dB
  corridor there when that widens the band: −3 dB is a 29 % softer spring.
- The band's sensitivity to model error: a band-optimal design touches the corridor,
  so a small error in the device or human model can move an extremum of |G_transp|
  across the corridor and cut the band on the true plant to a fraction. The design
  is evaluated, unchanged, on plants with each model value 1 % off (both signs).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from compdesign.analysis.evaluation import Evaluator
from compdesign.analysis.metrics import stiffness_error_pct
from compdesign.model.compensator import Compensator
from compdesign.model.problem import SWEEPABLE

if TYPE_CHECKING:
    from compdesign.model.problem import Problem

#: relative model error of the sensitivity check
MODEL_ERROR = 0.01

__all__ = ["MODEL_ERROR", "band_sensitivity", "perturbable", "stiffness_error_pct"]


def perturbable(problem: Problem, arch: str) -> dict[str, float]:
    """The model values a sensitivity check perturbs: every batch-variable value that is positive and finite.

    The PI gains only act under closed force control; a zero delay or an ideal
    actuator (infinite bandwidth) has no relative error.
    """
    out = {}
    for dotted in SWEEPABLE:
        table, _, key = dotted.partition(".")
        if table == "force_control" and arch != "closed":
            continue
        value = problem.data.get(table, {}).get(key)
        if isinstance(value, (int, float)) and not isinstance(value, bool) and 0 < value < np.inf:
            out[dotted] = float(value)
    return out


def band_sensitivity(
    problem: Problem, arch: str, comp: Compensator, rel: float = MODEL_ERROR, transparency: str = "thesis"
) -> dict:
    """The band (of the ``transparency`` definition) on plants with each model value off by ±``rel``.

    On the exact discrete loop.

    Returns the nominal band [Hz], the narrowest perturbed band [Hz] and its ratio to
    the nominal, which value and sign gives it, and every perturbed band
    (``{key: {"-1%": Hz, "+1%": Hz}}``).
    """
    values = perturbable(problem, arch)
    keys = list(values)
    n = 2 * len(keys) + 1
    table = {k: np.full(n, v) for k, v in values.items()}
    for i, k in enumerate(keys):
        table[k][1 + 2 * i] *= 1 - rel
        table[k][2 + 2 * i] *= 1 + rel
    band = Evaluator.for_values(problem, arch, "discrete", table, transparency=transparency).population(comp).band_hz
    worst = int(np.argmin(band[1:])) + 1
    label = f"{rel:.0%}"
    return {
        "model_error": rel,
        "band_hz": float(band[0]),
        "worst_band_hz": float(band[worst]),
        "worst_ratio": float(band[worst] / band[0]) if band[0] > 0 else 0.0,
        "worst_parameter": keys[(worst - 1) // 2],
        "worst_sign": "-" if worst % 2 else "+",
        "bands_hz": {
            k: {f"-{label}": float(band[1 + 2 * i]), f"+{label}": float(band[2 + 2 * i])} for i, k in enumerate(keys)
        },
    }
