"""BevInstructionDataset on a real simulated smoke dataset with its feature cache."""

from __future__ import annotations

from pathlib import Path

import datasets
import numpy as np
import pytest
import torch
from smoke_dataset import CACHE_NAME, smoke_dataset

from bev_connector import BevConnectorConfig
from bev_connector.backbones.loading import load_backbone
from bev_connector.data.dataset import (
    TASKS,
    BevInstructionDataset,
    balanced_task_indices,
    connector_fields_from_cache,
    load_samples,
    open_feature_cache,
)
from bev_connector.prompting import PLACEHOLDER_TOKEN, add_placeholder_token
from bev_connector.tasks import answer_for
from bev_connector.training.arguments import parse_recipe_args
from bev_connector.training.recipe import build_datasets

TINY = str(Path(__file__).resolve().parents[1] / "recipes" / "configs" / "tiny.yaml")


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    return smoke_dataset(str(tmp_path_factory.getbasetemp()))


@pytest.fixture(scope="module")
def tokenizer():
    return load_backbone("tiny:llama")[1]


@pytest.fixture(scope="module")
def config(smoke):
    fields = connector_fields_from_cache(open_feature_cache(smoke, CACHE_NAME))
    return BevConnectorConfig(**fields, num_frames=2, num_query_tokens=2, ego_token_grid=1, llm_hidden_size=32,
                              temporal_num_heads=1)  # fmt: skip


def test_items_hold_prompt_answer_instruction_and_the_cached_window(smoke, tokenizer, config):
    dataset = BevInstructionDataset(smoke, "train", tokenizer, config)
    samples = load_samples(smoke, "train")
    assert len(dataset) == len(samples)
    cache = open_feature_cache(smoke)
    placeholder = add_placeholder_token(tokenizer)
    episodes = datasets.load_from_disk(str(smoke / "episodes"))
    rsu = {
        e: np.asarray(p, np.float32)
        for e, p in zip(episodes["episode_id"], episodes["rsu_position"], strict=True)
    }
    for index in (0, len(dataset) - 1):
        item, sample = dataset[index], samples[index]
        ids, length = item["input_ids"].tolist(), item["prompt_length"]
        assert ids.count(placeholder) == config.num_injected_tokens
        assert PLACEHOLDER_TOKEN not in tokenizer.decode(ids[length:])
        assert tokenizer.decode(ids[length:], skip_special_tokens=True) == sample["answer"]
        assert ids[-1] == tokenizer.eos_token_id
        assert (
            tokenizer.decode(item["instruction_input_ids"], skip_special_tokens=True) == sample["instruction"]
        )
        a, t = config.max_agents, config.num_frames
        assert item["bev"].shape == (a, t, *cache.feature_shape) and item["poses"].shape == (a, t, 6)
        # Causal window: the last frame is the sample's; the ego's map there is the cache row of that key.
        key = f"{sample['episode_id']}/{sample['frame_index']}/0"
        assert torch.equal(item["bev"][0, -1], torch.from_numpy(cache.get([key])[0]))
        assert bool(item["agent_mask"][0])
        assert item["task"] == sample["task"] and item["class_label"] == sample["label"]
        assert TASKS[item["task_index"]] == sample["task"]
        assert torch.equal(item["rsu_position"], torch.from_numpy(rsu[sample["episode_id"]]))


def test_helpers_beyond_num_helpers_are_masked(smoke, tokenizer, config):
    full = BevInstructionDataset(smoke, "train", tokenizer, config)
    one = BevInstructionDataset(smoke, "train", tokenizer, config, num_helpers=1)
    ego = BevInstructionDataset(smoke, "train", tokenizer, config, num_helpers=0)
    assert any(
        bool(full[i]["agent_mask"][2:].any()) for i in range(len(full))
    )  # helpers beyond the first exist
    for i in range(len(full)):
        assert torch.equal(one[i]["agent_mask"][:2], full[i]["agent_mask"][:2])
        assert not one[i]["agent_mask"][2:].any() and ego[i]["agent_mask"].tolist() == [True] + [False] * 5


def test_task_filter_and_seeded_subset(smoke, tokenizer, config):
    blockage = BevInstructionDataset(smoke, "train", tokenizer, config, tasks=["blockage"])
    assert set(blockage.task) == {"blockage"}
    first = BevInstructionDataset(smoke, "train", tokenizer, config, max_samples=5, seed=3)
    again = BevInstructionDataset(smoke, "train", tokenizer, config, max_samples=5, seed=3)
    assert len(first) == 5 and first.sample_id == again.sample_id


def test_balanced_task_indices_repeat_the_rarer_tasks():
    assert balanced_task_indices(["los", "los", "los", "blockage"], seed=0) == [0, 1, 2, 3, 3, 3]
    # 4 LoS rows against 3 blockage rows: every blockage row once, one of them twice (seeded), LoS untouched.
    indices = balanced_task_indices(["los", "blockage", "los", "blockage", "los", "blockage", "los"], seed=0)
    assert [i for i in indices if i in (0, 2, 4, 6)] == [0, 2, 4, 6]
    blockage = [i for i in indices if i in (1, 3, 5)]
    assert len(blockage) == 4 and set(blockage) == {1, 3, 5}
    assert indices == balanced_task_indices(["los", "blockage", "los", "blockage", "los", "blockage", "los"], 0)
    assert balanced_task_indices([], seed=0) == []


def test_balanced_tasks_keep_every_sample_and_each_task_as_often(smoke, tokenizer, config):
    plain = BevInstructionDataset(smoke, "train", tokenizer, config)
    balanced = BevInstructionDataset(smoke, "train", tokenizer, config, balance_tasks=True)
    counts = {task: balanced.task.count(task) for task in set(plain.task)}
    assert len(set(plain.task.count(task) for task in set(plain.task))) > 1  # the smoke split is unbalanced
    assert set(counts.values()) == {max(plain.task.count(task) for task in TASKS)}
    assert set(balanced.sample_id) == set(plain.sample_id)
    # A repeated row is the same sample: the same tokens and label.
    first = {sample_id: index for index, sample_id in enumerate(plain.sample_id)}
    for index in range(len(balanced)):
        twin = plain[first[balanced.sample_id[index]]]
        item = balanced[index]
        assert torch.equal(item["input_ids"], twin["input_ids"]) and item["class_label"] == twin["class_label"]


def test_the_recipe_balances_the_training_split_only(smoke, tokenizer, config):
    _, data_args, _, _ = parse_recipe_args(["--config", TINY, "--dataset_dir", str(smoke), "--cache_name", CACHE_NAME,
                                            "--eval_split", "train", "--output_dir", "unused", "--balance_tasks", "true"])  # fmt: skip
    built = build_datasets(data_args, tokenizer, config, open_feature_cache(smoke, CACHE_NAME), seed=0)
    assert len({built["train"].task.count(task) for task in TASKS}) == 1
    assert sorted(built["eval"].sample_id) == sorted(load_samples(smoke, "train")["sample_id"])  # not repeated


def test_verdict_tokens_come_from_the_templates(smoke, tokenizer, config):
    table = BevInstructionDataset(smoke, "train", tokenizer, config).class_first_tokens()
    for index, task in enumerate(TASKS):
        expected = [
            tokenizer(answer_for(task, label), add_special_tokens=False)["input_ids"][0] for label in (0, 1)
        ]
        assert table[index].tolist() == expected
    no, yes = (tokenizer.decode([token]) for token in table[0].tolist())
    assert no == "No" and "Yes".startswith(yes)  # the tiny BPE may split "Yes"; its first piece still differs


def test_bad_inputs_get_clear_errors(smoke, tokenizer, config):
    with pytest.raises(
        ValueError, match=r"split 'valid' is not in .*available splits are \['test', 'train', 'validation'\]"
    ):
        BevInstructionDataset(smoke, "valid", tokenizer, config)
    with pytest.raises(ValueError, match="split 'validation' of .* is empty"):
        BevInstructionDataset(smoke, "validation", tokenizer, config)
    other = BevConnectorConfig(**{**config.to_diff_dict(), "bev_channels": 16, "temporal_num_heads": 1})
    with pytest.raises(ValueError, match="has bev_channels=8, but the connector expects bev_channels=16"):
        BevInstructionDataset(smoke, "train", tokenizer, other)
    with pytest.raises(ValueError, match="not a complete BEV feature cache"):
        BevInstructionDataset(smoke, "train", tokenizer, config, cache="absent")
    with pytest.raises(ValueError, match="num_helpers must be an integer in 0..5"):
        BevInstructionDataset(smoke, "train", tokenizer, config, num_helpers=6)
    with pytest.raises(ValueError, match="tasks must be a non-empty subset"):
        BevInstructionDataset(smoke, "train", tokenizer, config, tasks=["weather"])
    with pytest.raises(ValueError, match="has no samples for"):
        BevInstructionDataset(smoke, "train", tokenizer, config, weathers=["night"])  # smoke is noon only
    with pytest.raises(ValueError, match="has no samples/ DatasetDict"):
        BevInstructionDataset(smoke / "frames", "train", tokenizer, config)
