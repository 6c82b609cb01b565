"""RGB cameras rendered by Mitsuba: where objects appear, K/extrinsics consistency, variant switching, weather."""

from __future__ import annotations

import numpy as np
import pytest
from sensor_scenes import RADIO_VARIANT, import_mitsuba_radio, sionna_box_scene

from bev_connector.sim.cameras import (
    RGB_VARIANT,
    CameraConfig,
    CameraRig,
    camera_extrinsics,
    camera_intrinsics,
    mitsuba_variant,
)
from bev_connector.sim.lidar import ShapeIdTable, cast_lidar
from bev_connector.sim.weather import WeatherConfig, weather_config

SMALL = CameraConfig(width=48, height=40, spp=4)
EGO = np.array([0.0, 0.0, 0.75, 4.5, 1.8, 1.5, 0.0])  # the ego car, its front edge at x = 2.25


def orange_mask(image: np.ndarray) -> np.ndarray:
    """Pixels of a truck (orange: red high, blue low); sky, asphalt and the blue ego car are not."""
    rgb = image.astype(np.float32)
    return (rgb[..., 0] > 70) & (rgb[..., 0] > 1.3 * rgb[..., 1]) & (rgb[..., 0] > 2.2 * rgb[..., 2])


def rig_with(
    truck_boxes: np.ndarray, config: CameraConfig = SMALL, weather: str | WeatherConfig = "noon", static=None
) -> CameraRig:
    import_mitsuba_radio()
    vehicles = np.vstack([EGO, truck_boxes])
    static = np.zeros((0, 7)) if static is None else static
    return CameraRig(
        static, ["building"] * len(static), vehicles, ["car"] + ["truck"] * len(truck_boxes), [0], config,
        weather_config(weather) if isinstance(weather, str) else weather,
    )  # fmt: skip


def test_box_ahead_in_centre_of_front_view():
    truck = np.array([[15.0, 0.0, 1.5, 2.0, 2.0, 3.0, 0.0]])
    rig = rig_with(truck)
    images = rig.render_episode(np.vstack([EGO, truck])[None], np.eye(4)[None, None])
    assert images.shape == (1, 1, 3, SMALL.height, SMALL.width, 3) and images.dtype == np.uint8
    front, left, right = images[0, 0]
    # the depth through the front view's centre: the truck's rear face (x = 14) from the camera (x = 2.25)
    depth = rig.depth_maps()[0]
    centre = depth[SMALL.height // 2 - 1 : SMALL.height // 2 + 1, SMALL.width // 2 - 1 : SMALL.width // 2 + 1]
    np.testing.assert_allclose(centre, 11.75, rtol=2e-3)
    assert np.isinf(depth[0]).any()  # sky at the top
    mask = orange_mask(front)
    assert mask.sum() > 10
    rows, cols = np.nonzero(mask)
    assert abs(cols.mean() - (SMALL.width - 1) / 2) < 1.5  # centred left-right
    assert not orange_mask(left).any() and not orange_mask(right).any()


def test_left_camera_sees_box_on_the_left_and_vehicles_move():
    truck0 = np.array([[8.0, 12.0, 1.5, 3.0, 3.0, 3.0, 0.0]])  # 56 degrees to the left
    truck1 = np.array([[8.0, -12.0, 1.5, 3.0, 3.0, 3.0, 0.0]])  # the same, to the right, one frame later
    rig = rig_with(truck0)
    frames = np.stack([np.vstack([EGO, truck0]), np.vstack([EGO, truck1])])
    images = rig.render_episode(frames, np.repeat(np.eye(4)[None, None], 2, axis=0))
    front, left, right = images[0, 0]
    assert orange_mask(left).sum() > 20 and not orange_mask(right).any() and not orange_mask(front).any()
    front, left, right = images[1, 0]
    assert orange_mask(right).sum() > 20 and not orange_mask(left).any()


def test_intrinsics_and_extrinsics_project_a_point_to_its_pixel():
    config = CameraConfig(width=64, height=48, spp=8, fov_deg=70.0)
    # An agent turned and moved in the world, a small marker box off the optical axis.
    yaw = 0.4
    T_world_agent = np.eye(4)
    T_world_agent[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    T_world_agent[:3, 3] = [5.0, -3.0, 0.0]
    ego = EGO.copy()
    ego[:2], ego[6] = T_world_agent[:2, 3], yaw
    marker_agent = np.array([14.0, 2.5, 2.6, 1.0])  # agent frame, homogeneous
    marker_world = T_world_agent @ marker_agent
    marker = np.array([[*marker_world[:3], 0.6, 0.6, 0.6, yaw]])
    import_mitsuba_radio()
    rig = CameraRig(np.zeros((0, 7)), [], np.vstack([ego, marker]), ["car", "truck"], [0], config)
    image = rig.render_episode(np.vstack([ego, marker])[None], T_world_agent[None, None])[0, 0, 0]
    T_agent_camera = rig.extrinsics[0, 0].astype(np.float64)
    point_camera = np.linalg.inv(T_agent_camera) @ marker_agent
    uvw = rig.intrinsics.astype(np.float64) @ point_camera[:3]
    u, v = uvw[:2] / uvw[2]
    assert 5 < u < config.width - 5 and 5 < v < config.height - 5 and abs(u - config.width / 2) > 8
    rows, cols = np.nonzero(orange_mask(image))
    assert len(rows) >= 4
    # pixel (col, row) covers continuous [col, col + 1): its centre is col + 0.5
    assert abs(cols.mean() + 0.5 - u) < 1.0 and abs(rows.mean() + 0.5 - v) < 1.0


def test_camera_geometry_conventions():
    config = CameraConfig(width=128, height=96, fov_deg=90.0)
    K = camera_intrinsics(config)
    np.testing.assert_allclose(K, [[64, 0, 64], [0, 64, 48], [0, 0, 1]], atol=1e-4)
    T = camera_extrinsics(config, vehicle_length_m=4.0, vehicle_height_m=1.5)
    assert T.shape == (3, 4, 4)
    np.testing.assert_allclose(T[0, :3, 2], [1, 0, 0], atol=1e-6)  # front: optical axis = agent +x
    np.testing.assert_allclose(T[0, :3, 0], [0, -1, 0], atol=1e-6)  # image right = agent right (-y)
    np.testing.assert_allclose(T[0, :3, 1], [0, 0, -1], atol=1e-6)  # image down = agent down
    np.testing.assert_allclose(
        T[1, :3, 2], [np.cos(np.pi / 3), np.sin(np.pi / 3), 0], atol=1e-6
    )  # front_left
    np.testing.assert_allclose(T[:, :3, 3], [[2.0, 0, 1.65]] * 3, atol=1e-6)
    with pytest.raises(ValueError, match="fov_deg"):
        CameraConfig(fov_deg=0.0)


def test_sionna_and_lidar_still_work_after_rgb_pass():
    """Radio variant -> rgb (one episode of renders) -> radio: the Sionna scene gives the same paths."""
    import mitsuba as mi
    import sionna.rt as rt

    scene = sionna_box_scene({10001: np.array([0.0, 15.0, 5.0, 20.0, 2.0, 10.0, 0.0])})
    scene.frequency = 28e9
    scene.tx_array = rt.PlanarArray(num_rows=1, num_cols=1, pattern="iso", polarization="V")
    scene.rx_array = scene.tx_array
    scene.add(rt.Transmitter("rsu", position=mi.Point3f(-10.0, 0.0, 6.0)))
    scene.add(rt.Receiver("ego", position=mi.Point3f(10.0, 0.0, 1.5)))
    solver = rt.PathSolver()

    def gain() -> float:
        paths = solver(scene, max_depth=2, samples_per_src=10000, seed=1)
        a_real, a_imag = paths.a
        return float(np.sum(np.asarray(a_real) ** 2 + np.asarray(a_imag) ** 2))

    table = ShapeIdTable(scene.mi_scene)
    before, lidar_before = gain(), cast_lidar(scene.mi_scene, np.eye(4), table)[1]
    rig = rig_with(np.array([[15.0, 0.0, 1.5, 2.0, 2.0, 3.0, 0.0]]))
    rig.render_episode(np.vstack([EGO, [15.0, 0.0, 1.5, 2.0, 2.0, 3.0, 0.0]])[None], np.eye(4)[None, None])
    assert mi.variant() == RADIO_VARIANT
    after, lidar_after = gain(), cast_lidar(scene.mi_scene, np.eye(4), table)[1]
    assert before > 0 and after == pytest.approx(before, rel=1e-6)
    np.testing.assert_array_equal(lidar_before, lidar_after)
    with pytest.raises(RuntimeError, match="variant"):
        rig.render_frame(np.vstack([EGO, [15.0, 0.0, 1.5, 2.0, 2.0, 3.0, 0.0]]), np.eye(4)[None])


def test_weather_changes_images_and_renders_repeat():
    truck = np.array([[15.0, 0.0, 1.5, 2.0, 2.0, 3.0, 0.0]])
    building = np.array([[30.0, 14.0, 6.0, 10.0, 10.0, 12.0, 0.0]])
    frames, poses = np.vstack([EGO, truck])[None], np.eye(4)[None, None]
    images = {
        w: rig_with(truck, weather=w, static=building).render_episode(frames, poses)
        for w in ("noon", "night", "rain")
    }
    noon, night, rain = (images[w][0, 0].astype(np.float32) for w in ("noon", "night", "rain"))
    assert night.mean() < 0.5 * noon.mean()
    # rain: fog pulls the far truck towards grey (less saturated); the same seed gives the same images
    assert orange_mask(noon[0]).sum() > orange_mask(rain[0]).sum()
    again = rig_with(truck, weather="rain", static=building).render_episode(frames, poses)
    np.testing.assert_array_equal(again, images["rain"])
    # night: the ego's headlights light the truck ahead; street lamps light the scene
    dark = {
        name: rig_with(truck, weather=weather_config("night", **off), static=building)
        .render_episode(frames, poses)[0, 0].astype(np.float32)
        for name, off in (("no_headlights", {"headlights": False}),
                          ("no_lights", {"headlights": False, "street_lamps": False}))
    }  # fmt: skip
    centre = (
        slice(SMALL.height // 2 - 3, SMALL.height // 2 + 3),
        slice(SMALL.width // 2 - 3, SMALL.width // 2 + 3),
    )
    assert night[0][centre].mean() > dark["no_headlights"][0][centre].mean() + 10
    assert dark["no_headlights"].mean() > dark["no_lights"].mean() + 2
    with mitsuba_variant(RGB_VARIANT):
        assert __import__("mitsuba").variant() == RGB_VARIANT
    assert __import__("mitsuba").variant() == RADIO_VARIANT
