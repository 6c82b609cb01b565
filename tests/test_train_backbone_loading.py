"""Loading a frozen backbone by name: tiny builders, local folders (causal LM or vision-language), the GGUF wheel."""

from __future__ import annotations

import pytest
import torch
import transformers
from injection_helpers import (
    ANSWERS,
    INSTRUCTIONS,
    TINY_CONNECTOR,
    assert_steps_move_the_connector_only,
    bev_batch,
)
from transformers.testing_utils import CaptureLogger

from bev_connector import attach, encode_examples
from bev_connector.backbones.dense_cache import CACHE_VARIABLE, dense_copy, dense_copy_root, load_dense_copy
from bev_connector.backbones.loading import (
    SMOLLM2_GGUF_FILE,
    has_native_bfloat16,
    load_backbone,
    resolve_dtype,
    smollm2_folder,
)


def test_tiny_names_build_seeded_models_of_the_asked_size():
    model, tokenizer = load_backbone("tiny:gpt2:16", seed=1)
    again, _ = load_backbone("tiny:gpt2:16", seed=1)
    assert model.config.n_embd == 16 and not model.training
    assert all(
        torch.equal(a, b)
        for a, b in zip(model.state_dict().values(), again.state_dict().values(), strict=True)
    )
    assert tokenizer.pad_token is not None
    with pytest.raises(ValueError, match="tiny:<family>:<hidden_size>"):
        load_backbone("tiny:llama:wide")
    with pytest.raises(ValueError, match="family must be one of"):
        load_backbone("tiny:bert")


@pytest.mark.parametrize(
    ("family", "class_name"), [("llama", "LlamaForCausalLM"), ("mllama", "MllamaForConditionalGeneration")]
)
def test_a_local_folder_loads_with_the_matching_auto_class(family, class_name, tmp_path):
    model, tokenizer = load_backbone(f"tiny:{family}")
    model.save_pretrained(tmp_path)
    tokenizer.save_pretrained(tmp_path)
    loaded, loaded_tokenizer = load_backbone(str(tmp_path), dtype="float32")
    assert type(loaded).__name__ == class_name  # Mllama through AutoModelForImageTextToText
    assert loaded_tokenizer.get_vocab() == tokenizer.get_vocab()
    for (name, a), b in zip(model.state_dict().items(), loaded.state_dict().values(), strict=True):
        assert torch.equal(a, b), name


def test_embedded_smollm2_is_found_in_the_wheel_and_dtypes_are_checked():
    assert (smollm2_folder() / SMOLLM2_GGUF_FILE).stat().st_size > 50_000_000
    assert resolve_dtype("bfloat16") is torch.bfloat16 and resolve_dtype("auto") is None
    with pytest.raises(ValueError, match="backbone dtype must be one of"):
        resolve_dtype("fp8")
    with pytest.raises(ValueError, match="backbone must be"):
        load_backbone("")


def test_embedded_smollm2_loads_as_a_dense_model_from_its_gguf_file_and_alike_from_its_dense_copy(
    capsys, tmp_path, monkeypatch
):
    """The real embedded LLM: a 30-layer Llama of plain bfloat16 linear layers, no packed GGUF modules, no
    warning about them in the log, and no de-quantizing bar when progress bars are off (`--no-progress`); the
    dense copy written by the first load, and read by the next, gives the same weights, buffers, tokens and
    logits as the GGUF file."""
    logger = transformers.logging.get_logger("transformers.quantizers.quantizer_gguf")
    capsys.readouterr()
    transformers.utils.logging.disable_progress_bar()
    try:
        with CaptureLogger(logger) as captured:
            monkeypatch.setenv(CACHE_VARIABLE, "off")
            model, tokenizer = load_backbone("smollm2", dtype="bfloat16")
            monkeypatch.setenv(CACHE_VARIABLE, str(tmp_path))
            converted, _ = load_backbone("smollm2", dtype="bfloat16")
    finally:
        transformers.utils.logging.enable_progress_bar()
    assert "packed" not in captured.out
    assert "GGUF" not in capsys.readouterr().err
    assert type(model).__name__ == "LlamaForCausalLM" and model.config.num_hidden_layers == 30
    linears = [m for m in model.modules() if "Linear" in type(m).__name__]
    assert linears and all(type(m) is torch.nn.Linear for m in linears)
    assert {m.weight.dtype for m in linears} == {torch.bfloat16}
    assert model.config._name_or_path == "smollm2" and tokenizer.eos_token is not None

    (copy,) = (tmp_path / "smollm2").iterdir()
    weights = copy / "model.safetensors"
    written = weights.stat().st_mtime_ns
    again, again_tokenizer = load_backbone("smollm2", dtype="bfloat16")
    assert weights.stat().st_mtime_ns == written  # read, not converted again
    assert again.config._name_or_path == "smollm2" and not again.training
    ids = tokenizer(INSTRUCTIONS[0] + " " + ANSWERS[0], return_tensors="pt")["input_ids"]
    with torch.no_grad():
        logits = model(ids).logits
    for other in (converted, again):
        for kind in ("named_parameters", "named_buffers"):  # buffers: the rotary frequencies stay float32
            theirs = dict(getattr(other, kind)())
            for name, tensor in getattr(model, kind)():
                assert theirs[name].dtype == tensor.dtype and torch.equal(theirs[name], tensor), name
        with torch.no_grad():
            assert torch.equal(other(ids).logits, logits)
    assert again_tokenizer(INSTRUCTIONS)["input_ids"] == tokenizer(INSTRUCTIONS)["input_ids"]
    assert again_tokenizer.chat_template == tokenizer.chat_template
    assert again_tokenizer.pad_token == tokenizer.pad_token


def test_a_dense_copy_is_written_once_per_source_and_never_left_half_written(tmp_path, monkeypatch):
    source = tmp_path / "model.gguf"
    source.write_bytes(b"weights, first release")
    root = tmp_path / "copies"
    calls = []

    def convert():
        calls.append(source.read_bytes())
        return load_backbone("tiny:llama")

    folder = dense_copy(source, "tiny", convert, root=root)
    assert folder is not None and folder.parent == root / "tiny" and len(calls) == 1
    loaded, _ = load_backbone(str(folder))
    reference, _ = load_backbone("tiny:llama")
    assert all(
        torch.equal(a, b)
        for a, b in zip(loaded.state_dict().values(), reference.state_dict().values(), strict=True)
    )
    assert dense_copy(source, "tiny", convert, root=root) == folder and len(calls) == 1

    source.write_bytes(b"weights, second release")
    second = dense_copy(source, "tiny", convert, root=root)
    assert second not in (None, folder) and len(calls) == 2

    def interrupted():
        raise KeyboardInterrupt

    source.write_bytes(b"weights, third release")
    with pytest.raises(KeyboardInterrupt):
        dense_copy(source, "tiny", interrupted, root=root)
    assert sorted(p.name for p in (root / "tiny").iterdir()) == sorted([folder.name, second.name])

    not_a_folder = tmp_path / "file"
    not_a_folder.write_text("")
    with pytest.warns(UserWarning, match="could not write the dense copy of backbone 'tiny'"):
        assert dense_copy(source, "tiny", convert, root=not_a_folder) is None
    monkeypatch.setenv(CACHE_VARIABLE, "off")
    assert dense_copy_root() is None and dense_copy(source, "tiny", convert) is None and len(calls) == 2
    monkeypatch.setenv(CACHE_VARIABLE, str(tmp_path / "mine"))
    assert dense_copy_root() == tmp_path / "mine"

    # a copy that no longer loads is removed, with a warning, and written again by the next call
    assert load_dense_copy(second, "tiny", lambda path: load_backbone(str(path))) is not None
    weights = second / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:1000])
    with pytest.warns(UserWarning, match="does not load .*removing it"):
        assert load_dense_copy(second, "tiny", lambda path: load_backbone(str(path))) is None
    assert not second.exists()
    source.write_bytes(b"weights, second release")
    assert dense_copy(source, "tiny", convert, root=root) == second and len(calls) == 3


def test_bfloat16_if_native_follows_the_hardware_and_a_bfloat16_backbone_trains_the_float32_connector():
    expected = torch.bfloat16 if has_native_bfloat16() else torch.float32
    assert resolve_dtype("bfloat16_if_native") is expected
    # The CPU recipe's mixed case: a frozen bfloat16 LLM feeding gradients to a float32 connector.
    backbone, tokenizer = load_backbone("tiny:llama", dtype="bfloat16")
    assert all(p.dtype == torch.bfloat16 for p in backbone.parameters())
    torch.manual_seed(0)
    model = attach(backbone, tokenizer=tokenizer, **TINY_CONNECTOR)
    assert all(p.dtype == torch.float32 for p in model.connector.parameters())
    batch = {
        **encode_examples(
            tokenizer, INSTRUCTIONS, ANSWERS, num_injected_tokens=model.config.num_injected_tokens
        ),
        **bev_batch(model.config),
    }
    assert_steps_move_the_connector_only(model, batch, steps=2)


def test_the_attention_implementation_is_applied_and_eager_trains_like_sdpa():
    """The CPU presets train with eager attention (faster backward than SDPA): same loss, same connector grads."""
    grads = {}
    for implementation in ("sdpa", "eager"):
        backbone, tokenizer = load_backbone("tiny:llama", attn_implementation=implementation)
        assert backbone.config._attn_implementation == implementation
        torch.manual_seed(0)
        model = attach(backbone, tokenizer=tokenizer, **TINY_CONNECTOR)
        # answers of different lengths pad the batch: the two kernels must mask the padding the same way
        answers = [ANSWERS[0], ANSWERS[0] + " It stays clear for the next 3 time steps."]
        batch = {
            **encode_examples(
                tokenizer, INSTRUCTIONS, answers, num_injected_tokens=model.config.num_injected_tokens
            ),
            **bev_batch(model.config),
        }
        assert not batch["attention_mask"].all()
        loss = model(**batch).loss
        loss.backward()
        grads[implementation] = (
            loss.detach(),
            [p.grad for p in model.connector.parameters() if p.requires_grad],
        )
    (loss_sdpa, grads_sdpa), (loss_eager, grads_eager) = grads["sdpa"], grads["eager"]
    torch.testing.assert_close(loss_eager, loss_sdpa, rtol=1e-5, atol=1e-6)
    assert any(g.abs().sum() > 0 for g in grads_sdpa)
    for a, b in zip(grads_eager, grads_sdpa, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-6)
