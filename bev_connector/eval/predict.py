"""Answer one instruction about one sample with a trained connector, and time the query.

    >>> from bev_connector.eval.predict import load_connector_model, load_sample, predict
    >>> model, tokenizer = load_connector_model("runs/bev_injection/connector")
    >>> sample = load_sample("data/small", "3/41/blockage/0", model.config)
    >>> predict(model, sample, tokenizer=tokenizer)
    Prediction(text='Yes, a bus is expected to block ...', label=1, latency_s=0.41, ...)

`latency_s` is the wall time of one query from the instruction text to the decoded answer (tokenising, the
connector, the frozen LLM's generation, parsing); the BEV features come from the cache, so encoding is not in it.
"""

from __future__ import annotations

import os
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from ..configuration_bev_connector import BevConnectorConfig
from ..prompting import encode_examples
from .scoring import generate_texts


@dataclass
class Prediction:
    """The answer to one query.

    Attributes:
        text: the generated answer.
        label: the verdict parsed from it (1 = LoS / available / will be blocked, 0 = not), `None` when the text
            could not be parsed or the task is unknown.
        latency_s: wall time of the query in seconds.
        task: the task the answer was parsed for (`None` if unknown).
        instruction: the instruction asked.
    """

    text: str
    label: int | None
    latency_s: float
    task: str | None = None
    instruction: str | None = None


def _query_item(
    model: nn.Module, tokenizer: Any, sample: Mapping[str, Any], instruction: str, system_prompt: str | None
) -> dict[str, Any]:
    """A scoring item (see `bev_connector.eval.scoring`) asking `instruction` about `sample`'s BEV window, under
    `system_prompt` or, when that is None, the one the connector was trained with."""
    if system_prompt is None:
        system_prompt = getattr(model.config, "system_prompt", None)
    for key in ("bev", "poses", "agent_mask"):
        if key not in sample:
            raise ValueError(f"sample needs {key!r} (bev [A, T, C, H, W], poses [A, T, 6], agent_mask [A])")
    if getattr(model.config, "use_link_geometry", False) and sample.get("rsu_position") is None:
        raise ValueError(
            "this connector draws the link: the sample needs 'rsu_position' (the RSU's world [3])"
        )
    encoding = encode_examples(
        tokenizer, [instruction], num_injected_tokens=model.config.num_injected_tokens, system=system_prompt
    )
    ids = encoding["input_ids"][0][encoding["attention_mask"][0].bool()]
    return {
        "sample_id": sample.get("sample_id", "query"),
        "task": sample.get("task"),
        "input_ids": ids,
        "prompt_length": int(ids.numel()),
        "instruction_input_ids": torch.tensor(tokenizer(instruction)["input_ids"]),
        "bev": torch.as_tensor(sample["bev"]),
        "poses": torch.as_tensor(sample["poses"]),
        "agent_mask": torch.as_tensor(sample["agent_mask"]),
        **(
            {}
            if sample.get("rsu_position") is None
            else {"rsu_position": torch.as_tensor(sample["rsu_position"])}
        ),
    }


def predict(
    model: nn.Module,
    sample: Mapping[str, Any],
    instruction: str | None = None,
    *,
    tokenizer: Any = None,
    task: str | None = None,
    max_new_tokens: int = 32,
    system_prompt: str | None = None,
) -> Prediction:
    """Answer `instruction` (default: the sample's own) about one sample with a BEV-injected model.

    Args:
        model: a `BevInjectedModel` (e.g. from `load_connector_model`).
        sample: a dict with `bev [A, T, C, H, W]`, `poses [A, T, 6]`, `agent_mask [A]`, `rsu_position [3]` (for a
            connector with `use_link_geometry`) and, optionally, `instruction`, `task`, `sample_id` (what
            `load_sample` returns).
        instruction: the question; defaults to `sample["instruction"]`.
        tokenizer: the backbone's tokenizer; defaults to `model.tokenizer`.
        task: the task used to parse the answer; defaults to `sample["task"]`. Give it when you ask a free-form
            question of a known task; with no task the answer is returned unparsed (`label=None`).
        max_new_tokens: generation budget.
        system_prompt: system message for chat templates; defaults to the one the connector was trained with
            (`model.config.system_prompt`).
    """
    from ..tasks import parse_answer

    tokenizer = tokenizer if tokenizer is not None else getattr(model, "tokenizer", None)
    if tokenizer is None:
        raise ValueError("predict needs the backbone's tokenizer: pass tokenizer= or set model.tokenizer")
    instruction = instruction if instruction is not None else sample.get("instruction")
    if not instruction:
        raise ValueError(
            "predict needs an instruction: pass instruction= or a sample with an 'instruction' field"
        )
    task = task if task is not None else sample.get("task")
    start = time.perf_counter()
    item = _query_item(model, tokenizer, sample, instruction, system_prompt)
    was_training = model.training
    model.eval()
    try:
        text = generate_texts(model, tokenizer, [item], max_new_tokens=max_new_tokens)[0]
    finally:
        model.train(was_training)
    label = parse_answer(task, text) if task is not None else None
    latency = time.perf_counter() - start
    return Prediction(text=text, label=label, latency_s=latency, task=task, instruction=instruction)


def check_num_helpers(num_helpers: int | None, config: BevConnectorConfig, flag: str = "num_helpers") -> None:
    """Refuse a helper count outside `0 .. max_agents - 1` (agent 0 is the ego and always shared).

    Args:
        num_helpers: helpers to keep (None: all of them).
        config: the connector's config (its `max_agents`).
        flag: the argument's name in the message (`--num-helpers` for the command line).
    """
    if num_helpers is None:
        return
    most = int(config.max_agents) - 1
    if isinstance(num_helpers, bool) or not isinstance(num_helpers, int) or not 0 <= num_helpers <= most:
        raise ValueError(
            f"{flag} must be an integer from 0 (the ego alone) to {most} (this connector's max_agents="
            f"{config.max_agents} minus the ego), got {num_helpers!r}"
        )


def load_sample(
    dataset_dir: str | os.PathLike[str],
    sample_id: str,
    config: BevConnectorConfig,
    cache_name: str | None = None,
    num_helpers: int | None = None,
) -> dict[str, Any]:
    """One sample of a simulated dataset with its BEV window from the feature cache.

    Args:
        dataset_dir: a `bev-connector simulate` folder with a feature cache.
        sample_id: `"{episode_id}/{frame_index}/{task}/{template}"`, looked up in every split.
        config: the connector's config (window, agents; its `modality` picks the cache when `cache_name` is unset
            and several caches exist).
        cache_name: the cache under `DIR/bev_cache/`.
        num_helpers: keep helpers `1..num_helpers` and mask the others (0 to `max_agents - 1`).

    Returns:
        The sample's columns (`sample_id`, `episode_id`, `frame_index`, `task`, `weather`, `instruction`, `answer`,
        `label`, `split`) plus `bev [A, T, C, H, W]`, `poses [A, T, 6]`, `agent_mask [A]`, `rsu_position [3]`
        tensors.
    """
    from ..data.dataset import check_cache_matches, load_rsu_positions, load_samples, open_feature_cache
    from ..encoder.window import gather_window

    check_num_helpers(num_helpers, config)
    row = None
    for split in ("train", "validation", "test"):
        try:
            table = load_samples(dataset_dir, split)
        except ValueError:  # no such split in this dataset
            continue
        ids = table["sample_id"]
        if sample_id in ids:
            row = dict(table[ids.index(sample_id)], split=split)
            break
    if row is None:
        raise ValueError(
            f"sample_id {sample_id!r} is in no split of {dataset_dir} (form: episode/frame/task/template)"
        )
    cache = _open_cache(dataset_dir, cache_name, config, open_feature_cache)
    check_cache_matches(cache, config)
    window = gather_window(
        cache,
        cache.frames_meta,
        int(row["episode_id"]),
        int(row["frame_index"]),
        config.num_frames,
        config.temporal_window,
        config.max_agents,
    )
    agent_mask = torch.from_numpy(window.agent_mask.copy())
    if num_helpers is not None:
        agent_mask[1 + num_helpers :] = False
    return {
        **row,
        "bev": torch.from_numpy(window.bev),
        "poses": torch.from_numpy(window.poses),
        "agent_mask": agent_mask,
        "rsu_position": torch.from_numpy(load_rsu_positions(dataset_dir)[int(row["episode_id"])]),
    }


def _open_cache(
    dataset_dir: Any, cache_name: str | None, config: BevConnectorConfig, open_feature_cache: Any
) -> Any:
    if cache_name is not None:
        return open_feature_cache(dataset_dir, cache_name)
    root = Path(dataset_dir) / "bev_cache"
    complete = [p for p in root.glob("*") if (p / "cache.json").is_file()] if root.is_dir() else []
    if len(complete) > 1:
        # several caches: the one named after the connector's modality (encode_dataset's default name)
        return open_feature_cache(dataset_dir, config.modality)
    return open_feature_cache(dataset_dir, None)  # its errors (none, or a damaged one) are the user's to see


def load_connector_model(
    connector_dir: str | os.PathLike[str],
    backbone: str | None = None,
    backbone_seed: int = 0,
    dtype: str = "float32",
) -> tuple[nn.Module, Any]:
    """A trained connector on its frozen backbone, ready for `predict`: `(model, tokenizer)`.

    Args:
        connector_dir: a connector folder (`save_pretrained` output) or Hub id.
        backbone: backbone name for `bev_connector.backbones.loading.load_backbone`; defaults to the one the
            connector's config records (`backbone_name_or_path`, e.g. `"smollm2"` or `"tiny:llama"`).
        backbone_seed: the seed of a tiny random backbone (must be the one the connector was trained with).
        dtype: the backbone's weights' dtype (`load_backbone`'s: `"float32"`, `"bfloat16"`, `"bfloat16_if_native"`, ...).
    """
    from ..backbones.loading import load_backbone
    from ..injection import BevInjectedModel

    config = BevConnectorConfig.from_pretrained(str(connector_dir))
    name = backbone or config.backbone_name_or_path
    if not name:
        raise ValueError(f"{connector_dir}: the connector's config names no backbone; pass backbone=")
    llm, tokenizer = load_backbone(name, dtype=dtype, seed=backbone_seed)
    model = BevInjectedModel.from_pretrained(str(connector_dir), llm, tokenizer)
    model.tokenizer = tokenizer
    return model.eval(), tokenizer
