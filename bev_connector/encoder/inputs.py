"""Rows of `agent_frames` (docs/data_format.md) -> the encoder's input tensors."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

SENSOR_COLUMNS = ("images", "intrinsics", "extrinsics", "lidar_points")


def load_split_table(dataset_dir: str | Path, table: str):
    """`datasets.Dataset` of one table (`agent_frames`, `frames`, `episodes`) of a simulated dataset folder."""
    import datasets

    path = Path(dataset_dir) / table
    if not path.is_dir():
        raise ValueError(
            f"{dataset_dir} has no {table}/ table: expected a dataset written by `bev-connector simulate`"
        )
    return datasets.load_from_disk(str(path))


def _image_array(image: Any) -> np.ndarray:
    """One decoded image (PIL image, array or `{"bytes": ...}` dict) -> `[H, W, 3]` uint8."""
    if isinstance(image, Mapping):
        import io

        from PIL import Image

        image = Image.open(io.BytesIO(image["bytes"])) if image.get("bytes") else Image.open(image["path"])
    if hasattr(image, "convert"):
        image = image.convert("RGB")
    array = np.asarray(image, dtype=np.uint8)
    if array.ndim != 3 or array.shape[2] != 3:
        raise ValueError(f"images must be RGB [H, W, 3], got an array of shape {array.shape}")
    return array


def encoder_inputs_from_rows(
    rows: Mapping[str, Sequence[Any]], modality: str = "camera+lidar"
) -> dict[str, torch.Tensor]:
    """Batch of `agent_frames` rows (a `dataset[i:j]` dict of columns) -> keyword arguments of `BevEncoder`.

    Returns:
        `images [B, N_c, 3, H_img, W_img]` uint8, `intrinsics [B, N_c, 3, 3]`, `extrinsics [B, N_c, 4, 4]`
        (camera modalities); `lidar_points [B, N_max, 4]` float32 padded with zeros and `lidar_mask [B, N_max]`
        (LiDAR modalities).
    """
    out: dict[str, torch.Tensor] = {}
    if "camera" in modality:
        for column in ("images", "intrinsics", "extrinsics"):
            if column not in rows:
                raise ValueError(
                    f"agent_frames rows lack the {column!r} column needed by modality {modality!r}"
                )
        images = np.stack([np.stack([_image_array(im) for im in views]) for views in rows["images"]])
        out["images"] = torch.from_numpy(images).permute(0, 1, 4, 2, 3).contiguous()
        out["intrinsics"] = torch.from_numpy(
            np.asarray(rows["intrinsics"], dtype=np.float32).reshape(len(images), -1, 3, 3)
        )
        out["extrinsics"] = torch.from_numpy(
            np.asarray(rows["extrinsics"], dtype=np.float32).reshape(len(images), -1, 4, 4)
        )
    if "lidar" in modality:
        if "lidar_points" not in rows:
            raise ValueError(
                f"agent_frames rows lack the 'lidar_points' column needed by modality {modality!r}"
            )
        sweeps = [np.asarray(p, dtype=np.float32).reshape(-1, 4) for p in rows["lidar_points"]]
        longest = max(1, max(len(s) for s in sweeps))
        points = np.zeros((len(sweeps), longest, 4), dtype=np.float32)
        mask = np.zeros((len(sweeps), longest), dtype=bool)
        for b, sweep in enumerate(sweeps):
            points[b, : len(sweep)] = sweep
            mask[b, : len(sweep)] = True
        out["lidar_points"] = torch.from_numpy(points)
        out["lidar_mask"] = torch.from_numpy(mask)
    return out


def columns_for(modality: str) -> list[str]:
    """`agent_frames` columns the encoder reads for a modality."""
    return (["images", "intrinsics", "extrinsics"] if "camera" in modality else []) + (
        ["lidar_points"] if "lidar" in modality else []
    )
