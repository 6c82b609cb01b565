"""The perception-oracle cache: each agent's true class map of what its own LiDAR hit, in the cache's format."""

from __future__ import annotations

import json

import numpy as np
import pytest
from smoke_dataset import smoke_dataset

from bev_connector.data.dataset import connector_fields_from_cache
from bev_connector.encoder import BevEncoderConfig
from bev_connector.encoder.cache import BevFeatureCache
from bev_connector.encoder.inputs import load_split_table
from bev_connector.encoder.rasterize import semantic_map
from bev_connector.encoder.visible_ground_truth import (
    _seen_ids,
    visible_class_map,
    write_visible_ground_truth_cache,
)

GRID = BevEncoderConfig(bev_height=32, bev_width=32, bev_range_m=64.0)
FINE = BevEncoderConfig(bev_height=64, bev_width=64, bev_range_m=64.0)  # 2 m cells hold the agent's own car
TRUCK, CAR = 3, 2  # indices in the default semantic classes


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return smoke_dataset(str(tmp_path_factory.getbasetemp()))


@pytest.fixture(scope="module")
def cache(dataset):
    return BevFeatureCache(write_visible_ground_truth_cache(dataset, GRID, "vgt", min_points=2, progress=False))


def test_only_what_the_agent_hit_and_the_agent_itself_are_painted():
    pose = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    vehicles = (
        np.array([[0.0, 0.0, 0.75, 4.5, 1.8, 1.5, 0.0],  # the agent itself (id 1)
                  [20.0, 0.0, 2.0, 10.0, 2.5, 4.0, 0.0],  # a truck it hit (id 5)
                  [-20.0, 0.0, 2.0, 10.0, 2.5, 4.0, 0.0]]),  # a truck it did not (id 6)
        np.array([1, 5, 6]),
        ["car", "truck", "truck"],
    )  # fmt: skip
    statics = (np.array([[0.0, 30.0, 5.0, 10.0, 10.0, 10.0, 0.0]]), np.array([10000]), ["building"])
    seen = visible_class_map(pose, 1, np.array([5]), vehicles, statics, FINE)
    everything = semantic_map(pose, vehicles[0], vehicles[2], statics[0], statics[2], FINE)
    assert (everything == TRUCK).sum() == 2 * (seen == TRUCK).sum() > 0  # one truck of two
    assert (seen == CAR).sum() == (everything == CAR).sum() > 0  # the agent's own box
    assert (seen == 1).sum() == 0 < (everything == 1).sum()  # a building nobody hit is unknown
    with_building = visible_class_map(pose, 1, np.array([5, 10000]), vehicles, statics, FINE)
    assert (with_building == 1).sum() == (everything == 1).sum()


def test_a_sighting_needs_min_points_in_one_sweep():
    ids = np.array([4, 4, 4, 7, -1, -1, -1, 9, 9])
    assert _seen_ids(ids, 1).tolist() == [4, 7, 9]
    assert _seen_ids(ids, 2).tolist() == [4, 9]
    assert _seen_ids(ids, 3).tolist() == [4]


def test_the_cache_holds_one_hot_maps_of_every_agent_frame_in_the_cache_format(dataset, cache):
    agent_frames = load_split_table(dataset, "agent_frames")
    assert len(cache) == len(agent_frames) and cache.feature_shape == (4, 32, 32)
    features = np.asarray(cache.features, np.float32)
    np.testing.assert_array_equal(features.sum(axis=1), 1.0)  # one class per cell
    assert connector_fields_from_cache(cache) == {
        "bev_channels": 4, "bev_height": 32, "bev_width": 32, "bev_range_m": 64.0, "modality": "lidar"
    }  # fmt: skip
    # every row is its agent's visible class map, recomputed here from the stored geometry
    frames = load_split_table(dataset, "frames")
    episodes = load_split_table(dataset, "episodes")
    statics = episodes[0]
    painted_less = 0
    for row in range(0, len(agent_frames), 7):
        item = agent_frames[row]
        frame = frames.filter(
            lambda e, t, item=item: e == item["episode_id"] and t == item["frame_index"],
            input_columns=["episode_id", "frame_index"],
        )[0]
        vehicles = (np.asarray(frame["vehicle_boxes"]), np.asarray(frame["vehicle_ids"]), frame["vehicle_classes"])
        static = (np.asarray(statics["static_boxes"]).reshape(-1, 7), np.asarray(statics["static_ids"]),
                  statics["static_classes"])  # fmt: skip
        seen = _seen_ids(np.asarray(item["lidar_object_ids"]), 2)
        expected = visible_class_map(np.asarray(item["pose_true"]), item["vehicle_id"], seen, vehicles, static, GRID)
        key = f"{item['episode_id']}/{item['frame_index']}/{item['agent_index']}"
        np.testing.assert_array_equal(cache.get([key])[0].argmax(axis=0), expected)
        everything = semantic_map(np.asarray(item["pose_true"]), vehicles[0], vehicles[2], static[0], static[2], GRID)
        painted_less += int((expected > 0).sum() < (everything > 0).sum())
    assert painted_less > 0  # some agents miss objects another one hits: the oracle is not the full map


def test_the_same_cache_is_kept_and_another_one_is_refused(dataset, cache):
    before = (cache.path / "cache.json").stat().st_mtime_ns
    assert write_visible_ground_truth_cache(dataset, GRID, "vgt", min_points=2, progress=False) == cache.path
    assert (cache.path / "cache.json").stat().st_mtime_ns == before
    assert json.loads((cache.path / "cache.json").read_text())["encoder"].endswith(">= 2 LiDAR points")
    with pytest.raises(FileExistsError, match="fingerprint"):
        write_visible_ground_truth_cache(dataset, GRID, "vgt", min_points=3, progress=False)
    with pytest.raises(ValueError, match="min_points"):
        write_visible_ground_truth_cache(dataset, GRID, "vgt2", min_points=0, progress=False)


def test_the_true_poses_variant_differs_only_in_the_poses_the_warp_reads(dataset, cache):
    truth = BevFeatureCache(
        write_visible_ground_truth_cache(dataset, GRID, "vgt-true", min_points=2, progress=False, true_poses=True)
    )
    rows = load_split_table(dataset, "agent_frames").select_columns(["pose", "pose_true"]).with_format("numpy")[:]
    np.testing.assert_array_equal(truth.frames_meta.pose, rows["pose_true"])
    np.testing.assert_array_equal(cache.frames_meta.pose, rows["pose"])
    assert not np.array_equal(rows["pose"], rows["pose_true"])  # the simulator's GPS/IMU noise
    np.testing.assert_array_equal(np.asarray(truth.features), np.asarray(cache.features))
    assert truth.info["fingerprint"] != cache.info["fingerprint"] and truth.info["encoder"].endswith("true poses")
