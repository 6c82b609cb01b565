"""Simulation configuration and presets (`smoke`, `small`, `paper`).

A `SimulationConfig` fixes everything a dataset depends on; with the same config (including `seed`) the simulator
produces the same dataset, in any number of processes or machines. Per-episode seeds are derived with
`numpy.random.SeedSequence([seed, episode_index, stream])` (never Python's `hash()`, which changes per process).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .cameras import CameraConfig
from .families import FamilyConfig, check_families, default_families, episode_families
from .lidar import LidarConfig
from .radio import RadioConfig
from .town import TownConfig
from .traffic import TrafficConfig
from .weather import WEATHERS

# Independent random streams of one episode (an index each, so adding one never shifts the others).
STREAMS = {"town": 0, "traffic": 1, "lidar": 2, "pose": 3, "share": 4, "cameras": 5, "samples": 6}

# Fields added after datasets were published: left out of the fingerprint while they hold their defaults, so a
# folder of an earlier configuration still resumes (paths into `SimulationConfig.to_dict()`).
_ADDED_FIELDS: dict[tuple[str, ...], Any] = {
    ("families",): {"shadowed_lane": {"share": 1.0, "town": {}, "traffic": {}}},
    ("evidence_min_points",): 10,
    ("evidence_window_frames",): 3,
    ("validation_fraction",): 0.1,
    ("test_fraction",): 0.1,
    ("town", "rsu_side"): "right",
    ("town", "rsu_arm_offset_range_m"): None,
    ("traffic", "far_lane_gap_range"): None,
    ("traffic", "far_lane_drop_prob"): 0.0,
    ("traffic", "ego_distance_m"): None,
    ("traffic", "crosser_first_arrival_s"): None,
    ("traffic", "ego_speed_mps"): None,
    ("traffic", "helpers_follow"): "far_lane",
}


@dataclass(frozen=True)
class SensorNoiseConfig:
    """GPS/IMU pose noise (Gaussian std) and the helpers' V2I sharing.

    Args:
        position_std_m: horizontal position noise (x and y each).
        height_std_m: vertical position noise.
        yaw_std_deg: heading noise.
        roll_pitch_std_deg: roll and pitch noise.
        share_range_m: a helper shares its data when within this distance of the RSU.
        packet_drop: probability that a helper's frame does not reach the RSU.
    """

    position_std_m: float = 0.2
    height_std_m: float = 0.05
    yaw_std_deg: float = 0.3
    roll_pitch_std_deg: float = 0.1
    share_range_m: float = 150.0
    packet_drop: float = 0.05

    def __post_init__(self) -> None:
        for name in ("position_std_m", "height_std_m", "yaw_std_deg", "roll_pitch_std_deg"):
            if getattr(self, name) < 0:
                raise ValueError(f"noise.{name} must be >= 0, got {getattr(self, name)}")
        if self.share_range_m <= 0:
            raise ValueError(f"noise.share_range_m must be > 0, got {self.share_range_m}")
        if not 0 <= self.packet_drop < 1:
            raise ValueError(f"noise.packet_drop must be in [0, 1), got {self.packet_drop}")


@dataclass(frozen=True)
class SimulationConfig:
    """Everything a simulated dataset depends on.

    Args:
        preset: name of the preset this config came from (recorded only).
        seed: master seed.
        num_episodes: episodes in the dataset.
        num_frames: frames per episode (10 Hz; 1..200... any >= 8).
        weather_counts: episodes per weather, e.g. `{"noon": 30, "night": 10, "rain": 10}`; must sum to
            `num_episodes`. Episode `e`'s weather is fixed by a seeded shuffle of this list.
        blockage_horizon: a frame clear at t is a positive blockage sample when blocked at some t+1..t+horizon.
        bev_range_m: half extent of the BEV grid, to report whether the RSU stays in range of the ego.
        image_format: how camera images are stored (`png` is lossless and deterministic).
        templates_per_sample: paraphrase templates used per (frame, task): 1 = one seeded random template.
        town, traffic, radio, lidar, cameras, noise: component settings (the base of every family).
        families: scenario families and their shares (`families.py`); each episode's town and traffic are the
            base settings with its family's overrides. Default: every episode `shadowed_lane`, no overrides.
        evidence_min_points: an agent has seen an object in a question's window when its LiDAR put at least this
            many points on it in one frame of the window (`evidence.py`).
        evidence_window_frames: frames of that window, `t - n + 1 .. t` (the connector's causal window).
        validation_fraction, test_fraction: share of the episodes in the held-out splits (by episode).
    """

    preset: str = "custom"
    seed: int = 0
    num_episodes: int = 1
    num_frames: int = 20
    weather_counts: dict[str, int] = field(default_factory=lambda: {"noon": 1})
    blockage_horizon: int = 3
    bev_range_m: float = 64.0
    image_format: str = "png"
    templates_per_sample: int = 1
    town: TownConfig = field(default_factory=TownConfig)
    traffic: TrafficConfig = field(default_factory=TrafficConfig)
    radio: RadioConfig = field(default_factory=RadioConfig)
    lidar: LidarConfig = field(default_factory=LidarConfig)
    cameras: CameraConfig = field(default_factory=CameraConfig)
    noise: SensorNoiseConfig = field(default_factory=SensorNoiseConfig)
    families: dict[str, FamilyConfig] = field(default_factory=default_families)
    evidence_min_points: int = 10
    evidence_window_frames: int = 3
    validation_fraction: float = 0.1
    test_fraction: float = 0.1

    def __post_init__(self) -> None:
        if not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed must be an int >= 0, got {self.seed!r}")
        if not isinstance(self.num_episodes, int) or self.num_episodes < 1:
            raise ValueError(f"num_episodes must be an int >= 1, got {self.num_episodes!r}")
        if not isinstance(self.num_frames, int) or not 1 <= self.num_frames <= 10_000:
            raise ValueError(f"num_frames must be an int in 1..10000, got {self.num_frames!r}")
        unknown = set(self.weather_counts) - set(WEATHERS)
        if unknown:
            raise ValueError(f"weather_counts keys must be among {WEATHERS}, got {sorted(unknown)}")
        if any((not isinstance(v, int)) or v < 0 for v in self.weather_counts.values()):
            raise ValueError(f"weather_counts values must be ints >= 0, got {self.weather_counts}")
        if sum(self.weather_counts.values()) != self.num_episodes:
            raise ValueError(
                f"weather_counts must sum to num_episodes={self.num_episodes}, got {self.weather_counts} "
                f"(sum {sum(self.weather_counts.values())})"
            )
        if not isinstance(self.blockage_horizon, int) or self.blockage_horizon < 1:
            raise ValueError(f"blockage_horizon must be an int >= 1, got {self.blockage_horizon!r}")
        if self.bev_range_m <= 0:
            raise ValueError(f"bev_range_m must be > 0, got {self.bev_range_m}")
        if self.image_format not in ("png",):
            raise ValueError(f"image_format must be 'png', got {self.image_format!r}")
        if not isinstance(self.templates_per_sample, int) or self.templates_per_sample < 1:
            raise ValueError(f"templates_per_sample must be an int >= 1, got {self.templates_per_sample!r}")
        check_families(self.families)
        for name in ("evidence_min_points", "evidence_window_frames"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be an int >= 1, got {value!r}")
        if not (
            0 < self.validation_fraction < 1
            and 0 < self.test_fraction < 1
            and self.validation_fraction + self.test_fraction < 1
        ):
            raise ValueError(
                "validation_fraction and test_fraction must be in (0, 1) with a sum below 1, got "
                f"{self.validation_fraction} and {self.test_fraction}"
            )

    # -- derived -----------------------------------------------------------------------------------------
    def episode_weathers(self) -> list[str]:
        """Weather of every episode: the `weather_counts` list shuffled by the master seed."""
        names = [name for name in WEATHERS for _ in range(self.weather_counts.get(name, 0))]
        order = np.random.default_rng(np.random.SeedSequence([self.seed, 0xE0])).permutation(len(names))
        return [names[k] for k in order]

    def episode_families(self) -> list[str]:
        """Scenario family of every episode (`families.episode_families`)."""
        return episode_families(self.families, self.num_episodes, self.seed)

    def episode_components(self, episode_index: int):
        """`(TownConfig, TrafficConfig)` of one episode: the base settings with its family's overrides."""
        from .families import apply_family

        family = self.families[self.episode_families()[episode_index]]
        return apply_family(self.town, self.traffic, family)

    def rng(self, episode_index: int, stream: str, *extra: int) -> np.random.Generator:
        """The generator of one random stream of one episode (plus optional sub-indices, e.g. frame, agent)."""
        return np.random.default_rng(
            np.random.SeedSequence([self.seed, int(episode_index), STREAMS[stream], *extra])
        )

    def to_dict(self) -> dict[str, Any]:
        """A JSON-able dict of every field (nested configs included)."""
        return json.loads(json.dumps(dataclasses.asdict(self), default=list))

    def fingerprint(self) -> str:
        """sha256 of the config, minus the fields that do not change the data (the preset's name)."""
        content = self.to_dict()
        content.pop("preset")
        for path, default in _ADDED_FIELDS.items():
            holder = content
            for key in path[:-1]:
                holder = holder[key]
            if holder.get(path[-1]) == default:
                holder.pop(path[-1])
        return hashlib.sha256(json.dumps(content, sort_keys=True).encode()).hexdigest()[:16]


def _small_sensors() -> dict[str, Any]:
    """Reduced sensor fidelity for the smoke preset (seconds, not minutes)."""
    return {
        "lidar": LidarConfig(beams=16, azimuths=256),
        "cameras": CameraConfig(width=64, height=64, spp=4),
        "radio": RadioConfig(samples_per_src=20_000),
    }


# The `benchmark` preset (docs/simulator.md): a 5 x 5 grid of 60 m blocks, so the ego can start two blocks before
# the RSU's intersection (up to about 130 m from the RSU); 15 dBm EIRP (5 dBm into a 10 dBi sector antenna, a
# low-power roadside unit), which puts the -80 dBm threshold inside the distances the ego drives (free space
# reaches it at about 48 m).
BENCHMARK_TOWN = TownConfig(num_roads=5, block_pitch_m=60.0)
BENCHMARK_RADIO = RadioConfig(tx_power_dbm=5.0)
BENCHMARK_TRAFFIC = TrafficConfig(far_lane_gap_range=(1, 4), far_lane_drop_prob=0.25)
BENCHMARK_FAMILIES = {
    # the RSU down the right arm; far-lane trucks follow near-lane crossers after 1-4 clear frames, a quarter of
    # them left out
    "shadowed_lane": FamilyConfig(share=0.3, traffic={"ego_distance_m": (8.0, 30.0)}),
    # the RSU down the left arm, close to the near-left corner building, which hides the crossers from the left
    "hidden_crossing": FamilyConfig(
        share=0.15,
        town={"rsu_side": "left", "rsu_arm_offset_range_m": (7.5, 10.0), "rsu_height_m": 3.5},
        traffic={
            "ego_distance_m": (15.0, 70.0),
            "num_far_lane_crossers": 0,
            "crosser_first_arrival_s": (1.5, 4.5),
            "helpers_follow": "crossers",
            "helpers_near_blockers": 4,
        },
    ),
    # the RSU (3 m, so trucks and buses cut the link beside it) on the far-right corner, a slow ego about 95-130 m
    # away: blockers cross near the RSU, beyond the ego's LiDAR range (100 m); helpers follow them
    "beyond_range": FamilyConfig(
        share=0.4,
        town={"rsu_arm_offset_m": 6.5, "rsu_height_m": 3.0},
        traffic={
            "ego_distance_m": (105.0, 122.0),
            "ego_speed_mps": (2.5, 4.0),
            "crosser_first_arrival_s": (1.5, 3.5),
            "crosser_interval_s": 1.4,
            "helpers_follow": "crossers",
            "helpers_near_blockers": 5,
        },
    ),
    # control: near-lane crossers only, seen by the ego as they cross the intersection
    "ego_visible": FamilyConfig(
        share=0.15, traffic={"ego_distance_m": (10.0, 50.0), "num_far_lane_crossers": 0}
    ),
}

PRESETS: dict[str, dict[str, Any]] = {
    # seed 7, 2.4 s of warm-up: the smoke episode's line of sight is lost to a near-lane truck after 0.2 s (a
    # blockage event within the tests' 8 frames); over 20 frames it clears for 0.2 s at 1.6 s, and a far-lane
    # truck cuts it again at 1.8 s
    "smoke": {
        "seed": 7,
        "num_episodes": 1,
        "num_frames": 20,
        "weather_counts": {"noon": 1},
        "traffic": TrafficConfig(warmup_frames=24),
        **_small_sensors(),
    },
    "small": {"num_episodes": 8, "num_frames": 60, "weather_counts": {"noon": 4, "night": 2, "rain": 2}},
    "paper": {"num_episodes": 50, "num_frames": 200, "weather_counts": {"noon": 30, "night": 10, "rain": 10}},
    "benchmark": {
        "num_episodes": 240,
        "num_frames": 50,
        "weather_counts": {"noon": 144, "night": 48, "rain": 48},
        "test_fraction": 0.35,
        "validation_fraction": 0.1,
        "bev_range_m": 140.0,
        "town": BENCHMARK_TOWN,
        "radio": BENCHMARK_RADIO,
        "traffic": BENCHMARK_TRAFFIC,
        "families": BENCHMARK_FAMILIES,
    },
}


def preset_config(name: str, **overrides: Any) -> SimulationConfig:
    """The config of a preset with optional field overrides.

    `num_episodes` overrides rescale `weather_counts` proportionally (largest remainders) unless it is given too.

    Raises:
        ValueError: unknown preset or invalid value.
    """
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose one of {sorted(PRESETS)}")
    fields = {**PRESETS[name], "preset": name}
    if "num_episodes" in overrides and "weather_counts" not in overrides:
        overrides["weather_counts"] = _rescale(fields["weather_counts"], int(overrides["num_episodes"]))
    unknown = set(overrides) - {f.name for f in dataclasses.fields(SimulationConfig)}
    if unknown:
        raise ValueError(f"unknown SimulationConfig fields {sorted(unknown)}")
    fields.update(overrides)
    return SimulationConfig(**fields)


def _rescale(counts: dict[str, int], total: int) -> dict[str, int]:
    if total < 1:
        raise ValueError(f"num_episodes must be >= 1, got {total}")
    base = sum(counts.values())
    exact = {k: v * total / base for k, v in counts.items()}
    out = {k: int(np.floor(x)) for k, x in exact.items()}
    for k in sorted(exact, key=lambda k: -(exact[k] - out[k]))[: total - sum(out.values())]:
        out[k] += 1
    return out
