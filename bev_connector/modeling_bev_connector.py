"""The BEV-injection connector: the only trained part of a BEV-injected LLM (the paper's §III; docs/connector.md).

Pipeline for a batch `bev [B, A, T, C, H, W]` (agent 0 is the ego), `poses [B, A, T, 6]`, `agent_mask [B, A]`:

1. temporal fusion per agent: the window's frames are aligned into the agent's own current frame with its own
   poses (`geometry.warp_bev`), then every cell of the current frame attends to the same cell across the window
   (BEVFormer's temporal self-attention, per cell, generalised to `T` frames);
2. every helper's fused map is warped into the ego frame at time `t`, with its valid-area mask;
3. `concat(ego, warped helpers, their valid masks)` -> Conv3x3 + GroupNorm + ReLU -> `B_agg` (ConvFuser shape);
4. an instruction-aware Q-Former (`transformers.InstructBlipQFormerModel`) distils `B_agg` into `N_q` tokens
   `F_bev`: learned queries and instruction tokens share self-attention, only the queries cross-attend to the
   BEV patches;
5. ego tokens `F_ego` (the ego's fused map pooled to `g x g`), `F'_ego = F_ego + CrossAttn(F_ego, F_bev)`;
6. `[F'_ego; F_bev]` is projected to the LLM's hidden size.
"""

from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn
from transformers import (
    AutoConfig,
    AutoModel,
    InstructBlipQFormerConfig,
    InstructBlipQFormerModel,
    PreTrainedModel,
)
from transformers import initialization as init
from transformers.utils import ModelOutput

from . import geometry
from .configuration_bev_connector import BevConnectorConfig
from .link_geometry import LINK_CHANNELS, LINK_POINTS, link_maps, rsu_in_agent_frame, sample_along_link

__all__ = [
    "BevConnectorOutput",
    "BevInjectionConnectorPreTrainedModel",
    "BevInjectionConnector",
    "component_parameter_counts",
    "check_connector_source",
]

# What `huggingface_hub` accepts as a repo id: `name` or `namespace/name`, word characters, `-` and `.`.
_HUB_ID = re.compile(r"^(?:[\w.-]+/)?[\w.-]+$")
_NOT_FINITE_SHOWN = 5  # tensors named in a non-finite-weights error


def looks_like_local_path(source: str) -> bool:
    """Whether `source` can only mean a local path: it starts with `./`, `../`, `/` or `~`, or it holds an OS
    separator and is not a `namespace/name` Hub id (`a/b/c`, `a\\b`, `x/`)."""
    if source in (".", "..") or source.startswith(("./", "../", "/", "~", ".\\", "..\\")):
        return True
    separators = {os.sep, "/"} | ({os.altsep} if os.altsep else set())
    if not any(sep in source for sep in separators):
        return False  # a bare name: a Hub id without a namespace
    return os.sep != "/" and os.sep in source or not _HUB_ID.match(source) or ".." in source or "--" in source


def check_connector_source(source: str | os.PathLike[str]) -> str:
    """`source` as a string, with `~` expanded; a `ValueError` at once when it is a local-looking path (see
    `looks_like_local_path`) that does not exist, so that no Hub request is made for it."""
    path = os.fspath(source)
    expanded = os.path.expanduser(path)
    if os.path.exists(expanded):
        return expanded
    if looks_like_local_path(path):
        raise ValueError(
            f"connector folder {path!r} does not exist (a local path, so the Hub was not asked; a Hub id has "
            "the form 'namespace/name')"
        )
    return path


def _weights_file(source: str) -> str:
    """The connector's weights file inside a local folder (or the source itself, for a Hub id), for messages."""
    for name in ("model.safetensors", "model.safetensors.index.json"):
        if os.path.isfile(os.path.join(source, name)):
            return os.path.join(source, name)
    return source


@dataclass
class BevConnectorOutput(ModelOutput):
    """Output of [`BevInjectionConnector`].

    Args:
        inputs_embeds (`torch.FloatTensor` of shape `[B, N_inj, llm_hidden_size]`):
            The tokens to inject into the LLM, `[F'_ego; F_bev]` with `N_inj = g*g + N_q`, or `[F'_ego; F_bev;
            F_link]` with `N_inj = g*g + N_q + 1` when the connector draws the link (`use_link_geometry`).
        attention_mask (`torch.LongTensor` of shape `[B, N_inj]`):
            Ones: every injected token is attended to.
        ego_tokens (`torch.FloatTensor` of shape `[B, g*g, llm_hidden_size]`):
            `F'_ego`, projected (the first `g*g` rows of `inputs_embeds`).
        bev_tokens (`torch.FloatTensor` of shape `[B, N_q, llm_hidden_size]`):
            `F_bev`, projected (the `N_q` rows of `inputs_embeds` after the ego tokens).
        link_tokens (`torch.FloatTensor` of shape `[B, 1, llm_hidden_size]`, *optional*):
            `F_link`, projected (the row of `inputs_embeds` after the BEV tokens), with `use_link_geometry`.
        readout_tokens (`torch.FloatTensor` of shape `[B, 1, llm_hidden_size]`, *optional*):
            `F_read` (the last row of `inputs_embeds`), with `use_readout_token`.
        readout_logits (`torch.FloatTensor` of shape `[B, num_readout_tasks]`, *optional*):
            The connector's own logit per task, which `F_read` embeds, with `use_readout_token`.
        readout_task_logits (`torch.FloatTensor` of shape `[B, num_readout_tasks]`, *optional*):
            The task classifier's logits from the instruction, with `readout_asked_task`.
        aggregated_bev (`torch.FloatTensor` of shape `[B, aggregator_channels, H, W]`):
            `B_agg`, the fused multi-agent map in the ego frame (for inspection and plots).
    """

    inputs_embeds: torch.FloatTensor | None = None
    attention_mask: torch.LongTensor | None = None
    ego_tokens: torch.FloatTensor | None = None
    bev_tokens: torch.FloatTensor | None = None
    aggregated_bev: torch.FloatTensor | None = None
    link_tokens: torch.FloatTensor | None = None
    readout_tokens: torch.FloatTensor | None = None
    readout_logits: torch.FloatTensor | None = None
    readout_task_logits: torch.FloatTensor | None = None


def planar_sincos_embedding(rows: int, cols: int, dim: int, *, device, dtype) -> torch.Tensor:
    """Fixed 2-D sine-cosine position embedding of a `rows x cols` grid (row-major), `[rows*cols, dim]`.

    A quarter of the channels each holds sin/cos of the row and of the column index at geometric frequencies;
    channels left over when `dim` is not a multiple of 4 are zero. Parameter-free, so it costs nothing in the
    budget and does not depend on the map size it was trained with.
    """
    quarter = dim // 4
    omega = 1.0 / (10000.0 ** (torch.arange(quarter, device=device, dtype=torch.float32) / max(quarter, 1)))
    row_index, col_index = torch.meshgrid(
        torch.arange(rows, device=device, dtype=torch.float32),
        torch.arange(cols, device=device, dtype=torch.float32),
        indexing="ij",
    )
    row_angles = row_index.reshape(-1, 1) * omega
    col_angles = col_index.reshape(-1, 1) * omega
    parts = [row_angles.sin(), row_angles.cos(), col_angles.sin(), col_angles.cos()]
    embedding = torch.cat(parts, dim=-1)
    embedding = F.pad(embedding, (0, dim - embedding.shape[-1]))
    return embedding.to(dtype)


def _near_square_factors(n: int) -> tuple[int, int]:
    """`(rows, cols)` with `rows * cols = n` and `rows <= cols` as close as possible."""
    rows = int(math.isqrt(n))
    while n % rows:
        rows -= 1
    return rows, n // rows


def _group_count(channels: int) -> int:
    """GroupNorm groups: 8 where they divide the channels, else the largest of 4, 2, 1 that does."""
    return next(groups for groups in (8, 4, 2, 1) if channels % groups == 0)


class FanInScaledLinear(nn.Linear):
    """A linear map initialised with std `1/sqrt(fan_in)` (LeCun normal) instead of `initializer_range`.

    Used where BEV content enters a token and is added to a unit-scale position embedding: with N(0, 0.02) weights
    and a small fan-in the content would start ~10x below the position embedding and the tokens would barely
    depend on the maps.
    """


class FanInScaledConv2d(nn.Conv2d):
    """A convolution initialised with std `1/sqrt(fan_in)`, for the same reason as `FanInScaledLinear`."""


class ZeroInitLinear(nn.Linear):
    """A linear map initialised to zero (weight and bias): a conditioning branch that starts switched off."""


class TemporalSelfAttention(nn.Module):
    """Per-cell temporal self-attention over the aligned window (BEVFormer TSA generalised to `T` frames).

    Each cell of the current frame (the query) attends, with `temporal_num_heads` heads, to the same cell of every
    frame of the window (keys/values), frames told apart by a learned frame embedding. Cells that fell outside a
    past map after alignment (valid < 0.5) are not attended to; the current frame always is. Output:
    `LayerNorm(current + attention)` per cell.

    Per cell rather than deformable: at 10 Hz and 2 m cells a vehicle moves less than a cell between frames, and
    the ConvFuser and Q-Former that follow see neighbourhoods. Written out on the channel-first maps rather than
    with `nn.MultiheadAttention` over `N*H*W` length-`T` sequences: the same function (checked in the tests), 2-4x
    faster forward and backward on CPU, without copying the window into a sequence layout.
    """

    def __init__(self, config: BevConnectorConfig) -> None:
        super().__init__()
        channels = config.bev_channels
        self.num_heads = config.temporal_num_heads
        self.frame_embedding = nn.Parameter(torch.zeros(config.num_frames, channels))
        self.query = nn.Linear(channels, channels)
        self.key = nn.Linear(channels, channels)
        self.value = nn.Linear(channels, channels)
        self.output = nn.Linear(channels, channels)
        self.attention_dropout = nn.Dropout(config.dropout)
        self.norm = nn.LayerNorm(channels)

    def forward(self, frames: torch.Tensor, valid: torch.Tensor, current: int) -> torch.Tensor:
        """Fuse a window of aligned maps.

        Args:
            frames: `[N, T, C, H, W]`, every frame already aligned into the current frame's grid.
            valid: `[N, T, 1, H, W]`, where each aligned frame has data (1 for the current frame).
            current: index of the current frame in the window.

        Returns:
            `[N, C, H, W]`, the fused current map.
        """
        n, t, c, h, w = frames.shape
        heads, head_dim = self.num_heads, c // self.num_heads
        # Channel-first throughout (the maps' own layout): the linear maps are batched matmuls over the cells,
        # so no [N*H*W, T, C] copy of the window is made.
        cells = frames.reshape(n, t, c, h * w)
        tokens = cells + self.frame_embedding.to(cells.dtype)[None, :, :, None]

        def project(linear: nn.Linear, x: torch.Tensor) -> torch.Tensor:
            """`[..., C, S]` -> `[..., C, S]`: the linear map on every cell, as one batched matmul-add."""
            flat = x.reshape(-1, c, x.shape[-1])
            weight = linear.weight.to(x.dtype).expand(flat.shape[0], c, c)
            bias = linear.bias.to(x.dtype)[None, :, None].expand(flat.shape[0], c, 1)
            return torch.baddbmm(bias, weight, flat).view(x.shape)

        query = project(self.query, tokens[:, current]).view(n, 1, heads, head_dim, h * w)
        key = project(self.key, tokens).view(n, t, heads, head_dim, h * w)
        value = project(self.value, tokens).view(n, t, heads, head_dim, h * w)
        logits = (query * key).sum(3) * head_dim**-0.5  # [N, T, heads, H*W]
        ignore = valid.reshape(n, t, 1, h * w) < 0.5
        ignore[:, current] = False
        weights = self.attention_dropout(logits.masked_fill(ignore, float("-inf")).softmax(dim=1))
        attended = (weights.unsqueeze(3) * value).sum(1).reshape(n, c, h * w)
        fused = cells[:, current] + project(self.output, attended)  # [N, C, H*W]
        # LayerNorm over the channels of each cell.
        normed = F.layer_norm(fused.transpose(1, 2), (c,), self.norm.weight, self.norm.bias, self.norm.eps)
        return normed.transpose(1, 2).reshape(n, c, h, w)


def max_fuse(
    warped: torch.Tensor, valid: torch.Tensor, present: torch.Tensor, slots: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """F-Cooper's maxout fusion of the helpers' maps, over the helpers that are present and cover each cell.

    Args:
        warped: `[B, A-1, C, H, W]` helper maps in the ego frame (`A-1` may be 0).
        valid: `[B, A-1, 1, H, W]` 1 where a helper's map covers the cell.
        present: `[B, A-1]` bool, True where the helper's data is present.
        slots: helper slots of the configuration (`max_agents - 1`), which scales the coverage.

    Returns:
        `pooled [B, C, H, W]` (0 where no helper covers the cell) and `coverage [B, 1, H, W]`, the number of
        helpers covering each cell divided by `slots`.
    """
    b, _, c, h, w = warped.shape
    covers = (valid > 0.5) & present[:, :, None, None, None]  # [B, A-1, 1, H, W]
    if covers.shape[1] == 0:
        return warped.new_zeros(b, c, h, w), warped.new_zeros(b, 1, h, w)
    pooled = warped.masked_fill(~covers, float("-inf")).amax(dim=1)
    # where no helper covers a cell, -inf would poison the convolution and its gradient: exact zeros instead
    pooled = torch.where(covers.any(dim=1), pooled, torch.zeros((), dtype=warped.dtype, device=warped.device))
    coverage = covers.sum(dim=1).to(warped.dtype) / slots
    return pooled, coverage


class ConvFuser(nn.Module):
    """Conv3x3 + GroupNorm + ReLU over the channel-concatenated agent maps (BEVFusion's ConvFuser shape).

    GroupNorm rather than BatchNorm: batches are small and train/eval behave the same.
    """

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(in_channels, out_channels, kernel_size=3, padding=1, bias=False)
        self.norm = nn.GroupNorm(_group_count(out_channels), out_channels)

    def forward(self, stacked: torch.Tensor) -> torch.Tensor:
        """`[B, in_channels, H, W]` -> `B_agg [B, out_channels, H, W]`."""
        return F.relu(self.norm(self.conv(stacked)))


class InstructionAwareQFormer(nn.Module):
    """InstructBLIP's Q-Former over the aggregated BEV map, with the instruction given as LLM embeddings.

    The BEV map is cut into `p x p` patches (a strided convolution), given a fixed 2-D position embedding and
    normalised: these are the Q-Former's encoder states. The instruction arrives as the frozen LLM's own input
    embeddings `[B, L, llm_hidden_size]`; a LayerNorm + Linear brings them to the Q-Former width and they are fed
    as the Q-Former's text stream. The Q-Former's word-embedding table is replaced by an identity (its
    `set_input_embeddings`), so it has no vocabulary and the connector does not depend on any tokenizer; its
    position table (`max_instruction_tokens`) and embedding LayerNorm are kept. Queries and instruction share
    self-attention; only the `N_q` queries cross-attend to the BEV (InstructBLIP's `query_length`). The first
    `N_q` outputs are the BEV tokens.
    """

    def __init__(self, config: BevConnectorConfig) -> None:
        super().__init__()
        width = config.qformer_hidden_size
        self.patch_size = config.bev_patch_size
        self.patch_embedding = FanInScaledConv2d(
            config.aggregator_channels, width, kernel_size=config.bev_patch_size, stride=config.bev_patch_size
        )
        self.patch_norm = nn.LayerNorm(width)
        self.query_tokens = nn.Parameter(torch.zeros(1, config.num_query_tokens, width))
        self.instruction_projection = nn.Sequential(
            nn.LayerNorm(config.llm_hidden_size), nn.Linear(config.llm_hidden_size, width)
        )
        qformer_config = InstructBlipQFormerConfig(
            vocab_size=1,  # replaced by an identity below
            hidden_size=width,
            num_hidden_layers=config.qformer_num_hidden_layers,
            num_attention_heads=config.qformer_num_attention_heads,
            intermediate_size=config.qformer_intermediate_size,
            hidden_dropout_prob=config.dropout,
            attention_probs_dropout_prob=config.dropout,
            max_position_embeddings=config.max_instruction_tokens,
            cross_attention_frequency=config.qformer_cross_attention_frequency,
            encoder_hidden_size=width,
            initializer_range=config.initializer_range,
            pad_token_id=0,
        )
        self.qformer = InstructBlipQFormerModel(qformer_config)
        # The text stream takes projected LLM embeddings: the Q-Former's "input_ids" are those embeddings.
        self.qformer.set_input_embeddings(nn.Identity())
        _drop_unreachable_text_feed_forward(self.qformer)

    def bev_states(self, aggregated: torch.Tensor) -> torch.Tensor:
        """`B_agg [B, C_agg, H, W]` -> BEV tokens `[B, (H/p)*(W/p), D_q]` (row-major patches)."""
        patches = self.patch_embedding(aggregated)  # [B, D_q, H/p, W/p]
        b, d, rows, cols = patches.shape
        tokens = patches.flatten(2).transpose(1, 2)
        position = planar_sincos_embedding(rows, cols, d, device=tokens.device, dtype=tokens.dtype)
        return self.patch_norm(tokens + position)

    def forward(
        self,
        aggregated: torch.Tensor,
        instruction_embeds: torch.Tensor | None,
        instruction_mask: torch.Tensor | None,
    ) -> torch.Tensor:
        """Distil `B_agg [B, C_agg, H, W]` into `F_bev [B, N_q, D_q]`, guided by the instruction if given."""
        encoder_states = self.bev_states(aggregated)
        batch = aggregated.shape[0]
        queries = self.query_tokens.expand(batch, -1, -1).to(encoder_states.dtype)
        num_queries = queries.shape[1]
        if instruction_embeds is None:
            text, attention_mask = None, None
        else:
            text = self.instruction_projection(instruction_embeds.to(encoder_states.dtype))
            if instruction_mask is None:
                instruction_mask = torch.ones(text.shape[:2], dtype=torch.long, device=text.device)
            query_mask = torch.ones(batch, num_queries, dtype=torch.long, device=text.device)
            attention_mask = torch.cat(
                [query_mask, instruction_mask.to(device=text.device, dtype=torch.long)], 1
            )
        output = self.qformer(
            input_ids=text,
            attention_mask=attention_mask,
            query_embeds=queries,
            encoder_hidden_states=encoder_states,
        )
        return output.last_hidden_state[:, :num_queries]


def _drop_unreachable_text_feed_forward(qformer: InstructBlipQFormerModel) -> None:
    """Remove the last layer's text-stream feed-forward: only the first `N_q` (query) outputs are kept, so its
    output never reaches the connector's output. Left in place it would be a block of parameters that never get
    a gradient (dead weight in the budget, and an error under DistributedDataParallel without
    `find_unused_parameters`). The layer's text tokens then leave the last layer as they left its attention;
    `tests/test_connector.py` checks that the query outputs are unchanged."""
    last = qformer.encoder.layer[-1]
    del last.intermediate, last.output
    # A plain function in the instance dict shadows the class's method (`self.feed_forward_chunk` in forward).
    last.feed_forward_chunk = _text_passthrough


def _text_passthrough(hidden_states: torch.Tensor) -> torch.Tensor:
    return hidden_states


class PooledBevTokens(nn.Module):
    """The "w/o Q-Former" ablation: `B_agg` average-pooled to `N_q` cells (a near-square grid) and projected.

    The instruction does not shape these tokens.
    """

    def __init__(self, config: BevConnectorConfig) -> None:
        super().__init__()
        self.grid = _near_square_factors(config.num_query_tokens)
        self.projection = FanInScaledLinear(config.aggregator_channels, config.qformer_hidden_size)
        self.norm = nn.LayerNorm(config.qformer_hidden_size)

    def forward(self, aggregated: torch.Tensor) -> torch.Tensor:
        """`B_agg [B, C_agg, H, W]` -> `[B, N_q, D_q]`."""
        pooled = F.adaptive_avg_pool2d(aggregated, self.grid).flatten(2).transpose(1, 2)
        tokens = self.projection(pooled)
        position = planar_sincos_embedding(
            *self.grid, tokens.shape[-1], device=tokens.device, dtype=tokens.dtype
        )
        return self.norm(tokens + position)


class EgoTokens(nn.Module):
    """`F_ego`: the ego's fused BEV map pooled to a `g x g` grid, projected to the Q-Former width."""

    def __init__(self, config: BevConnectorConfig) -> None:
        super().__init__()
        self.grid = config.ego_token_grid
        self.projection = FanInScaledLinear(config.bev_channels, config.qformer_hidden_size)
        self.norm = nn.LayerNorm(config.qformer_hidden_size)

    def forward(self, ego_bev: torch.Tensor) -> torch.Tensor:
        """`[B, C, H, W]` -> `[B, g*g, D_q]` (row-major: row 0 is the far front)."""
        pooled = F.adaptive_avg_pool2d(ego_bev, self.grid).flatten(2).transpose(1, 2)
        tokens = self.projection(pooled)
        position = planar_sincos_embedding(
            self.grid, self.grid, tokens.shape[-1], device=tokens.device, dtype=tokens.dtype
        )
        return self.norm(tokens + position)


class LinkToken(nn.Module):
    """`F_link`: the aggregated map read along the ego -> RSU segment, as one token.

    `B_agg` is sampled at `LINK_POINTS` points evenly spaced on the segment (bilinear, zero off the grid); the
    samples, in order from the ego outwards, and the segment's length over `bev_range_m` are projected to the
    Q-Former width. Pooling or attention over the whole map averages the few cells the line of sight crosses with
    every other cell; this token reads exactly those cells, which decide LoS and an imminent blockage.

    With `instruction_aware_link_token` the normalised token is modulated by the instruction (FiLM):
    `F_link * (1 + gamma) + beta`, with `[gamma; beta]` a linear map of the instruction's mean LLM embedding,
    initialised to zero so the token starts as it would be without it. The token then depends on the question,
    so it can carry the asked task's answer along one direction.
    """

    def __init__(self, config: BevConnectorConfig) -> None:
        super().__init__()
        self.bev_range_m = config.bev_range_m
        self.projection = FanInScaledLinear(
            LINK_POINTS * config.aggregator_channels + 1, config.qformer_hidden_size
        )
        self.norm = nn.LayerNorm(config.qformer_hidden_size)
        self.instruction_film = (
            nn.Sequential(
                nn.LayerNorm(config.llm_hidden_size),
                ZeroInitLinear(config.llm_hidden_size, 2 * config.qformer_hidden_size),
            )
            if config.instruction_aware_link_token
            else None
        )

    def forward(
        self,
        aggregated: torch.Tensor,
        rsu_xy: torch.Tensor,
        instruction_embeds: torch.Tensor | None = None,
        instruction_mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """`B_agg [B, C_agg, H, W]` and the RSU in the ego frame `[B, 2]` -> `[B, 1, D_q]`.

        `instruction_embeds [B, L, llm_hidden_size]` and `instruction_mask [B, L]` modulate the token when the
        config asks for it; without an instruction the token is left as it is.
        """
        samples = sample_along_link(aggregated, rsu_xy, LINK_POINTS, self.bev_range_m)
        length = rsu_xy.norm(dim=-1, keepdim=True) / self.bev_range_m
        features = torch.cat([samples.flatten(1), length.to(samples.dtype)], dim=1)
        token = self.norm(self.projection(features))
        if self.instruction_film is not None and instruction_embeds is not None:
            mean = masked_token_mean(instruction_embeds.to(token.dtype), instruction_mask)
            gamma, beta = self.instruction_film(mean).chunk(2, dim=-1)
            token = token * (1.0 + gamma) + beta
        return token[:, None]


class EgoCrossAttention(nn.Module):
    """`F'_ego = F_ego + CrossAttn(F_ego, F_bev)` (pre-norm multi-head attention)."""

    def __init__(self, config: BevConnectorConfig) -> None:
        super().__init__()
        width = config.qformer_hidden_size
        self.query_norm = nn.LayerNorm(width)
        self.key_norm = nn.LayerNorm(width)
        self.attention = nn.MultiheadAttention(
            width, config.qformer_num_attention_heads, dropout=config.dropout, batch_first=True
        )

    def forward(self, ego_tokens: torch.Tensor, bev_tokens: torch.Tensor) -> torch.Tensor:
        """`[B, g*g, D_q]`, `[B, N_q, D_q]` -> `[B, g*g, D_q]`.

        The attention is written out on `nn.MultiheadAttention`'s own parameters (so saved connectors keep their
        tensor names) instead of calling its forward: there, the kernels chosen for the in-projection of the
        transposed, non-contiguous query depend on whether the weights require grad, so a frozen, reloaded
        connector differed from the trainable one it was saved from by up to ~3e-7. Here every projection is
        one `addmm` over contiguous `[B*L, D_q]` rows, whatever `requires_grad` is: reloads are bit-exact.
        """
        attention = self.attention
        batch, num_queries, width = ego_tokens.shape
        heads = attention.num_heads
        w_q, w_k, w_v = attention.in_proj_weight.chunk(3)
        b_q, b_k, b_v = attention.in_proj_bias.chunk(3)

        def project(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
            """`[B, L, D_q]` -> `[B, heads, L, D_q / heads]`."""
            rows = F.linear(x.reshape(-1, width), weight, bias)
            return rows.view(batch, -1, heads, width // heads).transpose(1, 2)

        keys = self.key_norm(bev_tokens)
        attended = F.scaled_dot_product_attention(
            project(self.query_norm(ego_tokens), w_q, b_q),
            project(keys, w_k, b_k),
            project(keys, w_v, b_v),
            dropout_p=attention.dropout if self.training else 0.0,
        )  # [B, heads, g*g, D_q / heads]
        attended = attended.transpose(1, 2).reshape(batch * num_queries, width)
        out = F.linear(attended, attention.out_proj.weight, attention.out_proj.bias)
        return ego_tokens + out.view(batch, num_queries, width)


def masked_token_mean(tokens: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    """`tokens [B, L, D]`, `mask [B, L]` (1 real, 0 padding; None: all real) -> `[B, D]` mean over the real
    tokens; zeros for a row without any."""
    if mask is None:
        return tokens.mean(1)
    weights = mask.to(device=tokens.device, dtype=tokens.dtype)[..., None]
    return (tokens * weights).sum(1) / weights.sum(1).clamp_min(1.0)


def token_summary(
    ego_tokens: torch.Tensor, bev_tokens: torch.Tensor, link_tokens: torch.Tensor | None
) -> torch.Tensor:
    """`[mean F'_ego; mean F_bev (; F_link)]`: `[B, g*g, D]`, `[B, N_q, D]`, `[B, 1, D]` or None -> `[B, 2D or 3D]`,
    what the readout token and the training recipe's `LabelProbe` read."""
    parts = [ego_tokens.mean(1), bev_tokens.mean(1)]
    if link_tokens is not None:
        parts.append(link_tokens[:, 0])
    return torch.cat(parts, dim=-1)


class ReadoutToken(nn.Module):
    """`F_read`: the connector's own logit for every task, embedded as one more token.

    The logits are a linear read-out of `[mean F'_ego; mean F_bev; F_link]` (the projected tokens, normalised
    without learned weights: the input of the training recipe's `LabelProbe`, which trains them). The token is
    `W tanh(logits) + b`, with `W` and `b` at the element scale of the LLM's input embeddings, so each task's
    verdict sits along its own fixed direction of one token. The LLM still has to tell from the question which
    direction to read, as it does for LoS against availability; it no longer has to find the verdict in whichever
    of the other tokens the connector happened to put it.

    With `readout_asked_task` the token is `w * sum_k p_k tanh(logit_k) + b` instead: `p = softmax` of a linear
    task classifier on the mean and the channel-wise max of the instruction's LLM embeddings (each normalised
    without learned weights), so the asked task's verdict lies along the one direction `w` for every question.
    """

    def __init__(self, config: BevConnectorConfig) -> None:
        super().__init__()
        width = config.llm_hidden_size * (3 if config.use_link_geometry else 2)
        self.norm = nn.LayerNorm(width, elementwise_affine=False)
        self.logits = nn.Linear(width, config.num_readout_tasks)
        self.task_classifier = None
        if config.readout_asked_task:
            self.task_norm = nn.LayerNorm(config.llm_hidden_size, elementwise_affine=False)
            self.task_classifier = nn.Linear(2 * config.llm_hidden_size, config.num_readout_tasks)
        self.embedding = ReadoutEmbedding(
            1 if config.readout_asked_task else config.num_readout_tasks, config.llm_hidden_size
        )

    def forward(
        self,
        ego_tokens: torch.Tensor,
        bev_tokens: torch.Tensor,
        link_tokens: torch.Tensor | None,
        instruction_embeds: torch.Tensor | None = None,
        instruction_mask: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """`F'_ego [B, g*g, D]`, `F_bev [B, N_q, D]`, `F_link [B, 1, D]` or None, and with `readout_asked_task`
        the instruction `[B, L, D]` + mask `[B, L]` -> `(F_read [B, 1, D], logits [B, T], task_logits [B, T] or
        None)`."""
        logits = self.logits(self.norm(token_summary(ego_tokens, bev_tokens, link_tokens)))
        if self.task_classifier is None:
            return self.embedding(torch.tanh(logits))[:, None], logits, None
        if instruction_embeds is None:
            raise ValueError(
                "readout_asked_task=True picks the verdict from the instruction: pass instruction_embeds "
                "[B, L, llm_hidden_size] (input_ids with the instruction, or instruction_input_ids)"
            )
        text = self.task_norm(instruction_embeds.to(logits.dtype))  # [B, L, D]
        mean = masked_token_mean(text, instruction_mask)
        # the max picks out the words that name the task, which a shared prompt dilutes in the mean
        if instruction_mask is None:
            peak = text.amax(1)
        else:
            real = instruction_mask.to(device=text.device).bool()[..., None]  # [B, L, 1]
            peak = text.masked_fill(~real, float("-inf")).amax(1)
            peak = torch.where(real.any(1), peak, 0.0)  # a row without instruction tokens: zeros, as its mean
        task_logits = self.task_classifier(torch.cat([mean, peak], dim=-1))
        verdict = (task_logits.softmax(-1) * torch.tanh(logits)).sum(-1, keepdim=True)  # [B, 1]
        return self.embedding(verdict)[:, None], logits, task_logits


class ReadoutEmbedding(nn.Linear):
    """`[B, T] -> [B, D]`; weight and bias drawn at the LLM's embedding scale (`_init_weights`)."""


class OutputScaleLayerNorm(nn.LayerNorm):
    """LayerNorm whose per-channel weight is initialised to `target_embedding_std` instead of 1."""

    def __init__(self, hidden_size: int, target_embedding_std: float) -> None:
        super().__init__(hidden_size)
        self.target_embedding_std = target_embedding_std


class TokenProjection(nn.Module):
    """Q-Former width -> LLM hidden size: Linear-GELU-Linear, then a LayerNorm whose learned per-channel scale
    starts at `target_embedding_std`, so the injected tokens start at the element scale of the LLM's own
    input embeddings (per-token RMS ≈ `target_embedding_std`)."""

    def __init__(self, config: BevConnectorConfig) -> None:
        super().__init__()
        width = config.qformer_hidden_size
        self.mlp = nn.Sequential(nn.Linear(width, width), nn.GELU(), nn.Linear(width, config.llm_hidden_size))
        self.output_norm = OutputScaleLayerNorm(config.llm_hidden_size, config.target_embedding_std)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        """`[B, N, D_q]` -> `[B, N, llm_hidden_size]`."""
        return self.output_norm(self.mlp(tokens))


class BevInjectionConnectorPreTrainedModel(PreTrainedModel):
    """Weight initialisation and loading/saving for the connector."""

    config_class = BevConnectorConfig
    config: BevConnectorConfig
    base_model_prefix = "bev_connector"
    main_input_name = "bev"
    supports_gradient_checkpointing = False

    @classmethod
    def from_pretrained(
        cls, pretrained_model_name_or_path: str | os.PathLike[str], *model_args: Any, **kwargs: Any
    ):
        """`PreTrainedModel.from_pretrained`, strict: a connector loads whole and finite, or not at all.

        transformers re-initialises a weight missing from the file, drops an unexpected one, and only warns;
        for the one trained part of the model that would be a silently different model. Here each of these is
        a `ValueError` naming the tensors: missing, unexpected or mismatched tensors, NaN or infinite weights, and
        a weights file that cannot be read (naming the file). A local-looking path that does not exist fails at
        once, without a Hub request (`check_connector_source`); a bad `config.json` names the file and the field
        (`BevConnectorConfig`). `output_loading_info=True` still returns `(model, info)`.
        """
        source = check_connector_source(pretrained_model_name_or_path)
        return_info = kwargs.pop("output_loading_info", False)
        ignore_mismatched_sizes = kwargs.pop("ignore_mismatched_sizes", False)
        try:
            # transformers' own switch lets the load finish, so that the mismatches are reported below, by name
            model, info = super().from_pretrained(
                source, *model_args, output_loading_info=True, ignore_mismatched_sizes=True, **kwargs
            )
        except Exception as error:
            # safetensors' own errors (a truncated or garbled file) name no file
            if type(error).__name__ == "SafetensorError" or "safetensors" in type(error).__module__:
                raise ValueError(
                    f"{_weights_file(source)}: not a readable safetensors file, truncated or corrupt "
                    f"({type(error).__name__}: {error})"
                ) from error
            raise
        problems = []
        for kind in ("missing_keys", "unexpected_keys"):
            if info.get(kind):
                problems.append(f"{kind.split('_')[0]} tensors {sorted(info[kind])}")
        if info.get("mismatched_keys") and not ignore_mismatched_sizes:
            shapes = [
                f"{name} (file {list(saved)}, connector {list(expected)})"
                for name, saved, expected in sorted(info["mismatched_keys"], key=lambda item: item[0])
            ]
            problems.append(f"tensors of another shape: {', '.join(shapes)}")
        if info.get("error_msgs"):
            problems.append("; ".join(info["error_msgs"]))
        if problems:
            raise ValueError(
                f"{_weights_file(source)} does not match the connector its config.json describes: "
                f"{'; '.join(problems)} (a damaged file, or saved with other component switches?)"
            )
        not_finite = [
            name
            for name, tensor in model.state_dict().items()
            if tensor.is_floating_point() and not bool(torch.isfinite(tensor).all())
        ]
        if not_finite:
            shown = ", ".join(not_finite[:_NOT_FINITE_SHOWN])
            more = (
                f" and {len(not_finite) - _NOT_FINITE_SHOWN} more"
                if len(not_finite) > _NOT_FINITE_SHOWN
                else ""
            )
            raise ValueError(f"{_weights_file(source)} holds NaN or infinite weights in {shown}{more}")
        return (model, info) if return_info else model

    @torch.no_grad()
    def _init_weights(self, module: nn.Module) -> None:
        """Linear/conv weights ~ N(0, initializer_range) (BEV-content projections: N(0, 1/fan_in)), norms at
        identity, plus the connector's own tensors."""
        super()._init_weights(module)
        std = self.config.initializer_range
        if isinstance(module, TemporalSelfAttention):
            init.normal_(module.frame_embedding, mean=0.0, std=std)
        elif isinstance(module, InstructionAwareQFormer):
            # Random, not zero (InstructBLIP zeroes them before loading pretrained weights): identical queries
            # would stay identical when training from scratch.
            init.normal_(module.query_tokens, mean=0.0, std=std)
        elif isinstance(module, OutputScaleLayerNorm):
            init.constant_(module.weight, module.target_embedding_std)
        elif isinstance(module, (FanInScaledLinear, FanInScaledConv2d)):
            fan_in = module.weight[0].numel()
            init.normal_(module.weight, mean=0.0, std=fan_in**-0.5)
        elif isinstance(module, ZeroInitLinear):
            init.zeros_(module.weight)
            init.zeros_(module.bias)
        elif isinstance(module, ReadoutEmbedding):
            init.normal_(module.weight, mean=0.0, std=self.config.target_embedding_std)
            init.normal_(module.bias, mean=0.0, std=self.config.target_embedding_std)


class BevInjectionConnector(BevInjectionConnectorPreTrainedModel):
    """The BEV-injection connector: collaborative BEV maps -> a few tokens in the frozen LLM's embedding space.

    Submodules (their names are the keys of `component_parameter_counts`): `temporal_fusion` (if
    `use_temporal_fusion`), `aggregator`, `qformer` (if `use_qformer`) or `bev_pooling` (otherwise),
    `ego_tokens`, `ego_cross_attention` (if `use_ego_cross_attention`), `link_token` (if `use_link_geometry`),
    `projection`, `readout_token` (if `use_readout_token`).
    """

    def __init__(self, config: BevConnectorConfig) -> None:
        super().__init__(config)
        self.temporal_fusion = TemporalSelfAttention(config) if config.use_temporal_fusion else None
        in_channels = config.bev_channels + (LINK_CHANNELS if config.use_link_geometry else 0)
        if config.use_helpers:
            # concat: each helper slot brings its warped map and its valid-area mask; max: one pooled map and
            # the count of helpers covering each cell.
            slots = config.max_agents - 1 if config.helper_fusion == "concat" else 1
            in_channels += slots * (config.bev_channels + 1)
        self.aggregator = ConvFuser(in_channels, config.aggregator_channels)
        self.qformer = InstructionAwareQFormer(config) if config.use_qformer else None
        self.bev_pooling = None if config.use_qformer else PooledBevTokens(config)
        self.ego_tokens = EgoTokens(config)
        self.ego_cross_attention = EgoCrossAttention(config) if config.use_ego_cross_attention else None
        self.link_token = LinkToken(config) if config.use_link_geometry else None
        self.projection = TokenProjection(config)
        self.readout_token = ReadoutToken(config) if config.use_readout_token else None
        self.post_init()

    # ----------------------------------------------------------------------------------------------- checks
    def _validate_inputs(
        self,
        bev: torch.Tensor,
        poses: torch.Tensor,
        agent_mask: torch.Tensor,
        instruction_embeds: torch.Tensor | None,
        instruction_mask: torch.Tensor | None,
    ) -> torch.Tensor:
        """Raise a `ValueError` naming the first bad field; return `agent_mask` as bool."""
        cfg = self.config
        expected = f"[B, A<={cfg.max_agents}, {cfg.num_frames}, {cfg.bev_channels}, {cfg.bev_height}, {cfg.bev_width}]"
        if not isinstance(bev, torch.Tensor) or bev.ndim != 6:
            raise ValueError(f"bev must be a tensor of shape {expected}, got {_shape(bev)}")
        b, a, t, c, h, w = bev.shape
        if b == 0:
            raise ValueError(
                f"empty batch: bev {list(bev.shape)} has no sample (B=0); pass at least one sample"
            )
        if not 1 <= a <= cfg.max_agents:
            raise ValueError(
                f"bev has {a} agents (dim 1); expected 1..max_agents={cfg.max_agents}: {expected}"
            )
        if t != cfg.num_frames:
            raise ValueError(
                f"bev has {t} frames (dim 2); the config's num_frames is {cfg.num_frames}: {expected}"
            )
        if (c, h, w) != (cfg.bev_channels, cfg.bev_height, cfg.bev_width):
            raise ValueError(f"bev maps are [C, H, W] = {[c, h, w]}; expected {expected}")
        if not bev.is_floating_point():
            raise ValueError(f"bev must be a floating-point tensor, got {bev.dtype}")
        if not isinstance(poses, torch.Tensor) or poses.ndim != 4 or poses.shape[-1] != 6:
            raise ValueError(
                f"poses must be a tensor of shape [B, A, T, 6] = [{b}, {a}, {t}, 6], got {_shape(poses)}"
            )
        if poses.shape[0] != b or poses.shape[2] != t:
            raise ValueError(f"poses must have shape [B, A, T, 6] = [{b}, {a}, {t}, 6], got {_shape(poses)}")
        if poses.shape[1] != a:
            raise ValueError(
                f"agent count mismatch: poses has {poses.shape[1]} agents, bev has {a} (poses [B, A, T, 6])"
            )
        if not poses.is_floating_point():
            raise ValueError(f"poses must be a floating-point tensor, got {poses.dtype}")
        if not isinstance(agent_mask, torch.Tensor) or agent_mask.ndim != 2 or agent_mask.shape[0] != b:
            raise ValueError(
                f"agent_mask must be a bool tensor of shape [B, A] = [{b}, {a}], got {_shape(agent_mask)}"
            )
        if agent_mask.shape[1] != a:
            raise ValueError(
                f"agent count mismatch: agent_mask has {agent_mask.shape[1]} agents, bev has {a} (agent_mask [B, A])"
            )
        if agent_mask.dtype != torch.bool:
            if agent_mask.is_floating_point() or not ((agent_mask == 0) | (agent_mask == 1)).all():
                raise ValueError(f"agent_mask must be bool (or integer 0/1), got dtype {agent_mask.dtype}")
            agent_mask = agent_mask.bool()
        if not agent_mask[:, 0].all():
            raise ValueError("agent_mask[:, 0] must be True: agent 0 is the ego and cannot be masked out")
        present = agent_mask.to(bev.device)
        # Only present agents must be finite: absent agents' entries are ignored, whatever they hold.
        # (Reductions per agent rather than boolean indexing, which would copy the whole batch.)
        if (present & ~torch.isfinite(poses.to(bev.device)).all(dim=-1).all(dim=-1)).any():
            raise ValueError("poses contain NaN or inf for a present agent (agent_mask True)")
        if (present & ~_all_finite_per_agent(bev)).any():
            raise ValueError("bev contains NaN or inf for a present agent (agent_mask True)")
        if instruction_embeds is not None:
            if not isinstance(instruction_embeds, torch.Tensor) or instruction_embeds.ndim != 3:
                raise ValueError(
                    f"instruction_embeds must have shape [B, L, llm_hidden_size={cfg.llm_hidden_size}], "
                    f"got {_shape(instruction_embeds)}"
                )
            if instruction_embeds.shape[0] != b:
                raise ValueError(f"instruction_embeds has batch {instruction_embeds.shape[0]}, bev has {b}")
            if instruction_embeds.shape[2] != cfg.llm_hidden_size:
                raise ValueError(
                    f"instruction_embeds has hidden size {instruction_embeds.shape[2]}; the connector's "
                    f"llm_hidden_size is {cfg.llm_hidden_size}"
                )
            # Without the Q-Former the instruction is not read, so its length does not matter.
            if cfg.use_qformer and instruction_embeds.shape[1] > cfg.max_instruction_tokens:
                raise ValueError(
                    f"instruction_embeds has {instruction_embeds.shape[1]} tokens, more than "
                    f"max_instruction_tokens={cfg.max_instruction_tokens} (the Q-Former's position table)"
                )
            if not torch.isfinite(instruction_embeds).all():
                raise ValueError("instruction_embeds contain NaN or inf")
            if instruction_mask is not None and tuple(instruction_mask.shape) != tuple(
                instruction_embeds.shape[:2]
            ):
                raise ValueError(
                    f"instruction_mask must have shape [B, L] = {list(instruction_embeds.shape[:2])}, "
                    f"got {_shape(instruction_mask)}"
                )
        elif instruction_mask is not None:
            raise ValueError("instruction_mask was given without instruction_embeds")
        return agent_mask

    @staticmethod
    def _validate_rsu_position(rsu_position: torch.Tensor | None, batch: int) -> torch.Tensor:
        if rsu_position is None:
            raise ValueError(
                "this connector draws the link (use_link_geometry=True): pass rsu_position, the RSU antenna's "
                f"world position [B, 3] = [{batch}, 3] (the dataset's episodes.rsu_position)"
            )
        if not isinstance(rsu_position, torch.Tensor) or tuple(rsu_position.shape) != (batch, 3):
            raise ValueError(
                f"rsu_position must be a tensor of shape [B, 3] = [{batch}, 3], got {_shape(rsu_position)}"
            )
        if not rsu_position.is_floating_point() or not torch.isfinite(rsu_position).all():
            raise ValueError("rsu_position must hold finite floating-point metres")
        return rsu_position.float()

    # ---------------------------------------------------------------------------------------------- stages
    def _fuse_time(self, frames: torch.Tensor, poses: torch.Tensor) -> torch.Tensor:
        """Temporal fusion of each agent's window in its own current frame.

        Args:
            frames: `[N, T, C, H, W]` one agent's maps per row, each in the agent's frame at that time.
            poses: `[N, T, 6]` float32 world poses of the same agent.

        Returns:
            `[N, C, H, W]` the fused map in the agent's frame at the current time `t`.
        """
        current = self.config.current_frame_index
        if self.temporal_fusion is None:
            return frames[:, current]
        n, t, _, h, w = frames.shape
        T_world_agent = geometry.pose_to_matrix(poses)  # [N, T, 4, 4]
        # Frame tau of the window seen from the agent's own frame at time t: T_now_then.
        T_now_then = geometry.relative_transform(T_world_agent[:, current : current + 1], T_world_agent)
        # Frame by frame, from strided views of the window: no copy of it is made, and the current frame,
        # which needs no resampling, is taken as it is.
        aligned, valid = [], []
        for tau in range(t):
            if tau == current:
                aligned.append(frames[:, tau])
                valid.append(frames.new_ones(n, 1, h, w))
                continue
            warped, covered = geometry.warp_bev(frames[:, tau], T_now_then[:, tau], self.config.bev_range_m)
            aligned.append(warped)
            valid.append(covered)
        aligned, valid = torch.stack(aligned, dim=1), torch.stack(valid, dim=1)
        # Outside a past map the aligned frame is already zero (zero padding), and masked out of the attention.
        return self.temporal_fusion(aligned, valid, current)

    def _aggregate(
        self,
        fused: torch.Tensor,
        poses_now: torch.Tensor,
        agent_mask: torch.Tensor,
        rsu_xy: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Warp helpers into the ego frame and fuse all agents (and the link's geometry) with the ConvFuser.

        Args:
            fused: `[B, A_used, C, H, W]` temporally fused maps (agent 0 the ego).
            poses_now: `[B, A_used, 6]` float32 world poses at the current time.
            agent_mask: `[B, A_used]` bool.
            rsu_xy: `[B, 2]` the RSU in the ego frame at the current time (with `use_link_geometry`).

        Returns:
            `B_agg [B, aggregator_channels, H, W]` in the ego frame.
        """
        ego = fused[:, 0]
        if self.config.use_link_geometry:
            link = link_maps(rsu_xy, self.config.bev_height, self.config.bev_range_m)
            ego = torch.cat([ego, link.to(ego.dtype)], dim=1)
        if not self.config.use_helpers:
            return self.aggregator(ego)
        b, a, c, h, w = fused.shape
        helpers = fused[:, 1:]
        if a > 1 and self.config.use_multi_agent_warp:
            T_world = geometry.pose_to_matrix(poses_now)  # [B, A, 4, 4]
            T_ego_agent = geometry.relative_transform(T_world[:, :1], T_world[:, 1:])
            warped, valid = geometry.warp_bev(
                helpers.flatten(0, 1), T_ego_agent.flatten(0, 1), self.config.bev_range_m
            )
            warped, valid = warped.view(b, a - 1, c, h, w), valid.view(b, a - 1, 1, h, w)
        else:
            # "w/o multi-agent warp": helper maps stay in their own frames.
            warped, valid = helpers, torch.ones_like(helpers[:, :, :1])
        if self.config.helper_fusion == "max":
            pooled, coverage = max_fuse(warped, valid, agent_mask[:, 1:], self.config.max_agents - 1)
            return self.aggregator(torch.cat([ego, pooled, coverage], dim=1))
        present = agent_mask[:, 1:, None, None, None].to(warped.dtype)
        slots = torch.cat([warped * present, valid * present], dim=2)  # absent helpers are exact zeros
        missing = self.config.max_agents - a
        if missing:
            slots = torch.cat([slots, slots.new_zeros(b, missing, c + 1, h, w)], dim=1)
        return self.aggregator(torch.cat([ego, slots.flatten(1, 2)], dim=1))

    # --------------------------------------------------------------------------------------------- forward
    def forward(
        self,
        bev: torch.Tensor,
        poses: torch.Tensor,
        agent_mask: torch.Tensor,
        instruction_embeds: torch.Tensor | None = None,
        instruction_mask: torch.Tensor | None = None,
        rsu_position: torch.Tensor | None = None,
        return_dict: bool | None = True,
    ) -> BevConnectorOutput | tuple[torch.Tensor, ...]:
        """Turn collaborative BEV maps into tokens for the frozen LLM.

        Args:
            bev: `[B, A, T, C, H, W]` per-agent BEV features, agent 0 the ego, each map in its agent's frame at that
                frame (grid mapping of `bev_connector.geometry`). `A <= max_agents`; missing slots count as absent.
            poses: `[B, A, T, 6]` world poses `(x, y, z, roll, pitch, yaw)` (metres, radians) of the agents.
            agent_mask: `[B, A]` bool, True where the agent's data is present; `agent_mask[:, 0]` must be True.
                Absent agents contribute nothing: their `bev` and `poses` entries are never read.
            instruction_embeds: `[B, L, llm_hidden_size]`, the frozen LLM's input embeddings of the instruction
                tokens (`L <= max_instruction_tokens`), read by the Q-Former (ignored when `use_qformer` is
                off). Optional.
            instruction_mask: `[B, L]`, 1 for real instruction tokens, 0 for padding.
            rsu_position: `[B, 3]` world position `(x, y, z)` of the RSU antenna, in the poses' world frame;
                needed with `use_link_geometry` (ignored otherwise).
            return_dict: return a `BevConnectorOutput` (default) or a tuple.

        Returns:
            `BevConnectorOutput` with `inputs_embeds [B, N_inj, llm_hidden_size]` (`N_inj = g*g + N_q`, + 1 with
            `use_link_geometry`, + 1 with `use_readout_token`), `attention_mask [B, N_inj]`, `ego_tokens [B, g*g,
            llm_hidden_size]`, `bev_tokens [B, N_q, llm_hidden_size]`, `link_tokens [B, 1, llm_hidden_size]`,
            `readout_tokens [B, 1, llm_hidden_size]` and `readout_logits [B, num_readout_tasks]` (or `None`),
            `aggregated_bev`.
        """
        agent_mask = self._validate_inputs(bev, poses, agent_mask, instruction_embeds, instruction_mask)
        cfg = self.config
        if cfg.use_link_geometry:
            rsu_position = self._validate_rsu_position(rsu_position, bev.shape[0]).to(bev.device)
        current = cfg.current_frame_index
        agent_mask = agent_mask.to(bev.device)
        used = bev.shape[1] if cfg.use_helpers else 1
        present = agent_mask[:, :used]
        # Absent agents are replaced at the door (zero maps, the ego's poses), so nothing of theirs flows on.
        if present.all():  # the usual batch: no pass over the maps
            frames = bev[:, :used].to(self.dtype)
        else:
            frames = torch.where(present[:, :, None, None, None, None], bev[:, :used], 0.0).to(self.dtype)
        poses = poses[:, :used].to(device=bev.device, dtype=torch.float32)
        poses = torch.where(present[:, :, None, None], poses, poses[:, :1].expand_as(poses))

        b, a = frames.shape[:2]
        fused = self._fuse_time(frames.flatten(0, 1), poses.flatten(0, 1)).view(b, a, *frames.shape[3:])
        # the RSU seen from the ego's current (measured) pose: what the link channels and token are drawn from
        rsu_xy = (
            rsu_in_agent_frame(poses[:, 0, current], rsu_position)[:, :2] if cfg.use_link_geometry else None
        )
        aggregated = self._aggregate(fused, poses[:, :, current], present, rsu_xy)

        if self.qformer is not None:
            bev_tokens = self.qformer(aggregated, instruction_embeds, instruction_mask)
        else:
            bev_tokens = self.bev_pooling(aggregated)
        ego_tokens = self.ego_tokens(fused[:, 0])
        if self.ego_cross_attention is not None:
            ego_tokens = self.ego_cross_attention(ego_tokens, bev_tokens)

        tokens = [ego_tokens, bev_tokens]
        if self.link_token is not None:
            tokens.append(self.link_token(aggregated, rsu_xy, instruction_embeds, instruction_mask))
        inputs_embeds = self.projection(torch.cat(tokens, dim=1))
        num_ego, num_bev = ego_tokens.shape[1], bev_tokens.shape[1]
        parts = {
            "ego_tokens": inputs_embeds[:, :num_ego],
            "bev_tokens": inputs_embeds[:, num_ego : num_ego + num_bev],
            "link_tokens": inputs_embeds[:, num_ego + num_bev :] if self.link_token is not None else None,
        }
        readout_logits = readout_task_logits = None
        if self.readout_token is not None:
            readout, readout_logits, readout_task_logits = self.readout_token(
                **parts, instruction_embeds=instruction_embeds, instruction_mask=instruction_mask
            )
            inputs_embeds = torch.cat([inputs_embeds, readout.to(inputs_embeds.dtype)], dim=1)
        attention_mask = torch.ones(inputs_embeds.shape[:2], dtype=torch.long, device=inputs_embeds.device)
        output = BevConnectorOutput(
            inputs_embeds=inputs_embeds,
            attention_mask=attention_mask,
            aggregated_bev=aggregated,
            readout_tokens=inputs_embeds[:, -1:] if self.readout_token is not None else None,
            readout_logits=readout_logits,
            readout_task_logits=readout_task_logits,
            **parts,
        )
        return output if return_dict or return_dict is None else output.to_tuple()


def _all_finite_per_agent(bev: torch.Tensor) -> torch.Tensor:
    """`[B, A, ...]` -> `[B, A]` bool: True where every value of that agent's maps is finite.

    A NaN or an infinity makes the float32 sum of the values non-finite, so one summing pass clears the usual
    all-finite batch (`isfinite` + `all` is four passes over a 75 MB training batch); only the agents whose sum
    is not finite - a bad value, or finite values too large to sum - are checked element by element.
    """
    sums = bev.flatten(2).sum(dim=-1, dtype=torch.float32)
    finite = torch.isfinite(sums)
    if not finite.all():
        suspects = (~finite).nonzero(as_tuple=True)
        finite[suspects] = torch.isfinite(bev[suspects]).flatten(1).all(dim=-1)
    return finite


def _shape(value: object) -> str:
    return str(list(value.shape)) if isinstance(value, torch.Tensor) else type(value).__name__


COMPONENTS = (
    "temporal_fusion",
    "aggregator",
    "qformer",
    "bev_pooling",
    "ego_tokens",
    "ego_cross_attention",
    "link_token",
    "projection",
    "readout_token",
)


def component_parameter_counts(model_or_config: BevInjectionConnector | BevConnectorConfig) -> dict[str, int]:
    """Trainable-size breakdown of a connector: parameters per component and in total.

    Args:
        model_or_config: a connector, or a config (the connector is then built on the meta device: no memory,
            no initialisation).

    Returns:
        `{"temporal_fusion", "aggregator", "qformer", "bev_pooling", "ego_tokens", "ego_cross_attention",
        "link_token", "projection", "readout_token", "total"}` -> number of parameters (0 for a component the
        config switches off).
    """
    if isinstance(model_or_config, BevConnectorConfig):
        with torch.device("meta"):
            model = BevInjectionConnector(model_or_config)
    elif isinstance(model_or_config, BevInjectionConnector):
        model = model_or_config
    else:
        raise ValueError(
            f"model_or_config must be a BevInjectionConnector or a BevConnectorConfig, got {type(model_or_config).__name__}"
        )
    counts = {}
    for name in COMPONENTS:
        module = getattr(model, name)
        counts[name] = 0 if module is None else sum(p.numel() for p in module.parameters())
    counts["total"] = sum(p.numel() for p in model.parameters())
    return counts


# Registered at import; exist_ok makes a re-import (or a reload) harmless.
AutoConfig.register(BevConnectorConfig.model_type, BevConnectorConfig, exist_ok=True)
AutoModel.register(BevConnectorConfig, BevInjectionConnector, exist_ok=True)
