"""Metrics, answer scoring, baselines, evaluation and prediction (the experiment runner is `bev_connector.experiments`).

- `metrics`: accuracy, macro-F1, F1, precision, recall, macro-average accuracy, episode-bootstrap intervals.
- `scoring`: decode answers by candidate log-likelihood or by parsing free generation.
- `baselines`: ego-only LLM connector configs; LSTM / GRU / Transformer heads trained from scratch.
- `evaluate`: evaluate a trained connector on a split.
- `prior_adjustment`: likelihood verdicts re-decided at the training prior's log-odds (logit adjustment).
- `head_inputs`: the sequence heads' inputs, the ego's windows alone or beside the fused helpers'.
- `predict`: answer one instruction for one sample (`bev-connector ask`).

Names are imported on first use, so `import bev_connector.eval` stays light.
"""

from __future__ import annotations

import importlib
from typing import Any

_LAZY = {
    "EvalRecord": "metrics",
    "binary_metrics": "metrics",
    "metrics_by_task": "metrics",
    "bootstrap_intervals": "metrics",
    "evaluate_records": "metrics",
    "decode_by_likelihood": "scoring",
    "decode_by_generation": "scoring",
    "SequenceHead": "baselines",
    "SequenceHeadConfig": "baselines",
    "train_sequence_head": "baselines",
    "EGO_LLM_BASELINES": "baselines",
    "evaluate_connector": "evaluate",
    "prior_adjusted_records": "prior_adjustment",
    "predict": "predict",
    "Prediction": "predict",
    "load_sample": "predict",
    "load_connector_model": "predict",
}
__all__ = sorted(_LAZY)


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        value = getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
