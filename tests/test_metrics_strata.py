"""Balanced accuracy, per-stratum breakdowns and the paired episode bootstrap, on hand-computable records."""

from __future__ import annotations

import dataclasses
import math

import pytest

from bev_connector.eval.metrics import (
    EvalRecord,
    binary_metrics,
    distinct_draws,
    evaluate_records,
    paired_bootstrap,
    records_from_dicts,
    records_to_dicts,
    with_sample_fields,
)
from bev_connector.tasks import TASKS


def test_balanced_accuracy_on_a_known_confusion_matrix():
    # 8 positives (6 right), 2 negatives (1 right): recalls 0.75 and 0.5 -> 0.625; accuracy 0.7.
    labels = [1] * 8 + [0] * 2
    predictions = [1] * 6 + [0] * 2 + [0, 1]
    figures = binary_metrics(labels, predictions)
    assert figures["accuracy"] == pytest.approx(0.7)
    assert figures["balanced_accuracy"] == pytest.approx(0.625)


def test_balanced_accuracy_of_the_majority_class_is_one_half_and_undecoded_is_wrong():
    assert binary_metrics([0] * 9 + [1], [0] * 10)["balanced_accuracy"] == pytest.approx(0.5)
    # one class only: the recall of that class; an undecoded answer counts as a miss
    assert binary_metrics([1, 1, 1, 1], [1, 1, 0, None])["balanced_accuracy"] == pytest.approx(0.5)
    assert math.isnan(binary_metrics([], [])["balanced_accuracy"])


def _record(index: int, episode: int, task: str, label: int, prediction: int | None, **fields) -> EvalRecord:
    return EvalRecord(f"{episode}/{index}/{task}/0", episode, task, "noon", label, prediction, **fields)


def test_old_records_load_without_strata_and_new_ones_round_trip():
    old_row = {"sample_id": "0/1/los/0", "episode_id": 0, "task": "los", "weather": "noon", "label": 1,
               "prediction": 1}  # fmt: skip
    (record,) = records_from_dicts([old_row])
    assert record.stratum is None and record.scene_family is None and record.score is None
    new = _record(0, 0, "blockage", 1, 0, stratum="helper_only", scene_family="hidden_crossing")
    assert records_from_dicts(records_to_dicts([new])) == [new]


def test_strata_columns_appear_only_when_records_carry_them():
    records = [_record(i, i % 2, task, 1, 1) for i in range(4) for task in TASKS]
    report = evaluate_records(records, num_resamples=5)
    assert "by_stratum" not in report and "by_scene_family" not in report
    fields = {
        r.sample_id: {"stratum": "helper_only" if r.episode_id else "ego_visible", "scene_family": "control"}
        for r in records
    }
    # one blockage answer of the helper-only stratum made wrong: only that cell drops
    filled = with_sample_fields(records, fields)
    filled[-1] = dataclasses.replace(filled[-1], prediction=0)
    assert filled[-1].stratum == "helper_only" and filled[-1].task == "blockage"
    report = evaluate_records(filled, num_resamples=5)
    assert set(report["by_stratum"]) == {"ego_visible", "helper_only"}
    assert report["by_stratum"]["helper_only"]["blockage"]["accuracy"] == pytest.approx(0.5)
    assert report["by_stratum"]["ego_visible"]["blockage"]["accuracy"] == 1.0
    assert set(report["by_scene_family"]) == {"control"}


def _paired_systems() -> tuple[list[EvalRecord], list[EvalRecord]]:
    """4 episodes x 10 blockage questions; A is right everywhere, B wrong on exactly 3 questions of episode 2."""
    a = [_record(i, episode, "blockage", i % 2, i % 2) for episode in range(4) for i in range(10)]
    wrong = {f"2/{i}/blockage/0" for i in range(3)}
    b = [dataclasses.replace(r, prediction=1 - r.label) if r.sample_id in wrong else r for r in a]
    return a, b


def test_paired_bootstrap_counts_the_known_disagreements_and_brackets_the_difference():
    a, b = _paired_systems()
    result = paired_bootstrap(a, list(reversed(b)), num_resamples=300, seed=1)  # order must not matter
    blockage = result["blockage"]
    assert (blockage["questions"], blockage["disagreements"]) == (40, 3)
    assert (blockage["only_a_right"], blockage["only_b_right"]) == (3, 0)
    assert blockage["accuracy"]["difference"] == pytest.approx(3 / 40)
    low, high = blockage["accuracy"]["interval"]
    # the difference lives in episode 2 only: a draw without it gives 0, a draw of it four times 3 / 10
    assert 0.0 <= low <= 3 / 40 <= high <= 0.3 + 1e-12
    assert blockage["accuracy"]["mean"] == pytest.approx(3 / 40, abs=0.02)
    assert result["num_episodes"] == 4 and result["bootstrap"]["distinct_draws"] == distinct_draws(4) == 35
    # a system against itself: every draw gives exactly zero
    same = paired_bootstrap(a, a, num_resamples=50)
    assert same["blockage"]["accuracy"]["interval"] == [0.0, 0.0] and same["blockage"]["disagreements"] == 0
    # the macro-average is undefined with one task, so its difference is NaN, not a number
    assert math.isnan(result["overall"]["macro_accuracy"]["difference"])


def test_paired_bootstrap_refuses_different_questions():
    a, b = _paired_systems()
    with pytest.raises(ValueError, match="same questions"):
        paired_bootstrap(a, b[:-1])
    with pytest.raises(ValueError, match="differs between the systems"):
        paired_bootstrap(a, [dataclasses.replace(b[0], label=1 - b[0].label), *b[1:]])
    with pytest.raises(ValueError, match="twice"):
        paired_bootstrap(a + a[:1], b)
