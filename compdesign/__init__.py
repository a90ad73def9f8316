"""compdesign: lead/lag compensator design for haptic interfaces.

Reference: T. Sirithanapipat, *Haptic interface control design for performance and
stability robustness*, PhD dissertation, Vanderbilt University, 2002 ("the thesis"),
chapters II to IV. The facts the code relies on are in ``docs/references.md``.

The public API is imported lazily, so that ``compdesign --help`` starts fast.
"""

from importlib import import_module
from typing import Any

__version__ = "0.2.0"

_EXPORTS = {
    "Compensator": "model.compensator",
    "CompdesignError": "errors",
    "InfeasibleError": "errors",
    "ProblemError": "errors",
    "BatchMetrics": "analysis.evaluation",
    "EvaluationReport": "analysis.evaluation",
    "evaluate": "analysis.evaluation",
    "evaluate_batch": "analysis.evaluation",
    "Problem": "model.problem",
    "load_problem": "model.problem",
    "HapticLoop": "analysis.loops",
    "to_control": "analysis.interop",
}

__all__ = [*_EXPORTS, "__version__"]


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(import_module(f"compdesign.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module 'compdesign' has no attribute {name!r}")
