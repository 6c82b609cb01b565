"""Box meshes, the procedural town and the radio scene built from them."""

from __future__ import annotations

import numpy as np

from bev_connector.sim.config import preset_config
from bev_connector.sim.meshes import BOX_FACES, box_mesh
from bev_connector.sim.town import GROUND_MATERIAL, build_town


def test_box_mesh_is_closed_oriented_and_rotated():
    vertices, faces = box_mesh(np.array([1.0, 2.0, 0.75]), np.array([4.0, 2.0, 1.5]), np.pi / 2)
    assert vertices.shape == (8, 3) and faces.shape == (12, 3)
    # yaw 90 degrees: the 4 m length now runs along y
    np.testing.assert_allclose(vertices.min(axis=0), [0.0, 0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(vertices.max(axis=0), [2.0, 4.0, 1.5], atol=1e-6)
    centre = vertices.mean(axis=0)
    for face in BOX_FACES:
        a, b, c = vertices[face].astype(np.float64)
        normal = np.cross(b - a, c - a)
        assert np.dot(normal, (a + b + c) / 3 - centre) > 0  # outward
    # every edge is shared by exactly two triangles: a closed surface
    edges = {}
    for face in BOX_FACES:
        for i in range(3):
            edge = tuple(sorted((int(face[i]), int(face[(i + 1) % 3]))))
            edges[edge] = edges.get(edge, 0) + 1
    assert set(edges.values()) == {2}


def test_town_materials_are_defined_at_the_carrier():
    from sionna.rt.radio_materials.itu import ITU_MATERIALS_PROPERTIES

    config = preset_config("small")
    town = build_town(config.town, config.rng(0, "town"))
    frequency_ghz = config.radio.frequency_hz / 1e9
    for material in {*town.static_materials, GROUND_MATERIAL}:
        ranges = ITU_MATERIALS_PROPERTIES[material]
        assert any(low <= frequency_ghz <= high for low, high in ranges), material
    assert len(set(np.round(town.static_boxes[:, 5]))) > 5  # varied heights
    assert np.all(town.static_ids >= 10000) and len(set(town.static_ids)) == len(town.static_ids)
    # the RSU stands on its pole, above cars and vans, on the far sidewalk of the cross street of its approach,
    # down the arm to that approach's right
    pole = town.static_boxes[town.static_classes.index("pole")]
    assert np.allclose(pole[:2], town.rsu_position[:2]) and town.rsu_position[2] > pole[5] > 2.4
    offset = town.rsu_position[:2] - town.intersection_xy(*town.rsu_intersection)
    ahead, right = town.rsu_approach, np.array([town.rsu_approach[1], -town.rsu_approach[0]])
    assert (
        config.town.road_width_m / 2 < offset @ ahead < config.town.road_width_m / 2 + config.town.sidewalk_m
    )
    assert np.isclose(offset @ right, config.town.rsu_arm_offset_m)


def _street_link():
    """The smoke town's RSU link to a receiver 20 m along its sidewalk, with one van parked clear of the path.

    Returns `(scene, link, rsu, receiver, away, on_path)`: `away` and `on_path` are `[1, 7]` boxes for the van,
    the second standing on the path, tall enough to cut it.
    """
    from bev_connector.sim.radio import RadioLink
    from bev_connector.sim.scene import build_episode_scene

    config = preset_config("smoke")
    town = build_town(config.town, config.rng(0, "town"))
    rsu = town.rsu_position
    along = -np.array([town.rsu_approach[1], -town.rsu_approach[0]])
    receiver = np.array([*(rsu[:2] + 20.0 * along), 1.5])
    away = np.array([[rsu[0], rsu[1] + 40.0, 1.2, 5.2, 2.0, 2.4, 0.0]], dtype=np.float32)
    scene = build_episode_scene(town, away, np.array([7]), config.radio.frequency_hz)
    object_ids = np.concatenate(list(scene.triangle_ids.values()))
    assert set(object_ids.tolist()) == {-1, 7, *town.static_ids.tolist()}
    midpoint = (rsu + receiver) / 2
    on_path = np.array([[midpoint[0], midpoint[1], 0.0, 5.2, 2.0, 8.4, 0.0]], dtype=np.float32)
    on_path[0, 2] = on_path[0, 5] / 2  # standing on the ground
    return scene, RadioLink(scene.scene, config.radio, rsu), rsu, receiver, away, on_path


def test_radio_scene_moves_vehicles_and_maps_shapes_to_ids():
    from bev_connector.sim.scene import segment_obstructions

    scene, link, rsu, receiver, away, on_path = _street_link()
    assert link.solve(receiver).los
    scene.move_vehicles(on_path)
    blocked = link.solve(receiver)
    assert not blocked.los and segment_obstructions(scene, rsu, receiver)[0] == 7
    scene.move_vehicles(away)
    assert link.solve(receiver).los


def test_solves_without_loop_optimisation_give_the_same_links():
    import drjit as dr

    scene, link, _, receiver, away, on_path = _street_link()
    before = dr.flag(dr.JitFlag.OptimizeLoops)
    for boxes in (away, on_path):
        scene.move_vehicles(boxes)
        link.optimize_loops = True
        optimised = link.solve(receiver)
        link.optimize_loops = False
        plain = link.solve(receiver)
        assert plain == optimised  # power, LoS flag, path count and every path's type, power, delay, length
        assert plain.num_paths >= 2  # reflected or diffracted paths too, not the LoS alone
    assert dr.flag(dr.JitFlag.OptimizeLoops) == before  # the solve scopes the flag
