"""Cached BEV windows per sample: the inputs of the non-LLM sequence heads.

An ego-only head reads the ego's own window; a collaborative head reads, at every frame of the window, the ego's
map beside the max-fusion of the shared helpers' maps warped into the ego's frame (the connector's fusion, without
anything learned before the head), so that the two kinds of head differ only in what the helpers add.

Samples of one `(episode, frame)` share their inputs (several tasks and paraphrase templates ask about the same
frame), so the windows are gathered once per distinct frame and indexed per sample.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from .. import geometry
from ..encoder.window import FramesMeta, gather_windows
from ..link_geometry import link_maps, rsu_in_agent_frame
from ..modeling_bev_connector import max_fuse


@dataclass
class HeadWindows:
    """BEV windows of a set of samples, the heads' inputs.

    Attributes:
        bev: `[F, T, C', H, W]` float16, one window per distinct `(episode_id, frame_index)`; `C'` is `C` for the
            ego alone, `2C + 1` with the fused helpers (and their coverage), `+ 2` with the link's geometry.
        frame_of_sample: `[N]` int64, the row of `bev` each sample reads.
        samples: the samples' metadata columns (`sample_id`, `episode_id`, `frame_index`, `task`, `weather`,
            `label`), lists of length `N`.
    """

    bev: torch.Tensor
    frame_of_sample: torch.Tensor
    samples: dict[str, list]

    def __len__(self) -> int:
        return int(self.frame_of_sample.numel())

    def select(self, indices: Sequence[int]) -> HeadWindows:
        """The windows of a subset of the samples (the frame table is shared, not copied)."""
        index = torch.as_tensor(list(indices), dtype=torch.long)
        return HeadWindows(
            bev=self.bev,
            frame_of_sample=self.frame_of_sample[index],
            samples={key: [values[i] for i in index.tolist()] for key, values in self.samples.items()},
        )

    def of_task(self, task: str) -> HeadWindows:
        return self.select([i for i, name in enumerate(self.samples["task"]) if name == task])

    def inputs(self) -> torch.Tensor:
        """`[N, T, C, H, W]` float16 inputs, one per sample."""
        return self.bev[self.frame_of_sample]

    def labels(self) -> torch.Tensor:
        return torch.as_tensor(self.samples["label"], dtype=torch.long)

    def distinct_rows(self) -> tuple[torch.Tensor, torch.Tensor]:
        """`(rows [M], labels [M])`: one row of `bev` per distinct (frame, label) pair, for training.

        Within one task a frame has one label, so this drops the paraphrase duplicates, which would only
        re-weight the training loss. The rows index `bev` (`train_sequence_head(..., train_rows=rows)`) instead
        of copying the windows out: with the fused helpers a split's windows are gigabytes.
        """
        pairs = sorted(
            {
                (int(f), int(label))
                for f, label in zip(self.frame_of_sample.tolist(), self.samples["label"], strict=True)
            }
        )
        rows = torch.as_tensor([f for f, _ in pairs], dtype=torch.long)
        return rows, torch.as_tensor([label for _, label in pairs], dtype=torch.long)


SAMPLE_COLUMNS = ("sample_id", "episode_id", "frame_index", "task", "weather", "label")


def head_windows(
    cache,
    samples: Mapping[str, Sequence] | object,
    num_frames: int,
    temporal_window: str = "causal",
    frames_meta: FramesMeta | None = None,
    rsu_positions: Mapping[int, np.ndarray] | None = None,
    bev_range_m: float | None = None,
    num_helpers: int = 0,
    chunk_frames: int | None = None,
) -> HeadWindows:
    """Gather the window `[T, C', H, W]` of every sample from a BEV feature cache.

    With `num_helpers = 0` the window is the ego's own `[T, C, H, W]`. With helpers, each frame tau of the window
    also holds the max over the helpers shared at the current frame of their tau maps, warped into the ego's frame
    at tau by the measured poses (`geometry.warp_bev`, then the connector's `max_fuse`), and the share of helper
    slots covering each cell: `[T, 2C + 1, H, W]`. With `rsu_positions`, each frame's map also gets the link's
    geometry as the connectors do (`bev_connector.link_geometry.link_maps` from the ego's pose at that frame):
    two more channels.

    Args:
        cache: a `BevFeatureCache` (or anything with `.features [N, C, H, W]` and `.frames_meta`).
        samples: a `samples` split (`datasets.Dataset`) or a dict of its columns.
        num_frames: `T`.
        temporal_window: `"causal"` or `"symmetric"` (see `bev_connector.encoder.window.window_frames`).
        frames_meta: defaults to `cache.frames_meta`.
        rsu_positions: `{episode_id: [3]}` the RSU antenna's world position (`load_rsu_positions`), or `None`.
        bev_range_m: half-width of the cache's grid (needed with `rsu_positions` or helpers).
        num_helpers: helper slots to fuse (0: ego only; the dataset's helpers beyond these are left out).
        chunk_frames: distinct frames gathered at once (bounds the memory beyond the result's); by default 256
            for the ego alone and fewer with helpers, so that a chunk holds about 256 agent windows (each
            helper's is also warped in float32).
    """
    columns = {key: list(samples[key]) for key in SAMPLE_COLUMNS}
    if not columns["sample_id"]:
        raise ValueError("head_windows: no samples given")
    if num_helpers < 0:
        raise ValueError(f"head_windows: num_helpers must be >= 0, got {num_helpers}")
    if num_helpers and bev_range_m is None:
        raise ValueError("head_windows: bev_range_m is needed to warp the helpers' maps (num_helpers > 0)")
    meta = frames_meta if frames_meta is not None else cache.frames_meta
    keys = list(zip(columns["episode_id"], columns["frame_index"], strict=True))
    distinct = sorted(set((int(e), int(f)) for e, f in keys))
    position = {key: row for row, key in enumerate(distinct)}
    bev: torch.Tensor | None = None
    # a chunk of frames at a time: the gathered windows of every agent are 1 + num_helpers times the result
    if chunk_frames is None:
        chunk_frames = max(1, 256 // (1 + num_helpers))
    for begin in range(0, len(distinct), chunk_frames):
        block = _windows(
            cache, meta, distinct[begin : begin + chunk_frames], num_frames, temporal_window, rsu_positions,
            bev_range_m, num_helpers,
        )  # fmt: skip
        if bev is None:
            bev = torch.empty((len(distinct), *block.shape[1:]), dtype=block.dtype)
        bev[begin : begin + len(block)] = block
    assert bev is not None
    frame_of_sample = torch.as_tensor([position[(int(e), int(f))] for e, f in keys], dtype=torch.long)
    return HeadWindows(bev=bev, frame_of_sample=frame_of_sample, samples=columns)


def _windows(
    cache,
    meta: FramesMeta,
    distinct: Sequence[tuple[int, int]],
    num_frames: int,
    temporal_window: str,
    rsu_positions: Mapping[int, np.ndarray] | None,
    bev_range_m: float | None,
    num_helpers: int,
) -> torch.Tensor:
    """`[F, T, C', H, W]` float16 windows of the distinct `(episode_id, frame_index)` pairs (see `head_windows`)."""
    window = gather_windows(
        cache,
        meta,
        [e for e, _ in distinct],
        [f for _, f in distinct],
        num_frames=num_frames,
        temporal_window=temporal_window,
        num_agents=1 + num_helpers,
    )
    bev = torch.from_numpy(np.ascontiguousarray(window.bev[:, 0]))  # [F, T, C, H, W], the ego
    if num_helpers:
        bev = torch.cat([bev, _fused_helpers(window, float(bev_range_m), num_helpers)], dim=2)
    if rsu_positions is not None:
        if bev_range_m is None:
            raise ValueError("head_windows: bev_range_m is needed to draw the link (rsu_positions given)")
        f, t, _, h, _ = bev.shape
        poses = torch.from_numpy(np.ascontiguousarray(window.poses[:, 0])).reshape(f * t, 6)
        rsu = torch.from_numpy(np.stack([rsu_positions[e] for e, _ in distinct]))  # [F, 3]
        rsu_xy = rsu_in_agent_frame(poses, rsu.repeat_interleave(t, dim=0))[:, :2]
        link = link_maps(rsu_xy, h, bev_range_m).view(f, t, -1, h, h)
        bev = torch.cat([bev, link.to(bev.dtype)], dim=2)
    return bev


def _fused_helpers(window, bev_range_m: float, slots: int) -> torch.Tensor:
    """`[F, T, C + 1, H, W]`: per frame tau, the max-fused helper maps at tau in the ego's frame at tau, and their
    coverage (helpers covering a cell / `slots`). Helpers not shared at the current frame count as absent."""
    bev = torch.from_numpy(np.ascontiguousarray(window.bev))  # [F, A, T, C, H, W]
    poses = torch.from_numpy(np.ascontiguousarray(window.poses))  # [F, A, T, 6]
    present = torch.from_numpy(np.ascontiguousarray(window.agent_mask))[:, 1:]  # [F, A-1]
    f, a, t, c, h, w = bev.shape
    T_world = geometry.pose_to_matrix(poses.transpose(1, 2).reshape(f * t, a, 6))  # [F*T, A, 4, 4]
    T_ego_agent = geometry.relative_transform(T_world[:, :1], T_world[:, 1:])  # [F*T, A-1, 4, 4]
    helpers = bev[:, 1:].transpose(1, 2).reshape(f * t * (a - 1), c, h, w)
    warped, valid = geometry.warp_bev(helpers.float(), T_ego_agent.flatten(0, 1), bev_range_m)
    pooled, coverage = max_fuse(
        warped.view(f * t, a - 1, c, h, w), valid.view(f * t, a - 1, 1, h, w),
        present.repeat_interleave(t, dim=0), slots,
    )  # fmt: skip
    return torch.cat([pooled, coverage], dim=1).view(f, t, c + 1, h, w).to(bev.dtype)
