"""How far a blocker moves before it cuts the link, against the BEV grid's cell: is a blockage visible on the map?

    python examples/analysis/blocker_travel.py DATASET [--split test] [--cell-m 4]

For every blockage positive of the split (a clear frame t whose link is cut by a vehicle within the horizon) it
reads the blocker's true box at t-1 and t (`frames.vehicle_boxes`), its speed in metres per frame and the travel
before the cut, speed x `steps_to_blockage`. It prints their median, 90th percentile and maximum, and the share of
positives whose blocker moves less than one cell before it cuts. When that share is near 1, a positive and a
negative differ on the map by a fraction of a cell, and only sub-cell evidence can tell them apart.
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from bev_connector.encoder.inputs import load_split_table
from bev_connector.eval.references import load_geometry, sample_rows


def blocker_motion(dataset: str, split: str) -> tuple[np.ndarray, np.ndarray]:
    """`(speed [P], travel [P])` in metres (per frame; before the cut) of the split's blockage positives whose
    blocker is in the frame and the frame before."""
    columns = ("episode_id", "frame_index", "label_blockage", "blocker_id", "steps_to_blockage")
    frames = load_split_table(dataset, "frames").select_columns(list(columns))[:]
    episodes = sorted(set(sample_rows(dataset, split)["episode_id"]))
    geometry = load_geometry(dataset, episodes)
    speed, travel = [], []
    for episode, t, label, blocker, steps in zip(*(frames[c] for c in columns), strict=True):
        if episode not in geometry or label != 1 or t < 1:
            continue
        g = geometry[episode]
        now, before = g.vehicle_ids[t].tolist(), g.vehicle_ids[t - 1].tolist()
        if blocker not in now or blocker not in before:
            continue
        step = g.vehicle_boxes[t][now.index(blocker), :2] - g.vehicle_boxes[t - 1][before.index(blocker), :2]
        speed.append(float(np.linalg.norm(step)))
        travel.append(speed[-1] * int(steps))
    return np.asarray(speed), np.asarray(travel)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dataset", help="a `bev-connector simulate` folder")
    parser.add_argument("--split", default="test", choices=("train", "validation", "test"))
    parser.add_argument("--cell-m", type=float, default=4.0, help="the BEV grid's cell size in metres")
    args = parser.parse_args()
    speed, travel = blocker_motion(args.dataset, args.split)
    if len(speed) == 0:
        parser.error(f"the {args.split} split of {args.dataset} holds no blockage positive with a tracked blocker")
    def spread(values: np.ndarray) -> dict[str, float]:
        return {name: round(float(f(values)), 3) for name, f in
                (("median", np.median), ("p90", lambda v: np.percentile(v, 90)), ("max", np.max))}  # fmt: skip

    summary = {
        "positives": len(speed),
        "speed_m_per_frame": spread(speed),
        "travel_to_cut_m": spread(travel),
        f"share_below_{args.cell_m:g}m": round(float((travel < args.cell_m).mean()), 3),
    }
    print(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
