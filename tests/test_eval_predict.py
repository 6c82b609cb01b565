"""`predict` answers one instruction for one sample and times it."""

from __future__ import annotations

import pytest
import torch

from bev_connector.backbones.tiny_models import build_tiny_backbone
from bev_connector.eval.predict import Prediction, _query_item, predict
from bev_connector.eval.scoring import generate_texts
from bev_connector.injection import attach
from bev_connector.prompting import encode_examples
from bev_connector.tasks import parse_answer

CONNECTOR = dict(
    bev_channels=8, bev_height=16, bev_width=16, bev_range_m=16.0, num_frames=2, max_agents=3,
    aggregator_channels=8, temporal_num_heads=2, num_query_tokens=4, qformer_hidden_size=32,
    qformer_num_hidden_layers=1, qformer_num_attention_heads=2, qformer_intermediate_size=32, ego_token_grid=2,
)  # fmt: skip


@pytest.fixture(scope="module")
def model_and_sample():
    backbone, tokenizer = build_tiny_backbone("llama", seed=0)
    torch.manual_seed(0)
    model = attach(backbone, tokenizer=tokenizer, **CONNECTOR).eval()
    model.tokenizer = tokenizer
    generator = torch.Generator().manual_seed(0)
    sample = {
        "sample_id": "0/5/los/0",
        "task": "los",
        "instruction": "Does the ego vehicle currently have line of sight to the RSU?",
        "bev": torch.randn(3, 2, 8, 16, 16, generator=generator).half(),
        "poses": torch.zeros(3, 2, 6),
        "agent_mask": torch.tensor([True, True, False]),
    }
    return model, tokenizer, sample


def _expected_text(model, tokenizer, sample, instruction, max_new_tokens):
    encoding = encode_examples(tokenizer, [instruction], num_injected_tokens=model.config.num_injected_tokens)
    ids = encoding["input_ids"][0]
    item = {
        **sample,
        "input_ids": ids,
        "prompt_length": len(ids),
        "instruction_input_ids": torch.tensor(tokenizer(instruction)["input_ids"]),
    }
    return generate_texts(model, tokenizer, [item], max_new_tokens=max_new_tokens)[0]


def test_predict_answers_the_samples_own_instruction(model_and_sample):
    model, tokenizer, sample = model_and_sample
    prediction = predict(model, sample, max_new_tokens=5)
    assert isinstance(prediction, Prediction)
    assert prediction.instruction == sample["instruction"] and prediction.task == "los"
    assert prediction.text == _expected_text(model, tokenizer, sample, sample["instruction"], 5)
    assert prediction.label == parse_answer("los", prediction.text)
    assert prediction.latency_s > 0


def test_predict_with_another_instruction_and_no_task(model_and_sample):
    model, tokenizer, sample = model_and_sample
    question = "Is the link available right now?"
    unlabelled = {k: v for k, v in sample.items() if k not in ("task", "instruction")}
    prediction = predict(model, unlabelled, question, tokenizer=tokenizer, max_new_tokens=3)
    assert prediction.text == _expected_text(model, tokenizer, sample, question, 3)
    assert prediction.label is None and prediction.task is None


def test_predict_refuses_incomplete_samples(model_and_sample):
    model, tokenizer, sample = model_and_sample
    with pytest.raises(ValueError, match="instruction"):
        predict(model, {k: v for k, v in sample.items() if k != "instruction"})
    with pytest.raises(ValueError, match="poses"):
        predict(model, {k: v for k, v in sample.items() if k != "poses"})


def test_queries_are_asked_under_the_prompt_the_connector_was_trained_with(model_and_sample):
    model, tokenizer, sample = model_and_sample
    instruction, tokens = sample["instruction"], model.config.num_injected_tokens

    def prompt_ids(system):
        return encode_examples(tokenizer, [instruction], num_injected_tokens=tokens, system=system)[
            "input_ids"
        ][0]

    assert not torch.equal(prompt_ids("You predict the RSU link."), prompt_ids(None))
    model.config.system_prompt = "You predict the RSU link."
    try:
        assert torch.equal(_query_item(model, tokenizer, sample, instruction, None)["input_ids"],
                           prompt_ids("You predict the RSU link."))  # fmt: skip
        assert torch.equal(_query_item(model, tokenizer, sample, instruction, "Other.")["input_ids"],
                           prompt_ids("Other."))  # fmt: skip
    finally:
        model.config.system_prompt = None
