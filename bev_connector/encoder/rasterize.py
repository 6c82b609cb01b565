"""Ground truth for pre-training: the simulator's boxes rasterised into an agent's BEV class map."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .configuration_bev_encoder import BevEncoderConfig
from .grid import cell_centres, cell_size_m, world_to_agent


def class_indices(
    names: Sequence[str], is_static: bool, semantic_classes: Sequence[str], class_mapping: dict[str, str]
) -> np.ndarray:
    """Semantic class index `[M]` (int64) of simulator class names.

    Static names not in `class_mapping` count as `"building"`; vehicle names must be mapped.
    """
    out = np.zeros(len(names), dtype=np.int64)
    for k, name in enumerate(names):
        target = class_mapping.get(str(name))
        if target is None and is_static and "building" in semantic_classes:
            target = "building"
        if target is None:
            raise ValueError(
                f"class {name!r} has no entry in class_mapping {class_mapping}; add it to BevEncoderConfig.class_mapping"
            )
        out[k] = list(semantic_classes).index(target)
    return out


def boxes_to_agent_frame(boxes_world: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Boxes `[M, 7]` `(cx, cy, cz, length, width, height, yaw)` from the world frame into an agent's frame.

    The centre goes through `T_agent_world = inv(T_world_agent)`; the yaw becomes the box heading seen from the
    agent (exact for level poses, the boxes' own roll and pitch being zero).
    """
    boxes_world = np.asarray(boxes_world, dtype=np.float64).reshape(-1, 7)
    transform = world_to_agent(pose)
    centres = boxes_world[:, :3] @ transform[:3, :3].T + transform[:3, 3]
    heading = np.stack(
        [np.cos(boxes_world[:, 6]), np.sin(boxes_world[:, 6]), np.zeros(len(boxes_world))], axis=1
    )
    heading = heading @ transform[:3, :3].T
    yaw = np.arctan2(heading[:, 1], heading[:, 0])
    return np.concatenate([centres, boxes_world[:, 3:6], yaw[:, None]], axis=1)


def rasterize_boxes(
    boxes_agent: np.ndarray, classes: np.ndarray, bev_range_m: float, grid_size: int, subsamples: int = 4,
    min_coverage: float = 0.25,
) -> np.ndarray:  # fmt: skip
    """Paint boxes (agent frame) into a BEV class map.

    A cell takes a box's class when the box covers at least `min_coverage` of it (measured on a
    `subsamples x subsamples` sub-grid: a 1.8 m wide car still marks 2 m cells). Where boxes overlap the higher
    class index wins (vehicles over buildings over background).

    Args:
        boxes_agent: `[M, 7]` `(cx, cy, cz, length, width, height, yaw)` in the agent frame.
        classes: `[M]` class index of each box (0 = background is never painted).
        bev_range_m, grid_size: the grid (docs/data_format.md).

    Returns:
        `[H, W]` uint8 class map.
    """
    boxes_agent = np.asarray(boxes_agent, dtype=np.float64).reshape(-1, 7)
    classes = np.asarray(classes, dtype=np.int64).reshape(-1)
    if len(classes) != len(boxes_agent):
        raise ValueError(f"classes has {len(classes)} entries for {len(boxes_agent)} boxes")
    res = cell_size_m(bev_range_m, grid_size)
    offsets = ((np.arange(subsamples) + 0.5) / subsamples - 0.5) * res
    centres = cell_centres(bev_range_m, grid_size)  # [H, W, 2]
    # sub-samples [H, W, s*s, 2]
    ox, oy = np.meshgrid(offsets, offsets, indexing="ij")
    samples = centres[:, :, None, :] + np.stack([ox.ravel(), oy.ravel()], axis=-1)[None, None]
    out = np.zeros((grid_size, grid_size), dtype=np.uint8)
    reach = bev_range_m * np.sqrt(2.0)
    for box, cls in zip(boxes_agent, classes, strict=True):
        cx, cy, _, length, width, _, yaw = box
        if cls <= 0 or np.hypot(cx, cy) > reach + np.hypot(length, width):
            continue
        # only the cells under the box's bounding circle
        radius = 0.5 * np.hypot(length, width) + res
        near = (np.abs(centres[..., 0] - cx) <= radius) & (np.abs(centres[..., 1] - cy) <= radius)
        if not near.any():
            continue
        d = samples[near] - (cx, cy)  # [n, s*s, 2]
        c, s = np.cos(yaw), np.sin(yaw)
        local_x = d[..., 0] * c + d[..., 1] * s
        local_y = -d[..., 0] * s + d[..., 1] * c
        inside = (np.abs(local_x) <= length / 2) & (np.abs(local_y) <= width / 2)
        covered = inside.mean(axis=1) >= min_coverage
        cells = out[near]
        cells[covered] = np.maximum(cells[covered], cls)
        out[near] = cells
    return out


def semantic_map(
    pose: np.ndarray, vehicle_boxes: np.ndarray, vehicle_classes: Sequence[str], static_boxes: np.ndarray,
    static_classes: Sequence[str], config: BevEncoderConfig,
) -> np.ndarray:  # fmt: skip
    """BEV class map `[H, W]` (uint8, indices into `config.semantic_classes`) of one agent at one frame.

    Args:
        pose: `[6]` the agent's true pose (`pose_true`), world frame.
        vehicle_boxes: `[M, 7]` the frame's `vehicle_boxes` (world frame); `vehicle_classes` their classes.
        static_boxes: `[K, 7]` the episode's `static_boxes`; `static_classes` their classes.
        config: grid, semantic classes and class mapping.
    """
    boxes = np.concatenate(
        [
            np.asarray(static_boxes, np.float64).reshape(-1, 7),
            np.asarray(vehicle_boxes, np.float64).reshape(-1, 7),
        ]
    )
    classes = np.concatenate(
        [
            class_indices(static_classes, True, config.semantic_classes, config.class_mapping),
            class_indices(vehicle_classes, False, config.semantic_classes, config.class_mapping),
        ]
    )
    return rasterize_boxes(boxes_to_agent_frame(boxes, pose), classes, config.bev_range_m, config.bev_height)
