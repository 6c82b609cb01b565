"""One Sionna RT scene per episode, built once from boxes; vehicles are moved per frame without reloading.

The scene is a Mitsuba XML document of a few PLY triangle meshes (`meshes.box_mesh`) written to a temporary folder
and loaded with `merge_shapes=False`: the ground, one mesh per material holding all static boxes of that material
(`statics-<material>`: buildings, the RSU pole) and one mesh holding all vehicles (`vehicles`, metal), 12
triangles per box in the order of the boxes. So few shapes matter: every PathSolver call traces Sionna's
shoot-and-bounce loops over each shape of the scene, and one shape per object (about 75 on `small`) made a solve
1.8x slower for the same paths (docs/simulator.md, "Measured cost"). Per frame, `move_vehicles` writes all new
corners into `scene.mi_scene_params["vehicles.vertex_positions"]`, calls `update()` and
`scene.scene_geometry_updated()` (setting `.position` per object would rebuild the acceleration structure).

A hit is mapped to the dataset's object id (vehicle id < 10000, static id >= 10000, -1 for the ground) by its
shape and triangle: `EpisodeScene.object_ids(si)` for a `SurfaceInteraction3f`, `EpisodeScene.triangle_ids` per
shape name for `lidar.ShapeIdTable`.
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass

import numpy as np

from .lidar import ShapeIdTable
from .llvm import ensure_llvm
from .meshes import BOX_FACES, boxes_array_mesh, write_ply
from .town import GROUND_MATERIAL, Town

VEHICLE_MATERIAL = "metal"
VEHICLES_SHAPE = "vehicles"
NO_HIT = -2
RADIO_VARIANT = "llvm_ad_mono_polarized"


def _xml(materials: set[str], shapes: list[tuple[str, str, str]]) -> str:
    lines = ['<scene version="2.1.0">']
    for material in sorted(materials):
        lines.append(
            f'  <bsdf type="itu-radio-material" id="mat-{material}">'
            f'<string name="type" value="{material}"/><float name="thickness" value="0.2"/></bsdf>'
        )
    for shape_id, filename, material in shapes:
        lines.append(
            f'  <shape type="ply" id="{shape_id}"><string name="filename" value="{filename}"/>'
            f'<boolean name="face_normals" value="true"/><ref id="mat-{material}" name="bsdf"/></shape>'
        )
    lines.append("</scene>")
    return "\n".join(lines)


def _merged_boxes(boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One mesh of `boxes [M, 7]`: `(vertices [8M, 3] float32, faces [12M, 3])`, box k's triangles 12k..12k+11."""
    vertices, faces = boxes_array_mesh(boxes)
    offsets = 8 * np.arange(len(boxes))[:, None, None]
    return vertices.reshape(-1, 3), (faces[None] + offsets).reshape(-1, 3)


@dataclass
class EpisodeScene:
    """The radio scene of one episode and the bookkeeping to move its vehicles.

    Attributes:
        scene: the `sionna.rt.Scene`.
        vehicle_ids: `[M]` vehicle ids, in the order `move_vehicles` expects boxes.
        triangle_ids: shape name -> `[F]` int32 object id of each of its triangles (for `lidar.ShapeIdTable`).
    """

    scene: object
    vehicle_ids: np.ndarray
    triangle_ids: dict[str, np.ndarray]
    _id_table: ShapeIdTable

    @property
    def mi_scene(self):
        """The Mitsuba scene (for LiDAR `ray_intersect` and line-of-sight `ray_test`)."""
        return self.scene.mi_scene

    def object_ids(self, surface_interaction) -> np.ndarray:
        """`[N]` int32 object ids of the hits of a `mi.SurfaceInteraction3f` (`NO_HIT` where missed)."""
        import drjit as dr
        import mitsuba as mi

        pointers = np.asarray(dr.reinterpret_array(mi.UInt32, surface_interaction.shape), dtype=np.int64)
        triangles = np.asarray(surface_interaction.prim_index, dtype=np.int64)
        ids = np.full(len(pointers), NO_HIT, dtype=np.int32)
        hit = pointers != 0  # the null pointer: a miss
        ids[hit] = self._id_table.lookup(pointers[hit], triangles[hit])[0]
        return ids

    def move_vehicles(self, boxes: np.ndarray) -> None:
        """Place every vehicle at `boxes [M, 7]` (`cx, cy, cz, l, w, h, yaw`, rows in `vehicle_ids` order)."""
        import mitsuba as mi

        boxes = np.asarray(boxes, dtype=np.float64)
        if boxes.shape != (len(self.vehicle_ids), 7):
            raise ValueError(f"boxes must be [{len(self.vehicle_ids)}, 7], got {list(boxes.shape)}")
        if not len(boxes):
            return
        params = self.scene.mi_scene_params
        vertices, _ = _merged_boxes(boxes)
        params[f"{VEHICLES_SHAPE}.vertex_positions"] = mi.Float(vertices.reshape(-1))
        params.update()
        self.scene.scene_geometry_updated()


def build_episode_scene(
    town: Town,
    vehicle_boxes: np.ndarray,
    vehicle_ids: np.ndarray,
    frequency_hz: float,
    workdir: str | None = None,
) -> EpisodeScene:
    """Build the Sionna RT scene of an episode (town + ground + vehicles at their first-frame boxes).

    Args:
        town: the static world.
        vehicle_boxes: `[M, 7]` vehicle boxes of the first frame.
        vehicle_ids: `[M]` their ids.
        frequency_hz: carrier frequency (materials are evaluated there).
        workdir: where to write the PLY meshes (a temporary folder, removed after loading, by default).

    Returns:
        The `EpisodeScene`.
    """
    ensure_llvm()
    import mitsuba as mi

    if mi.variant() != RADIO_VARIANT:
        mi.set_variant(RADIO_VARIANT)
    from sionna.rt import load_scene

    vehicle_boxes = np.asarray(vehicle_boxes, dtype=np.float64).reshape(-1, 7)
    vehicle_ids = np.asarray(vehicle_ids, dtype=np.int32).reshape(-1)
    if len(vehicle_boxes) != len(vehicle_ids):
        raise ValueError(
            f"vehicle_boxes [{len(vehicle_boxes)}, 7] and vehicle_ids [{len(vehicle_ids)}] differ"
        )
    faces_per_box = len(BOX_FACES)
    with tempfile.TemporaryDirectory(dir=workdir) as folder:
        shapes: list[tuple[str, str, str]] = []
        triangle_ids: dict[str, np.ndarray] = {}

        def add(name: str, material: str, vertices: np.ndarray, faces: np.ndarray, ids: np.ndarray) -> None:
            write_ply(os.path.join(folder, name + ".ply"), vertices, faces)
            shapes.append((name, name + ".ply", material))
            triangle_ids[name] = np.asarray(ids, dtype=np.int32)

        extent = town.ground_extent_m
        ground_v = np.array(
            [[-extent, -extent, 0], [extent, -extent, 0], [extent, extent, 0], [-extent, extent, 0]]
        )
        add("ground", GROUND_MATERIAL, ground_v, np.array([[0, 1, 2], [0, 2, 3]]), np.full(2, -1))
        materials = np.asarray(town.static_materials)
        for material in sorted(set(town.static_materials)):
            rows = np.flatnonzero(materials == material)
            add(
                f"statics-{material}",
                material,
                *_merged_boxes(town.static_boxes[rows]),
                np.repeat(town.static_ids[rows], faces_per_box),
            )
        if len(vehicle_boxes):
            add(
                VEHICLES_SHAPE,
                VEHICLE_MATERIAL,
                *_merged_boxes(vehicle_boxes),
                np.repeat(vehicle_ids, faces_per_box),
            )
        xml_path = os.path.join(folder, "scene.xml")
        with open(xml_path, "w") as handle:
            handle.write(_xml({material for _, _, material in shapes}, shapes))
        scene = load_scene(xml_path, merge_shapes=False)
    scene.frequency = float(frequency_hz)

    if len(vehicle_boxes) and f"{VEHICLES_SHAPE}.vertex_positions" not in scene.mi_scene_params:
        raise RuntimeError(
            f"the radio scene has no parameter {VEHICLES_SHAPE}.vertex_positions: was it loaded with "
            "merge_shapes=False?"
        )
    return EpisodeScene(scene, vehicle_ids, triangle_ids, ShapeIdTable(scene.mi_scene, triangle_ids))


def segment_obstructions(
    episode_scene: EpisodeScene, start: np.ndarray, end: np.ndarray, max_hits: int = 8
) -> list[int]:
    """Object ids met along the segment `start -> end` (`[3]` each), in order from `start` (ground excluded).

    Casts one ray at a time in the radio scene's current geometry and continues just behind each hit.
    """
    import mitsuba as mi

    start = np.asarray(start, dtype=np.float64)
    direction = np.asarray(end, dtype=np.float64) - start
    length = float(np.linalg.norm(direction))
    direction /= max(length, 1e-9)
    hits: list[int] = []
    travelled = 0.0
    for _ in range(max_hits):
        origin = start + direction * travelled
        ray = mi.Ray3f(mi.Point3f(*map(float, origin)), mi.Vector3f(*map(float, direction)))
        ray.maxt = float(length - travelled)
        si = episode_scene.mi_scene.ray_intersect(ray)
        if not bool(np.asarray(si.is_valid())[0]):
            break
        object_id = int(episode_scene.object_ids(si)[0])
        if object_id != -1 and object_id not in hits:
            hits.append(object_id)
        travelled += float(np.asarray(si.t)[0]) + 1e-3
        if travelled >= length:
            break
    return hits
