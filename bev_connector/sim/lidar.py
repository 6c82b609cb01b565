"""Rotating LiDAR ray-cast on the same Mitsuba scene the radio uses (Sionna RT's `scene.mi_scene`).

All `beams x azimuths` rays of one sweep are cast with ONE `mi_scene.ray_intersect_preliminary` call (about 1.5 ms
of CPU for 32 x 512; a whole sweep with its numpy post-processing ~6-8 ms of CPU). The incidence angle comes from
a table of triangle normals rather than from Mitsuba's full surface interaction (5x the CPU time of the cast).
It runs in whatever Mitsuba variant the scene was built in (Sionna's `llvm_ad_mono_polarized`): no variant switch.

Object ids (docs/data_format.md): a vehicle id `0 <= id < 10000`, a static object id `>= 10000`, `-1` for the
ground. A hit is mapped to our id through a `ShapeIdTable` built once per scene: the Dr.Jit registry index
of each shape (what `reinterpret_array(UInt32, hit.shape)` returns for a hit) and the hit triangle -> object id.
Shape names are turned into ids by `parse_object_id` (`obj_<id>`, `static-<id>`, `vehicle-<id>`; ground names ->
-1) or by a mapping given by the caller, which gives one id per triangle for a shape merged from many objects.
Rebuild the table if shapes are added or removed (moving vertices keeps it valid: the vehicles' triangle normals
are re-read before every sweep).

Sensor geometry: the LiDAR sits `mount_height_m` above the agent origin (centre of the footprint, on the ground);
the sensor frame is the agent frame shifted up, so points are returned in the AGENT frame (x forward, y left,
z up). Returns of the vehicle carrying the sensor (`self_object_id`) are dropped, as a real sensor masks them.

Intensity: `reflectivity(class) * |cos(incidence)| * min(1, (r_ref / r)^2)` times the weather's wet-surface
scale, in [0, 1]. Weather: random dropouts, two-way extinction in rain and extra range noise (`weather.py`).
"""

from __future__ import annotations

import functools
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np

from .weather import WeatherConfig, lidar_return_probability, weather_config

GROUND_ID = -1
STATIC_ID_START = 10000
_GROUND_NAMES = re.compile(r"(^|[^a-z])(ground|road|floor|terrain|plane)([^a-z]|$)", re.IGNORECASE)
_OBJ_ID = re.compile(r"(?:obj_|static-|vehicle-)(\d+)")


@dataclass(frozen=True)
class LidarConfig:
    """A rotating LiDAR (defaults: a 32-beam unit like the Velodyne VLP-32C).

    Attributes:
        beams: number of vertical channels.
        azimuths: horizontal samples per sweep (360 degrees).
        fov_down_deg, fov_up_deg: lowest and highest beam elevation (beams uniformly spaced in between).
        max_range_m: rays beyond this give no return.
        min_range_m: returns closer than this are discarded (the sensor's blind zone).
        mount_height_m: sensor height above the ground (agent frame z); for a vehicle taller than
            `mount_height_m - roof_clearance_m` use `sensor_height_for`.
        roof_clearance_m: minimal distance of the sensor above the vehicle's roof.
        range_noise_m: Gaussian range noise std (dry weather).
        reference_range_m: below it the intensity does not fall with range.
        reflectivity_vehicle, reflectivity_static, reflectivity_ground: diffuse reflectivity per object kind.
    """

    beams: int = 32
    azimuths: int = 512
    fov_down_deg: float = -25.0
    fov_up_deg: float = 15.0
    max_range_m: float = 100.0
    min_range_m: float = 0.5
    mount_height_m: float = 1.9
    roof_clearance_m: float = 0.3
    range_noise_m: float = 0.02
    reference_range_m: float = 10.0
    reflectivity_vehicle: float = 0.6
    reflectivity_static: float = 0.35
    reflectivity_ground: float = 0.15

    def __post_init__(self) -> None:
        if self.beams < 1 or self.azimuths < 1:
            raise ValueError(
                f"LidarConfig.beams and .azimuths must be >= 1, got {self.beams}, {self.azimuths}"
            )
        if not -90.0 <= self.fov_down_deg <= self.fov_up_deg <= 90.0:
            raise ValueError(
                "LidarConfig needs -90 <= fov_down_deg <= fov_up_deg <= 90, got "
                f"{self.fov_down_deg}, {self.fov_up_deg}"
            )
        if not 0.0 <= self.min_range_m < self.max_range_m:
            raise ValueError(
                f"LidarConfig needs 0 <= min_range_m < max_range_m, got {self.min_range_m}, {self.max_range_m}"
            )
        for name in ("range_noise_m", "mount_height_m", "roof_clearance_m"):
            if getattr(self, name) < 0:
                raise ValueError(f"LidarConfig.{name} must be >= 0, got {getattr(self, name)}")
        if self.reference_range_m <= 0:
            raise ValueError(f"LidarConfig.reference_range_m must be > 0, got {self.reference_range_m}")

    def directions(self) -> np.ndarray:
        """Unit ray directions `[beams * azimuths, 3]` in the sensor frame, beam-major (row = beam)."""
        elevation = np.radians(np.linspace(self.fov_down_deg, self.fov_up_deg, self.beams))
        azimuth = np.arange(self.azimuths) * (2.0 * np.pi / self.azimuths)
        el, az = np.meshgrid(elevation, azimuth, indexing="ij")
        return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=-1).reshape(
            -1, 3
        )


def sensor_height_for(vehicle_height_m: float, config: LidarConfig) -> float:
    """Mount height for a vehicle: `config.mount_height_m`, raised above a taller vehicle's roof."""
    return max(config.mount_height_m, float(vehicle_height_m) + config.roof_clearance_m)


def parse_object_id(name: str) -> int:
    """Our object id from a scene shape's name: `obj_<id>`, `static-<id>`, `vehicle-<id>` -> id (the names of
    `scene.build_episode_scene` and of the tests); ground / road / floor names -> -1.

    Raises:
        ValueError: a name that follows neither form.
    """
    match = _OBJ_ID.search(name)
    if match:
        return int(match.group(1))
    if _GROUND_NAMES.search(name):
        return GROUND_ID
    raise ValueError(
        f"cannot map scene shape {name!r} to an object id: name it 'obj_<id>' or 'ground', or pass a mapping"
    )


class ShapeIdTable:
    """Maps a Mitsuba hit (shape pointer, triangle) to our object id and a LiDAR reflectivity; build once per scene.

    A shape stands for one object, or for many when boxes were merged into one mesh (`scene.build_episode_scene`
    merges the buildings of a material, and all vehicles): such a shape's mapping gives one id per triangle.

    Args:
        mi_scene: the Mitsuba scene (e.g. `sionna_scene.mi_scene`).
        object_id_of: shape name (Mitsuba id with Sionna's `mesh-` prefix removed) -> object id, or `[F]` ids of
            the shape's F triangles, as a mapping (names missing from it fall back to `parse_object_id`) or a
            function; default `parse_object_id`.
        config: the LiDAR whose reflectivities the table holds; default `LidarConfig()`.
    """

    def __init__(
        self,
        mi_scene: object,
        object_id_of: Mapping[str, int | np.ndarray] | Callable[[str], int | np.ndarray] | None = None,
        config: LidarConfig | None = None,
    ) -> None:
        import drjit as dr
        import mitsuba as mi

        config = config or LidarConfig()
        if object_id_of is None:
            lookup: Callable[[str], int | np.ndarray] = parse_object_id
        elif isinstance(object_id_of, Mapping):
            mapping = dict(object_id_of)
            lookup = lambda name: mapping[name] if name in mapping else parse_object_id(name)  # noqa: E731
        else:
            lookup = object_id_of
        self.scene = mi_scene
        self.names: list[str] = []
        shapes = list(mi_scene.shapes())
        pointers = [int(dr.reinterpret_array(mi.UInt32, mi.ShapePtr(shape))[0]) for shape in shapes]
        size = max(pointers, default=0) + 1
        # Row of (shape, triangle) in the per-triangle tables = offset[shape] + triangle. Index 0 is the null
        # pointer (no hit); it is never looked up because misses are removed first.
        self._face_offset = np.zeros(size, dtype=np.int64)
        self._known = np.zeros(size, dtype=bool)
        faces_of: list[np.ndarray] = []
        ids_of: list[np.ndarray] = []
        # (mesh, offset, faces) of the shapes holding vehicles
        self._dynamic: list[tuple[object, int, np.ndarray]] = []
        self._dynamic_rows: np.ndarray | None = None  # rows of the vehicles' triangles in the normal table
        self._dynamic_faces = np.zeros((0, 3), dtype=np.int64)
        offset = 0
        for shape, pointer in zip(shapes, pointers, strict=True):
            name = shape.id()
            name = name[5:] if name.startswith("mesh-") else name
            self.names.append(name)
            if not shape.is_mesh():
                raise ValueError(f"ShapeIdTable needs triangle meshes; scene shape {shape.id()!r} is not one")
            faces = np.asarray(shape.faces_buffer(), dtype=np.int64).reshape(-1, 3)
            ids = np.asarray(lookup(name), dtype=np.int64)
            if ids.ndim == 0:
                ids = np.full(len(faces), int(ids), dtype=np.int64)
            elif ids.shape != (len(faces),):
                raise ValueError(
                    f"object ids of shape {name!r} must be one id or one per triangle ([{len(faces)}]), "
                    f"got shape {list(ids.shape)}"
                )
            self._face_offset[pointer] = offset
            self._known[pointer] = True
            faces_of.append(faces)
            ids_of.append(ids)
            if np.any((ids >= 0) & (ids < STATIC_ID_START)):
                self._dynamic.append((shape, offset, faces))
            offset += len(faces)
        self._triangle_ids = np.concatenate(ids_of).astype(np.int32) if ids_of else np.zeros(0, np.int32)
        self._triangle_reflectivity = np.where(
            self._triangle_ids == GROUND_ID,
            config.reflectivity_ground,
            np.where(
                self._triangle_ids >= STATIC_ID_START, config.reflectivity_static, config.reflectivity_vehicle
            ),
        ).astype(np.float32)
        # Face normals of every triangle; static shapes are read once, vehicles again before every sweep.
        self._normals = np.zeros((offset, 3), dtype=np.float64)
        for shape, pointer, faces in zip(shapes, pointers, faces_of, strict=True):
            start = self._face_offset[pointer]
            self._normals[start : start + len(faces)] = _face_normals(shape, faces)

    def refresh_moving_shapes(self) -> None:
        """Re-read the vertices of the vehicles (they move every frame) and update their triangle normals."""
        if not self._dynamic:
            return
        # One vectorised pass over all vehicles' triangles (a loop of small numpy calls cost ~1.5 ms per sweep).
        vertices = [np.asarray(shape.vertex_positions_buffer(), dtype=np.float64).reshape(-1, 3)
                    for shape, _, _ in self._dynamic]  # fmt: skip
        if self._dynamic_rows is None:
            starts = np.cumsum([0] + [len(v) for v in vertices[:-1]])
            self._dynamic_faces = np.concatenate(
                [f + s for (_, _, f), s in zip(self._dynamic, starts, strict=True)]
            )
            self._dynamic_rows = np.concatenate([np.arange(o, o + len(f)) for _, o, f in self._dynamic])
        corners = np.concatenate(vertices)[self._dynamic_faces]  # [T, 3 corners, 3]
        normal = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
        self._normals[self._dynamic_rows] = normal / np.maximum(
            np.linalg.norm(normal, axis=1, keepdims=True), 1e-12
        )

    def face_normals(self, pointers: np.ndarray, primitives: np.ndarray) -> np.ndarray:
        """World-frame unit normals `[N, 3]` of the hit triangles (`pointers`, `primitives` `[N]`)."""
        return self._normals[self._face_offset[pointers] + primitives]

    def lookup(self, pointers: np.ndarray, primitives: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """`(object_ids int32 [N], reflectivity float32 [N])` of valid hits: shape pointers and triangles `[N]`."""
        pointers = np.asarray(pointers, dtype=np.int64)
        if pointers.size and (pointers.max() >= len(self._known) or not self._known[pointers].all()):
            raise ValueError("a hit shape is not in the ShapeIdTable: shapes were added; rebuild the table")
        rows = self._face_offset[pointers] + np.asarray(primitives, dtype=np.int64)
        return self._triangle_ids[rows], self._triangle_reflectivity[rows]


@functools.lru_cache(maxsize=8)
def _directions(config: LidarConfig) -> np.ndarray:
    directions = config.directions()
    directions.flags.writeable = False
    return directions


def _face_normals(shape: object, faces: np.ndarray) -> np.ndarray:
    vertices = np.asarray(shape.vertex_positions_buffer(), dtype=np.float64).reshape(-1, 3)
    if len(faces) == 0:
        return np.zeros((0, 3))
    a, b, c = vertices[faces[:, 0]], vertices[faces[:, 1]], vertices[faces[:, 2]]
    normal = np.cross(b - a, c - a)
    return normal / np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)


def cast_lidar(
    mi_scene: object,
    T_world_agent: np.ndarray,
    shape_object_ids: ShapeIdTable,
    config: LidarConfig | None = None,
    weather: WeatherConfig | None = None,
    rng: np.random.Generator | None = None,
    mount_height_m: float | None = None,
    self_object_id: int | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """One LiDAR sweep of an agent, cast with a single batched `ray_intersect_preliminary`.

    Args:
        mi_scene: Mitsuba scene in its current state (vehicles already moved for this frame).
        T_world_agent: `[4, 4]` pose of the agent (maps agent coordinates to world coordinates).
        shape_object_ids: the scene's `ShapeIdTable`.
        config: sensor; default `LidarConfig()`.
        weather: default noon (no rain effects).
        rng: noise and dropout source; default `np.random.default_rng(0)`.
        mount_height_m: sensor height in the agent frame; default `config.mount_height_m`.
        self_object_id: id of the vehicle carrying the sensor; its returns are dropped.

    Returns:
        `points float32 [N, 4]` (x, y, z, intensity) in the AGENT frame and `object_ids int32 [N]`; rays without a
        return within range give no point.
    """
    import drjit as dr
    import mitsuba as mi

    if shape_object_ids.scene is not mi_scene:
        raise ValueError("shape_object_ids was built for another scene: build ShapeIdTable(mi_scene)")
    T = np.asarray(T_world_agent, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"T_world_agent must be a 4x4 matrix, got shape {T.shape}")
    config = config or LidarConfig()
    weather = weather or weather_config("noon")
    rng = rng if rng is not None else np.random.default_rng(0)
    height = config.mount_height_m if mount_height_m is None else float(mount_height_m)

    directions_agent = _directions(config)  # sensor axes = agent axes
    origin_world = T[:3, :3] @ np.array([0.0, 0.0, height]) + T[:3, 3]
    directions_world = (directions_agent @ T[:3, :3].T).astype(np.float32)
    n_rays = len(directions_world)
    origins = np.broadcast_to(origin_world.astype(np.float32), (n_rays, 3))
    ray = mi.Ray3f(
        mi.Point3f(*(np.ascontiguousarray(origins[:, k]) for k in range(3))),
        mi.Vector3f(*(np.ascontiguousarray(directions_world[:, k]) for k in range(3))),
    )
    ray.maxt = float(config.max_range_m)
    # Preliminary intersection only (distance, shape, triangle): the full surface interaction costs ~5x more
    # CPU for the same sweep, and the incidence angle only needs the triangle's normal, taken from our table.
    hit = mi_scene.ray_intersect_preliminary(ray)
    valid_mask, shape_index = hit.is_valid(), dr.reinterpret_array(mi.UInt32, hit.shape)
    dr.eval(valid_mask, hit.t, shape_index, hit.prim_index)  # one kernel for all outputs
    valid = np.asarray(valid_mask, dtype=bool)
    distance = np.asarray(hit.t, dtype=np.float64)
    pointers = np.asarray(shape_index, dtype=np.int64)
    primitives = np.asarray(hit.prim_index, dtype=np.int64)

    keep = valid & (distance >= config.min_range_m) & (distance <= config.max_range_m)
    index = np.flatnonzero(keep)
    object_ids, reflectivity = shape_object_ids.lookup(pointers[index], primitives[index])
    if self_object_id is not None:
        not_self = object_ids != self_object_id
        index, object_ids, reflectivity = index[not_self], object_ids[not_self], reflectivity[not_self]
    distance = distance[index]
    shape_object_ids.refresh_moving_shapes()
    normals = shape_object_ids.face_normals(pointers[index], primitives[index])

    # Weather: dropouts (random + two-way extinction), then range noise (sensor + rain).
    survive = rng.random(len(index)) < lidar_return_probability(distance, weather)
    index, object_ids, reflectivity = index[survive], object_ids[survive], reflectivity[survive]
    distance, normals = distance[survive], normals[survive]
    noise_std = float(np.hypot(config.range_noise_m, weather.lidar_range_noise_m))
    measured = distance + rng.normal(0.0, noise_std, len(index)) if noise_std > 0 else distance

    cos_incidence = np.abs(np.sum(normals @ T[:3, :3] * directions_agent[index], axis=-1))
    falloff = np.minimum(1.0, (config.reference_range_m / np.maximum(distance, 1e-6)) ** 2)
    intensity = np.clip(reflectivity * cos_incidence * falloff * weather.lidar_intensity_scale, 0.0, 1.0)

    xyz = directions_agent[index] * measured[:, None] + np.array([0.0, 0.0, height])
    points = np.concatenate([xyz, intensity[:, None]], axis=1).astype(np.float32)
    return points, object_ids.astype(np.int32)
