"""Where things land in the encoder's BEV grid: rasterised boxes, lift-splat, LiDAR pillars."""

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np
import torch

from bev_connector import geometry
from bev_connector.encoder import BevEncoderConfig
from bev_connector.encoder.camera_branch import depth_bin_centres, frustum_points, lift_splat
from bev_connector.encoder.lidar_branch import LidarBranch
from bev_connector.encoder.rasterize import boxes_to_agent_frame, rasterize_boxes, semantic_map

R, SIZE = 64.0, 64


def cells_with_centres_in(x_range, y_range):
    """Set of (row, col) whose centre (from geometry's mapping) lies strictly inside an axis-aligned box."""
    centres = geometry.cell_centers(SIZE, R, dtype=torch.float64).numpy()
    inside = (
        (centres[..., 0] > x_range[0]) & (centres[..., 0] < x_range[1])
        & (centres[..., 1] > y_range[0]) & (centres[..., 1] < y_range[1])
    )  # fmt: skip
    return set(map(tuple, np.argwhere(inside)))


def test_box_ahead_left_of_a_rotated_agent_lands_in_the_right_cells():
    config = BevEncoderConfig()
    # agent at (100, 50) facing north (yaw 90°): its forward is world +y, its left is world -x
    pose = np.array([100.0, 50.0, 0.0, 0.0, 0.0, np.pi / 2])
    # a 4 m x 4 m van 10 m ahead and 4 m to the left of the agent -> world (96, 60)
    van = np.array([[96.0, 60.0, 1.0, 4.0, 4.0, 2.0, 0.0]])
    class_map = semantic_map(pose, van, ["van"], np.zeros((0, 7)), [], config)
    expected = cells_with_centres_in((8.0, 12.0), (2.0, 6.0))
    # the data-format formula: x = 64 - (i + 0.5) * 2 in {11, 9} -> rows 26, 27; y in {5, 3} -> cols 29, 30
    assert expected == {(26, 29), (26, 30), (27, 29), (27, 30)}
    large_vehicle = config.semantic_classes.index("large_vehicle")
    assert set(map(tuple, np.argwhere(class_map == large_vehicle))) == expected
    assert (class_map > 0).sum() == 4


def test_boxes_to_agent_frame_turns_heading_with_the_agent():
    pose = np.array([10.0, 0.0, 0.0, 0.0, 0.0, np.pi / 2])
    boxes = boxes_to_agent_frame(np.array([[10.0, 5.0, 1.0, 4.0, 2.0, 1.5, np.pi / 2]]), pose)
    np.testing.assert_allclose(boxes[0, :3], [5.0, 0.0, 1.0], atol=1e-9)  # 5 m straight ahead
    np.testing.assert_allclose(boxes[0, 6], 0.0, atol=1e-9)  # driving the same way as the agent


def test_thin_car_still_marks_cells_and_vehicles_win_over_buildings():
    car = 2
    # a 1.8 m wide car centred on a cell border (y = 0) would miss every cell centre
    boxes = np.array([[20.0, 0.0, 0.75, 4.5, 1.8, 1.5, 0.0], [20.0, 10.0, 5.0, 10.0, 30.0, 10.0, 0.0]])
    class_map = rasterize_boxes(boxes, np.array([car, 1]), R, SIZE)
    row, col, _ = geometry_cell(20.0, 0.2)
    assert class_map[row, col] == car  # on top of the building, the car wins
    assert (class_map == car).sum() >= 4
    assert class_map[geometry_cell(20.0, 20.0)[:2]] == 1


def geometry_cell(x, y):
    rc = np.floor(
        geometry.metric_to_grid(torch.tensor([[x, y]], dtype=torch.float64), SIZE, R)[0].numpy() + 0.5
    )
    return int(rc[0]), int(rc[1]), True


def test_lift_splat_puts_a_front_camera_feature_in_front_of_the_agent():
    config = BevEncoderConfig(num_depth_bins=32, depth_min_m=1.0, depth_max_m=64.0)
    f, size, stride = 20.0, 32, 8
    K = torch.tensor([[f, 0.0, 16.0], [0.0, f, 16.0], [0.0, 0.0, 1.0]]).view(1, 1, 3, 3)
    T = torch.eye(4)
    T[:3, :3] = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # looks along agent +x
    T[:3, 3] = torch.tensor([1.0, 0.0, 1.8])
    depths = depth_bin_centres(config)
    points = frustum_points(K, T.view(1, 1, 4, 4), (size // stride, size // stride), stride, depths)
    depth_probs = torch.zeros(1, 1, 32, 4, 4)
    bin_index, pixel = 9, (2, 3)  # feature pixel row 2, col 3: image (u, v) = (27.5, 19.5), right of centre
    depth_probs[0, 0, bin_index, pixel[0], pixel[1]] = 1.0
    features = torch.zeros(1, 1, 2, 4, 4)
    features[0, 0, 0, pixel[0], pixel[1]] = 1.0
    bev = lift_splat(depth_probs, features, points, config)[0]
    # constructed depth d along the optical axis: camera (x, y, z) = d * ((u - cx) / f, (v - cy) / f, 1)
    d = float(depths[bin_index])
    x_agent, y_agent = 1.0 + d, -d * (27.5 - 16.0) / f
    row, col, _ = geometry_cell(x_agent, y_agent)
    assert row < SIZE // 2 and col > SIZE // 2  # in front of the agent, on its right
    assert bev[0, row, col] == 1.0 and bev[0].sum() == 1.0 and bev[1].abs().sum() == 0


def test_lidar_point_at_10m_ahead_4m_left_fills_its_cell_only():
    branch = LidarBranch(BevEncoderConfig()).eval()
    points = torch.tensor([[[10.0, 4.0, 0.5, 0.8], [200.0, 0.0, 0.5, 0.8], [-5.0, -5.0, 0.5, 0.8]]])
    mask = torch.tensor([[True, True, False]])  # the third point is padding
    with torch.no_grad():
        pillars = branch.pillar_map(points, mask)[0]
    occupied = set(map(tuple, torch.nonzero(pillars.abs().sum(0)).tolist()))
    # row = floor((64 - 10) / 2) = 27, col = floor((64 - 4) / 2) = 30 (docs/data_format.md)
    assert occupied == {(27, 30)} == {geometry_cell(10.0, 4.0)[:2]}
