"""Evidence strata: who could have seen the object that decides a question's label.

A question (episode, frame t, task) is decided by one object:

- `los` and `availability`: the current obstruction, the object a ray test finds on the RSU -> ego segment at t
  (a vehicle when one is there); none when the link has line of sight;
- `blockage`: on a positive, the future blocker (the obstruction at the first blocked frame); none on a negative.

An agent has seen that object when its LiDAR put at least `min_points` returns on it in one frame of the question's
window `t - window + 1 .. t` (the connector's causal window; a helper's frame counts only when it reached the RSU,
`shared`). The stratum is then `ego_visible` (the ego saw it), `helper_only` (a shared helper saw it, the ego did
not) or `nobody`. A question without a deciding object takes its scene family's nominal stratum
(`families.NOMINAL_STRATUM`), so negatives are matched to the positives of the same kind of scene.

The point counts are stored with every frame and sample (the largest per-frame count in the window: ego, and the
best shared helper), so the strata can be recomputed at any other threshold (`strata_at`). Strata describe the
data; they are never a model input (the training dataset reads only the columns it needs).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ..tasks import STRATA

NO_OBJECT = -1  # point count stored when no object decides the question


def object_point_counts(object_ids: np.ndarray) -> dict[int, int]:
    """LiDAR returns per object of one sweep (`[N]` int object ids; the ground, -1, is left out)."""
    ids, counts = np.unique(np.asarray(object_ids, dtype=np.int64), return_counts=True)
    return {int(i): int(c) for i, c in zip(ids, counts, strict=True) if i >= 0}


def window_points(
    counts: Sequence[Sequence[dict[int, int]]],
    shared: np.ndarray,
    object_ids: np.ndarray,
    window: int,
) -> tuple[np.ndarray, np.ndarray]:
    """The most LiDAR points the ego, and the best shared helper, put on each frame's deciding object in one frame
    of its window.

    Args:
        counts: `counts[t][a]` = `object_point_counts` of agent a's sweep at frame t (agent 0 = ego).
        shared: `[T, A]` bool, whether agent a's frame t reached the RSU (the ego's column is ignored).
        object_ids: `[T]` the deciding object of each frame's question (`NO_OBJECT` = none).
        window: frames in the window, `t - window + 1 .. t` (clamped at the episode's start).

    Returns:
        `(ego [T], helper [T])` int32 point counts, `NO_OBJECT` where there is no deciding object.
    """
    count = len(object_ids)
    ego = np.full(count, NO_OBJECT, dtype=np.int32)
    helper = np.full(count, NO_OBJECT, dtype=np.int32)
    for t, obj in enumerate(np.asarray(object_ids)):
        if obj < 0:
            continue
        frames = range(max(0, t - window + 1), t + 1)
        ego[t] = max(counts[u][0].get(int(obj), 0) for u in frames)
        helper[t] = max(
            [counts[u][a].get(int(obj), 0) for u in frames for a in range(1, len(counts[u])) if shared[u, a]]
            or [0]
        )
    return ego, helper


def stratum_of(ego_points: int, helper_points: int, min_points: int, nominal: str) -> str:
    """The stratum of one question from its stored point counts (`nominal` when no object decides it)."""
    if ego_points < 0:
        return nominal
    if ego_points >= min_points:
        return "ego_visible"
    if helper_points >= min_points:
        return "helper_only"
    return "nobody"


def strata_at(
    ego_points: Sequence[int], helper_points: Sequence[int], nominal: Sequence[str], min_points: int
) -> dict[str, int]:
    """Questions per stratum at a threshold of `min_points` LiDAR points (from the stored counts)."""
    out = dict.fromkeys(STRATA, 0)
    for e, h, n in zip(ego_points, helper_points, nominal, strict=True):
        out[stratum_of(int(e), int(h), min_points, n)] += 1
    return out
