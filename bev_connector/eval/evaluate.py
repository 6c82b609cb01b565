"""Evaluate a trained connector on a split: answers decoded both ways, as `EvalRecord`s for the metrics."""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any

from torch import nn

from .metrics import EvalRecord
from .scoring import (
    DatasetItems,
    DecodedAnswer,
    decode_by_generation,
    decode_by_likelihood,
    decode_by_readout,
)

# "readout": the connector's own per-task verdict without the LLM (connectors with a readout token only)
DECODINGS = ("likelihood", "generation", "readout")


def verdict_margin(answer: DecodedAnswer) -> float | None:
    """`score(1) - score(0)` of a likelihood-decoded answer (`log p(Yes) - log p(No)`); `None` without scores."""
    if 1 in answer.scores and 0 in answer.scores:
        return float(answer.scores[1] - answer.scores[0])
    return None


def records_from_answers(dataset: Any, answers: Sequence[DecodedAnswer]) -> list[EvalRecord]:
    """Join decoded answers with the truth and metadata of a `BevInstructionDataset` (same order)."""
    if len(answers) != len(dataset):
        raise ValueError(f"{len(answers)} answers for {len(dataset)} samples")
    records = []
    for index, answer in enumerate(answers):
        if answer.sample_id != dataset.sample_id[index]:
            raise ValueError(
                f"answer {answer.sample_id!r} is out of order: expected {dataset.sample_id[index]!r}"
            )
        records.append(
            EvalRecord(
                sample_id=answer.sample_id,
                episode_id=int(dataset.episode_id[index]),
                task=dataset.task[index],
                weather=dataset.weather[index],
                label=int(dataset.label[index]),
                prediction=answer.prediction,
                score=verdict_margin(answer),
            )
        )
    return records


def evaluate_model(
    model: nn.Module,
    tokenizer: Any,
    dataset: Any,
    decodings: Sequence[str] = ("likelihood", "generation"),
    batch_size: int = 16,
    max_new_tokens: int = 24,
    progress: bool = True,
) -> dict[str, dict[str, Any]]:
    """Decode every sample of `dataset` (a `BevInstructionDataset`) with each decoding.

    Returns:
        `{decoding: {"records": [EvalRecord], "texts": {sample_id: text}}}`; generation texts are kept so a reader
        can see what the model said, likelihood texts are the winning candidates.
    """
    unknown = [d for d in decodings if d not in DECODINGS]
    if unknown:
        raise ValueError(f"decodings must be among {DECODINGS}, got {unknown}")
    items = DatasetItems(dataset)  # windows are read batch by batch, never all at once
    results: dict[str, dict[str, Any]] = {}
    for decoding in decodings:
        if decoding == "likelihood":
            answers = decode_by_likelihood(model, tokenizer, items, batch_size=batch_size, progress=progress)
        elif decoding == "readout":
            answers = decode_by_readout(model, items, batch_size=batch_size, progress=progress)
        else:
            answers = decode_by_generation(
                model,
                tokenizer,
                items,
                max_new_tokens=max_new_tokens,
                batch_size=batch_size,
                progress=progress,
            )
        results[decoding] = {
            "records": records_from_answers(dataset, answers),
            "texts": {answer.sample_id: answer.text for answer in answers},
        }
    return results


def evaluate_connector(
    connector_dir: str | os.PathLike[str],
    dataset_dir: str | os.PathLike[str],
    backbone: nn.Module,
    tokenizer: Any,
    *,
    split: str = "test",
    cache_name: str | None = None,
    num_helpers: int | None = None,
    weathers: Sequence[str] | None = None,
    decodings: Sequence[str] = ("likelihood", "generation"),
    batch_size: int = 16,
    max_new_tokens: int = 24,
    system_prompt: str | None = None,
    sample_ids: Sequence[str] | None = None,
    progress: bool = True,
) -> dict[str, dict[str, Any]]:
    """Load a trained connector onto an already loaded frozen backbone and evaluate it on `split`.

    The backbone is loaded once by the caller and shared by every connector evaluated on it. See `evaluate_model`
    for the result; `num_helpers` masks all helpers after the first `num_helpers` (Fig. 3); `sample_ids` keeps only
    those questions of `split` (`bev_connector.eval.test_questions`).
    """
    from ..data.dataset import BevInstructionDataset
    from ..injection import BevInjectedModel

    model = BevInjectedModel.from_pretrained(str(connector_dir), backbone, tokenizer)
    dataset = BevInstructionDataset(
        dataset_dir,
        split,
        tokenizer,
        model.config,
        cache=cache_name,
        weathers=weathers,
        num_helpers=num_helpers,
        system_prompt=system_prompt,
        sample_ids=sample_ids,
    )
    return evaluate_model(model, tokenizer, dataset, decodings, batch_size, max_new_tokens, progress)
