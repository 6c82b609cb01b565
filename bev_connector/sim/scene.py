"""One Sionna RT scene per episode, built once from boxes; vehicles are moved per frame without reloading.

The scene is a Mitsuba XML document whose shapes are PLY box meshes (`meshes.box_mesh`) written to a temporary
folder, loaded with `merge_shapes=False` (otherwise all vehicles of one material become one object) and Mitsuba's
`optimize=False`. Per frame, `move_vehicles` writes the new corners into `scene.mi_scene_params[...
".vertex_positions"]`, calls `update()` and `scene.scene_geometry_updated()` (~1 ms; setting `.position` per object
would rebuild the acceleration structure each time).

Shape ids: `ground`, `static-<id>` (buildings, pole; id >= 10000), `vehicle-<id>` (id < 10000).
`shape_object_ids` is a lookup table from a hit shape to the dataset's object id: index it with
`dr.reinterpret_array(mi.UInt32, si.shape)` of a `SurfaceInteraction3f` (the shape's Dr.Jit registry index);
the ground gives `-1`, a miss (index 0) gives `NO_HIT` (-2). `EpisodeScene.object_ids(si)` does this.
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass

import numpy as np

from .llvm import ensure_llvm
from .meshes import box_mesh, write_ply
from .town import GROUND_MATERIAL, Town

VEHICLE_MATERIAL = "metal"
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


@dataclass
class EpisodeScene:
    """The radio scene of one episode and the bookkeeping to move its vehicles.

    Attributes:
        scene: the `sionna.rt.Scene`.
        vehicle_ids: `[M]` ids of the vehicle shapes, in the order `move_vehicles` expects boxes.
        object_id_of_name: Mitsuba shape id -> object id (for `lidar.ShapeIdTable`).
        shape_object_ids: `[R]` int32 lookup table: registry index of a Mitsuba shape -> object id (vehicle id,
            static id, -1 for the ground, `NO_HIT` for index 0 = no shape and for indices that are not ours).
    """

    scene: object
    vehicle_ids: np.ndarray
    shape_object_ids: np.ndarray
    object_id_of_name: dict[str, int]
    _vertex_keys: list[str]

    @property
    def mi_scene(self):
        """The Mitsuba scene (for LiDAR `ray_intersect` and line-of-sight `ray_test`)."""
        return self.scene.mi_scene

    def object_ids(self, surface_interaction) -> np.ndarray:
        """`[N]` int32 object ids of the shapes hit by a `mi.SurfaceInteraction3f` (`NO_HIT` where missed)."""
        import drjit as dr
        import mitsuba as mi

        index = np.asarray(dr.reinterpret_array(mi.UInt32, surface_interaction.shape), dtype=np.int64)
        index = np.where(index < len(self.shape_object_ids), index, 0)
        return self.shape_object_ids[index]

    def move_vehicles(self, boxes: np.ndarray) -> None:
        """Place every vehicle at `boxes [M, 7]` (`cx, cy, cz, l, w, h, yaw`, rows in `vehicle_ids` order)."""
        import mitsuba as mi

        boxes = np.asarray(boxes, dtype=np.float64)
        if boxes.shape != (len(self.vehicle_ids), 7):
            raise ValueError(f"boxes must be [{len(self.vehicle_ids)}, 7], got {list(boxes.shape)}")
        params = self.scene.mi_scene_params
        for key, box in zip(self._vertex_keys, boxes, strict=True):
            vertices, _ = box_mesh(box[:3], box[3:6], float(box[6]))
            params[key] = mi.Float(vertices.reshape(-1).astype(np.float32))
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

    with tempfile.TemporaryDirectory(dir=workdir) as folder:
        shapes: list[tuple[str, str, str]] = []
        object_ids: list[int] = []
        extent = town.ground_extent_m
        ground_v = np.array(
            [[-extent, -extent, 0], [extent, -extent, 0], [extent, extent, 0], [-extent, extent, 0]]
        )
        write_ply(os.path.join(folder, "ground.ply"), ground_v, np.array([[0, 1, 2], [0, 2, 3]]))
        shapes.append(("ground", "ground.ply", GROUND_MATERIAL))
        object_ids.append(-1)
        for box, sid, material in zip(town.static_boxes, town.static_ids, town.static_materials, strict=True):
            name = f"static-{int(sid)}"
            write_ply(os.path.join(folder, name + ".ply"), *box_mesh(box[:3], box[3:6], float(box[6])))
            shapes.append((name, name + ".ply", material))
            object_ids.append(int(sid))
        for box, vid in zip(vehicle_boxes, vehicle_ids, strict=True):
            name = f"vehicle-{int(vid)}"
            write_ply(os.path.join(folder, name + ".ply"), *box_mesh(box[:3], box[3:6], float(box[6])))
            shapes.append((name, name + ".ply", VEHICLE_MATERIAL))
            object_ids.append(int(vid))
        xml_path = os.path.join(folder, "scene.xml")
        materials = {material for _, _, material in shapes}
        with open(xml_path, "w") as handle:
            handle.write(_xml(materials, shapes))
        scene = load_scene(xml_path, merge_shapes=False)
    scene.frequency = float(frequency_hz)

    id_of_name = {name: oid for (name, _, _), oid in zip(shapes, object_ids, strict=True)}
    import drjit as dr

    mi_shapes = scene.mi_scene.shapes()
    registry = [int(dr.reinterpret_array(mi.UInt32, mi.ShapePtr(shape))[0]) for shape in mi_shapes]
    shape_object_ids = np.full(max(registry) + 1, NO_HIT, dtype=np.int32)
    for index, shape in zip(registry, mi_shapes, strict=True):
        shape_object_ids[index] = id_of_name[shape.id()]
    params = scene.mi_scene_params
    vertex_keys = []
    for vid in vehicle_ids:
        key = f"vehicle-{int(vid)}.vertex_positions"
        if key not in params:
            raise RuntimeError(
                f"the radio scene has no parameter {key}: was it loaded with merge_shapes=False?"
            )
        vertex_keys.append(key)
    return EpisodeScene(
        scene, np.asarray(vehicle_ids, dtype=np.int32), shape_object_ids, id_of_name, vertex_keys
    )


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
