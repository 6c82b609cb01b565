"""Instructions, answers and answer parsing for the three V2I link tasks.

Every task is a yes/no question about the RSU -> ego link:

- `los`: is there a line of sight now? (1 = yes)
- `availability`: is the received power at or above the threshold (default -80 dBm) now? (1 = yes)
- `blockage`: the link is clear now; will the line of sight be blocked within the next 3 frames? (1 = yes)

Answers always start with a fixed verdict word per label (`CANDIDATE_ANSWERS`): `"Yes"` for label 1 and `"No"`
for label 0, followed by ` - ` and a reason sentence where one is known. `parse_answer` reads the verdict back, so
generated text can be scored; candidate scoring compares the likelihood of the verdicts.
"""

from __future__ import annotations

import re

TASKS = ("los", "availability", "blockage")
# how cards and reports name the tasks
TASK_NAMES = {"los": "LoS/NLoS", "availability": "link availability", "blockage": "blockage risk"}
# label of the positions the loss (and the scoring) skips: prompt, injected tokens, padding
IGNORE_INDEX = -100
# who could see the object that decides a question's label (the samples' `stratum` column)
STRATA = ("ego_visible", "helper_only", "nobody")

INSTRUCTION_TEMPLATES: dict[str, tuple[str, ...]] = {
    "los": (
        "Is there a line-of-sight path between the roadside unit and the ego vehicle right now?",
        "Does the ego vehicle currently have line of sight to the RSU?",
        "Can the RSU's signal reach the ego vehicle over a direct, unobstructed path at this moment?",
        "Is the direct path from the roadside unit to the ego vehicle free of obstacles now?",
        "Answer yes or no: is the RSU-to-ego link in line of sight at the current time step?",
    ),
    "availability": (
        "Is the RSU link available to the ego vehicle right now, with received power of at least {threshold} dBm?",
        "Does the ego vehicle receive the roadside unit with a power of {threshold} dBm or more at this moment?",
        "Is the received signal from the RSU strong enough (>= {threshold} dBm) for the ego vehicle now?",
        "Can the ego vehicle use the RSU link at the current time step (received power >= {threshold} dBm)?",
        "Answer yes or no: is the RSU-to-ego link above the {threshold} dBm availability threshold now?",
    ),
    "blockage": (
        "The ego vehicle has line of sight to the RSU now. Will it be blocked within the next {horizon} time steps?",
        "Is the currently clear RSU-to-ego line of sight expected to be blocked in the next {horizon} frames?",
        "Will an obstacle cut the direct path between the roadside unit and the ego vehicle within {horizon} steps?",
        "Looking {horizon} time steps ahead: will the ego vehicle lose its line of sight to the RSU?",
        "Answer yes or no: is a blockage of the RSU-to-ego link coming within the next {horizon} time steps?",
    ),
}

# The canonical answers that evaluation scores: label -> verdict text (every answer starts with it).
CANDIDATE_ANSWERS: dict[str, dict[int, str]] = {task: {1: "Yes", 0: "No"} for task in TASKS}

_DEFAULT_REASONS: dict[str, dict[int, str]] = {
    "los": {
        1: "the roadside unit has a clear line of sight to the ego vehicle",
        0: "the line of sight between the roadside unit and the ego vehicle is obstructed",
    },
    "availability": {
        1: "the received power from the roadside unit is above the availability threshold",
        0: "the received power from the roadside unit is below the availability threshold",
    },
    "blockage": {
        1: "an obstacle is expected to block the line of sight soon",
        0: "the line of sight is expected to stay clear over the next time steps",
    },
}

_VERDICT = re.compile(r"^\W*(yes|no)\b", re.IGNORECASE)


def _check_task(task: str) -> None:
    if task not in TASKS:
        raise ValueError(f"task must be one of {TASKS}, got {task!r}")


def num_templates(task: str) -> int:
    """Number of paraphrase templates of a task."""
    _check_task(task)
    return len(INSTRUCTION_TEMPLATES[task])


def instruction_for(task: str, template_index: int, threshold_dbm: float = -80.0, horizon: int = 3) -> str:
    """The instruction of `task` in paraphrase `template_index` (taken modulo the number of templates).

    Args:
        task: `los`, `availability` or `blockage`.
        template_index: which paraphrase (any int; wraps around).
        threshold_dbm: the availability threshold quoted in availability questions.
        horizon: the blockage horizon in time steps quoted in blockage questions.
    """
    _check_task(task)
    templates = INSTRUCTION_TEMPLATES[task]
    return templates[int(template_index) % len(templates)].format(
        threshold=f"{threshold_dbm:g}", horizon=horizon
    )


def answer_for(task: str, label: int, reason: str = "") -> str:
    """A natural answer: the verdict word of `label`, then ` - ` and the reason (a default one when empty).

    Example: `answer_for("blockage", 1, "a bus is expected to block the line of sight in about 2 time steps")`
    -> `"Yes - a bus is expected to block the line of sight in about 2 time steps."`
    """
    _check_task(task)
    if label not in (0, 1):
        raise ValueError(f"label must be 0 or 1, got {label!r}")
    reason = (reason or _DEFAULT_REASONS[task][int(label)]).strip().rstrip(".")
    return f"{CANDIDATE_ANSWERS[task][int(label)]} - {reason}."


def parse_answer(task: str, text: str) -> int | None:
    """The label of an answer from its leading verdict word (`Yes` -> 1, `No` -> 0); None when it has none."""
    _check_task(task)
    match = _VERDICT.match(text or "")
    if match is None:
        return None
    word = match.group(1).lower()
    for label, verdict in CANDIDATE_ANSWERS[task].items():
        if verdict.lower() == word:
            return label
    return None


def blockage_reason(blocker_class: str, steps: int) -> str:
    """`"a bus is expected to block the line of sight in about 2 time steps"` (class may be `building`)."""
    article = "an" if blocker_class[:1].lower() in "aeiou" else "a"
    unit = "time step" if steps == 1 else "time steps"
    return f"{article} {blocker_class} is expected to block the line of sight in about {steps} {unit}"


def blocked_reason(blocker_class: str) -> str:
    """`"a truck blocks the line of sight"` for an NLoS frame whose blocker is known."""
    article = "an" if blocker_class[:1].lower() in "aeiou" else "a"
    return f"{article} {blocker_class} blocks the line of sight"
