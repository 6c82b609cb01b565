"""Traffic on the town's road grid: ego, helpers and background vehicles (incl. trucks, buses, vans), 10 Hz.

Every vehicle follows its lane (one lane per direction, right-hand traffic), turns at intersections (straight,
left or right, chosen by its own seeded generator; no U-turns unless at a dead end), keeps a gap to the vehicle
ahead on its path and drives at its own desired speed. An intersection is reserved by one vehicle at a time
(requested within braking distance, granted tall vehicles first, then by id), so crossing vehicles do not drive
through each other.

Scenarios aim at the paper's situation (blockages, and blockers only a helper sees): the ego always takes the
approach the RSU was placed for (`Town.rsu_approach`), so the RSU stands on the far side of the cross street, down
its arm to the ego's right, and the link crosses both lanes of that arm just outside the intersection, low enough
for a truck or bus to cut it. Two timed trains cross there: trucks and buses from the ego's left, driving straight
on, that leave the intersection in the arm's near lane, and trucks from the right in its far lane, each timed to
reach the link two frames after a near-lane one has cleared it. The timing is measured, not assumed: the
episode is driven, the frame at which each near-lane crosser clears the link is read off, the far-lane truck (with
the helper next to it) is moved along its lane to meet it, and the episode is driven again (`RETIMING_PASSES`).
While the near-lane vehicle is still beside the link it hides the far-lane truck from the ego over the blockage
horizon; the helper next to the truck sees it. One tall vehicle follows the ego and others drive anywhere.
docs/simulator.md gives the measured shares.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..geometry import segments_cross_boxes
from .town import Town, TownConfig

VEHICLE_CLASSES = ("car", "van", "truck", "bus")
# length, width, height (m) and (min, max) desired speed (m/s) per class
VEHICLE_SIZES = {
    "car": (4.5, 1.8, 1.5),
    "van": (5.2, 2.0, 2.4),
    "truck": (8.5, 2.5, 3.8),
    "bus": (12.0, 2.55, 3.3),
}
VEHICLE_SPEEDS = {"car": (6.0, 12.0), "van": (5.0, 10.0), "truck": (4.0, 8.0), "bus": (4.0, 8.0)}
TALL_CLASSES = ("van", "truck", "bus")
DT_S = 0.1
RETIMING_PASSES = 4  # drives of an episode at most: the first, then one per re-timing of the far-lane trucks
# a waiting vehicle stops this far before the intersection: a 12 m bus turning out of it swings its front over
# the first 1-2 m of the next approach
STOP_LINE_SETBACK_M = 2.0
_DIRECTIONS = np.array([[1, 0], [0, 1], [-1, 0], [0, -1]])  # E, N, W, S


@dataclass(frozen=True)
class TrafficConfig:
    """Who drives.

    Args:
        num_helpers: cooperative vehicles besides the ego (agent indices 1..num_helpers).
        num_background_cars: extra non-cooperative cars.
        num_tall: extra non-cooperative tall vehicles (van, truck or bus): one follows the ego, the rest drive
            anywhere.
        num_timed_crossers: trucks and buses on the cross street of the ego's next intersection, from the ego's
            left, timed to cross it straight on one after another from about when the ego arrives (as many as
            fit on that arm).
        crosser_interval_s: time between the timed crossers' arrivals at that intersection.
        num_far_lane_crossers: trucks coming from the ego's right in the far lane of the RSU's arm, the k-th
            re-timed to reach the link `far_lane_gap_frames` frames after the k-th near-lane crosser has
            cleared it.
        far_lane_gap_frames: frames the link stays clear between the two blockages. The near-lane vehicle hides
            the far-lane truck from the ego only while it is right beside the link: with 2 (the default) the
            first clear frame has the truck two steps from the link and hidden, the second one step away and in
            view (measured in docs/simulator.md).
        helpers_near_blockers: how many helpers are spawned right behind a far-lane truck (or ahead of it where
            there is no room behind; they see it), the first to arrive first, or behind the last placed tall
            vehicles when there are fewer far-lane trucks.
        warmup_frames: frames driven before the episode's first frame and not recorded (the first crossers are
            then about to reach the link, so short episodes hold their blockages).
        min_gap_m: bumper-to-bumper gap kept to the vehicle ahead.
        antenna_height_above_roof_m: the ego's antenna sits this much above its roof centre.
        far_lane_gap_range: `(min, max)` frames: draw every far-lane truck's gap uniformly from these integers
            instead of using `far_lane_gap_frames` (None, the default, keeps the fixed gap).
        far_lane_drop_prob: probability of leaving out each far-lane truck (so a cleared link is followed by a
            second blockage only part of the time; 0, the default, draws nothing).
        ego_distance_m: `(min, max)`: distance (m) from the ego's front to the entry of the RSU's intersection at
            spawn (before the warm-up), drawn uniformly; the ego then starts as many blocks back as needed and
            crosses the intersections before it straight on. None (the default) keeps the fixed placement, 45-75 %
            down the last block.
        crosser_first_arrival_s: `(min, max)`: the first timed crosser reaches the intersection at a time drawn
            uniformly in this range (s after spawn), the next ones `crosser_interval_s` (+-0.5 s) apart. None (the
            default) times the train from the ego's own arrival.
        ego_speed_mps: `(min, max)`: the ego's desired speed (m/s), drawn uniformly, instead of its class's range
            (None, the default); a slow ego (queueing towards a busy intersection) stays far from the RSU.
        helpers_follow: `"far_lane"` (the default): helpers go behind the far-lane trucks first (ahead of one where
            there is no room behind), then behind the other tall vehicles, last placed first; `"crossers"`: behind
            (or ahead of) the timed crossers first, in arrival order, then the far-lane trucks, then the rest.
    """

    num_helpers: int = 5
    num_background_cars: int = 4
    num_tall: int = 3
    num_timed_crossers: int = 6
    crosser_interval_s: float = 1.8
    num_far_lane_crossers: int = 4
    far_lane_gap_frames: int = 2
    helpers_near_blockers: int = 3
    warmup_frames: int = 15
    min_gap_m: float = 3.0
    antenna_height_above_roof_m: float = 0.1
    far_lane_gap_range: tuple[int, int] | None = None
    far_lane_drop_prob: float = 0.0
    ego_distance_m: tuple[float, float] | None = None
    crosser_first_arrival_s: tuple[float, float] | None = None
    ego_speed_mps: tuple[float, float] | None = None
    helpers_follow: str = "far_lane"

    def __post_init__(self) -> None:
        for name in (
            "num_helpers",
            "num_background_cars",
            "num_tall",
            "num_timed_crossers",
            "num_far_lane_crossers",
            "helpers_near_blockers",
            "far_lane_gap_frames",
            "warmup_frames",
        ):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 0:
                raise ValueError(f"traffic.{name} must be an int >= 0, got {value!r}")
        if self.crosser_interval_s <= 0:
            raise ValueError(f"traffic.crosser_interval_s must be > 0, got {self.crosser_interval_s}")
        if self.far_lane_gap_frames < 1:
            raise ValueError(f"traffic.far_lane_gap_frames must be >= 1, got {self.far_lane_gap_frames}")
        if self.min_gap_m <= 0:
            raise ValueError(f"traffic.min_gap_m must be > 0, got {self.min_gap_m}")
        if self.far_lane_gap_range is not None:
            low, high = self.far_lane_gap_range
            if not (isinstance(low, int) and isinstance(high, int) and 1 <= low <= high):
                raise ValueError(
                    f"traffic.far_lane_gap_range must be two ints 1 <= min <= max, got {self.far_lane_gap_range}"
                )
        if not 0.0 <= self.far_lane_drop_prob < 1.0:
            raise ValueError(f"traffic.far_lane_drop_prob must be in [0, 1), got {self.far_lane_drop_prob}")
        for name in ("ego_distance_m", "crosser_first_arrival_s", "ego_speed_mps"):
            value = getattr(self, name)
            if value is not None and not 0 <= value[0] <= value[1]:
                raise ValueError(f"traffic.{name} must be (min, max) with 0 <= min <= max, got {value}")
        if self.helpers_follow not in ("far_lane", "crossers"):
            raise ValueError(
                f"traffic.helpers_follow must be 'far_lane' or 'crossers', got {self.helpers_follow!r}"
            )


class Route:
    """A polyline in a lane that grows at its end by legs chosen at each intersection.

    Args:
        town: the road grid.
        node: `(i, j)` intersection the route leaves.
        heading: index into `_DIRECTIONS` (0 E, 1 N, 2 W, 3 S).
        seed: seed of the generator that picks the turns (two routes with one seed turn alike).
        back_m: extend the route this far backwards in its first lane (so a vehicle can start behind `node`).
        straight_turns: the first this many intersections are crossed straight on where the grid allows.
    """

    def __init__(
        self,
        town: Town,
        node: tuple[int, int],
        heading: int,
        seed: int,
        back_m: float = 0.0,
        straight_turns: int = 0,
    ):
        self.town = town
        self.straight_turns = straight_turns
        self.straight_turns_at_start = straight_turns
        self.start_node, self.start_heading, self.seed, self.back_m = node, heading, seed, back_m
        self.rng = np.random.default_rng(seed)
        cfg = town.config
        self.half_road = cfg.road_width_m / 2
        self.lane = cfg.lane_offset_m
        self.node = node
        self.heading = heading
        start = self._lane_point(node, heading, self.half_road - back_m)
        self.points = [start]
        # (node, s_in, s_out, heading_in, heading_out): arc lengths where the route enters and leaves each
        # intersection it crosses, and its movement there
        self.visits: list[tuple[tuple[int, int], float, float, int, int]] = []
        if back_m > 0:
            self.visits.append((node, max(0.0, back_m - cfg.road_width_m), back_m, heading, heading))
        self._append_straight()

    def _lane_point(self, node: tuple[int, int], heading: int, along: float) -> np.ndarray:
        h = _DIRECTIONS[heading].astype(np.float64)
        right = np.array([h[1], -h[0]])
        return self.town.intersection_xy(*node) + right * self.lane + h * along

    def _append_straight(self) -> None:
        nxt = (self.node[0] + _DIRECTIONS[self.heading][0], self.node[1] + _DIRECTIONS[self.heading][1])
        self.points.append(self._lane_point(nxt, self.heading, -self.half_road))
        self.node = nxt

    def _append_turn(self) -> None:
        count = len(self.town.road_positions_m)
        options = []
        for turn in (0, 1, -1):  # straight, left, right
            heading = (self.heading + turn) % 4
            nxt = self.node[0] + _DIRECTIONS[heading][0], self.node[1] + _DIRECTIONS[heading][1]
            if 0 <= nxt[0] < count and 0 <= nxt[1] < count:
                options.append(heading)
        if not options:
            options = [(self.heading + 2) % 4]
        new_heading = int(options[self.rng.integers(len(options))])
        if self.straight_turns > 0:
            self.straight_turns -= 1
            new_heading = self.heading if self.heading in options else new_heading
        entry = self.points[-1]
        s_in = self.length()
        exit_point = self._lane_point(self.node, new_heading, self.half_road)
        if new_heading != self.heading:
            # Quadratic Bezier through the corner where the two lane lines cross.
            h = _DIRECTIONS[self.heading].astype(np.float64)
            corner = entry + h * float(np.dot(exit_point - entry, h))
            for u in np.linspace(0, 1, 8)[1:-1]:
                self.points.append((1 - u) ** 2 * entry + 2 * u * (1 - u) * corner + u**2 * exit_point)
        self.points.append(exit_point)
        self.visits.append((self.node, s_in, self.length(), self.heading, new_heading))
        self.heading = new_heading
        self._append_straight()

    def ensure_length(self, length_m: float) -> None:
        """Grow the route until it is at least `length_m` long."""
        while self.length() < length_m:
            self._append_turn()

    def length(self) -> float:
        pts = np.asarray(self.points)
        return float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum())

    def pose_at(self, s: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """`(xy [..., 2], yaw [...])` at arc lengths `s` (clamped to the route)."""
        pts = np.asarray(self.points)
        seg = np.diff(pts, axis=0)
        seg_len = np.linalg.norm(seg, axis=1)
        cum = np.concatenate([[0.0], np.cumsum(seg_len)])
        s = np.clip(np.asarray(s, dtype=np.float64), 0.0, cum[-1] - 1e-6)
        k = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(seg) - 1)
        frac = (s - cum[k]) / np.maximum(seg_len[k], 1e-9)
        xy = pts[k] + seg[k] * frac[..., None]
        yaw = np.arctan2(seg[k, 1], seg[k, 0])
        return xy, yaw


@dataclass
class Vehicle:
    """One vehicle: identity, box size and its motion state along its route."""

    vehicle_id: int
    vehicle_class: str
    size: np.ndarray  # [3] length, width, height
    desired_speed: float
    route: Route
    s: float
    speed: float
    role: str  # ego, helper, background
    anchor: int | None = None  # index of the vehicle it was placed behind or ahead of (same route and turns)
    meets: int | None = None  # far-lane truck: index of the near-lane crosser whose clearing it follows
    gap_frames: int = 2  # far-lane truck: clear frames between its crosser's clearing and its own blockage


@dataclass
class TrafficFrames:
    """Vehicle states of one episode.

    Attributes:
        boxes: `[T, M, 7]` float32 `cx, cy, cz, length, width, height, yaw` (cz = box centre), world frame.
        speeds: `[T, M]` float32 m/s.
        vehicle_ids: `[M]` int32 (0..9999).
        vehicle_classes: `[M]` class names.
        agent_vehicle_index: `[A]` index into the M vehicles of agent a (0 = ego, 1.. = helpers).
        ego_antenna: `[T, 3]` world position of the ego's antenna.
    """

    boxes: np.ndarray
    speeds: np.ndarray
    vehicle_ids: np.ndarray
    vehicle_classes: list[str]
    agent_vehicle_index: np.ndarray
    ego_antenna: np.ndarray


def _random_edge(rng: np.random.Generator, town: Town) -> tuple[tuple[int, int], int]:
    """A random directed road segment `(node, heading)` whose far end is inside the grid."""
    count = len(town.road_positions_m)
    while True:
        node = (int(rng.integers(count)), int(rng.integers(count)))
        heading = int(rng.integers(4))
        nxt = node[0] + _DIRECTIONS[heading][0], node[1] + _DIRECTIONS[heading][1]
        if 0 <= nxt[0] < count and 0 <= nxt[1] < count:
            return node, heading


def _overlaps(candidate: Vehicle, others: list[Vehicle]) -> bool:
    xy, _ = candidate.route.pose_at(candidate.s)
    for other in others:
        oxy, _ = other.route.pose_at(other.s)
        if np.linalg.norm(xy - oxy) < (candidate.size[0] + other.size[0]) / 2 + 1.0:
            return True
    return False


def _arm_exists(town: Town, node: tuple[int, int], heading: int) -> bool:
    """Whether the grid has the road that arrives at `node` driving `heading` (its start node is inside)."""
    count = len(town.road_positions_m)
    start = node[0] - _DIRECTIONS[heading][0], node[1] - _DIRECTIONS[heading][1]
    return 0 <= start[0] < count and 0 <= start[1] < count


def _link_crossings(cfg: TownConfig, arm_offset_m: float) -> tuple[float, float]:
    """Where the link crosses the RSU's arm for the ego waiting at the stop line: `(near_clear_r, far_reach_r)`,
    distances down the arm from the intersection's centre at which a near-lane vehicle's rear has left the link
    (the lane's far edge) and a far-lane vehicle's front first touches it (the lane's near edge)."""
    ego_back = (
        cfg.road_width_m / 2 + VEHICLE_SIZES["car"][0] / 2 + STOP_LINE_SETBACK_M
    )  # ego centre behind the centre line

    def crossing(f: float) -> float:  # f: offset of a line parallel to the arm, towards the RSU's side
        u = (f + ego_back) / (cfg.rsu_corner_offset_m + ego_back)
        return cfg.lane_offset_m + u * (arm_offset_m - cfg.lane_offset_m)

    half_lane = cfg.lane_offset_m / 2
    return crossing(-cfg.lane_offset_m + half_lane), crossing(cfg.lane_offset_m - half_lane)


def _add_crosser(
    town: Town,
    node: tuple[int, int],
    heading: int,
    cls: str,
    arrival_s: float,
    entry_s: float,
    back_m: float,
    rng: np.random.Generator,
    add: Callable[..., Vehicle | None],
) -> Vehicle | None:
    """A vehicle driving `heading` into `node` and straight across it, timed so that its front reaches the
    intersection's entry at about `arrival_s` (stepping back until it fits behind the vehicles already on that
    arm)."""
    start = node[0] - _DIRECTIONS[heading][0], node[1] - _DIRECTIONS[heading][1]
    low, high = VEHICLE_SPEEDS[cls]
    desired = float(rng.uniform((low + high) / 2, high))  # brisk: short blockages with clear gaps between
    half = VEHICLE_SIZES[cls][0] / 2
    s_abs = max(0.0, entry_s - half - 0.85 * desired * max(1.0, arrival_s))
    for _ in range(4):
        route = Route(town, start, heading, int(rng.integers(2**31)), back_m=back_m, straight_turns=1)
        v = add(cls, "background", route, s_abs, desired, inside_ok=True)
        if v is not None or s_abs <= 0:
            return v
        s_abs = max(0.0, s_abs - 8.0)
    return None


def _add_distant_ego(
    town: Town,
    config: TrafficConfig,
    heading: int,
    back_m: float,
    rng: np.random.Generator,
    add: Callable[..., Vehicle | None],
) -> tuple[Vehicle | None, float]:
    """The ego `ego_distance_m` (drawn) before the RSU intersection's entry, on its approach, starting as many
    blocks back as that needs (crossing the intersections before it straight on).

    Returns:
        The ego and the arc length of the RSU intersection's entry on its route.
    """
    assert config.ego_distance_m is not None
    cfg = town.config
    edge_len = cfg.block_pitch_m - cfg.road_width_m
    ci, cj = town.rsu_intersection
    d = _DIRECTIONS[heading]
    count = len(town.road_positions_m)
    half = VEHICLE_SIZES["car"][0] / 2
    distance = float(rng.uniform(*config.ego_distance_m))
    blocks = 1
    while True:
        entry_s = back_m + edge_len + (blocks - 1) * cfg.block_pitch_m
        node = (ci - blocks * d[0], cj - blocks * d[1])
        further = (ci - (blocks + 1) * d[0], cj - (blocks + 1) * d[1])
        fits = entry_s - half - distance >= 0
        if fits or not (0 <= further[0] < count and 0 <= further[1] < count):
            break
        blocks += 1
    s_abs = max(0.0, entry_s - half - distance)
    speed = None if config.ego_speed_mps is None else float(rng.uniform(*config.ego_speed_mps))
    route = Route(town, node, heading, int(rng.integers(2**31)), back_m=back_m, straight_turns=blocks - 1)
    route.ensure_length(entry_s + cfg.block_pitch_m)
    # never inside an intersection it crosses on the way (it could meet a vehicle holding it): move back
    for _, s_in, s_out, _, _ in route.visits:
        if s_in < s_abs + half and s_abs - half < s_out:
            s_abs = max(0.0, s_in - half - 0.5)
    return add("car", "ego", route, s_abs, speed), entry_s


def spawn_vehicles(town: Town, config: TrafficConfig, rng: np.random.Generator) -> list[Vehicle]:
    """Place the ego, the helpers and the background traffic (scenario-biased, seeded).

    Returns:
        Vehicles with ids 0.. in spawn order; the ego is the first, helpers have role `helper`.
    """
    edge_len = town.config.block_pitch_m - town.config.road_width_m
    back_m = 15.0  # every route starts 15 m before its first node's exit, so followers fit behind
    vehicles: list[Vehicle] = []

    def add(
        cls: str,
        role: str,
        route: Route,
        s_abs: float,
        desired: float | None = None,
        inside_ok: bool = False,
    ) -> Vehicle | None:
        low, high = VEHICLE_SPEEDS[cls]
        desired = float(rng.uniform(low, high)) if desired is None else desired
        v = Vehicle(
            len(vehicles), cls, np.array(VEHICLE_SIZES[cls]), desired, route, s_abs, 0.7 * desired, role
        )
        if s_abs < 0 or _overlaps(v, vehicles):
            return None
        # Only the timed trucks may start inside an intersection: they take it first (tall, low ids), whereas
        # any other vehicle there could meet one that holds it.
        half = v.size[0] / 2
        if not inside_ok and any(
            s_in < s_abs + half and s_abs - half < s_out for _, s_in, s_out, _, _ in route.visits
        ):
            return None
        vehicles.append(v)
        return v

    def new_route(node: tuple[int, int], heading: int) -> Route:
        return Route(town, node, heading, int(rng.integers(2**31)), back_m=back_m)

    reserved: set[tuple[tuple[int, int], int]] = set()  # edges kept free of random traffic

    def add_random(cls: str, role: str, tries: int = 30) -> Vehicle | None:
        for _ in range(tries):
            node, heading = _random_edge(rng, town)
            if (node, heading) in reserved:
                continue
            # at least 12 m before the next intersection's entry: a vehicle closer could not stop at full
            # braking for one spawned inside it (a timed truck)
            v = add(cls, role, new_route(node, heading), back_m + float(rng.uniform(0, edge_len - 12.0)))
            if v is not None:
                return v
        return None

    def add_beside(anchor: Vehicle, cls: str, role: str, ahead: bool = False) -> Vehicle | None:
        # Same route seed as the anchor: the new vehicle makes the same turns, behind it (or ahead of it).
        r = anchor.route
        gap = (anchor.size[0] + VEHICLE_SIZES[cls][0]) / 2 + float(rng.uniform(4.0, 10.0))
        route = Route(town, r.start_node, r.start_heading, r.seed, r.back_m, r.straight_turns_at_start)
        v = add(cls, role, route, anchor.s + gap if ahead else anchor.s - gap)
        if v is not None:
            v.anchor = anchor.vehicle_id
        return v

    # Ego: on the approach the RSU was placed for (the RSU on the far side of the cross street, to its right).
    ci, cj = town.rsu_intersection
    heading = int(np.flatnonzero((_DIRECTIONS == np.round(town.rsu_approach)).all(axis=1))[0])
    d = _DIRECTIONS[heading]
    node = (ci - d[0], cj - d[1])
    if config.ego_distance_m is None:
        ego = add("car", "ego", new_route(node, heading), back_m + float(rng.uniform(0.45, 0.75) * edge_len))
        ego_entry_s = back_m + edge_len
    else:
        ego, ego_entry_s = _add_distant_ego(town, config, heading, back_m, rng, add)
    assert ego is not None  # the first vehicle cannot overlap anything

    blockers: list[Vehicle] = []
    # 1) a tall vehicle following the ego in its lane ("behind")
    if config.num_tall > 0:
        v = add_beside(ego, str(rng.choice(TALL_CLASSES)), "background")
        if v is not None:
            blockers.append(v)
    # 2) tall vehicles on the cross street of the ego's next intersection, driving into it from the ego's left
    #    ("around a corner"), timed to cross it one after another from about when the ego gets there: hidden
    #    from the ego by the corner buildings (and by the vehicles ahead of them) until they enter it; they
    #    leave it in the near lane of the RSU's arm, under the link.
    nxt = (ci, cj)
    entry_s = back_m + edge_len  # arc length of the next intersection's entry on every fresh route
    ego_arrival_s = max(0.5, (ego_entry_s - ego.s) / (0.85 * ego.desired_speed))
    # the train's centre k = 0.5 meets the ego's arrival, unless its first arrival is drawn
    base_s, base_k = ego_arrival_s, 0.5
    if config.crosser_first_arrival_s is not None:
        base_s, base_k = float(rng.uniform(*config.crosser_first_arrival_s)), 0.0
    near_crossers: list[Vehicle] = []
    for k in range(config.num_timed_crossers if _arm_exists(town, nxt, (heading - 1) % 4) else 0):
        cls = "truck" if rng.random() < 0.75 else "bus"  # tall enough to cut the link in front of the ego
        arrival = base_s + config.crosser_interval_s * (k - base_k) + float(rng.uniform(-0.5, 0.5))
        v = _add_crosser(town, nxt, (heading - 1) % 4, cls, arrival, entry_s, back_m, rng, add)
        if v is not None:
            near_crossers.append(v)
    blockers += near_crossers
    # 3) trucks from the ego's right in the far lane of the RSU's arm, each mirroring a near-lane crosser (same
    #    speeds, start distance estimated here for the ego at its stop line, then re-timed on the driven
    #    episode by `simulate_traffic`) so that its front reaches the link just after that crosser's rear has
    #    cleared it: at that moment the near-lane vehicle still hides it from the ego.
    far_blockers: list[Vehicle] = []
    if near_crossers and _arm_exists(town, nxt, (heading + 1) % 4):
        near_clear_r, far_reach_r = _link_crossings(town.config, town.rsu_arm_offset)
        half_road = town.config.road_width_m / 2
        far_half = VEHICLE_SIZES["truck"][0] / 2
        for near in near_crossers[: config.num_far_lane_crossers]:
            # drawn only when asked for: the fixed-gap layouts keep their draws
            if config.far_lane_drop_prob > 0 and rng.random() < config.far_lane_drop_prob:
                continue
            gap_frames = config.far_lane_gap_frames
            if config.far_lane_gap_range is not None:
                gap_frames = int(rng.integers(config.far_lane_gap_range[0], config.far_lane_gap_range[1] + 1))
            # distance the near-lane crosser drives until its rear has cleared the link
            to_clear = entry_s + half_road + near_clear_r + near.size[0] / 2 - near.s
            lag = near.desired_speed * gap_frames * DT_S
            s_abs = entry_s - (far_reach_r - half_road) - far_half - to_clear - lag
            start = nxt[0] - _DIRECTIONS[(heading + 1) % 4][0], nxt[1] - _DIRECTIONS[(heading + 1) % 4][1]
            # no random vehicle queues in this lane: one waiting at the intersection would sit on the link
            reserved.add((start, (heading + 1) % 4))
            route = Route(
                town, start, (heading + 1) % 4, int(rng.integers(2**31)), back_m=back_m, straight_turns=1
            )
            v = add("truck", "background", route, s_abs, near.desired_speed, inside_ok=True)
            if v is not None:
                v.meets = near.vehicle_id
                v.gap_frames = gap_frames
                far_blockers.append(v)
    blockers += far_blockers
    # 4) the rest anywhere
    target = config.num_tall + config.num_timed_crossers + config.num_far_lane_crossers
    while len(blockers) < target:
        v = add_random(str(rng.choice(TALL_CLASSES)), "background")
        if v is None:
            break
        blockers.append(v)

    # Helpers: some right behind (or, where there is no room, ahead of) a far-lane truck: the ego cannot see
    # it when it blocks, they do. The rest anywhere.
    followed = far_blockers + [b for b in blockers[::-1] if b not in far_blockers]
    if config.helpers_follow == "crossers":
        followed = near_crossers + far_blockers + [b for b in blockers[::-1] if b not in near_crossers + far_blockers]
    for k in range(config.num_helpers):
        v = None
        if k < min(config.helpers_near_blockers, len(followed)):
            v = add_beside(followed[k], "car", "helper")
            if v is None and (followed[k] in far_blockers or config.helpers_follow == "crossers"):
                v = add_beside(followed[k], "car", "helper", ahead=True)
        if v is None:
            v = add_random("car", "helper")
        if v is None:
            raise RuntimeError("could not place every helper: the town is too small for traffic.num_helpers")
    for _ in range(config.num_background_cars):
        add_random("car", "background")
    return vehicles


def _priority(vehicle: Vehicle) -> tuple[int, int]:
    """Right of way at intersections: tall vehicles first (they keep crossing the ego's link), then by id."""
    return (0 if vehicle.vehicle_class in TALL_CLASSES else 1, vehicle.vehicle_id)


def _leader_gap(vehicle: Vehicle, boxes: np.ndarray, look_ahead_m: float) -> float:
    """Free distance ahead on this vehicle's path before it would touch a vehicle driving the same way (inf if
    none). Crossing traffic is handled by the intersection reservations of `simulate_traffic`.

    Args:
        vehicle: the vehicle deciding its speed.
        boxes: `[N, 7]` the other vehicles' current boxes.
        look_ahead_m: how far along its path to look.
    """
    if len(boxes) == 0:
        return float("inf")
    steps = np.arange(1.0, look_ahead_m + 1.0)
    ahead_xy, ahead_yaw = vehicle.route.pose_at(vehicle.s + steps)
    delta = ahead_xy[:, None, :] - boxes[None, :, :2]  # [steps, others, 2]
    cos_o, sin_o = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])
    local_x = delta[..., 0] * cos_o + delta[..., 1] * sin_o
    local_y = -delta[..., 0] * sin_o + delta[..., 1] * cos_o
    touches = (np.abs(local_x) < boxes[:, 3] / 2 + 0.5) & (
        np.abs(local_y) < boxes[:, 4] / 2 + vehicle.size[1] / 2
    )
    same_way = np.cos(ahead_yaw[:, None] - boxes[None, :, 6]) > 0.3
    hit = touches & same_way
    if not hit.any():
        return float("inf")
    return float(steps[int(np.argmax(hit.any(axis=1)))] - vehicle.size[0] / 2)


def _compatible(a: tuple[int, int], b: tuple[int, int]) -> bool:
    """Whether two movements `(heading_in, heading_out)` may share an intersection: only opposite straights
    (their lanes are 2 x `lane_offset_m` apart). Turns share with nothing: a 12 m bus turning on the tight corner
    path sweeps across the other lane. Two vehicles of one arm are kept apart by their gap keeping."""
    (a_in, a_out), (b_in, b_out) = a, b
    if a_in == b_in:
        return True
    return a_in == a_out and b_in == b_out and b_in == (a_in + 2) % 4


def _intersection_limits(
    vehicles: list[Vehicle], holders: dict[tuple[int, int], dict[int, tuple[int, int]]]
) -> np.ndarray:
    """Intersections are shared only by compatible movements (`_compatible`): update the reservations and
    return, per vehicle, the free distance before an intersection it may not enter yet (inf when it may go on).

    A vehicle requests the intersection ahead once it is within braking distance (+3 m) of it; requests are
    granted in right-of-way order (tall vehicles first, then by id: they keep crossing the ego's link) when the
    movement is compatible with every current holder's; a holder releases it when its rear has left. No wait
    cycles: a holder never waits for a reservation it does not need.

    Args:
        vehicles: every vehicle.
        holders: `node -> {vehicle index: (heading_in, heading_out)}`, updated in place.
    """
    limits = np.full(len(vehicles), np.inf)
    order = sorted(range(len(vehicles)), key=lambda k: _priority(vehicles[k]))
    for k in order:
        v = vehicles[k]
        half = v.size[0] / 2
        for node, _, s_out, _, _ in v.route.visits:
            if k in holders.get(node, {}) and v.s - half > s_out:
                del holders[node][k]
    for k in order:
        v = vehicles[k]
        half = v.size[0] / 2
        for node, s_in, s_out, heading_in, heading_out in v.route.visits:
            if s_out <= v.s - half:
                continue  # already left
            distance = s_in - (v.s + half)
            held = holders.setdefault(node, {})
            movement = (heading_in, heading_out)
            free = all(_compatible(movement, m) for j, m in held.items() if j != k)
            if distance <= 0:  # inside (spawned there or entered): take it if free, never stop inside
                if free:
                    held[k] = movement
            elif distance <= v.speed**2 / 8.0 + 3.0:
                if k in held or free:
                    held[k] = movement
                else:
                    limits[k] = distance - STOP_LINE_SETBACK_M
            break  # only the next intersection matters
    return limits


def _link_hits(rsu: np.ndarray, antenna: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Whether the RSU -> ego-antenna segment crosses each box (3-D slab test).

    Args:
        rsu: `[3]` RSU antenna position.
        antenna: `[N, 3]` ego antenna positions.
        boxes: `[N, 7]` one box per segment.

    Returns:
        `[N]` bool.
    """
    return segments_cross_boxes(rsu, antenna, boxes)


def _drive(
    vehicles: list[Vehicle], config: TrafficConfig, num_frames: int, start: list[tuple[float, float]]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Drive every vehicle from its start `(s, speed)` for `num_frames` frames.

    Returns:
        `boxes [T, M, 7]`, `speeds [T, M]` and arc lengths `s [T, M]`.
    """
    count = len(vehicles)
    boxes = np.zeros((num_frames, count, 7), dtype=np.float32)
    speeds = np.zeros((num_frames, count), dtype=np.float32)
    arc = np.zeros((num_frames, count))
    holders: dict[tuple[int, int], dict[int, tuple[int, int]]] = {}
    for v, (s, speed) in zip(vehicles, start, strict=True):
        v.s, v.speed = s, speed
        v.route.ensure_length(v.s + 12.0 * DT_S * num_frames + 60.0)
    for t in range(num_frames):
        poses = [v.route.pose_at(v.s) for v in vehicles]
        xy = np.array([p[0] for p in poses])
        for k, v in enumerate(vehicles):
            boxes[t, k] = [xy[k, 0], xy[k, 1], v.size[2] / 2, *v.size, float(poses[k][1])]
            speeds[t, k] = v.speed
            arc[t, k] = v.s
        # Update speeds (simple gap keeping with bounded acceleration), then advance.
        limits = _intersection_limits(vehicles, holders)
        for k, v in enumerate(vehicles):
            gap = min(
                _leader_gap(v, np.delete(boxes[t], k, axis=0), look_ahead_m=25.0),
                limits[k] + config.min_gap_m,
            )
            target = min(v.desired_speed, max(0.0, (gap - config.min_gap_m) / 1.2))
            accel = np.clip((target - v.speed) / DT_S, -6.0, 2.5)
            v.speed = float(max(0.0, v.speed + accel * DT_S))
        for v in vehicles:
            v.s += v.speed * DT_S
    return boxes, speeds, arc


def _ego_antenna(boxes: np.ndarray, config: TrafficConfig) -> np.ndarray:
    """`[T, 3]` the ego's antenna above its roof centre."""
    return np.stack(
        [boxes[:, 0, 0], boxes[:, 0, 1], boxes[:, 0, 5] + config.antenna_height_above_roof_m], axis=-1
    ).astype(np.float64)


def _retime_far_lane(
    vehicles: list[Vehicle],
    start: list[tuple[float, float]],
    boxes: np.ndarray,
    arc: np.ndarray,
    rsu: np.ndarray,
    config: TrafficConfig,
) -> bool:
    """Move each far-lane truck along its lane so that its front reaches the link `far_lane_gap_frames` frames
    after its near-lane crosser, as driven, has cleared it; the vehicles placed next to it in its lane move with
    it. `start` is updated in place; the vehicles' own states are left at `start` (`_drive` resets them anyway).

    Returns:
        Whether any start moved.
    """
    antenna = _ego_antenna(boxes, config)
    num_frames = len(boxes)
    moved = False
    for far in vehicles:
        if far.meets is None:
            continue
        on_link = _link_hits(rsu, antenna, boxes[:, far.meets].astype(np.float64))
        first = np.flatnonzero(on_link)
        if not len(first):
            continue
        after = np.flatnonzero(~on_link[first[0] :])
        if not len(after):
            continue  # the crosser is still on the link at the episode's end
        # the truck stays just short of the link at `target` and is on it from the next frame
        target = first[0] + int(after[0]) + far.gap_frames - 1
        if target >= num_frames:
            continue
        # arc length at which the truck's front would first touch the link as it stands at `target`
        k = far.vehicle_id
        probe = arc[target, k] + np.arange(-40.0, 40.0, 0.05)
        probe = probe[probe >= 0]
        xy, yaw = far.route.pose_at(probe)
        candidate = np.column_stack(
            [xy, np.full(len(probe), far.size[2] / 2), np.tile(far.size, (len(probe), 1)), yaw]
        )
        touching = np.flatnonzero(_link_hits(rsu, np.repeat(antenna[target][None], len(probe), 0), candidate))
        if not len(touching):
            continue
        # half a frame's travel short of it: robust to the next drive's small differences
        step = far.desired_speed * DT_S
        shift = float(probe[touching[0]] - 0.5 * step - arc[target, k])
        if abs(shift) < 0.25 * step:
            continue
        group = [k] + [v.vehicle_id for v in vehicles if v.anchor == k]
        new_s = {j: start[j][0] + shift for j in group}
        if min(new_s.values()) < 0:
            continue
        # the overlap test reads positions from the vehicles: put everyone at its start, the group at its new one
        for v, (s, speed) in zip(vehicles, start, strict=True):
            v.s, v.speed = new_s.get(v.vehicle_id, s), speed
        if not any(_overlaps(vehicles[j], [v for v in vehicles if v.vehicle_id != j]) for j in group):
            for j in group:
                start[j] = (new_s[j], start[j][1])
            moved = True
    return moved


def simulate_traffic(
    town: Town, config: TrafficConfig, num_frames: int, rng: np.random.Generator
) -> TrafficFrames:
    """Spawn the vehicles, drive them for `warmup_frames + num_frames` frames at 10 Hz, re-time the far-lane
    trucks on the driven episode and drive it again (at most `RETIMING_PASSES` drives); the warm-up frames are
    dropped.

    Returns:
        `TrafficFrames` with `[T, M, 7]` boxes; agent 0 is the ego, agents 1.. the helpers.
    """
    if not isinstance(num_frames, int) or num_frames < 1:
        raise ValueError(f"num_frames must be an int >= 1, got {num_frames!r}")
    vehicles = spawn_vehicles(town, config, rng)
    start = [(v.s, v.speed) for v in vehicles]
    driven = num_frames + config.warmup_frames
    boxes, speeds, arc = _drive(vehicles, config, driven, start)
    for _ in range(RETIMING_PASSES - 1):
        if not _retime_far_lane(vehicles, start, boxes, arc, town.rsu_position, config):
            break
        boxes, speeds, arc = _drive(vehicles, config, driven, start)
    boxes, speeds = boxes[config.warmup_frames :], speeds[config.warmup_frames :]
    agents = [0] + [k for k, v in enumerate(vehicles) if v.role == "helper"]
    return TrafficFrames(
        boxes=boxes,
        speeds=speeds,
        vehicle_ids=np.array([v.vehicle_id for v in vehicles], dtype=np.int32),
        vehicle_classes=[v.vehicle_class for v in vehicles],
        agent_vehicle_index=np.array(agents, dtype=np.int32),
        ego_antenna=_ego_antenna(boxes, config),
    )
