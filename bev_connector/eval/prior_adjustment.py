"""Prior-adjusted likelihood decoding: the LLM's verdict with the training split's label prior divided out.

A frozen LLM whose connector is trained with the plain LM loss learns `p(Yes | x)` under the training split's
label frequencies. For blockage about one question in ten is a "Yes", so a connector that does carry evidence
can still lose to the prior: its `log p(Yes) - log p(No)` rises on the positives (the task's AUC says so) but
rarely crosses zero. Balanced accuracy weighs both classes equally, and the decision that maximises it for a
calibrated posterior is not the threshold 0 but the prior's log-odds (Bayes' rule with equal class priors):

    answer Yes  iff  log p(Yes | x) - log p(No | x) > log(pi_yes / pi_no),

with `pi` the task's label frequency in the training split. Subtracting the prior's log-odds from the margin is
"logit adjustment" (Menon et al., "Long-tail learning via logit adjustment", ICLR 2021; docs/experiments.md).
It needs no validation labels and no test labels: the threshold is fixed by the training data before any
question is scored, so it is a decoding rule, not a tuned one. Where the LLM's margins are not calibrated it
can over- or under-shoot; the report shows it beside plain likelihood decoding, never in its place.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from pathlib import Path

from ..tasks import TASKS
from .metrics import EvalRecord

# the decoding's name in evaluations, results and reports (derived from the likelihood records, no LLM pass)
PRIOR_ADJUSTED = "prior_adjusted"


def label_priors(tasks: Sequence[str], labels: Sequence[int]) -> dict[str, float]:
    """`{task: pi_yes}` of the samples given, Laplace-smoothed (`(n_yes + 1) / (n + 2)`), so that a task with one
    class in the training data gets a finite threshold rather than an answer fixed for ever.

    Args:
        tasks: `[N]` task names of the (training) samples.
        labels: `[N]` their labels, 0 or 1.
    """
    if len(tasks) != len(labels):
        raise ValueError(f"tasks ({len(tasks)}) and labels ({len(labels)}) must have one entry per sample")
    priors = {}
    for task in TASKS:
        task_labels = [int(label) for t, label in zip(tasks, labels, strict=True) if t == task]
        if any(label not in (0, 1) for label in task_labels):
            raise ValueError(f"labels of task {task!r} must be 0 or 1, got {sorted(set(task_labels))}")
        if task_labels:
            priors[task] = (sum(task_labels) + 1) / (len(task_labels) + 2)
    return priors


def training_label_priors(
    dataset_dir: str | Path, split: str = "train", weathers: Sequence[str] | None = None
) -> dict[str, float]:
    """`label_priors` of a dataset's `split` (the split the connector was trained on), restricted to `weathers`
    when the run trained on some only (Fig. 4's noon-trained connectors)."""
    from .references import sample_rows

    rows = sample_rows(dataset_dir, split)
    keep = [i for i, weather in enumerate(rows["weather"]) if weathers is None or weather in weathers]
    if not keep:
        raise ValueError(f"no {split} samples of weathers {list(weathers or [])} in {dataset_dir}")
    return label_priors([rows["task"][i] for i in keep], [rows["label"][i] for i in keep])


def prior_threshold(prior_yes: float) -> float:
    """The margin `log p(Yes) - log p(No)` above which the prior-adjusted verdict is Yes: `log(pi / (1 - pi))`."""
    if not 0.0 < prior_yes < 1.0:
        raise ValueError(f"a label prior must lie strictly between 0 and 1, got {prior_yes}")
    return math.log(prior_yes / (1.0 - prior_yes))


def prior_adjusted_records(records: Sequence[EvalRecord], priors: Mapping[str, float]) -> list[EvalRecord]:
    """Likelihood-decoded records re-decided at their task's prior threshold (`prior_threshold`).

    The record's `score` (the margin) is kept as it is, so the AUC does not change; only `prediction` moves. A
    record without a score (free generation, an undecodable answer) keeps its prediction.

    Raises:
        ValueError: a scored record's task has no prior (it was absent from the training split).
    """
    thresholds = {task: prior_threshold(prior) for task, prior in priors.items()}
    adjusted = []
    for record in records:
        if record.score is None:
            adjusted.append(record)
            continue
        if record.task not in thresholds:
            raise ValueError(
                f"no training label prior for task {record.task!r} ({record.sample_id}); priors cover "
                f"{sorted(thresholds)}"
            )
        adjusted.append(dataclasses.replace(record, prediction=int(record.score > thresholds[record.task])))
    return adjusted


__all__ = ["PRIOR_ADJUSTED", "label_priors", "training_label_priors", "prior_threshold", "prior_adjusted_records"]
