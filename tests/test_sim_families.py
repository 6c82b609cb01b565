"""Scenario families and evidence strata: family assignment, the families' traffic, point counting, and a real
(tiny) dataset of two benchmark families: stored strata, shares, card, and no stratum in a model batch (the
recount of the stored points from the LiDAR rows is in test_sim_smoke.py)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from sim_test_configs import TINY_SENSORS

from bev_connector.sim.config import preset_config
from bev_connector.sim.evidence import object_point_counts, strata_at, stratum_of, window_points
from bev_connector.sim.families import FAMILIES, FamilyConfig, family_counts
from bev_connector.sim.town import build_town
from bev_connector.sim.traffic import simulate_traffic


def test_existing_presets_keep_one_family_and_their_fingerprints():
    for name in ("smoke", "small", "paper"):
        config = preset_config(name)
        assert set(config.episode_families()) == {"shadowed_lane"}
    # the fields added for the families are left out of the fingerprint while they hold their defaults
    assert preset_config("small").fingerprint() == "6d24e8bbc3e7a2d9"
    assert preset_config("smoke").fingerprint() == "8d7daa119c157b11"


def test_benchmark_family_counts_follow_the_shares_and_are_seeded():
    config = preset_config("benchmark")
    counts = family_counts(config.families, config.num_episodes)
    assert sum(counts.values()) == config.num_episodes and set(counts) == set(FAMILIES)
    shares = {k: v.share for k, v in config.families.items()}
    for name, count in counts.items():
        assert abs(count / config.num_episodes - shares[name] / sum(shares.values())) < 0.01
    assert config.episode_families() == preset_config("benchmark").episode_families()
    assert config.episode_families() != preset_config("benchmark", seed=1).episode_families()
    with pytest.raises(ValueError, match="unknown scenario families"):
        preset_config("benchmark", families={"tunnel": FamilyConfig()})
    with pytest.raises(ValueError, match="unknown fields"):
        preset_config("benchmark", families={"ego_visible": FamilyConfig(traffic={"wings": 2})})


def _family_traffic(config, episode: int):
    town_config, traffic_config = config.episode_components(episode)
    town = build_town(town_config, config.rng(episode, "town"))
    return town, simulate_traffic(town, traffic_config, config.num_frames, config.rng(episode, "traffic"))


def test_families_place_the_rsu_and_the_ego_as_configured():
    config = preset_config("benchmark", num_episodes=12, num_frames=10)
    families = config.episode_families()
    seen = set()
    for episode, family in enumerate(families):
        if family in seen:
            continue
        seen.add(family)
        town, traffic = _family_traffic(config, episode)
        town_config, traffic_config = config.episode_components(episode)
        approach = town.rsu_approach
        right = np.array([approach[1], -approach[0]])
        offset = town.rsu_position[:2] - town.intersection_xy(*town.rsu_intersection)
        side = float(offset @ right)
        if family == "hidden_crossing":
            assert side < 0 and 7.5 <= -side <= 10.0 and town.rsu_position[2] == 3.5
        elif family == "beyond_range":
            assert side == pytest.approx(6.5)
        else:
            assert side == pytest.approx(14.0)
        # the ego starts within its family's distance of the RSU's intersection (plus the warm-up's driving)
        low, high = traffic_config.ego_distance_m
        centre = town.intersection_xy(*town.rsu_intersection)
        start = float(np.linalg.norm(traffic.boxes[0, 0, :2] - centre))
        assert start <= high + town_config.road_width_m, (family, start)
        # no two footprints overlap in any frame
        boxes = traffic.boxes
        for t in range(len(boxes)):
            xy = boxes[t, :, :2]
            gap = np.linalg.norm(xy[:, None] - xy[None], axis=-1) + np.eye(len(xy)) * 1e3
            assert gap.min() > 1.0
    assert seen == set(FAMILIES)


def test_far_lane_gaps_are_drawn_and_trucks_dropped():
    from bev_connector.sim.traffic import spawn_vehicles

    config = preset_config("benchmark", num_episodes=12)
    gaps, dropped, placed = [], 0, 0
    for episode in range(40):
        town_config, traffic_config = config.episode_components(0)  # a shadowed_lane episode
        traffic_config = dataclasses.replace(traffic_config, far_lane_drop_prob=0.5)
        town = build_town(town_config, config.rng(episode, "town"))
        vehicles = spawn_vehicles(town, traffic_config, config.rng(episode, "traffic"))
        far = [v for v in vehicles if v.meets is not None]
        gaps += [v.gap_frames for v in far]
        placed += len(far)
        dropped += traffic_config.num_far_lane_crossers - len(far)
    assert set(gaps) <= set(range(1, 6)) and len(set(gaps)) >= 4
    assert 0.3 < dropped / (dropped + placed) < 0.8


def test_window_points_and_strata_from_counts():
    # ego sees object 5 with 3 points at t=0 and 12 at t=1; helper 1 (shared) sees object 7 with 30 points at t=2
    counts = [
        [object_point_counts(np.array([5, 5, 5, -1, -1])), {}],
        [object_point_counts(np.array([5] * 12)), {7: 4}],
        [{}, {7: 30}],
        [{}, {7: 50}],
    ]
    shared = np.array([[True, True], [True, True], [True, True], [True, False]])
    ego, helper = window_points(counts, shared, np.array([5, 5, 7, 7]), window=2)
    assert ego.tolist() == [3, 12, 0, 0]
    assert helper.tolist() == [0, 0, 30, 30]  # frame 3's 50 points were not shared
    assert counts[0][0] == {5: 3}  # the ground (-1) is not an object
    none_ego, none_helper = window_points(counts, shared, np.array([-1, -1, -1, -1]), window=3)
    assert none_ego.tolist() == [-1] * 4 and none_helper.tolist() == [-1] * 4
    assert stratum_of(12, 0, 10, "helper_only") == "ego_visible"
    assert stratum_of(3, 30, 10, "ego_visible") == "helper_only"
    assert stratum_of(3, 4, 10, "ego_visible") == "nobody"
    assert stratum_of(-1, -1, 10, "helper_only") == "helper_only"  # no deciding object: the family's
    assert strata_at([3, 12, 0], [0, 0, 30], ["x", "x", "x"], 1) == {"ego_visible": 2, "helper_only": 1, "nobody": 0}
    assert strata_at([3, 12, 0], [0, 0, 30], ["x", "x", "x"], 20) == {"ego_visible": 0, "helper_only": 1, "nobody": 2}


@pytest.fixture(scope="module")
def benchmark_slice(tmp_path_factory):
    """Two 10-frame episodes of the benchmark preset with tiny sensors: a shadowed_lane and a beyond_range one."""
    from bev_connector.sim.runner import generate

    config = preset_config(
        "benchmark", num_episodes=2, num_frames=10, weather_counts={"noon": 2}, **TINY_SENSORS,
        families={"shadowed_lane": FamilyConfig(0.5, traffic={"ego_distance_m": (8.0, 20.0)}),
                  "beyond_range": preset_config("benchmark").families["beyond_range"]},
    )  # fmt: skip
    out = tmp_path_factory.mktemp("benchmark_slice")
    result = generate(config, out, progress=False)
    return config, out, result


def test_benchmark_slice_stores_strata_and_reports_the_shares(benchmark_slice):
    from datasets import load_from_disk

    config, out, result = benchmark_slice
    samples = load_from_disk(str(out / "samples"))
    episodes = load_from_disk(str(out / "episodes"))
    assert sorted(episodes["family"]) == ["beyond_range", "shadowed_lane"]
    every = [s for split in samples for s in samples[split]]
    assert {s["stratum"] for s in every} <= {"ego_visible", "helper_only", "nobody"}
    for s in every:
        if s["stratum_source"] == "object":
            assert s["stratum"] == stratum_of(s["evidence_ego_points"], s["evidence_helper_points"],
                                              config.evidence_min_points, "unused")  # fmt: skip
    shares = result["summary"]["shares"]
    assert set(shares["families"]) == {"shadowed_lane", "beyond_range"}
    assert set(shares["threshold_sensitivity"]) == {"1", "5", "10", "20"}
    assert "just_cleared_yes_accuracy" in shares["shortcuts"]["all"]
    card = (out / "README.md").read_text()
    assert "P(available | LoS)" in card and "helper_only" in card


def test_the_stratum_never_reaches_a_model_batch(benchmark_slice):
    """The training dataset reads only its own sample columns, and the collator only the model's inputs."""
    import torch
    from datasets import load_from_disk

    from bev_connector.data.collator import BevDataCollator
    from bev_connector.data.dataset import SAMPLE_COLUMNS

    _, out, _ = benchmark_slice
    evidence = {"family", "stratum", "stratum_source", "evidence_object_id", "evidence_ego_points",
                "evidence_helper_points"}  # fmt: skip
    columns = set(load_from_disk(str(out / "samples"))["train"].column_names)
    assert evidence <= columns and not evidence & set(SAMPLE_COLUMNS)
    item = {
        "input_ids": torch.tensor([1, 2, 3, 4]), "prompt_length": 2, "instruction_input_ids": torch.tensor([1, 2]),
        "bev": torch.zeros(2, 3, 4, 8, 8), "poses": torch.zeros(2, 3, 6), "agent_mask": torch.ones(2, dtype=torch.bool),
        "task_index": 2, "class_label": 1, "sample_id": "0/3/blockage/0", "task": "blockage", "weather": "noon",
        "stratum": "helper_only", "evidence_ego_points": 0, "evidence_helper_points": 42, "family": "beyond_range",
    }  # fmt: skip
    for keep in (False, True):
        batch = BevDataCollator(pad_token_id=0, keep_metadata=keep)([item, dict(item)])
        assert not evidence & set(batch)


def test_shares_only_prints_the_shares_without_writing(tmp_path, capsys):
    import argparse

    from bev_connector.sim.cli import configure, run

    parser = argparse.ArgumentParser()
    configure(parser)
    out = tmp_path / "never_written"
    args = parser.parse_args(["--preset", "smoke", "--frames", "6", "--out", str(out), "--shares-only",
                              "--no-progress"])  # fmt: skip
    assert run(args) == 0
    printed = capsys.readouterr().out
    assert "shares of 1 of 1 episodes (6 frames, labels only)" in printed
    assert "P(available | LoS)" in printed and "'LoS lost in the last 2 frames -> Yes'" in printed
    assert "strata test, questions decided by an object, at >= 20 points" in printed
    assert not out.exists()
