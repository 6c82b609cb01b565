"""What the BEV injection needs to know about a frozen backbone, whatever its family.

A backbone is any model loaded with `AutoModelForCausalLM` (Llama, GPT-2, Qwen2, ...) or
`AutoModelForImageTextToText` (Llama-3.2-Vision / Mllama, Llava, ...), optionally wrapped by PEFT. The injection
only needs three things from it, all reached through the generic transformers API rather than per-family
attribute paths:

- its input embedding table (`get_input_embeddings()`): the connector's tokens replace or extend its output, and
  the Q-Former reads the instruction through it;
- the hidden size of its language model (the embedding width; for Mllama `text_config.hidden_size`);
- which extra forward arguments are aligned with the token sequence (they must be re-ordered with the tokens):
  Mllama's `cross_attention_mask [B, S, num_images, num_tiles]`.
"""

from __future__ import annotations

import inspect
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import torch
from torch import nn
from torch.nn import functional
from torch.utils.hooks import RemovableHandle
from transformers import PreTrainedModel

# Forward keyword arguments whose dimension 1 runs over the text tokens, per argument name.
TOKEN_ALIGNED_KWARGS = ("cross_attention_mask",)


def is_peft_model(model: nn.Module) -> bool:
    """Whether `model` is a `peft.PeftModel` (checked without importing peft when it is not installed)."""
    try:
        from peft import PeftModel
    except ImportError:  # pragma: no cover - peft is a dependency, but keep the check import-light
        return False
    return isinstance(model, PeftModel)


def base_model_of(model: nn.Module) -> PreTrainedModel:
    """The transformers model under an optional PEFT wrapper."""
    return model.get_base_model() if is_peft_model(model) else model


def check_backbone(model: Any) -> PreTrainedModel:
    """Raise a `ValueError` unless `model` is a transformers (or PEFT-wrapped) model that takes `inputs_embeds`."""
    base = base_model_of(model) if isinstance(model, nn.Module) else model
    if not isinstance(base, PreTrainedModel):
        raise ValueError(
            "attach(model=...) expects a transformers model loaded with AutoModelForCausalLM or "
            f"AutoModelForImageTextToText (optionally wrapped by peft), got {type(model).__name__}"
        )
    if not hasattr(base, "generate"):
        raise ValueError(f"attach(model=...): {type(base).__name__} is not a generative (causal LM) model")
    if base.get_input_embeddings() is None:
        raise ValueError(f"attach(model=...): {type(base).__name__} exposes no input embedding table")
    return base


def takes_logits_to_keep(model: nn.Module) -> bool:
    """Whether the backbone's forward accepts `logits_to_keep` (the LM head on the last positions only)."""
    return "logits_to_keep" in inspect.signature(base_model_of(model).forward).parameters


def _contiguous_input(module: nn.Module, args: tuple[Any, ...]) -> tuple[Any, ...]:
    hidden, *rest = args
    return (hidden.contiguous(), *rest)


def make_lm_head_input_contiguous(model: nn.Module) -> RemovableHandle | None:
    """Give the backbone's vocabulary projection a contiguous input (a forward pre-hook, registered once).

    `logits_to_keep` slices the last positions of the hidden states `[B, L, H]`, a non-contiguous view, and on a
    CPU a linear layer over such a view falls back to a batched matmul that copies its `[V, H]` weight once per
    row (pytorch/pytorch#151934). For SmolLM2 in bfloat16 (batch 8, 96 positions, 36 kept, 2 threads) that made
    the projection 43x and the backbone's forward + backward 2.0x slower (benchmarks/bench_lm_head_input.py);
    in float32 1.4x and 1.03x. Copying the few kept positions costs next to nothing.

    Returns the hook's handle, or `None` when there is no LM head or the hook is already on it.
    """
    head = base_model_of(model).get_output_embeddings()
    if head is None or _contiguous_input in head._forward_pre_hooks.values():
        return None
    return head.register_forward_pre_hook(_contiguous_input)


@contextmanager
def vocabulary_projection_in_float32(model: nn.Module) -> Iterator[None]:
    """Inside the block, the backbone's vocabulary projection returns float32 logits (a forward hook).

    A bfloat16 LM head rounds every logit to 8 significant bits: at SmolLM2's logit scale (16 to 32) the spacing
    is 1/8, so the margin `log p(Yes) - log p(No)` of likelihood decoding falls on a grid of eighths and 3-7 % of
    the test questions tie exactly, their verdict then set by the tie rule rather than the model. The hook
    projects the same hidden states `[B, K, H]` (upcast) with a float32 copy of the weight `[V, H]` made at each
    call (where a sharded model has gathered it); the bfloat16 product is still computed and thrown away, which
    costs little on the few positions scoring keeps. Meant for evaluation; training keeps the backbone's own
    projection.

    A no-op when the backbone has no `nn.Linear` head or its head is already float32. `model` is the backbone
    or a wrapper with a `backbone` attribute (`BevInjectedModel`).
    """
    head = base_model_of(getattr(model, "backbone", model)).get_output_embeddings()
    if not isinstance(head, nn.Linear) or head.weight.dtype == torch.float32:
        yield
        return

    def project_in_float32(module: nn.Module, args: tuple[Any, ...], output: torch.Tensor) -> torch.Tensor:
        bias = None if module.bias is None else module.bias.float()
        return functional.linear(args[0].float(), module.weight.float(), bias)

    handle = head.register_forward_hook(project_in_float32)
    try:
        yield
    finally:
        handle.remove()


def text_config_of(model: nn.Module) -> Any:
    """The config of the backbone's language model (`text_config` for VLMs such as Mllama or Llava)."""
    config = base_model_of(model).config
    return config.get_text_config() if hasattr(config, "get_text_config") else config


def language_hidden_size(model: nn.Module) -> int:
    """Hidden size of the backbone's language model: the width `inputs_embeds` must have.

    Read from the input embedding table, which is what the injected tokens extend (for Mllama this equals
    `config.text_config.hidden_size`; for GPT-2 `config.n_embd`).
    """
    return int(base_model_of(model).get_input_embeddings().embedding_dim)


def embedding_table_rows(model: nn.Module) -> int:
    """Number of rows of the input embedding table (ids at or above it cannot be looked up)."""
    return int(base_model_of(model).get_input_embeddings().num_embeddings)


def backbone_name(model: nn.Module) -> str | None:
    """The name or path the backbone was loaded from (`None` when it was built from a config)."""
    base = base_model_of(model)
    name = getattr(base, "name_or_path", None) or getattr(base.config, "name_or_path", None)
    return name or None


def embed_tokens(model: nn.Module, input_ids: torch.LongTensor) -> torch.Tensor:
    """Look `input_ids [B, S]` up in the backbone's input embedding table -> `[B, S, D]`."""
    table = base_model_of(model).get_input_embeddings()
    return table(input_ids.to(table.weight.device))


def embedding_std(model: nn.Module, max_rows: int = 4096) -> float | None:
    """Standard deviation of the backbone's input embedding weights (on at most `max_rows` evenly spaced rows).

    `None` when the weights hold no data (a model built on the meta device).
    """
    weight = base_model_of(model).get_input_embeddings().weight
    if weight.is_meta:
        return None
    rows = weight[:: max(1, weight.shape[0] // max_rows)]
    return float(rows.detach().float().std())


def freeze(model: nn.Module) -> None:
    """Set `requires_grad=False` on every parameter of `model` and put it in eval mode."""
    for parameter in model.parameters():
        parameter.requires_grad_(False)
    model.eval()
