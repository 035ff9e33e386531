"""ML parameter tuner (thesis chapter 5): SVM feasibility, GRBF score surrogate, LP search, refinement.

Public API (the simulator plugs in through ``Evaluator`` / ``evaluate_sample``):
    SampleOutcome, Evaluator, EvalSpec, evaluate_sample, SimEvaluator, SyntheticEvaluator
    ParamSpec, ParamSpace, builtin_space, load_space
    TuneConfig, tune, make_executor, apply_params

Names are imported lazily so that worker processes unpickling an evaluator import only what it needs
(not scikit-learn or matplotlib).
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "EvalSpec": "evaluator",
    "Evaluator": "evaluator",
    "SampleOutcome": "evaluator",
    "SimEvaluator": "evaluator",
    "SyntheticEvaluator": "evaluator",
    "evaluate_sample": "evaluator",
    "ParamSpace": "space",
    "ParamSpec": "space",
    "builtin_space": "space",
    "load_space": "space",
    "TuneConfig": "tune",
    "tune": "tune",
    "make_executor": "runner",
    "apply_params": "apply",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'services.tuner' has no attribute {name!r}")
    return getattr(importlib.import_module(f"services.tuner.{module}"), name)
