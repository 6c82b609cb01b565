"""The paper's classification metrics, their bootstrap confidence intervals and a per-weather breakdown.

All three tasks are binary (label 1 = LoS / available / will be blocked). A prediction is `0`, `1` or `None`
(the answer could not be decoded). `None` always counts as wrong: it lowers accuracy, and for the F1 of class
`c` it is a false negative when the truth is `c` and never a false positive (the model did not claim `c`). A
figure whose denominator is zero (e.g. the precision of a class never predicted) is NaN, shown as `-`.

Which figure the paper reports per task (Table I; docs/design.md):

- LoS/NLoS: accuracy and macro-F1 (mean of the F1 of class 1 and of class 0);
- availability: accuracy and F1 of the positive class ("available");
- blockage: accuracy, precision and recall of the positive class ("will be blocked");
- the overall figure: the macro-average of the three accuracies.

Beyond the paper, each task also gets its balanced accuracy (the mean of the recalls of the classes that
occur, so staying at the majority class scores 0.5 however unbalanced the task) and the ROC AUC of the
records' scores (`EvalRecord.score`: the verdict margin `log p(Yes) - log p(No)` of likelihood decoding, a
head's logit margin), which needs no threshold: on a task as unbalanced as blockage it tells a model that
ranks the samples right but answers on the wrong side of its threshold from one that does not tell the classes
apart. It is NaN for records without scores (free generation, the majority class).

Confidence intervals come from a percentile bootstrap that resamples **whole episodes** with replacement (a
cluster bootstrap): the samples of one episode share a town, its traffic and consecutive frames, so they are
strongly correlated, and resampling single samples would give intervals that are too narrow. The same episode
draw is used for every task, so the interval of the macro-average keeps the correlation between tasks.

Two systems answered on the same questions are compared by a **paired** episode bootstrap
(`paired_bootstrap`): one episode draw per replicate, the difference metric(A) - metric(B) computed on it, so
the interval is that of the difference and not the overlap of two marginal intervals. With E test episodes a
bootstrap has only C(2E - 1, E) distinct draws (3 for E = 2), reported as `distinct_draws`: below a few
hundred, read an interval as a handful of episode scores, not as a confidence interval.

Records may carry the question's evidence stratum (`ego_visible`, `helper_only`, `nobody`) and scene family,
read from the dataset's samples when it stores them (`with_sample_fields`); `evaluate_records` then adds a
breakdown per stratum and per family beside the one per weather.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from ..tasks import TASKS

METRIC_NAMES = ("accuracy", "balanced_accuracy", "macro_f1", "f1", "precision", "recall")
# The figures Table I shows per task, in the paper's order.
PAPER_TASK_METRICS: dict[str, tuple[str, ...]] = {
    "los": ("accuracy", "macro_f1"),
    "availability": ("accuracy", "f1"),
    "blockage": ("accuracy", "precision", "recall"),
}


@dataclass(frozen=True)
class EvalRecord:
    """One answered test sample.

    Args:
        sample_id: `"{episode_id}/{frame_index}/{task}/{template}"`.
        episode_id: episode the sample comes from (the bootstrap's resampling unit).
        task: `los`, `availability` or `blockage`.
        weather: `noon`, `night` or `rain`.
        label: the truth, 0 or 1.
        prediction: the decoded answer, 0, 1 or `None` when it could not be decoded.
        score: how strongly the system answers 1 rather than 0 (e.g. `log p(Yes) - log p(No)`), or `None` when
            it gives no score; the task's ROC AUC is computed from it.
        stratum: who could see the object that decides the label (`ego_visible`, `helper_only`, `nobody`), from
            the samples' `stratum`; `None` when the dataset does not store it.
        scene_family: the scenario family of the question's episode/scene (samples' `family`), or `None`.
    """

    sample_id: str
    episode_id: int
    task: str
    weather: str
    label: int
    prediction: int | None
    score: float | None = None
    stratum: str | None = None
    scene_family: str | None = None


def _as_labels(values: Sequence[int], name: str) -> np.ndarray:
    array = np.asarray(values)
    if array.ndim != 1:
        raise ValueError(f"{name} must be a 1-D sequence of 0/1 labels, got shape {array.shape}")
    if array.size and not np.isin(array, (0, 1)).all():
        raise ValueError(f"{name} must hold only 0 and 1, got values {sorted(set(array.tolist()))}")
    return array.astype(np.int64)


def _as_predictions(values: Sequence[int | None], size: int) -> np.ndarray:
    """Predictions as int64 with -1 standing for an undecoded answer (`None`)."""
    if len(values) != size:
        raise ValueError(
            f"predictions must have one entry per label: {len(values)} predictions, {size} labels"
        )
    array = np.asarray([-1 if value is None else value for value in values], dtype=np.int64)
    if array.size and not np.isin(array, (-1, 0, 1)).all():
        raise ValueError(f"predictions must be 0, 1 or None, got values {sorted(set(array.tolist()))}")
    return array


def _ratio(numerator: float, denominator: float) -> float:
    # An undefined ratio (0/0) is NaN, not 0: e.g. the precision of a class that was never predicted says
    # nothing about the model, and reporting it as 0 would look like a measured failure.
    return float(numerator) / float(denominator) if denominator else math.nan


def _class_f1(labels: np.ndarray, predictions: np.ndarray, positive: int) -> tuple[float, float, float]:
    """Precision, recall and F1 of class `positive` (NaN where undefined, see `binary_metrics`)."""
    true_positive = float(np.sum((predictions == positive) & (labels == positive)))
    false_positive = float(np.sum((predictions == positive) & (labels != positive)))
    false_negative = float(np.sum((predictions != positive) & (labels == positive)))
    precision = _ratio(true_positive, true_positive + false_positive)
    recall = _ratio(true_positive, true_positive + false_negative)
    f1 = _ratio(2 * true_positive, 2 * true_positive + false_positive + false_negative)
    return precision, recall, f1


def binary_metrics(labels: Sequence[int], predictions: Sequence[int | None]) -> dict[str, float]:
    """Accuracy, macro-F1, and precision / recall / F1 of the positive class (label 1).

    Args:
        labels: `[N]` truths in {0, 1}.
        predictions: `[N]` predictions in {0, 1, None}; `None` is always wrong (see the module docstring).

    Returns:
        `accuracy`, `balanced_accuracy`, `macro_f1`, `f1`, `precision`, `recall` as fractions in [0, 1], plus
        `support` (N),
        `positives` (truths equal to 1) and `undecoded` (predictions equal to None). Undefined figures are NaN:
        everything for an empty input; precision when the class was never predicted; recall when it never
        occurs; F1 when it neither occurs nor was predicted. A class that occurs but is never predicted has
        F1 0. `macro_f1` averages the F1 of the classes that occur or were predicted (scikit-learn's labels);
        `balanced_accuracy` averages the recalls of the classes that occur (scikit-learn's definition).
    """
    truth = _as_labels(labels, "labels")
    return _binary_metrics_arrays(truth, _as_predictions(predictions, truth.size))


def roc_auc(labels: Sequence[int], scores: Sequence[float]) -> float:
    """Area under the ROC curve of `scores` for the positive class (label 1): the probability that a random
    positive scores above a random negative, ties counting one half (the Mann-Whitney U statistic).

    It tells a model that ranks the samples right but sits on the wrong side of its threshold (high AUC, low
    accuracy) from one that does not tell the classes apart at all (AUC near 0.5).

    Args:
        labels: `[N]` truths in {0, 1}.
        scores: `[N]` finite scores, higher meaning "more likely 1" (e.g. `log p(Yes) - log p(No)`).

    Returns:
        The AUC in [0, 1]; NaN when either class is missing.
    """
    truth = _as_labels(labels, "labels")
    values = np.asarray(scores, dtype=np.float64).reshape(-1)
    if values.shape != truth.shape:
        raise ValueError(f"scores must have one value per label ({truth.size}), got shape {values.shape}")
    if not np.isfinite(values).all():
        raise ValueError("scores must be finite")
    positives = int(truth.sum())
    negatives = truth.size - positives
    if positives == 0 or negatives == 0:
        return math.nan
    _, inverse, counts = np.unique(values, return_inverse=True, return_counts=True)
    mean_rank = np.cumsum(counts) - (counts - 1) / 2.0  # 1-based rank of each distinct value, ties averaged
    rank_sum = float(mean_rank[inverse][truth == 1].sum())
    return (rank_sum - positives * (positives + 1) / 2.0) / (positives * negatives)


def roc_curve(labels: Sequence[int], scores: Sequence[float], max_points: int = 101) -> dict[str, list[float]]:
    """The ROC curve of `scores`: false- and true-positive rates as the threshold falls from above the highest
    score to below the lowest, one point per distinct score (ties move together), thinned to at most
    `max_points` points (the two ends always kept) so a results file stays small.

    Args:
        labels: `[N]` truths in {0, 1}, both classes present.
        scores: `[N]` finite scores, higher meaning "more likely 1".
        max_points: most points returned (>= 2).

    Returns:
        `{"fpr": [P], "tpr": [P]}`, both from 0 to 1, non-decreasing.
    """
    truth = _as_labels(labels, "labels")
    values = np.asarray(scores, dtype=np.float64).reshape(-1)
    if values.shape != truth.shape or not np.isfinite(values).all():
        raise ValueError(f"scores must be {truth.size} finite values, one per label, got shape {values.shape}")
    if max_points < 2:
        raise ValueError(f"max_points must be >= 2, got {max_points}")
    positives, negatives = int(truth.sum()), int(truth.size - truth.sum())
    if positives == 0 or negatives == 0:
        raise ValueError("a ROC curve needs both classes among the labels")
    order = np.argsort(-values, kind="stable")
    sorted_values, sorted_truth = values[order], truth[order]
    last_of_tie = np.r_[np.flatnonzero(np.diff(sorted_values)), sorted_values.size - 1]
    tpr = np.r_[0.0, np.cumsum(sorted_truth)[last_of_tie] / positives]
    fpr = np.r_[0.0, np.cumsum(1 - sorted_truth)[last_of_tie] / negatives]
    if fpr.size > max_points:
        keep = np.unique(np.round(np.linspace(0, fpr.size - 1, max_points)).astype(int))
        fpr, tpr = fpr[keep], tpr[keep]
    return {"fpr": [float(v) for v in fpr], "tpr": [float(v) for v in tpr]}


def _binary_metrics_arrays(truth: np.ndarray, predicted: np.ndarray) -> dict[str, float]:
    """`binary_metrics` on validated int64 arrays, -1 standing for `None`."""
    if truth.size == 0:
        nan = math.nan
        return dict(
            accuracy=nan, balanced_accuracy=nan, macro_f1=nan, f1=nan, precision=nan, recall=nan, support=0,
            positives=0, undecoded=0,
        )  # fmt: skip
    precision, recall, f1 = _class_f1(truth, predicted, positive=1)
    _, recall_negative, f1_negative = _class_f1(truth, predicted, positive=0)
    defined = [value for value in (f1, f1_negative) if not math.isnan(value)]
    recalls = [value for value in (recall, recall_negative) if not math.isnan(value)]
    return dict(
        accuracy=float(np.mean(predicted == truth)),
        balanced_accuracy=float(np.mean(recalls)),
        macro_f1=float(np.mean(defined)) if defined else math.nan,
        f1=f1,
        precision=precision,
        recall=recall,
        support=int(truth.size),
        positives=int(truth.sum()),
        undecoded=int(np.sum(predicted == -1)),
    )


def _record_arrays(
    records: Sequence[EvalRecord],
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """`(task index [N], labels [N], predictions [N] with -1 for None, scores [N] with NaN for None)`, validated."""
    for record in records:
        if record.task not in TASKS:
            raise ValueError(
                f"EvalRecord.task must be one of {TASKS}, got {record.task!r} ({record.sample_id})"
            )
    tasks = np.asarray([TASKS.index(record.task) for record in records], dtype=np.int64)
    labels = _as_labels([record.label for record in records], "EvalRecord.label")
    predictions = _as_predictions([record.prediction for record in records], labels.size)
    scores = np.asarray([math.nan if r.score is None else float(r.score) for r in records], dtype=np.float64)
    if np.isinf(scores).any():
        bad = next(r for r in records if r.score is not None and math.isinf(r.score))
        raise ValueError(f"EvalRecord.score must be finite or None, got {bad.score} ({bad.sample_id})")
    return tasks, labels, predictions, scores


def _task_auc(labels: np.ndarray, scores: np.ndarray) -> float:
    """ROC AUC of one task's records; NaN unless every record has a score."""
    if np.isnan(scores).any():
        return math.nan
    return roc_auc(labels, scores)


def _metrics_from_arrays(
    tasks: np.ndarray, labels: np.ndarray, predictions: np.ndarray, scores: np.ndarray
) -> dict:
    result: dict[str, dict[str, float]] = {}
    for task_index, task in enumerate(TASKS):
        mask = tasks == task_index
        if mask.any():
            result[task] = _binary_metrics_arrays(labels[mask], predictions[mask])
            result[task]["auc"] = _task_auc(labels[mask], scores[mask])
    result["overall"] = {"macro_accuracy": macro_accuracy(result), "support": int(labels.size)}
    return result


def metrics_by_task(records: Sequence[EvalRecord]) -> dict[str, dict[str, float]]:
    """`binary_metrics` per task present in `records` (with the task's `auc` of the records' scores, NaN without
    them), plus `macro_accuracy` under the key `"overall"`.

    `overall["macro_accuracy"]` is the unweighted mean of the task accuracies (the paper's "macro-average"); it is
    NaN unless all three tasks are present, so a missing task cannot pass unnoticed.
    """
    return _metrics_from_arrays(*_record_arrays(records))


def macro_accuracy(per_task: Mapping[str, Mapping[str, float]]) -> float:
    """Unweighted mean of the accuracies of the three tasks; NaN when a task is missing or empty."""
    values = [per_task[task]["accuracy"] for task in TASKS if task in per_task]
    if len(values) != len(TASKS) or any(math.isnan(value) for value in values):
        return math.nan
    return float(np.mean(values))


def _check_bootstrap_arguments(num_resamples: int, confidence: float, unit: str) -> None:
    if unit not in ("episode", "sample"):
        raise ValueError(f"bootstrap unit must be 'episode' or 'sample', got {unit!r}")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence!r}")
    if num_resamples <= 0:
        raise ValueError(f"num_resamples must be a positive integer, got {num_resamples!r}")


def _resampling_groups(records: Sequence[EvalRecord], unit: str) -> list[np.ndarray]:
    """Indices of the records of each resampling unit: one array per episode, or one per record."""
    if unit == "episode":
        episodes = np.asarray([int(record.episode_id) for record in records], dtype=np.int64)
        return [np.flatnonzero(episodes == episode) for episode in np.unique(episodes)]
    return [np.asarray([index]) for index in range(len(records))]


def distinct_draws(num_units: int) -> int:
    """How many different multisets a bootstrap of `num_units` units can draw: C(2n - 1, n) (3 for n = 2)."""
    return math.comb(2 * num_units - 1, num_units) if num_units > 0 else 0


def _bootstrap_settings(
    unit: str, num_resamples: int, confidence: float, seed: int, num_units: int
) -> dict[str, Any]:
    return {
        "unit": unit,
        "num_resamples": num_resamples,
        "confidence": confidence,
        "seed": seed,
        "distinct_draws": distinct_draws(num_units),
    }


def bootstrap_intervals(
    records: Sequence[EvalRecord],
    num_resamples: int = 1000,
    confidence: float = 0.95,
    seed: int = 0,
    unit: str = "episode",
) -> dict[str, dict[str, tuple[float, float]]]:
    """Percentile-bootstrap confidence intervals of every figure `metrics_by_task` returns.

    Args:
        records: the answered test samples.
        num_resamples: bootstrap replicates.
        confidence: two-sided level of the interval, e.g. 0.95.
        seed: seed of the resampling (`numpy.random.default_rng`), so intervals repeat exactly.
        unit: `"episode"` resamples whole episodes (the default, honest when samples of an episode correlate);
            `"sample"` resamples single samples.

    Returns:
        `{task or "overall": {metric: (low, high)}}` for the same keys as `metrics_by_task`, `support` excluded.
        Replicates where a figure is undefined (NaN, e.g. a task absent from the drawn episodes) are dropped.
    """
    _check_bootstrap_arguments(num_resamples, confidence, unit)
    tasks, labels, predictions, scores = _record_arrays(records)
    groups = _resampling_groups(records, unit)
    if not groups:
        return {}
    rng = np.random.default_rng(seed)
    replicates: dict[str, dict[str, list[float]]] = {}
    for _ in range(num_resamples):
        drawn = rng.integers(0, len(groups), size=len(groups))
        index = np.concatenate([groups[group] for group in drawn])
        drawn_figures = _metrics_from_arrays(tasks[index], labels[index], predictions[index], scores[index])
        for key, figures in drawn_figures.items():
            for metric, value in figures.items():
                if metric in ("support", "positives", "undecoded"):
                    continue
                replicates.setdefault(key, {}).setdefault(metric, []).append(float(value))
    tail = (1.0 - confidence) / 2.0 * 100.0
    intervals: dict[str, dict[str, tuple[float, float]]] = {}
    for key, figures in replicates.items():
        for metric, values in figures.items():
            finite = np.asarray([value for value in values if not math.isnan(value)])
            if finite.size == 0:
                bounds = (math.nan, math.nan)
            else:
                bounds = (float(np.percentile(finite, tail)), float(np.percentile(finite, 100.0 - tail)))
            intervals.setdefault(key, {})[metric] = bounds
    return intervals


def breakdown(
    records: Sequence[EvalRecord], key: Callable[[EvalRecord], str | None]
) -> dict[str, dict[str, dict[str, float]]]:
    """`metrics_by_task` of each group of records sharing `key(record)` (e.g. the weather or the stratum).

    Records whose key is `None` (e.g. no stratum stored) form no group.
    """
    groups: dict[str, list[EvalRecord]] = {}
    for record in records:
        name = key(record)
        if name is not None:
            groups.setdefault(str(name), []).append(record)
    return {name: metrics_by_task(group) for name, group in sorted(groups.items())}


def evaluate_records(
    records: Sequence[EvalRecord],
    num_resamples: int = 1000,
    confidence: float = 0.95,
    seed: int = 0,
    unit: str = "episode",
) -> dict:
    """Everything reported about one system's answers, as a JSON-ready dict.

    Returns:
        `{"metrics": metrics_by_task, "intervals": bootstrap_intervals (as [low, high] lists),
        "by_weather": breakdown by weather, "bootstrap": {unit, num_resamples, confidence, seed, distinct_draws},
        "num_samples": N, "num_episodes": E}`, plus `"by_stratum"` when any record carries a stratum and
        `"by_scene_family"` when any carries a scene family.
    """
    intervals = bootstrap_intervals(records, num_resamples, confidence, seed, unit)
    num_units = len({r.episode_id for r in records}) if unit == "episode" else len(records)
    report = {
        "metrics": metrics_by_task(records),
        "intervals": {
            key: {metric: list(bounds) for metric, bounds in figures.items()}
            for key, figures in intervals.items()
        },
        "by_weather": breakdown(records, key=lambda record: record.weather),
        "bootstrap": _bootstrap_settings(unit, num_resamples, confidence, seed, num_units),
        "num_samples": len(records),
        "num_episodes": len({record.episode_id for record in records}),
    }
    if any(record.stratum is not None for record in records):
        report["by_stratum"] = breakdown(records, key=lambda record: record.stratum)
        # the helper-only column is the benchmark's answer: its figures get their own episode-bootstrap intervals
        report["by_stratum_intervals"] = {
            stratum: {
                key: {metric: list(bounds) for metric, bounds in figures.items()}
                for key, figures in bootstrap_intervals(
                    [r for r in records if r.stratum == stratum], num_resamples, confidence, seed, unit
                ).items()
            }
            for stratum in report["by_stratum"]
        }
    if any(record.scene_family is not None for record in records):
        report["by_scene_family"] = breakdown(records, key=lambda record: record.scene_family)
    return report


PAIRED_METRICS = ("accuracy", "balanced_accuracy")


def _paired_order(records_a: Sequence[EvalRecord], records_b: Sequence[EvalRecord]) -> list[EvalRecord]:
    """`records_b` reordered to follow `records_a` question by question; a `ValueError` unless both answer
    exactly the same questions (same sample ids, each once, with the same episode, task and label)."""
    for name, records in (("A", records_a), ("B", records_b)):
        ids = [record.sample_id for record in records]
        if len(set(ids)) != len(ids):
            duplicated = sorted({i for i in ids if ids.count(i) > 1})[:3]
            raise ValueError(f"system {name} answers some questions twice (e.g. {duplicated})")
    by_id = {record.sample_id: record for record in records_b}
    only_a = sorted({r.sample_id for r in records_a} - set(by_id))
    only_b = sorted(set(by_id) - {r.sample_id for r in records_a})
    if only_a or only_b:
        raise ValueError(
            "a paired comparison needs the same questions for both systems: "
            f"{len(only_a)} only in A (e.g. {only_a[:3]}), {len(only_b)} only in B (e.g. {only_b[:3]})"
        )
    ordered = [by_id[record.sample_id] for record in records_a]
    for a, b in zip(records_a, ordered, strict=True):
        if (a.episode_id, a.task, a.label) != (b.episode_id, b.task, b.label):
            raise ValueError(
                f"question {a.sample_id} differs between the systems: (episode, task, label) "
                f"{(a.episode_id, a.task, a.label)} in A, {(b.episode_id, b.task, b.label)} in B"
            )
    return ordered


def _paired_figures(
    tasks: np.ndarray, labels: np.ndarray, predictions: np.ndarray, metrics: Sequence[str]
) -> dict[str, dict[str, float]]:
    """`{task: {metric: value}}` and `{"overall": {"macro_accuracy": value}}` of one system on one draw."""
    figures = _metrics_from_arrays(tasks, labels, predictions, np.full(labels.shape, math.nan))
    result = {
        task: {metric: figures[task][metric] for metric in metrics} for task in TASKS if task in figures
    }
    result["overall"] = {"macro_accuracy": figures["overall"]["macro_accuracy"]}
    return result


def paired_bootstrap(
    records_a: Sequence[EvalRecord],
    records_b: Sequence[EvalRecord],
    num_resamples: int = 1000,
    confidence: float = 0.95,
    seed: int = 0,
    unit: str = "episode",
    metrics: Sequence[str] = PAIRED_METRICS,
) -> dict:
    """Paired bootstrap of the difference metric(A) - metric(B) between two systems on the same questions.

    Each replicate draws the resampling units (whole episodes by default) once and computes both systems' figures
    on that same draw, so what the two share (the episodes' difficulty) cancels out of the difference.

    Args:
        records_a, records_b: the two systems' answers; they must be the same questions (`sample_id`, with the
            same episode, task and label), in any order, or a `ValueError` says which differ.
        num_resamples, confidence, seed, unit: as in `bootstrap_intervals`.
        metrics: per-task figures to compare (fractions); the overall macro-average accuracy is always compared.

    Returns:
        `{task or "overall": {metric: {"difference": observed A - B, "mean": mean over replicates,
        "interval": [low, high]}, "questions": N, "disagreements": questions where the two answers differ,
        "only_a_right": ..., "only_b_right": ...}, "bootstrap": {unit, num_resamples, confidence, seed,
        distinct_draws}, "num_episodes": E}`. Replicates where a figure is undefined are dropped (NaN when none is
        left). An undecoded answer (`None`) counts as wrong and as differing from any decoded one.
    """
    _check_bootstrap_arguments(num_resamples, confidence, unit)
    ordered_b = _paired_order(records_a, records_b)
    tasks, labels, predictions_a, _ = _record_arrays(records_a)
    _, _, predictions_b, _ = _record_arrays(ordered_b)
    observed_a = _paired_figures(tasks, labels, predictions_a, metrics)
    observed_b = _paired_figures(tasks, labels, predictions_b, metrics)
    groups = _resampling_groups(records_a, unit)
    rng = np.random.default_rng(seed)
    replicates: dict[str, dict[str, list[float]]] = {}
    for _ in range(num_resamples if groups else 0):
        drawn = rng.integers(0, len(groups), size=len(groups))
        index = np.concatenate([groups[group] for group in drawn])
        figures_a = _paired_figures(tasks[index], labels[index], predictions_a[index], metrics)
        figures_b = _paired_figures(tasks[index], labels[index], predictions_b[index], metrics)
        for key, values in figures_a.items():
            for metric, value in values.items():
                other = figures_b.get(key, {}).get(metric, math.nan)
                replicates.setdefault(key, {}).setdefault(metric, []).append(value - other)
    tail = (1.0 - confidence) / 2.0 * 100.0
    result: dict = {}
    for key, values in observed_a.items():
        mask = np.ones(labels.shape, dtype=bool) if key == "overall" else tasks == TASKS.index(key)
        right_a, right_b = predictions_a[mask] == labels[mask], predictions_b[mask] == labels[mask]
        entry: dict = {
            "questions": int(mask.sum()),
            "disagreements": int(np.sum(predictions_a[mask] != predictions_b[mask])),
            "only_a_right": int(np.sum(right_a & ~right_b)),
            "only_b_right": int(np.sum(right_b & ~right_a)),
        }
        for metric, value in values.items():
            drawn_values = np.asarray(replicates.get(key, {}).get(metric, []), dtype=np.float64)
            finite = drawn_values[~np.isnan(drawn_values)]
            entry[metric] = {
                "difference": float(value - observed_b[key][metric]),
                "mean": float(finite.mean()) if finite.size else math.nan,
                "interval": [float(np.percentile(finite, tail)), float(np.percentile(finite, 100.0 - tail))]
                if finite.size
                else [math.nan, math.nan],
            }
        result[key] = entry
    num_units = len(groups)
    result["bootstrap"] = _bootstrap_settings(unit, num_resamples, confidence, seed, num_units)
    result["num_episodes"] = len({record.episode_id for record in records_a})
    return result


def with_sample_fields(
    records: Iterable[EvalRecord], fields: Mapping[str, Mapping[str, str | None]]
) -> list[EvalRecord]:
    """Records with `stratum` and `scene_family` filled from `fields[sample_id]` (keys `stratum`,
    `scene_family`); a record whose question is not in `fields`, or a field that is absent, keeps its value."""
    import dataclasses

    filled = []
    for record in records:
        extra = fields.get(record.sample_id)
        if extra is None:
            filled.append(record)
            continue
        filled.append(
            dataclasses.replace(
                record,
                stratum=extra.get("stratum", record.stratum),
                scene_family=extra.get("scene_family", record.scene_family),
            )
        )
    return filled


def records_to_dicts(records: Iterable[EvalRecord]) -> list[dict]:
    """Records as plain dicts (for JSON)."""
    return [asdict(record) for record in records]


def records_from_dicts(rows: Iterable[Mapping]) -> list[EvalRecord]:
    """Inverse of `records_to_dicts` (rows written before records had a `score`, a `stratum` or a
    `scene_family` read them as `None`)."""
    return [
        EvalRecord(
            sample_id=str(row["sample_id"]),
            episode_id=int(row["episode_id"]),
            task=str(row["task"]),
            weather=str(row["weather"]),
            label=int(row["label"]),
            prediction=None if row["prediction"] is None else int(row["prediction"]),
            score=None if row.get("score") is None else float(row["score"]),
            stratum=None if row.get("stratum") is None else str(row["stratum"]),
            scene_family=None if row.get("scene_family") is None else str(row["scene_family"]),
        )
        for row in rows
    ]
