"""The tiny random backbones and tokenizers used by the tests and the `tiny` recipe."""

from __future__ import annotations

import pytest
import torch
from injection_helpers import checksum
from transformers import AutoModelForCausalLM, AutoModelForImageTextToText, AutoTokenizer

from bev_connector.backbones.tiny_models import TINY_FAMILIES, build_tiny_backbone, build_tiny_tokenizer

AUTO_CLASS = {
    "llama": AutoModelForCausalLM,
    "gpt2": AutoModelForCausalLM,
    "qwen2": AutoModelForCausalLM,
    "mllama": AutoModelForImageTextToText,
    "llava": AutoModelForImageTextToText,
}


@pytest.mark.parametrize("family", TINY_FAMILIES)
def test_tiny_backbone_is_small_seeded_and_reloads_through_its_auto_class(family, tmp_path):
    model, tokenizer = build_tiny_backbone(family, seed=3)
    assert 10_000 <= model.num_parameters() <= 1_000_000
    assert not model.training
    assert checksum(model) == checksum(build_tiny_backbone(family, seed=3)[0])
    assert checksum(model) != checksum(build_tiny_backbone(family, seed=4)[0])
    model.save_pretrained(tmp_path)
    tokenizer.save_pretrained(tmp_path)
    reloaded = AUTO_CLASS[family].from_pretrained(tmp_path)
    assert type(reloaded) is type(model)
    ids = tokenizer("Is the link available?", return_tensors="pt")["input_ids"]
    with torch.no_grad():
        assert torch.equal(reloaded(input_ids=ids).logits, model(input_ids=ids).logits)
    assert AutoTokenizer.from_pretrained(tmp_path)("Is the link available?")["input_ids"] == ids[0].tolist()


def test_tiny_tokenizer_is_deterministic_lossless_and_chat_ready():
    first, second = build_tiny_tokenizer(), build_tiny_tokenizer()
    assert first.get_vocab() == second.get_vocab() and len(first) == 320
    text = "Yes, a bus is expected to block the line of sight in about 2 time steps (-93.5 dBm)."
    ids = first(text, add_special_tokens=False)["input_ids"]
    assert first.decode(ids) == text and len(ids) < len(text)  # byte-level BPE with useful merges
    assert first.decode(first("Unseen wörds ✓")["input_ids"]) == "Unseen wörds ✓"  # no unknown tokens
    assert (first.pad_token_id, first.bos_token_id, first.eos_token_id) == (0, 1, 2)
    chat = first.apply_chat_template(
        [{"role": "system", "content": "Answer."}, {"role": "user", "content": "LoS?"}],
        add_generation_prompt=True,
        tokenize=False,
    )
    assert chat == "<|system|>\nAnswer.</s>\n<|user|>\nLoS?</s>\n<|assistant|>\n"
    assert (
        "<|image|>" not in first.get_vocab()
        and "<|image|>" in build_tiny_tokenizer(with_image_token=True).get_vocab()
    )


def test_unknown_family_or_size_is_refused():
    with pytest.raises(ValueError, match="family must be one of"):
        build_tiny_backbone("t5")
    with pytest.raises(ValueError, match="hidden_size must be a positive multiple of 8"):
        build_tiny_backbone("llama", hidden_size=20)
