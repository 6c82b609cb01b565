"""The heads' windows come from the right cache rows, and the collaborative ones hold the warped helpers."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from bev_connector import geometry
from bev_connector.encoder.window import FramesMeta
from bev_connector.eval.head_inputs import head_windows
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
    windows = head_windows(_cache(), _samples(), num_frames=3, temporal_window="causal")
    assert windows.bev.shape == (2, 3, 2, 4, 4)  # two distinct frames: (0, 3) and (1, 0)
    inputs = windows.inputs()
    assert inputs.shape == (4, 3, 2, 4, 4)
    # sample 0: episode 0, frames 1, 2, 3 of agent 0.
    assert inputs[0, :, 0, 0, 0].tolist() == [10.0, 20.0, 30.0]
    assert torch.equal(inputs[0], inputs[1])
    # sample 2: episode 1, frame 0 -> the first frame repeats at the start of the episode.
    assert inputs[2, :, 0, 0, 0].tolist() == [100.0, 100.0, 100.0]


def test_symmetric_window_and_task_selection():
    windows = head_windows(_cache(), _samples(), num_frames=3, temporal_window="symmetric")
    assert windows.inputs()[0, :, 0, 0, 0].tolist() == [20.0, 30.0, 40.0]
    los = windows.of_task("los")
    assert len(los) == 2 and los.samples["sample_id"] == ["0/3/los/0", "0/3/los/1"]
    rows, labels = los.distinct_rows()  # the two paraphrases collapse to one training row
    assert rows.tolist() == [0] and labels.tolist() == [1]  # frame (0, 3) is the table's first row


def test_no_samples_is_refused():
    empty = {key: [] for key in _samples()}
    with pytest.raises(ValueError, match="no samples"):
        head_windows(_cache(), empty, num_frames=3)


def test_the_link_is_drawn_on_every_frame_from_that_frames_pose():
    cache = _cache()
    # the ego drives north-east: x grows by 2 m per frame, yaw turns by 0.1 rad per frame
    ego_rows = cache.frames_meta.agent_index == 0
    cache.frames_meta.pose[ego_rows, 0] = 2.0 * cache.frames_meta.frame_index[ego_rows]
    cache.frames_meta.pose[ego_rows, 5] = 0.1 * cache.frames_meta.frame_index[ego_rows]
    rsu = {0: np.array([10.0, 6.0, 4.0], np.float32), 1: np.array([-8.0, 0.0, 4.0], np.float32)}
    windows = head_windows(cache, _samples(), num_frames=3, rsu_positions=rsu, bev_range_m=8.0)
    inputs = windows.inputs()
    assert inputs.shape == (4, 3, 2 + 2, 4, 4)
    assert torch.equal(inputs[:, :, :2], head_windows(cache, _samples(), num_frames=3).inputs())
    # sample 0: episode 0, frames 1, 2, 3; each frame's link comes from the ego's pose at that frame
    poses = torch.tensor([[2.0 * f, 0, 0, 0, 0, 0.1 * f] for f in (1, 2, 3)])
    expected = link_maps(rsu_in_agent_frame(poses, torch.from_numpy(rsu[0]).expand(3, 3))[:, :2], 4, 8.0)
    torch.testing.assert_close(inputs[0, :, 2:].float(), expected, atol=1e-3, rtol=0)
    assert not torch.equal(inputs[0, 0, 2:], inputs[0, 2, 2:])
    with pytest.raises(ValueError, match="bev_range_m"):
        head_windows(cache, _samples(), num_frames=3, rsu_positions=rsu)


def _helper_scene(shared_helper: bool):
    """Episode 0, 4 frames, ego + 2 helpers on a 16 x 16 grid of 2 m cells (range 16 m). Helper 1 stands 8 m ahead
    of the ego and sees one object at (1, 1) m in its own frame; helper 2 sees nothing."""
    size, rows = 16, [(0, f, a) for f in range(4) for a in range(3)]
    episode, frame, agent = (np.asarray(column) for column in zip(*rows, strict=True))
    features = np.zeros((len(rows), 1, size, size), np.float16)
    pose = np.zeros((len(rows), 6), np.float32)
    pose[agent == 1, 0] = 8.0
    hot = geometry.metric_to_grid(torch.tensor([1.0, 1.0]), size, 16.0).round().long().tolist()
    features[agent == 1, 0, hot[0], hot[1]] = 5.0
    shared = np.ones(len(rows), bool)
    shared[agent == 1] = shared_helper
    meta = FramesMeta(episode, frame, agent, pose, shared)
    samples = {"sample_id": ["0/3/blockage/0"], "episode_id": [0], "frame_index": [3], "task": ["blockage"],
               "weather": ["noon"], "label": [1]}  # fmt: skip
    return SimpleNamespace(features=features, frames_meta=meta), samples


def test_the_collaborative_window_shows_what_a_shared_helper_saw_where_it_is_in_the_egos_frame():
    cache, samples = _helper_scene(shared_helper=True)
    ego_only = head_windows(cache, samples, num_frames=2).inputs()
    fused = head_windows(cache, samples, num_frames=2, bev_range_m=16.0, num_helpers=2).inputs()
    assert fused.shape == (1, 2, 1 + 1 + 1, 16, 16)  # ego, fused helpers, coverage
    assert torch.equal(fused[:, :, :1], ego_only) and not ego_only.any()
    # the object at (1, 1) m in helper 1's frame is at (9, 1) m in the ego's: a cell centre, so no bilinear blur
    row, col = geometry.metric_to_grid(torch.tensor([9.0, 1.0]), 16, 16.0).round().long().tolist()
    helpers = fused[0, :, 1]
    assert helpers[:, row, col].tolist() == [5.0, 5.0] and helpers.sum().item() == 10.0
    # two helper slots cover the ego's own cell; only helper 2 (at the ego) covers the rear edge of the grid
    coverage = fused[0, :, 2]
    assert coverage[:, 8, 8].tolist() == [1.0, 1.0] and coverage[:, 15, 8].tolist() == [0.5, 0.5]


def test_a_helper_that_does_not_share_adds_nothing_to_the_collaborative_window():
    cache, samples = _helper_scene(shared_helper=False)
    fused = head_windows(cache, samples, num_frames=2, bev_range_m=16.0, num_helpers=2).inputs()
    assert not fused[0, :, 1].any()  # helper 2 saw nothing, helper 1 is masked
    assert fused[0, :, 2].max().item() == 0.5  # only helper 2 covers cells
    with pytest.raises(ValueError, match="bev_range_m"):
        head_windows(cache, samples, num_frames=2, num_helpers=2)


def test_windows_gathered_a_chunk_of_frames_at_a_time_equal_those_gathered_at_once():
    cache, _ = _helper_scene(shared_helper=True)
    samples = {"sample_id": [f"0/{f}/los/0" for f in (3, 1, 2, 3)], "episode_id": [0] * 4,
               "frame_index": [3, 1, 2, 3], "task": ["los"] * 4, "weather": ["noon"] * 4, "label": [1, 0, 0, 1]}  # fmt: skip
    rsu = {0: np.array([20.0, 4.0, 5.0])}
    options = dict(num_frames=2, bev_range_m=16.0, num_helpers=2, rsu_positions=rsu)
    whole = head_windows(cache, samples, **options)
    chunked = head_windows(cache, samples, chunk_frames=1, **options)
    assert whole.bev.shape[0] == 3  # frames 1, 2, 3: one window per distinct frame
    assert torch.equal(whole.bev, chunked.bev) and torch.equal(whole.frame_of_sample, chunked.frame_of_sample)
    assert whole.bev[:, :, 1].any()  # the helper's object is in the fused channel, so the test compares something
