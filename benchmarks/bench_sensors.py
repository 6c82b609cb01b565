"""Time per frame of the sensors on a procedural town: LiDAR of 6 vehicles and 18 camera views, per weather.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_sensors.py [--frames 20] [--size 128] [--spp 8]

The LiDAR runs on the episode's Sionna RT scene (radio variant) after the vehicles are moved (the move is timed
apart); the cameras render all frames in one `CameraRig.render_episode` pass (one variant switch per episode).
Prints one JSON line per weather and a summary. Wall time (`*_ms_per_frame`) depends on what else runs on the
machine; process CPU time (`*_cpu_ms_per_frame`, all of Dr.Jit's threads) is the work itself, and on an idle
machine with 2 cores the wall time is about half of it.
"""

from __future__ import annotations

import argparse
import json
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from bev_connector.sim.cameras import CameraConfig, CameraRig  # noqa: E402
from bev_connector.sim.lidar import LidarConfig, ShapeIdTable, cast_lidar, sensor_height_for  # noqa: E402
from bev_connector.sim.scene import build_episode_scene  # noqa: E402
from bev_connector.sim.town import TownConfig, build_town  # noqa: E402
from bev_connector.sim.traffic import TrafficConfig, simulate_traffic  # noqa: E402
from bev_connector.sim.weather import WEATHERS, weather_config  # noqa: E402


def agent_poses(boxes: np.ndarray, agent_index: np.ndarray) -> np.ndarray:
    """`[T, A, 4, 4]` T_world_agent from the agents' boxes (origin on the ground under the box centre)."""
    frames, agents = boxes.shape[0], len(agent_index)
    poses = np.tile(np.eye(4), (frames, agents, 1, 1))
    yaw = boxes[:, agent_index, 6]
    poses[..., 0, 0], poses[..., 0, 1] = np.cos(yaw), -np.sin(yaw)
    poses[..., 1, 0], poses[..., 1, 1] = np.sin(yaw), np.cos(yaw)
    poses[..., 0, 3], poses[..., 1, 3] = boxes[:, agent_index, 0], boxes[:, agent_index, 1]
    return poses


def bench_weather(name: str, frames: int, camera: CameraConfig, lidar: LidarConfig, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    town = build_town(TownConfig(), rng)
    traffic = simulate_traffic(town, TrafficConfig(), frames, rng)
    weather = weather_config(name)
    agents = traffic.agent_vehicle_index
    poses = agent_poses(traffic.boxes, agents)
    scene = build_episode_scene(town, traffic.boxes[0], traffic.vehicle_ids, 28e9)
    table = ShapeIdTable(scene.mi_scene, scene.triangle_ids, lidar)
    heights = [sensor_height_for(traffic.boxes[0, a, 5], lidar) for a in agents]
    lidar_rng = np.random.default_rng(seed)
    move_s, lidar_s, lidar_cpu, points = 0.0, 0.0, 0.0, 0
    for t in range(frames + 3):  # 3 warm-up frames (kernel compilation), not timed
        frame = min(t, frames - 1)
        start = time.perf_counter()
        scene.move_vehicles(traffic.boxes[frame])
        moved, moved_cpu = time.perf_counter(), time.process_time()
        for a, vehicle in enumerate(agents):
            cloud, _ = cast_lidar(scene.mi_scene, poses[frame, a], table, lidar, weather, lidar_rng,
                                  heights[a], int(traffic.vehicle_ids[vehicle]))  # fmt: skip
            points += len(cloud) if t >= 3 else 0
        if t >= 3:
            move_s += moved - start
            lidar_s += time.perf_counter() - moved
            lidar_cpu += time.process_time() - moved_cpu
    start = time.perf_counter()
    rig = CameraRig(town.static_boxes, town.static_classes, traffic.boxes[0], traffic.vehicle_classes, agents,
                    camera, weather, seed=seed)  # fmt: skip
    build_s = time.perf_counter() - start
    rig.render_episode(traffic.boxes[:2], poses[:2])  # warm-up: kernel compilation
    start, start_cpu = time.perf_counter(), time.process_time()
    images = rig.render_episode(traffic.boxes, poses)
    camera_s, camera_cpu = time.perf_counter() - start, time.process_time() - start_cpu
    return {
        "weather": name,
        "frames": frames,
        "agents": len(agents),
        "views": int(np.prod(images.shape[1:3])),
        "image": f"{camera.width}x{camera.height}@{camera.spp}spp",
        "lidar_rays_per_agent": lidar.beams * lidar.azimuths,
        "lidar_points_per_agent": round(points / frames / len(agents)),
        "move_vehicles_ms_per_frame": round(1e3 * move_s / frames, 2),
        "lidar_ms_per_frame": round(1e3 * lidar_s / frames, 1),
        "lidar_cpu_ms_per_frame": round(1e3 * lidar_cpu / frames, 1),
        "camera_rig_build_s": round(build_s, 2),
        "cameras_ms_per_frame": round(1e3 * camera_s / frames, 1),
        "cameras_cpu_ms_per_frame": round(1e3 * camera_cpu / frames, 1),
        "load_average_1min": round(os.getloadavg()[0], 2),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--frames", type=int, default=20)
    parser.add_argument("--size", type=int, default=128)
    parser.add_argument("--spp", type=int, default=4)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--weathers", nargs="+", default=list(WEATHERS))
    args = parser.parse_args()
    camera = CameraConfig(width=args.size, height=args.size, spp=args.spp)
    results = [bench_weather(w, args.frames, camera, LidarConfig(), args.seed) for w in args.weathers]
    for result in results:
        print(json.dumps(result))
    print(json.dumps({
        "threads": os.environ.get("OMP_NUM_THREADS"), "cpus": os.cpu_count(),
        "mean_lidar_ms_per_frame": round(float(np.mean([r["lidar_ms_per_frame"] for r in results])), 1),
        "mean_cameras_ms_per_frame": round(float(np.mean([r["cameras_ms_per_frame"] for r in results])), 1),
    }))  # fmt: skip


if __name__ == "__main__":
    main()
