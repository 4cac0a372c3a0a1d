"""Evaluation of driving models (paper Sec. 4.2): accuracy ``A``, comfort ``C``,
human-likeness ``H``, scenario subsets, error diagnosis, PID baseline, reference
baselines, block-bootstrap intervals of the differences, and the report.

See ``docs/evaluate.md`` for every definition.
"""

from __future__ import annotations

from mapfeat.evaluate.baselines import Baseline, run_baselines
from mapfeat.evaluate.config import EvalConfig
from mapfeat.evaluate.pipeline import (
    EvalResult,
    RunPredictions,
    compare_runs,
    evaluate,
    evaluate_predictions,
    load_run_predictions,
)

__all__ = [
    "Baseline",
    "run_baselines",
    "EvalConfig",
    "EvalResult",
    "RunPredictions",
    "compare_runs",
    "evaluate",
    "evaluate_predictions",
    "load_run_predictions",
]
