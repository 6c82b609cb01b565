"""RGB cameras of every agent, rendered by Mitsuba (`llvm_ad_rgb`) from ONE persistent scene per episode.

Contract with the episode loop (why: switching Mitsuba variants costs ~0.1 s and Dr.Jit warns after ~1000
switches, so it must never happen per frame):

1. Run all radio + LiDAR frames of an episode in Sionna's variant (`llvm_ad_mono_polarized`), keeping the
   vehicle boxes `[F, M, 7]` and the agent poses `T_world_agent [F, A, 4, 4]` of every frame.
2. Build `CameraRig(static_boxes, static_classes, vehicle_boxes[0], vehicle_classes, agent_vehicles, config,
   weather)` and call `rig.render_episode(vehicle_boxes, T_world_agents)` once: it switches to `llvm_ad_rgb`,
   renders every frame (vehicles moved by writing vertex positions, cameras by writing their transforms,
   headlights by rewriting a buffer; nothing is rebuilt) and switches back to the variant that was active before.
   Alternatively, inside one `with mitsuba_variant(RGB_VARIANT):` block, call `rig.render_frame(...)` per frame.
   The Sionna scene keeps working after the switch back (tested).

The vehicle set is fixed for an episode: `M` boxes in a fixed order with fixed classes (a vehicle that leaves the
town can be parked far away or under the ground by the caller).

Cameras (default `front`, `front_left`, `front_right`, yawed 0, +60, -60 degrees, 70 degrees horizontal field of
view each, so together about 190 degrees ahead) sit at the front edge of the roof (`front_inset_m` = 0: the front
view sees nothing of its own vehicle, the side views a lower corner of its flank), `roof_clearance_m` above it.
Frames follow docs/data_format.md: `intrinsics` is the pinhole `K` (pixel `(u, v)` = column, row, continuous
coordinates with pixel centres at `i + 0.5`), `extrinsics` is `T_agent_camera` with the OpenCV camera frame
(x right, y down, z along the optical axis). Mitsuba's camera frame is x left, y up, z forward:
`T_world_mitsuba = T_world_agent @ T_agent_camera @ diag(-1, -1, 1, 1)`.

Materials are coloured per class (buildings in a few sand/grey tones, dark asphalt ground, vehicles by class).
Shading (`shading.py`): direct light on diffuse boxes, the sky and the sun in closed form (the sun with a shadow
ray), street lamps and headlights summed in closed form; anti-aliased by `spp` jittered camera rays per pixel.
Weather (see `weather.py`): noon = sky + sun; night = dim sky + street lamps + a headlight spot per vehicle;
rain = overcast sky, fog from a per-pixel depth map and streaks drawn after rendering.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np

from .meshes import boxes_array_mesh
from .shading import make_direct_integrator
from .weather import WeatherConfig, add_rain_streaks, apply_fog, linear_to_srgb_uint8, weather_config

RGB_VARIANT = "llvm_ad_rgb"
OPENCV_TO_MITSUBA = np.diag([-1.0, -1.0, 1.0, 1.0])

VEHICLE_COLORS = {
    "car": (0.08, 0.18, 0.55),
    "van": (0.75, 0.75, 0.72),
    "truck": (0.85, 0.25, 0.03),
    "bus": (0.85, 0.7, 0.05),
}
BUILDING_TONES = ((0.55, 0.5, 0.42), (0.45, 0.45, 0.47), (0.62, 0.56, 0.5), (0.38, 0.35, 0.33))
STATIC_COLORS = {
    "pole": (0.3, 0.3, 0.32),
    "rsu": (0.9, 0.9, 0.9),
    "sidewalk": (0.5, 0.5, 0.5),
    "road": (0.08, 0.08, 0.09),
    "ground": (0.08, 0.08, 0.09),
    "tree": (0.1, 0.35, 0.1),
}
GROUND_COLOR = (0.08, 0.08, 0.09)
DEFAULT_COLOR = (0.5, 0.5, 0.5)


@dataclass(frozen=True)
class CameraSpec:
    """One camera of a vehicle: its name and its yaw about the agent's z axis (degrees, + = to the left)."""

    name: str
    yaw_deg: float
    pitch_deg: float = 0.0


DEFAULT_CAMERAS = (CameraSpec("front", 0.0), CameraSpec("front_left", 60.0), CameraSpec("front_right", -60.0))


@dataclass(frozen=True)
class CameraConfig:
    """Cameras of every agent and the renderer's fidelity.

    Attributes:
        width, height: image size in pixels (default 128 x 128).
        fov_deg: horizontal field of view of every camera.
        spp: samples per pixel (default 4: the lighting is summed in closed form, so the samples only
            anti-alias edges; 8 costs about 1.5x the camera time, measured with benchmarks/bench_sensors.py).
        cameras: the views, in `camera_names` order.
        roof_clearance_m: camera height above the vehicle's roof.
        front_inset_m: camera distance behind the front edge of the roof.
    """

    width: int = 128
    height: int = 128
    fov_deg: float = 70.0
    spp: int = 4
    cameras: tuple[CameraSpec, ...] = DEFAULT_CAMERAS
    roof_clearance_m: float = 0.15
    front_inset_m: float = 0.0

    def __post_init__(self) -> None:
        if self.width < 1 or self.height < 1:
            raise ValueError(f"CameraConfig.width/height must be >= 1, got {self.width}x{self.height}")
        if not 1.0 <= self.fov_deg <= 170.0:
            raise ValueError(f"CameraConfig.fov_deg must be in [1, 170], got {self.fov_deg}")
        if self.spp < 1:
            raise ValueError(f"CameraConfig.spp must be >= 1, got {self.spp}")
        if not self.cameras:
            raise ValueError("CameraConfig.cameras must name at least one camera")

    @property
    def camera_names(self) -> list[str]:
        return [camera.name for camera in self.cameras]


def camera_intrinsics(config: CameraConfig) -> np.ndarray:
    """Pinhole `K [3, 3]` float32 shared by all cameras (square pixels, principal point at the image centre)."""
    fx = (config.width / 2.0) / np.tan(np.radians(config.fov_deg) / 2.0)
    return np.array(
        [[fx, 0.0, config.width / 2.0], [0.0, fx, config.height / 2.0], [0.0, 0.0, 1.0]], dtype=np.float32
    )


def camera_extrinsics(config: CameraConfig, vehicle_length_m: float, vehicle_height_m: float) -> np.ndarray:
    """`T_agent_camera [N_c, 4, 4]` float32 (OpenCV camera frame) for a vehicle of the given size.

    The cameras sit on the roof centre line, `front_inset_m` behind its front edge, `roof_clearance_m` above it.
    """
    position = np.array(
        [
            max(0.0, vehicle_length_m / 2.0 - config.front_inset_m),
            0.0,
            vehicle_height_m + config.roof_clearance_m,
        ]
    )
    # OpenCV axes expressed in the agent frame for a camera looking along agent +x: x_cv = -y, y_cv = -z, z_cv = x.
    base = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    out = np.zeros((len(config.cameras), 4, 4), dtype=np.float32)
    for index, camera in enumerate(config.cameras):
        yaw, pitch = np.radians(camera.yaw_deg), np.radians(camera.pitch_deg)
        yaw_rotation = np.array(
            [[np.cos(yaw), -np.sin(yaw), 0.0], [np.sin(yaw), np.cos(yaw), 0.0], [0.0, 0.0, 1.0]]
        )
        # Positive pitch tilts the optical axis up: rotation about the agent's -y axis (left = +y).
        pitch_rotation = np.array(
            [[np.cos(pitch), 0.0, -np.sin(pitch)], [0.0, 1.0, 0.0], [np.sin(pitch), 0.0, np.cos(pitch)]]
        )
        out[index, :3, :3] = yaw_rotation @ pitch_rotation @ base
        out[index, :3, 3] = position
        out[index, 3, 3] = 1.0
    return out


@contextlib.contextmanager
def mitsuba_variant(name: str) -> Iterator[None]:
    """Switch Mitsuba to `name` for the block and back to the previous variant afterwards (no-op if equal)."""
    import mitsuba as mi

    previous = mi.variant()
    if previous != name:
        mi.set_variant(name)
    try:
        yield
    finally:
        if previous is not None and mi.variant() != previous:
            mi.set_variant(previous)


def _check_boxes(boxes: np.ndarray, name: str) -> np.ndarray:
    boxes = np.asarray(boxes, dtype=np.float64)
    if boxes.ndim != 2 or boxes.shape[1] != 7:
        raise ValueError(f"{name} must be [N, 7] (cx, cy, cz, length, width, height, yaw), got {boxes.shape}")
    return boxes


def _rgb(value: Sequence[float]) -> dict:
    return {"type": "rgb", "value": [float(v) for v in value]}


def street_lamp_positions(
    static_boxes: np.ndarray, weather: WeatherConfig, max_lamps: int = 48
) -> np.ndarray:
    """Lamp positions `[L, 3]`: a regular grid over the town, left out where it falls in or near a building."""
    boxes = _check_boxes(static_boxes, "static_boxes")
    if len(boxes) == 0:
        return np.zeros((0, 3), dtype=np.float32)
    half = boxes[:, 3:5] / 2.0 + 1.5  # keep lamps 1.5 m off facades
    spacing = weather.lamp_spacing_m
    # the town's footprint plus one lamp spacing all round (the streets outside the outermost buildings)
    low = (boxes[:, :2] - half.max(axis=1, keepdims=True)).min(axis=0) - spacing
    high = (boxes[:, :2] + half.max(axis=1, keepdims=True)).max(axis=0) + spacing
    xs = np.arange(low[0] + spacing / 2, high[0], spacing)
    ys = np.arange(low[1] + spacing / 2, high[1], spacing)
    grid = np.stack(np.meshgrid(xs, ys, indexing="ij"), axis=-1).reshape(-1, 2)
    delta = grid[:, None, :] - boxes[None, :, :2]
    cos_yaw, sin_yaw = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])
    local_x = delta[..., 0] * cos_yaw + delta[..., 1] * sin_yaw
    local_y = -delta[..., 0] * sin_yaw + delta[..., 1] * cos_yaw
    inside = (np.abs(local_x) < half[:, 0]) & (np.abs(local_y) < half[:, 1])
    free = grid[~inside.any(axis=1)]
    if len(free) > max_lamps:  # evenly thinned, deterministic
        free = free[np.linspace(0, len(free) - 1, max_lamps).round().astype(int)]
    return np.concatenate([free, np.full((len(free), 1), weather.lamp_height_m)], axis=1).astype(np.float32)


class CameraRig:
    """The persistent RGB scene of one episode and the cameras of its agents.

    Args:
        static_boxes: `[K, 7]` buildings and other static boxes (world frame, dataset layout).
        static_classes: `[K]` class names (`building`, `pole`, ...), for the colours.
        vehicle_boxes: `[M, 7]` the vehicles at the first frame (their sizes and classes stay fixed).
        vehicle_classes: `[M]` `car`, `van`, `truck` or `bus`.
        agent_vehicles: `[A]` index into the vehicle rows of each agent carrying cameras (ego first).
        config: cameras and fidelity; default `CameraConfig()`.
        weather: default noon.
        seed: seed of the renderer's sampler and of the rain streaks (frame `f` uses `seed + f`).
        lamp_positions: `[L, 3]` street lamps for night; default `street_lamp_positions(static_boxes, weather)`.

    Attributes:
        intrinsics: `[3, 3]` K of every camera.
        extrinsics: `[A, N_c, 4, 4]` T_agent_camera of every agent's cameras.
    """

    def __init__(
        self,
        static_boxes: np.ndarray,
        static_classes: Sequence[str],
        vehicle_boxes: np.ndarray,
        vehicle_classes: Sequence[str],
        agent_vehicles: Sequence[int],
        config: CameraConfig | None = None,
        weather: WeatherConfig | None = None,
        seed: int = 0,
        lamp_positions: np.ndarray | None = None,
    ) -> None:
        self.config = config or CameraConfig()
        self.weather = weather or weather_config("noon")
        self.seed = int(seed)
        static_boxes = _check_boxes(static_boxes, "static_boxes")
        vehicle_boxes = _check_boxes(vehicle_boxes, "vehicle_boxes")
        if len(static_classes) != len(static_boxes):
            raise ValueError(f"static_classes needs {len(static_boxes)} names, got {len(static_classes)}")
        if len(vehicle_classes) != len(vehicle_boxes):
            raise ValueError(f"vehicle_classes needs {len(vehicle_boxes)} names, got {len(vehicle_classes)}")
        self.agent_vehicles = np.asarray(agent_vehicles, dtype=np.int64).reshape(-1)
        if (
            len(self.agent_vehicles) == 0
            or np.any(self.agent_vehicles < 0)
            or np.any(self.agent_vehicles >= len(vehicle_boxes))
        ):
            raise ValueError(
                f"agent_vehicles must index the {len(vehicle_boxes)} vehicle rows, got {agent_vehicles}"
            )
        self.num_vehicles = len(vehicle_boxes)
        self.vehicle_sizes = vehicle_boxes[:, 3:6].copy()
        self.vehicle_classes = [str(c) for c in vehicle_classes]
        self.intrinsics = camera_intrinsics(self.config)
        self.extrinsics = np.stack(
            [
                camera_extrinsics(self.config, self.vehicle_sizes[v, 0], self.vehicle_sizes[v, 2])
                for v in self.agent_vehicles
            ]
        )
        self.lamp_positions = (
            street_lamp_positions(static_boxes, self.weather)
            if lamp_positions is None
            else np.asarray(lamp_positions, dtype=np.float32).reshape(-1, 3)
        )
        with mitsuba_variant(RGB_VARIANT):
            self._build(static_boxes, [str(c) for c in static_classes], vehicle_boxes)

    # -- construction ------------------------------------------------------------------------------------
    def _mesh(self, name: str, boxes: np.ndarray, color: Sequence[float]) -> object:
        import mitsuba as mi

        vertices, faces = boxes_array_mesh(boxes)
        offsets = (np.arange(len(boxes)) * 8)[:, None, None]
        all_faces = (faces[None] + offsets).reshape(-1, 3).astype(np.uint32)
        props = mi.Properties()
        props["bsdf"] = mi.load_dict({"type": "diffuse", "reflectance": _rgb(color)})
        mesh = mi.Mesh(name, vertices.shape[0] * 8, len(all_faces), props=props)
        params = mi.traverse(mesh)
        params["vertex_positions"] = mi.Float(vertices.reshape(-1).astype(np.float32))
        params["faces"] = mi.UInt32(all_faces.reshape(-1))
        params.update()
        return mesh

    def _build(self, static_boxes: np.ndarray, static_classes: list[str], vehicle_boxes: np.ndarray) -> None:
        import mitsuba as mi

        cfg, weather = self.config, self.weather
        scene: dict[str, object] = {"type": "scene"}
        # Fog needs the distance to the first surface: cast one ray per pixel centre ourselves (~40 ms of CPU for
        # 18 views of 128 x 128) rather than rendering a depth AOV (about twice the cost of the whole render).
        self._with_depth = weather.fog_density_per_m > 0
        self._pixel_rays: np.ndarray | None = None
        self._num_views = len(self.agent_vehicles) * len(cfg.cameras)
        sensors = {
            f"view_{k}": {"type": "perspective", "fov": cfg.fov_deg, "fov_axis": "x", "near_clip": 0.05}
            for k in range(self._num_views)
        }
        scene["sensor"] = {
            "type": "batch",
            "film": {
                "type": "hdrfilm",
                "width": cfg.width * self._num_views,
                "height": cfg.height,
                "rfilter": {"type": "box"},
                "pixel_format": "rgb",
            },
            "sampler": {"type": "independent", "sample_count": cfg.spp},
            **sensors,
        }
        # Static geometry: grouped by colour into a few meshes (never updated).
        static_lower = [c.lower() for c in static_classes]
        has_ground = any(c in ("ground", "road") for c in static_lower)
        groups: dict[tuple[float, ...], list[int]] = {}
        for index, name in enumerate(static_lower):
            color = STATIC_COLORS.get(name) or (
                BUILDING_TONES[index % len(BUILDING_TONES)] if name == "building" else DEFAULT_COLOR
            )
            groups.setdefault(tuple(color), []).append(index)
        for group, (color, rows) in enumerate(groups.items()):
            scene[f"static_{group}"] = self._mesh(f"static_{group}", static_boxes[rows], color)
        if not has_ground:
            extent = 1000.0
            if len(static_boxes):
                extent = float(np.abs(static_boxes[:, :2]).max() + static_boxes[:, 3:5].max() + 200.0)
            scene["ground"] = {
                "type": "rectangle",
                "to_world": mi.ScalarTransform4f().scale([extent, extent, 1.0]),
                "bsdf": {"type": "diffuse", "reflectance": _rgb(GROUND_COLOR)},
            }

        # Vehicles: one mesh per class; their vertices are rewritten every frame.
        self._class_rows: dict[str, np.ndarray] = {}
        for cls in sorted(set(self.vehicle_classes)):
            rows = np.array([i for i, c in enumerate(self.vehicle_classes) if c == cls])
            self._class_rows[cls] = rows
            scene[f"vehicles_{cls}"] = self._mesh(
                f"vehicles_{cls}", vehicle_boxes[rows], VEHICLE_COLORS.get(cls, DEFAULT_COLOR)
            )

        self._headlights = weather.headlights
        self.scene = mi.load_dict(scene, optimize=False)
        self._integrator = make_direct_integrator(weather, self.lamp_positions, self.num_vehicles)
        self.params = mi.traverse(self.scene)

    # -- per frame -----------------------------------------------------------------------------------------
    def _update(self, vehicle_boxes: np.ndarray, T_world_agents: np.ndarray) -> None:
        import mitsuba as mi

        boxes = _check_boxes(vehicle_boxes, "vehicle_boxes")
        if len(boxes) != self.num_vehicles:
            raise ValueError(
                f"vehicle_boxes must have the episode's {self.num_vehicles} rows, got {len(boxes)}"
            )
        poses = np.asarray(T_world_agents, dtype=np.float64)
        if poses.shape != (len(self.agent_vehicles), 4, 4):
            raise ValueError(
                f"T_world_agents must be [{len(self.agent_vehicles)}, 4, 4] (one pose per agent), got {poses.shape}"
            )
        boxes = boxes.copy()
        boxes[:, 3:6] = self.vehicle_sizes  # sizes are fixed per episode
        for cls, rows in self._class_rows.items():
            vertices, _ = boxes_array_mesh(boxes[rows])
            self.params[f"vehicles_{cls}.vertex_positions"] = mi.Float(vertices.reshape(-1))
        view = 0
        self._world_cameras = np.zeros((self._num_views, 4, 4))
        for agent in range(len(self.agent_vehicles)):
            for camera in range(len(self.config.cameras)):
                T_world_camera = poses[agent] @ self.extrinsics[agent, camera].astype(np.float64)
                self._world_cameras[view] = T_world_camera
                T = T_world_camera @ OPENCV_TO_MITSUBA
                self.params[f"sensor.view_{view}.to_world"] = mi.Transform4f(T.astype(np.float32))
                view += 1
        if self._headlights:
            # Two-lamp pairs merged into one spot per vehicle: at the front bumper, 0.7 m high, aimed 4 deg down.
            heading = np.stack([np.cos(boxes[:, 6]), np.sin(boxes[:, 6])], axis=1)
            front = boxes[:, :2] + (boxes[:, 3:4] / 2.0 + 0.05) * heading
            positions = np.concatenate([front, np.full((len(boxes), 1), 0.7)], axis=1)
            directions = np.concatenate([heading, np.full((len(boxes), 1), -0.07)], axis=1)
            directions /= np.linalg.norm(directions, axis=1, keepdims=True)
            self._integrator.set_headlights(positions, directions)
        self.params.update()

    def depth_maps(self) -> np.ndarray:
        """Distance `[V, H, W]` from each camera to the first surface through every pixel centre (inf = sky), at
        the poses of the last rendered frame; `V = A * N_c` views in agent-major order."""
        import drjit as dr
        import mitsuba as mi

        with mitsuba_variant(RGB_VARIANT):  # callable outside render_frame too
            cfg = self.config
            if self._pixel_rays is None:  # unit rays through the pixel centres, camera frame, [3, H * W]
                u, v = np.meshgrid(np.arange(cfg.width) + 0.5, np.arange(cfg.height) + 0.5)
                pixels = np.stack([u.ravel(), v.ravel(), np.ones(u.size)])
                rays = np.linalg.inv(self.intrinsics.astype(np.float64)) @ pixels
                self._pixel_rays = (rays / np.linalg.norm(rays, axis=0, keepdims=True)).astype(np.float32)
            rotations = self._world_cameras[:, :3, :3].astype(np.float32)
            directions = (
                np.matmul(rotations, self._pixel_rays).transpose(1, 0, 2).reshape(3, -1)
            )  # [3, V * P]
            origins = np.repeat(
                self._world_cameras[:, :3, 3].T.astype(np.float32), self._pixel_rays.shape[1], axis=1
            )
            ray = mi.Ray3f(mi.Point3f(*origins), mi.Vector3f(*directions))
            hit = self.scene.ray_intersect_preliminary(ray)
            valid = hit.is_valid()
            dr.eval(valid, hit.t)
            depth = np.where(np.asarray(valid, dtype=bool), np.asarray(hit.t, dtype=np.float32), np.inf)
            return depth.reshape(self._num_views, cfg.height, cfg.width)

    def render_frame(
        self, vehicle_boxes: np.ndarray, T_world_agents: np.ndarray, frame_index: int = 0
    ) -> np.ndarray:
        """Render every camera of every agent at one frame; call inside `mitsuba_variant(RGB_VARIANT)`.

        Args:
            vehicle_boxes: `[M, 7]` vehicles at this frame (same rows as at construction).
            T_world_agents: `[A, 4, 4]` agent poses (agent -> world).
            frame_index: seeds the sampler and the rain streaks.

        Returns:
            uint8 `[A, N_c, H, W, 3]` sRGB images.
        """
        import mitsuba as mi

        if mi.variant() != RGB_VARIANT:
            raise RuntimeError(
                f"CameraRig.render_frame needs the {RGB_VARIANT!r} variant (active: {mi.variant()!r}); "
                "use render_episode or `with mitsuba_variant(RGB_VARIANT):`"
            )
        self._update(vehicle_boxes, T_world_agents)
        cfg = self.config
        image = np.asarray(
            mi.render(
                self.scene, integrator=self._integrator, spp=cfg.spp, seed=self.seed + int(frame_index)
            ),
            dtype=np.float32,
        )
        # [H, V * W, C] -> [V, H, W, C]
        image = image.reshape(cfg.height, self._num_views, cfg.width, -1).transpose(1, 0, 2, 3)
        rgb = image[..., :3]
        if self._with_depth:
            rgb = apply_fog(rgb, self.depth_maps(), self.weather)
        out = linear_to_srgb_uint8(rgb, self.weather.exposure)
        if self.weather.rain_streaks > 0:
            out = add_rain_streaks(out, self.weather, np.random.default_rng([self.seed, int(frame_index)]))
        return out.reshape(len(self.agent_vehicles), len(cfg.cameras), cfg.height, cfg.width, 3)

    def render_episode(
        self, vehicle_boxes: np.ndarray, T_world_agents: np.ndarray, progress: bool = False
    ) -> np.ndarray:
        """Render all frames in one variant switch.

        Args:
            vehicle_boxes: `[F, M, 7]`.
            T_world_agents: `[F, A, 4, 4]`.
            progress: show a tqdm bar.

        Returns:
            uint8 `[F, A, N_c, H, W, 3]`.
        """
        from tqdm.auto import tqdm

        vehicle_boxes = np.asarray(vehicle_boxes)
        T_world_agents = np.asarray(T_world_agents)
        if vehicle_boxes.ndim != 3 or T_world_agents.ndim != 4 or len(vehicle_boxes) != len(T_world_agents):
            raise ValueError(
                "render_episode needs vehicle_boxes [F, M, 7] and T_world_agents [F, A, 4, 4] with the same F, "
                f"got {vehicle_boxes.shape} and {T_world_agents.shape}"
            )
        frames = []
        with mitsuba_variant(RGB_VARIANT):
            for frame in tqdm(range(len(vehicle_boxes)), desc="cameras", disable=not progress, leave=False):
                frames.append(self.render_frame(vehicle_boxes[frame], T_world_agents[frame], frame))
        return np.stack(frames)
