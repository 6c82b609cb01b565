"""Scatter per-point features into the agent's BEV grid (the "splat" shared by both branches)."""

from __future__ import annotations

import torch

from .grid import metric_to_cell


def points_to_cells(
    xyz: torch.Tensor, bev_range_m: float, grid_size: int, z_min_m: float, z_max_m: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """Flat cell index of agent-frame points and which of them are kept.

    Args:
        xyz: `[..., 3]` points in the agent frame (metres).
        bev_range_m, grid_size: the grid (docs/data_format.md).
        z_min_m, z_max_m: height band kept.

    Returns:
        `cell [...]` (int64, `row * W + col`, 0 where not kept) and `kept [...]` (bool).
    """
    row, col, inside = metric_to_cell(xyz[..., 0], xyz[..., 1], bev_range_m, grid_size)
    kept = inside & (xyz[..., 2] >= z_min_m) & (xyz[..., 2] <= z_max_m)
    cell = torch.where(kept, row * grid_size + col, torch.zeros_like(row))
    return cell, kept


def scatter_to_bev(
    features: torch.Tensor, cell: torch.Tensor, batch_index: torch.Tensor, batch_size: int, grid_size: int,
    reduce: str = "sum",
) -> torch.Tensor:  # fmt: skip
    """Pool point features into BEV maps.

    Args:
        features: `[P, C]` features of the kept points.
        cell: `[P]` flat cell index `row * W + col` of each point.
        batch_index: `[P]` sample of each point, in `[0, batch_size)`.
        batch_size: `B`.
        grid_size: `H = W`.
        reduce: `"sum"` (lift-splat), `"max"` or `"mean"` (pillars). Empty cells are 0.

    Returns:
        `[B, C, H, W]` maps.
    """
    channels = features.shape[1]
    flat = batch_index * (grid_size * grid_size) + cell
    out = features.new_zeros(batch_size * grid_size * grid_size, channels)
    if reduce == "sum":
        out.index_add_(0, flat, features)
    elif reduce in ("max", "mean"):
        index = flat.unsqueeze(1).expand(-1, channels)
        out.scatter_reduce_(
            0, index, features, reduce="amax" if reduce == "max" else "mean", include_self=False
        )
    else:
        raise ValueError(f"reduce must be 'sum', 'max' or 'mean', got {reduce!r}")
    return out.view(batch_size, grid_size, grid_size, channels).permute(0, 3, 1, 2).contiguous()
