"""Assemble the finished episodes into the dataset folder, with the summary, `simulation.json` and the card."""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from collections import defaultdict
from pathlib import Path
from typing import Any

from ..atomic_write import atomic_write_json, atomic_write_text
from ..tasks import TASKS
from .card import package_versions, render_dataset_card
from .config import SimulationConfig
from .samples import episode_samples
from .shares import dataset_shares
from .writer import PARTS_DIR, SPLITS, assign_splits, completed_episodes, episode_dir_name, features

TABLES = ("agent_frames", "frames", "episodes", "samples")
LABEL_FIELDS = {"los": "label_los", "availability": "label_available", "blockage": "label_blockage"}
EVIDENCE_COLUMNS = ("family", "obstruction_id", "blocker_id", "obstruction_ego_points", "obstruction_helper_points",
                    "blocker_ego_points", "blocker_helper_points")  # fmt: skip


def folder_size_bytes(path: str | os.PathLike) -> int:
    return sum(f.stat().st_size for f in Path(path).rglob("*") if f.is_file())


def _share(numerator: int, denominator: int) -> float | None:
    return round(numerator / denominator, 4) if denominator else None


def _from_rows(rows: list[dict[str, Any]], features):
    """A Dataset with these features (also for an empty split: `from_list([])` loses the schema)."""
    from datasets import Dataset

    if rows:
        return Dataset.from_list(rows, features=features)
    return Dataset.from_dict({name: [] for name in features}, features=features)


def summarize(
    config: SimulationConfig,
    parts: list[dict[str, Any]],
    frames_rows: list[dict[str, Any]],
    splits: list[str],
) -> dict[str, Any]:
    """The run summary: label balance per task and weather, blocker visibility per split, distances, sizes.

    Args:
        config: the dataset config.
        parts: `episode.json` content of every episode (episode order).
        frames_rows: label columns of all frames (`weather`, `label_*`).
        splits: split of every episode.
    """
    balance: dict[str, dict[str, list[int]]] = {task: defaultdict(lambda: [0, 0]) for task in TASKS}
    for row in frames_rows:
        for task, column in LABEL_FIELDS.items():
            label = int(row[column])
            if label >= 0:
                balance[task][row["weather"]][label] += 1
                balance[task]["all"][label] += 1
    visibility = {}
    for split in SPLITS:
        events = [
            event
            for part, episode_split in zip(parts, splits, strict=True)
            if episode_split == split
            for event in part["stats"]["blockage_events"]
        ]
        by_vehicle = [e for e in events if e["vehicle"]]
        visibility[split] = {
            "blockage_events": len(events),
            "vehicle_blockage_events": len(by_vehicle),
            "share_hit_by_ego_lidar": _share(sum(e["ego"] for e in by_vehicle), len(by_vehicle)),
            "share_hit_by_a_helper_lidar": _share(sum(e["helper"] for e in by_vehicle), len(by_vehicle)),
            "share_hit_by_helper_not_ego": _share(
                sum(e["helper"] and not e["ego"] for e in by_vehicle), len(by_vehicle)
            ),
        }
    max_distance = max(p["stats"]["max_rsu_ego_distance_m"] for p in parts)
    outside = sum(p["stats"]["frames_rsu_outside_bev"] for p in parts)
    timings: dict[str, float] = defaultdict(float)
    cpu: dict[str, float] = defaultdict(float)
    for part in parts:
        for stage, seconds in part["stats"]["timings_s"].items():
            timings[stage] += seconds
        for stage, seconds in part["stats"].get("cpu_s", {}).items():
            cpu[stage] += seconds
    return {
        "label_balance": {
            task: {w: {"neg": v[0], "pos": v[1]} for w, v in per.items()} for task, per in balance.items()
        },
        "visibility": visibility,
        "max_rsu_ego_distance_m": round(max_distance, 2),
        "frames_rsu_outside_bev_range": outside,
        "rsu_within_bev_range": outside == 0,
        "bev_range_m": config.bev_range_m,
        "stage_seconds_total": {k: round(v, 2) for k, v in timings.items()},
        "stage_cpu_seconds_total": {k: round(v, 2) for k, v in cpu.items()},
    }


def assemble_dataset(
    out_dir: str | os.PathLike,
    config: SimulationConfig,
    run_info: dict[str, Any] | None = None,
    keep_parts: bool = False,
    parquet: bool = False,
) -> dict[str, Any]:
    """Build `agent_frames/`, `frames/`, `episodes/`, `samples/`, `README.md` and `simulation.json` in `out_dir`.

    Args:
        out_dir: the output folder holding `episodes_parts/` with every episode of `config`.
        config: the dataset config.
        run_info: timing of the generating run (`wall_s`, `frames_simulated`, `workers`) for the summary.
        keep_parts: keep the per-episode parts (default: delete them once the dataset is written).
        parquet: also export every table to `DIR/parquet/<table>[-<split>].parquet`.

    Returns:
        The summary (also stored in `simulation.json`).
    """
    import datasets

    progress_was_on = datasets.is_progress_bar_enabled()
    datasets.disable_progress_bars()
    try:
        return _assemble(out_dir, config, run_info, keep_parts, parquet)
    finally:
        if progress_was_on:
            datasets.enable_progress_bars()


def _assemble(out_dir, config, run_info, keep_parts, parquet) -> dict[str, Any]:
    from datasets import Dataset, DatasetDict, concatenate_datasets, load_from_disk

    out = Path(out_dir)
    missing = sorted(set(range(config.num_episodes)) - completed_episodes(out))
    if missing:
        raise RuntimeError(f"cannot assemble: episodes {missing} are not finished in {out / PARTS_DIR}")
    agent_features, frame_features, episode_features, sample_features = features()
    splits = assign_splits(
        config.num_episodes,
        config.seed,
        config.episode_weathers(),
        config.validation_fraction,
        config.test_fraction,
    )
    parts, part_dirs = [], []
    for index in range(config.num_episodes):
        part_dir = out / PARTS_DIR / episode_dir_name(index)
        with open(part_dir / "episode.json") as handle:
            parts.append(json.load(handle))
        part_dirs.append(part_dir)
    sizes = [folder_size_bytes(d) for d in part_dirs]

    agent_frames = concatenate_datasets([load_from_disk(str(d / "agent_frames")) for d in part_dirs])
    frames = concatenate_datasets([load_from_disk(str(d / "frames")) for d in part_dirs])
    episodes = Dataset.from_list(
        [{**part["episode"], "split": split} for part, split in zip(parts, splits, strict=True)],
        features=episode_features,
    )
    sample_rows: dict[str, list[dict[str, Any]]] = {split: [] for split in SPLITS}
    label_columns = ["episode_id", "frame_index", "weather", "rx_power_dbm", "obstruction_class", "blocker_class",
                     "steps_to_blockage", *LABEL_FIELDS.values(), *EVIDENCE_COLUMNS]  # fmt: skip
    light_frames = frames.select_columns(label_columns).to_list()
    by_episode: dict[int, list[dict[str, Any]]] = defaultdict(list)
    for row in light_frames:
        by_episode[int(row["episode_id"])].append(row)
    for index in range(config.num_episodes):
        sample_rows[splits[index]].extend(episode_samples(config, by_episode[index]))
    samples = DatasetDict({split: _from_rows(rows, sample_features) for split, rows in sample_rows.items()})

    # Write every table under a temporary name, then move into place.
    staging = Path(tempfile.mkdtemp(prefix=".tmp-assemble-", dir=out))
    agent_frames.cast(agent_features).save_to_disk(str(staging / "agent_frames"))
    frames.cast(frame_features).save_to_disk(str(staging / "frames"))
    episodes.save_to_disk(str(staging / "episodes"))
    # an empty split needs one explicit (empty) shard, or datasets cannot load it back
    samples.save_to_disk(
        str(staging / "samples"), num_shards={s: 1 for s in samples if len(samples[s]) == 0} or None
    )
    for table in TABLES:
        target = out / table
        if target.exists():
            shutil.rmtree(target)
        os.rename(staging / table, target)
    shutil.rmtree(staging, ignore_errors=True)
    if parquet:
        export_parquet(out)

    summary = summarize(config, parts, light_frames, splits)
    summary["shares"] = dataset_shares(
        light_frames, config.episode_families(), splits, config.evidence_min_points
    )
    summary["num_episodes"] = config.num_episodes
    summary["num_frames_total"] = len(frames)
    summary["num_agent_frames_total"] = len(agent_frames)
    summary["split_episodes"] = {s: [i for i, x in enumerate(splits) if x == s] for s in SPLITS}
    summary["samples_per_split"] = {s: len(samples[s]) for s in SPLITS}
    summary["episode_size_mb"] = [round(s / 1e6, 2) for s in sizes]
    summary["mean_episode_size_mb"] = round(sum(sizes) / len(sizes) / 1e6, 2)
    summary["dataset_size_mb"] = round(sum(folder_size_bytes(out / t) for t in TABLES) / 1e6, 2)
    if run_info:
        summary["run"] = run_info
        if run_info.get("wall_s"):
            summary["frames_per_second"] = round(run_info["frames_simulated"] / run_info["wall_s"], 3)
    simulation = {"preset": config.preset, "fingerprint": config.fingerprint(), "config": config.to_dict(),
                  "versions": package_versions(), "summary": summary}  # fmt: skip
    # atomic: simulation.json marks the folder finished, so it must never be seen half-written
    atomic_write_text(out / "README.md", str(render_dataset_card(config, summary)))
    atomic_write_json(out / "simulation.json", simulation, indent=2)
    if not keep_parts:
        shutil.rmtree(out / PARTS_DIR, ignore_errors=True)
    return summary


def export_parquet(out_dir: str | os.PathLike) -> list[str]:
    """Write every table of an assembled dataset as parquet files under `DIR/parquet/`."""
    from datasets import load_from_disk

    out = Path(out_dir)
    target = out / "parquet"
    target.mkdir(exist_ok=True)
    written = []
    for table in TABLES:
        data = load_from_disk(str(out / table))
        items = data.items() if hasattr(data, "items") else [(None, data)]
        for split, dataset in items:
            path = target / (f"{table}-{split}.parquet" if split else f"{table}.parquet")
            dataset.to_parquet(str(path))
            written.append(str(path))
    return written


def push_dataset_to_hub(out_dir: str | os.PathLike, repo_id: str, private: bool = False) -> None:
    """Upload the tables (as configs of one dataset repository) and the card. Needs network and a token."""
    from datasets import load_from_disk
    from huggingface_hub import DatasetCard

    out = Path(out_dir)
    for table in TABLES:
        load_from_disk(str(out / table)).push_to_hub(repo_id, config_name=table, private=private)
    DatasetCard.load(str(out / "README.md")).push_to_hub(repo_id)
