"""Draw chosen frames of a simulated dataset to one PNG: BEV map, camera views and the received-power timeline.

Reads the on-disk layout of docs/data_format.md (`DIR/episodes`, `DIR/frames`, `DIR/agent_frames`, each a
`datasets.Dataset` saved with `save_to_disk`). One row of panels per chosen frame:

- the BEV map (world frame, x east to the right, y north up): buildings and other static boxes, every vehicle
  coloured by class with its id and a black bar on its front end, the ego (thick outline) and the helpers (`h1`, `h2`, ...; dashed when their data
  did not reach the RSU), the RSU, and the RSU-ego ray coloured by the link state: green = LoS, red = NLoS,
  orange = LoS now but blocked within the next frames (`label_blockage == 1`, the blocker outlined in orange);
  on NLoS frames the obstructing object (`obstruction_id`, when the dataset has it) is outlined in red;
- the LiDAR returns of the ego (cyan dots) and of the chosen helper (violet), placed with their true poses;
- every camera view of the ego, and optionally of one helper;

and at the bottom the ego's received power over the whole episode with the availability threshold line
(-80 dBm by default, read from the episode), NLoS frames shaded and the chosen frames marked.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

CLASS_COLORS = {"car": "#1f4fb4", "van": "#8c8c8c", "truck": "#d9480f", "bus": "#e0b000"}
STATIC_COLORS = {"building": "#b9b1a3", "pole": "#444444"}
STATE_COLORS = {"LoS": "#2b9a3e", "NLoS": "#d62728", "about to be blocked": "#ff8c00"}
NO_PATH_DBM = -200.0


@dataclass
class EpisodeRecord:
    """What `show` needs of one episode, read from a dataset folder."""

    episode: dict[str, Any]
    frames: list[dict[str, Any]]  # sorted by frame_index
    agent_frames: Any  # datasets.Dataset of this episode's agent rows (images decoded lazily)
    agent_rows: dict[tuple[int, int], int]  # (frame_index, agent_index) -> row in agent_frames
    agent_vehicles: dict[
        int, dict[int, tuple[int, bool]]
    ]  # frame_index -> vehicle id -> (agent index, shared)

    @property
    def frame_indices(self) -> list[int]:
        return [int(f["frame_index"]) for f in self.frames]

    def frame(self, frame_index: int) -> dict[str, Any]:
        return self.frames[self.frame_indices.index(frame_index)]

    def agent(self, frame_index: int, agent_index: int) -> dict[str, Any] | None:
        row = self.agent_rows.get((frame_index, agent_index))
        return None if row is None else self.agent_frames[row]


def _rows_of_episode(dataset: Any, episode_id: int) -> np.ndarray:
    episode_ids = np.asarray(dataset.select_columns(["episode_id"])["episode_id"])
    return np.flatnonzero(episode_ids == episode_id)


def load_episode(dataset_dir: str | Path, episode_id: int) -> EpisodeRecord:
    """Read one episode's rows of `episodes`, `frames` and `agent_frames` from `dataset_dir`.

    Raises:
        ValueError: a missing table or an unknown episode (the message lists the episodes present).
    """
    from datasets import load_from_disk

    root = Path(dataset_dir)
    missing = [name for name in ("episodes", "frames", "agent_frames") if not (root / name).is_dir()]
    if missing:
        raise ValueError(
            f"DATASET_DIR {str(root)!r} lacks {missing}: expected the output folder of `bev-connector simulate`"
        )
    episodes = load_from_disk(str(root / "episodes"))
    rows = _rows_of_episode(episodes, episode_id)
    if len(rows) == 0:
        present = sorted(set(int(e) for e in episodes["episode_id"]))
        raise ValueError(f"--episode {episode_id} is not in {root}: episodes present are {present}")
    episode = episodes[int(rows[0])]
    frames_ds = load_from_disk(str(root / "frames"))
    frames = [frames_ds[int(i)] for i in _rows_of_episode(frames_ds, episode_id)]
    frames.sort(key=lambda f: int(f["frame_index"]))
    agent_ds = load_from_disk(str(root / "agent_frames"))
    agent_rows_idx = _rows_of_episode(agent_ds, episode_id)
    agent_ds = agent_ds.select(agent_rows_idx)
    keys = agent_ds.select_columns(["frame_index", "agent_index", "vehicle_id", "shared"]).to_dict()
    agent_rows, agent_vehicles = {}, {}
    for row, (f, a, v, shared) in enumerate(
        zip(keys["frame_index"], keys["agent_index"], keys["vehicle_id"], keys["shared"], strict=True)
    ):
        agent_rows[(int(f), int(a))] = row
        agent_vehicles.setdefault(int(f), {})[int(v)] = (int(a), bool(shared))
    return EpisodeRecord(episode, frames, agent_ds, agent_rows, agent_vehicles)


def link_state(frame: dict[str, Any]) -> str:
    """`LoS`, `NLoS` or `about to be blocked` (LoS now, `label_blockage == 1`)."""
    if not bool(frame["los"]):
        return "NLoS"
    return "about to be blocked" if int(frame.get("label_blockage", -1)) == 1 else "LoS"


def _box_polygon(box: np.ndarray) -> np.ndarray:
    cx, cy, _, length, width, _, yaw = (float(v) for v in box)
    corners = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]]) * [length / 2, width / 2]
    rotation = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
    return corners @ rotation.T + [cx, cy]


LIDAR_COLORS = {0: "#00e5ff"}  # ego; helpers use HELPER_LIDAR_COLOR
HELPER_LIDAR_COLOR = "#c77dff"
MAX_PLOTTED_POINTS = 6000


def lidar_points_world(agent_row: dict[str, Any]) -> np.ndarray:
    """`[N, 2]` world x, y of an agent row's LiDAR points (agent frame -> world with its true pose)."""
    import torch

    from ..geometry import pose_to_matrix

    points = np.asarray(agent_row["lidar_points"], dtype=np.float64).reshape(-1, 4)
    T = pose_to_matrix(torch.tensor(agent_row["pose_true"], dtype=torch.float64)).numpy()
    return points[:, :3] @ T[:3, :3].T[:, :2] + T[:2, 3]


def _draw_lidar(ax: Any, record: EpisodeRecord, frame_index: int, agents: list[int]) -> None:
    for agent_index in agents:
        row = record.agent(frame_index, agent_index)
        if row is None or len(row["lidar_points"]) == 0:
            continue
        xy = lidar_points_world(row)
        step = max(1, len(xy) // MAX_PLOTTED_POINTS)
        color = LIDAR_COLORS.get(agent_index, HELPER_LIDAR_COLOR)
        ax.scatter(xy[::step, 0], xy[::step, 1], s=0.4, color=color, alpha=0.7, linewidths=0, zorder=2.5)


def _draw_bev(
    ax: Any,
    record: EpisodeRecord,
    frame_index: int,
    range_m: float | None,
    lidar_agents: list[int] | None = None,
) -> None:
    from matplotlib.patches import Polygon

    episode, frame = record.episode, record.frame(frame_index)
    _draw_lidar(ax, record, frame_index, lidar_agents or [])
    static = np.asarray(episode["static_boxes"], dtype=np.float64).reshape(-1, 7)
    static_classes = list(episode.get("static_classes") or ["building"] * len(static))
    obstruction = int(frame.get("obstruction_id", -1))  # older datasets lack the field
    static_ids = [int(i) for i in episode.get("static_ids") or [-1] * len(static)]
    for box, cls, sid in zip(static, static_classes, static_ids, strict=True):
        hit = sid == obstruction
        ax.add_patch(Polygon(_box_polygon(box), closed=True, facecolor=STATIC_COLORS.get(cls, "#999999"),
                             edgecolor=STATE_COLORS["NLoS"] if hit else "#6b645a", linewidth=2.0 if hit else 0.5,
                             zorder=2 if hit else 1))  # fmt: skip
    boxes = np.asarray(frame["vehicle_boxes"], dtype=np.float64).reshape(-1, 7)
    ids = [int(v) for v in frame["vehicle_ids"]]
    classes = list(frame["vehicle_classes"])
    agents = record.agent_vehicles.get(frame_index, {})
    blocker = int(frame.get("blocker_id", -1))
    for box, vid, cls in zip(boxes, ids, classes, strict=True):
        agent = agents.get(vid)
        edge, width, style = "black", 0.6, "-"
        if agent is not None:
            edge, width = ("#00e5ff", 2.2) if agent[0] == 0 else ("#7a00cc", 1.6)
            style = "-" if agent[1] else "--"
        if vid == blocker:
            edge, width = STATE_COLORS["about to be blocked"], 2.2
        if vid == obstruction:
            edge, width = STATE_COLORS["NLoS"], 2.2
        ax.add_patch(Polygon(_box_polygon(box), closed=True, facecolor=CLASS_COLORS.get(cls, "#555555"),
                             edgecolor=edge, linewidth=width, linestyle=style, zorder=3))  # fmt: skip
        # heading: a black bar across the front quarter of the box
        heading = np.array([np.cos(box[6]), np.sin(box[6])])
        bar = box[:2] + np.outer([0.3 * box[3], 0.5 * box[3]], heading)
        ax.plot(bar[:, 0], bar[:, 1], color="black", linewidth=1.6, zorder=4, clip_on=True)
        label = str(vid) if agent is None else ("ego" if agent[0] == 0 else f"h{agent[0]}")
        ax.text(box[0], box[1], label, fontsize=6, ha="center", va="center", color="white", zorder=5,
                fontweight="bold", clip_on=True)  # fmt: skip
    rsu = np.asarray(frame.get("rsu_antenna_position") or episode["rsu_position"], dtype=np.float64)
    ego = np.asarray(frame["ego_antenna_position"], dtype=np.float64)
    state = link_state(frame)
    ax.plot([rsu[0], ego[0]], [rsu[1], ego[1]], color=STATE_COLORS[state], linewidth=2.0, zorder=4)
    ax.plot(rsu[0], rsu[1], marker="^", markersize=9, color="black", zorder=6)
    ax.text(rsu[0], rsu[1] + 2.5, "RSU", fontsize=7, ha="center", zorder=6, clip_on=True)
    if range_m is None:
        centre = (rsu[:2] + ego[:2]) / 2
        half = max(35.0, 0.5 * float(np.max(np.abs(rsu[:2] - ego[:2]))) + 25.0)
    else:
        centre, half = ego[:2], float(range_m)
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[1] - half, centre[1] + half)
    ax.set_aspect("equal")
    ax.set_facecolor("#3a3a3a")
    ax.tick_params(labelsize=6)
    ax.set_xlabel("x east (m)", fontsize=7)
    ax.set_ylabel("y north (m)", fontsize=7)
    power = float(frame["rx_power_dbm"])
    power_text = "no path" if power <= NO_PATH_DBM + 1 else f"{power:.1f} dBm"
    title = (
        f"frame {frame_index} ({float(frame.get('time_s', frame_index / 10)):.1f} s): {state}, {power_text}"
    )
    if state == "NLoS" and frame.get("obstruction_class"):
        title += f"\nobstructed by {frame['obstruction_class']} #{obstruction}"
    if state == "about to be blocked" and frame.get("blocker_class"):
        title += f"\n{frame['blocker_class']} #{blocker} in {int(frame['steps_to_blockage'])} step(s)"
    ax.set_title(title, fontsize=8, color=STATE_COLORS[state])


def _draw_views(axes: list[Any], agent_row: dict[str, Any] | None, who: str) -> None:
    names = list(agent_row["camera_names"]) if agent_row is not None else []
    for k, ax in enumerate(axes):
        ax.set_xticks([])
        ax.set_yticks([])
        if agent_row is None or k >= len(agent_row["images"]):
            ax.set_title(f"{who}: no data", fontsize=7)
            ax.set_facecolor("#eeeeee")
            continue
        ax.imshow(np.asarray(agent_row["images"][k].convert("RGB")))
        shared = "" if bool(agent_row.get("shared", True)) else " (not shared)"
        ax.set_title(f"{who} {names[k]}{shared}", fontsize=7)


def _draw_timeline(ax: Any, record: EpisodeRecord, chosen: list[int]) -> None:
    frames = record.frames
    t = np.array(record.frame_indices)
    power = np.array([float(f["rx_power_dbm"]) for f in frames])
    threshold = float(record.episode.get("availability_threshold_dbm", -80.0))
    valid = power > NO_PATH_DBM + 1
    floor = min(threshold - 20.0, float(power[valid].min()) - 5.0) if valid.any() else threshold - 20.0
    shown = np.where(valid, power, floor)
    nlos = np.array([not bool(f["los"]) for f in frames])
    for index in np.flatnonzero(nlos):
        ax.axvspan(t[index] - 0.5, t[index] + 0.5, color=STATE_COLORS["NLoS"], alpha=0.12, linewidth=0)
    ax.plot(t, shown, color="black", linewidth=1.2, marker=".", markersize=3, label="received power")
    ax.axhline(
        threshold, color="#1f77b4", linestyle="--", linewidth=1.0, label=f"{threshold:.0f} dBm threshold"
    )
    ax.set_xlim(t.min() - 0.5, t.max() + 0.5)
    ax.set_ylim(floor - 3.0, max(threshold, float(shown.max())) + 8.0)
    for frame_index in chosen:
        ax.axvline(frame_index, color=STATE_COLORS[link_state(record.frame(frame_index))], linewidth=1.5)
        ax.text(frame_index, ax.get_ylim()[1], f" t={frame_index}", fontsize=7, va="top")
    ax.set_xlabel("frame (10 Hz)", fontsize=8)
    ax.set_ylabel("ego Rx power (dBm)", fontsize=8)
    ax.tick_params(labelsize=7)
    ax.legend(fontsize=7, loc="lower left")
    ax.set_title("received power from the RSU (shaded: NLoS; bottom line: no path)", fontsize=8)


def render_show(
    dataset_dir: str | Path,
    episode_id: int,
    frame_indices: list[int],
    out_path: str | Path,
    helper: int | None = None,
    range_m: float | None = None,
    dpi: int = 110,
) -> Path:
    """Write the PNG of `frame_indices` of episode `episode_id` to `out_path` and return its path.

    Args:
        dataset_dir: a `bev-connector simulate` output folder.
        episode_id: the episode to draw.
        frame_indices: frames to draw (one row of panels each).
        out_path: PNG file to write (its folder must exist or be creatable).
        helper: also show the camera views of this agent index (1..5).
        range_m: half-width of the BEV map around the ego; default fits the RSU and the ego.
        dpi: output resolution.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not frame_indices:
        raise ValueError("--frames needs at least one frame index")
    record = load_episode(dataset_dir, episode_id)
    present = record.frame_indices
    bad = [f for f in frame_indices if f not in present]
    if bad:
        raise ValueError(
            f"--frames {bad} not in episode {episode_id}: it has frames {present[0]}..{present[-1]}"
        )
    if helper is not None and helper < 1:
        raise ValueError(f"--helper must be an agent index >= 1 (0 is the ego), got {helper}")
    first_ego = record.agent(frame_indices[0], 0)
    num_views = len(first_ego["camera_names"]) if first_ego is not None else 3
    views = num_views * (2 if helper is not None else 1)
    rows = len(frame_indices)
    figure = plt.figure(figsize=(4.6 + 1.9 * views, 3.9 * rows + 2.0))
    grid = figure.add_gridspec(
        rows + 1, 1 + views, height_ratios=[3.9] * rows + [1.7], width_ratios=[2.9] + [1.0] * views,
        hspace=0.4, wspace=0.18,
    )  # fmt: skip
    for row, frame_index in enumerate(frame_indices):
        lidar_agents = [0] if helper is None else [0, helper]
        _draw_bev(figure.add_subplot(grid[row, 0]), record, frame_index, range_m, lidar_agents)
        ego_axes = [figure.add_subplot(grid[row, 1 + k]) for k in range(num_views)]
        _draw_views(ego_axes, record.agent(frame_index, 0), "ego")
        if helper is not None:
            helper_axes = [figure.add_subplot(grid[row, 1 + num_views + k]) for k in range(num_views)]
            _draw_views(helper_axes, record.agent(frame_index, helper), f"h{helper}")
    _draw_timeline(figure.add_subplot(grid[rows, :]), record, frame_indices)
    weather = record.episode.get("weather", "")
    figure.suptitle(
        f"episode {episode_id} ({weather}, {record.episode.get('split', '')})\n"
        "cyan = ego (box, LiDAR dots), purple = helpers (dashed: not shared; violet dots: the shown helper's LiDAR); "
        "outline: orange = future blocker, red = obstruction",
        fontsize=9,
    )
    out = Path(out_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(out, dpi=dpi, bbox_inches="tight")
    plt.close(figure)
    return out


def summary(record: EpisodeRecord) -> str:
    """One JSON line: frames, LoS share, availability share, blockage positives of the episode."""
    frames = record.frames
    return json.dumps(
        {
            "episode_id": int(record.episode["episode_id"]),
            "frames": len(frames),
            "los_share": round(float(np.mean([bool(f["los"]) for f in frames])), 3),
            "available_share": round(float(np.mean([int(f["label_available"]) for f in frames])), 3),
            "blockage_positives": int(sum(int(f["label_blockage"]) == 1 for f in frames)),
        }
    )
