"""References that bound every results table: majority classes, shortcut rules and a geometric oracle.

Each reference answers the questions of one sample split as `EvalRecord`s, so the metrics, breakdowns and
paired intervals of the learned systems apply to it unchanged. None of them is trained; each reads a few
columns of the simulated dataset (docs/data_format.md) and runs in seconds on the `small` preset.

- **Majority.** `majority_records(source="train")` answers every question of a task with the training split's
  most frequent label (the floor a learned system must beat); `source="test"` uses the evaluated split's own
  majority, which no system can know but which is the accuracy of answering a constant.
- **Shortcuts** (`shortcut_records`). Rules a system can satisfy from the ego's own link history, which tell
  whether a task needs any perception at all:
  - LoS: persistence, "LoS at t = LoS at t-1";
  - availability: "available = LoS" (the LoS at t itself; where this scores high, availability is LoS
    renamed);
  - blockage: "just cleared", Yes when the link was blocked (NLoS) at t-1 or t-2: on data where a second
    blocker follows a cleared one at a fixed gap this solves the hidden cases without seeing anything.
  Only frames up to t are read (the rules never see the future); frames before the episode's start count as
  LoS.
- **Oracle** (`oracle_records`). Perfect perception with a constant-velocity forecast: every vehicle's true
  box (`frames.vehicle_boxes`) is moved on by its last displacement (t-1 -> t) for `k = 1..horizon` frames,
  the ego's antenna too, and the link is called cut when the segment RSU antenna -> ego antenna crosses a
  vehicle box or a static box (`episodes.static_boxes`) in 3-D. LoS at t is "not cut at t" (no forecast
  needed); blockage is "cut at some t+k"; availability is "not cut at t, and the free-space power at the
  RSU-ego distance reaches the threshold" (Friis with the dataset's stored link budget, `simulation.json`:
  transmit power, both antennas' peak gains, carrier, threshold). It knows no reflection, no antenna pattern
  off boresight and no rain loss, so it calls every NLoS frame unavailable and a LoS frame near the range
  limit available: a strong reference for availability, not a bound. With `visible_only=True` the oracle knows only the objects the ego's LiDAR hit with at least
  `min_points` points in the causal window `t-T+1..t` (`agent_frames.lidar_object_ids` of agent 0): the limit
  of an ego that perceives what it sees perfectly. Only stored geometry is read, never a label; what it cannot
  know is what the ray tracer adds beyond boxes (diffraction around a corner counts as NLoS in both) and any
  manoeuvre that breaks constant velocity (braking, turning, a vehicle that enters the scene after t).
  With `visible_to="shared"` it knows the objects that the ego's or any helper's LiDAR hit, counting a helper's
  sweep only at the frames it was shared (`agent_frames.shared`): the limit of perfect collaborative perception.
  Between the two visible oracles lies what the helpers can add; above the shared one, only what nobody saw.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..geometry import segments_cross_boxes
from ..tasks import TASKS
from .metrics import EvalRecord

SPLITS = ("train", "validation", "test")
SAMPLE_FIELDS = {"stratum": "stratum", "family": "scene_family"}
SPEED_OF_LIGHT = 299_792_458.0  # m/s
STATIC_ID_OFFSET = 10000  # object ids >= this are static objects (docs/data_format.md)
DEFAULT_HORIZON = 3
JUST_CLEARED_FRAMES = 2


# --------------------------------------------------------------------------------------------- samples
def _load_split(dataset_dir: str | Path, split: str) -> Any:
    from ..data.dataset import load_samples

    return load_samples(dataset_dir, split)


def sample_rows(dataset_dir: str | Path, split: str) -> dict[str, list]:
    """The columns of a sample split the references need, as lists of length N: `sample_id`, `episode_id`,
    `frame_index`, `task`, `weather`, `label`, and `stratum` / `scene_family` (from the samples'
    `stratum` / `family` when the dataset stores them, else `None` for every row)."""
    samples = _load_split(dataset_dir, split)
    wanted = ["sample_id", "episode_id", "frame_index", "task", "weather", "label"]
    present = [column for column in SAMPLE_FIELDS if column in samples.column_names]
    rows = samples.select_columns(wanted + present)[:]
    for column, field in SAMPLE_FIELDS.items():
        rows[field] = rows.pop(column) if column in present else [None] * len(rows["sample_id"])
    return rows


def sample_fields(dataset_dir: str | Path, split: str) -> dict[str, dict[str, str | None]]:
    """`{sample_id: {"stratum": ..., "scene_family": ...}}` of a split, for `metrics.with_sample_fields`; empty
    when the dataset stores neither field (records then keep `None`)."""
    samples = _load_split(dataset_dir, split)
    present = [column for column in SAMPLE_FIELDS if column in samples.column_names]
    if not present:
        return {}
    rows = samples.select_columns(["sample_id", *present])[:]
    return {
        sample_id: {SAMPLE_FIELDS[column]: rows[column][i] for column in present}
        for i, sample_id in enumerate(rows["sample_id"])
    }


def _records(rows: Mapping[str, list], predict: Callable[[int], int | None]) -> list[EvalRecord]:
    """One record per sample row `i`, answered by `predict(i)` (0, 1, or `None` for undecided)."""
    return [
        EvalRecord(
            sample_id=sample_id,
            episode_id=int(rows["episode_id"][i]),
            task=rows["task"][i],
            weather=rows["weather"][i],
            label=int(rows["label"][i]),
            prediction=predict(i),
            stratum=rows["stratum"][i],
            scene_family=rows["scene_family"][i],
        )
        for i, sample_id in enumerate(rows["sample_id"])
    ]


# -------------------------------------------------------------------------------------------- majority
def task_majorities(rows: Mapping[str, list]) -> dict[str, int]:
    """The most frequent label of each task among sample rows (ties go to 0, as `baselines.majority_label`)."""
    from .baselines import majority_label

    return {
        task: majority_label([lab for t, lab in zip(rows["task"], rows["label"], strict=True) if t == task])
        for task in TASKS
    }


def majority_records(dataset_dir: str | Path, split: str = "test", source: str = "train") -> list[EvalRecord]:
    """Every question of `split` answered with its task's most frequent label in the `source` split.

    Args:
        source: `"train"` (the training split's majority: the floor a learned system must beat) or the evaluated
            split itself (e.g. `"test"`: a constant answer's best accuracy, which no system can know in advance).
    """
    if source not in SPLITS:
        raise ValueError(f"source must be one of {SPLITS}, got {source!r}")
    rows = sample_rows(dataset_dir, split)
    majority = task_majorities(rows if source == split else sample_rows(dataset_dir, source))
    return _records(rows, lambda i: majority[rows["task"][i]])


# ---------------------------------------------------------------------------------------------- frames
@dataclass
class EpisodeGeometry:
    """The stored geometry of one episode, frames in order `0..T-1`.

    Attributes:
        label_los: `[T]` int, the stored LoS label (read only by the shortcut rules, never by the oracle).
        vehicle_boxes: `T` arrays `[M_t, 7]` (`cx, cy, cz, length, width, height, yaw`, world frame, metres).
        vehicle_ids: `T` arrays `[M_t]`.
        rsu: `[T, 3]` RSU antenna, world frame.
        ego_antenna: `[T, 3]` ego antenna, world frame.
        static_boxes: `[K, 7]`; static_ids: `[K]`.
        ego_vehicle_id: the ego's id in `vehicle_ids` (its own box never cuts its link), or -1 if unknown.
        ego_hits: `T` dicts `{object id: LiDAR points of the ego on it at that frame}` (`None` when not loaded).
        shared_hits: the same summed over the ego and every helper whose frame was shared (`None` when not
            loaded).
    """

    label_los: np.ndarray
    vehicle_boxes: list[np.ndarray]
    vehicle_ids: list[np.ndarray]
    rsu: np.ndarray
    ego_antenna: np.ndarray
    static_boxes: np.ndarray
    static_ids: np.ndarray
    ego_vehicle_id: int = -1
    ego_hits: list[dict[int, int]] | None = None
    shared_hits: list[dict[int, int]] | None = None


def _table(dataset_dir: str | Path, name: str) -> Any:
    from ..encoder.inputs import load_split_table

    return load_split_table(dataset_dir, name)


def load_geometry(
    dataset_dir: str | Path, episodes: Sequence[int], with_lidar: bool = False
) -> dict[int, EpisodeGeometry]:
    """`{episode_id: EpisodeGeometry}` of the given episodes, from the `frames`, `episodes` (and with
    `with_lidar`, the LiDAR object ids of `agent_frames`) tables."""
    wanted = {int(e) for e in episodes}
    frames = _table(dataset_dir, "frames")
    ids = np.asarray(frames["episode_id"])
    rows = np.flatnonzero(np.isin(ids, list(wanted)))
    columns = ["episode_id", "frame_index", "label_los", "vehicle_boxes", "vehicle_ids",
               "rsu_antenna_position", "ego_antenna_position"]  # fmt: skip
    f = frames.select(rows).select_columns(columns)[:]
    per_episode: dict[int, list[int]] = {}
    for i, episode in enumerate(f["episode_id"]):
        per_episode.setdefault(int(episode), []).append(i)
    table = _table(dataset_dir, "episodes")
    e = table.select_columns(["episode_id", "static_boxes", "static_ids"])[:]
    static = {
        int(episode): (np.asarray(boxes, np.float64).reshape(-1, 7), np.asarray(sids, np.int64).reshape(-1))
        for episode, boxes, sids in zip(e["episode_id"], e["static_boxes"], e["static_ids"], strict=True)
    }
    result = {}
    for episode, indices in per_episode.items():
        indices = sorted(indices, key=lambda i: int(f["frame_index"][i]))
        frame_numbers = [int(f["frame_index"][i]) for i in indices]
        if frame_numbers != list(range(len(indices))):
            raise ValueError(f"episode {episode} of {dataset_dir} does not hold frames 0..T-1 in full")
        result[episode] = EpisodeGeometry(
            label_los=np.asarray([int(f["label_los"][i]) for i in indices]),
            vehicle_boxes=[np.asarray(f["vehicle_boxes"][i], np.float64).reshape(-1, 7) for i in indices],
            vehicle_ids=[np.asarray(f["vehicle_ids"][i], np.int64).reshape(-1) for i in indices],
            rsu=np.asarray([f["rsu_antenna_position"][i] for i in indices], np.float64),
            ego_antenna=np.asarray([f["ego_antenna_position"][i] for i in indices], np.float64),
            static_boxes=static[episode][0],
            static_ids=static[episode][1],
        )
    if with_lidar:
        _attach_lidar(dataset_dir, result)
    return result


def _attach_lidar(dataset_dir: str | Path, geometry: dict[int, EpisodeGeometry]) -> None:
    """Fill `ego_vehicle_id`, `ego_hits` and `shared_hits` from the ego's rows of `agent_frames` and the shared
    helpers' (only their object ids are read)."""
    agent_frames = _table(dataset_dir, "agent_frames")
    meta = agent_frames.select_columns(["episode_id", "agent_index", "shared"]).with_format("numpy")[:]
    wanted = np.isin(meta["episode_id"], list(geometry)) & ((meta["agent_index"] == 0) | meta["shared"])
    table = agent_frames.select(np.flatnonzero(wanted)).select_columns(
        ["episode_id", "frame_index", "agent_index", "vehicle_id", "lidar_object_ids"]
    ).with_format("numpy")  # fmt: skip
    for episode in geometry.values():
        episode.ego_hits = [{} for _ in range(len(episode.label_los))]
        episode.shared_hits = [{} for _ in range(len(episode.label_los))]
    for row in table:
        episode, t = geometry[int(row["episode_id"])], int(row["frame_index"])
        object_ids, counts = np.unique(np.asarray(row["lidar_object_ids"]).reshape(-1), return_counts=True)
        hits = {int(i): int(c) for i, c in zip(object_ids, counts, strict=True) if i >= 0}
        if int(row["agent_index"]) == 0:
            episode.ego_vehicle_id = int(row["vehicle_id"])
            episode.ego_hits[t] = hits
        total = episode.shared_hits[t]
        for object_id, count in hits.items():
            total[object_id] = total.get(object_id, 0) + count


def _geometry_for(
    dataset_dir: str | Path, rows: Mapping[str, list], with_lidar: bool
) -> dict[int, EpisodeGeometry]:
    return load_geometry(dataset_dir, sorted({int(e) for e in rows["episode_id"]}), with_lidar=with_lidar)


def _horizon(dataset_dir: str | Path) -> int:
    """The blockage look-ahead the labels were made with (`simulation.json`), else 3 frames."""
    path = Path(dataset_dir) / "simulation.json"
    if path.is_file():
        info = json.loads(path.read_text())
        value = info.get("config", info).get("blockage_horizon")
        if value is not None:
            return int(value)
    return DEFAULT_HORIZON


def free_space_range_m(dataset_dir: str | Path) -> float:
    """The RSU-ego distance (m) at which the free-space LoS power falls to the availability threshold, from the
    link budget in the dataset's `simulation.json` (`config.radio`): Friis,
    `P_tx + G_tx + G_rx - 20 log10(4 pi d f / c) = threshold`. Infinite when the file holds no budget."""
    path = Path(dataset_dir) / "simulation.json"
    radio = json.loads(path.read_text()).get("config", {}).get("radio", {}) if path.is_file() else {}
    fields = ("tx_power_dbm", "tx_gain_dbi", "rx_gain_dbi", "frequency_hz", "availability_threshold_dbm")
    if not all(name in radio for name in fields):
        return float("inf")
    margin_db = radio["tx_power_dbm"] + radio["tx_gain_dbi"] + radio["rx_gain_dbi"] - radio["availability_threshold_dbm"]
    wavelength_m = SPEED_OF_LIGHT / radio["frequency_hz"]
    return float(wavelength_m / (4 * np.pi) * 10 ** (margin_db / 20))


# ------------------------------------------------------------------------------------------- shortcuts
def los_persistence(label_los: np.ndarray, t: int) -> int:
    """LoS at t predicted as the stored LoS at t-1 (LoS before the episode's first frame)."""
    return int(label_los[t - 1]) if t >= 1 else 1


def just_cleared(label_los: np.ndarray, t: int, frames: int = JUST_CLEARED_FRAMES) -> int:
    """1 when the link was NLoS at any of `t-frames .. t-1` (frames before the episode count as LoS).

    Reads `label_los[:t]` only: the frame t itself and the future are never looked at.
    """
    past = label_los[max(0, t - frames) : t]
    return int(bool(np.any(past == 0)))


def shortcut_records(dataset_dir: str | Path, split: str = "test") -> list[EvalRecord]:
    """The questions of `split` answered by the shortcut rules (module docstring): LoS persistence, available =
    LoS at t, blockage "just cleared" (NLoS at t-1 or t-2)."""
    rows = sample_rows(dataset_dir, split)
    geometry = _geometry_for(dataset_dir, rows, with_lidar=False)

    def predict(i: int) -> int:
        label_los = geometry[int(rows["episode_id"][i])].label_los
        t, task = int(rows["frame_index"][i]), rows["task"][i]
        if task == "los":
            return los_persistence(label_los, t)
        if task == "availability":
            return int(label_los[t])
        return just_cleared(label_los, t)

    return _records(rows, predict)


# ---------------------------------------------------------------------------------------------- oracle
def segment_hits_boxes(start: np.ndarray, end: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Whether the segment `start -> end` crosses each oriented box (3-D slab test in the box's frame).

    Args:
        start, end: `[3]` world points (metres).
        boxes: `[K, 7]` `cx, cy, cz, length, width, height, yaw` (cz the box centre, yaw about z).

    Returns:
        `[K]` bool; a segment that only touches a face counts as crossing.
    """
    boxes = np.asarray(boxes, np.float64).reshape(-1, 7)
    if len(boxes) == 0:
        return np.zeros(0, dtype=bool)
    return segments_cross_boxes(np.asarray(start, np.float64), np.asarray(end, np.float64), boxes)


VISIBLE_TO = ("ego", "shared")


def _visible(episode: EpisodeGeometry, t: int, num_frames: int, min_points: int, visible_to: str = "ego") -> set[int]:
    """Object ids hit with >= `min_points` LiDAR points over the causal window `t-T+1..t`, by the ego's LiDAR
    (`visible_to="ego"`) or by the ego's and the shared helpers' (`"shared"`)."""
    hits = episode.ego_hits if visible_to == "ego" else episode.shared_hits
    assert hits is not None
    totals: dict[int, int] = {}
    for frame in range(max(0, t - num_frames + 1), t + 1):
        for object_id, count in hits[frame].items():
            totals[object_id] = totals.get(object_id, 0) + count
    return {object_id for object_id, count in totals.items() if count >= min_points}


def snap_to_cells(boxes: np.ndarray, cell_m: float | None) -> np.ndarray:
    """Boxes `[M, 7]` with their centres' x, y moved to the centre of their cell on a world-aligned grid of
    `cell_m` metres (the position a BEV map of that resolution holds); unchanged for `None`."""
    if cell_m is None:
        return boxes
    snapped = np.array(boxes, np.float64, copy=True)
    snapped[:, :2] = (np.floor(snapped[:, :2] / cell_m) + 0.5) * cell_m
    return snapped


def oracle_cut(
    episode: EpisodeGeometry, t: int, steps: int, known: set[int] | None = None, cell_m: float | None = None
) -> bool:
    """Whether the RSU -> ego segment is cut `steps` frames after t under a constant-velocity forecast.

    Every vehicle's box at t moves on by `steps` times its displacement t-1 -> t (none for a vehicle absent at
    t-1, or at t = 0), and so does the ego's antenna; static boxes stay. With `known`, only the objects whose
    ids are in it count. With `cell_m`, the vehicles' positions at t-1 and t, so their velocities too, are only
    known to the cell (`snap_to_cells`): what a perfect map of that resolution tells. The ego's own box never
    cuts its link.
    """
    boxes, ids = snap_to_cells(episode.vehicle_boxes[t], cell_m), episode.vehicle_ids[t]
    antenna = episode.ego_antenna[t]
    if steps and t >= 1:
        previous_boxes = snap_to_cells(episode.vehicle_boxes[t - 1], cell_m)
        previous = dict(zip(episode.vehicle_ids[t - 1].tolist(), previous_boxes, strict=True))
        velocity = np.zeros((len(ids), 3))
        for row, vehicle in enumerate(ids.tolist()):
            if vehicle in previous:  # a vehicle absent at t-1 gets no velocity
                velocity[row] = boxes[row, :3] - previous[vehicle][:3]
        velocity[:, 2] = 0.0  # boxes stay on the ground
        boxes = boxes.copy()
        boxes[:, :3] += steps * velocity
        antenna = antenna + steps * (episode.ego_antenna[t] - episode.ego_antenna[t - 1])
    keep = ids != episode.ego_vehicle_id
    static_boxes, static_ids = episode.static_boxes, episode.static_ids
    if known is not None:
        keep &= np.isin(ids, list(known))
        static_boxes = static_boxes[np.isin(static_ids, list(known))]
    rsu = episode.rsu[t]
    cut_by_vehicle = segment_hits_boxes(rsu, antenna, boxes[keep]).any()
    return bool(cut_by_vehicle or segment_hits_boxes(rsu, antenna, static_boxes).any())


def oracle_records(
    dataset_dir: str | Path,
    split: str = "test",
    visible_only: bool = False,
    num_frames: int = 3,
    min_points: int = 1,
    horizon: int | None = None,
    visible_to: str = "ego",
    cell_m: float | None = None,
) -> list[EvalRecord]:
    """The questions of `split` answered by the constant-velocity geometric oracle (module docstring).

    Args:
        visible_only: know only the objects seen in the window (see `visible_to`).
        visible_to: with `visible_only`, whose LiDAR counts: `"ego"` (the ego-perception limit) or `"shared"`
            (the ego's and the shared helpers': the limit of perfect collaborative perception).
        cell_m: know the vehicles' positions only to a cell of this many metres (`oracle_cut`); `None`: exactly.
        num_frames: the causal window `T` over which a sighting counts (the connectors' default, 3 frames).
        min_points: LiDAR points on an object, summed over the window, for it to count as seen.
        horizon: the blockage look-ahead in frames; `None` reads the dataset's (`simulation.json`), else 3.

    Returns:
        One record per question: LoS = not cut at t; availability = not cut at t and in free-space range
        (`free_space_range_m`); blockage = cut at some t+1..t+horizon.
    """
    if visible_to not in VISIBLE_TO:
        raise ValueError(f"visible_to must be one of {VISIBLE_TO}, got {visible_to!r}")
    rows = sample_rows(dataset_dir, split)
    geometry = _geometry_for(dataset_dir, rows, with_lidar=True)
    steps = _horizon(dataset_dir) if horizon is None else int(horizon)
    reach_m = free_space_range_m(dataset_dir)

    def predict(i: int) -> int:
        episode = geometry[int(rows["episode_id"][i])]
        t, task = int(rows["frame_index"][i]), rows["task"][i]
        known = _visible(episode, t, num_frames, min_points, visible_to) if visible_only else None
        if task == "los":
            return int(not oracle_cut(episode, t, 0, known, cell_m))
        if task == "availability":
            distance = float(np.linalg.norm(episode.ego_antenna[t] - episode.rsu[t]))
            return int(distance <= reach_m and not oracle_cut(episode, t, 0, known, cell_m))
        return int(any(oracle_cut(episode, t, k, known, cell_m) for k in range(1, steps + 1)))

    return _records(rows, predict)


# ----------------------------------------------------------------------------------------------- all
REFERENCES: dict[str, tuple[str, Callable[..., list[EvalRecord]]]] = {
    "train_majority": ("the training split's most frequent label per task", majority_records),
    "test_majority": (
        "the test split's own most frequent label per task (a constant answer's best accuracy)",
        lambda d, split="test": majority_records(d, split, source=split),
    ),
    "shortcuts": (
        "LoS = LoS at t-1; available = LoS at t; blockage = NLoS at t-1 or t-2 (\"just cleared\")",
        shortcut_records,
    ),
    "oracle": (
        "constant-velocity forecast of every true box; link cut = RSU-ego segment crosses a box; "
        "available = not cut and within the free-space range of the stored link budget",
        oracle_records,
    ),
    "oracle_ego_visible": (
        "the same oracle knowing only the objects the ego's LiDAR hit in the causal window",
        lambda d, split="test": oracle_records(d, split, visible_only=True),
    ),
    "oracle_shared_visible": (
        "the same oracle knowing the objects the ego's or a shared helper's LiDAR hit in the causal window",
        lambda d, split="test": oracle_records(d, split, visible_only=True, visible_to="shared"),
    ),
}


def reference_records(
    dataset_dir: str | Path, split: str = "test", cell_m: float | None = None
) -> dict[str, list[EvalRecord]]:
    """`{reference name: records}` of every reference in `REFERENCES` on `split`; with `cell_m`, also the three
    oracles with the vehicles' positions known only to cells of that size (`<name>_cells_<cell_m>m`)."""
    records = {name: function(dataset_dir, split) for name, (_, function) in REFERENCES.items()}
    if cell_m is not None:
        for name, visible in (("oracle", {}), ("oracle_ego_visible", {"visible_only": True}),
                              ("oracle_shared_visible", {"visible_only": True, "visible_to": "shared"})):  # fmt: skip
            records[f"{name}_cells_{cell_m:g}m"] = oracle_records(dataset_dir, split, cell_m=cell_m, **visible)
    return records


def _cell(figures: Mapping[str, Any], task: str) -> str:
    if task not in figures:
        return "-"
    f = figures[task]
    return f"{100 * f['accuracy']:.1f} ({100 * f['balanced_accuracy']:.1f}), n={f['support']}"


def format_reference_table(
    dataset_dir: str | Path, split: str = "test", records: Mapping[str, Sequence[EvalRecord]] | None = None
) -> str:
    """Markdown tables of every reference's accuracy (balanced accuracy) per task on `split`, in percent: all
    questions, then one table per evidence stratum and per weather when the samples store them."""
    from .metrics import breakdown, metrics_by_task

    records = reference_records(dataset_dir, split) if records is None else records
    header = "| reference | " + " | ".join(f"{task} acc (bal-acc)" for task in TASKS) + " |"
    rule = "|" + " --- |" * (len(TASKS) + 1)
    lines = [f"All {split} questions:", "", header[:-1] + "| macro-avg acc |", rule + " --- |"]
    for name, answered in records.items():
        figures = metrics_by_task(answered)
        macro = 100 * figures["overall"]["macro_accuracy"]
        lines.append(f"| {name} | " + " | ".join(_cell(figures, t) for t in TASKS) + f" | {macro:.1f} |")
    for title, key in (("evidence stratum", lambda r: r.stratum), ("weather", lambda r: r.weather)):
        groups = {name: breakdown(answered, key=key) for name, answered in records.items()}
        for group in sorted({g for per_name in groups.values() for g in per_name}):
            lines += ["", f"{split} questions of {title} `{group}`:", "", header, rule]
            for name, per_group in groups.items():
                figures = per_group.get(group, {})
                lines.append(f"| {name} | " + " | ".join(_cell(figures, t) for t in TASKS) + " |")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """`python -m bev_connector.eval.references DATASET [--split test] [--json OUT] [--cell-m M]`: print the references'
    tables (all questions, per stratum, per weather); with `--json`, also write each reference's
    `evaluate_records` report (episode-bootstrap intervals, breakdowns) to OUT."""
    import argparse

    from ..atomic_write import atomic_write_json
    from .metrics import evaluate_records

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dataset", help="a `bev-connector simulate` folder")
    parser.add_argument("--split", default="test", choices=SPLITS)
    parser.add_argument("--json", metavar="OUT", help="also write every reference's full report to this file")
    parser.add_argument(
        "--cell-m",
        type=float,
        default=None,
        help="also run the oracles knowing the vehicles' positions only to cells of this many metres (e.g. 4, "
        "the benchmark grid's): how much a BEV map of that resolution can tell",
    )
    args = parser.parse_args(argv)
    if args.cell_m is not None and not args.cell_m > 0:
        parser.error(f"--cell-m must be > 0 metres, got {args.cell_m}")
    records = reference_records(args.dataset, args.split, args.cell_m)
    print(format_reference_table(args.dataset, args.split, records))
    if args.json:
        reports = {
            name: {"description": REFERENCES[name.split("_cells_")[0]][0], **evaluate_records(answered)}
            for name, answered in records.items()
        }
        atomic_write_json(args.json, {"dataset": str(args.dataset), "split": args.split, "references": reports}, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
