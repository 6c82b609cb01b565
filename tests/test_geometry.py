"""Frames, transforms, the BEV grid and warping, checked against independent per-point numpy references."""

import math

import numpy as np
import pytest
import torch

from bev_connector import geometry

SIZE = 32
RANGE = 32.0  # 2 m cells
RES = 2.0 * RANGE / SIZE


# ------------------------------------------------------------------------------------ numpy references
def np_rotation(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Rz(yaw) @ Ry(pitch) @ Rx(roll) from the elementary rotations."""
    rx = np.array([[1, 0, 0], [0, math.cos(roll), -math.sin(roll)], [0, math.sin(roll), math.cos(roll)]])
    ry = np.array([[math.cos(pitch), 0, math.sin(pitch)], [0, 1, 0], [-math.sin(pitch), 0, math.cos(pitch)]])
    rz = np.array([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]])
    return rz @ ry @ rx


def np_agent_point_in_ego(point_agent: np.ndarray, pose_agent, pose_ego) -> np.ndarray:
    """One point: agent frame -> world -> ego frame, with explicit rotations (no 4x4 algebra)."""
    world = np_rotation(*pose_agent[3:]) @ point_agent + np.asarray(pose_agent[:3])
    return np_rotation(*pose_ego[3:]).T @ (world - np.asarray(pose_ego[:3]))


def np_cell_to_xy(row: float, col: float) -> tuple[float, float]:
    return RANGE - (row + 0.5) * RES, RANGE - (col + 0.5) * RES


def np_xy_to_cell(x: float, y: float) -> tuple[float, float]:
    return (RANGE - x) / RES - 0.5, (RANGE - y) / RES - 0.5


def lit_cell_map(row: int, col: int, dtype=torch.float32) -> torch.Tensor:
    bev = torch.zeros(1, 1, SIZE, SIZE, dtype=dtype)
    bev[0, 0, row, col] = 1.0
    return bev


def relative(pose_ego, pose_agent, dtype=torch.float32) -> torch.Tensor:
    T_e = geometry.pose_to_matrix(torch.tensor([pose_ego], dtype=torch.float64))
    T_a = geometry.pose_to_matrix(torch.tensor([pose_agent], dtype=torch.float64))
    return geometry.relative_transform(T_e, T_a).to(dtype)


def centroid(image: torch.Tensor) -> tuple[float, float]:
    image = image.double()
    rows, cols = torch.meshgrid(torch.arange(SIZE).double(), torch.arange(SIZE).double(), indexing="ij")
    total = image.sum()
    return float((image * rows).sum() / total), float((image * cols).sum() / total)


# ---------------------------------------------------------------------------------------- poses
def test_pose_to_matrix_known_yaw_rotation():
    # Yaw +90°: the agent's x axis (forward) points to world +y (north), its y axis (left) to world -x.
    T = geometry.pose_to_matrix(torch.tensor([10.0, 5.0, 1.0, 0.0, 0.0, math.pi / 2], dtype=torch.float64))
    expected_rotation = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    np.testing.assert_allclose(T[:3, :3].numpy(), expected_rotation, atol=1e-12)
    np.testing.assert_allclose(T[:3, 3].numpy(), [10.0, 5.0, 1.0])
    np.testing.assert_allclose(T[3].numpy(), [0.0, 0.0, 0.0, 1.0])
    # A point 1 m ahead of the agent is 1 m north of its position.
    point = geometry.transform_points(T, torch.tensor([[1.0, 0.0, 0.0]], dtype=torch.float64))
    np.testing.assert_allclose(point.numpy(), [[10.0, 6.0, 1.0]], atol=1e-12)


@pytest.mark.parametrize("roll,pitch,yaw", [(0.3, -0.2, 1.1), (-1.0, 0.7, -2.6), (0.0, 0.5, 0.0)])
def test_pose_to_matrix_matches_elementary_rotation_order(roll, pitch, yaw):
    T = geometry.pose_to_matrix(torch.tensor([1.0, 2.0, 3.0, roll, pitch, yaw], dtype=torch.float64))
    np.testing.assert_allclose(T[:3, :3].numpy(), np_rotation(roll, pitch, yaw), atol=1e-12)


def test_pose_to_matrix_is_batched_and_rejects_bad_shape():
    poses = torch.randn(2, 3, 4, 6)
    assert geometry.pose_to_matrix(poses).shape == (2, 3, 4, 4, 4)
    with pytest.raises(ValueError, match="poses"):
        geometry.pose_to_matrix(torch.zeros(3, 5))


def test_relative_transform_direction_with_a_single_point():
    # The ego at (5, 5) facing west (yaw pi); the agent at the world origin facing north.
    pose_ego, pose_agent = [5.0, 5.0, 0.0, 0.0, 0.0, math.pi], [0.0, 0.0, 0.0, 0.0, 0.0, math.pi / 2]
    T_ego_agent = relative(pose_ego, pose_agent, torch.float64)[0]
    # Facing west, the ego's left is south. The agent's origin is 5 m west and 5 m south of the ego: (5, 5).
    origin = geometry.transform_points(T_ego_agent, torch.zeros(1, 3, dtype=torch.float64))
    np.testing.assert_allclose(origin.numpy(), [[5.0, 5.0, 0.0]], atol=1e-12)
    # A point 2 m ahead of the agent is at world (0, 2): 5 m ahead of the ego and 3 m to its left.
    ahead = geometry.transform_points(T_ego_agent, torch.tensor([[2.0, 0.0, 0.0]], dtype=torch.float64))
    np.testing.assert_allclose(ahead.numpy(), [[5.0, 3.0, 0.0]], atol=1e-12)
    np.testing.assert_allclose(
        ahead[0].numpy(), np_agent_point_in_ego(np.array([2.0, 0.0, 0.0]), pose_agent, pose_ego), atol=1e-12
    )
    # The inverse goes the other way.
    back = geometry.transform_points(geometry.invert_rigid_transform(T_ego_agent), ahead)
    np.testing.assert_allclose(back.numpy(), [[2.0, 0.0, 0.0]], atol=1e-12)


def test_relative_transform_matches_reference_with_roll_and_pitch():
    pose_ego, pose_agent = [3.0, -4.0, 0.5, 0.05, -0.1, 0.7], [-8.0, 6.0, 1.5, -0.2, 0.15, -2.0]
    T_ego_agent = relative(pose_ego, pose_agent, torch.float64)[0]
    point = np.array([1.5, -2.0, 0.7])
    got = geometry.transform_points(T_ego_agent, torch.from_numpy(point[None]))[0]
    np.testing.assert_allclose(got.numpy(), np_agent_point_in_ego(point, pose_agent, pose_ego), atol=1e-10)


# ------------------------------------------------------------------------------------------ grid
def test_grid_mapping_follows_the_data_format():
    centers = geometry.cell_centers(SIZE, RANGE)
    assert centers.shape == (SIZE, SIZE, 2)
    # Row 0 is the far front, column 0 the far left.
    np.testing.assert_allclose(centers[0, 0].numpy(), [RANGE - RES / 2, RANGE - RES / 2])
    np.testing.assert_allclose(centers[SIZE - 1, 0].numpy(), [-RANGE + RES / 2, RANGE - RES / 2])
    np.testing.assert_allclose(centers[0, SIZE - 1].numpy(), [RANGE - RES / 2, -RANGE + RES / 2])
    np.testing.assert_allclose(centers[5, 9].numpy(), np_cell_to_xy(5, 9))
    xy = torch.tensor([[3.3, -7.1], [RANGE - RES / 2, -RANGE + RES / 2]], dtype=torch.float64)
    rc = geometry.metric_to_grid(xy, SIZE, RANGE)
    np.testing.assert_allclose(rc[0].numpy(), np_xy_to_cell(3.3, -7.1))
    np.testing.assert_allclose(rc[1].numpy(), [0.0, SIZE - 1.0])
    np.testing.assert_allclose(geometry.grid_to_metric(rc, SIZE, RANGE).numpy(), xy.numpy(), atol=1e-12)


# ------------------------------------------------------------------------------------------ warp
WARP_CASES = [
    # (ego pose, agent pose, lit agent cell)
    ([0.0, 0.0, 0.0, 0.0, 0.0, 0.0], [6.0, -4.0, 0.0, 0.0, 0.0, 0.0], (12, 20)),
    ([0.0, 0.0, 0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0, 0.0, math.pi / 2], (10, 14)),
    ([100.0, 50.0, 0.0, 0.0, 0.0, 0.3], [108.0, 47.0, 1.0, 0.0, 0.0, -0.9], (14, 17)),
    ([-20.0, 10.0, 0.0, 0.0, 0.0, -2.2], [-15.0, 2.0, 0.0, 0.0, 0.0, 2.5], (18, 13)),
    ([5.0, 5.0, 0.0, 0.0, 0.0, math.pi], [0.0, 0.0, 0.0, 0.0, 0.0, math.pi / 2], (16, 15)),
    ([0.0, 0.0, 0.0, 0.0, 0.0, 1.2], [3.0, 9.0, 0.0, 0.0, 0.0, 1.2], (9, 22)),
]


@pytest.mark.parametrize("pose_ego,pose_agent,cell", WARP_CASES)
def test_single_lit_cell_moves_where_the_pointwise_reference_puts_it(pose_ego, pose_agent, cell):
    x_a, y_a = np_cell_to_xy(*cell)
    x_e, y_e, _ = np_agent_point_in_ego(np.array([x_a, y_a, 0.0]), pose_agent, pose_ego)
    expected = np.array(np_xy_to_cell(x_e, y_e))
    assert (expected > 1).all() and (expected < SIZE - 2).all(), "test case must land inside the ego map"

    warped, valid = geometry.warp_bev(lit_cell_map(*cell), relative(pose_ego, pose_agent), RANGE)
    image = warped[0, 0]
    # Bilinear resampling of one lit cell spreads it over the neighbours of the true position.
    np.testing.assert_allclose(centroid(image), expected, atol=0.3)
    peak = np.unravel_index(int(image.argmax()), image.shape)
    assert np.abs(np.array(peak) - expected).max() <= 1.0
    assert 0.7 < float(image.sum()) < 1.3
    assert float(valid[0, 0, int(round(expected[0])), int(round(expected[1]))]) == pytest.approx(1.0)


def test_right_angle_and_whole_cell_shift_is_exact():
    # Agent 4 cells ahead and 2 cells to the right of the ego, turned 90° left: a pure permutation of cells.
    pose_ego, pose_agent = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0], [4 * RES, -2 * RES, 0.0, 0.0, 0.0, math.pi / 2]
    cell = (11, 19)
    x_e, y_e, _ = np_agent_point_in_ego(np.array([*np_cell_to_xy(*cell), 0.0]), pose_agent, pose_ego)
    row, col = (int(round(v)) for v in np_xy_to_cell(x_e, y_e))
    warped, _ = geometry.warp_bev(lit_cell_map(*cell), relative(pose_ego, pose_agent), RANGE)
    expected = lit_cell_map(row, col)
    torch.testing.assert_close(warped, expected, atol=1e-5, rtol=0)


def test_helper_at_the_ego_pose_warps_to_itself():
    torch.manual_seed(0)
    bev = torch.randn(3, 4, SIZE, SIZE)
    pose = [12.0, -3.0, 0.2, 0.0, 0.0, 0.8]
    T = relative(pose, pose).expand(3, 4, 4)
    warped, valid = geometry.warp_bev(bev, T, RANGE)
    torch.testing.assert_close(warped, bev, atol=1e-5, rtol=0)
    torch.testing.assert_close(valid, torch.ones(3, 1, SIZE, SIZE), atol=1e-5, rtol=0)


def test_helper_far_out_of_range_has_all_zero_valid_mask():
    bev = torch.rand(1, 2, SIZE, SIZE) + 1.0
    T = relative([0.0, 0.0, 0.0, 0.0, 0.0, 0.0], [400.0, -250.0, 0.0, 0.0, 0.0, 0.4])
    warped, valid = geometry.warp_bev(bev, T, RANGE)
    assert torch.count_nonzero(valid) == 0
    assert torch.count_nonzero(warped) == 0


def test_partial_overlap_has_fractional_then_thresholded_valid_mask():
    # Helper 20 m ahead: its map covers only the ego's front rows.
    T = relative([0.0, 0.0, 0.0, 0.0, 0.0, 0.0], [20.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    _, valid = geometry.warp_bev(torch.ones(1, 1, SIZE, SIZE), T, RANGE)
    front_rows, back_rows = valid[0, 0, :10], valid[0, 0, -10:]
    assert torch.all(front_rows == 1.0) and torch.all(back_rows == 0.0)
    _, hard = geometry.warp_bev(torch.ones(1, 1, SIZE, SIZE), T, RANGE, valid_threshold=0.5)
    assert set(hard.unique().tolist()) <= {0.0, 1.0}
    # The helper's back edge (-32 m in its frame) is at x = -12 m: rows with x > -12 are covered.
    covered_rows = (geometry.cell_centers(SIZE, RANGE)[:, 0, 0] > -12.0).sum()
    assert int(hard[0, 0, :, 0].sum()) == int(covered_rows)


def test_se2_matrix_gives_the_same_warp_as_the_4x4_transform():
    torch.manual_seed(1)
    bev = torch.randn(2, 3, SIZE, SIZE)
    yaw, tx, ty = torch.tensor([0.4, -1.9]), torch.tensor([5.0, -3.0]), torch.tensor([-2.0, 7.5])
    se2 = torch.zeros(2, 3, 3)
    se2[:, 0, 0], se2[:, 0, 1], se2[:, 0, 2] = yaw.cos(), -yaw.sin(), tx
    se2[:, 1, 0], se2[:, 1, 1], se2[:, 1, 2] = yaw.sin(), yaw.cos(), ty
    se2[:, 2, 2] = 1.0
    zeros = torch.zeros(2)
    se3 = geometry.pose_to_matrix(torch.stack([tx, ty, zeros, zeros, zeros, yaw], dim=-1))
    warped_se2, valid_se2 = geometry.warp_bev(bev, se2, RANGE)
    warped_se3, valid_se3 = geometry.warp_bev(bev, se3, RANGE)
    torch.testing.assert_close(warped_se2, warped_se3, atol=1e-5, rtol=0)
    torch.testing.assert_close(valid_se2, valid_se3, atol=1e-5, rtol=0)


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_warp_in_reduced_precision_agrees_with_float32(dtype):
    pose_ego, pose_agent, cell = WARP_CASES[2]
    warped32, valid32 = geometry.warp_bev(lit_cell_map(*cell), relative(pose_ego, pose_agent), RANGE)
    warped, valid = geometry.warp_bev(
        lit_cell_map(*cell, dtype), relative(pose_ego, pose_agent, dtype), RANGE
    )
    assert warped.dtype == dtype and valid.dtype == dtype
    np.testing.assert_allclose(centroid(warped[0, 0].float()), centroid(warped32[0, 0]), atol=0.1)
    assert float((valid.float() - valid32).abs().max()) < 0.05


def test_warp_is_differentiable_in_features_and_pose():
    bev = torch.rand(1, 2, SIZE, SIZE, requires_grad=True)
    pose = torch.tensor([[3.0, -2.0, 0.0, 0.0, 0.0, 0.5]], requires_grad=True)
    T = geometry.relative_transform(geometry.pose_to_matrix(torch.zeros(1, 6)), geometry.pose_to_matrix(pose))
    warped, _ = geometry.warp_bev(bev, T, RANGE)
    (warped * torch.linspace(0, 1, SIZE)).sum().backward()
    assert torch.isfinite(bev.grad).all() and bev.grad.abs().sum() > 0
    assert torch.isfinite(pose.grad).all() and pose.grad[0, [0, 1, 5]].abs().min() > 0


def test_warp_rejects_bad_shapes():
    with pytest.raises(ValueError, match="bev"):
        geometry.warp_bev(torch.zeros(2, SIZE, SIZE), torch.eye(4).expand(2, 4, 4), RANGE)
    with pytest.raises(ValueError, match="T_ego_agent"):
        geometry.warp_bev(torch.zeros(2, 1, SIZE, SIZE), torch.eye(4).expand(3, 4, 4), RANGE)
    with pytest.raises(ValueError, match="T_ego_agent"):
        geometry.warp_bev(torch.zeros(2, 1, SIZE, SIZE), torch.eye(2).expand(2, 2, 2), RANGE)


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_poses_and_relative_transforms_in_reduced_precision(dtype):
    poses = torch.tensor([[3.0, -4.0, 0.5, 0.05, -0.1, 0.7], [-8.0, 6.0, 1.5, -0.2, 0.15, -2.0]])
    T = geometry.pose_to_matrix(poses.to(dtype))
    relative_low = geometry.relative_transform(T[:1], T[1:])
    assert relative_low.dtype == dtype
    T64 = geometry.pose_to_matrix(poses.double())
    relative_64 = geometry.relative_transform(T64[:1], T64[1:])
    tolerance = (
        0.02 if dtype == torch.float16 else 0.08
    )  # measured 0.009 and 0.037 (bfloat16: 8 mantissa bits)
    torch.testing.assert_close(relative_low.double(), relative_64, atol=tolerance, rtol=0)
