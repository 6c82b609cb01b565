"""Reduced simulator configurations for the tests (real ray tracer and renderer, small sensors)."""

from __future__ import annotations

import numpy as np

from bev_connector.sim.cameras import CameraConfig
from bev_connector.sim.config import SimulationConfig, preset_config
from bev_connector.sim.lidar import LidarConfig
from bev_connector.sim.radio import RadioConfig

TINY_SENSORS = {
    "lidar": LidarConfig(beams=8, azimuths=128),
    "cameras": CameraConfig(width=32, height=24, spp=2),
    "radio": RadioConfig(samples_per_src=10_000),
}


def smoke_test_config() -> SimulationConfig:
    """The smoke preset (one 20-frame episode whose LoS is lost to a truck after 0.2 s) with tiny sensors."""
    return preset_config("smoke", **TINY_SENSORS)


def resume_test_config() -> SimulationConfig:
    """Two short episodes (noon, rain) for the interrupted-run test."""
    return preset_config(
        "smoke", num_episodes=2, num_frames=5, weather_counts={"noon": 1, "rain": 1}, **TINY_SENSORS
    )


def segment_hits_box(start: np.ndarray, end: np.ndarray, box: np.ndarray) -> bool:
    """Does the segment start -> end cross the box `cx, cy, cz, length, width, height, yaw`? (slab test, numpy)"""
    cx, cy, cz, length, width, height, yaw = (float(v) for v in box)
    cos_yaw, sin_yaw = np.cos(yaw), np.sin(yaw)
    to_local = np.array([[cos_yaw, sin_yaw, 0.0], [-sin_yaw, cos_yaw, 0.0], [0.0, 0.0, 1.0]])
    a = to_local @ (np.asarray(start, dtype=np.float64) - [cx, cy, cz])
    b = to_local @ (np.asarray(end, dtype=np.float64) - [cx, cy, cz])
    direction, half = b - a, np.array([length, width, height]) / 2
    t_enter, t_exit = 0.0, 1.0
    for k in range(3):
        if abs(direction[k]) < 1e-12:
            if abs(a[k]) > half[k]:
                return False
            continue
        u0, u1 = sorted(((-half[k] - a[k]) / direction[k], (half[k] - a[k]) / direction[k]))
        t_enter, t_exit = max(t_enter, u0), min(t_exit, u1)
        if t_enter > t_exit:
            return False
    return True
