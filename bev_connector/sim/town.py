"""Seeded procedural town: a grid of roads and intersections, blocks of box buildings, an RSU on a pole.

World frame: ENU (x east, y north, z up), metres. Roads run along x and y through `road_positions_m`; the
intersection `(i, j)` sits at `(road_positions_m[i], road_positions_m[j])`. Buildings fill the blocks between the
roads and a ring outside the outermost roads (for reflections and corner occlusion). Every static object is a box
`cx, cy, cz, length, width, height, yaw` with an id >= 10000, a class and an ITU radio material that Sionna RT
defines at 28 GHz (`concrete`, `glass`, `metal`, `brick`; the ground is `concrete`: the ITU ground materials are
only defined for 1-10 GHz).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

STATIC_ID_BASE = 10000
BUILDING_MATERIALS = ("concrete", "glass", "brick", "metal")
BUILDING_MATERIAL_WEIGHTS = (0.45, 0.3, 0.15, 0.1)
GROUND_MATERIAL = "concrete"
POLE_MATERIAL = "metal"


@dataclass(frozen=True)
class TownConfig:
    """Layout of the procedural town.

    Args:
        num_roads: roads per axis (`num_roads x num_roads` intersections), >= 2.
        block_pitch_m: distance between neighbouring parallel roads (road centre to road centre).
        road_width_m: carriageway width (one lane per direction, lanes at +-`lane_offset_m`).
        lane_offset_m: distance of a lane centre from the road centre line.
        sidewalk_m: gap between the carriageway and a building façade.
        building_height_m: (min, max) building height.
        outer_ring_depth_m: depth of the building ring outside the outermost roads (0 disables it).
        rsu_height_m: height of the RSU antenna above the ground (it sits on a pole just below it), like a unit
            on a traffic-signal pole; low enough that a truck crossing the far lane of the cross street in front
            of the ego cuts the link.
        rsu_corner_offset_m: how far the pole stands from the cross street's centre line, on its far sidewalk
            (seen from the ego's approach).
        rsu_arm_offset_m: how far down the cross street's arm to the right of the approach the pole stands
            (from the other road's centre line; equal to `rsu_corner_offset_m` puts it on the corner). Down the
            arm, the link crosses the cross street outside the intersection, where traffic of both directions
            passes at once.
        rsu_side: `"right"` (default) puts the pole down the arm to the approach's right, `"left"` down the arm to
            its left (the scenario family `hidden_crossing`: the link then passes close to the near-left corner
            building, which hides traffic coming from the left until it reaches the link).
        rsu_arm_offset_range_m: `(min, max)`: draw the arm offset per episode, uniformly, instead of using
            `rsu_arm_offset_m` (None, the default, keeps the fixed offset and draws nothing).
    """

    num_roads: int = 3
    block_pitch_m: float = 40.0
    road_width_m: float = 10.0
    lane_offset_m: float = 2.5
    sidewalk_m: float = 2.0
    building_height_m: tuple[float, float] = (8.0, 35.0)
    outer_ring_depth_m: float = 20.0
    rsu_height_m: float = 4.0
    rsu_corner_offset_m: float = 6.5
    rsu_arm_offset_m: float = 14.0
    rsu_side: str = "right"
    rsu_arm_offset_range_m: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.num_roads, int) or self.num_roads < 2:
            raise ValueError(f"town.num_roads must be an int >= 2, got {self.num_roads!r}")
        if self.road_width_m <= 0 or self.block_pitch_m <= self.road_width_m + 2 * self.sidewalk_m + 4:
            raise ValueError(
                "town.block_pitch_m must exceed road_width_m + 2 * sidewalk_m + 4 m (room for a building), "
                f"got pitch {self.block_pitch_m} and road width {self.road_width_m}"
            )
        if not 0 < self.lane_offset_m < self.road_width_m / 2:
            raise ValueError(f"town.lane_offset_m must be in (0, road_width_m / 2), got {self.lane_offset_m}")
        low, high = self.building_height_m
        if not 0 < low <= high:
            raise ValueError(
                f"town.building_height_m must be (min, max) with 0 < min <= max, got {low, high}"
            )
        if self.rsu_height_m <= 1.0:
            raise ValueError(f"town.rsu_height_m must be > 1 m, got {self.rsu_height_m}")
        if not self.road_width_m / 2 < self.rsu_corner_offset_m < self.road_width_m / 2 + self.sidewalk_m:
            raise ValueError(
                "town.rsu_corner_offset_m must put the pole on the sidewalk, in "
                f"({self.road_width_m / 2}, {self.road_width_m / 2 + self.sidewalk_m}), got {self.rsu_corner_offset_m}"
            )
        if not self.rsu_corner_offset_m <= self.rsu_arm_offset_m <= self.block_pitch_m / 2:
            raise ValueError(
                "town.rsu_arm_offset_m must be in [rsu_corner_offset_m, block_pitch_m / 2] = "
                f"[{self.rsu_corner_offset_m}, {self.block_pitch_m / 2}], got {self.rsu_arm_offset_m}"
            )
        if self.rsu_side not in ("right", "left"):
            raise ValueError(f"town.rsu_side must be 'right' or 'left', got {self.rsu_side!r}")
        if self.rsu_arm_offset_range_m is not None:
            low, high = self.rsu_arm_offset_range_m
            if not self.rsu_corner_offset_m <= low <= high <= self.block_pitch_m / 2:
                raise ValueError(
                    "town.rsu_arm_offset_range_m must be (min, max) within [rsu_corner_offset_m, "
                    f"block_pitch_m / 2], got {self.rsu_arm_offset_range_m}"
                )


@dataclass
class Town:
    """The static world of one episode.

    Attributes:
        config: the layout parameters.
        road_positions_m: `[R]` coordinates of the road centre lines (same for x and y roads).
        static_boxes: `[K, 7]` float32 boxes `cx, cy, cz, length, width, height, yaw`.
        static_ids: `[K]` int32 ids, `>= 10000`.
        static_classes: `[K]` class names (`building`, `pole`).
        static_materials: `[K]` ITU material names.
        rsu_position: `[3]` RSU antenna position.
        rsu_intersection: `(i, j)` of the intersection the RSU watches.
        rsu_approach: `[2]` unit vector of the approach the RSU is placed for: the pole stands
            `rsu_corner_offset_m` ahead of the intersection's centre along it and `rsu_arm_offset` to its right
            (or left, `TownConfig.rsu_side`).
        rsu_arm_offset: the pole's distance down the arm in this episode (m).
    """

    config: TownConfig
    road_positions_m: np.ndarray
    static_boxes: np.ndarray
    static_ids: np.ndarray
    static_classes: list[str]
    static_materials: list[str]
    rsu_position: np.ndarray
    rsu_intersection: tuple[int, int]
    rsu_approach: np.ndarray
    ground_extent_m: float = field(default=0.0)
    rsu_arm_offset: float = field(default=14.0)

    def intersection_xy(self, i: int, j: int) -> np.ndarray:
        """`[2]` world position of intersection `(i, j)`."""
        return np.array([self.road_positions_m[i], self.road_positions_m[j]], dtype=np.float64)


def _split_block(
    rng: np.random.Generator, x0: float, x1: float, y0: float, y1: float
) -> list[tuple[float, ...]]:
    """Cut a rectangular block into 1-4 building footprints (x0, x1, y0, y1) with small gaps between them."""
    gap = 1.5
    pieces = [(x0, x1, y0, y1)]
    if x1 - x0 > 16 and rng.random() < 0.7:
        cut = rng.uniform(0.35, 0.65) * (x1 - x0) + x0
        pieces = [(x0, cut - gap / 2, y0, y1), (cut + gap / 2, x1, y0, y1)]
    out = []
    for px0, px1, py0, py1 in pieces:
        if py1 - py0 > 16 and rng.random() < 0.7:
            cut = rng.uniform(0.35, 0.65) * (py1 - py0) + py0
            out += [(px0, px1, py0, cut - gap / 2), (px0, px1, cut + gap / 2, py1)]
        else:
            out.append((px0, px1, py0, py1))
    return out


def build_town(config: TownConfig, rng: np.random.Generator) -> Town:
    """Generate a town from a seeded generator.

    Args:
        config: the layout.
        rng: the episode's generator (the town is a pure function of its state).

    Returns:
        The `Town`; the RSU stands by the intersection nearest the centre.
    """
    half_span = (config.num_roads - 1) * config.block_pitch_m / 2
    roads = np.linspace(-half_span, half_span, config.num_roads)
    setback = config.road_width_m / 2 + config.sidewalk_m
    boxes, classes, materials = [], [], []

    def add_building(x0: float, x1: float, y0: float, y1: float) -> None:
        # Shrink footprints a little at random so façades are not all flush with the sidewalk.
        x0 += rng.uniform(0, 1.5)
        x1 -= rng.uniform(0, 1.5)
        y0 += rng.uniform(0, 1.5)
        y1 -= rng.uniform(0, 1.5)
        if x1 - x0 < 3 or y1 - y0 < 3:
            return
        height = rng.uniform(*config.building_height_m)
        boxes.append([(x0 + x1) / 2, (y0 + y1) / 2, height / 2, x1 - x0, y1 - y0, height, 0.0])
        classes.append("building")
        materials.append(str(rng.choice(BUILDING_MATERIALS, p=BUILDING_MATERIAL_WEIGHTS)))

    # Block edges: inner blocks between consecutive roads plus the outer ring.
    ring = config.outer_ring_depth_m
    edges = list(roads)
    for a in range(len(edges) + 1):
        for b in range(len(edges) + 1):
            x_lo = edges[a - 1] + setback if a > 0 else edges[0] - setback - ring
            x_hi = edges[a] - setback if a < len(edges) else edges[-1] + setback + ring
            y_lo = edges[b - 1] + setback if b > 0 else edges[0] - setback - ring
            y_hi = edges[b] - setback if b < len(edges) else edges[-1] + setback + ring
            is_outer = a in (0, len(edges)) or b in (0, len(edges))
            if is_outer and ring <= 0:
                continue
            for footprint in _split_block(rng, x_lo, x_hi, y_lo, y_hi):
                add_building(*footprint)

    # RSU: at the central intersection, on the far sidewalk of the cross street of a random approach, down the
    # arm to that approach's right.
    centre = config.num_roads // 2
    approach = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])[rng.integers(4)]
    right = np.array([approach[1], -approach[0]])
    side = right if config.rsu_side == "right" else -right
    arm = config.rsu_arm_offset_m
    if config.rsu_arm_offset_range_m is not None:  # drawn only then: the fixed layouts keep their draws
        arm = float(rng.uniform(*config.rsu_arm_offset_range_m))
    rsu_xy = roads[[centre, centre]] + approach * config.rsu_corner_offset_m + side * arm
    pole_height = config.rsu_height_m - 0.3  # the antenna is mounted just above the pole's top
    boxes.append([rsu_xy[0], rsu_xy[1], pole_height / 2, 0.3, 0.3, pole_height, 0.0])
    classes.append("pole")
    materials.append(POLE_MATERIAL)

    static_boxes = np.asarray(boxes, dtype=np.float32)
    return Town(
        config=config,
        road_positions_m=roads,
        static_boxes=static_boxes,
        static_ids=np.arange(STATIC_ID_BASE, STATIC_ID_BASE + len(boxes), dtype=np.int32),
        static_classes=classes,
        static_materials=materials,
        rsu_position=np.array([rsu_xy[0], rsu_xy[1], config.rsu_height_m], dtype=np.float64),
        rsu_intersection=(centre, centre),
        rsu_approach=approach,
        ground_extent_m=float(half_span + setback + ring + 10.0),
        rsu_arm_offset=float(arm),
    )
