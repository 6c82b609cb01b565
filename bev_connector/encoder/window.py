"""Connector inputs for one sample from cached BEV features: the temporal window of every agent.

A sample is `(episode_id, frame_index)`; its window (docs/data_format.md) is frames `t-T+1 .. t` (causal) or
`t-Δ .. t+Δ` (symmetric, `T = 2Δ+1`), clamped to the episode, so the first (or last) frame repeats near the
ends. Everything is a numpy gather from arrays loaded once: no dataset row is decoded per sample.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import NamedTuple

import numpy as np


class FramesMeta:
    """Poses and `shared` flags of every agent frame, and where each sits in the cache.

    Built once from the per-row columns of `agent_frames` (in `agent_frames` order, which is also the cache's
    row order).

    Args:
        episode_id, frame_index, agent_index: `[N]` int arrays.
        pose: `[N, 6]` measured poses (world frame).
        shared: `[N]` bool.
    """

    def __init__(
        self, episode_id: np.ndarray, frame_index: np.ndarray, agent_index: np.ndarray, pose: np.ndarray,
        shared: np.ndarray,
    ) -> None:  # fmt: skip
        self.episode_id = np.asarray(episode_id, dtype=np.int64).reshape(-1)
        self.frame_index = np.asarray(frame_index, dtype=np.int64).reshape(-1)
        self.agent_index = np.asarray(agent_index, dtype=np.int64).reshape(-1)
        self.pose = np.asarray(pose, dtype=np.float32).reshape(-1, 6)
        self.shared = np.asarray(shared, dtype=bool).reshape(-1)
        n = len(self.episode_id)
        if not (len(self.frame_index) == len(self.agent_index) == len(self.pose) == len(self.shared) == n):
            raise ValueError(
                "FramesMeta columns episode_id, frame_index, agent_index, pose, shared differ in length"
            )
        if n and (self.frame_index.min() < 0 or self.agent_index.min() < 0):
            raise ValueError("FramesMeta frame_index and agent_index must be >= 0")
        # per episode: table[frame, agent] = row (-1 where that agent has no row)
        self.tables: dict[int, np.ndarray] = {}
        for episode in np.unique(self.episode_id):
            rows = np.flatnonzero(self.episode_id == episode)
            table = np.full(
                (self.frame_index[rows].max() + 1, self.agent_index[rows].max() + 1), -1, dtype=np.int64
            )
            table[self.frame_index[rows], self.agent_index[rows]] = rows
            self.tables[int(episode)] = table

    @classmethod
    def from_columns(cls, columns: Mapping[str, Sequence]) -> FramesMeta:
        """From a dict with `episode_id`, `frame_index`, `agent_index`, `pose`, `shared` columns."""
        return cls(
            *(np.asarray(columns[k]) for k in ("episode_id", "frame_index", "agent_index", "pose", "shared"))
        )

    @classmethod
    def from_agent_frames(cls, agent_frames) -> FramesMeta:
        """From the `agent_frames` table (a `datasets.Dataset`); reads only the five small columns."""
        table = agent_frames.select_columns(["episode_id", "frame_index", "agent_index", "pose", "shared"])
        return cls.from_columns(table.with_format("numpy")[:])

    def as_columns(self) -> dict[str, np.ndarray]:
        """The five columns, to store next to a cache (`np.savez`)."""
        return {
            "episode_id": self.episode_id, "frame_index": self.frame_index, "agent_index": self.agent_index,
            "pose": self.pose, "shared": self.shared,
        }  # fmt: skip

    def num_frames(self, episode_id: int) -> int:
        """Frames of an episode."""
        return self.table(episode_id).shape[0]

    def table(self, episode_id: int) -> np.ndarray:
        """`[F, A_e]` cache row of (frame, agent) of one episode, -1 where missing."""
        try:
            return self.tables[int(episode_id)]
        except KeyError:
            raise ValueError(f"episode_id {episode_id} has no agent frames") from None


def window_frames(frame_index: int, num_frames: int, temporal_window: str, episode_length: int) -> np.ndarray:
    """Frame indices `[T]` of the window of frame `t`, clamped to `[0, episode_length - 1]`.

    `"causal"`: `t-T+1 .. t`; `"symmetric"`: `t-Δ .. t+Δ` with `T = 2Δ+1` (odd `num_frames`).
    """
    if num_frames < 1:
        raise ValueError(f"num_frames must be >= 1, got {num_frames}")
    if not 0 <= frame_index < episode_length:
        raise ValueError(f"frame_index {frame_index} is outside the episode's frames 0..{episode_length - 1}")
    if temporal_window == "causal":
        frames = np.arange(frame_index - num_frames + 1, frame_index + 1)
    elif temporal_window == "symmetric":
        if num_frames % 2 == 0:
            raise ValueError(f"num_frames must be odd (2Δ+1) for the symmetric window, got {num_frames}")
        half = num_frames // 2
        frames = np.arange(frame_index - half, frame_index + half + 1)
    else:
        raise ValueError(f"temporal_window must be 'causal' or 'symmetric', got {temporal_window!r}")
    return np.clip(frames, 0, episode_length - 1)


class BevWindow(NamedTuple):
    """Connector inputs of one sample.

    Attributes:
        bev: `[A, T, C, H, W]` float16 features, zeros where an agent has no row.
        poses: `[A, T, 6]` float32 measured poses (world frame), zeros where an agent has no row.
        agent_mask: `[A]` bool, the agent exists and is `shared` at frame `t` (the ego whenever it exists).
    """

    bev: np.ndarray
    poses: np.ndarray
    agent_mask: np.ndarray


def window_rows(
    frames_meta: FramesMeta, episode_id: int, frame_index: int, num_frames: int, temporal_window: str,
    num_agents: int,
) -> np.ndarray:  # fmt: skip
    """`[A, T]` cache rows of one sample's window: agent-major, -1 where an agent has no row."""
    if num_agents < 1:
        raise ValueError(f"num_agents must be >= 1, got {num_agents}")
    table = frames_meta.table(episode_id)
    frames = window_frames(int(frame_index), int(num_frames), temporal_window, table.shape[0])
    rows = np.full((num_agents, len(frames)), -1, dtype=np.int64)
    present = min(num_agents, table.shape[1])
    rows[:present] = table[frames, :present].T
    return rows


def gather_rows(features, rows: np.ndarray, frames_meta: FramesMeta, temporal_window: str) -> BevWindow:
    """Connector inputs for cache rows `[..., A, T]` (-1 = missing): features, poses and the agent mask at `t`.

    Each distinct row is read from the memmap once, straight into a buffer that ends in one zero map, and one
    `np.take` lays the buffer out as `[..., A, T, C, H, W]`.
    """
    valid = rows >= 0
    unique, inverse = np.unique(rows[valid], return_inverse=True)  # sorted: sequential memmap reads
    buffer = np.empty((len(unique) + 1, *features.shape[1:]), dtype=np.float16)
    if len(unique):
        buffer[:-1] = features[unique]
    buffer[-1] = 0
    position = np.full(rows.shape, len(unique), dtype=np.int64)
    position[valid] = inverse
    bev = np.take(buffer, position, axis=0)
    poses = np.where(valid[..., None], frames_meta.pose[np.maximum(rows, 0)], np.float32(0)).astype(
        np.float32
    )
    current = rows[..., rows.shape[-1] - 1 if temporal_window == "causal" else rows.shape[-1] // 2]
    agent_mask = (current >= 0) & frames_meta.shared[np.maximum(current, 0)]
    agent_mask[..., 0] = current[..., 0] >= 0  # the ego is always "shared" with itself
    return BevWindow(bev=bev, poses=poses, agent_mask=agent_mask)


def gather_window(
    cache, frames_meta: FramesMeta, episode_id: int, frame_index: int, num_frames: int, temporal_window: str,
    num_agents: int,
) -> BevWindow:  # fmt: skip
    """BEV features, poses and agent mask of one sample, gathered from the feature cache.

    Args:
        cache: a `BevFeatureCache` (anything with `.features`, a `[N, C, H, W]` array or memmap in agent_frames
            row order).
        frames_meta: `FramesMeta` of the same `agent_frames` (e.g. `cache.frames_meta`).
        episode_id, frame_index: the sample's current frame `t`.
        num_frames: `T`, frames in the window.
        temporal_window: `"causal"` (`t` is the last frame) or `"symmetric"` (`t` is the middle one).
        num_agents: `A`; agents `0..A-1` (0 = ego). Agents the episode lacks are zero and masked.

    Returns:
        `BevWindow(bev [A, T, C, H, W] float16, poses [A, T, 6] float32, agent_mask [A] bool)`.
    """
    rows = window_rows(frames_meta, episode_id, frame_index, num_frames, temporal_window, num_agents)
    return gather_rows(cache.features, rows, frames_meta, temporal_window)


def gather_windows(
    cache, frames_meta: FramesMeta, episode_ids: Sequence[int], frame_indices: Sequence[int], num_frames: int,
    temporal_window: str, num_agents: int,
) -> BevWindow:  # fmt: skip
    """`gather_window` for a batch of samples in one read: `bev [B, A, T, C, H, W]`, `poses [B, A, T, 6]`,
    `agent_mask [B, A]`."""
    rows = np.stack(
        [
            window_rows(frames_meta, e, t, num_frames, temporal_window, num_agents)
            for e, t in zip(episode_ids, frame_indices, strict=True)
        ]
    )
    return gather_rows(cache.features, rows, frames_meta, temporal_window)
