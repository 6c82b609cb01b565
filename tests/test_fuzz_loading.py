"""Fuzz cases of loading a connector: damaged folders and configs fail at once, naming the file, field or tensor;
a good folder reloads bit-exactly."""

from __future__ import annotations

import json
import os
import shutil
import time

import pytest
import torch
from injection_helpers import trained_model
from safetensors.torch import load_file, save_file

from bev_connector import BevConnectorConfig, BevInjectedModel, BevInjectionConnector
from bev_connector.modeling_bev_connector import looks_like_local_path


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    """`(folder, trained model, batch)`: a tiny Llama-backed connector after one optimizer step, saved."""
    model, _, batch = trained_model("llama")
    folder = tmp_path_factory.mktemp("connector")
    model.save_pretrained(folder)
    return folder, model, batch


@pytest.fixture
def copy(saved, tmp_path):
    """A fresh copy of the saved folder to damage."""
    folder = tmp_path / "connector"
    shutil.copytree(saved[0], folder)
    return folder


def _edit_weights(folder, edit) -> None:
    path = folder / "model.safetensors"
    weights = load_file(path)
    edit(weights)
    save_file(weights, path, metadata={"format": "pt"})


def _edit_config(folder, **changes) -> None:
    path = folder / "config.json"
    config = json.loads(path.read_text())
    config.update(changes)
    path.write_text(json.dumps(config))


LOADERS = {
    "connector": lambda folder, backbone: BevInjectionConnector.from_pretrained(folder),
    "injected": lambda folder, backbone: BevInjectedModel.from_pretrained(folder, backbone=backbone),
}


@pytest.fixture(params=sorted(LOADERS))
def load(request, saved):
    backbone = saved[1].backbone
    return lambda folder: LOADERS[request.param](folder, backbone)


# ----------------------------------------------------------------------------------------------- tensors
def test_a_missing_tensor_is_refused_by_name(copy, load):
    _edit_weights(copy, lambda w: w.pop("projection.mlp.0.bias"))
    with pytest.raises(ValueError, match=r"missing tensors \['projection\.mlp\.0\.bias'\]"):
        load(copy)


def test_an_unexpected_tensor_is_refused_by_name(copy, load):
    _edit_weights(copy, lambda w: w.update({"stray.weight": torch.zeros(3)}))
    with pytest.raises(ValueError, match=r"unexpected tensors \['stray\.weight'\]"):
        load(copy)


def test_a_tensor_of_another_shape_is_refused_by_name(copy, load):
    _edit_weights(copy, lambda w: w.update({"projection.mlp.0.bias": torch.zeros(7)}))
    with pytest.raises(ValueError, match=r"projection\.mlp\.0\.bias \(file \[7\], connector \[32\]\)"):
        load(copy)


@pytest.mark.parametrize("value", [float("nan"), float("inf")])
def test_non_finite_weights_are_refused_by_name(copy, load, value):
    def poison(weights):
        weights["aggregator.conv.weight"].view(-1)[0] = value

    _edit_weights(copy, poison)
    with pytest.raises(
        ValueError, match=r"model\.safetensors holds NaN or infinite weights in aggregator\.conv\.weight"
    ):
        load(copy)


@pytest.mark.parametrize("damage", ["truncated", "garbage", "empty"])
def test_a_corrupt_safetensors_file_is_named(copy, load, damage):
    path = copy / "model.safetensors"
    data = path.read_bytes()
    path.write_bytes({"truncated": data[: len(data) // 2], "garbage": b"\x00" * 100, "empty": b""}[damage])
    with pytest.raises(ValueError, match=rf"{path}: not a readable safetensors file"):
        load(copy)


# ------------------------------------------------------------------------------------------------ config
@pytest.mark.parametrize(
    "key,value,hint",
    [
        ("use_qfromer", False, "did you mean 'use_qformer'"),
        ("num_query_token", 4, "did you mean 'num_query_tokens'"),
        ("totally_unknown", 1, "'totally_unknown'"),
    ],
)
def test_an_unknown_config_key_is_refused_with_a_did_you_mean(copy, load, key, value, hint):
    _edit_config(copy, **{key: value})
    with pytest.raises(ValueError, match=rf"config\.json: .*unknown field.*{hint}"):
        load(copy)


@pytest.mark.parametrize(
    "field,value,expected",
    [
        ("bev_range_m", "64", "number"),
        ("dropout", "0.1", "number"),
        ("target_embedding_std", "0.02", "number"),
        ("initializer_range", None, "number"),
        ("num_query_tokens", "four", "positive integer"),
        ("bev_channels", 8.0, "positive integer"),
        ("use_qformer", "true", "True or False"),
        ("system_prompt", 3, "string or None"),
        ("placeholder_token_id", "320", "integer or null"),
        ("temporal_window", 3, "one of"),
    ],
)
def test_a_config_field_of_the_wrong_type_is_named_with_its_type(copy, load, field, value, expected):
    _edit_config(copy, **{field: value})
    with pytest.raises(
        ValueError, match=rf"config\.json: BevConnectorConfig\.{field} must be (a |an )?{expected}"
    ):
        load(copy)


def test_transformers_own_config_keys_are_accepted(copy, saved):
    _edit_config(copy, torch_dtype="float32", _name_or_path="x", output_hidden_states=False, return_dict=True)
    BevInjectionConnector.from_pretrained(copy)


def test_config_overrides_are_checked_the_same_way():
    with pytest.raises(ValueError, match="did you mean 'use_helpers'"):
        BevConnectorConfig(use_helper=False)
    with pytest.raises(ValueError, match=r"bev_range_m must be a number \(float\), got '64' \(str\)"):
        BevConnectorConfig(bev_range_m="64")


# ------------------------------------------------------------------------------------------ local paths
@pytest.mark.parametrize(
    "path", ["./missing", "/no/such/connector", "../missing", "~/missing-connector", "a/b/c", "x/"]
)
def test_a_missing_local_path_fails_at_once_without_the_hub(monkeypatch, saved, path):
    monkeypatch.delenv("HF_HUB_OFFLINE", raising=False)
    monkeypatch.delenv("TRANSFORMERS_OFFLINE", raising=False)
    for load in LOADERS.values():
        start = time.perf_counter()
        with pytest.raises(ValueError, match=rf"connector folder '{path}' does not exist"):
            load(path, saved[1].backbone)
        assert time.perf_counter() - start < 0.5


def test_what_looks_local_and_what_looks_like_a_hub_id():
    assert all(map(looks_like_local_path, ["./x", "/x", "../x", "~/x", ".", "a/b/c", "x/", "a/../b"]))
    assert not any(map(looks_like_local_path, ["gpt2", "user/repo", "user/repo.v2", "org-name/my_model"]))
    if os.sep == "\\":
        assert looks_like_local_path("a\\b")


# ----------------------------------------------------------------------------------------------- reload
def test_reload_is_bit_exact_in_eval_mode(saved):
    """The saved model keeps trainable parameters, the reloaded one is frozen: outputs must still be equal."""
    folder, model, batch = saved
    assert all(p.requires_grad for p in model.connector.parameters())
    reloaded = BevInjectedModel.from_pretrained(folder, backbone=model.backbone)
    assert not any(p.requires_grad for p in reloaded.connector.parameters())
    assert not model.training and not reloaded.training
    for grad in (False, True):
        with torch.set_grad_enabled(grad):
            before, after = model(**batch), reloaded(**batch)
        assert torch.equal(before.connector_output.inputs_embeds, after.connector_output.inputs_embeds)
        assert torch.equal(before.logits, after.logits)
    connector = BevInjectionConnector.from_pretrained(folder).eval()
    inputs = {k: batch[k] for k in ("bev", "poses", "agent_mask")}
    with torch.no_grad():
        assert torch.equal(model.connector(**inputs).inputs_embeds, connector(**inputs).inputs_embeds)


def test_the_ego_cross_attention_equals_torch_multihead_attention(saved):
    """Written out for bit-exact reloads, it computes what `nn.MultiheadAttention` computes."""
    block = saved[1].connector.ego_cross_attention
    generator = torch.Generator().manual_seed(0)
    ego, bev = torch.randn(2, 4, 32, generator=generator), torch.randn(2, 5, 32, generator=generator)
    with torch.no_grad():
        keys = block.key_norm(bev)
        reference = ego + block.attention(block.query_norm(ego), keys, keys, need_weights=False)[0]
        torch.testing.assert_close(block(ego, bev), reference, rtol=0, atol=1e-6)
