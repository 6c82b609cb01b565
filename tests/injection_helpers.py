"""Shared pieces of the injection tests: a tiny connector config, BEV batches and checksums."""

from __future__ import annotations

import hashlib

import torch
from torch import nn

from bev_connector import attach, encode_examples
from bev_connector.backbones.tiny_models import build_tiny_backbone

# A connector small enough for milliseconds per step: 16x16 maps, 2 frames, 3 agents, 2*2 ego + 4 BEV tokens.
TINY_CONNECTOR = dict(
    bev_channels=8,
    bev_height=16,
    bev_width=16,
    bev_range_m=32.0,
    num_frames=2,
    max_agents=3,
    aggregator_channels=16,
    bev_patch_size=4,
    temporal_num_heads=2,
    num_query_tokens=4,
    qformer_hidden_size=32,
    qformer_num_hidden_layers=1,
    qformer_num_attention_heads=2,
    qformer_intermediate_size=64,
    ego_token_grid=2,
    max_instruction_tokens=64,
)

INSTRUCTIONS = ["Is the link line-of-sight?", "Will the link be blocked in the next 3 time steps?"]
ANSWERS = ["Yes, the link is line-of-sight.", "No."]


def bev_batch(config, batch: int = 2, seed: int = 0) -> dict[str, torch.Tensor]:
    """Random `bev`, `poses` (helpers a few metres away) and `agent_mask` (the last helper of row 0 absent)."""
    generator = torch.Generator().manual_seed(seed)
    a, t = config.max_agents, config.num_frames
    bev = torch.randn(
        batch, a, t, config.bev_channels, config.bev_height, config.bev_width, generator=generator
    )
    poses = torch.zeros(batch, a, t, 6)
    poses[..., :2] = torch.randn(batch, a, 1, 2, generator=generator) * 5.0
    poses[..., 5] = torch.randn(batch, a, 1, generator=generator)
    poses[:, 0] = 0.0
    agent_mask = torch.ones(batch, a, dtype=torch.bool)
    agent_mask[0, -1] = False
    return {"bev": bev, "poses": poses, "agent_mask": agent_mask}


def checksum(module: nn.Module) -> str:
    """SHA-256 over the raw bytes of every parameter and buffer (names included), in a fixed order."""
    digest = hashlib.sha256()
    for name, tensor in sorted({**dict(module.named_parameters()), **dict(module.named_buffers())}.items()):
        digest.update(name.encode())
        digest.update(tensor.detach().cpu().contiguous().reshape(-1).view(torch.uint8).numpy().tobytes())
    return digest.hexdigest()


def assert_steps_move_the_connector_only(model: nn.Module, batch: dict, steps: int = 3) -> None:
    """A few AdamW steps on `model(**batch).loss`: finite loss and connector gradients, no backbone gradient, the
    backbone bit-for-bit unchanged and the connector moved."""
    backbone_before, connector_before = checksum(model.backbone), checksum(model.connector)
    optimizer = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-2)
    model.train()
    for _ in range(steps):
        loss = model(**batch).loss
        assert torch.isfinite(loss)
        loss.backward()
        assert all(p.grad is None for p in model.backbone.parameters())
        grads = [p.grad for p in model.connector.parameters() if p.grad is not None]
        assert grads and all(torch.isfinite(g).all() for g in grads)
        optimizer.step()
        optimizer.zero_grad()
    assert checksum(model.backbone) == backbone_before
    assert checksum(model.connector) != connector_before


def lm_head_input_and_output(model: nn.Module, inputs: dict) -> tuple[torch.Tensor, torch.Tensor, object]:
    """`(hidden states into the LM head, its logits, the model's output)` of one no-grad forward on `inputs`."""
    head = model.backbone.get_output_embeddings()
    seen = {}

    def record(module: nn.Module, args: tuple, output: torch.Tensor) -> None:
        seen["hidden"], seen["logits"] = args[0].detach(), output.detach()

    handle = head.register_forward_hook(record)
    try:
        with torch.no_grad():
            output = model(**inputs)
    finally:
        handle.remove()
    return seen["hidden"], seen["logits"], output


def trained_model(family: str):
    """An attached tiny model after one optimizer step (so its weights differ from any fresh initialisation)."""
    backbone, tokenizer = build_tiny_backbone(family)
    torch.manual_seed(0)
    model = attach(backbone, tokenizer=tokenizer, **TINY_CONNECTOR)
    batch = {
        **encode_examples(
            tokenizer, INSTRUCTIONS, ANSWERS, num_injected_tokens=model.config.num_injected_tokens
        ),
        **bev_batch(model.config),
    }
    optimizer = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-2)
    model.train()
    model(**batch).loss.backward()
    optimizer.step()
    return model.eval(), tokenizer, batch
