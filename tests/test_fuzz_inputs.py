"""Fuzz cases of the model's inputs and the recipe's YAML: each bad input is a `ValueError` raised before the
model runs, naming the argument (or field) and the form it takes."""

from __future__ import annotations

import pytest
import torch
from injection_helpers import ANSWERS, INSTRUCTIONS, TINY_CONNECTOR, bev_batch

from bev_connector import attach, encode_examples
from bev_connector.backbones.tiny_models import build_tiny_backbone
from bev_connector.data.collator import BevDataCollator
from bev_connector.tasks import IGNORE_INDEX
from bev_connector.training.arguments import parse_recipe_args

FAMILIES = ["llama", "gpt2"]


@pytest.fixture(scope="module", params=FAMILIES)
def setup(request):
    """`(model, batch)`: a tiny backbone of the family with a fresh connector, and a valid training batch."""
    backbone, tokenizer = build_tiny_backbone(request.param)
    torch.manual_seed(0)
    model = attach(backbone, tokenizer=tokenizer, **TINY_CONNECTOR).eval()
    batch = {
        **encode_examples(
            tokenizer, INSTRUCTIONS, ANSWERS, num_injected_tokens=model.config.num_injected_tokens
        ),
        **bev_batch(model.config),
    }
    return model, batch


@pytest.fixture
def no_connector_call(setup, monkeypatch):
    """Fails the test if the connector (the first model computation) runs."""

    def refuse(*args, **kwargs):
        raise AssertionError("the connector ran before the input error was raised")

    monkeypatch.setattr(setup[0].connector, "forward", refuse)
    return setup


def test_the_valid_batch_runs(setup):
    model, batch = setup
    with torch.no_grad():
        assert torch.isfinite(model(**batch).loss)


@pytest.mark.parametrize("name", ["agent_mask", "poses", "bev", "labels", "attention_mask", "input_ids"])
def test_a_python_list_is_named_with_the_expected_form(no_connector_call, name):
    model, batch = no_connector_call
    with pytest.raises(ValueError, match=rf"^{name} must be a torch\.Tensor of shape \[B, .*got list"):
        model(**{**batch, name: batch[name].tolist()})


def test_agent_mask_as_a_list_is_named_by_the_connector_too(setup):
    model, batch = setup
    with pytest.raises(ValueError, match=r"agent_mask must be a bool tensor of shape \[B, A\].*got list"):
        model.connector(batch["bev"], batch["poses"], batch["agent_mask"].tolist())


def test_an_empty_batch_is_refused(no_connector_call):
    model, batch = no_connector_call
    with pytest.raises(ValueError, match=r"empty batch: bev \[0, .*B=0"):
        model(**{key: value[:0] for key, value in batch.items()})


def test_an_empty_batch_is_refused_by_the_connector(setup):
    model, batch = setup
    with pytest.raises(ValueError, match="empty batch"):
        model.connector(batch["bev"][:0], batch["poses"][:0], batch["agent_mask"][:0])


def test_labels_that_are_all_ignored_raise_with_the_count(no_connector_call):
    model, batch = no_connector_call
    labels = torch.full_like(batch["labels"], IGNORE_INDEX)
    count = labels.numel()
    with pytest.raises(
        ValueError, match=rf"labels label no token: all {count} positions .* loss would be NaN"
    ):
        model(**{**batch, "labels": labels})


def test_labels_only_on_padding_count_as_none(no_connector_call):
    model, batch = no_connector_call
    attention_mask = torch.ones_like(batch["attention_mask"])
    attention_mask[:, -1] = 0
    labels = torch.full_like(batch["labels"], IGNORE_INDEX)
    labels[:, -1] = 5  # a label only where nothing is attended
    with pytest.raises(ValueError, match="labels label no token"):
        model(**{**batch, "labels": labels, "attention_mask": attention_mask})


def test_the_collator_refuses_an_item_without_an_answer_token():
    item = {"input_ids": [1, 2, 3], "prompt_length": 3, "sample_id": "s7"}
    with pytest.raises(ValueError, match=r"item s7: prompt_length=3 must leave at least one answer token"):
        BevDataCollator(pad_token_id=0)([item])
    with pytest.raises(ValueError, match="empty list of items"):
        BevDataCollator(pad_token_id=0)([])


@pytest.mark.parametrize("name", ["input_ids", "instruction_input_ids"])
@pytest.mark.parametrize("bad_id", [10**6, -5])
def test_token_ids_outside_the_vocabulary_are_named(no_connector_call, name, bad_id):
    model, batch = no_connector_call
    ids = batch.get(name, batch["input_ids"][:, :4]).clone()
    ids[0, 0] = bad_id
    extra = {} if name == "input_ids" else {"instruction_attention_mask": torch.ones_like(ids)}
    with pytest.raises(
        ValueError, match=rf"{name} holds token ids outside the backbone's vocabulary \[0, 320\)"
    ):
        model(**{**batch, name: ids, **extra})


def test_a_label_outside_the_vocabulary_is_named(no_connector_call):
    model, batch = no_connector_call
    labels = batch["labels"].clone()
    labels[labels != IGNORE_INDEX] = 10**6
    with pytest.raises(ValueError, match=r"labels must be token ids in \[0, \d+\) or -100"):
        model(**{**batch, "labels": labels})


def test_a_sequence_longer_than_the_backbone_positions_is_refused(no_connector_call):
    model, batch = no_connector_call
    limit = model.backbone.config.max_position_embeddings  # 512 on the tiny Llama and GPT-2 (n_positions)
    ids = torch.full((2, limit), 5)
    with pytest.raises(ValueError, match=rf"needs {limit + model.config.num_injected_tokens} positions .* "
                       rf"max_position_embeddings={limit}"):  # fmt: skip
        model(**{**batch, "input_ids": ids, "attention_mask": torch.ones_like(ids), "labels": ids})


def test_generate_checks_the_same_inputs(no_connector_call):
    model, batch = no_connector_call
    inputs = {k: batch[k] for k in ("input_ids", "bev", "poses")}
    with pytest.raises(ValueError, match="agent_mask must be a torch.Tensor"):
        model.generate(**inputs, agent_mask=batch["agent_mask"].tolist(), max_new_tokens=1)


# ------------------------------------------------------------------------------------------------ YAML
@pytest.mark.parametrize(
    "line,named",
    [
        ("num_query_tokens: four", r"'num_query_tokens' must be int, got 'four' \(str\)"),
        ("num_query_tokens: 4.5", r"'num_query_tokens' must be int, got 4.5 \(float\)"),
        ("bev_range_m: sixty", r"'bev_range_m' must be float, got 'sixty' \(str\)"),
        ("dropout: true", r"'dropout' must be float, got True \(bool\)"),
        ("learning_rate: fast", r"'learning_rate' must be float, got 'fast'"),
    ],
)
def test_a_yaml_value_of_the_wrong_type_names_the_field(tmp_path, line, named):
    config = tmp_path / "config.yaml"
    config.write_text(f"{line}\noutput_dir: {tmp_path / 'out'}\n")
    with pytest.raises(ValueError, match=rf"--config field {named}"):
        parse_recipe_args(["--config", str(config)])


def test_yaml_numbers_as_strings_still_convert(tmp_path):
    config = tmp_path / "config.yaml"
    config.write_text(f"learning_rate: 1e-4\nnum_query_tokens: '8'\noutput_dir: {tmp_path / 'out'}\n")
    _, _, connector_args, training_args = parse_recipe_args(["--config", str(config)])
    assert training_args.learning_rate == 1e-4 and connector_args.num_query_tokens == 8
