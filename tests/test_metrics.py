"""Metrics on cases computed by hand."""

from __future__ import annotations

import math

import pytest

from bev_connector.eval.metrics import (
    EvalRecord,
    binary_metrics,
    bootstrap_intervals,
    breakdown,
    evaluate_records,
    macro_accuracy,
    metrics_by_task,
    records_from_dicts,
    records_to_dicts,
    roc_auc,
    roc_curve,
)


def test_binary_metrics_hand_computed():
    # TP = 2 (0, 2), FN = 1 (1), FP = 1 (3), TN = 1 (4).
    figures = binary_metrics([1, 1, 1, 0, 0], [1, 0, 1, 1, 0])
    assert figures["accuracy"] == pytest.approx(3 / 5)
    assert figures["precision"] == pytest.approx(2 / 3)
    assert figures["recall"] == pytest.approx(2 / 3)
    assert figures["f1"] == pytest.approx(2 / 3)
    # class 0: TP = 1, FP = 1 (sample 1), FN = 1 (sample 3) -> F1 = 2 / 4.
    assert figures["macro_f1"] == pytest.approx((2 / 3 + 1 / 2) / 2)
    assert (figures["support"], figures["positives"], figures["undecoded"]) == (5, 3, 0)


def test_precision_and_recall_differ_when_errors_are_one_sided():
    # TP = 1, FP = 3, FN = 0: precision 1/4, recall 1, F1 = 2 / (2 + 3) = 0.4.
    figures = binary_metrics([1, 0, 0, 0], [1, 1, 1, 1])
    assert figures["precision"] == pytest.approx(0.25)
    assert figures["recall"] == pytest.approx(1.0)
    assert figures["f1"] == pytest.approx(0.4)
    # class 0 is never predicted: its F1 is 0, so macro-F1 = 0.2.
    assert figures["macro_f1"] == pytest.approx(0.2)


def test_undecoded_answers_count_as_wrong_but_never_as_false_positives():
    figures = binary_metrics([1, 0, 0], [None, None, 0])
    assert figures["accuracy"] == pytest.approx(1 / 3)
    assert figures["undecoded"] == 2
    # class 1: TP 0, FP 0, FN 1 -> precision undefined (0/0), recall 0, F1 0.
    assert math.isnan(figures["precision"])
    assert (figures["recall"], figures["f1"]) == (0.0, 0.0)
    # class 0: TP 1, FP 0, FN 1 (the None on a true 0) -> F1 = 2/3.
    assert figures["macro_f1"] == pytest.approx((0 + 2 / 3) / 2)


def test_undefined_figures_are_nan_not_zero():
    # no positive truth and none predicted: precision, recall and F1 of class 1 are undefined;
    # macro-F1 is then the F1 of class 0 alone (TP 3, FP 0, FN 0 -> 1.0).
    figures = binary_metrics([0, 0, 0], [0, 0, 0])
    assert all(math.isnan(figures[name]) for name in ("precision", "recall", "f1"))
    assert figures["macro_f1"] == pytest.approx(1.0)
    assert figures["accuracy"] == pytest.approx(1.0)


def test_empty_input_is_nan_and_bad_input_is_refused():
    assert math.isnan(binary_metrics([], [])["accuracy"])
    with pytest.raises(ValueError, match="labels"):
        binary_metrics([0, 2], [0, 1])
    with pytest.raises(ValueError, match="predictions"):
        binary_metrics([0, 1], [0])
    with pytest.raises(ValueError, match="predictions"):
        binary_metrics([0, 1], [0, 3])


def _record(index: int, episode: int, task: str, label: int, prediction: int | None, weather: str = "noon"):
    return EvalRecord(f"{episode}/{index}/{task}/0", episode, task, weather, label, prediction)


def test_roc_auc_hand_computed_with_ties():
    # positives 0.9, 0.4; negatives 0.4, 0.1, 0.8: pairs (0.9 > all three) + (0.4 > 0.1, tie with 0.4) -> 4.5 / 6
    assert roc_auc([1, 1, 0, 0, 0], [0.9, 0.4, 0.4, 0.1, 0.8]) == pytest.approx(4.5 / 6)
    assert roc_auc([0, 1], [0.0, 1.0]) == 1.0 and roc_auc([0, 1], [1.0, 0.0]) == 0.0
    assert roc_auc([1, 0, 1, 0], [3.0, 3.0, 3.0, 3.0]) == 0.5
    assert math.isnan(roc_auc([1, 1], [0.2, 0.3]))
    with pytest.raises(ValueError, match="one value per label"):
        roc_auc([0, 1], [0.5])
    with pytest.raises(ValueError, match="finite"):
        roc_auc([0, 1], [0.5, float("nan")])


def test_task_auc_comes_from_the_records_scores():
    # blockage: positives score 2.0, 0.5; negatives 1.0, -1.0, 0.5 -> (2 > all 3) + (0.5 > -1, tie 0.5) = 4.5 / 6.
    # The verdicts (score > 0) are all 1: accuracy 2/5 at the prior's side, while the ranking is 0.75.
    scores = [2.0, 0.5, 1.0, -1.0, 0.5]
    labels = [1, 1, 0, 0, 0]
    records = [
        EvalRecord(f"0/{i}/blockage/0", 0, "blockage", "noon", label, 1, score)
        for i, (label, score) in enumerate(zip(labels, scores, strict=True))
    ]
    figures = metrics_by_task(records)["blockage"]
    assert figures["auc"] == pytest.approx(4.5 / 6) and figures["accuracy"] == pytest.approx(0.4)
    # one record without a score (e.g. the majority reference, free generation): no AUC for that task
    unscored = [*records[:-1], EvalRecord("0/9/blockage/0", 0, "blockage", "noon", 0, 1)]
    assert math.isnan(metrics_by_task(unscored)["blockage"]["auc"])
    with pytest.raises(ValueError, match="score must be finite"):
        metrics_by_task([EvalRecord("0/0/los/0", 0, "los", "noon", 1, 1, float("inf"))])


def test_auc_has_a_bootstrap_interval_and_survives_the_round_trip():
    records = [
        EvalRecord(f"{i % 4}/{i}/los/0", i % 4, "los", "noon", i % 2, i % 2, (i % 2) - 0.5 + 0.1 * (i % 3))
        for i in range(24)
    ]
    report = evaluate_records(records, num_resamples=30, seed=0)
    assert report["metrics"]["los"]["auc"] == 1.0  # every positive above every negative
    assert report["intervals"]["los"]["auc"] == [1.0, 1.0]
    assert records_from_dicts(records_to_dicts(records)) == records
    # rows written before records had scores read back without one
    old_rows = [{k: v for k, v in row.items() if k != "score"} for row in records_to_dicts(records)]
    assert all(record.score is None for record in records_from_dicts(old_rows))


def test_macro_accuracy_is_the_unweighted_mean_of_the_three_tasks():
    records = [
        # los: 2 samples, 1 right -> 0.5
        _record(0, 0, "los", 1, 1),
        _record(1, 0, "los", 0, 1),
        # availability: 1 sample, right -> 1.0
        _record(2, 0, "availability", 1, 1),
        # blockage: 4 samples, 1 right -> 0.25
        _record(3, 0, "blockage", 1, 0),
        _record(4, 0, "blockage", 0, 1),
        _record(5, 0, "blockage", 0, None),
        _record(6, 0, "blockage", 1, 1),
    ]
    figures = metrics_by_task(records)
    assert figures["los"]["accuracy"] == pytest.approx(0.5)
    assert figures["availability"]["accuracy"] == pytest.approx(1.0)
    assert figures["blockage"]["accuracy"] == pytest.approx(0.25)
    # unweighted: (0.5 + 1 + 0.25) / 3, not the pooled 4/7.
    assert figures["overall"]["macro_accuracy"] == pytest.approx(1.75 / 3)
    assert math.isnan(macro_accuracy({"los": figures["los"]}))


def test_unknown_task_is_refused():
    with pytest.raises(ValueError, match="task"):
        metrics_by_task([_record(0, 0, "weather", 1, 1)])


def test_breakdown_by_weather():
    records = [
        _record(0, 0, "los", 1, 1, "noon"),
        _record(1, 1, "los", 1, 0, "rain"),
        _record(2, 1, "los", 0, 0, "rain"),
    ]
    groups = breakdown(records, key=lambda record: record.weather)
    assert sorted(groups) == ["noon", "rain"]
    assert groups["noon"]["los"]["accuracy"] == pytest.approx(1.0)
    assert groups["rain"]["los"]["accuracy"] == pytest.approx(0.5)


def _correlated_records(num_episodes: int = 10, per_episode: int = 20) -> list[EvalRecord]:
    """Every task in every episode; even episodes are answered right, odd episodes wrong."""
    records = []
    for episode in range(num_episodes):
        for index in range(per_episode):
            task = ("los", "availability", "blockage")[index % 3]
            label = index % 2
            prediction = label if episode % 2 == 0 else 1 - label
            records.append(_record(index, episode, task, label, prediction))
    return records


def test_bootstrap_is_degenerate_when_every_answer_is_right():
    records = [_record(i, i % 4, ("los", "availability", "blockage")[i % 3], i % 2, i % 2) for i in range(24)]
    intervals = bootstrap_intervals(records, num_resamples=50, seed=0)
    assert intervals["overall"]["macro_accuracy"] == (1.0, 1.0)
    assert intervals["los"]["accuracy"] == (1.0, 1.0)


def test_episode_bootstrap_is_wider_than_sample_bootstrap_for_correlated_answers():
    records = _correlated_records()
    point = metrics_by_task(records)["overall"]["macro_accuracy"]
    assert point == pytest.approx(0.5)
    by_episode = bootstrap_intervals(records, num_resamples=300, seed=1, unit="episode")["overall"][
        "macro_accuracy"
    ]
    by_sample = bootstrap_intervals(records, num_resamples=300, seed=1, unit="sample")["overall"][
        "macro_accuracy"
    ]
    assert by_episode[0] <= point <= by_episode[1]
    assert by_sample[0] <= point <= by_sample[1]
    # 10 episodes of all-right / all-wrong: the episode interval's half-width is about 1.96 * 0.5 / sqrt(10) = 0.31;
    # 200 independent-looking samples would give about 1.96 * 0.5 / sqrt(200) = 0.07.
    assert by_episode[1] - by_episode[0] > 0.4
    assert by_sample[1] - by_sample[0] < 0.2


def test_bootstrap_repeats_with_its_seed_and_checks_arguments():
    records = _correlated_records(6, 9)
    assert bootstrap_intervals(records, 40, seed=3) == bootstrap_intervals(records, 40, seed=3)
    assert bootstrap_intervals(records, 40, seed=3) != bootstrap_intervals(records, 40, seed=4)
    with pytest.raises(ValueError, match="unit"):
        bootstrap_intervals(records, unit="frame")
    with pytest.raises(ValueError, match="confidence"):
        bootstrap_intervals(records, confidence=1.5)


def test_evaluate_records_report_and_round_trip():
    records = _correlated_records(4, 6)
    report = evaluate_records(records, num_resamples=20, seed=0)
    assert report["num_samples"] == 24 and report["num_episodes"] == 4
    assert report["bootstrap"]["unit"] == "episode"
    assert set(report["by_weather"]) == {"noon"}
    low, high = report["intervals"]["overall"]["macro_accuracy"]
    assert low <= report["metrics"]["overall"]["macro_accuracy"] <= high
    assert records_from_dicts(records_to_dicts(records)) == records


def test_the_roc_curve_encloses_the_auc_moves_ties_together_and_is_thinned_at_its_ends():
    import numpy as np

    rng = np.random.default_rng(0)
    labels = rng.integers(0, 2, 400)
    scores = np.round(rng.normal(labels * 1.0), 1)  # rounded: many ties
    curve = roc_curve(labels, scores, max_points=10**6)
    assert curve["fpr"][0] == curve["tpr"][0] == 0.0 and curve["fpr"][-1] == curve["tpr"][-1] == 1.0
    assert np.all(np.diff(curve["fpr"]) >= 0) and np.all(np.diff(curve["tpr"]) >= 0)
    assert len(curve["fpr"]) == len(np.unique(scores)) + 1  # one point per distinct score, plus the origin
    assert np.trapezoid(curve["tpr"], curve["fpr"]) == pytest.approx(roc_auc(labels, scores))
    thin = roc_curve(labels, scores, max_points=5)
    assert len(thin["fpr"]) == 5 and thin["fpr"][0] == 0.0 and thin["tpr"][-1] == 1.0
    assert roc_curve([0, 1, 1], [0.2, 0.9, 0.5]) == {"fpr": [0.0, 0.0, 0.0, 1.0], "tpr": [0.0, 0.5, 1.0, 1.0]}
    with pytest.raises(ValueError, match="both classes"):
        roc_curve([1, 1], [0.1, 0.2])
    with pytest.raises(ValueError, match="finite values"):
        roc_curve([0, 1], [0.1, float("nan")])
