"""Per agent-frame BEV class maps from a simulated dataset's stored boxes and true poses."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .configuration_bev_encoder import BevEncoderConfig
from .rasterize import semantic_map


class GroundTruthMaps:
    """Rasterises the class map of any agent frame; boxes and classes are read once from `frames`/`episodes`.

    Args:
        frames: the dataset's `frames` table (only `episode_id`, `frame_index`, `vehicle_boxes`,
            `vehicle_classes` are read).
        episodes: the `episodes` table (`episode_id`, `static_boxes`, `static_classes`).
        config: grid, classes and class mapping of the encoder being trained.
    """

    def __init__(self, frames, episodes, config: BevEncoderConfig) -> None:
        self.config = config
        f = frames.select_columns(["episode_id", "frame_index", "vehicle_boxes", "vehicle_classes"]).to_dict()
        self._vehicles = {
            (int(e), int(t)): (np.asarray(b, np.float64).reshape(-1, 7), list(c))
            for e, t, b, c in zip(
                f["episode_id"], f["frame_index"], f["vehicle_boxes"], f["vehicle_classes"], strict=True
            )
        }
        e = episodes.select_columns(["episode_id", "static_boxes", "static_classes"]).to_dict()
        self._static = {
            int(i): (np.asarray(b, np.float64).reshape(-1, 7), list(c))
            for i, b, c in zip(e["episode_id"], e["static_boxes"], e["static_classes"], strict=True)
        }

    def map_for(self, episode_id: int, frame_index: int, pose_true: Sequence[float]) -> np.ndarray:
        """`[H, W]` uint8 class map of the agent at `pose_true` in frame `(episode_id, frame_index)`."""
        key = (int(episode_id), int(frame_index))
        if key not in self._vehicles:
            raise ValueError(f"frame {key[0]}/{key[1]} is not in the frames table")
        if key[0] not in self._static:
            raise ValueError(f"episode {key[0]} is not in the episodes table")
        vehicle_boxes, vehicle_classes = self._vehicles[key]
        static_boxes, static_classes = self._static[key[0]]
        return semantic_map(
            np.asarray(pose_true, np.float64), vehicle_boxes, vehicle_classes, static_boxes, static_classes,
            self.config,
        )  # fmt: skip

    def maps_for_rows(self, rows) -> np.ndarray:
        """`[B, H, W]` uint8 class maps of a batch of `agent_frames` rows (needs `episode_id`, `frame_index`,
        `pose_true`)."""
        return np.stack(
            [
                self.map_for(e, t, p)
                for e, t, p in zip(rows["episode_id"], rows["frame_index"], rows["pose_true"], strict=True)
            ]
        )
