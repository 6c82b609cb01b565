"""The shares that say whether a dataset can test collaboration: families, evidence strata, how far availability
is its own question, and what the simplest shortcut rules score.

Everything is computed from the `frames` label and evidence columns (one question per frame and task, whatever
`templates_per_sample` is), so it can be recomputed from a published dataset:

- `families`: episodes and frames per scenario family;
- `strata`: questions per split, task, stratum and label, at the dataset's `evidence_min_points`: those decided
  by an object (`neg`, `pos`) apart from those that take their family's stratum (`family_neg`, `family_pos`);
- `threshold_sensitivity`: the questions decided by an object per stratum at other thresholds (1, 5, 10, 20
  LiDAR points);
- `p_available_given_los`, `p_available_given_nlos`: availability is its own question when both are far from 0/1;
- `p_blockage_given_just_cleared`: share of positives among blockage questions whose link was blocked at t-1 or
  t-2 (clear at t);
- `shortcuts`: accuracy of "LoS lost in the last 2 frames -> Yes" on blockage and of "available = LoS" on
  availability, with each task's majority class for reference.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Sequence
from typing import Any

from ..tasks import STRATA, TASKS
from .evidence import stratum_of
from .families import DEFAULT_FAMILY, FAMILIES, NOMINAL_STRATUM
from .writer import SPLITS

SENSITIVITY_THRESHOLDS = (1, 5, 10, 20)
_LABEL = {"los": "label_los", "availability": "label_available", "blockage": "label_blockage"}


def _ratio(num: int, den: int) -> float | None:
    return round(num / den, 4) if den else None


def questions(frames_rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """One record per asked question: `episode_id`, `frame_index`, `task`, `label`, `family`, the ego's and best
    helper's points on the deciding object (-1: none), `nominal` stratum and the `just_cleared` flag (blocked at
    t-1 or t-2, clear at t) and the frame's LoS flag."""
    by_episode: dict[int, dict[int, dict[str, Any]]] = defaultdict(dict)
    for row in frames_rows:
        by_episode[int(row["episode_id"])][int(row["frame_index"])] = row
    out = []
    for episode_id in sorted(by_episode):
        rows = by_episode[episode_id]
        for t in sorted(rows):
            row = rows[t]
            family = row.get("family") or DEFAULT_FAMILY
            just_cleared = bool(row["label_los"]) and any(
                (t - k) in rows and not rows[t - k]["label_los"] for k in (1, 2)
            )
            for task in TASKS:
                label = int(row[_LABEL[task]])
                if label < 0:
                    continue
                prefix = "blocker" if task == "blockage" else "obstruction"
                out.append(
                    {
                        "episode_id": episode_id,
                        "frame_index": t,
                        "task": task,
                        "label": label,
                        "family": family,
                        "nominal": NOMINAL_STRATUM[family],
                        "ego_points": int(row[f"{prefix}_ego_points"]),
                        "helper_points": int(row[f"{prefix}_helper_points"]),
                        "los": int(row["label_los"]),
                        "just_cleared": just_cleared,
                    }
                )
    return out


def dataset_shares(
    frames_rows: Sequence[dict[str, Any]],
    episode_families: Sequence[str],
    splits: Sequence[str],
    min_points: int,
    thresholds: Sequence[int] = SENSITIVITY_THRESHOLDS,
) -> dict[str, Any]:
    """The shares of a dataset (module docstring), all JSON-able.

    Args:
        frames_rows: the `frames` label and evidence columns of every frame.
        episode_families: family of every episode.
        splits: split of every episode.
        min_points: the dataset's LiDAR-point threshold for a sighting.
        thresholds: thresholds of the sensitivity table.
    """
    records = questions(frames_rows)
    split_of = dict(enumerate(splits))
    families: dict[str, Any] = {}
    for name in FAMILIES:
        episodes = [e for e, f in enumerate(episode_families) if f == name]
        if episodes:
            families[name] = {
                "episodes": len(episodes),
                "share": round(len(episodes) / len(episode_families), 4),
                "test_episodes": sum(split_of[e] == "test" for e in episodes),
            }

    def strata_table(min_pts: int) -> dict[str, Any]:
        # per stratum: questions decided by an object (`neg`, `pos`) and those that take their family's stratum
        # (`family_neg`, `family_pos`: no deciding object; they do not depend on the threshold)
        table: dict[str, Any] = {}
        for split in (*SPLITS, "all"):
            per_task = {}
            for task in TASKS:
                cell = {s: {"neg": 0, "pos": 0, "family_neg": 0, "family_pos": 0} for s in STRATA}
                for r in records:
                    if r["task"] == task and (split == "all" or split_of[r["episode_id"]] == split):
                        stratum = stratum_of(r["ego_points"], r["helper_points"], min_pts, r["nominal"])
                        key = ("pos" if r["label"] else "neg") if r["ego_points"] >= 0 else (
                            "family_pos" if r["label"] else "family_neg")  # fmt: skip
                        cell[stratum][key] += 1
                per_task[task] = cell
            table[split] = per_task
        return table

    def availability_given(los: int, split: str | None = None) -> float | None:
        rows = [r for r in records if r["task"] == "availability" and r["los"] == los]
        if split:
            rows = [r for r in rows if split_of[r["episode_id"]] == split]
        return _ratio(sum(r["label"] for r in rows), len(rows))

    shortcuts: dict[str, Any] = {}
    for split in (*SPLITS, "all"):
        rows = [r for r in records if split == "all" or split_of[r["episode_id"]] == split]
        block = [r for r in rows if r["task"] == "blockage"]
        avail = [r for r in rows if r["task"] == "availability"]
        cleared = [r for r in block if r["just_cleared"]]
        shortcuts[split] = {
            "blockage_questions": len(block),
            "just_cleared_yes_accuracy": _ratio(sum(int(r["just_cleared"]) == r["label"] for r in block), len(block)),
            "blockage_majority_accuracy": _ratio(
                max(sum(r["label"] for r in block), len(block) - sum(r["label"] for r in block)), len(block)
            ),
            "just_cleared_questions": len(cleared),
            "p_blockage_given_just_cleared": _ratio(sum(r["label"] for r in cleared), len(cleared)),
            "availability_questions": len(avail),
            "available_equals_los_accuracy": _ratio(sum(r["los"] == r["label"] for r in avail), len(avail)),
            "availability_majority_accuracy": _ratio(
                max(sum(r["label"] for r in avail), len(avail) - sum(r["label"] for r in avail)), len(avail)
            ),
            "p_available_given_los": availability_given(1, None if split == "all" else split),
            "p_available_given_nlos": availability_given(0, None if split == "all" else split),
        }
    return {
        "families": families,
        "evidence_min_points": min_points,
        "strata": strata_table(min_points),
        # questions decided by an object, per stratum, at other thresholds
        "threshold_sensitivity": {
            str(k): {
                split: {task: {s: v["neg"] + v["pos"] for s, v in cell.items()} for task, cell in per.items()}
                for split, per in strata_table(k).items()
                if split in ("test", "all")
            }
            for k in thresholds
        },
        "p_available_given_los": shortcuts["all"]["p_available_given_los"],
        "p_available_given_nlos": shortcuts["all"]["p_available_given_nlos"],
        "p_blockage_given_just_cleared": shortcuts["all"]["p_blockage_given_just_cleared"],
        "shortcuts": shortcuts,
    }


def format_shares(shares: dict[str, Any]) -> list[str]:
    """Human-readable lines of `dataset_shares` (for the CLI summary)."""
    lines = [
        "families: "
        + ", ".join(
            f"{name} {v['episodes']} ({100 * v['share']:.0f} %, {v['test_episodes']} test)"
            for name, v in shares["families"].items()
        )
    ]

    def pct(x: float | None) -> str:
        return "n/a" if x is None else f"{100 * x:.1f} %"

    lines.append(
        f"P(available | LoS) {pct(shares['p_available_given_los'])}, P(available | NLoS) "
        f"{pct(shares['p_available_given_nlos'])}, P(blockage | just cleared) "
        f"{pct(shares['p_blockage_given_just_cleared'])} ({shares['shortcuts']['all']['just_cleared_questions']} "
        "just-cleared blockage questions)"
    )
    for split, row in shares["shortcuts"].items():
        lines.append(
            f"shortcuts {split}: 'LoS lost in the last 2 frames -> Yes' {pct(row['just_cleared_yes_accuracy'])} "
            f"(blockage majority {pct(row['blockage_majority_accuracy'])}, {row['blockage_questions']} questions); "
            f"'available = LoS' {pct(row['available_equals_los_accuracy'])} (availability majority "
            f"{pct(row['availability_majority_accuracy'])})"
        )
    k = shares["evidence_min_points"]
    for split, per in shares["strata"].items():
        cells = []
        for task, cell in per.items():
            cells.append(
                f"{task} "
                + " ".join(
                    f"{s} {v['neg']}/{v['pos']}"
                    + (f" (+{v['family_neg']}/{v['family_pos']} by family)" if v["family_neg"] + v["family_pos"] else "")
                    for s, v in cell.items()
                )
            )
        lines.append(f"strata {split} (neg/pos decided by an object, >= {k} LiDAR points): " + "; ".join(cells))
    for threshold, per in shares["threshold_sensitivity"].items():
        test = per.get("test", {})
        lines.append(
            f"strata test, questions decided by an object, at >= {threshold} points: "
            + "; ".join(f"{task} " + " ".join(f"{s} {n}" for s, n in cell.items()) for task, cell in test.items())
        )
    return lines


def simulate_shares(config, episodes: Sequence[int] | None = None, progress: bool = True) -> dict[str, Any]:
    """The shares of a preset from its labels alone: every episode's traffic, radio and LiDAR, no cameras and
    nothing written (the labels and strata are those of the full dataset: the cameras draw from their own
    random stream). About half the cost of a full simulation per frame.

    Args:
        config: the dataset configuration.
        episodes: episode indices to simulate (default: all); splits are those of the full dataset.
        progress: print one line per episode.

    Returns:
        `dataset_shares` of the simulated episodes, plus `episodes`, `frames`, `wall_s` and `cpu_s_per_stage`.
    """
    import time

    from .episode import simulate_episode
    from .writer import assign_splits

    indices = list(range(config.num_episodes)) if episodes is None else [int(e) for e in episodes]
    splits_all = assign_splits(
        config.num_episodes, config.seed, config.episode_weathers(), config.validation_fraction,
        config.test_fraction,
    )  # fmt: skip
    families_all = config.episode_families()
    keep = ("episode_id", "frame_index", "label_los", "label_available", "label_blockage", "family",
            "obstruction_ego_points", "obstruction_helper_points", "blocker_ego_points", "blocker_helper_points")  # fmt: skip
    rows: list[dict[str, Any]] = []
    cpu: dict[str, float] = defaultdict(float)
    start = time.perf_counter()
    for k, episode in enumerate(indices):
        result = simulate_episode(config, episode, render_cameras=False)
        for stage, seconds in result.stats["cpu_s"].items():
            cpu[stage] += seconds
        # renumber 0.. so the shares see only the simulated episodes
        rows += [{**{c: f[c] for c in keep}, "episode_id": k} for f in result.frames]
        if progress:
            print(f"episode {episode} ({families_all[episode]}, {splits_all[episode]}): "
                  f"{time.perf_counter() - start:.0f} s", flush=True)  # fmt: skip
    shares = dataset_shares(
        rows, [families_all[e] for e in indices], [splits_all[e] for e in indices], config.evidence_min_points
    )
    shares["episodes"] = len(indices)
    shares["frames"] = len(rows)
    shares["wall_s"] = round(time.perf_counter() - start, 2)
    shares["cpu_s_per_stage"] = {k: round(v, 2) for k, v in cpu.items()}
    return shares
