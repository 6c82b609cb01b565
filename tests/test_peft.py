"""LoRA on the frozen LLM together with the connector: what trains, what is saved, what reloads."""

from __future__ import annotations

import os

import pytest
import torch
from injection_helpers import ANSWERS, INSTRUCTIONS, TINY_CONNECTOR, bev_batch, checksum
from peft import LoraConfig, PeftModel, get_peft_model
from safetensors import safe_open

from bev_connector import BevInjectedModel, attach, encode_examples
from bev_connector.backbones.tiny_models import build_tiny_backbone


def lora_config() -> LoraConfig:
    return LoraConfig(r=4, lora_alpha=8, lora_dropout=0.0, target_modules=["q_proj", "v_proj"])


def base_weights(model: BevInjectedModel) -> dict[str, torch.Tensor]:
    return {n: p for n, p in model.backbone.named_parameters() if "lora_" not in n}


@pytest.mark.parametrize("how", ["attach(lora_config=...)", "get_peft_model, then attach"])
def test_lora_and_connector_train_save_side_by_side_and_reload(how, tmp_path):
    backbone, tokenizer = build_tiny_backbone("llama")
    torch.manual_seed(0)
    if how == "attach(lora_config=...)":
        model = attach(backbone, tokenizer=tokenizer, lora_config=lora_config(), **TINY_CONNECTOR)
    else:
        model = attach(get_peft_model(backbone, lora_config()), tokenizer=tokenizer, **TINY_CONNECTOR)
    assert isinstance(model.backbone, PeftModel)
    trainable = {n for n, p in model.named_parameters() if p.requires_grad}
    connector = {f"connector.{n}" for n, _ in model.connector.named_parameters()}
    lora = trainable - connector
    assert connector <= trainable and lora and all("lora_" in n for n in lora)

    batch = {
        **encode_examples(
            tokenizer, INSTRUCTIONS, ANSWERS, num_injected_tokens=model.config.num_injected_tokens
        ),
        **bev_batch(model.config),
    }
    frozen_before = {n: p.detach().clone() for n, p in base_weights(model).items()}
    lora_before = {n: p.detach().clone() for n, p in model.named_parameters() if n in lora}
    connector_before = checksum(model.connector)
    optimizer = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-2)
    model.train()
    assert not any(m.training for m in model.backbone.modules())
    for _ in range(3):
        model(**batch).loss.backward()
        optimizer.step()
        optimizer.zero_grad()
    assert all(torch.equal(p, frozen_before[n]) for n, p in base_weights(model).items())
    assert any(not torch.equal(p, lora_before[n]) for n, p in model.named_parameters() if n in lora)
    assert checksum(model.connector) != connector_before

    model.eval()
    model.requires_grad_(False)  # as the restored model: trainable parameters can change the last bit on some CPUs
    with torch.no_grad():
        expected = model(**batch).logits
    model.save_pretrained(tmp_path)
    assert sorted(os.listdir(tmp_path)) == ["adapter", "config.json", "model.safetensors"]
    assert {"adapter_config.json", "adapter_model.safetensors"} <= set(os.listdir(tmp_path / "adapter"))
    with safe_open(str(tmp_path / "adapter" / "adapter_model.safetensors"), framework="pt") as weights:
        assert weights.keys() and all("lora_" in k for k in weights.keys())

    fresh, fresh_tokenizer = build_tiny_backbone("llama")
    restored = BevInjectedModel.from_pretrained(tmp_path, backbone=fresh, tokenizer=fresh_tokenizer)
    assert isinstance(restored.backbone, PeftModel)
    assert not any(p.requires_grad for p in restored.parameters())
    with torch.no_grad():
        assert torch.equal(restored(**batch).logits, expected)
    # generate() also runs through the PEFT-wrapped backbone.
    prompt = encode_examples(tokenizer, INSTRUCTIONS, num_injected_tokens=model.config.num_injected_tokens)
    out = restored.generate(
        **prompt, **bev_batch(model.config), max_new_tokens=2, min_new_tokens=2, do_sample=False
    )
    assert out.shape == (2, 2)


def test_a_peft_model_cannot_take_a_second_lora_config():
    backbone, _ = build_tiny_backbone("llama")
    with pytest.raises(ValueError, match="already a PeftModel"):
        attach(get_peft_model(backbone, lora_config()), lora_config=lora_config(), **TINY_CONNECTOR)
