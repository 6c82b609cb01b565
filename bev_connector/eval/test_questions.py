"""The test questions every system of an experiment is scored on, when the test split is too large for a CPU.

A preset's `test_questions` `{task: n}` keeps a seeded draw of `n` questions of each named task and every question of
the other tasks. The draw is uniform within a task, so per-task figures (and the macro average over tasks) estimate
the whole split's; the pooled question count is the subset's. It does not depend on the experiment's training seed:
runs of different seeds are scored on the same questions, so their figures and paired differences compare.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence

import numpy as np

from ..tasks import TASKS

# one draw for every seed of an experiment (see the module docstring)
DRAW_SEED = 0


def check_per_task(per_task: Mapping[str, int], field: str) -> None:
    """Raise `ValueError` naming `field` unless `per_task` maps tasks of `TASKS` to positive integer counts."""
    bad = {t: n for t, n in per_task.items() if t not in TASKS or not (isinstance(n, int) and n > 0)}
    if bad:
        raise ValueError(f"{field} must map tasks of {TASKS} to positive counts, got {bad}")


def draw_test_questions(
    sample_ids: Sequence[str], tasks: Sequence[str], per_task: Mapping[str, int], seed: int = DRAW_SEED
) -> list[str]:
    """The sample ids kept: for each task of `per_task`, `n` ids drawn without replacement (all when there are
    fewer), and every id of the other tasks; in the split's order.

    Args:
        sample_ids: `[N]` ids of the split's questions.
        tasks: `[N]` their tasks.
        per_task: `{task: n}` with `n > 0`.
        seed: seed of the draw.
    """
    if len(sample_ids) != len(tasks):
        raise ValueError(f"sample_ids ({len(sample_ids)}) and tasks ({len(tasks)}) must have the same length")
    check_per_task(per_task, "per_task")
    rng = np.random.default_rng(seed)
    keep = np.ones(len(sample_ids), dtype=bool)
    task_of = np.asarray(tasks)
    for task in TASKS:  # a fixed task order, so the draw does not depend on the mapping's order
        if task not in per_task:
            continue
        rows = np.flatnonzero(task_of == task)
        if len(rows) > per_task[task]:
            keep[rows] = False
            keep[rng.choice(rows, size=per_task[task], replace=False)] = True
    return [sample_id for sample_id, kept in zip(sample_ids, keep, strict=True) if kept]


def keep_questions(records: Iterable, sample_ids: set[str] | None) -> list:
    """The records (anything with a `sample_id`) of the kept questions; all of them when `sample_ids` is None."""
    return [r for r in records if sample_ids is None or r.sample_id in sample_ids]
