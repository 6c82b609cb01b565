"""LiDAR branch: PointPillars-style per-point MLP, pooled per BEV cell (pillar), then a few convolutions."""

from __future__ import annotations

import torch
from torch import nn

from .bev_pool import points_to_cells, scatter_to_bev
from .camera_branch import conv_bn_relu
from .configuration_bev_encoder import BevEncoderConfig
from .grid import cell_to_metric

# x, y, z, intensity, offsets to the pillar's point mean (3), offsets to the cell centre (2), log point count
POINT_FEATURES = 10


class LidarBranch(nn.Module):
    """LiDAR points `[B, N, 4]` (agent frame) -> LiDAR BEV map `[B, lidar_channels, H, W]`."""

    def __init__(self, config: BevEncoderConfig) -> None:
        super().__init__()
        self.config = config
        width = config.lidar_point_channels
        self.point_mlp = nn.Sequential(
            nn.Linear(POINT_FEATURES, width),
            nn.LayerNorm(width),  # per point: padding and tiny sweeps do not disturb batch statistics
            nn.ReLU(inplace=True),
            nn.Linear(width, width),
            nn.ReLU(inplace=True),  # non-negative, so an empty cell (0) reads as "no evidence"
        )
        convs, in_channels = [], width
        for _ in range(config.lidar_num_convs):
            convs.append(conv_bn_relu(in_channels, config.lidar_channels))
            in_channels = config.lidar_channels
        if in_channels != config.lidar_channels:  # no convolutions: still project to lidar_channels
            convs.append(nn.Conv2d(in_channels, config.lidar_channels, 1))
        self.convs = nn.Sequential(*convs)

    def point_features(
        self, points: torch.Tensor, mask: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Decorated features of the points inside the grid.

        Args:
            points: `[B, N, 4]` `(x, y, z, intensity)` in the agent frame.
            mask: `[B, N]` bool, False for padding.

        Returns:
            `features [P, 10]`, `cell [P]` (flat `row * W + col`) and `batch_index [P]` of the `P` kept points.
        """
        config, size = self.config, self.config.bev_height
        cell, kept = points_to_cells(
            points[..., :3], config.bev_range_m, size, config.z_min_m, config.z_max_m
        )
        kept = kept & mask
        batch_index = torch.arange(points.shape[0], device=points.device).unsqueeze(1).expand_as(kept)[kept]
        cell, pts = cell[kept], points[kept]
        # pillar statistics: mean point and point count per (sample, cell)
        flat = batch_index * size * size + cell
        total = points.shape[0] * size * size
        count = pts.new_zeros(total).index_add_(0, flat, torch.ones_like(pts[:, 0]))
        mean = pts.new_zeros(total, 3).index_add_(0, flat, pts[:, :3]) / count.clamp(min=1).unsqueeze(1)
        cx, cy = cell_to_metric(
            (cell // size).to(pts.dtype), (cell % size).to(pts.dtype), config.bev_range_m, size
        )
        features = torch.cat(
            [
                pts[:, :3] / config.bev_range_m,  # scale positions to about [-1, 1]
                pts[:, 3:4],
                pts[:, :3] - mean[flat],
                (pts[:, 0:1] - cx.unsqueeze(1)),
                (pts[:, 1:2] - cy.unsqueeze(1)),
                torch.log1p(count[flat]).unsqueeze(1),
            ],
            dim=1,
        )
        return features, cell, batch_index

    def pillar_map(self, points: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """Point MLP features pooled per cell, before the convolutions: `[B, lidar_point_channels, H, W]`.

        Args:
            points: `[B, N, 4]` `(x, y, z, intensity)` in the agent frame, padded to the longest sweep.
            mask: `[B, N]` bool, True for real points (default: all). Cells without points hold 0.
        """
        if mask is None:
            mask = torch.ones(points.shape[:2], dtype=torch.bool, device=points.device)
        features, cell, batch_index = self.point_features(points, mask)
        return scatter_to_bev(
            self.point_mlp(features), cell, batch_index, points.shape[0], self.config.bev_height,
            reduce=self.config.lidar_reduce,
        )  # fmt: skip

    def forward(self, points: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """LiDAR BEV map `[B, lidar_channels, H, W]` of points `[B, N, 4]` (mask `[B, N]`, see `pillar_map`)."""
        return self.convs(self.pillar_map(points, mask))
