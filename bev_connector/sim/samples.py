"""Question samples of one episode from its `frames` rows: instruction paraphrases, answers with reasons."""

from __future__ import annotations

from typing import Any

import numpy as np

from ..tasks import (
    TASKS,
    answer_for,
    blockage_reason,
    blocked_reason,
    instruction_for,
    num_templates,
)
from .config import SimulationConfig
from .evidence import stratum_of
from .families import DEFAULT_FAMILY, NOMINAL_STRATUM
from .radio import NO_PATH_DBM


def _reason(task: str, frame: dict[str, Any], threshold_dbm: float, horizon: int) -> tuple[int, str]:
    """`(label, reason)` of one task at one frame; label -1 when the task is not asked there."""
    obstruction = frame["obstruction_class"]
    power = float(frame["rx_power_dbm"])
    if task == "los":
        label = int(frame["label_los"])
        if label == 1:
            return 1, "the roadside unit has a clear line of sight to the ego vehicle"
        return 0, blocked_reason(obstruction) if obstruction else ""
    if task == "availability":
        label = int(frame["label_available"])
        if power <= NO_PATH_DBM:
            return label, "no propagation path from the roadside unit reaches the ego vehicle"
        side = "above" if label == 1 else "below"
        text = f"the received power of about {power:.0f} dBm is {side} the {threshold_dbm:g} dBm threshold"
        if label == 0 and obstruction:
            text = f"{blocked_reason(obstruction)} and {text}"
        return label, text
    label = int(frame["label_blockage"])
    if label == 1:
        blocker = frame["blocker_class"]
        steps = int(frame["steps_to_blockage"])
        return 1, blockage_reason(blocker, steps) if blocker else ""
    if label == 0:
        return 0, f"the line of sight is expected to stay clear over the next {horizon} time steps"
    return -1, ""


def evidence_of(task: str, frame: dict[str, Any], min_points: int) -> dict[str, Any]:
    """The evidence columns of one question (`evidence.py`): family, stratum, where it comes from (`object` or
    `family`), the deciding object's id (-1 none) and the ego's / best shared helper's LiDAR points on it."""
    family = frame.get("family") or DEFAULT_FAMILY
    if task == "blockage":
        ego, helper = int(frame["blocker_ego_points"]), int(frame["blocker_helper_points"])
        object_id = int(frame["blocker_id"]) if ego >= 0 else -1
    else:
        ego, helper = int(frame["obstruction_ego_points"]), int(frame["obstruction_helper_points"])
        object_id = int(frame["obstruction_id"]) if ego >= 0 else -1
    return {
        "family": family,
        "stratum": stratum_of(ego, helper, min_points, NOMINAL_STRATUM[family]),
        "stratum_source": "object" if ego >= 0 else "family",
        "evidence_object_id": object_id,
        "evidence_ego_points": ego,
        "evidence_helper_points": helper,
    }


def episode_samples(config: SimulationConfig, frames: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Samples of one episode: for every frame and task where the task is asked, `templates_per_sample`
    distinct paraphrases (chosen by the episode's seeded `samples` stream)."""
    if not frames:
        return []
    episode_id = int(frames[0]["episode_id"])
    rng = config.rng(episode_id, "samples")
    threshold = config.radio.availability_threshold_dbm
    horizon = config.blockage_horizon
    out = []
    for frame in frames:
        for task in TASKS:
            count = num_templates(task)
            chosen = rng.permutation(count)[: min(config.templates_per_sample, count)]
            label, reason = _reason(task, frame, threshold, horizon)
            if label < 0:
                continue
            answer = answer_for(task, label, reason)
            evidence = evidence_of(task, frame, config.evidence_min_points)
            for template in np.sort(chosen):
                out.append(
                    {
                        "sample_id": f"{episode_id}/{frame['frame_index']}/{task}/{int(template)}",
                        "episode_id": episode_id,
                        "frame_index": int(frame["frame_index"]),
                        "task": task,
                        "weather": frame["weather"],
                        "instruction": instruction_for(task, int(template), threshold, horizon),
                        "answer": answer,
                        "label": label,
                        "reason": reason,
                        **evidence,
                    }
                )
    return out
