"""One episode end to end: town, traffic, radio + LiDAR per frame (radio variant), then all cameras in one pass.

Order (see `cameras.py`): Mitsuba variants are never switched per frame. Every frame's radio solve, obstruction
ray test and LiDAR sweeps run in Sionna's `llvm_ad_mono_polarized` scene; the cameras are rendered afterwards by a
persistent `llvm_ad_rgb` scene in chunks of frames (two variant switches per chunk).
"""

from __future__ import annotations

import contextlib
import io
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from ..geometry import pose_to_matrix
from .config import SimulationConfig
from .evidence import object_point_counts, window_points
from .labels import compute_labels
from .town import Town, build_town
from .traffic import TrafficFrames, simulate_traffic
from .weather import weather_config

CAMERA_CHUNK_FRAMES = 20


@dataclass
class EpisodeResult:
    """Rows of one episode in the dataset layout (docs/data_format.md) plus its statistics.

    Attributes:
        episode: the `episodes` row.
        frames: `frames` rows, one per frame.
        agent_frames: `agent_frames` rows, one per (frame, agent).
        stats: timings (s) per stage, visibility counts, distances.
    """

    episode: dict[str, Any]
    frames: list[dict[str, Any]]
    agent_frames: list[dict[str, Any]]
    stats: dict[str, Any] = field(default_factory=dict)


class StageClock:
    """Wall and process-CPU seconds per stage (CPU time is robust to other load on a shared machine)."""

    def __init__(self) -> None:
        self.wall: dict[str, float] = {}
        self.cpu: dict[str, float] = {}
        self._open: dict[str, tuple[float, float]] = {}

    def start(self, stage: str) -> None:
        self._open[stage] = (time.perf_counter(), time.process_time())

    def stop(self, stage: str) -> None:
        wall, cpu = self._open.pop(stage)
        self.wall[stage] = self.wall.get(stage, 0.0) + time.perf_counter() - wall
        self.cpu[stage] = self.cpu.get(stage, 0.0) + time.process_time() - cpu

    @contextlib.contextmanager
    def __call__(self, stage: str) -> Iterator[None]:
        self.start(stage)
        try:
            yield
        finally:
            self.stop(stage)


def _png(image: np.ndarray) -> bytes:
    from PIL import Image

    buffer = io.BytesIO()
    Image.fromarray(image).save(buffer, format="PNG", optimize=False, compress_level=6)
    return buffer.getvalue()


def _true_poses(traffic: TrafficFrames) -> np.ndarray:
    """`[T, A, 6]` true agent poses: footprint centre on the ground, yaw of the box."""
    boxes = traffic.boxes[:, traffic.agent_vehicle_index]  # [T, A, 7]
    poses = np.zeros(boxes.shape[:2] + (6,), dtype=np.float64)
    poses[..., 0:2] = boxes[..., 0:2]
    poses[..., 5] = boxes[..., 6]
    return poses


def _noisy_poses(config: SimulationConfig, episode_index: int, poses: np.ndarray) -> np.ndarray:
    noise = config.noise
    rng = config.rng(episode_index, "pose")
    std = np.array(
        [noise.position_std_m, noise.position_std_m, noise.height_std_m]
        + [np.radians(noise.roll_pitch_std_deg)] * 2
        + [np.radians(noise.yaw_std_deg)]
    )
    return poses + rng.normal(size=poses.shape) * std


def _class_of(object_id: int, town: Town, traffic: TrafficFrames) -> str:
    if object_id < 0:
        return ""
    if object_id >= 10000:
        return town.static_classes[int(np.flatnonzero(town.static_ids == object_id)[0])]
    return traffic.vehicle_classes[int(np.flatnonzero(traffic.vehicle_ids == object_id)[0])]


def simulate_episode(
    config: SimulationConfig, episode_index: int, render_cameras: bool = True
) -> EpisodeResult:
    """Simulate episode `episode_index` of `config` (a pure function of both).

    Args:
        config: the dataset configuration.
        episode_index: 0 .. num_episodes - 1.
        render_cameras: False skips the renderer (images are then empty lists), for radio-only uses.

    Returns:
        The episode's rows and statistics.
    """
    from .lidar import ShapeIdTable, cast_lidar, sensor_height_for
    from .radio import RadioLink
    from .scene import build_episode_scene, segment_obstructions

    if not 0 <= episode_index < config.num_episodes:
        raise ValueError(f"episode_index must be in 0..{config.num_episodes - 1}, got {episode_index}")
    clock = StageClock()
    weather_name = config.episode_weathers()[episode_index]
    weather = weather_config(weather_name)
    family = config.episode_families()[episode_index]
    town_config, traffic_config = config.episode_components(episode_index)
    num_frames = config.num_frames

    with clock("traffic"):
        town = build_town(town_config, config.rng(episode_index, "town"))
        traffic = simulate_traffic(town, traffic_config, num_frames, config.rng(episode_index, "traffic"))

    with clock("scene"):
        radio_scene = build_episode_scene(
            town, traffic.boxes[0], traffic.vehicle_ids, config.radio.frequency_hz
        )
        link = RadioLink(radio_scene.scene, config.radio, town.rsu_position, weather.rain_rate_mm_h)
        id_table = ShapeIdTable(radio_scene.mi_scene, radio_scene.triangle_ids, config.lidar)

    agents = traffic.agent_vehicle_index
    num_agents = len(agents)
    poses_true = _true_poses(traffic)
    poses_measured = _noisy_poses(config, episode_index, poses_true)
    # the one definition of frames (float64: these matrices place the LiDAR points in the world)
    T_world_agents = pose_to_matrix(torch.as_tensor(poses_true, dtype=torch.float64)).numpy()  # [T, A, 4, 4]
    heights = [sensor_height_for(float(traffic.boxes[0, v, 5]), config.lidar) for v in agents]
    share_rng = config.rng(episode_index, "share")

    radio_rows, lidar_rows, shared = [], [], np.ones((num_frames, num_agents), dtype=bool)
    for t in range(num_frames):
        with clock("scene"):
            radio_scene.move_vehicles(traffic.boxes[t])
        clock.start("radio")
        result = link.solve(traffic.ego_antenna[t])
        obstruction, obstruction_class = -1, ""
        if not result.los:
            hits = segment_obstructions(radio_scene, town.rsu_position, traffic.ego_antenna[t])
            vehicles = [h for h in hits if 0 <= h < 10000]
            if hits:
                obstruction = (vehicles or hits)[0]  # a vehicle when one is on the segment
                obstruction_class = _class_of(obstruction, town, traffic)
        radio_rows.append((result, obstruction, obstruction_class))
        clock.stop("radio")

        clock.start("lidar")
        frame_lidar = []
        for a, v in enumerate(agents):
            points, ids = cast_lidar(
                radio_scene.mi_scene,
                T_world_agents[t, a],
                id_table,
                config.lidar,
                weather,
                config.rng(episode_index, "lidar", t, a),
                mount_height_m=heights[a],
                self_object_id=int(traffic.vehicle_ids[v]),
            )
            frame_lidar.append((points, ids))
            if a > 0:
                distance = np.linalg.norm(poses_true[t, a, :2] - town.rsu_position[:2])
                dropped = share_rng.random() < config.noise.packet_drop
                shared[t, a] = distance <= config.noise.share_range_m and not dropped
        lidar_rows.append(frame_lidar)
        clock.stop("lidar")

    # Cameras: one persistent RGB scene, rendered in chunks (variant switched twice per chunk, never per frame).
    images = None
    camera_names: list[str] = []
    intrinsics = np.zeros((0, 3, 3), dtype=np.float32)
    extrinsics = np.zeros((num_agents, 0, 4, 4), dtype=np.float32)
    if render_cameras:
        from .cameras import CameraRig

        clock.start("cameras")
        rig = CameraRig(
            town.static_boxes,
            town.static_classes,
            traffic.boxes[0],
            traffic.vehicle_classes,
            agents,
            config.cameras,
            weather,
            seed=int(config.rng(episode_index, "cameras").integers(2**31)),
        )
        camera_names = rig.config.camera_names
        intrinsics = np.repeat(rig.intrinsics[None], len(camera_names), axis=0)
        extrinsics = rig.extrinsics
        images = []
        for chunk in range(0, num_frames, CAMERA_CHUNK_FRAMES):
            stop = min(num_frames, chunk + CAMERA_CHUNK_FRAMES)
            rendered = rig.render_episode(traffic.boxes[chunk:stop], T_world_agents[chunk:stop])
            clock.stop("cameras")
            with clock("encode"):
                images.extend([[[_png(view) for view in agent] for agent in frame] for frame in rendered])
            clock.start("cameras")
        clock.stop("cameras")

    labels = compute_labels(
        np.array([r.los for r, _, _ in radio_rows]),
        np.array([r.rx_power_dbm for r, _, _ in radio_rows]),
        np.array([o for _, o, _ in radio_rows]),
        [c for _, _, c in radio_rows],
        config.radio.availability_threshold_dbm,
        config.blockage_horizon,
    )

    # Who saw the object that decides each question (evidence.py): the obstruction at t (LoS, availability) and
    # the future blocker (blockage positives).
    counts = [[object_point_counts(ids) for _, ids in frame] for frame in lidar_rows]
    window = config.evidence_window_frames
    obstruction_ids = np.array([o if not r.los else -1 for r, o, _ in radio_rows], dtype=np.int64)
    blocker_ids = np.where(labels.blockage == 1, labels.blocker_id, -1)
    obstruction_ego, obstruction_helper = window_points(counts, shared, obstruction_ids, window)
    blocker_ego, blocker_helper = window_points(counts, shared, blocker_ids, window)

    frames = []
    for t, (result, _, _) in enumerate(radio_rows):
        frames.append(
            {
                "key": f"{episode_index}/{t}",
                "episode_id": episode_index,
                "frame_index": t,
                "time_s": t / 10.0,
                "weather": weather_name,
                "rx_power_dbm": result.rx_power_dbm,
                "los": bool(result.los),
                "num_paths": result.num_paths,
                "path_summary": result.path_summary,
                "label_los": int(labels.los[t]),
                "label_available": int(labels.available[t]),
                "label_blockage": int(labels.blockage[t]),
                "blocker_id": int(labels.blocker_id[t]),
                "blocker_class": labels.blocker_class[t],
                "steps_to_blockage": int(labels.steps_to_blockage[t]),
                "obstruction_id": int(radio_rows[t][1]),
                "obstruction_class": radio_rows[t][2],
                "family": family,
                "obstruction_ego_points": int(obstruction_ego[t]),
                "obstruction_helper_points": int(obstruction_helper[t]),
                "blocker_ego_points": int(blocker_ego[t]),
                "blocker_helper_points": int(blocker_helper[t]),
                "vehicle_boxes": traffic.boxes[t].astype(np.float32),
                "vehicle_ids": traffic.vehicle_ids,
                "vehicle_classes": traffic.vehicle_classes,
                "rsu_antenna_position": town.rsu_position.astype(np.float32),
                "ego_antenna_position": traffic.ego_antenna[t].astype(np.float32),
            }
        )
    agent_frames = []
    for t in range(num_frames):
        for a, v in enumerate(agents):
            points, ids = lidar_rows[t][a]
            agent_frames.append(
                {
                    "key": f"{episode_index}/{t}/{a}",
                    "episode_id": episode_index,
                    "frame_index": t,
                    "agent_index": a,
                    "vehicle_id": int(traffic.vehicle_ids[v]),
                    "weather": weather_name,
                    "pose": poses_measured[t, a].astype(np.float32),
                    "pose_true": poses_true[t, a].astype(np.float32),
                    "shared": bool(shared[t, a]),
                    "images": [{"bytes": b, "path": None} for b in images[t][a]]
                    if images is not None
                    else [],
                    "camera_names": camera_names,
                    "intrinsics": intrinsics,
                    "extrinsics": extrinsics[a],
                    "lidar_points": points,
                    "lidar_object_ids": ids,
                }
            )
    episode = {
        "episode_id": episode_index,
        "weather": weather_name,
        "family": family,
        "seed": config.seed,
        "num_frames": num_frames,
        "num_agents": num_agents,
        "static_boxes": town.static_boxes,
        "static_ids": town.static_ids,
        "static_classes": town.static_classes,
        "static_materials": town.static_materials,
        "rsu_position": town.rsu_position.astype(np.float32),
        "carrier_frequency_hz": config.radio.frequency_hz,
        "tx_power_dbm": config.radio.tx_power_dbm,
        "tx_gain_dbi": config.radio.tx_gain_dbi,
        "rx_gain_dbi": config.radio.rx_gain_dbi,
        "availability_threshold_dbm": config.radio.availability_threshold_dbm,
    }
    stats = _episode_stats(traffic, town, labels, lidar_rows, shared, config)
    stats["family"] = family
    stats["timings_s"] = clock.wall
    stats["cpu_s"] = clock.cpu
    return EpisodeResult(episode, frames, agent_frames, stats)


def _episode_stats(traffic, town, labels, lidar_rows, shared, config: SimulationConfig) -> dict[str, Any]:
    """Visibility of blockers, RSU-ego distances, label counts (all JSON-able)."""
    events = []
    for t in np.flatnonzero(labels.blockage == 1):
        blocker = int(labels.blocker_id[t])
        if not 0 <= blocker < 10000:
            events.append({"frame": int(t), "blocker": blocker, "vehicle": False})
            continue
        ego_sees = bool(np.any(lidar_rows[t][0][1] == blocker))
        helper_sees = any(
            bool(shared[t, a]) and bool(np.any(lidar_rows[t][a][1] == blocker))
            for a in range(1, len(lidar_rows[t]))
        )
        events.append(
            {"frame": int(t), "blocker": blocker, "vehicle": True, "ego": ego_sees, "helper": helper_sees}
        )
    offset = traffic.ego_antenna[:, :2] - town.rsu_position[:2]
    yaw = traffic.boxes[:, 0, 6]
    # RSU in the ego frame: the BEV grid covers |x|, |y| <= bev_range_m.
    local_x = -(offset[:, 0] * np.cos(yaw) + offset[:, 1] * np.sin(yaw))
    local_y = -(-offset[:, 0] * np.sin(yaw) + offset[:, 1] * np.cos(yaw))
    return {
        "blockage_events": events,
        "max_rsu_ego_distance_m": float(np.linalg.norm(offset, axis=1).max()),
        "frames_rsu_outside_bev": int(
            np.sum((np.abs(local_x) > config.bev_range_m) | (np.abs(local_y) > config.bev_range_m))
        ),
        "labels": {
            "los": [int(np.sum(labels.los == 0)), int(np.sum(labels.los == 1))],
            "availability": [int(np.sum(labels.available == 0)), int(np.sum(labels.available == 1))],
            "blockage": [int(np.sum(labels.blockage == 0)), int(np.sum(labels.blockage == 1))],
        },
    }
