"""Ego windows for the baseline heads come from the right cache rows."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from bev_connector.encoder.window import FramesMeta
from bev_connector.eval.ego_inputs import ego_windows


def _cache(num_episodes: int = 2, num_frames: int = 5, num_agents: int = 3):
    """Rows in agent_frames order; each map is filled with 100 * episode + 10 * frame + agent."""
    rows = [(e, f, a) for e in range(num_episodes) for f in range(num_frames) for a in range(num_agents)]
    episode, frame, agent = (np.asarray(column) for column in zip(*rows, strict=True))
    features = np.stack([np.full((2, 4, 4), 100 * e + 10 * f + a, dtype=np.float16) for e, f, a in rows])
    meta = FramesMeta(episode, frame, agent, np.zeros((len(rows), 6), np.float32), np.ones(len(rows), bool))
    # BevFeatureCache's documented duck type: `.features` [N, C, H, W] in agent_frames order + `.frames_meta`.
    return SimpleNamespace(features=features, frames_meta=meta)


def _samples():
    return {
        "sample_id": ["0/3/los/0", "0/3/los/1", "1/0/blockage/0", "0/3/availability/0"],
        "episode_id": [0, 0, 1, 0],
        "frame_index": [3, 3, 0, 3],
        "task": ["los", "los", "blockage", "availability"],
        "weather": ["noon", "noon", "rain", "noon"],
        "label": [1, 1, 0, 0],
    }


def test_causal_windows_hold_the_egos_past_frames_once_per_frame():
    windows = ego_windows(_cache(), _samples(), num_frames=3, temporal_window="causal")
    assert windows.bev.shape == (2, 3, 2, 4, 4)  # two distinct frames: (0, 3) and (1, 0)
    inputs = windows.inputs()
    assert inputs.shape == (4, 3, 2, 4, 4)
    # sample 0: episode 0, frames 1, 2, 3 of agent 0.
    assert inputs[0, :, 0, 0, 0].tolist() == [10.0, 20.0, 30.0]
    assert torch.equal(inputs[0], inputs[1])
    # sample 2: episode 1, frame 0 -> the first frame repeats at the start of the episode.
    assert inputs[2, :, 0, 0, 0].tolist() == [100.0, 100.0, 100.0]


def test_symmetric_window_and_task_selection():
    windows = ego_windows(_cache(), _samples(), num_frames=3, temporal_window="symmetric")
    assert windows.inputs()[0, :, 0, 0, 0].tolist() == [20.0, 30.0, 40.0]
    los = windows.of_task("los")
    assert len(los) == 2 and los.samples["sample_id"] == ["0/3/los/0", "0/3/los/1"]
    inputs, labels = los.distinct()  # the two paraphrases collapse to one training row
    assert inputs.shape[0] == 1 and labels.tolist() == [1]


def test_no_samples_is_refused():
    empty = {key: [] for key in _samples()}
    with pytest.raises(ValueError, match="no samples"):
        ego_windows(_cache(), empty, num_frames=3)
