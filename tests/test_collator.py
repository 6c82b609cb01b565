"""BevDataCollator: padding, labels (-100 on prompt and padding), BEV stacking, metadata."""

from __future__ import annotations

import pytest
import torch

from bev_connector.data.collator import BevDataCollator
from bev_connector.tasks import IGNORE_INDEX

A, T, C, H, W = 3, 2, 4, 8, 8


def _item(ids: list[int], prompt_length: int, instruction: list[int], seed: int, task_index: int = 0) -> dict:
    generator = torch.Generator().manual_seed(seed)
    return {
        "input_ids": torch.tensor(ids),
        "prompt_length": prompt_length,
        "instruction_input_ids": torch.tensor(instruction),
        "bev": torch.randn(A, T, C, H, W, generator=generator).half(),
        "poses": torch.randn(A, T, 6, generator=generator),
        "agent_mask": torch.tensor([True, seed % 2 == 0, False]),
        "task_index": task_index,
        "class_label": seed % 2,
        "sample_id": f"0/{seed}/los/0",
        "task": "los",
        "weather": "noon",
    }


def test_right_padding_masks_prompt_and_padding_in_labels():
    items = [_item([5, 6, 7, 8, 9], 3, [5, 6], seed=0), _item([11, 12, 13], 2, [11, 12, 14], seed=1)]
    batch = BevDataCollator(pad_token_id=0)(items)
    assert batch["input_ids"].tolist() == [[5, 6, 7, 8, 9], [11, 12, 13, 0, 0]]
    assert batch["attention_mask"].tolist() == [[1, 1, 1, 1, 1], [1, 1, 1, 0, 0]]
    m = IGNORE_INDEX
    assert batch["labels"].tolist() == [[m, m, m, 8, 9], [m, m, 13, m, m]]
    assert batch["instruction_input_ids"].tolist() == [[5, 6, 0], [11, 12, 14]]
    assert batch["instruction_attention_mask"].tolist() == [[1, 1, 0], [1, 1, 1]]
    assert "task" not in batch and "task_index" not in batch  # the model's forward does not take them


def test_left_padding_for_generation():
    items = [_item([5, 6, 7, 8, 9], 3, [5], seed=0), _item([11, 12, 13], 2, [11], seed=1)]
    batch = BevDataCollator(pad_token_id=0, padding_side="left")(items)
    assert batch["input_ids"].tolist() == [[5, 6, 7, 8, 9], [0, 0, 11, 12, 13]]
    assert batch["attention_mask"].tolist() == [[1, 1, 1, 1, 1], [0, 0, 1, 1, 1]]
    assert batch["labels"][1].tolist() == [IGNORE_INDEX] * 4 + [13]


def test_bev_tensors_are_stacked_as_float32_and_bool():
    items = [_item([1, 2, 3], 1, [1], seed=s) for s in range(3)]
    batch = BevDataCollator(pad_token_id=0)(items)
    assert batch["bev"].shape == (3, A, T, C, H, W) and batch["bev"].dtype == torch.float32
    assert torch.equal(batch["bev"][2], items[2]["bev"].float())
    assert batch["poses"].shape == (3, A, T, 6) and torch.equal(batch["poses"][1], items[1]["poses"])
    assert batch["agent_mask"].dtype == torch.bool
    assert batch["agent_mask"].tolist() == [[True, True, False], [True, False, False], [True, True, False]]


def test_metadata_is_kept_on_request():
    items = [_item([1, 2, 3], 1, [1], seed=0, task_index=2), _item([1, 2, 3], 2, [1], seed=1, task_index=1)]
    batch = BevDataCollator(pad_token_id=0, keep_metadata=True)(items)
    assert batch["task_index"].tolist() == [2, 1]
    assert batch["class_label"].tolist() == [0, 1]
    assert batch["sample_id"] == ["0/0/los/0", "0/1/los/0"]


def test_bad_input_is_refused():
    with pytest.raises(ValueError, match="prompt_length=3 must leave at least one answer token"):
        BevDataCollator(pad_token_id=0)([_item([1, 2, 3], 3, [1], seed=0)])
    with pytest.raises(ValueError, match="padding_side"):
        BevDataCollator(pad_token_id=0, padding_side="middle")
    with pytest.raises(ValueError, match="empty list"):
        BevDataCollator(pad_token_id=0)([])
