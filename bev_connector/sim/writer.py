"""Write episodes atomically and assemble the Hugging Face dataset (docs/data_format.md).

Per episode (written by the worker that simulated it):

    DIR/episodes_parts/episode_00003/        agent_frames/ frames/ (datasets.save_to_disk) + episode.json
    DIR/episodes_parts/.tmp-episode_00003-*  a half-written episode; never counted, removed on resume

An episode folder is written under a temporary name and renamed when complete (`os.rename` is atomic on one file
system), so a crash never leaves a half-written episode that looks complete. Assembly (when every episode
exists) concatenates the parts into `agent_frames/`, `frames/`, `episodes/`, builds `samples/` (a DatasetDict
split by episode), renders the dataset card and writes `simulation.json`.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from collections import Counter
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

PARTS_DIR = "episodes_parts"
SPLITS = ("train", "validation", "test")


def features():
    """The declared `datasets.Features` of the four tables: `(agent_frames, frames, episodes, samples)`."""
    from datasets import Array2D, Array3D, Features, Image, Sequence, Value

    agent_frames = Features(
        {
            "key": Value("string"),
            "episode_id": Value("int32"),
            "frame_index": Value("int32"),
            "agent_index": Value("int32"),
            "vehicle_id": Value("int32"),
            "weather": Value("string"),
            "pose": Sequence(Value("float32"), length=6),
            "pose_true": Sequence(Value("float32"), length=6),
            "shared": Value("bool"),
            "images": Sequence(Image()),
            "camera_names": Sequence(Value("string")),
            "intrinsics": Array3D(shape=(None, 3, 3), dtype="float32"),
            "extrinsics": Array3D(shape=(None, 4, 4), dtype="float32"),
            "lidar_points": Array2D(shape=(None, 4), dtype="float32"),
            "lidar_object_ids": Sequence(Value("int32")),
        }
    )
    frames = Features(
        {
            "key": Value("string"),
            "episode_id": Value("int32"),
            "frame_index": Value("int32"),
            "time_s": Value("float32"),
            "weather": Value("string"),
            "rx_power_dbm": Value("float32"),
            "los": Value("bool"),
            "num_paths": Value("int32"),
            "path_summary": Value("string"),
            "label_los": Value("int32"),
            "label_available": Value("int32"),
            "label_blockage": Value("int32"),
            "blocker_id": Value("int32"),
            "blocker_class": Value("string"),
            "steps_to_blockage": Value("int32"),
            "obstruction_id": Value("int32"),
            "obstruction_class": Value("string"),
            "family": Value("string"),
            "obstruction_ego_points": Value("int32"),
            "obstruction_helper_points": Value("int32"),
            "blocker_ego_points": Value("int32"),
            "blocker_helper_points": Value("int32"),
            "vehicle_boxes": Array2D(shape=(None, 7), dtype="float32"),
            "vehicle_ids": Sequence(Value("int32")),
            "vehicle_classes": Sequence(Value("string")),
            "rsu_antenna_position": Sequence(Value("float32"), length=3),
            "ego_antenna_position": Sequence(Value("float32"), length=3),
        }
    )
    episodes = Features(
        {
            "episode_id": Value("int32"),
            "split": Value("string"),
            "weather": Value("string"),
            "family": Value("string"),
            "seed": Value("int64"),
            "num_frames": Value("int32"),
            "num_agents": Value("int32"),
            "static_boxes": Array2D(shape=(None, 7), dtype="float32"),
            "static_ids": Sequence(Value("int32")),
            "static_classes": Sequence(Value("string")),
            "static_materials": Sequence(Value("string")),
            "rsu_position": Sequence(Value("float32"), length=3),
            "carrier_frequency_hz": Value("float64"),
            "tx_power_dbm": Value("float32"),
            "tx_gain_dbi": Value("float32"),
            "rx_gain_dbi": Value("float32"),
            "availability_threshold_dbm": Value("float32"),
        }
    )
    samples = Features(
        {
            "sample_id": Value("string"),
            "episode_id": Value("int32"),
            "frame_index": Value("int32"),
            "task": Value("string"),
            "weather": Value("string"),
            "instruction": Value("string"),
            "answer": Value("string"),
            "label": Value("int32"),
            "reason": Value("string"),
            "family": Value("string"),
            "stratum": Value("string"),
            "stratum_source": Value("string"),
            "evidence_object_id": Value("int32"),
            "evidence_ego_points": Value("int32"),
            "evidence_helper_points": Value("int32"),
        }
    )
    return agent_frames, frames, episodes, samples


def episode_dir_name(episode_index: int) -> str:
    return f"episode_{episode_index:05d}"


def completed_episodes(out_dir: str | os.PathLike) -> set[int]:
    """Indices of the episodes whose folders are complete (renamed into place)."""
    parts = Path(out_dir) / PARTS_DIR
    if not parts.is_dir():
        return set()
    done = set()
    for entry in parts.iterdir():
        if entry.is_dir() and entry.name.startswith("episode_") and (entry / "episode.json").is_file():
            done.add(int(entry.name.split("_")[1]))
    return done


def remove_partial_episodes(out_dir: str | os.PathLike) -> list[str]:
    """Delete half-written episode folders left by a crash; returns their names."""
    parts = Path(out_dir) / PARTS_DIR
    removed = []
    if parts.is_dir():
        for entry in parts.iterdir():
            if entry.name.startswith(".tmp-"):
                shutil.rmtree(entry, ignore_errors=True)
                removed.append(entry.name)
    return removed


def write_episode(out_dir: str | os.PathLike, result) -> Path:
    """Write one `EpisodeResult` atomically (temporary folder + rename); returns the final folder."""
    import datasets
    from datasets import Dataset

    datasets.disable_progress_bars()  # the simulator's own bar counts frames
    agent_features, frame_features, _, _ = features()
    parts = Path(out_dir) / PARTS_DIR
    parts.mkdir(parents=True, exist_ok=True)
    index = int(result.episode["episode_id"])
    final = parts / episode_dir_name(index)
    if final.exists():
        raise FileExistsError(f"episode {index} is already complete in {final}")
    temp = Path(tempfile.mkdtemp(prefix=f".tmp-{episode_dir_name(index)}-", dir=parts))
    Dataset.from_list(result.agent_frames, features=agent_features).save_to_disk(str(temp / "agent_frames"))
    Dataset.from_list(result.frames, features=frame_features).save_to_disk(str(temp / "frames"))
    episode = {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in result.episode.items()}
    with open(temp / "episode.json", "w") as handle:
        json.dump({"episode": episode, "stats": result.stats}, handle)
    os.rename(temp, final)
    return final


def read_episode_json(out_dir: str | os.PathLike, episode_index: int) -> dict[str, Any]:
    with open(Path(out_dir) / PARTS_DIR / episode_dir_name(episode_index) / "episode.json") as handle:
        return json.load(handle)


def assign_splits(
    num_episodes: int,
    seed: int,
    weathers: Sequence[str] | None = None,
    validation_fraction: float = 0.1,
    test_fraction: float = 0.1,
) -> list[str]:
    """Split of every episode (80/10/10 by episode by default, `validation_fraction` / `test_fraction`; seeded).

    Validation and test get one episode each when there are at least 3 episodes, test gets one with 2, a single
    episode is `train`. With `weathers` (one per episode), each held-out split then holds as many weathers as it
    has episodes, up to all of them: a random draw of 5 test episodes out of the `paper` preset's 30 noon / 10
    night / 10 rain misses a weather for about half the seeds, and Fig. 4 needs every weather in the test split.
    Where the draw left one out, that weather's first `train` episode in the draw order takes the place of the
    split's last-drawn episode of its most frequent weather. Only weathers with two or more `train` episodes are
    moved, so none leaves training; a draw that already covers the weathers is kept as it is.
    """
    if num_episodes >= 3:
        n_val = max(1, int(round(validation_fraction * num_episodes)))
        n_test = max(1, int(round(test_fraction * num_episodes)))
    elif num_episodes == 2:
        n_val, n_test = 0, 1
    else:
        n_val, n_test = 0, 0
    if weathers is not None and len(weathers) != num_episodes:
        raise ValueError(f"weathers must name one weather per episode ({num_episodes}), got {len(weathers)}")
    draw = np.random.default_rng(np.random.SeedSequence([seed, 0x5B])).permutation(num_episodes)
    order = [int(k) for k in draw]
    splits = ["train"] * num_episodes
    for k in order[:n_test]:
        splits[k] = "test"
    for k in order[n_test : n_test + n_val]:
        splits[k] = "validation"
    if weathers is not None:
        for split in ("test", "validation"):
            _cover_weathers(splits, list(weathers), order, split)
    return splits


def _cover_weathers(splits: list[str], weathers: list[str], order: list[int], split: str) -> None:
    """Swap `train` episodes into `split` (in place) until it holds min(its size, all weathers) weathers."""
    while True:
        members = [k for k in order if splits[k] == split]
        counts = Counter(weathers[k] for k in members)
        if len(counts) >= len(members):
            return
        train = [k for k in order if splits[k] == "train"]
        train_counts = Counter(weathers[k] for k in train)
        movable = [k for k in train if weathers[k] not in counts and train_counts[weathers[k]] >= 2]
        if not movable:
            return
        incoming = movable[0]
        most = max(counts.values())
        outgoing = [k for k in members if counts[weathers[k]] == most][-1]
        splits[outgoing], splits[incoming] = "train", split
