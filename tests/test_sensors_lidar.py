"""LiDAR ray-cast on a real Sionna RT scene: geometry, object ids, agent frame, rain, determinism."""

from __future__ import annotations

import numpy as np
import pytest
from sensor_scenes import import_mitsuba_radio, sionna_box_scene

from bev_connector.sim.lidar import LidarConfig, ShapeIdTable, cast_lidar, parse_object_id, sensor_height_for
from bev_connector.sim.weather import weather_config

WALL_ID, CAR_ID = 10005, 7
# A wall whose near face is the plane x = 19 (centre 20, 2 m thick), and a car to the front-left.
BOXES = {
    WALL_ID: np.array([20.0, 0.0, 5.0, 2.0, 40.0, 10.0, 0.0]),
    CAR_ID: np.array([8.0, 6.0, 0.75, 4.5, 1.8, 1.5, 0.0]),
}
SMALL = LidarConfig(beams=16, azimuths=256)


@pytest.fixture(scope="module")
def scene():
    return sionna_box_scene(BOXES)


@pytest.fixture(scope="module")
def table(scene):
    return ShapeIdTable(scene.mi_scene)


def yaw_pose(x: float, y: float, yaw: float) -> np.ndarray:
    T = np.eye(4)
    T[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    T[:2, 3] = [x, y]
    return T


def test_shape_table_maps_sionna_names(table):
    assert sorted(table.names) == sorted(["obj_10005", "obj_7", "ground"])
    assert parse_object_id("mesh-obj_12") == 12 and parse_object_id("ground") == -1
    with pytest.raises(ValueError, match="obj_<id>"):
        parse_object_id("lamp")


def test_points_on_wall_and_ids(scene, table):
    config = LidarConfig(beams=16, azimuths=256, range_noise_m=0.0)
    points, ids = cast_lidar(scene.mi_scene, np.eye(4), table, config, weather_config("noon"))
    assert points.dtype == np.float32 and ids.dtype == np.int32 and points.shape == (len(ids), 4)
    wall = points[ids == WALL_ID]
    assert len(wall) > 50
    np.testing.assert_allclose(wall[:, 0], 19.0, atol=2e-3)  # every wall return lies on its face
    assert np.all(np.abs(wall[:, 1]) <= 20.0 + 1e-3) and np.all(
        (wall[:, 2] >= 0) & (wall[:, 2] <= 10.0 + 1e-3)
    )
    car = points[ids == CAR_ID]
    assert len(car) > 5  # the car: inside its box footprint, on its surface
    assert np.all(np.abs(car[:, 0] - 8.0) <= 2.25 + 1e-3) and np.all(np.abs(car[:, 1] - 6.0) <= 0.9 + 1e-3)
    ground = points[ids == -1]
    np.testing.assert_allclose(ground[:, 2], 0.0, atol=2e-3)
    assert set(np.unique(ids)) == {-1, CAR_ID, WALL_ID}
    # every return within max range; intensity in [0, 1], a wall seen head-on brighter than far grazing ground
    assert np.all(np.linalg.norm(points[:, :3] - [0, 0, config.mount_height_m], axis=1) <= config.max_range_m)
    assert points[:, 3].min() >= 0 and points[:, 3].max() <= 1
    head_on = wall[np.abs(wall[:, 1]) < 2, 3].mean()
    far_ground = ground[np.linalg.norm(ground[:, :2], axis=1) > 15, 3].mean()
    assert head_on > 3 * far_ground


def test_range_noise_has_configured_std(scene, table):
    config = LidarConfig(beams=16, azimuths=256, range_noise_m=0.05)
    points, ids = cast_lidar(scene.mi_scene, np.eye(4), table, config, rng=np.random.default_rng(1))
    origin = np.array([0.0, 0.0, config.mount_height_m])
    wall = points[ids == WALL_ID, :3] - origin
    true_range = (
        np.linalg.norm(wall, axis=1) * 19.0 / wall[:, 0]
    )  # the noise-free hit is on x = 19 along the ray
    error = np.linalg.norm(wall, axis=1) - true_range
    assert abs(error.std() - 0.05) < 0.015 and abs(error.mean()) < 0.02


def test_agent_frame_box_ahead_appears_at_plus_x(scene, table):
    # Agent at (20, -30) facing world +y (yaw 90 deg): the wall's side face y = -20 is 10 m straight ahead.
    T = yaw_pose(20.0, -30.0, np.pi / 2)
    config = LidarConfig(beams=16, azimuths=256, range_noise_m=0.0)
    points, ids = cast_lidar(scene.mi_scene, T, table, config)
    wall = points[ids == WALL_ID]
    ahead = wall[np.abs(wall[:, 1]) < 0.5]
    assert len(ahead) > 3
    np.testing.assert_allclose(ahead[:, 0], 10.0, atol=2e-3)
    # and back to the world: T @ p lies on the face y = -20
    world = points[ids == WALL_ID, :3] @ T[:3, :3].T + T[:3, 3]
    np.testing.assert_allclose(world[:, 1], -20.0, atol=2e-3)


def test_self_hits_dropped_and_tall_vehicle_mount(scene, table):
    T = yaw_pose(8.0, 6.0, 0.0)  # sensor on the car itself
    _, ids_all = cast_lidar(scene.mi_scene, T, table, SMALL, mount_height_m=1.6)
    _, ids_self = cast_lidar(scene.mi_scene, T, table, SMALL, mount_height_m=1.6, self_object_id=CAR_ID)
    assert np.any(ids_all == CAR_ID) and not np.any(ids_self == CAR_ID)
    assert sensor_height_for(3.2, SMALL) == pytest.approx(3.5) and sensor_height_for(1.5, SMALL) == 1.9


def test_rain_drops_points_and_adds_noise(scene, table):
    noon, _ = cast_lidar(
        scene.mi_scene, np.eye(4), table, SMALL, weather_config("noon"), np.random.default_rng(0)
    )
    rain, rain_ids = cast_lidar(
        scene.mi_scene, np.eye(4), table, SMALL, weather_config("rain"), np.random.default_rng(0)
    )
    assert len(rain) < 0.97 * len(noon)
    wall = rain[rain_ids == WALL_ID, :3] - [0, 0, SMALL.mount_height_m]
    error = np.linalg.norm(wall, axis=1) * (1 - 19.0 / wall[:, 0])
    assert error.std() > 0.03  # sqrt(0.02^2 + 0.03^2) = 0.036
    heavier = weather_config("rain", lidar_dropout=0.5)
    fewer, _ = cast_lidar(scene.mi_scene, np.eye(4), table, SMALL, heavier, np.random.default_rng(0))
    assert abs(len(fewer) / len(rain) - 0.5 / 0.95) < 0.05


def test_determinism_by_seed(scene, table):
    rain = weather_config("rain")
    a = cast_lidar(scene.mi_scene, np.eye(4), table, SMALL, rain, np.random.default_rng(3))
    b = cast_lidar(scene.mi_scene, np.eye(4), table, SMALL, rain, np.random.default_rng(3))
    c = cast_lidar(scene.mi_scene, np.eye(4), table, SMALL, rain, np.random.default_rng(4))
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    assert len(a[0]) != len(c[0]) or not np.array_equal(a[0], c[0])


def test_bad_input(scene, table):
    with pytest.raises(ValueError, match="4x4"):
        cast_lidar(scene.mi_scene, np.eye(3), table, SMALL)
    with pytest.raises(ValueError, match="fov_down_deg"):
        LidarConfig(fov_down_deg=10, fov_up_deg=-10)
    mi = import_mitsuba_radio()
    with pytest.raises(ValueError, match="triangle meshes"):
        ShapeIdTable(mi.load_dict({"type": "scene", "obj_3": {"type": "sphere"}}))
    with pytest.raises(ValueError, match=r"shape 'obj_7' must be one id or one per triangle \(\[12\]\)"):
        ShapeIdTable(scene.mi_scene, {"obj_7": np.array([7, 7, 7])})
    with pytest.raises(ValueError, match="another scene"):
        other = sionna_box_scene({1: BOXES[CAR_ID]})
        cast_lidar(other.mi_scene, np.eye(4), table, SMALL)


def test_moved_vehicle_normals_follow_it():
    import mitsuba as mi

    from bev_connector.sim.meshes import box_mesh

    scene = sionna_box_scene({CAR_ID: BOXES[CAR_ID]})
    table = ShapeIdTable(scene.mi_scene)
    # Turn the car by 90 degrees and put it 10 m ahead: its long side now faces the sensor.
    vertices, _ = box_mesh([10.0, 0.0, 0.75], [4.5, 1.8, 1.5], np.pi / 2)
    scene.mi_scene_params["mesh-obj_7.vertex_positions"] = mi.Float(vertices.reshape(-1))
    scene.mi_scene_params.update()
    scene.scene_geometry_updated()
    config = LidarConfig(beams=16, azimuths=256, range_noise_m=0.0, mount_height_m=1.0)
    points, ids = cast_lidar(scene.mi_scene, np.eye(4), table, config)
    face = points[(ids == CAR_ID) & (np.abs(points[:, 1]) < 0.3)]
    np.testing.assert_allclose(face[:, 0], 10.0 - 1.8 / 2, atol=2e-3)  # the car's flank, width 1.8
    # head-on returns: intensity = reflectivity * cos(0) * (10 / r)^2 with the normal of the moved face
    r = np.linalg.norm(face[:, :3] - [0, 0, 1.0], axis=1)
    cos_incidence = (10.0 - 0.9) / r
    np.testing.assert_allclose(face[:, 3], 0.6 * cos_incidence * np.minimum(1, (10 / r) ** 2), rtol=1e-4)
