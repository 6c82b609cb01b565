"""The smoke preset end to end with the real ray tracer and renderer (tiny sensors): output, labels, physics."""

from __future__ import annotations

import json

import numpy as np
import pytest
from datasets import load_from_disk
from sim_test_configs import segment_hits_box, smoke_test_config

from bev_connector.sim.radio import free_space_power_dbm
from bev_connector.sim.runner import generate
from bev_connector.tasks import parse_answer


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    config = smoke_test_config()
    out = tmp_path_factory.mktemp("smoke")
    result = generate(config, out, progress=False)
    return config, out, result


def test_output_loads_with_declared_layout(smoke):
    config, out, result = smoke
    assert result["status"] == "assembled"
    frames = load_from_disk(str(out / "frames"))
    agents = load_from_disk(str(out / "agent_frames"))
    episodes = load_from_disk(str(out / "episodes"))
    samples = load_from_disk(str(out / "samples"))
    num_agents = 1 + config.traffic.num_helpers
    assert len(frames) == config.num_frames and len(agents) == config.num_frames * num_agents
    assert sorted(samples) == ["test", "train", "validation"] and len(samples["train"]) > 0
    assert episodes[0]["split"] == "train"  # a single episode goes to train
    row = agents[7]
    assert row["key"] == f"0/{row['frame_index']}/{row['agent_index']}"
    assert [im.size for im in row["images"]] == [(config.cameras.width, config.cameras.height)] * 3
    assert np.asarray(row["intrinsics"]).shape == (3, 3, 3) and np.asarray(row["extrinsics"]).shape == (
        3,
        4,
        4,
    )
    points = np.asarray(row["lidar_points"])
    assert points.ndim == 2 and points.shape[1] == 4 and len(points) == len(row["lidar_object_ids"]) > 0
    # every point's object exists: ground, a static box of the episode or a vehicle of the frame
    known = {-1, *episodes[0]["static_ids"], *frames[row["frame_index"]]["vehicle_ids"]}
    assert set(row["lidar_object_ids"]) <= known
    # samples only reference frames that exist, and answers parse back to their labels
    keys = set(frames["key"])
    for sample in samples["train"]:
        assert f"{sample['episode_id']}/{sample['frame_index']}" in keys
        assert parse_answer(sample["task"], sample["answer"]) == sample["label"]
    assert (out / "README.md").read_text().count("bev-connector") > 0
    summary = json.loads((out / "simulation.json").read_text())["summary"]
    assert summary["frames_per_second"] > 0 and summary["rsu_within_bev_range"]


def test_lidar_points_lie_on_the_box_of_their_object_id(smoke):
    """Merged meshes map each triangle to its box: a point's id must name the box (or ground) it lies on."""
    import torch

    from bev_connector.geometry import pose_to_matrix

    config, out, _ = smoke
    frames = load_from_disk(str(out / "frames"))
    agents = load_from_disk(str(out / "agent_frames"))
    episode = load_from_disk(str(out / "episodes"))[0]
    static = dict(zip(episode["static_ids"], np.asarray(episode["static_boxes"]), strict=True))
    tolerance = 5 * config.lidar.range_noise_m + 1e-3
    checked = {"ground": 0, "static": 0, "vehicle": 0}
    for row in agents.select(range(0, len(agents), 5)):
        frame = frames[row["frame_index"]]
        vehicles = dict(zip(frame["vehicle_ids"], np.asarray(frame["vehicle_boxes"]), strict=True))
        points = np.asarray(row["lidar_points"], dtype=np.float64)[:, :3]
        T_world_agent = pose_to_matrix(torch.tensor(row["pose_true"], dtype=torch.float64)).numpy()
        world = points @ T_world_agent[:3, :3].T + T_world_agent[:3, 3]
        for xyz, object_id in zip(world, row["lidar_object_ids"], strict=True):
            if object_id == -1:
                assert abs(xyz[2]) < tolerance
                checked["ground"] += 1
                continue
            box = static[object_id] if object_id >= 10000 else vehicles[object_id]
            yaw = float(box[6])
            offset = xyz - box[:3]
            local = [
                np.cos(yaw) * offset[0] + np.sin(yaw) * offset[1],
                -np.sin(yaw) * offset[0] + np.cos(yaw) * offset[1],
                offset[2],
            ]
            assert np.all(np.abs(local) <= box[3:6] / 2 + tolerance), (object_id, xyz, box)
            checked["static" if object_id >= 10000 else "vehicle"] += 1
    assert min(checked.values()) > 0, checked


def test_los_labels_agree_with_segment_box_test(smoke):
    _, out, _ = smoke
    frames = load_from_disk(str(out / "frames"))
    static = np.asarray(load_from_disk(str(out / "episodes"))[0]["static_boxes"])
    expected = []
    for row in frames:
        boxes = np.concatenate([static, np.asarray(row["vehicle_boxes"])])
        tx, rx = np.asarray(row["rsu_antenna_position"]), np.asarray(row["ego_antenna_position"])
        expected.append(int(not any(segment_hits_box(tx, rx, box) for box in boxes)))
    assert 0 < sum(expected) < len(expected)  # the smoke episode has both LoS and NLoS frames
    assert frames["label_los"] == expected


def test_los_paths_match_free_space_path_loss(smoke):
    config, out, _ = smoke
    frames = load_from_disk(str(out / "frames"))
    checked = 0
    for row in frames:
        los_paths = [p for p in json.loads(row["path_summary"]) if p["type"] == "los"]
        assert len(los_paths) == int(row["los"])
        if los_paths:
            distance = np.linalg.norm(np.subtract(row["rsu_antenna_position"], row["ego_antenna_position"]))
            assert abs(los_paths[0]["power_dbm"] - free_space_power_dbm(config.radio, distance)) < 0.5
            assert row["rx_power_dbm"] >= los_paths[0]["power_dbm"] - 1e-3  # other paths only add power
            checked += 1
    assert checked > 0


def test_blockage_labels_follow_the_los_sequence(smoke):
    config, out, _ = smoke
    frames = load_from_disk(str(out / "frames"))
    los = np.asarray(frames["label_los"])
    horizon = config.blockage_horizon
    positives = 0
    for t, row in enumerate(frames):
        if not los[t] or t + horizon >= len(los):
            assert row["label_blockage"] == -1
            continue
        future_blocked = ~los[t + 1 : t + 1 + horizon].astype(bool)
        assert row["label_blockage"] == int(future_blocked.any())
        if future_blocked.any():
            positives += 1
            k = int(np.argmax(future_blocked)) + 1
            assert row["steps_to_blockage"] == k
            blocked = frames[t + k]
            assert row["blocker_id"] == blocked["obstruction_id"]
            assert row["blocker_id"] in blocked["vehicle_ids"]  # the smoke event is a vehicle
            index = list(blocked["vehicle_ids"]).index(row["blocker_id"])
            assert row["blocker_class"] == blocked["vehicle_classes"][index]
            # the blocker really is on the RSU-ego segment at t+k
            box = np.asarray(blocked["vehicle_boxes"])[index]
            assert segment_hits_box(blocked["rsu_antenna_position"], blocked["ego_antenna_position"], box)
    assert positives > 0
    samples = load_from_disk(str(out / "samples"))["train"].filter(
        lambda s: s["task"] == "blockage" and s["label"]
    )
    assert len(samples) == positives and all("expected to block" in s["answer"] for s in samples)


def test_evidence_points_recheck_from_the_lidar_rows(smoke):
    """The stored LiDAR points on each deciding object equal a recount from `agent_frames`."""
    config, out, _ = smoke
    frames = load_from_disk(str(out / "frames"))
    agents = load_from_disk(str(out / "agent_frames"))
    ids = {(r["episode_id"], r["frame_index"], r["agent_index"]): (np.asarray(r["lidar_object_ids"]), r["shared"])
           for r in agents.select_columns(["episode_id", "frame_index", "agent_index", "lidar_object_ids", "shared"])}  # fmt: skip
    window = config.evidence_window_frames
    checked = 0
    for row in frames:
        for prefix, obj in (("obstruction", row["obstruction_id"] if not row["los"] else -1),
                            ("blocker", row["blocker_id"] if row["label_blockage"] == 1 else -1)):  # fmt: skip
            if obj < 0:
                assert row[f"{prefix}_ego_points"] == -1
                continue
            e, t = row["episode_id"], row["frame_index"]
            span = range(max(0, t - window + 1), t + 1)
            ego = max(int(np.sum(ids[(e, u, 0)][0] == obj)) for u in span)
            helper = max([int(np.sum(ids[(e, u, a)][0] == obj)) for u in span for a in range(1, 6)
                          if ids[(e, u, a)][1]] or [0])  # fmt: skip
            assert (row[f"{prefix}_ego_points"], row[f"{prefix}_helper_points"]) == (ego, helper)
            checked += 1
    assert checked > 0  # the smoke episode has obstructions and a blockage
