"""Scenario families: layouts with controlled occlusion of what decides the RSU -> ego link.

Every episode belongs to one family. A family is a named set of overrides of `TownConfig` and `TrafficConfig`
(`FamilyConfig`) with a share of the dataset's episodes; `SimulationConfig.families` lists them. The families of the
`benchmark` preset (docs/simulator.md gives their geometry and the measured shares):

- `shadowed_lane`: the RSU down the arm to the ego's right; near-lane crossers from the ego's left cut the link,
  and a far-lane truck from the right may follow one of them, after a random gap, hidden from the ego behind it.
- `hidden_crossing`: the RSU down the arm to the ego's LEFT, so the link passes close to the near-left corner
  building; trucks and buses from the left, at random times, are hidden by that building until they reach the
  link; helpers follow them on the cross street.
- `beyond_range`: the RSU on the far-right corner and a slow ego 95-130 m away: the crossing traffic that cuts the
  link does so near the RSU, at the edge of (or beyond) the ego's LiDAR range; helpers follow it.
- `ego_visible`: the control: the RSU down the right arm, the ego 10-50 m away, near-lane crossers only (they cross
  the intersection in the ego's view before they reach the link); helpers anywhere.

Without `families`, every episode is `shadowed_lane` with no overrides: the layout of the `small` and `paper`
presets. The family is the *design* of a scene; what each agent actually saw is measured per question
(`evidence.py`), and only negatives of the blockage task take the family's nominal stratum (`NOMINAL_STRATUM`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import numpy as np

FAMILIES = ("shadowed_lane", "hidden_crossing", "beyond_range", "ego_visible")
DEFAULT_FAMILY = "shadowed_lane"
# the stratum a family is built to produce: what a question gets when no object decides its label
NOMINAL_STRATUM = {
    "shadowed_lane": "helper_only",
    "hidden_crossing": "helper_only",
    "beyond_range": "helper_only",
    "ego_visible": "ego_visible",
}


@dataclass(frozen=True)
class FamilyConfig:
    """One scenario family of a dataset.

    Args:
        share: this family's share of the episodes (shares are normalised over the families listed).
        town: `TownConfig` field overrides, e.g. `{"rsu_side": "left"}`.
        traffic: `TrafficConfig` field overrides, e.g. `{"ego_distance_m": (60.0, 100.0)}`.
    """

    share: float = 1.0
    town: dict[str, Any] = field(default_factory=dict)
    traffic: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not self.share > 0:
            raise ValueError(f"FamilyConfig.share must be > 0, got {self.share}")


def default_families() -> dict[str, FamilyConfig]:
    """Every episode `shadowed_lane`, without overrides (the `small` / `paper` layout)."""
    return {DEFAULT_FAMILY: FamilyConfig()}


def check_families(families: dict[str, FamilyConfig]) -> None:
    """Raise `ValueError` for an unknown family name, no family, or overrides naming unknown fields."""
    from .town import TownConfig
    from .traffic import TrafficConfig

    if not families:
        raise ValueError("families must name at least one scenario family")
    unknown = set(families) - set(FAMILIES)
    if unknown:
        raise ValueError(f"unknown scenario families {sorted(unknown)}; choose among {FAMILIES}")
    for name, family in families.items():
        if not isinstance(family, FamilyConfig):
            raise ValueError(f"families[{name!r}] must be a FamilyConfig, got {type(family).__name__}")
        for label, cls, overrides in (("town", TownConfig, family.town), ("traffic", TrafficConfig, family.traffic)):
            bad = set(overrides) - {f.name for f in dataclasses.fields(cls)}
            if bad:
                raise ValueError(f"families[{name!r}].{label} names unknown fields {sorted(bad)}")


def family_counts(families: dict[str, FamilyConfig], num_episodes: int) -> dict[str, int]:
    """Episodes per family: `share x num_episodes`, rounded by largest remainders (order of `FAMILIES`)."""
    names = [n for n in FAMILIES if n in families]
    total = sum(families[n].share for n in names)
    exact = {n: families[n].share / total * num_episodes for n in names}
    out = {n: int(np.floor(x)) for n, x in exact.items()}
    for n in sorted(names, key=lambda n: -(exact[n] - out[n]))[: num_episodes - sum(out.values())]:
        out[n] += 1
    return out


def episode_families(families: dict[str, FamilyConfig], num_episodes: int, seed: int) -> list[str]:
    """Family of every episode: the counts of `family_counts` shuffled by the master seed (its own stream, so the
    weathers' shuffle is not affected)."""
    counts = family_counts(families, num_episodes)
    names = [n for n in FAMILIES for _ in range(counts.get(n, 0))]
    if len(names) == 1 or len(counts) == 1:
        return names
    order = np.random.default_rng(np.random.SeedSequence([seed, 0xFA])).permutation(len(names))
    return [names[k] for k in order]


def apply_family(town, traffic, family: FamilyConfig):
    """`(TownConfig, TrafficConfig)` with the family's overrides (lists from JSON become tuples)."""

    def clean(overrides: dict[str, Any]) -> dict[str, Any]:
        return {k: tuple(v) if isinstance(v, list) else v for k, v in overrides.items()}

    return dataclasses.replace(town, **clean(family.town)), dataclasses.replace(traffic, **clean(family.traffic))
