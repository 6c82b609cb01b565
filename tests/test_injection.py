"""attach() and BevInjectedModel on tiny random Llama, Mllama, GPT-2, Qwen2 and Llava backbones."""

from __future__ import annotations

import pytest
import torch
from injection_helpers import (
    ANSWERS,
    INSTRUCTIONS,
    TINY_CONNECTOR,
    assert_steps_move_the_connector_only,
    bev_batch,
)

from bev_connector import BevInjectedModel, attach, encode_examples, format_prompt
from bev_connector.backbones.tiny_models import build_tiny_backbone

FAMILIES = ("llama", "mllama", "gpt2", "qwen2", "llava")
LAYOUTS = ("placeholder", "prefix")


def attached(family: str, seed: int = 0):
    backbone, tokenizer = build_tiny_backbone(family, seed=seed)
    torch.manual_seed(seed)
    return attach(backbone, tokenizer=tokenizer, **TINY_CONNECTOR), tokenizer


@pytest.fixture(scope="module", params=FAMILIES)
def family_model(request):
    """One attached tiny model per family, shared by the read-only tests of this module."""
    model, tokenizer = attached(request.param)
    return request.param, model, tokenizer


def encode(model, tokenizer, layout, answers=ANSWERS, instructions=INSTRUCTIONS):
    return encode_examples(
        tokenizer, instructions, answers, num_injected_tokens=model.config.num_injected_tokens, layout=layout
    )


def test_attach_freezes_the_backbone_and_reads_its_hidden_size(family_model):
    family, model, _ = family_model
    assert isinstance(model, BevInjectedModel)
    assert model.config.llm_hidden_size == 32
    if family == "mllama":
        assert model.config.llm_hidden_size == model.backbone.config.text_config.hidden_size
    assert model.config.backbone_name_or_path == f"tiny-random-{family}"
    trainable = {name for name, p in model.named_parameters() if p.requires_grad}
    assert trainable == {f"connector.{name}" for name, _ in model.connector.named_parameters()}
    model.train()
    assert model.training and model.connector.training
    assert not any(module.training for module in model.backbone.modules())
    model.eval()


@pytest.mark.parametrize("layout", LAYOUTS)
@pytest.mark.parametrize("family", FAMILIES)
def test_optimizer_steps_move_the_connector_only(family, layout):
    model, tokenizer = attached(family)
    batch = {**encode(model, tokenizer, layout), **bev_batch(model.config)}
    assert_steps_move_the_connector_only(model, batch)


def test_placeholder_layout_splices_the_connector_tokens():
    model, tokenizer = attached("llama")
    batch = encode(model, tokenizer, "placeholder")
    bev = bev_batch(model.config)
    assembled, connector_output = model.build_inputs(**batch, **bev)
    n = model.config.num_injected_tokens
    placeholder = batch["input_ids"] == model.placeholder_token_id
    assert placeholder.sum(1).tolist() == [n, n]
    # Same length, placeholders replaced in place, in order, by [F'_ego; F_bev].
    assert torch.equal(assembled.injected_mask, placeholder)
    spliced = assembled.inputs_embeds[assembled.injected_mask].view(2, n, -1)
    assert torch.equal(spliced, connector_output.inputs_embeds)
    ego = model.config.ego_token_grid**2
    assert torch.equal(spliced[:, :ego], connector_output.ego_tokens)
    assert torch.equal(spliced[:, ego:], connector_output.bev_tokens)
    text = ~placeholder
    assert torch.equal(assembled.inputs_embeds[text], model.embed(batch["input_ids"])[text])
    # Loss only on the answer: -100 on placeholders, prompt and padding.
    assert torch.equal(assembled.labels, batch["labels"])
    assert (assembled.labels[placeholder] == -100).all()
    mask = batch["attention_mask"]
    assert torch.equal(assembled.position_ids, (mask.cumsum(1) - 1).clamp(min=0) * mask)


def test_prefix_layout_is_instruction_then_tokens_then_text():
    model, tokenizer = attached("qwen2")
    batch = encode(model, tokenizer, "prefix")
    assembled, connector_output = model.build_inputs(**batch, **bev_batch(model.config))
    n = model.config.num_injected_tokens
    length = batch["instruction_input_ids"].shape[1]
    embeds = assembled.inputs_embeds
    assert embeds.shape[1] == length + n + batch["input_ids"].shape[1]
    assert torch.equal(embeds[:, :length], model.embed(batch["instruction_input_ids"]))
    assert torch.equal(embeds[:, length : length + n], connector_output.inputs_embeds)
    assert torch.equal(embeds[:, length + n :], model.embed(batch["input_ids"]))
    assert (assembled.labels[:, : length + n] == -100).all()
    assert torch.equal(assembled.labels[:, length + n :], batch["labels"])
    assert assembled.injected_mask[:, length : length + n].all() and assembled.injected_mask.sum() == 2 * n


@pytest.mark.parametrize("layout", LAYOUTS)
def test_padding_leaves_every_rows_logits_unchanged(family_model, layout):
    """Masks and position ids are right: a row padded inside a batch gives the logits it gives alone."""
    _, model, tokenizer = family_model
    bev = bev_batch(model.config)
    batch = encode(model, tokenizer, layout)
    if layout == "prefix":  # a right-padded instruction puts padding in the middle of the sequence
        ids = tokenizer(INSTRUCTIONS, padding="longest", padding_side="right", return_tensors="pt")
        batch["instruction_input_ids"], batch["instruction_attention_mask"] = (
            ids["input_ids"],
            ids["attention_mask"],
        )
    with torch.no_grad():  # logits_to_keep=0: logits over the whole sequence, not only the answer span
        together = model(**batch, **bev, logits_to_keep=0)
        for row in range(2):
            alone_batch = encode(model, tokenizer, layout, [ANSWERS[row]], [INSTRUCTIONS[row]])
            alone = model(**alone_batch, **{k: v[row : row + 1] for k, v in bev.items()}, logits_to_keep=0)
            kept = together.attention_mask[row].bool()
            assert kept.sum() == alone.logits.shape[1]
            torch.testing.assert_close(together.logits[row, kept], alone.logits[0], rtol=1e-4, atol=1e-5)
        assert torch.isfinite(together.loss)


@pytest.mark.parametrize("layout", LAYOUTS)
def test_logits_on_the_answer_span_give_the_full_sequences_loss(family_model, layout):
    """With labels, the LM head runs on the answer span only: same loss, same logits there, same gradients."""
    _, model, tokenizer = family_model
    bev = bev_batch(model.config)
    batch = encode(model, tokenizer, layout)
    cut = model(**batch, **bev)
    full = model(**batch, **bev, logits_to_keep=0)
    keep = cut.logits.shape[1]
    first_target = int((full.labels != -100).any(dim=0).nonzero()[0, 0])
    assert keep == full.logits.shape[1] - first_target + 1 < full.logits.shape[1]
    assert torch.equal(cut.labels, full.labels[:, -keep:])
    torch.testing.assert_close(cut.logits, full.logits[:, -keep:], rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(cut.loss, full.loss, rtol=1e-5, atol=1e-6)
    grads = []
    for out in (cut, full):
        model.zero_grad()
        out.loss.backward()
        grads.append([p.grad.clone() for p in model.connector.parameters() if p.grad is not None])
    assert len(grads[0]) == len(grads[1]) > 0
    for a, b in zip(*grads, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-6)


def test_vocabulary_projection_reads_a_contiguous_input(family_model):
    """The answer-span slice reaches the LM head as a contiguous tensor (a strided view takes a slow CPU path),
    in training and in generation, and attaching twice registers the hook once."""
    _, model, tokenizer = family_model
    head = model.backbone.get_output_embeddings()
    seen = []
    probe = head.register_forward_pre_hook(lambda module, args: seen.append(args[0].is_contiguous()))
    try:
        attach(model.backbone, tokenizer=tokenizer, **TINY_CONNECTOR)
        with torch.no_grad():
            cut = model(**encode(model, tokenizer, "placeholder"), **bev_batch(model.config))
            model.generate(
                **encode(model, tokenizer, "placeholder", answers=None),
                **bev_batch(model.config),
                max_new_tokens=2,
                do_sample=False,
                pad_token_id=tokenizer.pad_token_id,
            )
    finally:
        probe.remove()
    assert cut.logits.shape[1] < cut.attention_mask.shape[1]  # the answer span only: a slice of the hidden states
    assert len(head._forward_pre_hooks) == 1
    assert len(seen) >= 3 and all(seen)


@pytest.mark.parametrize("layout", LAYOUTS)
def test_generate_agrees_with_teacher_forcing(family_model, layout):
    """Greedy generate() through the wrapper = argmax of the wrapper's own forward over prompt + generated."""
    family, model, tokenizer = family_model
    prompt = encode(model, tokenizer, layout, answers=None)
    bev = bev_batch(model.config)
    steps = 4
    generated = model.generate(
        **prompt,
        **bev,
        max_new_tokens=steps,
        min_new_tokens=steps,
        do_sample=False,
        pad_token_id=tokenizer.pad_token_id,
    )
    assert generated.shape == (2, steps)
    assert isinstance(tokenizer.batch_decode(generated, skip_special_tokens=True)[0], str)
    ids = torch.cat([prompt["input_ids"], generated], dim=1)
    labels = torch.cat([torch.full_like(prompt["input_ids"], -100), generated], dim=1)
    forced = {**prompt, "input_ids": ids, "attention_mask": torch.ones_like(ids), "labels": labels}
    forced["attention_mask"][:, : prompt["input_ids"].shape[1]] = prompt["attention_mask"]
    with torch.no_grad():
        logits = model(**forced, **bev).logits
    predicted = logits[:, -steps - 1 : -1].argmax(-1)
    assert torch.equal(predicted, generated), family


def test_the_qformer_reads_the_same_prompt_when_training_and_generating():
    """Without instruction_input_ids the prompt tokens feed the Q-Former: identical with or without an answer."""
    model, tokenizer = attached("gpt2")
    bev = bev_batch(model.config)
    training = encode(model, tokenizer, "placeholder")
    generation = encode(model, tokenizer, "placeholder", answers=None)
    with torch.no_grad():
        _, with_answer = model.build_inputs(**training, **bev)
        _, without_answer = model.build_inputs(**generation, **bev)
        other = encode(
            model, tokenizer, "placeholder", instructions=["Is the received power above -80 dBm?"] * 2
        )
        _, other_prompt = model.build_inputs(**other, **bev)
    torch.testing.assert_close(with_answer.inputs_embeds, without_answer.inputs_embeds, rtol=1e-5, atol=1e-6)
    assert not torch.allclose(with_answer.bev_tokens, other_prompt.bev_tokens)


def test_explicit_instruction_ids_shape_the_bev_tokens():
    model, tokenizer = attached("llama")
    bev = bev_batch(model.config)
    batch = encode(model, tokenizer, "placeholder")
    first = tokenizer([INSTRUCTIONS[0]] * 2, return_tensors="pt")
    second = tokenizer([INSTRUCTIONS[1]] * 2, return_tensors="pt")
    with torch.no_grad():
        _, a = model.build_inputs(**batch, **bev, instruction_input_ids=first["input_ids"])
        _, b = model.build_inputs(**batch, **bev, instruction_input_ids=second["input_ids"])
    assert not torch.allclose(a.bev_tokens, b.bev_tokens)


def test_placeholder_token_is_added_without_resizing_the_frozen_table():
    backbone, tokenizer = build_tiny_backbone("llama")
    rows_before, vocab_before = backbone.get_input_embeddings().num_embeddings, len(tokenizer)
    model = attach(backbone, tokenizer=tokenizer, **TINY_CONNECTOR)
    assert backbone.get_input_embeddings().num_embeddings == rows_before
    assert model.placeholder_token_id == vocab_before >= rows_before  # outside the table: never looked up
    n = model.config.num_injected_tokens
    assert tokenizer("<bev>" * n, add_special_tokens=False)["input_ids"] == [model.placeholder_token_id] * n
    assert model.config.placeholder_token == "<bev>"


def test_mllama_also_sees_the_ego_cameras_natively():
    model, tokenizer = attached("mllama")
    n = model.config.num_injected_tokens
    batch = encode_examples(tokenizer, INSTRUCTIONS, ANSWERS, num_injected_tokens=n, num_images=1)
    image_token = tokenizer.convert_tokens_to_ids("<|image|>")
    ids = batch["input_ids"]
    assert (ids == image_token).sum(1).tolist() == [1, 1]
    # Tokens from the image token on attend to the image's single tile (what MllamaProcessor builds).
    after_image = (ids == image_token).long().cumsum(1) > 0
    images = {
        "pixel_values": torch.randn(2, 1, 1, 3, 16, 16, generator=torch.Generator().manual_seed(0)),
        "aspect_ratio_ids": torch.ones(2, 1, dtype=torch.long),
        "aspect_ratio_mask": torch.ones(2, 1, 1, dtype=torch.long),
        "cross_attention_mask": after_image.long()[:, :, None, None],
    }
    bev = bev_batch(model.config)
    model.train()
    with_images = model(**batch, **bev, **images)
    with_images.loss.backward()
    assert any(p.grad is not None for p in model.connector.parameters())
    assert all(p.grad is None for p in model.backbone.parameters())
    model.zero_grad()
    model.eval()
    with torch.no_grad():
        without_images = model(**batch, **bev)
    assert not torch.allclose(with_images.logits, without_images.logits)
    prompt = encode_examples(tokenizer, INSTRUCTIONS, num_injected_tokens=n, num_images=1)
    prompt_images = {
        **images,
        "cross_attention_mask": ((prompt["input_ids"] == image_token).long().cumsum(1) > 0),
    }
    prompt_images["cross_attention_mask"] = prompt_images["cross_attention_mask"].long()[:, :, None, None]
    generated = model.generate(
        **prompt, **bev, **prompt_images, max_new_tokens=3, min_new_tokens=3, do_sample=False
    )
    with torch.no_grad():
        first = model(**prompt, **bev, **prompt_images).logits[:, -1].argmax(-1)
    assert generated.shape == (2, 3) and torch.equal(generated[:, 0], first)


def test_activation_checkpointing_recomputes_layers_and_keeps_dropout_off():
    model, tokenizer = attached("gpt2")  # GPT-2 has dropout 0.1 in its config: it must stay inactive
    batch = {**encode(model, tokenizer, "placeholder"), **bev_batch(model.config)}
    calls = []
    mlp = model.backbone.transformer.h[0].mlp
    original_forward = mlp.forward

    def counting_forward(*args, **kwargs):
        calls.append(1)
        return original_forward(*args, **kwargs)

    mlp.forward = counting_forward  # counts re-computations too (module hooks may be skipped then)

    def step():
        calls.clear()
        model.zero_grad()
        loss = model(**batch).loss
        loss.backward()
        return (
            loss.detach(),
            [p.grad.clone() for p in model.connector.parameters() if p.grad is not None],
            len(calls),
        )

    model.train()
    plain_loss, plain_grads, plain_calls = step()
    model.gradient_checkpointing_enable()
    assert model.is_gradient_checkpointing
    model.train()
    ckpt_loss, ckpt_grads, ckpt_calls = step()
    del mlp.forward
    assert (plain_calls, ckpt_calls) == (1, 2)  # the layer ran again in the backward pass
    assert not any(m.training for m in model.backbone.modules() if isinstance(m, torch.nn.Dropout))
    with torch.no_grad():
        eval_loss = model.eval()(**batch).loss
    assert torch.equal(plain_loss, eval_loss) and torch.equal(ckpt_loss, eval_loss)
    for a, b in zip(plain_grads, ckpt_grads, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-7)
    model.activation_checkpointing_disable()
    assert not model.is_gradient_checkpointing


def test_clear_errors_on_bad_input():
    backbone, tokenizer = build_tiny_backbone("llama")
    wide, _ = build_tiny_backbone("llama", hidden_size=48)
    model = attach(backbone, tokenizer=tokenizer, **TINY_CONNECTOR)
    with pytest.raises(ValueError, match=r"llm_hidden_size=32.*hidden size is 48"):
        attach(wide, connector=model.connector)
    with pytest.raises(ValueError, match=r"llm_hidden_size=64.*hidden size is 32"):
        attach(backbone, llm_hidden_size=64)
    with pytest.raises(ValueError, match="config overrides"):
        attach(backbone, connector=model.connector, bev_channels=4)
    with pytest.raises(ValueError, match="AutoModelForCausalLM"):
        attach(torch.nn.Linear(2, 2))
    bev = bev_batch(model.config)
    batch = encode(model, tokenizer, "placeholder")
    short = batch["input_ids"].clone()
    short[0, short[0] == model.placeholder_token_id] = tokenizer.pad_token_id
    with pytest.raises(ValueError, match="exactly 8 placeholder"):
        model(**{**batch, "input_ids": short}, **bev)
    with pytest.raises(ValueError, match="labels must have the shape"):
        model(**{**batch, "labels": batch["labels"][:, 1:]}, **bev)
    with pytest.raises(ValueError, match="bev"):
        model(**batch)
    with pytest.raises(ValueError, match=r"bev must be a tensor of shape \[B, A, T, C, H, W\]"):
        model(**{**batch, **bev, "bev": bev["bev"][0]})
    with pytest.raises(ValueError, match="input_ids has batch 2, bev has 1"):
        model(**batch, **{k: v[:1] for k, v in bev.items()})
    with pytest.raises(ValueError, match="instruction_attention_mask must have the shape"):
        ids = torch.ones(2, 3, dtype=torch.long)
        model(**batch, **bev, instruction_input_ids=ids, instruction_attention_mask=ids[:, :2])
    right = encode(model, tokenizer, "placeholder", answers=None)
    right = {k: v.flip(1) for k, v in right.items()}  # right-padded: the last column holds padding
    with pytest.raises(ValueError, match="left-padded"):
        model.generate(**right, **bev, max_new_tokens=1)


def test_llava_also_sees_the_ego_cameras_natively():
    """Llava finds its image tokens in inputs_embeds by their embedding; the injection leaves them intact."""
    model, tokenizer = attached("llava")
    n = model.config.num_injected_tokens
    image_tokens = "<|image|>" * model.backbone.config.image_seq_length  # what LlavaProcessor expands to
    prompts = [
        format_prompt(tokenizer, text, n, num_images=1).replace("<|image|>", image_tokens)
        for text in INSTRUCTIONS
    ]
    prompt = tokenizer(prompts, add_special_tokens=False, padding=True, return_tensors="pt")
    bev = bev_batch(model.config)
    pixel_values = torch.randn(2, 3, 16, 16, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        with_images = model(**prompt, **bev, pixel_values=pixel_values).logits
        without_images = model(**prompt, **bev).logits
    assert not torch.allclose(with_images, without_images)
    generated = model.generate(
        **prompt, **bev, pixel_values=pixel_values, max_new_tokens=2, min_new_tokens=2, do_sample=False
    )
    assert torch.equal(generated[:, 0], with_images[:, -1].argmax(-1))
