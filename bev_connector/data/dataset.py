"""A torch `Dataset` of instruction samples with their cached collaborative BEV windows, for connector training.

One item is one question of `DIR/samples[split]` (docs/data_format.md): the tokenised chat prompt (with the
connector's placeholder tokens) followed by the answer, the instruction's own tokens (read by the Q-Former) and
`bev [A, T, C, H, W]`, `poses [A, T, 6]`, `agent_mask [A]` gathered from a BEV feature cache of the same
dataset folder. Features are read from the memory-mapped cache per item; nothing is re-encoded.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import datasets
import numpy as np
import torch
from torch.utils.data import Dataset

from ..configuration_bev_connector import BevConnectorConfig
from ..encoder.cache import BevFeatureCache
from ..encoder.window import gather_window
from ..prompting import LAYOUTS, encode_examples
from ..sim.weather import WEATHERS
from ..tasks import IGNORE_INDEX, TASKS, answer_for

CACHE_FOLDER = "bev_cache"
SAMPLE_COLUMNS = (
    "sample_id",
    "episode_id",
    "frame_index",
    "task",
    "weather",
    "instruction",
    "answer",
    "label",
)


def load_samples(dataset_dir: str | os.PathLike[str], split: str) -> Any:
    """`DIR/samples[split]` as a `datasets.Dataset`; a `ValueError` names a missing folder, split or columns.

    Only the requested split is read (`datasets` cannot load a `DatasetDict` folder with an empty split).
    """
    folder = Path(dataset_dir) / "samples"
    index = folder / "dataset_dict.json"
    if not index.is_file():
        raise ValueError(
            f"dataset_dir {str(dataset_dir)!r} has no samples/ DatasetDict: is it a `bev-connector simulate` output?"
        )
    splits = json.loads(index.read_text()).get("splits", [])
    if split not in splits:
        raise ValueError(f"split {split!r} is not in {folder}: available splits are {sorted(splits)}")
    state = json.loads((folder / split / "state.json").read_text())
    if not state.get("_data_files"):
        raise ValueError(f"split {split!r} of {folder} is empty (the dataset has no episode in it)")
    samples = datasets.Dataset.load_from_disk(str(folder / split))
    if len(samples) == 0:
        raise ValueError(f"split {split!r} of {folder} is empty (the dataset has no episode in it)")
    missing = [c for c in SAMPLE_COLUMNS if c not in samples.column_names]
    if missing:
        raise ValueError(f"{folder}[{split!r}] lacks the columns {missing} of docs/data_format.md")
    return samples


def open_feature_cache(dataset_dir: str | os.PathLike[str], cache_name: str | None = None) -> BevFeatureCache:
    """The BEV feature cache `DIR/bev_cache/<cache_name>`; with no name, the folder's only complete cache."""
    root = Path(dataset_dir) / CACHE_FOLDER
    if cache_name is not None:
        return BevFeatureCache.open(dataset_dir, cache_name)
    complete = sorted(p.name for p in root.glob("*") if (p / "cache.json").is_file()) if root.is_dir() else []
    if not complete:
        raise ValueError(
            f"no BEV feature cache in {root}: run `bev-connector encode` on {str(dataset_dir)!r} first"
        )
    if len(complete) > 1:
        raise ValueError(f"{root} holds several caches {complete}: choose one with cache_name")
    return BevFeatureCache.open(dataset_dir, complete[0])


def cache_modality(cache: BevFeatureCache) -> str:
    """The sensors the cached features were encoded from."""
    return str(cache.info.get("modality", cache.config.modality))


def connector_fields_from_cache(cache: BevFeatureCache) -> dict[str, Any]:
    """The `BevConnectorConfig` fields a cache fixes: channels, grid size and range, modality."""
    channels, height, width = cache.feature_shape
    return {
        "bev_channels": int(channels),
        "bev_height": int(height),
        "bev_width": int(width),
        "bev_range_m": float(cache.config.bev_range_m),
        "modality": cache_modality(cache),
    }


def load_rsu_positions(dataset_dir: str | os.PathLike[str]) -> dict[int, np.ndarray]:
    """`{episode_id: [3] float32}` the RSU antenna's world position of every episode (`DIR/episodes`)."""
    folder = Path(dataset_dir) / "episodes"
    if not (folder / "state.json").is_file():
        raise ValueError(
            f"dataset_dir {str(dataset_dir)!r} has no episodes/ table (it holds the RSU positions): is it a "
            "`bev-connector simulate` output?"
        )
    table = datasets.Dataset.load_from_disk(str(folder)).select_columns(["episode_id", "rsu_position"])[:]
    return {
        int(e): np.asarray(p, dtype=np.float32)
        for e, p in zip(table["episode_id"], table["rsu_position"], strict=True)
    }


def check_cache_matches(cache: BevFeatureCache, config: BevConnectorConfig) -> None:
    """Raise a `ValueError` naming the field where the cache and the connector disagree."""
    for name, value in connector_fields_from_cache(cache).items():
        expected = getattr(config, name)
        if value != expected:
            raise ValueError(
                f"BEV feature cache {cache.path} has {name}={value!r}, but the connector expects "
                f"{name}={expected!r}: encode with a matching encoder or build the connector for this cache"
            )


def balanced_task_indices(tasks: Sequence[str], seed: int) -> list[int]:
    """Row indices that repeat each task's rows until every task has as many as the most frequent one.

    Each task's rows are taken whole as often as they fit, then a seeded random subset fills the remainder, so
    no row of a task appears more than once more than another. The result is in row order of the repeats
    (a training sampler shuffles it).

    Example: tasks `[los, los, los, blockage]` -> `[0, 1, 2, 3, 3, 3]`.
    """
    rows: dict[str, list[int]] = {}
    for index, task in enumerate(tasks):
        rows.setdefault(task, []).append(index)
    target = max((len(r) for r in rows.values()), default=0)
    rng = np.random.default_rng(seed)
    indices: list[int] = []
    for task_rows in rows.values():
        whole, remainder = divmod(target, len(task_rows))
        indices += task_rows * whole
        indices += sorted(rng.choice(task_rows, size=remainder, replace=False).tolist())
    return sorted(indices)


def _check_subset(name: str, values: Sequence[str] | None, allowed: Sequence[str]) -> list[str] | None:
    if values is None:
        return None
    values = [values] if isinstance(values, str) else list(values)
    unknown = [v for v in values if v not in allowed]
    if not values or unknown:
        raise ValueError(f"{name} must be a non-empty subset of {list(allowed)}, got {values}")
    return values


class BevInstructionDataset(Dataset):
    """Instruction samples of one split with their BEV windows, tokenised for `BevInjectedModel`.

    Args:
        dataset_dir: a `bev-connector simulate` output folder with a BEV feature cache.
        split: `train`, `validation` or `test` (any split of `DIR/samples`).
        tokenizer: the frozen backbone's tokenizer (its chat template is used when it has one).
        config: the connector's config (window length, agents, grid, injected-token count).
        cache: a `BevFeatureCache`, a cache name under `DIR/bev_cache/`, or `None` for the folder's only cache.
        tasks: keep only these tasks (`los`, `availability`, `blockage`).
        weathers: keep only these weathers (`noon`, `night`, `rain`).
        num_helpers: keep helpers `1..num_helpers` and mask the others (0 = ego only); `None` keeps all.
        max_samples: keep at most this many samples (a seeded random subset).
        balance_tasks: repeat the samples of the rarer tasks until each task has as many samples as the most
            frequent one (`balanced_task_indices`; applied after `max_samples`). For training: blockage is asked
            on clear frames only, so it is the rarest task. Within a task the class balance is kept.
        seed: seed of that subset and of the balancing.
        system_prompt: system message for chat templates (`None`: the connector config's `system_prompt`, the
            one it was trained with, or the template's own default when that is `None` too).
        layout: `"placeholder"` (the connector's tokens replace `<bev>` tokens in the chat prompt) or `"prefix"`.
        sample_ids: keep only the samples of these ids (applied first; an id the split lacks is an error).

    Items (see `BevDataCollator`): `input_ids` `[L]`, `prompt_length`, `instruction_input_ids` `[L_i]`, `bev`
    `[A, T, C, H, W]` (float16), `poses` `[A, T, 6]`, `agent_mask` `[A]`, `rsu_position` `[3]` (the RSU
    antenna's world position, from `DIR/episodes`), `task_index`, `class_label`, and the strings `sample_id`,
    `task`, `weather`.
    """

    def __init__(
        self,
        dataset_dir: str | os.PathLike[str],
        split: str,
        tokenizer: Any,
        config: BevConnectorConfig,
        *,
        cache: BevFeatureCache | str | None = None,
        tasks: Sequence[str] | None = None,
        weathers: Sequence[str] | None = None,
        num_helpers: int | None = None,
        max_samples: int | None = None,
        balance_tasks: bool = False,
        seed: int = 0,
        system_prompt: str | None = None,
        layout: str = "placeholder",
        sample_ids: Sequence[str] | None = None,
    ) -> None:
        tasks = _check_subset("tasks", tasks, TASKS)
        weathers = _check_subset("weathers", weathers, WEATHERS)
        if num_helpers is not None and not (
            isinstance(num_helpers, int) and 0 <= num_helpers < config.max_agents
        ):
            raise ValueError(
                f"num_helpers must be an integer in 0..{config.max_agents - 1}, got {num_helpers!r}"
            )
        if max_samples is not None and (not isinstance(max_samples, int) or max_samples < 1):
            raise ValueError(f"max_samples must be a positive integer, got {max_samples!r}")
        if layout not in LAYOUTS:
            raise ValueError(f"layout must be one of {LAYOUTS}, got {layout!r}")
        self.dataset_dir = Path(dataset_dir)
        self.split = split
        self.config = config
        self.num_helpers = num_helpers
        samples = load_samples(dataset_dir, split)
        if sample_ids is not None:
            wanted = set(sample_ids)
            rows = [i for i, sample_id in enumerate(samples["sample_id"]) if sample_id in wanted]
            if len(rows) != len(wanted):
                raise ValueError(
                    f"sample_ids: {len(wanted) - len(rows)} of the {len(wanted)} ids are not in split {split!r} "
                    f"of {self.dataset_dir}"
                )
            samples = samples.select(rows)
        self.cache = cache if isinstance(cache, BevFeatureCache) else open_feature_cache(dataset_dir, cache)
        check_cache_matches(self.cache, config)
        if tasks is not None:
            samples = samples.filter(lambda task: task in tasks, input_columns="task")
        if weathers is not None:
            samples = samples.filter(lambda weather: weather in weathers, input_columns="weather")
        if max_samples is not None and len(samples) > max_samples:
            samples = samples.shuffle(seed=seed).select(range(max_samples))
        if balance_tasks and len(samples) > 0:
            samples = samples.select(balanced_task_indices(samples["task"], seed))
        if len(samples) == 0:
            raise ValueError(
                f"split {split!r} of {self.dataset_dir} has no samples for tasks={tasks} weathers={weathers}"
            )
        columns = samples.select_columns(list(SAMPLE_COLUMNS))[:]
        self.sample_id: list[str] = columns["sample_id"]
        self.episode_id = np.asarray(columns["episode_id"], dtype=np.int64)
        self.frame_index = np.asarray(columns["frame_index"], dtype=np.int64)
        self.task: list[str] = columns["task"]
        self.weather: list[str] = columns["weather"]
        self.label = np.asarray(columns["label"], dtype=np.int64)
        self.rsu_position = load_rsu_positions(dataset_dir)
        unknown = sorted(set(self.task) - set(TASKS))
        if unknown:
            raise ValueError(f"split {split!r} holds unknown tasks {unknown}; known tasks are {list(TASKS)}")
        if system_prompt is None:
            system_prompt = getattr(config, "system_prompt", None)
        self._tokenise(tokenizer, columns["instruction"], columns["answer"], system_prompt, layout)

    def _tokenise(
        self,
        tokenizer: Any,
        instructions: list[str],
        answers: list[str],
        system_prompt: str | None,
        layout: str,
    ) -> None:
        """Prompt + answer ids, prompt lengths and instruction ids of every sample, unpadded."""
        self._tokenizer = tokenizer
        self.input_ids: list[list[int]] = []
        self.prompt_length: list[int] = []
        chunk = 512
        for start in range(0, len(instructions), chunk):
            encoding = encode_examples(
                tokenizer,
                instructions[start : start + chunk],
                answers[start : start + chunk],
                num_injected_tokens=self.config.num_injected_tokens,
                layout=layout,
                system=system_prompt,
            )
            for ids, mask, labels in zip(
                encoding["input_ids"], encoding["attention_mask"], encoding["labels"], strict=True
            ):
                keep = mask.bool()
                ids, labels = ids[keep], labels[keep]
                self.input_ids.append(ids.tolist())
                self.prompt_length.append(int((labels == IGNORE_INDEX).long().cumprod(0).sum()))
        self.instruction_input_ids: list[list[int]] = tokenizer(list(instructions))["input_ids"]
        limit = self.config.max_instruction_tokens
        for sample_id, ids in zip(self.sample_id, self.instruction_input_ids, strict=True):
            if len(ids) > limit:
                raise ValueError(
                    f"sample {sample_id}: the instruction has {len(ids)} tokens, more than the connector's "
                    f"max_instruction_tokens={limit}"
                )

    def __len__(self) -> int:
        return len(self.sample_id)

    def __getitem__(self, index: int) -> dict[str, Any]:
        config = self.config
        window = gather_window(
            self.cache,
            self.cache.frames_meta,
            int(self.episode_id[index]),
            int(self.frame_index[index]),
            config.num_frames,
            config.temporal_window,
            config.max_agents,
        )
        agent_mask = torch.from_numpy(window.agent_mask.copy())
        if self.num_helpers is not None:
            agent_mask[1 + self.num_helpers :] = False
        return {
            "input_ids": torch.tensor(self.input_ids[index], dtype=torch.long),
            "prompt_length": self.prompt_length[index],
            "instruction_input_ids": torch.tensor(self.instruction_input_ids[index], dtype=torch.long),
            "bev": torch.from_numpy(window.bev),
            "poses": torch.from_numpy(window.poses),
            "agent_mask": agent_mask,
            "rsu_position": torch.from_numpy(self.rsu_position[int(self.episode_id[index])]),
            "task_index": TASKS.index(self.task[index]),
            "class_label": int(self.label[index]),
            "sample_id": self.sample_id[index],
            "task": self.task[index],
            "weather": self.weather[index],
        }

    def class_first_tokens(self) -> torch.Tensor:
        """`[len(TASKS), 2]` the first answer token of class 0 and class 1 of each task, `-1` where not unique.

        Answers start with the verdict word of their label (`bev_connector.tasks.answer_for`: "No" /
        "Yes"), so scoring the two first tokens at the first answer position is the log-likelihood choice between
        the two verdicts. The tokens come from the templates' canonical answers, checked against the first answer
        token of every kept sample; a task whose classes do not start with one distinct token each gets `-1`.
        """
        table = torch.full((len(TASKS), 2), -1, dtype=torch.long)
        tasks = np.asarray(self.task)
        for task_index, task in enumerate(TASKS):
            first = [
                self._tokenizer(answer_for(task, label), add_special_tokens=False)["input_ids"][0]
                for label in (0, 1)
            ]
            observed = {
                label: {
                    self.input_ids[i][self.prompt_length[i]]
                    for i in np.flatnonzero((tasks == task) & (self.label == label))
                }
                for label in (0, 1)
            }
            consistent = all(observed[label] <= {first[label]} for label in (0, 1))
            if first[0] != first[1] and consistent:
                table[task_index] = torch.tensor(first)
        return table

    def label_counts(self) -> dict[str, dict[int, int]]:
        """`{task: {label: count}}` of the kept samples."""
        counts: dict[str, dict[int, int]] = {}
        for task, label in zip(self.task, self.label.tolist(), strict=True):
            counts.setdefault(task, {0: 0, 1: 0})[label] += 1
        return counts
