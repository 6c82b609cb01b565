"""A run killed after its first episode, resumed, keeps that episode and gives the same dataset as one run."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from datasets import load_from_disk
from sim_test_configs import resume_test_config

from bev_connector.sim.runner import generate
from bev_connector.sim.writer import PARTS_DIR, completed_episodes

TESTS = Path(__file__).resolve().parent

_CHILD = """
import sys
sys.path.insert(0, {tests!r})
from sim_test_configs import resume_test_config
from bev_connector.sim.runner import generate
generate(resume_test_config(), {out!r}, progress=False)
"""


def _tables(out: Path) -> dict:
    frames = load_from_disk(str(out / "frames")).to_dict()
    agents = load_from_disk(str(out / "agent_frames")).with_format("numpy")
    samples = {split: data.to_dict() for split, data in load_from_disk(str(out / "samples")).items()}
    return {"frames": frames, "agents": agents, "samples": samples}


def test_killed_run_resumes_to_the_same_dataset(tmp_path):
    config = resume_test_config()
    interrupted = tmp_path / "interrupted"
    child = subprocess.Popen(
        [sys.executable, "-c", _CHILD.format(tests=str(TESTS), out=str(interrupted))],
        env={**os.environ, "OMP_NUM_THREADS": "1"},
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    deadline = time.time() + 240
    while not completed_episodes(interrupted) and time.time() < deadline and child.poll() is None:
        time.sleep(0.05)
    child.send_signal(signal.SIGKILL)
    child.wait()
    finished = completed_episodes(interrupted)
    assert finished == {0}, f"expected exactly episode 0 finished at the kill, got {finished}"
    before = (interrupted / PARTS_DIR / "episode_00000" / "episode.json").stat().st_mtime_ns

    resumed = generate(config, interrupted, progress=False, keep_parts=True)
    assert resumed["status"] == "assembled" and resumed["episodes_run"] == [
        1
    ]  # episode 0 was kept, not redone
    assert (interrupted / PARTS_DIR / "episode_00000" / "episode.json").stat().st_mtime_ns == before
    assert not [p for p in (interrupted / PARTS_DIR).iterdir() if p.name.startswith(".tmp-")]

    reference = tmp_path / "reference"
    assert generate(config, reference, progress=False)["episodes_run"] == [0, 1]
    got, want = _tables(interrupted), _tables(reference)
    assert got["frames"] == want["frames"]  # same seed: identical radio results, labels and geometry
    assert got["samples"] == want["samples"]
    assert len(got["agents"]) == len(want["agents"])
    for a, b in zip(got["agents"], want["agents"], strict=True):
        assert a["key"] == b["key"]
        np.testing.assert_array_equal(a["lidar_points"], b["lidar_points"])
        np.testing.assert_array_equal(a["lidar_object_ids"], b["lidar_object_ids"])
        np.testing.assert_array_equal(a["pose"], b["pose"])
    raw_got = load_from_disk(str(interrupted / "agent_frames")).cast_column("images", _raw_images())
    raw_want = load_from_disk(str(reference / "agent_frames")).cast_column("images", _raw_images())
    assert [[im["bytes"] for im in row] for row in raw_got["images"]] == [
        [im["bytes"] for im in row] for row in raw_want["images"]
    ]

    # a finished dataset is not simulated again
    assert generate(config, reference, progress=False)["status"] == "already complete"


def _raw_images():
    from datasets import Image, Sequence

    return Sequence(Image(decode=False))
