"""compdesign: lead/lag compensator design for haptic interfaces.

Reference: "Haptic interface control design for performance and stability
robustness" (the seed thesis), chapters II and IV.

The public API is imported lazily, so that ``compdesign --help`` starts fast.
"""

from importlib import import_module

__version__ = "0.1.0"

_EXPORTS = {
    "Compensator": "compensator",
    "CompdesignError": "errors",
    "InfeasibleError": "errors",
    "ProblemError": "errors",
    "BatchEvaluation": "evaluation",
    "Evaluation": "evaluation",
    "evaluate": "evaluation",
    "evaluate_batch": "evaluation",
    "Problem": "problem",
    "load_problem": "problem",
    "HapticLoop": "loops",
    "to_control": "interop",
}

__all__ = [*_EXPORTS, "__version__"]


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(import_module(f".{_EXPORTS[name]}", __name__), name)
    raise AttributeError(f"module 'compdesign' has no attribute {name!r}")
