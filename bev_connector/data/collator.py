"""Batch collation for connector training: pad the text, build the labels, stack the BEV tensors."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch

from ..tasks import IGNORE_INDEX

# Returned with `keep_metadata=True` for metrics; `ConnectorTrainer` strips them before the model's forward.
METADATA_KEYS = ("task_index", "class_label", "sample_id", "task", "weather")


def _pad(sequences: Sequence[torch.Tensor], value: int, side: str) -> torch.Tensor:
    """Pad 1-D LongTensors to `[B, L_max]` with `value` on the `side` ("right" or "left")."""
    length = max(int(seq.numel()) for seq in sequences)
    out = torch.full((len(sequences), length), value, dtype=torch.long)
    for row, seq in enumerate(sequences):
        if side == "right":
            out[row, : seq.numel()] = seq
        else:
            out[row, length - seq.numel() :] = seq
    return out


def stack_rsu_positions(items: Sequence[dict[str, Any]]) -> dict[str, torch.Tensor]:
    """`{"rsu_position": [B, 3]}` when every item has one, `{}` when none has; a mix is a `ValueError`."""
    have = [item.get("rsu_position") is not None for item in items]
    if not any(have):
        return {}
    if not all(have):
        raise ValueError("some items carry rsu_position and some do not: give it for every item or none")
    return {"rsu_position": torch.stack([torch.as_tensor(item["rsu_position"]).float() for item in items])}


@dataclass
class BevDataCollator:
    """Collate items of [`BevInstructionDataset`] into one batch for `BevInjectedModel.forward`.

    Each item holds `input_ids` `[L]` (prompt followed by answer), `prompt_length` (int), `instruction_input_ids`
    `[L_i]`, `bev` `[A, T, C, H, W]`, `poses` `[A, T, 6]`, `agent_mask` `[A]`, optionally `rsu_position` `[3]`
    (every item or none), and the metadata fields
    `task_index`, `class_label` (ints), `sample_id`, `task`, `weather` (str).

    Returns a dict with
        `input_ids` `[B, L]` and `attention_mask` `[B, L]` (padded on `padding_side`),
        `labels` `[B, L]`: the token ids of the answer, `-100` on prompt and padding positions,
        `instruction_input_ids` `[B, L_i]` and `instruction_attention_mask` `[B, L_i]` (right-padded),
        `bev` `[B, A, T, C, H, W]` (float32), `poses` `[B, A, T, 6]` (float32), `agent_mask` `[B, A]` (bool),
        `rsu_position` `[B, 3]` (float32) when the items carry it,
        and, with `keep_metadata=True`, `task_index` `[B]` and `class_label` `[B]` (long) and `sample_id`, `task`,
        `weather` (lists of str).

    Args:
        pad_token_id: token id written into padding positions (they are masked anyway).
        padding_side: `"right"` for training; `"left"` when the batch feeds `generate()`.
        keep_metadata: also return the metadata fields (the model's forward does not take them).
    """

    pad_token_id: int
    padding_side: str = "right"
    keep_metadata: bool = False

    def __post_init__(self) -> None:
        if self.padding_side not in ("right", "left"):
            raise ValueError(
                f"BevDataCollator.padding_side must be 'right' or 'left', got {self.padding_side!r}"
            )
        if not isinstance(self.pad_token_id, int):
            raise ValueError(f"BevDataCollator.pad_token_id must be an int, got {self.pad_token_id!r}")

    def __call__(self, items: Sequence[dict[str, Any]]) -> dict[str, Any]:
        if not items:
            raise ValueError("BevDataCollator got an empty list of items")
        input_ids = [torch.as_tensor(item["input_ids"], dtype=torch.long) for item in items]
        labels = []
        for item, ids in zip(items, input_ids, strict=True):
            prompt_length = int(item["prompt_length"])
            if not 0 < prompt_length < ids.numel():
                raise ValueError(
                    f"item {item.get('sample_id', '?')}: prompt_length={prompt_length} must leave at least one "
                    f"answer token in input_ids of length {ids.numel()}"
                )
            label = ids.clone()
            label[:prompt_length] = IGNORE_INDEX
            labels.append(label)
        instruction_ids = [torch.as_tensor(item["instruction_input_ids"], dtype=torch.long) for item in items]
        batch: dict[str, Any] = {
            "input_ids": _pad(input_ids, self.pad_token_id, self.padding_side),
            "attention_mask": _pad([torch.ones_like(ids) for ids in input_ids], 0, self.padding_side),
            "labels": _pad(labels, IGNORE_INDEX, self.padding_side),
            "instruction_input_ids": _pad(instruction_ids, self.pad_token_id, "right"),
            "instruction_attention_mask": _pad([torch.ones_like(ids) for ids in instruction_ids], 0, "right"),
            "bev": _stack_float32([torch.as_tensor(item["bev"]) for item in items]),
            "poses": torch.stack([torch.as_tensor(item["poses"]).float() for item in items]),
            "agent_mask": torch.stack([torch.as_tensor(item["agent_mask"]).bool() for item in items]),
        }
        batch.update(stack_rsu_positions(items))
        if self.keep_metadata:
            for key in ("task_index", "class_label"):
                batch[key] = torch.tensor([int(item[key]) for item in items], dtype=torch.long)
            for key in ("sample_id", "task", "weather"):
                batch[key] = [item[key] for item in items]
        return batch


def _stack_float32(maps: Sequence[torch.Tensor]) -> torch.Tensor:
    """`[B, ...]` float32 from same-shape tensors: stacked in their stored dtype (float16 from the feature
    cache), then converted in one pass, which writes the float32 batch once instead of twice."""
    if all(m.dtype == maps[0].dtype for m in maps):
        return torch.stack(list(maps)).float()
    return torch.stack([m.float() for m in maps])
