"""Where the link runs: the RSU -> agent segment drawn on the agent's BEV grid.

The RSU's position is infrastructure knowledge: the RSU fuses the agents' data (the paper's system model), so it
knows where it stands. A BEV map alone does not say it: the simulator builds a new town per episode, with the RSU
on one of several corners, and a pole a few decimetres wide is below the grid's resolution. Without it the
connector would have to guess which cells lie on the line of sight. `link_maps` rasterises the segment from the
agent's origin (its antenna) to the RSU, seen through the agent's pose, as two channels appended to the BEV
features: a soft line one cell wide along the segment and a blob at the RSU; `sample_along_link` reads a map at
points of the same segment (the connector's link token). The pose is the noisy GPS/IMU pose the agent reports,
so GPS error moves the drawn link as it would in the field.
"""

from __future__ import annotations

import torch

from . import geometry

LINK_CHANNELS = 2  # the segment, the RSU blob
LINK_POINTS = 16  # samples along the segment read by the connector's link token (1 per ~2 m at 30 m)


def rsu_in_agent_frame(poses: torch.Tensor, rsu_position: torch.Tensor) -> torch.Tensor:
    """The RSU antenna in the agent's frame.

    Args:
        poses: `[N, 6]` world poses `(x, y, z, roll, pitch, yaw)` of the agents.
        rsu_position: `[N, 3]` world position of the RSU antenna (metres).

    Returns:
        `[N, 3]` `p_agent = inv(T_world_agent) @ p_world` (x forward, y left, z up).
    """
    T_agent_world = geometry.invert_rigid_transform(geometry.pose_to_matrix(poses.float()))
    return geometry.transform_points(T_agent_world, rsu_position.float()[:, None, :])[:, 0]


def link_maps(rsu_xy: torch.Tensor, size: int, bev_range_m: float) -> torch.Tensor:
    """Rasterise the agent -> RSU segment on each agent's BEV grid.

    Channel 0 is `exp(-d^2 / (2 res^2))` with `d` the distance of a cell centre to the segment from the agent's
    origin to the RSU (in the ground plane, `res` the cell size); channel 1 is `exp(-e^2 / (2 (2 res)^2))` with
    `e` the distance to the RSU. Both lie in [0, 1]; an RSU outside the grid leaves only the part of the segment
    inside it.

    Args:
        rsu_xy: `[N, 2]` the RSU in each agent's frame (`rsu_in_agent_frame(...)[:, :2]`), metres.
        size: cells per side of the grid (`H = W`).
        bev_range_m: half-width of the grid in metres.

    Returns:
        `[N, 2, size, size]` float32, row 0 the far front and column 0 the far left (`bev_connector.geometry`).
    """
    centers = geometry.cell_centers(size, bev_range_m, device=rsu_xy.device)  # [H, W, 2]
    res = geometry.bev_resolution(size, bev_range_m)
    end = rsu_xy.float()[:, None, None, :]  # [N, 1, 1, 2]
    length_sq = (end * end).sum(-1).clamp_min(1e-6)
    along = ((centers[None] * end).sum(-1) / length_sq).clamp(0.0, 1.0)  # [N, H, W]
    to_segment = centers[None] - along[..., None] * end
    segment = torch.exp(-(to_segment * to_segment).sum(-1) / (2.0 * res**2))
    to_rsu = centers[None] - end
    blob = torch.exp(-(to_rsu * to_rsu).sum(-1) / (2.0 * (2.0 * res) ** 2))
    return torch.stack([segment, blob], dim=1)


def sample_along_link(
    bev: torch.Tensor, rsu_xy: torch.Tensor, num_points: int, bev_range_m: float
) -> torch.Tensor:
    """Bilinear samples of a BEV map at `num_points` points of the agent -> RSU segment (zero outside the grid).

    Args:
        bev: `[N, C, H, W]` maps in the agents' frames.
        rsu_xy: `[N, 2]` the RSU in each agent's frame, metres.
        num_points: points per segment, at fractions `(k + 0.5) / num_points` of its length.
        bev_range_m: half-width of the grid in metres.

    Returns:
        `[N, num_points, C]`, from the agent outwards.
    """
    fractions = (torch.arange(num_points, device=rsu_xy.device, dtype=torch.float32) + 0.5) / num_points
    points = fractions[None, :, None] * rsu_xy.float()[:, None, :]  # [N, K, 2]
    r = float(bev_range_m)
    # grid_sample's (x, y) are (column, row) in [-1, 1] (align_corners=False): column = -y / r, row = -x / r
    grid = torch.stack([-points[..., 1] / r, -points[..., 0] / r], dim=-1)[:, None]  # [N, 1, K, 2]
    samples = torch.nn.functional.grid_sample(
        bev.float(), grid, mode="bilinear", padding_mode="zeros", align_corners=False
    )  # [N, C, 1, K]
    return samples[:, :, 0].transpose(1, 2).to(bev.dtype)
