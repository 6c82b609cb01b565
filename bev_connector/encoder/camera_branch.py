"""Camera branch: a small CNN per view, a learned depth distribution and lift-splat into the BEV grid.

Lift-Splat-Shoot (Philion & Fidler, 2020) as used by BEVFusion: every feature pixel predicts a distribution
over `D` depth bins and a `C`-channel feature; the outer product places `D` weighted copies of the feature
along the pixel's ray (through `K^-1` and `T_agent_camera`), and the copies are sum-pooled into BEV cells.
"""

from __future__ import annotations

import torch
from torch import nn

from .bev_pool import points_to_cells, scatter_to_bev
from .configuration_bev_encoder import BevEncoderConfig


def conv_bn_relu(in_channels: int, out_channels: int, stride: int = 1) -> nn.Sequential:
    """Conv3x3 (no bias) + BatchNorm + ReLU."""
    return nn.Sequential(
        nn.Conv2d(in_channels, out_channels, 3, stride=stride, padding=1, bias=False),
        nn.BatchNorm2d(out_channels),
        nn.ReLU(inplace=True),
    )


def depth_bin_centres(config: BevEncoderConfig) -> torch.Tensor:
    """Depths (metres along the optical axis) of the `D` bins: `[D]`, linear from `depth_min_m` to `depth_max_m`."""
    return torch.linspace(config.depth_min_m, config.depth_max_m, config.num_depth_bins)


def frustum_points(
    intrinsics: torch.Tensor, extrinsics: torch.Tensor, feature_size: tuple[int, int], stride: int,
    depths: torch.Tensor,
) -> torch.Tensor:  # fmt: skip
    """Agent-frame position of every (depth bin, feature pixel) of every view.

    Args:
        intrinsics: `[B, N_c, 3, 3]` `K` of each view (pixels of the full-resolution image).
        extrinsics: `[B, N_c, 4, 4]` `T_agent_camera` (OpenCV camera frame -> agent frame).
        feature_size: `(h, w)` of the feature map; feature pixel `(r, c)` covers image pixels
            `[stride*r, stride*(r+1))` and sits at their centre.
        stride: image pixels per feature pixel.
        depths: `[D]` depth of each bin along the optical axis.

    Returns:
        `[B, N_c, D, h, w, 3]` points `(x, y, z)` in the agent frame.
    """
    h, w = feature_size
    dtype, device = intrinsics.dtype, intrinsics.device
    v = (torch.arange(h, dtype=dtype, device=device) + 0.5) * stride - 0.5
    u = (torch.arange(w, dtype=dtype, device=device) + 0.5) * stride - 0.5
    vv, uu = torch.meshgrid(v, u, indexing="ij")
    pixels = torch.stack([uu, vv, torch.ones_like(uu)], dim=-1)  # [h, w, 3]
    rays = torch.einsum("bnij,hwj->bnhwi", torch.linalg.inv(intrinsics), pixels)  # camera frame, z = 1
    points_cam = depths.to(dtype).view(1, 1, -1, 1, 1, 1) * rays.unsqueeze(2)  # [B, N, D, h, w, 3]
    rotation, translation = extrinsics[..., :3, :3], extrinsics[..., :3, 3]
    points = torch.einsum("bnij,bndhwj->bndhwi", rotation, points_cam)
    return points + translation.view(*translation.shape[:2], 1, 1, 1, 3)


def lift_splat(
    depth_probs: torch.Tensor, features: torch.Tensor, points: torch.Tensor, config: BevEncoderConfig
) -> torch.Tensor:
    """Sum-pool the depth-weighted features of every frustum point into the BEV grid.

    Args:
        depth_probs: `[B, N_c, D, h, w]` depth distribution per feature pixel (sums to 1 over `D`).
        features: `[B, N_c, C, h, w]` context feature per feature pixel.
        points: `[B, N_c, D, h, w, 3]` agent-frame positions from `frustum_points`.
        config: grid and height band.

    Returns:
        `[B, C, H, W]` camera BEV map.
    """
    batch, _, channels = features.shape[:3]
    cell, kept = points_to_cells(
        points, config.bev_range_m, config.bev_height, config.z_min_m, config.z_max_m
    )
    # [B, N, D, h, w, C]: each frustum point carries p(depth) * feature
    lifted = depth_probs.unsqueeze(-1) * features.permute(0, 1, 3, 4, 2).unsqueeze(2)
    batch_index = torch.arange(batch, device=features.device).view(-1, 1, 1, 1, 1).expand_as(kept)
    return scatter_to_bev(lifted[kept], cell[kept], batch_index[kept], batch, config.bev_height, reduce="sum")


class CameraBranch(nn.Module):
    """Images of `N_c` views -> camera BEV map `[B, camera_channels, H, W]`."""

    def __init__(self, config: BevEncoderConfig) -> None:
        super().__init__()
        self.config = config
        stages, in_channels = [], 3
        for out_channels in config.camera_backbone_channels:
            stages.append(
                nn.Sequential(
                    conv_bn_relu(in_channels, out_channels, 2), conv_bn_relu(out_channels, out_channels)
                )
            )
            in_channels = out_channels
        self.backbone = nn.Sequential(*stages)
        # one 1x1 conv predicts depth logits (D) and the context feature (C) of every feature pixel
        self.depth_and_context = nn.Conv2d(in_channels, config.num_depth_bins + config.camera_channels, 1)
        self.bev_conv = conv_bn_relu(config.camera_channels, config.camera_channels)
        # constants are built per call, not stored as buffers: from_pretrained leaves non-persistent buffers
        # uninitialised (the model is built on the meta device)

    def image_features(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Depth distribution and context features of every view.

        Args:
            images: `[B, N_c, 3, H_img, W_img]` RGB in `[0, 1]`.

        Returns:
            `depth_probs [B, N_c, D, h, w]` and `features [B, N_c, C, h, w]` with `h = H_img / stride`.
        """
        batch, views = images.shape[:2]
        mean = images.new_tensor(self.config.image_mean).view(1, 3, 1, 1)
        std = images.new_tensor(self.config.image_std).view(1, 3, 1, 1)
        x = (images.flatten(0, 1) - mean) / std
        out = self.depth_and_context(self.backbone(x))
        depth_logits, context = out.split([self.config.num_depth_bins, self.config.camera_channels], dim=1)
        h, w = out.shape[-2:]
        depth_probs = depth_logits.softmax(dim=1).view(batch, views, -1, h, w)
        return depth_probs, context.view(batch, views, -1, h, w)

    def forward(
        self, images: torch.Tensor, intrinsics: torch.Tensor, extrinsics: torch.Tensor
    ) -> torch.Tensor:
        """Camera BEV map.

        Args:
            images: `[B, N_c, 3, H_img, W_img]` RGB in `[0, 1]`.
            intrinsics: `[B, N_c, 3, 3]`.
            extrinsics: `[B, N_c, 4, 4]` `T_agent_camera`.

        Returns:
            `[B, camera_channels, H, W]`.
        """
        depth_probs, features = self.image_features(images)
        stride = self.config.camera_feature_stride
        points = frustum_points(
            intrinsics,
            extrinsics,
            tuple(features.shape[-2:]),
            stride,
            depth_bin_centres(self.config).to(intrinsics),
        )
        return self.bev_conv(lift_splat(depth_probs, features, points.to(features.dtype), self.config))
