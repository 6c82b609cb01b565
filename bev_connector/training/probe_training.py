"""Stage 1 of connector training: teach the connector the labels before the LLM reads its tokens.

With the language-model loss alone, a connector on a frozen LLM gets its training signal from one verdict token
per answer. On the CPU budget (a few hundred steps) the verdicts then stay at each task's prior. The same
connector does learn the labels in a few hundred steps when a linear probe on its tokens gives it a direct
objective. That run costs about a quarter of an LM step per batch, because the LLM is not run. So training can
come in two stages, as in BLIP-2, whose Q-Former learns its representation before it is joined to the LLM:

1. `align_connector`: the connector and a `LabelProbe` (a LayerNorm without weights over `[mean F'_ego;
   mean F_bev; F_link]` and one logit per task) are trained with binary cross-entropy on each sample's label. The
   LLM only embeds the instruction for the Q-Former. The probe is dropped afterwards, so checkpoints hold the
   connector only.
2. The usual LM-loss training (`ConnectorTrainer`), starting from the aligned connector.

The labels are the training split's own labels, the same ones the answers carry, so nothing beyond the LM
recipe's supervision is used.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import nn
from torch.utils.data import DataLoader, Dataset
from tqdm.auto import tqdm
from transformers import get_constant_schedule, get_cosine_schedule_with_warmup

from ..configuration_bev_connector import BevConnectorConfig
from ..data.collator import METADATA_KEYS
from ..modeling_bev_connector import BevConnectorOutput, token_summary

ALIGNMENT_SCHEDULES = ("cosine", "constant")
PROBE_HEADS = ("per_task", "shared")


class LabelProbe(nn.Module):
    """One logit per task from a connector's injected tokens: `[B, N_inj, D] -> [B]` at each sample's task.

    The input is `[mean F'_ego; mean F_bev; F_link]` (`F_link` only with `use_link_geometry`), normalised without
    learned weights. The connector's tokens are scaled to the LLM's small embedding norm, and this keeps the
    probe's step size independent of that scale.

    Args:
        config: the connector's config (its `llm_hidden_size` and `use_link_geometry` set the input width).
        num_tasks: number of tasks (`task_index` runs over `0..num_tasks-1`).
        head: `"per_task"`, one linear read-out per task, or `"shared"`, one read-out for every task. A per-task
            probe lets each label sit along its own direction, so the frozen LLM must learn from the question
            which direction to read. A shared probe can only succeed when the instruction-aware Q-Former puts the
            asked task's answer along one common "yes" direction: the routing is then done by the connector,
            and the LLM reads the same direction for every question.

    A connector with a readout token (`use_readout_token`) already holds this read-out: the probe then has no
    parameters of its own and returns the connector's `readout_logits` at each sample's task, so the alignment
    trains the very logits the readout token embeds. With `readout_asked_task`, wherever the recipe trains the
    probe it also trains the token's task classifier (`task_classifier_loss`).
    """

    def __init__(self, config: BevConnectorConfig, num_tasks: int, head: str = "per_task") -> None:
        super().__init__()
        if head not in PROBE_HEADS:
            raise ValueError(f"probe head must be one of {PROBE_HEADS}, got {head!r}")
        self.head = head
        self.reads_readout_token = bool(config.use_readout_token)
        if self.reads_readout_token:
            if head != "per_task" or num_tasks != config.num_readout_tasks:
                raise ValueError(
                    f"a connector with a readout token is probed per task over its {config.num_readout_tasks} "
                    f"readout logits, got head={head!r} and {num_tasks} tasks"
                )
            return
        width = config.llm_hidden_size * (3 if config.use_link_geometry else 2)
        self.norm = nn.LayerNorm(width, elementwise_affine=False)
        self.classifier = nn.Linear(width, num_tasks if head == "per_task" else 1)

    def forward(self, output: BevConnectorOutput, task_index: torch.Tensor) -> torch.Tensor:
        if self.reads_readout_token:
            logits = output.readout_logits.float()  # [B, num_tasks]
            return logits.gather(1, task_index.view(-1, 1).to(logits.device)).squeeze(1)
        summary = token_summary(output.ego_tokens, output.bev_tokens, output.link_tokens)
        logits = self.classifier(self.norm(summary.float()))  # [B, num_tasks] or [B, 1]
        if self.head == "shared":
            return logits[:, 0]
        return logits.gather(1, task_index.view(-1, 1).to(logits.device)).squeeze(1)


@dataclass
class AlignmentResult:
    """What `align_connector` did.

    Attributes:
        steps: optimizer steps taken.
        seconds: wall time.
        loss_history: `(step, mean training loss over the steps since the previous entry)`.
        validation_accuracy: the probe's accuracy per task name on the evaluation dataset (empty without one),
            of the connector kept (the best one with `eval_every`).
        validation_history: with `eval_every`, `(step, {task: balanced accuracy})` of each scoring.
        best_step: with `eval_every`, the step whose connector was kept.
    """

    steps: int
    seconds: float
    loss_history: list[tuple[int, float]] = field(default_factory=list)
    validation_accuracy: dict[str, float] = field(default_factory=dict)
    validation_history: list[tuple[int, dict[str, float]]] = field(default_factory=list)
    best_step: int | None = None

    def summary(self) -> dict[str, Any]:
        """A JSON-ready summary (final training loss, validation accuracy per task, time)."""
        return {
            "steps": self.steps,
            "seconds": round(self.seconds, 1),
            "final_train_loss": self.loss_history[-1][1] if self.loss_history else None,
            "validation_probe_accuracy": self.validation_accuracy,
            **(
                {"best_step": self.best_step, "validation_balanced_accuracy": dict(self.validation_history)}
                if self.validation_history
                else {}
            ),
        }


def task_classifier_loss(output: BevConnectorOutput, task_index: torch.Tensor) -> torch.Tensor | None:
    """Cross-entropy of the readout token's task classifier (`readout_asked_task`) against each sample's
    `task_index [B]`; None for a connector without one. The recipe adds it wherever it trains the probe."""
    if output.readout_task_logits is None:
        return None
    logits = output.readout_task_logits.float()
    return nn.functional.cross_entropy(logits, task_index.to(logits.device))


def _probe_logits(
    model: nn.Module, probe: LabelProbe, batch: dict[str, Any]
) -> tuple[torch.Tensor, BevConnectorOutput]:
    _, output = model.build_inputs(**{key: value for key, value in batch.items() if key not in METADATA_KEYS})
    return probe(output, batch["task_index"]), output


def probe_scores(
    model: nn.Module,
    probe: LabelProbe,
    dataset: Dataset,
    collator: Any,
    batch_size: int,
    tasks: Sequence[str],
) -> dict[str, dict[str, float]]:
    """The probe's `accuracy` and `balanced_accuracy` (mean recall of the classes present) per task name on
    `dataset` (tasks without samples are left out)."""
    hits = torch.zeros(len(tasks), 2)  # [task, label]: correct verdicts
    total = torch.zeros(len(tasks), 2)
    with torch.no_grad():
        for batch in DataLoader(dataset, batch_size=batch_size, collate_fn=collator):
            predicted = (_probe_logits(model, probe, batch)[0] > 0).long().cpu()
            task_index, label = batch["task_index"].cpu(), batch["class_label"].cpu().long()
            cell = task_index * 2 + label
            hits.view(-1).index_add_(0, cell, (predicted == label).float())
            total.view(-1).index_add_(0, cell, torch.ones_like(cell, dtype=torch.float))
    scores = {}
    for i, task in enumerate(tasks):
        if total[i].sum() == 0:
            continue
        present = total[i] > 0
        scores[task] = {
            "accuracy": round(float(hits[i].sum() / total[i].sum()), 4),
            "balanced_accuracy": round(float((hits[i][present] / total[i][present]).mean()), 4),
        }
    return scores


def probe_accuracy(
    model: nn.Module,
    probe: LabelProbe,
    dataset: Dataset,
    collator: Any,
    batch_size: int,
    tasks: Sequence[str],
) -> dict[str, float]:
    """The probe's accuracy per task name on `dataset` (tasks without samples are left out)."""
    scores = probe_scores(model, probe, dataset, collator, batch_size, tasks)
    return {task: figures["accuracy"] for task, figures in scores.items()}


def align_connector(
    model: nn.Module,
    train_dataset: Dataset,
    collator: Any,
    *,
    steps: int,
    tasks: Sequence[str],
    learning_rate: float = 1e-3,
    weight_decay: float = 0.05,
    batch_size: int = 8,
    seed: int = 0,
    eval_dataset: Dataset | None = None,
    log_every: int = 50,
    probe: LabelProbe | None = None,
    schedule: str = "cosine",
    probe_head: str = "per_task",
    progress: bool = True,
    eval_every: int = 0,
) -> AlignmentResult:
    """Train `model.connector` with a `LabelProbe` for `steps` AdamW steps; the LLM is not run.

    Args:
        model: a `BevInjectedModel`; only its connector's trainable parameters change.
        train_dataset: items with the connector inputs, `task_index` and `class_label` (a `BevInstructionDataset`).
        collator: a `BevDataCollator` with `keep_metadata=True`.
        steps: optimizer steps (> 0); the data is cycled in seeded shuffled order.
        tasks: the task names, indexed by `task_index`.
        learning_rate, weight_decay, batch_size, seed: AdamW and data-order settings.
        eval_dataset: where to report the probe's accuracy at the end, if given.
        eval_every: every this many steps (and at the last), score the probe on `eval_dataset` and keep the
            connector (and probe) of the best mean balanced accuracy over the tasks, restored at the end: the
            stage's length is then chosen on validation, not fixed in advance. 0 keeps the last step's.
        log_every: steps per entry of `loss_history`.
        probe: the `LabelProbe` to train; a new one (seeded) when None. Pass one to keep it afterwards, e.g. for
            joint training (`ConnectorTrainer(label_probe=...)`).
        probe_head: the new probe's `head` (`"per_task"` or `"shared"`, see `LabelProbe`); unused with `probe`.
        schedule: `"cosine"` (linear warm-up over 5 % of the steps, then cosine decay to 0, so the connector
            ends at rest rather than at one noisy step of a constant rate) or `"constant"`.
        progress: show a progress bar.
    """
    if schedule not in ALIGNMENT_SCHEDULES:
        raise ValueError(f"alignment schedule must be one of {ALIGNMENT_SCHEDULES}, got {schedule!r}")
    if steps <= 0:
        raise ValueError(f"alignment steps must be > 0, got {steps}")
    if len(train_dataset) == 0:
        raise ValueError("alignment needs a non-empty training dataset")
    if eval_every < 0 or (eval_every and (eval_dataset is None or len(eval_dataset) == 0)):
        raise ValueError(f"eval_every must be >= 0 and needs a non-empty eval_dataset, got {eval_every}")
    connector = model.connector
    config = connector.config
    torch.manual_seed(seed)
    if probe is None:
        probe = LabelProbe(config, len(tasks), head=probe_head)
    probe.to(connector.device)
    parameters = [p for p in connector.parameters() if p.requires_grad] + list(probe.parameters())
    optimizer = torch.optim.AdamW(parameters, lr=learning_rate, weight_decay=weight_decay)
    if schedule == "cosine":
        scheduler = get_cosine_schedule_with_warmup(optimizer, math.ceil(0.05 * steps), steps)
    else:
        scheduler = get_constant_schedule(optimizer)
    loader = DataLoader(train_dataset, batch_size=batch_size, shuffle=True, collate_fn=collator,
                        generator=torch.Generator().manual_seed(seed), drop_last=len(train_dataset) > batch_size)  # fmt: skip
    was_training = connector.training
    connector.train()
    result = AlignmentResult(steps=0, seconds=0.0)
    start = time.perf_counter()
    running, count = 0.0, 0
    best: tuple[float, dict[str, torch.Tensor], dict[str, torch.Tensor], dict[str, float]] | None = None

    def score(step: int) -> None:
        nonlocal best
        connector.eval()
        scores = probe_scores(model, probe, eval_dataset, collator, 2 * batch_size, tasks)
        connector.train()
        result.validation_history.append((step, {task: f["balanced_accuracy"] for task, f in scores.items()}))
        mean = sum(f["balanced_accuracy"] for f in scores.values()) / len(scores)
        if best is None or mean > best[0]:
            snapshot = [{k: v.detach().clone() for k, v in m.state_dict().items()} for m in (connector, probe)]
            best = (mean, *snapshot, {task: f["accuracy"] for task, f in scores.items()})
            result.best_step = step

    progress = tqdm(total=steps, desc="align connector (no LLM)", disable=not progress)
    while result.steps < steps:
        for batch in loader:
            logits, output = _probe_logits(model, probe, batch)
            loss = nn.functional.binary_cross_entropy_with_logits(
                logits, batch["class_label"].to(logits).float()
            )
            task_loss = task_classifier_loss(output, batch["task_index"])
            if task_loss is not None:
                loss = loss + task_loss
            if not torch.isfinite(loss):
                raise ValueError(f"connector alignment diverged at step {result.steps}: loss={loss.item()}")
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            scheduler.step()
            result.steps += 1
            running, count = running + loss.item(), count + 1
            progress.update(1)
            if result.steps % log_every == 0 or result.steps == steps:
                result.loss_history.append((result.steps, round(running / count, 4)))
                progress.set_postfix(loss=f"{running / count:.3f}")
                running, count = 0.0, 0
            if eval_every and (result.steps % eval_every == 0 or result.steps == steps):
                score(result.steps)
                last_loss = result.loss_history[-1][1] if result.loss_history else float("nan")
                progress.set_postfix(loss=f"{last_loss:.3f}", best_step=result.best_step)
            if result.steps >= steps:
                break
    progress.close()
    connector.eval()
    if best is not None:
        connector.load_state_dict(best[1])
        probe.load_state_dict(best[2])
        result.validation_accuracy = best[3]
    elif eval_dataset is not None and len(eval_dataset) > 0:
        result.validation_accuracy = probe_accuracy(
            model, probe, eval_dataset, collator, 2 * batch_size, tasks
        )
    connector.train(was_training)
    result.seconds = time.perf_counter() - start
    return result
