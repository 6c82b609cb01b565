"""A perception oracle written as a feature cache: every agent frame's true class map of what its LiDAR saw.

The frozen encoder is one suspect when a collaborative system cannot answer a question only a helper's sensors
hold: on the benchmark its validation IoU is 0.13 for trucks and buses. This cache takes the encoder out of the
question. For every agent frame it rasterises the true boxes (`frames.vehicle_boxes`, `episodes.static_boxes`)
of the objects that agent's own LiDAR hit with at least `min_points` points in that sweep
(`agent_frames.lidar_object_ids`), plus the agent's own box, at its true pose, one-hot per semantic class. So
each agent perceives exactly what its sensor reached, perfectly, and nothing it did not: the ego still cannot
see a truck behind a building, and a helper that hit it hands the connector a clean box. A connector or head
trained on this cache shows what the rest of the pipeline (warp, fusion, tokens, LLM) does with perfect
per-agent perception; the gap to the same system on encoder features is the encoder's share.

The folder has the layout of an encoder's cache (`bev_connector.encoder.cache`): `features.npy` float16
`[N_agent_frames, C, H, W]` with `C = len(semantic_classes)` (channel k is 1 where the class map holds class k),
`index.json`, `meta.npz`, `config.json` (a `BevEncoderConfig` fixing grid, range and classes) and `cache.json`
(modality `lidar`: the sightings are LiDAR hits). It is written into `NAME.partial/` and renamed when complete.

With `true_poses`, the cache also records every agent's true pose (`pose_true`) where an encoder's cache records
the measured one (`pose`, with the simulator's GPS/IMU noise), so the connector warps the helpers' maps into the
ego's frame without localisation error: the limit of perfect localisation as well as perfect perception.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from ..atomic_write import atomic_write_json, atomic_write_text
from .cache import CACHE_FORMAT_VERSION, cache_dir, cache_fingerprint
from .configuration_bev_encoder import BevEncoderConfig
from .inputs import load_split_table
from .rasterize import semantic_map
from .window import FramesMeta

DEFAULT_NAME = "visible-ground-truth"
TRUE_POSES_NAME = "visible-ground-truth-true-poses"
# Points on an object in one sweep for it to count as seen: the evidence strata's threshold (docs/simulator.md),
# so the deciding object of a helper-only question is in no map of the ego's
DEFAULT_MIN_POINTS = 10


def _seen_ids(object_ids: np.ndarray, min_points: int) -> np.ndarray:
    """Object ids with at least `min_points` LiDAR points in one sweep (`-1`, no object, left out)."""
    ids, counts = np.unique(np.asarray(object_ids).reshape(-1), return_counts=True)
    return ids[(counts >= min_points) & (ids >= 0)]


def visible_class_map(
    pose_true: np.ndarray,
    vehicle_id: int,
    seen: np.ndarray,
    vehicles: tuple[np.ndarray, np.ndarray, list[str]],
    statics: tuple[np.ndarray, np.ndarray, list[str]],
    config: BevEncoderConfig,
) -> np.ndarray:
    """`[H, W]` uint8 class map of one agent frame holding only the objects in `seen` and the agent itself.

    Args:
        pose_true: `[6]` the agent's true pose.
        vehicle_id: the agent's own vehicle id (its own box is always known to it).
        seen: `[K]` object ids its LiDAR hit (vehicles by id, static objects by their `static_ids`).
        vehicles: the frame's `(boxes [M, 7], ids [M], classes)`.
        statics: the episode's `(boxes [S, 7], ids [S], classes)`.
        config: grid, classes and class mapping.
    """
    boxes, ids, classes = vehicles
    keep = np.isin(ids, seen) | (ids == vehicle_id)
    static_boxes, static_ids, static_classes = statics
    keep_static = np.isin(static_ids, seen)
    return semantic_map(
        np.asarray(pose_true, np.float64), boxes[keep], [c for c, k in zip(classes, keep, strict=True) if k],
        static_boxes[keep_static], [c for c, k in zip(static_classes, keep_static, strict=True) if k], config,
    )  # fmt: skip


def write_visible_ground_truth_cache(
    dataset_dir: str | Path,
    config: BevEncoderConfig,
    name: str = DEFAULT_NAME,
    *,
    min_points: int = DEFAULT_MIN_POINTS,
    batch_size: int = 256,
    progress: bool = True,
    true_poses: bool = False,
) -> Path:
    """Write the perception-oracle cache (module docstring) of a simulated dataset folder and return its path.

    Args:
        dataset_dir: a `bev-connector simulate` folder.
        config: the grid (`bev_height`, `bev_width`, `bev_range_m`), `semantic_classes` and `class_mapping` of the
            maps; its `bev_channels` is set to the number of classes.
        name: the cache folder's name under `DIR/bev_cache/`.
        min_points: LiDAR points on an object in one sweep for that agent to see it (>= 1).
        batch_size: agent frames read at a time.
        true_poses: record the true poses for the warp instead of the measured ones (module docstring).

    A complete cache of the same fingerprint is kept as it is; one of another fingerprint is refused (the
    message names both), as for an encoder's cache.
    """
    if not (isinstance(min_points, int) and min_points >= 1):
        raise ValueError(f"min_points must be an integer >= 1, got {min_points!r}")
    config = BevEncoderConfig.from_dict({**config.to_dict(), "bev_channels": len(config.semantic_classes)})
    agent_frames = load_split_table(dataset_dir, "agent_frames")
    out_dir = cache_dir(dataset_dir, name)
    channels = len(config.semantic_classes)
    shape = (len(agent_frames), channels, config.bev_height, config.bev_width)
    identity = {
        "format_version": CACHE_FORMAT_VERSION,
        "rows": len(agent_frames),
        "dataset_fingerprint": getattr(agent_frames, "_fingerprint", None),
        "encoder_config": config.to_diff_dict(),
        "encoder_weights_sha256": f"visible-ground-truth(min_points={min_points}"
        + (", true poses)" if true_poses else ")"),
        "modality": "lidar",
        "shape": list(shape),
    }
    fingerprint = cache_fingerprint(json.loads(json.dumps(identity)))
    if (out_dir / "cache.json").is_file() and (out_dir / "features.npy").is_file():
        existing = cache_fingerprint(json.loads((out_dir / "cache.json").read_text()))
        if existing == fingerprint:
            return out_dir
        raise FileExistsError(
            f"{out_dir} holds a feature cache of fingerprint {existing}, and this one has {fingerprint}: delete "
            "it or choose another name"
        )
    columns = ("episode_id", "frame_index", "vehicle_boxes", "vehicle_ids", "vehicle_classes")
    frames = load_split_table(dataset_dir, "frames").select_columns(list(columns))[:]
    vehicles = {
        (int(e), int(t)): (np.asarray(b, np.float64).reshape(-1, 7), np.asarray(i, np.int64), list(c))
        for e, t, b, i, c in zip(*(frames[name] for name in columns), strict=True)
    }
    columns = ("episode_id", "static_boxes", "static_ids", "static_classes")
    episodes = load_split_table(dataset_dir, "episodes").select_columns(list(columns))[:]
    statics = {
        int(e): (np.asarray(b, np.float64).reshape(-1, 7), np.asarray(i, np.int64), list(c))
        for e, b, i, c in zip(*(episodes[name] for name in columns), strict=True)
    }
    partial = out_dir.with_name(out_dir.name + ".partial")
    shutil.rmtree(partial, ignore_errors=True)
    partial.mkdir(parents=True)
    features = np.lib.format.open_memmap(partial / "features.npy", mode="w+", dtype=np.float16, shape=shape)
    table = agent_frames.select_columns(
        ["episode_id", "frame_index", "vehicle_id", "pose_true", "lidar_object_ids"]
    ).with_format("numpy")  # fmt: skip
    one_hot = np.eye(channels, dtype=np.float16)
    bar = tqdm(total=len(agent_frames), desc=f"visible ground truth -> {name}", disable=not progress, unit="frame")
    for begin in range(0, len(agent_frames), batch_size):
        rows = table[begin : begin + batch_size]
        for k in range(len(rows["episode_id"])):
            episode, t = int(rows["episode_id"][k]), int(rows["frame_index"][k])
            class_map = visible_class_map(
                rows["pose_true"][k], int(rows["vehicle_id"][k]),
                _seen_ids(rows["lidar_object_ids"][k], min_points), vehicles[(episode, t)], statics[episode],
                config,
            )  # fmt: skip
            features[begin + k] = one_hot[class_map].transpose(2, 0, 1)
        bar.update(len(rows["episode_id"]))
    bar.close()
    features.flush()
    del features
    keys = agent_frames.select_columns(["key"])["key"]
    atomic_write_text(partial / "index.json", json.dumps({str(k): i for i, k in enumerate(keys)}))
    meta = FramesMeta.from_agent_frames(agent_frames).as_columns()
    if true_poses:
        meta["pose"] = np.asarray(agent_frames.select_columns(["pose_true"]).with_format("numpy")[:]["pose_true"])
    np.savez(partial / "meta.npz", **meta)
    config.to_json_file(str(partial / "config.json"))
    record = {
        **identity, "fingerprint": fingerprint,
        "encoder": f"visible ground truth, >= {min_points} LiDAR points" + (", true poses" if true_poses else ""),
        "dtype": "float16",
    }  # fmt: skip
    atomic_write_json(partial / "cache.json", record, indent=2)
    os.replace(partial, out_dir)
    return out_dir
