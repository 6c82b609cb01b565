"""Build the frozen LLM's input sequence around the connector's tokens (pure tensor code, no model inside).

The assembled sequence is `[instruction; injected; input_ids]` (prefix layout) or `input_ids` with the
placeholders overwritten (placeholder layout). Either way `input_ids` keep their order and sit at the end, so
text position `p` of `input_ids [B, L]` is position `p + (L_out - L)` of the assembled `[B, L_out]` sequence,
whatever the padding side. Padding may therefore sit in the middle (a right-padded instruction prefix): position
ids count attended tokens only (`cumsum(attention_mask) - 1`, what transformers' `generate()` derives), so
padding never shifts the positions of the tokens after it, and the attention mask hides it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from .tasks import IGNORE_INDEX


@dataclass
class AssembledInputs:
    """The backbone's inputs after injection (`S'` = assembled length).

    Attributes:
        inputs_embeds: `[B, S', D]` token embeddings with the connector's tokens in place.
        attention_mask: `[B, S']` (long).
        position_ids: `[B, S']`, `cumsum(attention_mask) - 1` (0 on padding).
        labels: `[B, S']` or `None`; `-100` on injected tokens, on the instruction prefix and on padding.
        injected_mask: `[B, S']` bool, where the connector's tokens sit.
        token_aligned: extra forward arguments whose dim 1 runs over the tokens (e.g. Mllama's
            `cross_attention_mask`), extended the same way; inserted positions hold zeros.
    """

    inputs_embeds: torch.Tensor
    attention_mask: torch.LongTensor
    position_ids: torch.LongTensor
    labels: torch.LongTensor | None
    injected_mask: torch.BoolTensor
    token_aligned: dict[str, torch.Tensor] = field(default_factory=dict)


def splice_at_placeholders(
    token_embeds: torch.Tensor,
    placeholder_mask: torch.BoolTensor,
    injected: torch.Tensor,
    injected_attention: torch.Tensor,
    attention_mask: torch.Tensor,
) -> tuple[torch.Tensor, torch.LongTensor]:
    """Write `injected [B, N, D]` into the `N` placeholder positions of each row of `token_embeds [B, S, D]`.

    Row `b`'s placeholders receive row `b`'s tokens in order (`masked_scatter` fills in row-major order).
    Returns the new embeddings and the attention mask with `injected_attention [B, N]` at the placeholders.
    """
    batch, num_injected = injected.shape[:2]
    counts = placeholder_mask.sum(dim=1)
    if not bool((counts == num_injected).all()):
        raise ValueError(
            f"input_ids: every row needs exactly {num_injected} placeholder tokens (one per injected token, "
            f"see bev_connector.prompting.expand_placeholders), got {counts.tolist()}"
        )
    if not bool(attention_mask.bool()[placeholder_mask].all()):
        raise ValueError("attention_mask must be 1 at every placeholder token of input_ids")
    mask3 = placeholder_mask.unsqueeze(-1).expand_as(token_embeds)
    embeds = token_embeds.masked_scatter(mask3, injected.to(token_embeds.dtype))
    attention = attention_mask.long().masked_scatter(
        placeholder_mask, injected_attention.long().to(attention_mask.device)
    )
    return embeds, attention


def with_positions(
    inputs_embeds: torch.Tensor,
    attention_mask: torch.Tensor,
    labels: torch.Tensor | None,
    injected_mask: torch.BoolTensor,
    token_aligned: dict[str, torch.Tensor],
) -> AssembledInputs:
    """Add position ids that count attended tokens only, and `-100` labels on every unattended position."""
    attention_mask = attention_mask.long()
    positions = (attention_mask.cumsum(dim=1) - 1).masked_fill(attention_mask == 0, 0)
    if labels is not None:
        labels = labels.masked_fill(attention_mask.to(labels.device) == 0, IGNORE_INDEX)
    return AssembledInputs(inputs_embeds, attention_mask, positions, labels, injected_mask, token_aligned)


def _zeros_like_rows(tensor: torch.Tensor, length: int) -> torch.Tensor:
    return tensor.new_zeros(tensor.shape[0], length, *tensor.shape[2:])


def assemble_inputs(
    token_embeds: torch.Tensor,
    attention_mask: torch.Tensor,
    injected: torch.Tensor,
    injected_attention: torch.Tensor,
    placeholder_mask: torch.BoolTensor | None = None,
    prefix_embeds: torch.Tensor | None = None,
    prefix_mask: torch.Tensor | None = None,
    labels: torch.Tensor | None = None,
    token_aligned: dict[str, torch.Tensor] | None = None,
) -> AssembledInputs:
    """Assemble `[prefix; injected; tokens]` (prefix layout) or splice at placeholders (placeholder layout).

    Args:
        token_embeds: `[B, S, D]` embeddings of `input_ids` (placeholder positions hold anything).
        attention_mask: `[B, S]`.
        injected: `[B, N, D]` the connector's tokens `[F'_ego; F_bev]`.
        injected_attention: `[B, N]` their attention mask.
        placeholder_mask: `[B, S]` bool; when it has any `True` the placeholder layout is used, else the prefix one.
        prefix_embeds, prefix_mask: `[B, L, D]`, `[B, L]` the instruction put before the injected tokens (prefix
            layout only; may be `None` for no prefix).
        labels: `[B, S]` aligned with `input_ids`, or `None`.
        token_aligned: extra `[B, S, ...]` tensors aligned with `input_ids`.
    """
    token_aligned = dict(token_aligned or {})
    batch, num_injected = injected.shape[:2]
    if placeholder_mask is not None and bool(placeholder_mask.any()):
        if prefix_embeds is not None:
            raise ValueError(
                "input_ids hold placeholder tokens (placeholder layout), so no instruction prefix can be inserted"
            )
        embeds, mask = splice_at_placeholders(
            token_embeds, placeholder_mask, injected, injected_attention, attention_mask
        )
        injected_mask = placeholder_mask.clone()
        if labels is not None:
            labels = labels.masked_fill(placeholder_mask, IGNORE_INDEX)
        return with_positions(embeds, mask, labels, injected_mask, token_aligned)

    # Prefix layout: [instruction; injected; tokens].
    device = token_embeds.device
    if prefix_embeds is None:
        prefix_embeds = token_embeds.new_zeros(batch, 0, token_embeds.shape[-1])
        prefix_mask = attention_mask.new_zeros(batch, 0)
    length = prefix_embeds.shape[1] + num_injected
    embeds = torch.cat(
        [prefix_embeds.to(token_embeds.dtype), injected.to(token_embeds.dtype), token_embeds], dim=1
    )
    mask = torch.cat(
        [
            prefix_mask.long().to(device),
            injected_attention.long().to(device),
            attention_mask.long().to(device),
        ],
        dim=1,
    )
    injected_mask = torch.zeros(mask.shape, dtype=torch.bool, device=device)
    injected_mask[:, prefix_embeds.shape[1] : length] = True
    if labels is not None:
        labels = torch.cat([labels.new_full((batch, length), IGNORE_INDEX), labels], dim=1)
    token_aligned = {
        name: torch.cat([_zeros_like_rows(v, length), v], dim=1) for name, v in token_aligned.items()
    }
    return with_positions(embeds, mask, labels, injected_mask, token_aligned)


def select_instruction(
    input_ids: torch.LongTensor,
    attention_mask: torch.Tensor,
    placeholder_mask: torch.BoolTensor | None,
    labels: torch.Tensor | None,
    max_tokens: int,
) -> tuple[torch.LongTensor, torch.LongTensor] | None:
    """The prompt tokens of `input_ids` for the Q-Former when no `instruction_input_ids` are given.

    Keeps attended tokens that are not placeholders and not answer tokens (label `-100` when labels are given,
    so training and generation read the same prompt), at most the last `max_tokens` of them per row (the
    question sits at the end of a chat prompt). Returns right-padded `(ids [B, L], mask [B, L])`, or `None`
    when no row has any such token.
    """
    keep = attention_mask.bool()
    if placeholder_mask is not None:
        keep &= ~placeholder_mask
    if labels is not None:
        keep &= labels == IGNORE_INDEX
    # Count kept tokens from the right; drop those beyond the last `max_tokens`.
    from_right = keep.flip(1).long().cumsum(1).flip(1)
    keep &= from_right <= max_tokens
    width = int(keep.sum(dim=1).max().item()) if keep.numel() else 0
    if width == 0:
        return None
    order = torch.sort((~keep).long(), dim=1, stable=True).indices[:, :width]
    return torch.gather(input_ids, 1, order), torch.gather(keep.long(), 1, order)
