"""A real `smoke` dataset with a BEV feature cache, built once per test process.

`bev-connector simulate --preset smoke` (the real ray tracer, LiDAR and renderer; shortened to a few frames), then
a small randomly initialised (seeded) BEV encoder is saved and run over it with `bev-connector encode`. A random
encoder is enough here: these tests check plumbing, frozen weights and checkpoints, not what the features mean.
The smoke preset has one episode, so only the `train` split has samples.
"""

from __future__ import annotations

import functools
import os
import subprocess
import sys
from pathlib import Path

SMOKE_FRAMES = 8
CACHE_NAME = "tiny"
ENCODER = dict(
    bev_channels=8, bev_height=32, bev_width=32, bev_range_m=64.0, camera_backbone_channels=[8, 8], camera_channels=8,
    num_depth_bins=8, lidar_point_channels=8, lidar_channels=8, lidar_num_convs=1, bev_backbone_layers=1,
    head_channels=8,
)  # fmt: skip


def _cli(*args: str) -> None:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    done = subprocess.run(
        [sys.executable, "-m", "bev_connector.cli", *args], env=env, capture_output=True, text=True
    )
    if done.returncode:
        raise RuntimeError(
            f"bev-connector {' '.join(args)} failed:\n{done.stdout[-2000:]}\n{done.stderr[-4000:]}"
        )


@functools.cache
def smoke_dataset(root: str) -> Path:
    """Simulate + encode into `root/smoke` (once per process) and return the dataset folder."""
    import torch

    from bev_connector.encoder import BevEncoder, BevEncoderConfig

    folder = Path(root) / "smoke"
    _cli(
        "simulate", "--preset", "smoke", "--frames", str(SMOKE_FRAMES), "--out", str(folder), "--no-progress"
    )
    encoder_dir = Path(root) / "smoke_encoder"
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        BevEncoder(BevEncoderConfig(**ENCODER)).save_pretrained(encoder_dir)
    _cli("encode", str(folder), "--encoder", str(encoder_dir), "--name", CACHE_NAME)
    return folder
