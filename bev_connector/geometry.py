"""Poses, rigid transforms, the BEV grid and BEV warping: the one place where frames are defined.

Conventions (see `docs/data_format.md`, "Frames and units" and "BEV grid"):

- Frames are right-handed: world ENU (x east, y north, z up); agent x forward, y left, z up. Metres, radians.
- A pose is `(x, y, z, roll, pitch, yaw)` of the agent frame in the world frame. Its rotation is
  `R = Rz(yaw) @ Ry(pitch) @ Rx(roll)` (intrinsic z-y'-x'': yaw first, then pitch, then roll).
- `T_a_b` is a 4x4 homogeneous matrix that maps coordinates expressed in frame `b` to frame `a`:
  `p_a = T_a_b @ p_b`. So `T_world_agent = pose_to_matrix(pose)` maps agent coordinates to world coordinates,
  and `T_ego_agent = inv(T_world_ego) @ T_world_agent` maps agent coordinates to ego coordinates.
- The BEV grid is square and agent-centred: `H = W = size` cells over `x, y in [-r, r]` (`r = bev_range_m`,
  resolution `res = 2 r / size`). Row `i`, column `j` is the cell centred at
  `x = r - (i + 0.5) * res`, `y = r - (j + 0.5) * res`: row 0 is the far front, column 0 the far left.

Everything here is batched torch, differentiable and accepts float32, float16 and bfloat16. Geometry that
needs precision (building sampling grids) runs in float32 internally.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

__all__ = [
    "rotation_from_rpy",
    "pose_to_matrix",
    "invert_rigid_transform",
    "relative_transform",
    "transform_points",
    "bev_resolution",
    "cell_centers",
    "metric_to_grid",
    "grid_to_metric",
    "bev_affine_theta",
    "warp_bev",
]


def rotation_from_rpy(roll: torch.Tensor, pitch: torch.Tensor, yaw: torch.Tensor) -> torch.Tensor:
    """Rotation matrix `R = Rz(yaw) @ Ry(pitch) @ Rx(roll)`.

    Args:
        roll, pitch, yaw: angles in radians, any (broadcastable) shape `[...]`.

    Returns:
        `[..., 3, 3]`: rotates vectors of the rotated (agent) frame into the reference (world) frame.
    """
    roll, pitch, yaw = torch.broadcast_tensors(roll, pitch, yaw)
    cr, sr = torch.cos(roll), torch.sin(roll)
    cp, sp = torch.cos(pitch), torch.sin(pitch)
    cy, sy = torch.cos(yaw), torch.sin(yaw)
    rows = [
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ]
    return torch.stack([torch.stack(row, dim=-1) for row in rows], dim=-2)


def pose_to_matrix(poses: torch.Tensor) -> torch.Tensor:
    """Poses `(x, y, z, roll, pitch, yaw)` to homogeneous matrices `T_world_agent`.

    Args:
        poses: `[..., 6]`, the agent frame in the world frame (metres, radians).

    Returns:
        `[..., 4, 4]` `T_world_agent`: `p_world = T_world_agent @ p_agent` (homogeneous column vectors).
    """
    if poses.shape[-1] != 6:
        raise ValueError(
            f"poses must have shape [..., 6] (x, y, z, roll, pitch, yaw), got {tuple(poses.shape)}"
        )
    rotation = rotation_from_rpy(poses[..., 3], poses[..., 4], poses[..., 5])
    top = torch.cat([rotation, poses[..., :3].unsqueeze(-1)], dim=-1)  # [..., 3, 4]
    bottom = torch.zeros_like(top[..., :1, :])
    bottom[..., 0, 3] = 1.0
    return torch.cat([top, bottom], dim=-2)


def invert_rigid_transform(transform: torch.Tensor) -> torch.Tensor:
    """Inverse of a rigid transform: `T_b_a` from `T_a_b`.

    Uses `[R t; 0 1]^-1 = [R^T, -R^T t; 0 1]`, exact for the orthonormal rotations `pose_to_matrix` builds and,
    unlike `torch.linalg.inv`, defined for float16/bfloat16.

    Args:
        transform: `[..., 4, 4]` `T_a_b`.

    Returns:
        `[..., 4, 4]` `T_b_a`.
    """
    rotation_t = transform[..., :3, :3].transpose(-1, -2)
    translation = -(rotation_t @ transform[..., :3, 3:])
    top = torch.cat([rotation_t, translation], dim=-1)
    return torch.cat([top, transform[..., 3:, :]], dim=-2)


def relative_transform(T_world_ego: torch.Tensor, T_world_agent: torch.Tensor) -> torch.Tensor:
    """Transform from an agent's frame to the ego's frame: `T_ego_agent = inv(T_world_ego) @ T_world_agent`.

    The same meaning as OpenCOOD's `pairwise_t_matrix[i, j] = inv(T_j) @ T_i` with `j` the ego: a point `p` in
    the agent's frame sits at `T_ego_agent @ p` in the ego's frame.

    Args:
        T_world_ego: `[..., 4, 4]`, ego frame -> world.
        T_world_agent: `[..., 4, 4]`, agent frame -> world (broadcast against `T_world_ego`).

    Returns:
        `[..., 4, 4]` `T_ego_agent`, agent frame -> ego frame.
    """
    return invert_rigid_transform(T_world_ego) @ T_world_agent


def transform_points(transform: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Apply `T_a_b` to points expressed in frame `b`.

    Args:
        transform: `[..., 4, 4]` `T_a_b`.
        points: `[..., N, 3]` in frame `b`.

    Returns:
        `[..., N, 3]` in frame `a`.
    """
    return points @ transform[..., :3, :3].transpose(-1, -2) + transform[..., None, :3, 3]


def bev_resolution(size: int, bev_range_m: float) -> float:
    """Cell size in metres of a `size x size` grid over `[-bev_range_m, bev_range_m]`."""
    return 2.0 * float(bev_range_m) / size


def cell_centers(
    size: int,
    bev_range_m: float,
    *,
    device: torch.device | str | None = None,
    dtype: torch.dtype = torch.float32,
) -> torch.Tensor:
    """Metric coordinates of every cell centre of the BEV grid.

    Returns:
        `[size, size, 2]`: `[..., 0]` is `x` (forward), `[..., 1]` is `y` (left) of cell `(row, col)`, in the
        frame of the agent the map belongs to.
    """
    index = torch.arange(size, device=device, dtype=torch.float32)
    rows, cols = torch.meshgrid(index, index, indexing="ij")
    return grid_to_metric(torch.stack([rows, cols], dim=-1), size, bev_range_m).to(dtype)


def metric_to_grid(xy: torch.Tensor, size: int, bev_range_m: float) -> torch.Tensor:
    """Metric `(x, y)` to continuous grid indices `(row, col)`.

    Integer results are cell centres: `row = (r - x) / res - 0.5`, `col = (r - y) / res - 0.5`. Points outside
    `[-r, r]` give indices outside `[-0.5, size - 0.5]`.

    Args:
        xy: `[..., 2]` metres, `x` forward, `y` left.

    Returns:
        `[..., 2]` `(row, col)`, same dtype as `xy`.
    """
    res = bev_resolution(size, bev_range_m)
    r = float(bev_range_m)
    return torch.stack([(r - xy[..., 0]) / res - 0.5, (r - xy[..., 1]) / res - 0.5], dim=-1)


def grid_to_metric(rc: torch.Tensor, size: int, bev_range_m: float) -> torch.Tensor:
    """Grid indices `(row, col)` (integer or fractional) to metric `(x, y)`: inverse of `metric_to_grid`.

    Args:
        rc: `[..., 2]` `(row, col)`.

    Returns:
        `[..., 2]` `(x, y)` in metres: `x = r - (row + 0.5) * res`, `y = r - (col + 0.5) * res`.
    """
    res = bev_resolution(size, bev_range_m)
    r = float(bev_range_m)
    return torch.stack([r - (rc[..., 0] + 0.5) * res, r - (rc[..., 1] + 0.5) * res], dim=-1)


def _planar_source_from_target(T_target_source: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The 2-D affine map `xy_source = A @ xy_target + b` on the ground plane, from `T_target_source`.

    A `[..., 4, 4]` input is inverted to `T_source_target` and the ground point `(x, y, 0)` of the target frame
    is mapped into the source frame, dropping the source `z` (for level poses this is exactly the SE(2) part).
    A `[..., 3, 3]` input is taken as a homogeneous SE(2) matrix of `(x, y)`.
    """
    if T_target_source.shape[-2:] == (4, 4):
        T_source_target = invert_rigid_transform(T_target_source)
        return T_source_target[..., :2, :2], T_source_target[..., :2, 3]
    if T_target_source.shape[-2:] == (3, 3):
        rotation_t = T_target_source[..., :2, :2].transpose(-1, -2)
        return rotation_t, -(rotation_t @ T_target_source[..., :2, 2:]).squeeze(-1)
    raise ValueError(
        f"T_ego_agent must have shape [N, 4, 4] (SE(3)) or [N, 3, 3] (SE(2)), got {tuple(T_target_source.shape)}"
    )


def bev_affine_theta(T_ego_agent: torch.Tensor, bev_range_m: float) -> torch.Tensor:
    """`affine_grid` parameters that resample an agent's BEV map into the ego's grid.

    `affine_grid` uses normalised coordinates `(u, v)` in `[-1, 1]` with `u` along columns and `v` along rows
    (`align_corners=False`). With the grid mapping above, `u = -y / r` and `v = -x / r`, i.e. `(u, v) = M (x, y)`
    with `M = -P / r` (`P` swaps the two axes). For an ego cell at `xy_ego`, the agent map is read at
    `xy_agent = A xy_ego + b`, so `theta = [M A M^-1 | M b]`.

    Args:
        T_ego_agent: `[N, 4, 4]` (agent -> ego, as from `relative_transform`) or `[N, 3, 3]` SE(2).
        bev_range_m: half extent `r` of both grids (they share size and range).

    Returns:
        `[N, 2, 3]` float32 `theta` mapping ego-grid normalised coordinates to agent-grid ones.
    """
    A, b = _planar_source_from_target(T_ego_agent.float())
    swap = torch.tensor([[0.0, 1.0], [1.0, 0.0]], device=A.device)
    r = float(bev_range_m)
    # M A M^-1 = (-P/r) A (-r P) = P A P; M b = -P b / r.
    linear = swap @ A @ swap
    offset = -(swap @ b.unsqueeze(-1)) / r
    return torch.cat([linear, offset], dim=-1)


def warp_bev(
    bev: torch.Tensor,
    T_ego_agent: torch.Tensor,
    bev_range_m: float,
    *,
    valid_threshold: float | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Resample agents' BEV maps into the ego's BEV grid.

    Output cell `(i, j)` of the ego grid, at ego-frame point `xy_ego`, takes the agent map's value at the
    agent-frame point `T_agent_ego @ xy_ego` (bilinear; zero outside the agent's map). The ego and agent grids have
    the same size and range.

    Args:
        bev: `[N, C, H, W]` maps, each in its own agent's frame (grid mapping of this module).
        T_ego_agent: `[N, 4, 4]` agent -> ego (`relative_transform(T_world_ego, T_world_agent)`), or its
            `[N, 3, 3]` homogeneous SE(2) part on the ground plane.
        bev_range_m: half extent `r` of the grid in metres.
        valid_threshold: `None` (default) keeps the valid mask fractional: the bilinear weight, in `[0, 1]`, that
            fell inside the agent's map (1 well inside, 0 outside, fractional along the border). A float returns a
            hard mask `valid >= valid_threshold` (0.0 / 1.0) instead, which is not differentiable in the pose.

    Returns:
        `(warped [N, C, H, W], valid [N, 1, H, W])`, both in `bev.dtype`. Sampling runs in float32 for float16 /
        bfloat16 inputs (a bfloat16 sampling grid would be off by up to a quarter cell on a 64-cell map).
    """
    if bev.ndim != 4:
        raise ValueError(f"bev must have shape [N, C, H, W], got {tuple(bev.shape)}")
    if bev.shape[-1] != bev.shape[-2]:
        raise ValueError(f"bev must be square (H == W), got {tuple(bev.shape)}")
    if T_ego_agent.ndim != 3 or T_ego_agent.shape[0] != bev.shape[0]:
        raise ValueError(
            f"T_ego_agent must have shape [N, 4, 4] or [N, 3, 3] with N = {bev.shape[0]}, got {tuple(T_ego_agent.shape)}"
        )
    theta = bev_affine_theta(T_ego_agent.to(bev.device), bev_range_m)
    n, c, h, w = bev.shape
    grid = F.affine_grid(theta, [n, 1, h, w], align_corners=False)
    compute_dtype = torch.float32 if bev.dtype in (torch.float16, torch.bfloat16) else bev.dtype
    grid = grid.to(compute_dtype)
    sample = dict(mode="bilinear", padding_mode="zeros", align_corners=False)
    warped = F.grid_sample(bev.to(compute_dtype), grid, **sample)
    # The valid mask is the same bilinear resampling of a map of ones: the weight that fell inside the source.
    valid = F.grid_sample(torch.ones(n, 1, h, w, device=bev.device, dtype=compute_dtype), grid, **sample)
    if valid_threshold is not None:
        valid = (valid >= valid_threshold).to(compute_dtype)
    return warped.to(bev.dtype), valid.to(bev.dtype)


def segments_cross_boxes(starts: np.ndarray, ends: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Whether segment k (`starts[k] -> ends[k]`) crosses oriented box k: the 3-D slab test in the box's frame.

    Args:
        starts, ends: `[K, 3]` world points in metres (or `[3]`, broadcast to every box).
        boxes: `[K, 7]` `cx, cy, cz, length, width, height, yaw` (cz the box centre, yaw about z).

    Returns:
        `[K]` bool; a segment that only touches a face counts as crossing.
    """
    cos_yaw, sin_yaw = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])

    def local(points: np.ndarray) -> np.ndarray:  # [K, 3] each point in its box's frame
        d = points - boxes[:, :3]
        return np.stack([d[:, 0] * cos_yaw + d[:, 1] * sin_yaw, -d[:, 0] * sin_yaw + d[:, 1] * cos_yaw, d[:, 2]], -1)

    origin = local(np.broadcast_to(starts, boxes[:, :3].shape))
    direction = local(np.broadcast_to(ends, boxes[:, :3].shape)) - origin
    half = boxes[:, 3:6] / 2
    flat = np.abs(direction) < 1e-12
    safe = np.where(flat, 1.0, direction)
    u0, u1 = (-half - origin) / safe, (half - origin) / safe
    inside = np.abs(origin) <= half
    low = np.where(flat, np.where(inside, -np.inf, np.inf), np.minimum(u0, u1))
    high = np.where(flat, np.where(inside, np.inf, -np.inf), np.maximum(u0, u1))
    return np.maximum(low.max(axis=1), 0.0) <= np.minimum(high.min(axis=1), 1.0)
