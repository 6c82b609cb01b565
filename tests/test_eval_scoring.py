"""Candidate log-likelihoods and generation through a real BEV-injected tiny Llama."""

from __future__ import annotations

import pytest
import torch
from injection_helpers import lm_head_input_and_output

from bev_connector.backbones.introspection import vocabulary_projection_in_float32
from bev_connector.backbones.tiny_models import build_tiny_backbone
from bev_connector.eval.scoring import (
    build_batch,
    candidate_token_ids,
    continuation_log_likelihoods,
    decode_by_generation,
    decode_by_likelihood,
    decode_by_readout,
    generate_texts,
)
from bev_connector.injection import attach
from bev_connector.prompting import encode_examples
from bev_connector.tasks import TASKS

CONNECTOR = dict(
    bev_channels=8, bev_height=16, bev_width=16, bev_range_m=16.0, num_frames=2, max_agents=3,
    aggregator_channels=8, temporal_num_heads=2, num_query_tokens=4, qformer_hidden_size=32,
    qformer_num_hidden_layers=1, qformer_num_attention_heads=2, qformer_intermediate_size=32, ego_token_grid=2,
)  # fmt: skip
CANDIDATES = {
    "los": {1: "Yes, the link is line-of-sight.", 0: "No, the link is non-line-of-sight."},
    "blockage": {1: "Yes, the link will be blocked.", 0: "No, the link is expected to stay clear."},
}
INSTRUCTIONS = [
    ("los", "Is there a line-of-sight path between the roadside unit and the ego vehicle?"),
    ("blockage", "Will the link be blocked in the next 3 time steps?"),
    ("los", "Is the link LoS?"),
]


@pytest.fixture(scope="module")
def model_and_items():
    backbone, tokenizer = build_tiny_backbone("llama", seed=0)
    torch.manual_seed(0)
    model = attach(backbone, tokenizer=tokenizer, **CONNECTOR)
    model.eval()
    config = model.config
    encoding = encode_examples(
        tokenizer, [text for _, text in INSTRUCTIONS], num_injected_tokens=config.num_injected_tokens
    )
    generator = torch.Generator().manual_seed(1)
    items = []
    for index, (task, text) in enumerate(INSTRUCTIONS):
        ids = encoding["input_ids"][index][encoding["attention_mask"][index].bool()]
        items.append(
            {
                "sample_id": f"0/{index}/{task}/0",
                "task": task,
                "input_ids": ids,
                "prompt_length": len(ids),
                "instruction_input_ids": torch.tensor(tokenizer(text)["input_ids"]),
                "bev": torch.randn(3, 2, 8, 16, 16, generator=generator).half(),
                "poses": torch.zeros(3, 2, 6),
                "agent_mask": torch.tensor([True, True, index % 2 == 0]),
            }
        )
    return model, tokenizer, items


def _reference_score(model, tokenizer, item, continuation):
    """Log-likelihood of `continuation` computed on one unpadded row straight from the logits."""
    batch = build_batch([item], [continuation], tokenizer.pad_token_id)
    with torch.no_grad():
        logits = model(**batch).logits[0]  # text tokens are last in the assembled sequence
    k = len(continuation)
    log_probs = torch.log_softmax(logits[-k - 1 : -1].float(), dim=-1)
    return log_probs[torch.arange(k), torch.tensor(continuation)].sum().item()


def test_batched_left_padded_scores_equal_single_row_reference(model_and_items):
    model, tokenizer, items = model_and_items
    ids = candidate_token_ids(tokenizer, CANDIDATES["los"])
    # rows of different prompt and continuation lengths in one batch (left padding inside)
    rows = [(items[0], ids[1]), (items[2], ids[0]), (items[1], ids[1][:3])]
    scores = continuation_log_likelihoods(
        model, [r[0] for r in rows], [r[1] for r in rows], tokenizer.pad_token_id
    )
    assert scores.shape == (3,)
    for (item, continuation), score in zip(rows, scores.tolist(), strict=True):
        assert score == pytest.approx(_reference_score(model, tokenizer, item, continuation), abs=1e-4)
    assert all(score < 0 for score in scores.tolist())


def test_likelihood_decoding_picks_the_best_candidate(model_and_items):
    model, tokenizer, items = model_and_items
    answers = decode_by_likelihood(model, tokenizer, items, CANDIDATES, batch_size=4, progress=False)
    assert [a.sample_id for a in answers] == [item["sample_id"] for item in items]
    for item, answer in zip(items, answers, strict=True):
        assert set(answer.scores) == {0, 1}
        assert answer.prediction == max(answer.scores, key=answer.scores.get)
        assert answer.text == CANDIDATES[item["task"]][answer.prediction]
        reference = _reference_score(
            model,
            tokenizer,
            item,
            candidate_token_ids(tokenizer, CANDIDATES[item["task"]])[answer.prediction],
        )
        assert answer.scores[answer.prediction] == pytest.approx(reference, abs=1e-4)
    # the batch size must not change anything
    again = decode_by_likelihood(model, tokenizer, items, CANDIDATES, batch_size=1, progress=False)
    for first, second in zip(answers, again, strict=True):
        assert first.prediction == second.prediction
        for label in (0, 1):
            assert first.scores[label] == pytest.approx(second.scores[label], abs=1e-4)


def test_generation_is_greedy_and_parsed(model_and_items):
    model, tokenizer, items = model_and_items
    texts = generate_texts(model, tokenizer, items, max_new_tokens=1)
    # the first greedy token is the argmax of the next-token logits after the prompt
    batch = build_batch(items, [[] for _ in items], tokenizer.pad_token_id)
    with torch.no_grad():
        first = model(**batch).logits[:, -1].argmax(-1)
    assert texts == [t.strip() for t in tokenizer.batch_decode(first[:, None], skip_special_tokens=True)]

    seen = []

    def parse(task: str, text: str) -> int | None:
        seen.append(task)
        return 1 if text.lower().startswith("yes") else None

    answers = decode_by_generation(model, tokenizer, items, parse=parse, max_new_tokens=4, progress=False)
    assert seen == [item["task"] for item in items]
    assert all(a.prediction in (None, 1) and a.scores == {} for a in answers)


def test_bad_inputs_are_refused(model_and_items):
    model, tokenizer, items = model_and_items
    with pytest.raises(ValueError, match="at least one token"):
        continuation_log_likelihoods(model, items[:1], [[]], tokenizer.pad_token_id)
    with pytest.raises(ValueError, match="task"):
        decode_by_likelihood(model, tokenizer, items, {"los": CANDIDATES["los"]}, progress=False)


def test_single_token_candidates_take_one_forward_with_the_same_scores(model_and_items):
    model, tokenizer, items = model_and_items
    verdicts = {task: {1: "sight", 0: "No"} for task in ("los", "blockage")}  # one token each here
    ids = candidate_token_ids(tokenizer, verdicts["los"])
    assert all(len(v) == 1 for v in ids.values()), ids  # the fast path is the one under test
    answers = decode_by_likelihood(model, tokenizer, items, verdicts, batch_size=2, progress=False)
    for item, answer in zip(items, answers, strict=True):
        for label in (0, 1):
            reference = continuation_log_likelihoods(model, [item], [ids[label]], tokenizer.pad_token_id)
            assert answer.scores[label] == pytest.approx(reference.item(), abs=1e-4)


def test_dataset_items_are_read_lazily_and_decode_the_same(model_and_items):
    from bev_connector.eval.scoring import DatasetItems

    model, tokenizer, items = model_and_items

    class Split(list):  # the two columns and the item access of a BevInstructionDataset
        reads = 0

        @property
        def task(self):
            return [item["task"] for item in list.__iter__(self)]

        @property
        def sample_id(self):
            return [item["sample_id"] for item in list.__iter__(self)]

        def __getitem__(self, index):
            Split.reads += 1
            return list.__getitem__(self, index)

    lazy = DatasetItems(Split(items))
    assert Split.reads == 0 and len(lazy) == len(items)
    answers = decode_by_likelihood(model, tokenizer, lazy, CANDIDATES, batch_size=2, progress=False)
    eager = decode_by_likelihood(model, tokenizer, items, CANDIDATES, batch_size=2, progress=False)
    assert [a.prediction for a in answers] == [a.prediction for a in eager]
    assert [a.sample_id for a in answers] == [a.sample_id for a in eager]
    assert len(lazy[0:2]) == 2


def test_bfloat16_backbone_is_scored_with_float32_logits(model_and_items):
    _, tokenizer, items = model_and_items
    backbone, _ = build_tiny_backbone("llama", seed=0)
    torch.manual_seed(0)
    model = attach(backbone.to(torch.bfloat16), tokenizer=tokenizer, **CONNECTOR)
    model.eval()
    head = model.backbone.get_output_embeddings()
    hooks_before = dict(head._forward_hooks)
    verdicts = {task: {1: "sight", 0: "No"} for task in ("los", "blockage")}
    ids = candidate_token_ids(tokenizer, verdicts["los"])
    answers = decode_by_likelihood(model, tokenizer, items, verdicts, batch_size=3, progress=False)
    assert dict(head._forward_hooks) == hooks_before  # the float32 projection is gone after decoding

    batch = build_batch(items, [[] for _ in items], tokenizer.pad_token_id)
    hidden, bfloat16_logits, _ = lm_head_input_and_output(model, {**batch, "logits_to_keep": 1})
    hidden, bfloat16_logits = hidden[:, -1], bfloat16_logits[:, -1]
    assert hidden.dtype == bfloat16_logits.dtype == torch.bfloat16
    float32_log_probs = torch.log_softmax(hidden.float() @ head.weight.float().T, dim=-1)
    bfloat16_log_probs = torch.log_softmax(bfloat16_logits.float(), dim=-1)
    for row, answer in enumerate(answers):
        for label in (0, 1):
            token = ids[label][0]
            assert answer.scores[label] == pytest.approx(float(float32_log_probs[row, token]), abs=1e-5)
    # the check can tell the two apart: bfloat16 logits are off by more than its tolerance
    assert float((float32_log_probs - bfloat16_log_probs).abs().max()) > 1e-4
    # multi-token candidates take the same float32 projection
    sentence = candidate_token_ids(tokenizer, CANDIDATES["los"])[1]
    reference = _reference_score(model, tokenizer, items[0], sentence)
    with vocabulary_projection_in_float32(model):
        fixed = _reference_score(model, tokenizer, items[0], sentence)
    scored = decode_by_likelihood(model, tokenizer, items[:1], CANDIDATES, progress=False)[0].scores[1]
    assert scored == pytest.approx(fixed, abs=1e-5)
    assert abs(scored - reference) > 1e-4


def test_float32_projection_leaves_a_float32_head_alone(model_and_items):
    model, tokenizer, items = model_and_items
    head = model.backbone.get_output_embeddings()
    batch = build_batch(items, [[] for _ in items], tokenizer.pad_token_id)
    with torch.no_grad():
        plain = model(**batch).logits
        with vocabulary_projection_in_float32(model):
            assert not head._forward_hooks
            again = model(**batch).logits
    assert torch.equal(plain, again)


def test_readout_decoding_reads_the_connectors_own_logit_of_each_items_task(model_and_items):
    _, tokenizer, items = model_and_items
    backbone, _ = build_tiny_backbone("llama", seed=0)
    torch.manual_seed(0)
    model = attach(backbone, tokenizer=tokenizer, use_readout_token=True, **CONNECTOR)
    model.eval()
    answers = decode_by_readout(model, items, batch_size=2, progress=False)
    assert [a.sample_id for a in answers] == [item["sample_id"] for item in items]
    for item, answer in zip(items, answers, strict=True):
        with torch.no_grad():
            instruction = item["instruction_input_ids"][None]  # the Q-Former reads the instruction
            logits = model.connector(
                bev=item["bev"].float()[None], poses=item["poses"][None], agent_mask=item["agent_mask"][None],
                instruction_embeds=model.embed(instruction), instruction_mask=torch.ones_like(instruction),
            ).readout_logits[0]  # fmt: skip
        expected = float(logits[TASKS.index(item["task"])])
        assert answer.scores[1] == pytest.approx(expected, abs=1e-5) and answer.scores[0] == 0.0
        assert answer.prediction == int(expected > 0)
    with pytest.raises(ValueError, match="use_readout_token"):
        decode_by_readout(model_and_items[0], items, progress=False)
