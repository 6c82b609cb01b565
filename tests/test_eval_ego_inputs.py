"""Ego windows for the baseline heads come from the right cache rows."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from bev_connector.encoder.window import FramesMeta
from bev_connector.eval.ego_inputs import ego_windows
from bev_connector.link_geometry import link_maps, rsu_in_agent_frame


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


def test_the_link_is_drawn_on_every_frame_from_that_frames_pose():
    cache = _cache()
    # the ego drives north-east: x grows by 2 m per frame, yaw turns by 0.1 rad per frame
    ego_rows = cache.frames_meta.agent_index == 0
    cache.frames_meta.pose[ego_rows, 0] = 2.0 * cache.frames_meta.frame_index[ego_rows]
    cache.frames_meta.pose[ego_rows, 5] = 0.1 * cache.frames_meta.frame_index[ego_rows]
    rsu = {0: np.array([10.0, 6.0, 4.0], np.float32), 1: np.array([-8.0, 0.0, 4.0], np.float32)}
    windows = ego_windows(cache, _samples(), num_frames=3, rsu_positions=rsu, bev_range_m=8.0)
    inputs = windows.inputs()
    assert inputs.shape == (4, 3, 2 + 2, 4, 4)
    assert torch.equal(inputs[:, :, :2], ego_windows(cache, _samples(), num_frames=3).inputs())
    # sample 0: episode 0, frames 1, 2, 3; each frame's link comes from the ego's pose at that frame
    poses = torch.tensor([[2.0 * f, 0, 0, 0, 0, 0.1 * f] for f in (1, 2, 3)])
    expected = link_maps(rsu_in_agent_frame(poses, torch.from_numpy(rsu[0]).expand(3, 3))[:, :2], 4, 8.0)
    torch.testing.assert_close(inputs[0, :, 2:].float(), expected, atol=1e-3, rtol=0)
    assert not torch.equal(inputs[0, 0, 2:], inputs[0, 2, 2:])
    with pytest.raises(ValueError, match="bev_range_m"):
        ego_windows(cache, _samples(), num_frames=3, rsu_positions=rsu)
