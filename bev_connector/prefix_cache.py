"""The frozen LLM's keys and values of the prompt's shared opening, computed once and reused by every batch.

Every chat prompt of the placeholder layout opens with the same tokens: the template's system turn and the user
header (28 of SmolLM2's 92-97 prompt tokens), then the connector's placeholders. The backbone is frozen and
nothing of the connector comes before those tokens, so their keys and values are the same in every row of every
batch. `SharedOpening` finds such an opening in a batch, and `OpeningCache` runs the backbone on it once and
hands each later forward a `DynamicCache` holding its keys and values, expanded over the batch; the backbone
then runs on the rest of each row only. The logits, labels and masks that come back cover the positions after the
opening: the opening's positions carry no label (they are prompt), so the loss and every score are unchanged.

Only where it is exact: a plain decoder-only backbone of a tested family (`CACHEABLE_MODEL_TYPES`), frozen
(no LoRA adapter, no parameter that requires grad), without activation checkpointing (the recomputed layer would
append the opening's keys a second time) and without inputs aligned with the tokens (a VLM's images).
"""

from __future__ import annotations

import inspect
from collections import OrderedDict
from dataclasses import dataclass

import torch
from torch import nn
from transformers import DynamicCache

from .tasks import IGNORE_INDEX

# decoder-only families whose forward with a DynamicCache of the opening gives the uncached logits
# (tests/test_prefix_cache.py); SmolLM2 is a Llama
CACHEABLE_MODEL_TYPES = frozenset({"llama", "qwen2"})
# shorter openings are not worth a cache lookup
MIN_OPENING_TOKENS = 4
# backbone arguments that leave the opening's keys and values as they are
_PASSED_THROUGH = frozenset({"logits_to_keep", "num_items_in_batch"})


@dataclass(frozen=True)
class SharedOpening:
    """The first `length` attended tokens, the same in every row: `tokens [length]`, each row's `starts [B]`
    (its first attended column: the left padding's width, 0 when right-padded)."""

    tokens: torch.LongTensor
    starts: torch.LongTensor

    @property
    def length(self) -> int:
        return int(self.tokens.numel())

    def rest_columns(self, width: int) -> torch.LongTensor:
        """`[B, width - length]` column indices of each row without its opening (padding before it stays)."""
        columns = torch.arange(width - self.length, device=self.starts.device).expand(self.starts.numel(), -1)
        return torch.where(columns < self.starts[:, None], columns, columns + self.length)


def shared_opening(
    input_ids: torch.LongTensor,
    attention_mask: torch.Tensor,
    labels: torch.Tensor | None,
    placeholder_mask: torch.BoolTensor | None,
    minimum: int = MIN_OPENING_TOKENS,
) -> SharedOpening | None:
    """The opening that every row of `input_ids [B, S]` shares, or `None` when shorter than `minimum`.

    A row's attended tokens must be contiguous (left or right padding only). The opening holds no placeholder,
    no label, and leaves every row at least one token; the token right after it carries no label either (the
    opening's last position, which would predict it, is not recomputed).
    """
    mask = attention_mask.bool()
    lengths = mask.sum(dim=1)
    starts = (mask.long().cumsum(dim=1) == 0).sum(dim=1)
    width = int(lengths.min())
    if width <= minimum:
        return None
    columns = torch.arange(input_ids.shape[1], device=input_ids.device)
    contiguous = (columns >= starts[:, None]) & (columns < (starts + lengths)[:, None])
    if not torch.equal(contiguous, mask):
        return None
    index = starts[:, None] + torch.arange(width, device=input_ids.device)
    tokens = input_ids.gather(1, index)
    usable = (tokens == tokens[:1]).all(dim=0)
    if placeholder_mask is not None:
        usable &= ~placeholder_mask.gather(1, index).any(dim=0)
    if labels is not None:
        unlabelled = (labels.gather(1, index) == IGNORE_INDEX).all(dim=0)
        # the token after the opening is predicted from the opening's last position: it must be unlabelled too
        usable &= torch.cat([unlabelled[1:], unlabelled.new_zeros(1)]) & unlabelled
    usable[width - 1] = False  # every row keeps a token to run on
    length = int(usable.long().cumprod(dim=0).sum())
    if length < minimum:
        return None
    return SharedOpening(tokens=tokens[0, :length], starts=starts)


def cache_argument(backbone: nn.Module) -> str:
    """The forward argument that takes a `Cache`: `cache` in recent transformers releases (5.27 warns that
    `past_key_values` goes away), `past_key_values` in older ones."""
    return "cache" if "cache" in inspect.signature(backbone.forward).parameters else "past_key_values"


def can_cache_opening(backbone: nn.Module, activation_checkpointing: bool, extra_inputs: set[str]) -> bool:
    """Whether an opening's cached keys and values give this backbone's uncached logits (see the module doc)."""
    config = getattr(backbone, "config", None)
    if getattr(config, "model_type", None) not in CACHEABLE_MODEL_TYPES or activation_checkpointing:
        return False
    if extra_inputs - _PASSED_THROUGH:  # the caller's own cache, use_cache or images
        return False
    return not any(parameter.requires_grad for parameter in backbone.parameters())


class OpeningCache:
    """Keys and values of the openings a backbone has seen, `maxsize` of them, least recently used dropped.

    A memo for one frozen backbone: an entry is keyed by the opening's tokens, the embeddings' dtype and device
    and the autocast state, never by the weights, so `clear()` after changing the backbone's weights in place.
    """

    def __init__(self, maxsize: int = 8) -> None:
        self.maxsize = maxsize
        self._entries: OrderedDict[tuple, list[tuple[torch.Tensor, torch.Tensor]]] = OrderedDict()

    def clear(self) -> None:
        self._entries.clear()

    def __len__(self) -> int:
        return len(self._entries)

    def lengths(self) -> list[int]:
        """The token count of each memoised opening, least recently used first."""
        return [len(key[0]) for key in self._entries]

    @torch.no_grad()
    def past_key_values(
        self, backbone: nn.Module, opening_embeds: torch.Tensor, tokens: torch.LongTensor, batch: int
    ) -> DynamicCache:
        """A fresh `DynamicCache` of the opening (`opening_embeds [L, D]`) for a batch of `batch` rows.

        Fresh on every call: the backbone appends the rest's keys to it in place.
        """
        device = opening_embeds.device
        key = (
            tuple(tokens.tolist()),
            opening_embeds.dtype,
            str(device),
            torch.is_autocast_enabled(device.type),
        )
        layers = self._entries.get(key)
        if layers is None:
            positions = torch.arange(tokens.numel(), device=device)[None]
            output = backbone(
                inputs_embeds=opening_embeds[None], position_ids=positions, use_cache=True, logits_to_keep=1
            )
            cache = output.cache if "cache" in output else output.past_key_values
            layers = [(layer.keys.detach(), layer.values.detach()) for layer in cache.layers]
            self._entries[key] = layers
            while len(self._entries) > self.maxsize:
                self._entries.popitem(last=False)
        self._entries.move_to_end(key)
        return DynamicCache(
            ddp_cache_data=[(k.expand(batch, -1, -1, -1), v.expand(batch, -1, -1, -1)) for k, v in layers]
        )
