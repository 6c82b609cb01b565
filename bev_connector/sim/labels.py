"""Task labels from the ray-traced link (never from the model's inputs).

- LoS: a line-of-sight path exists (Sionna RT).
- Availability: received power >= threshold (default -80 dBm).
- Blockage: asked only on frames clear (LoS) at t and with `horizon` future frames in the episode; positive when
  the LoS is lost at some t+1..t+horizon. The blocker is the object that obstructs the RSU-ego segment at the
  first blocked frame (found by a ray test in the same scene).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

NOT_ASKED = -1


@dataclass
class FrameLabels:
    """Labels of every frame of an episode (all `[T]`).

    Attributes:
        los: int32 1 = LoS.
        available: int32 1 = received power >= threshold.
        blockage: int32 1 / 0, or `NOT_ASKED` (-1) on frames blocked at t or too close to the episode's end.
        blocker_id: int32 first blocker of a positive blockage (-1 otherwise).
        blocker_class: class name of that blocker ("" otherwise).
        steps_to_blockage: int32 k in 1..horizon of the first blocked frame (-1 otherwise).
    """

    los: np.ndarray
    available: np.ndarray
    blockage: np.ndarray
    blocker_id: np.ndarray
    blocker_class: list[str]
    steps_to_blockage: np.ndarray


def compute_labels(
    los: np.ndarray,
    rx_power_dbm: np.ndarray,
    obstruction_id: np.ndarray,
    obstruction_class: list[str],
    threshold_dbm: float = -80.0,
    horizon: int = 3,
) -> FrameLabels:
    """Labels of one episode from its per-frame radio results.

    Args:
        los: `[T]` bool, LoS path found by the ray tracer.
        rx_power_dbm: `[T]` received power.
        obstruction_id: `[T]` object obstructing the RSU-ego segment at each frame (-1 when clear or unknown).
        obstruction_class: `[T]` its class ("" when none).
        threshold_dbm: availability threshold.
        horizon: blockage look-ahead in frames.
    """
    los = np.asarray(los, dtype=bool)
    power = np.asarray(rx_power_dbm, dtype=np.float64)
    count = len(los)
    if power.shape != (count,) or len(obstruction_id) != count or len(obstruction_class) != count:
        raise ValueError("los, rx_power_dbm, obstruction_id and obstruction_class must all have length T")
    blockage = np.full(count, NOT_ASKED, dtype=np.int32)
    blocker_id = np.full(count, -1, dtype=np.int32)
    blocker_class = [""] * count
    steps = np.full(count, -1, dtype=np.int32)
    for t in range(count - horizon):
        if not los[t]:
            continue
        future_blocked = ~los[t + 1 : t + 1 + horizon]
        if future_blocked.any():
            k = int(np.argmax(future_blocked)) + 1
            blockage[t] = 1
            steps[t] = k
            blocker_id[t] = int(obstruction_id[t + k])
            blocker_class[t] = str(obstruction_class[t + k])
        else:
            blockage[t] = 0
    return FrameLabels(
        los=los.astype(np.int32),
        available=(power >= threshold_dbm).astype(np.int32),
        blockage=blockage,
        blocker_id=blocker_id,
        blocker_class=blocker_class,
        steps_to_blockage=steps,
    )
