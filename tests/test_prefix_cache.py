"""The prompt opening's cached keys and values give the uncached loss, logits, gradients and scores."""

from __future__ import annotations

import pytest
import torch
from injection_helpers import ANSWERS, INSTRUCTIONS, TINY_CONNECTOR, bev_batch

from bev_connector import attach, encode_examples
from bev_connector.backbones.tiny_models import build_tiny_backbone
from bev_connector.data.collator import BevDataCollator
from bev_connector.prefix_cache import shared_opening
from bev_connector.tasks import IGNORE_INDEX

QUESTIONS = [*INSTRUCTIONS, "Is the link to the roadside unit available?"]
REPLIES = [*ANSWERS, "Yes, the link is available."]
# the tiny template's user header alone is 2 tokens; a system turn makes an opening like a real template's
SYSTEM = "You predict the link between a vehicle and a roadside unit."


def _model(family: str):
    backbone, tokenizer = build_tiny_backbone(family, seed=0)
    torch.manual_seed(0)
    return attach(backbone, tokenizer=tokenizer, **TINY_CONNECTOR).eval(), tokenizer


def _training_batch(model, tokenizer, padding_side: str) -> dict[str, torch.Tensor]:
    """Three questions with answers, padded on `padding_side` by the training collator."""
    encoding = encode_examples(
        tokenizer, QUESTIONS, REPLIES, num_injected_tokens=model.config.num_injected_tokens, system=SYSTEM
    )
    features = []
    maps = bev_batch(model.config, batch=len(QUESTIONS), seed=3)
    for row, question in enumerate(QUESTIONS):
        keep = encoding["attention_mask"][row].bool()
        ids, labels = encoding["input_ids"][row][keep], encoding["labels"][row][keep]
        features.append(
            {
                "input_ids": ids,
                "prompt_length": int((labels == IGNORE_INDEX).sum()),
                "instruction_input_ids": torch.tensor(tokenizer(question)["input_ids"]),
                **{key: value[row] for key, value in maps.items()},
            }
        )
    collator = BevDataCollator(pad_token_id=int(tokenizer.pad_token_id), padding_side=padding_side)
    return collator(features)


def _loss_and_gradients(model, batch, cached: bool) -> tuple[torch.Tensor, torch.Tensor, dict]:
    model.cache_prompt_opening = cached
    model.connector.zero_grad()
    model.train()
    output = model(**batch)
    output.loss.backward()
    gradients = {n: p.grad.clone() for n, p in model.connector.named_parameters() if p.grad is not None}
    model.eval()
    return output.loss.detach(), output, gradients


@pytest.mark.parametrize("family", ["llama", "qwen2"])
@pytest.mark.parametrize("padding_side", ["right", "left"])
def test_cached_opening_gives_the_uncached_loss_gradients_and_answer_logits(family, padding_side):
    model, tokenizer = _model(family)
    batch = _training_batch(model, tokenizer, padding_side)
    loss, full, full_grads = _loss_and_gradients(model, batch, cached=False)
    cached_loss, cached, cached_grads = _loss_and_gradients(model, batch, cached=True)
    assert len(model.opening_cache) == 1  # the opening was found and memoised
    opening = shared_opening(
        batch["input_ids"],
        batch["attention_mask"],
        batch["labels"],
        batch["input_ids"] == model.placeholder_token_id,
    )
    assert opening is not None and opening.length >= 4
    torch.testing.assert_close(cached_loss, loss, rtol=1e-5, atol=1e-6)
    assert full_grads.keys() == cached_grads.keys() and full_grads
    for name, gradient in full_grads.items():
        torch.testing.assert_close(cached_grads[name], gradient, rtol=1e-4, atol=1e-6, msg=name)
    # the logits over the answers (the span the loss reads) are the same positions either way
    assert torch.equal(cached.labels, full.labels)
    torch.testing.assert_close(cached.logits, full.logits, rtol=1e-4, atol=1e-5)
    # the masks cover the positions after the opening
    assert cached.attention_mask.shape[1] == full.attention_mask.shape[1] - opening.length
    assert int(cached.injected_mask.sum()) == int(full.injected_mask.sum())


def test_cached_opening_gives_the_uncached_scores_and_reuses_its_memo():
    from bev_connector.eval.scoring import continuation_log_likelihoods, next_token_log_probs

    model, tokenizer = _model("llama")
    encoding = encode_examples(
        tokenizer, QUESTIONS, num_injected_tokens=model.config.num_injected_tokens, system=SYSTEM
    )
    maps = bev_batch(model.config, batch=len(QUESTIONS), seed=5)
    items = [
        {
            "input_ids": encoding["input_ids"][row][encoding["attention_mask"][row].bool()],
            "prompt_length": int(encoding["attention_mask"][row].sum()),
            "instruction_input_ids": torch.tensor(tokenizer(question)["input_ids"]),
            **{key: value[row] for key, value in maps.items()},
        }
        for row, question in enumerate(QUESTIONS)
    ]
    answers = [tokenizer(text, add_special_tokens=False)["input_ids"] for text in REPLIES]
    pad = int(tokenizer.pad_token_id)
    model.cache_prompt_opening = False
    full = continuation_log_likelihoods(model, items, answers, pad), next_token_log_probs(model, items, pad)
    assert len(model.opening_cache) == 0
    model.cache_prompt_opening = True
    for _ in range(2):  # the second pass reads the memo
        cached = (
            continuation_log_likelihoods(model, items, answers, pad),
            next_token_log_probs(model, items, pad),
        )
        torch.testing.assert_close(cached[0], full[0], rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(cached[1], full[1], rtol=1e-5, atol=1e-5)
    assert len(model.opening_cache) == 1


def test_no_cache_where_it_would_not_be_exact():
    # GPT-2 is not among the tested families; activation checkpointing recomputes layers (the opening's keys
    # would be appended twice); a trainable backbone parameter changes the opening's keys every step
    for family, prepare in (
        ("gpt2", lambda m: None),
        ("llama", lambda m: m.activation_checkpointing_enable()),
        ("llama", lambda m: m.backbone.get_input_embeddings().weight.requires_grad_(True)),
    ):
        model, tokenizer = _model(family)
        prepare(model)
        batch = _training_batch(model, tokenizer, "right")
        model.train()
        model(**batch).loss.backward()
        assert len(model.opening_cache) == 0, family


def test_shared_opening_stops_at_a_differing_token_a_label_or_a_placeholder():
    ids = torch.tensor([[5, 6, 7, 8, 9, 1, 2, 3], [5, 6, 7, 8, 9, 4, 2, 3]])
    mask = torch.ones_like(ids)
    opening = shared_opening(ids, mask, None, None)
    assert opening.tokens.tolist() == [5, 6, 7, 8, 9] and opening.starts.tolist() == [0, 0]
    assert opening.rest_columns(8).tolist() == [[5, 6, 7], [5, 6, 7]]
    # a label on the sixth token: the fifth position predicts it, so the opening ends before it
    labels = torch.full_like(ids, IGNORE_INDEX)
    labels[:, 5] = 1
    assert shared_opening(ids, mask, labels, None).tokens.tolist() == [5, 6, 7, 8]
    placeholders = torch.zeros_like(ids, dtype=torch.bool)
    placeholders[:, 3] = True
    assert shared_opening(ids, mask, None, placeholders) is None  # 3 tokens: below the minimum of 4
    # left padding: each row's opening starts after its padding, and the padding stays in front of the rest
    left = torch.tensor([[0, 0, 5, 6, 7, 8, 9, 1], [5, 6, 7, 8, 9, 4, 2, 3]])
    left_mask = torch.tensor([[0, 0, 1, 1, 1, 1, 1, 1], [1] * 8])
    opening = shared_opening(left, left_mask, None, None)
    assert opening.starts.tolist() == [2, 0] and opening.length == 5
    assert opening.rest_columns(8).tolist() == [[0, 1, 7], [5, 6, 7]]
    # padding in the middle of a row: not a contiguous row, no opening
    assert shared_opening(ids, torch.tensor([[1, 1, 0, 1, 1, 1, 1, 1], [1] * 8]), None, None) is None
