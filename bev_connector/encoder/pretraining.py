"""Pre-training the BEV encoder on the simulator's ground truth, then freezing and saving it.

The encoder plus a small head learns the BEV class map (background, building, car, large vehicle) rasterised
from the stored boxes and true poses (`rasterize.py`). Training uses the Hugging Face `Trainer`; afterwards only
the encoder is saved (`save_pretrained`), frozen, for the feature cache.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from .bev_metrics import BevIoU
from .configuration_bev_encoder import BevEncoderConfig
from .ground_truth import GroundTruthMaps
from .inputs import columns_for, encoder_inputs_from_rows, load_split_table
from .modeling_bev_encoder import BevEncoderForSemanticMap

SPLITS = ("train", "validation", "test")


def rows_of_splits(agent_frames, episodes, splits: Sequence[str], frame_stride: int = 1) -> np.ndarray:
    """Indices of the `agent_frames` rows whose episode is in `splits` (every `frame_stride`-th frame)."""
    unknown = sorted(set(splits) - set(SPLITS))
    if unknown:
        raise ValueError(f"splits must be among {SPLITS}, got {unknown}")
    if frame_stride < 1:
        raise ValueError(f"frame_stride must be >= 1, got {frame_stride}")
    episode_split = dict(zip(episodes["episode_id"], episodes["split"], strict=True))
    columns = agent_frames.select_columns(["episode_id", "frame_index"]).with_format("numpy")[:]
    wanted = np.array([episode_split.get(int(e)) in splits for e in columns["episode_id"]], dtype=bool)
    wanted &= columns["frame_index"] % frame_stride == 0
    return np.flatnonzero(wanted)


class SemanticMapDataset(torch.utils.data.Dataset):
    """Agent frames with their BEV class maps, for pre-training and IoU evaluation.

    Each item is a dict of one row's sensor columns (decoded), its `weather` and `labels [H, W]` (int64).

    Args:
        dataset_dir: a simulated dataset folder.
        config: the encoder's config (modality, grid, classes).
        splits: episode splits to include.
        frame_stride: keep every `frame_stride`-th frame (neighbouring frames at 10 Hz are near-duplicates).
    """

    def __init__(
        self, dataset_dir: str | Path, config: BevEncoderConfig, splits: Sequence[str], frame_stride: int = 1
    ) -> None:
        agent_frames = load_split_table(dataset_dir, "agent_frames")
        episodes = load_split_table(dataset_dir, "episodes")
        self.rows = rows_of_splits(agent_frames, episodes, splits, frame_stride)
        if len(self.rows) == 0:
            raise ValueError(f"{dataset_dir} has no agent frames in the splits {list(splits)}")
        self.table = agent_frames.select_columns(
            columns_for(config.modality) + ["episode_id", "frame_index", "pose_true", "weather"]
        ).with_format("numpy")  # arrays decode ~10x faster than nested Python lists
        self.ground_truth = GroundTruthMaps(load_split_table(dataset_dir, "frames"), episodes, config)
        self._where = agent_frames.select_columns(["episode_id", "frame_index", "pose_true"]).with_format(
            "numpy"
        )

    def labels_at(self, index: int) -> np.ndarray:
        """`[H, W]` class map of item `index` without decoding its sensors."""
        row = self._where[int(self.rows[index])]
        return self.ground_truth.map_for(row["episode_id"], row["frame_index"], row["pose_true"])

    def __len__(self) -> int:
        return len(self.rows)

    def __getitem__(self, index: int) -> dict[str, Any]:
        row = self.table[int(self.rows[index])]
        row["labels"] = self.ground_truth.map_for(row["episode_id"], row["frame_index"], row["pose_true"])
        return row


class SemanticMapCollator:
    """Items of [`SemanticMapDataset`] -> keyword arguments of [`BevEncoderForSemanticMap`] (+ `labels`)."""

    def __init__(self, modality: str) -> None:
        self.modality = modality

    def __call__(self, items: Sequence[dict[str, Any]]) -> dict[str, torch.Tensor]:
        columns = {key: [item[key] for item in items] for key in items[0]}
        batch = encoder_inputs_from_rows(columns, self.modality)
        batch["labels"] = torch.from_numpy(np.stack(columns["labels"]).astype(np.int64))
        return batch


@torch.no_grad()
def evaluate_bev_iou(
    model: BevEncoderForSemanticMap, dataset: SemanticMapDataset, batch_size: int = 16, progress: bool = True
) -> dict[str, dict[str, float]]:
    """BEV IoU per class, over all maps and per weather: `{"all" | weather: {class: IoU, "mean_foreground": ..}}`."""
    model.eval()
    collate = SemanticMapCollator(model.config.modality)
    metric = BevIoU(model.config.semantic_classes)
    device = next(model.parameters()).device
    for begin in tqdm(range(0, len(dataset), batch_size), desc="BEV IoU", disable=not progress):
        items = [dataset[i] for i in range(begin, min(begin + batch_size, len(dataset)))]
        batch = collate(items)
        labels = batch.pop("labels")
        logits = model(**{k: v.to(device) for k, v in batch.items()}).logits
        metric.update(
            logits.argmax(1).cpu().numpy(), labels.numpy(), [str(item["weather"]) for item in items]
        )
    return metric.compute()


def class_frequencies(dataset: SemanticMapDataset, num_classes: int, max_items: int = 200) -> np.ndarray:
    """Share of cells of each class over (up to `max_items` evenly spaced) items: `[K]`, sums to 1."""
    picks = np.linspace(0, len(dataset) - 1, min(max_items, len(dataset))).astype(int)
    counts = np.zeros(num_classes, np.int64)
    for i in picks:
        counts += np.bincount(dataset.labels_at(i).ravel(), minlength=num_classes)
    return counts / counts.sum()


def save_frozen_encoder(
    model: BevEncoderForSemanticMap, output_dir: str | Path, metrics: dict | None = None
) -> Path:
    """Freeze the trained encoder and `save_pretrained` it (without the head); metrics go to `bev_iou.json`."""
    output_dir = Path(output_dir)
    encoder = model.encoder.eval().requires_grad_(False)
    encoder.save_pretrained(str(output_dir))
    if metrics is not None:
        (output_dir / "bev_iou.json").write_text(json.dumps(metrics, indent=2))
    return output_dir
