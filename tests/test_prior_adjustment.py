"""Prior-adjusted likelihood decoding: the training prior's log-odds as the verdict threshold."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bev_connector.eval.metrics import EvalRecord, binary_metrics
from bev_connector.eval.prior_adjustment import (
    label_priors,
    prior_adjusted_records,
    prior_threshold,
)


def _record(index: int, task: str, label: int, score: float | None, prediction: int | None = 0) -> EvalRecord:
    return EvalRecord(f"0/{index}/{task}/0", 0, task, "noon", label, prediction, score)


def test_priors_are_laplace_smoothed_per_task_and_leave_absent_tasks_out():
    priors = label_priors(["blockage"] * 10 + ["los"] * 2, [1] + [0] * 9 + [0, 0])
    assert priors == {"blockage": pytest.approx(2 / 12), "los": pytest.approx(1 / 4)}  # (n_yes + 1) / (n + 2)
    with pytest.raises(ValueError, match="labels of task 'los' must be 0 or 1"):
        label_priors(["los"], [2])
    with pytest.raises(ValueError, match="one entry per sample"):
        label_priors(["los", "los"], [1])


def test_the_threshold_is_the_priors_log_odds():
    assert prior_threshold(0.5) == 0.0
    assert prior_threshold(0.1) == pytest.approx(-math.log(9.0))
    with pytest.raises(ValueError, match="strictly between 0 and 1"):
        prior_threshold(1.0)


def test_only_the_prediction_moves_and_unscored_records_keep_theirs():
    threshold = prior_threshold(0.2)  # about -1.39
    records = [
        _record(0, "blockage", 1, -0.5),  # below even odds, above the prior's log-odds: now Yes
        _record(1, "blockage", 0, -2.0),  # below both: stays No
        _record(2, "blockage", 1, 0.3, prediction=1),
        _record(3, "blockage", 0, None, prediction=None),  # free generation gave no score
    ]
    adjusted = prior_adjusted_records(records, {"blockage": 0.2})
    assert [r.prediction for r in adjusted] == [1, 0, 1, None]
    assert [r.score for r in adjusted] == [r.score for r in records]
    assert all(a.sample_id == r.sample_id and a.label == r.label for a, r in zip(adjusted, records, strict=True))
    assert -2.0 < threshold < -0.5
    with pytest.raises(ValueError, match="no training label prior for task 'los'"):
        prior_adjusted_records([_record(4, "los", 0, 0.1)], {"blockage": 0.2})


def test_with_calibrated_margins_it_reaches_the_best_balanced_accuracy_that_even_odds_misses():
    """The rule's reason to exist: for true posterior log-odds under a 1-in-10 prior, the even-odds verdict
    stays near the prior while the prior's log-odds threshold is as good as the best threshold in hindsight."""
    rng = np.random.default_rng(0)
    prior, n = 0.1, 20_000
    labels = (rng.random(n) < prior).astype(int)
    x = rng.normal(loc=labels * 1.5, scale=1.0)  # class-conditional N(0, 1) and N(1.5, 1)
    margins = 1.5 * x - 1.5**2 / 2 + math.log(prior / (1 - prior))  # the exact log p(1 | x) - log p(0 | x)
    records = [_record(i, "blockage", int(y), float(m)) for i, (y, m) in enumerate(zip(labels, margins, strict=True))]
    plain = [EvalRecord(**{**r.__dict__, "prediction": int(r.score > 0)}) for r in records]
    adjusted = prior_adjusted_records(records, {"blockage": prior})

    def balanced(rs: list[EvalRecord]) -> float:
        return binary_metrics([r.label for r in rs], [r.prediction for r in rs])["balanced_accuracy"]

    best = max(
        binary_metrics(labels, (margins > t).astype(int))["balanced_accuracy"] for t in np.linspace(-6, 3, 181)
    )
    assert balanced(plain) < 0.65  # mostly No: the minority class is rarely reached at even odds (0.61)
    assert balanced(adjusted) > balanced(plain) + 0.1
    assert balanced(adjusted) > best - 0.01  # 0.768 against 0.768
