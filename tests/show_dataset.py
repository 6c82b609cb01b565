"""A small dataset folder in the layout of docs/data_format.md (`episodes`, `frames`, `agent_frames`) for `show`.

One episode, a street with two buildings, an ego, a helper and a bus that blocks the RSU link at frames 4..5.
Camera images are flat colours so a test can find them in the PNG.
"""

from __future__ import annotations

from pathlib import Path

import datasets
import numpy as np
import PIL.Image
from datasets import Features, Image, List, Value

EGO_FRONT_COLOR = (250, 0, 250)  # magenta: the ego's front view
NUM_FRAMES = 8

AGENT_FEATURES = Features(
    {
        "key": Value("string"), "episode_id": Value("int32"), "frame_index": Value("int32"),
        "agent_index": Value("int32"), "vehicle_id": Value("int32"), "weather": Value("string"),
        "pose": List(Value("float32"), length=6), "pose_true": List(Value("float32"), length=6),
        "shared": Value("bool"), "images": List(Image()), "camera_names": List(Value("string")),
        "intrinsics": List(List(List(Value("float32"), length=3), length=3)),
        "extrinsics": List(List(List(Value("float32"), length=4), length=4)),
        "lidar_points": List(List(Value("float32"), length=4)), "lidar_object_ids": List(Value("int32")),
    }
)  # fmt: skip
FRAME_FEATURES = Features(
    {
        "key": Value("string"), "episode_id": Value("int32"), "frame_index": Value("int32"),
        "time_s": Value("float32"), "weather": Value("string"), "rx_power_dbm": Value("float32"),
        "los": Value("bool"), "num_paths": Value("int32"), "path_summary": Value("string"),
        "label_los": Value("int32"), "label_available": Value("int32"), "label_blockage": Value("int32"),
        "blocker_id": Value("int32"), "blocker_class": Value("string"), "steps_to_blockage": Value("int32"),
        "obstruction_id": Value("int32"), "obstruction_class": Value("string"),
        "vehicle_boxes": List(List(Value("float32"), length=7)), "vehicle_ids": List(Value("int32")),
        "vehicle_classes": List(Value("string")),
        "rsu_antenna_position": List(Value("float32"), length=3),
        "ego_antenna_position": List(Value("float32"), length=3),
    }
)  # fmt: skip
EPISODE_FEATURES = Features(
    {
        "episode_id": Value("int32"), "split": Value("string"), "weather": Value("string"), "seed": Value("int64"),
        "num_frames": Value("int32"), "static_boxes": List(List(Value("float32"), length=7)),
        "static_ids": List(Value("int32")), "static_classes": List(Value("string")),
        "rsu_position": List(Value("float32"), length=3), "carrier_frequency_hz": Value("float64"),
        "tx_power_dbm": Value("float32"), "tx_gain_dbi": Value("float32"), "rx_gain_dbi": Value("float32"),
        "availability_threshold_dbm": Value("float32"),
    }
)  # fmt: skip


def build_show_dataset(root: str | Path) -> Path:
    """Write the three tables under `root`; frames 4 and 5 are NLoS, frames 1..3 are 'about to be blocked'."""
    root = Path(root)
    rsu = [0.0, 20.0, 6.5]
    static = [[-25.0, 25.0, 10.0, 20.0, 20.0, 20.0, 0.0], [25.0, 25.0, 8.0, 20.0, 20.0, 16.0, 0.3]]
    episodes = [{
        "episode_id": 0, "split": "test", "weather": "noon", "seed": 7, "num_frames": NUM_FRAMES,
        "static_boxes": static, "static_ids": [10000, 10001], "static_classes": ["building", "building"],
        "rsu_position": rsu, "carrier_frequency_hz": 28e9, "tx_power_dbm": 30.0, "tx_gain_dbi": 10.0,
        "rx_gain_dbi": 0.0, "availability_threshold_dbm": -80.0,
    }]  # fmt: skip
    frames, agents = [], []
    for t in range(NUM_FRAMES):
        ego = [-30.0 + 4.0 * t, -2.5, 0.75, 4.5, 1.8, 1.5, 0.0]
        helper = [-45.0 + 4.0 * t, -2.5, 1.0, 5.2, 2.0, 2.0, 0.0]
        bus = [20.0 - 6.0 * t, 2.5, 1.6, 12.0, 2.6, 3.2, np.pi]
        los = t not in (4, 5)
        power = -62.0 - t if los else -95.0
        blockage = 1 if t in (1, 2, 3) else (0 if t in (0, 6) else -1)
        frames.append({
            "key": f"0/{t}", "episode_id": 0, "frame_index": t, "time_s": t / 10, "weather": "noon",
            "rx_power_dbm": power, "los": los, "num_paths": 3, "path_summary": "[]", "label_los": int(los),
            "label_available": int(power >= -80), "label_blockage": blockage,
            "blocker_id": 2 if blockage == 1 else -1, "blocker_class": "bus" if blockage == 1 else "",
            "steps_to_blockage": 4 - t if blockage == 1 else -1, "obstruction_id": -1 if los else 2,
            "obstruction_class": "" if los else "bus", "vehicle_boxes": [ego, helper, bus],
            "vehicle_ids": [0, 1, 2], "vehicle_classes": ["car", "van", "bus"], "rsu_antenna_position": rsu,
            "ego_antenna_position": [ego[0], ego[1], 1.6],
        })  # fmt: skip
        for agent_index, (vehicle_id, box) in enumerate(((0, ego), (1, helper))):
            colors = [EGO_FRONT_COLOR, (0, 200, 0), (0, 0, 200)] if agent_index == 0 else [(90, 90, 90)] * 3
            images = [PIL.Image.fromarray(np.full((24, 24, 3), c, dtype=np.uint8)) for c in colors]
            pose = [box[0], box[1], 0.0, 0.0, 0.0, box[6]]
            agents.append({
                "key": f"0/{t}/{agent_index}", "episode_id": 0, "frame_index": t, "agent_index": agent_index,
                "vehicle_id": vehicle_id, "weather": "noon", "pose": pose, "pose_true": pose,
                "shared": agent_index == 0 or t % 2 == 0, "images": images,
                "camera_names": ["front", "front_left", "front_right"], "intrinsics": [np.eye(3).tolist()] * 3,
                "extrinsics": [np.eye(4).tolist()] * 3, "lidar_points": [[1.0, 0.0, 0.0, 0.5]],
                "lidar_object_ids": [-1],
            })  # fmt: skip
    datasets.Dataset.from_list(episodes, features=EPISODE_FEATURES).save_to_disk(str(root / "episodes"))
    datasets.Dataset.from_list(frames, features=FRAME_FEATURES).save_to_disk(str(root / "frames"))
    datasets.Dataset.from_list(agents, features=AGENT_FEATURES).save_to_disk(str(root / "agent_frames"))
    return root
