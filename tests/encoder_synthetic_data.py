"""A tiny dataset folder with the tables and Features of docs/data_format.md, for the encoder's tests.

The sensor columns use the simulator's declared feature types (`bev_connector.sim.writer.features`).

Geometry is consistent (boxes, poses, LiDAR points sampled on the boxes in each agent's frame); images are
seeded noise (the tests check plumbing and geometry, not what a camera learns).
"""

from __future__ import annotations

from pathlib import Path

import datasets
import numpy as np
import PIL.Image
from datasets import Array2D, Features

from bev_connector.encoder.grid import pose_to_matrix
from bev_connector.sim.writer import features

IMAGE_SIZE = 32
NUM_CAMERAS = 3

# The simulator's own declared features, so the synthetic rows cannot drift from the real layout.
AGENT_FRAME_FEATURES = features()[0]


def camera_rig(image_size: int = IMAGE_SIZE) -> tuple[np.ndarray, np.ndarray]:
    """`K [3, 3, 3]` and `T_agent_camera [3, 4, 4]` of front, front-left (+60°) and front-right (-60°) views."""
    f = image_size / 2 / np.tan(np.radians(35))
    K = np.array([[f, 0, image_size / 2], [0, f, image_size / 2], [0, 0, 1]], np.float32)
    # camera axes in the agent frame for a camera looking along +x: x_cam = -y, y_cam = -z, z_cam = +x
    base = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], np.float64)
    extrinsics = []
    for yaw in (0.0, np.radians(60), np.radians(-60)):
        c, s = np.cos(yaw), np.sin(yaw)
        T = np.eye(4)
        T[:3, :3] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ base
        T[:3, 3] = (1.0, 0.0, 1.8)
        extrinsics.append(T)
    return np.stack([K] * NUM_CAMERAS), np.stack(extrinsics).astype(np.float32)


def _points_on_box(box: np.ndarray, rng: np.random.Generator, n: int) -> np.ndarray:
    cx, cy, cz, length, width, height, yaw = box
    local = (rng.random((n, 3)) - 0.5) * (length, width, height)
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack(
        [cx + c * local[:, 0] - s * local[:, 1], cy + s * local[:, 0] + c * local[:, 1], cz + local[:, 2]], 1
    )


def build_dataset(
    root: str | Path, num_episodes: int = 2, num_frames: int = 4, num_agents: int = 3, seed: int = 0
) -> Path:
    """Write `agent_frames/`, `frames/`, `episodes/` under `root`; returns `root`."""
    rng = np.random.default_rng(seed)
    K, T = camera_rig()
    agent_rows, frame_rows, episode_rows = [], [], []
    classes = ["car", "van", "truck", "bus", "car"]
    for episode in range(num_episodes):
        weather = ("noon", "night", "rain")[episode % 3]
        static = np.array(
            [[30.0, 25.0, 5.0, 12.0, 10.0, 10.0, 0.3], [-20.0, -30.0, 4.0, 15.0, 8.0, 8.0, 0.0]]
        )
        episode_rows.append(
            {
                "episode_id": episode, "split": ("train", "test")[episode % 2], "weather": weather,
                "seed": seed, "num_frames": num_frames, "static_boxes": static.astype(np.float32).tolist(),
                "static_ids": [10000, 10001], "static_classes": ["building", "building"],
            }
        )  # fmt: skip
        start = rng.uniform(-20, 20, (len(classes), 2))
        for frame in range(num_frames):
            boxes = np.zeros((len(classes), 7))
            boxes[:, :2] = start + frame * np.array([2.0, 0.5])
            boxes[:, 3:6] = [
                (4.5, 1.8, 1.5),
                (5.2, 2.0, 2.0),
                (8.0, 2.5, 3.2),
                (12.0, 2.6, 3.2),
                (4.5, 1.8, 1.5),
            ]
            boxes[:, 2] = boxes[:, 5] / 2
            boxes[:, 6] = 0.2 * episode
            frame_rows.append(
                {
                    "key": f"{episode}/{frame}", "episode_id": episode, "frame_index": frame, "weather": weather,
                    "vehicle_boxes": boxes.astype(np.float32).tolist(), "vehicle_ids": list(range(len(classes))),
                    "vehicle_classes": classes,
                }
            )  # fmt: skip
            world_points = np.concatenate(
                [_points_on_box(b, rng, 60) for b in np.concatenate([static, boxes])]
            )
            for agent in range(num_agents):
                pose = np.array([*boxes[agent, :2], 0.0, 0.0, 0.0, boxes[agent, 6]])
                T_agent_world = np.linalg.inv(pose_to_matrix(pose))
                local = world_points @ T_agent_world[:3, :3].T + T_agent_world[:3, 3]
                ground = np.concatenate([rng.uniform(-40, 40, (100, 2)), np.zeros((100, 1))], axis=1)
                lidar = np.concatenate([local, ground])
                lidar = np.concatenate([lidar, rng.random((len(lidar), 1))], axis=1).astype(np.float32)
                images = [
                    PIL.Image.fromarray(rng.integers(0, 256, (IMAGE_SIZE, IMAGE_SIZE, 3), dtype=np.uint8))
                    for _ in range(NUM_CAMERAS)
                ]
                agent_rows.append(
                    {
                        "key": f"{episode}/{frame}/{agent}", "episode_id": episode, "frame_index": frame,
                        "agent_index": agent, "vehicle_id": agent, "weather": weather,
                        "pose": (pose + rng.normal(0, 0.1, 6) * [1, 1, 0, 0, 0, 0.01]).astype(np.float32).tolist(),
                        "pose_true": pose.astype(np.float32).tolist(),
                        "shared": bool(agent == 0 or (frame + agent) % 3 != 0),
                        "images": images, "camera_names": ["front", "front_left", "front_right"],
                        "intrinsics": K.tolist(), "extrinsics": T.tolist(), "lidar_points": lidar.tolist(),
                        "lidar_object_ids": [0] * len(lidar),
                    }
                )  # fmt: skip
    root = Path(root)
    datasets.Dataset.from_list(agent_rows, features=AGENT_FRAME_FEATURES).save_to_disk(
        str(root / "agent_frames")
    )
    boxes = {"vehicle_boxes": Array2D(shape=(None, 7), dtype="float32")}
    frames = datasets.Dataset.from_list(frame_rows)
    frames.cast(Features({**frames.features, **boxes})).save_to_disk(str(root / "frames"))
    episodes = datasets.Dataset.from_list(episode_rows)
    static = {"static_boxes": Array2D(shape=(None, 7), dtype="float32")}
    episodes.cast(Features({**episodes.features, **static})).save_to_disk(str(root / "episodes"))
    return root
