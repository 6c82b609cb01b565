"""The encoder's only contact with the BEV grid and pose conventions.

Everything the encoder needs about frames goes through this module, which only adapts `bev_connector.geometry`
(the one definition, docs/data_format.md) to numpy inputs and integer cells: row `i`, column `j` is the cell
whose centre is `x = r - (i + 0.5) * res`, `y = r - (j + 0.5) * res` (row 0 far front, column 0 far left).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from .. import geometry


def cell_size_m(bev_range_m: float, grid_size: int) -> float:
    """Cell size in metres of a square grid of `grid_size` cells over `[-bev_range_m, bev_range_m]`."""
    return 2.0 * float(bev_range_m) / int(grid_size)


def _as_tensor(value: Any) -> torch.Tensor:
    return value if isinstance(value, torch.Tensor) else torch.as_tensor(np.asarray(value, dtype=np.float64))


def metric_to_cell(x: Any, y: Any, bev_range_m: float, grid_size: int) -> tuple[Any, Any, Any]:
    """Grid cell of agent-frame points.

    Args:
        x, y: metres in the agent frame, any shape (numpy arrays or torch tensors).
        bev_range_m: half extent `r` of the grid.
        grid_size: `H = W`.

    Returns:
        `(row, col, inside)`: integer row and column (int64, same shape as `x`; meaningless where not inside)
        and a bool mask of the points that fall inside the grid; numpy arrays for numpy inputs.
    """
    is_numpy = not isinstance(x, torch.Tensor)
    xy = torch.stack(torch.broadcast_tensors(_as_tensor(x), _as_tensor(y)), dim=-1)
    # geometry gives continuous indices whose integers are cell centres: the cell is the nearest integer
    cell = torch.floor(geometry.metric_to_grid(xy, grid_size, bev_range_m) + 0.5)
    inside = ((cell >= 0) & (cell < grid_size)).all(dim=-1)
    row, col = cell[..., 0].long(), cell[..., 1].long()
    if is_numpy:
        return row.numpy(), col.numpy(), inside.numpy()
    return row, col, inside


def cell_to_metric(row: Any, col: Any, bev_range_m: float, grid_size: int) -> tuple[Any, Any]:
    """Agent-frame `(x, y)` in metres of the centres of cells `(row, col)` (any shape, numpy or torch)."""
    is_numpy = not isinstance(row, torch.Tensor)
    rc = torch.stack(torch.broadcast_tensors(_as_tensor(row), _as_tensor(col)), dim=-1)
    xy = geometry.grid_to_metric(rc, grid_size, bev_range_m)
    if is_numpy:
        return xy[..., 0].numpy(), xy[..., 1].numpy()
    return xy[..., 0], xy[..., 1]


def cell_centres(bev_range_m: float, grid_size: int) -> np.ndarray:
    """Agent-frame `(x, y)` of every cell centre: float64 `[H, W, 2]`."""
    return geometry.cell_centers(grid_size, bev_range_m, dtype=torch.float64).numpy()


def pose_to_matrix(pose: Any) -> np.ndarray:
    """`T_world_agent` `[..., 4, 4]` (float64 numpy) of poses `(x, y, z, roll, pitch, yaw)` `[..., 6]`."""
    return geometry.pose_to_matrix(_as_tensor(pose)).numpy()


def world_to_agent(pose: Any) -> np.ndarray:
    """`T_agent_world = inv(T_world_agent)` `[4, 4]` of one pose `[6]`: maps world points into the agent frame."""
    return np.linalg.inv(pose_to_matrix(pose))
