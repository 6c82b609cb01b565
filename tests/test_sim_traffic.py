"""Traffic scenarios of the `small` preset: no vehicles drive through each other, the timed tall crossers cut the
RSU-ego segment in almost every episode, and the re-timed far-lane trucks cut it two frames after their near-lane
crosser has cleared it (checked on the geometry alone, without the ray tracer)."""

from __future__ import annotations

import numpy as np
from sim_test_configs import segment_hits_box

from bev_connector.sim.config import preset_config
from bev_connector.sim.town import build_town
from bev_connector.sim.traffic import TALL_CLASSES, simulate_traffic, spawn_vehicles


def _corners(box: np.ndarray) -> np.ndarray:
    """`[4, 2]` footprint corners of a `cx, cy, cz, l, w, h, yaw` box."""
    c, s = np.cos(box[6]), np.sin(box[6])
    local = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]]) * box[3:5] / 2
    return box[:2] + local @ np.array([[c, s], [-s, c]])


def _footprints_overlap(a: np.ndarray, b: np.ndarray) -> bool:
    """Separating-axis test of two rotated rectangles."""
    ca, cb = _corners(a), _corners(b)
    for yaw in (a[6], a[6] + np.pi / 2, b[6], b[6] + np.pi / 2):
        axis = np.array([np.cos(yaw), np.sin(yaw)])
        pa, pb = ca @ axis, cb @ axis
        if pa.max() < pb.min() or pb.max() < pa.min():
            return False
    return True


def _on_link(town, traffic, boxes: np.ndarray, k: int) -> np.ndarray:
    return np.array(
        [segment_hits_box(town.rsu_position, traffic.ego_antenna[t], boxes[t, k]) for t in range(len(boxes))]
    )


def test_small_preset_traffic_has_no_overlaps_and_tall_vehicles_cut_the_link():
    config = preset_config("small")
    gap = config.traffic.far_lane_gap_frames
    episodes_with_onsets = 0
    pairs = met = 0
    for episode in range(8):
        town = build_town(config.town, config.rng(episode, "town"))
        traffic = simulate_traffic(town, config.traffic, 60, config.rng(episode, "traffic"))
        boxes = traffic.boxes.astype(np.float64)
        for t in range(0, len(boxes), 3):
            for i in range(boxes.shape[1]):
                for j in range(i + 1, boxes.shape[1]):
                    assert not _footprints_overlap(boxes[t, i], boxes[t, j]), (episode, t, i, j)
        tall = [k for k, name in enumerate(traffic.vehicle_classes) if name in TALL_CLASSES]
        cut = [
            any(segment_hits_box(town.rsu_position, traffic.ego_antenna[t], boxes[t, k]) for k in tall)
            for t in range(len(boxes))
        ]
        # the link is cut at some frames and clear at others: blockage onsets
        episodes_with_onsets += any(cut) and not all(cut)
        # the same seed spawns the same vehicles: which ones are far-lane trucks, and whose clearing they follow
        for far in spawn_vehicles(town, config.traffic, config.rng(episode, "traffic")):
            if far.meets is None:
                continue
            near_on = _on_link(town, traffic, boxes, far.meets)
            first = np.flatnonzero(near_on)
            cleared = np.flatnonzero(~near_on[first[0] :]) if len(first) else []
            if not len(cleared) or first[0] + cleared[0] + gap >= len(boxes):
                continue  # its crosser does not clear the link in time for it to follow within the episode
            clear = first[0] + cleared[0]
            pairs += 1
            far_on = _on_link(town, traffic, boxes, far.vehicle_id)
            met += (
                not far_on[clear : clear + gap].any()
                and far_on[clear + gap]
                and not near_on[clear : clear + gap].any()
            )
    # measured over 40 episodes of 60 frames: 39 have onsets, and 22 of the 29 far-lane trucks whose crosser
    # clears the link in time meet it exactly (the others could not be moved far enough); 4 of 4 in these 8
    assert episodes_with_onsets >= 7
    assert pairs >= 3 and met >= pairs - 1
