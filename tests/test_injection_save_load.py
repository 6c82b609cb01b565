"""save_pretrained writes the connector only; from_pretrained restores it onto a backbone, exactly."""

from __future__ import annotations

import json
import os

import pytest
import torch
from injection_helpers import trained_model
from safetensors import safe_open
from transformers import AutoModel

from bev_connector import BevInjectedModel, BevInjectionConnector
from bev_connector.backbones.tiny_models import build_tiny_backbone


@pytest.mark.parametrize("family", ["llama", "mllama", "gpt2", "qwen2"])
def test_round_trip_reproduces_the_logits_and_writes_no_backbone_weight(family, tmp_path):
    model, tokenizer, batch = trained_model(family)
    # Frozen like the restored model: on some CPUs (seen on an AVX2 AMD EPYC) the connector's logits differ in the
    # last float32 bit between trainable and frozen parameters, even under no_grad.
    model.requires_grad_(False)
    with torch.no_grad():
        expected = model(**batch).logits
    model.save_pretrained(tmp_path)

    assert sorted(os.listdir(tmp_path)) == ["config.json", "model.safetensors"]
    with safe_open(str(tmp_path / "model.safetensors"), framework="pt") as weights:
        keys = set(weights.keys())
        stored = sum(weights.get_tensor(k).numel() for k in keys)
    assert keys == set(model.connector.state_dict())
    assert stored == sum(t.numel() for t in model.connector.state_dict().values())
    embedding_rows = model.backbone.get_input_embeddings().num_embeddings
    with safe_open(str(tmp_path / "model.safetensors"), framework="pt") as weights:
        assert all(
            embedding_rows not in weights.get_slice(k).get_shape() for k in keys
        )  # no vocabulary table
    config = json.loads((tmp_path / "config.json").read_text())
    assert config["model_type"] == "bev_connector"
    assert config["backbone_name_or_path"] == f"tiny-random-{family}"
    assert config["llm_hidden_size"] == 32
    assert config["placeholder_token_id"] == model.placeholder_token_id

    fresh_backbone, fresh_tokenizer = build_tiny_backbone(family)
    restored = BevInjectedModel.from_pretrained(tmp_path, backbone=fresh_backbone, tokenizer=fresh_tokenizer)
    assert restored.placeholder_token_id == model.placeholder_token_id
    assert not restored.training and not any(p.requires_grad for p in restored.parameters())
    with torch.no_grad():
        assert torch.equal(restored(**batch).logits, expected)


def test_the_saved_folder_is_an_ordinary_automodel_folder(tmp_path):
    model, _, _ = trained_model("llama")
    model.save_pretrained(tmp_path)
    loaded = AutoModel.from_pretrained(tmp_path)
    assert isinstance(loaded, BevInjectionConnector)
    saved = model.connector.state_dict()
    assert all(torch.equal(saved[k], v) for k, v in loaded.state_dict().items())


def test_loading_into_a_backbone_of_another_hidden_size_fails_clearly(tmp_path):
    model, _, _ = trained_model("llama")
    model.save_pretrained(tmp_path)
    wide, _ = build_tiny_backbone("llama", hidden_size=48)
    with pytest.raises(ValueError, match=r"llm_hidden_size=32 but the backbone's hidden size is 48"):
        BevInjectedModel.from_pretrained(tmp_path, backbone=wide)


def test_a_trainable_reload_trains_the_connector_only(tmp_path):
    model, _, batch = trained_model("qwen2")
    model.save_pretrained(tmp_path)
    backbone, _ = build_tiny_backbone("qwen2")
    restored = BevInjectedModel.from_pretrained(tmp_path, backbone=backbone, is_trainable=True)
    trainable = {n for n, p in restored.named_parameters() if p.requires_grad}
    assert trainable == {f"connector.{n}" for n, _ in restored.connector.named_parameters()}
    # Without a tokenizer the recorded placeholder id is kept, so placeholder prompts still work.
    assert restored.placeholder_token_id == model.placeholder_token_id
    restored.train()
    restored(**batch).loss.backward()
    assert all(p.grad is None for p in restored.backbone.parameters())


def test_the_hub_upload_folder_is_the_saved_folder_plus_a_model_card(tmp_path):
    """push_to_hub uploads what save_pretrained(model_card=True) writes (the upload itself needs a network)."""
    model, _, _ = trained_model("mllama")
    model.save_pretrained(tmp_path, model_card=True, model_card_kwargs={"repo_id_or_path": "user/connector"})
    assert sorted(os.listdir(tmp_path)) == ["README.md", "config.json", "model.safetensors"]
    card = (tmp_path / "README.md").read_text()
    assert "tiny-random-mllama" in card and "user/connector" in card


def test_a_hub_id_resolves_through_the_hub_cache_to_the_same_loading_code(tmp_path):
    """A Hub id goes through huggingface_hub's snapshot resolution (here from a pre-filled cache, offline)."""
    model, _, batch = trained_model("gpt2")
    model.requires_grad_(False)  # as the restored model (see the round-trip test)
    commit = "0123456789abcdef0123456789abcdef01234567"
    repo = tmp_path / "cache" / "models--user--bev-connector"
    model.save_pretrained(repo / "snapshots" / commit)
    (repo / "refs").mkdir()
    (repo / "refs" / "main").write_text(commit)
    backbone, _ = build_tiny_backbone("gpt2")
    restored = BevInjectedModel.from_pretrained(
        "user/bev-connector", backbone=backbone, cache_dir=tmp_path / "cache", local_files_only=True
    )
    with torch.no_grad():
        assert torch.equal(restored(**batch).logits, model(**batch).logits)
    with pytest.raises(ValueError, match="neither a folder .* nor a Hub repo"):
        BevInjectedModel.from_pretrained(
            "user/missing", backbone=backbone, cache_dir=tmp_path / "cache", local_files_only=True
        )
