"""The references (majority, shortcut rules, geometric oracle) on a real smoke dataset and hand-made scenes."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from smoke_dataset import smoke_dataset

from bev_connector.eval import references
from bev_connector.eval.metrics import metrics_by_task
from bev_connector.eval.references import (
    REFERENCES,
    EpisodeGeometry,
    just_cleared,
    load_geometry,
    oracle_cut,
    segment_hits_boxes,
)
from bev_connector.tasks import STRATA, TASKS


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return smoke_dataset(str(tmp_path_factory.getbasetemp()))


@pytest.fixture(scope="module")
def episode(dataset) -> EpisodeGeometry:
    (geometry,) = load_geometry(dataset, [0], with_lidar=True).values()
    return geometry


def test_every_reference_answers_every_question_with_a_verdict(dataset):
    samples = references.sample_rows(dataset, "train")
    for name, (_, function) in REFERENCES.items():
        records = function(dataset, "train")
        assert [r.sample_id for r in records] == samples["sample_id"], name
        assert all(r.prediction in (0, 1) for r in records), name
        assert [r.label for r in records] == samples["label"], name
        # every record carries its question's stored stratum and family, never a default
        assert [r.stratum for r in records] == samples["stratum"], name
        assert [r.scene_family for r in records] == samples["scene_family"], name
        assert set(samples["stratum"]) <= set(STRATA)


def test_majorities_answer_the_most_frequent_label_of_their_split(dataset):
    samples = references.sample_rows(dataset, "train")
    for record in references.majority_records(dataset, "train", source="train"):
        labels = [lab for t, lab in zip(samples["task"], samples["label"], strict=True) if t == record.task]
        assert record.prediction == int(sum(labels) > len(labels) - sum(labels))
    with pytest.raises(ValueError, match="source"):
        references.majority_records(dataset, "train", source="future")


def test_just_cleared_reads_only_the_two_frames_before_the_key_frame():
    los = np.array([1, 0, 1, 1, 1, 0, 0, 1])
    assert [just_cleared(los, t) for t in range(len(los))] == [0, 0, 1, 1, 0, 0, 1, 1]
    rng = np.random.default_rng(0)
    for t in range(len(los)):
        # whatever the key frame and the future hold, the answer is the same: no future leak
        future = rng.integers(0, 2, size=len(los) - t)
        assert just_cleared(np.concatenate([los[:t], future]), t) == just_cleared(los, t)


def test_shortcuts_follow_their_rules_on_the_real_labels(dataset, episode):
    for record in references.shortcut_records(dataset, "train"):
        t = int(record.sample_id.split("/")[1])
        expected = {
            "los": episode.label_los[t - 1] if t else 1,
            "availability": episode.label_los[t],
            "blockage": int((episode.label_los[max(0, t - 2) : t] == 0).any()),
        }[record.task]
        assert record.prediction == expected


def test_oracle_los_matches_the_ray_traced_label_on_every_frame(episode):
    # no forecast at t: the boxes at t decide, and they are what the ray tracer's scene held
    oracle = [int(not oracle_cut(episode, t, 0)) for t in range(len(episode.label_los))]
    assert oracle == episode.label_los.tolist()
    assert 0 < sum(oracle) < len(oracle)  # the smoke episode has both LoS and NLoS frames


def test_oracle_forecast_of_a_scene_where_nothing_moves_is_its_present(episode):
    for t in range(len(episode.label_los)):
        frozen = dataclasses.replace(
            episode,
            vehicle_boxes=[episode.vehicle_boxes[t]] * len(episode.label_los),
            vehicle_ids=[episode.vehicle_ids[t]] * len(episode.label_los),
            ego_antenna=np.repeat(episode.ego_antenna[t : t + 1], len(episode.label_los), axis=0),
        )
        present = oracle_cut(frozen, t, 0)
        assert all(oracle_cut(frozen, t, k) == present for k in (1, 2, 3))
        assert present == (episode.label_los[t] == 0)


def _crossing_scene() -> EpisodeGeometry:
    """The RSU at (0, 0, 5), the ego's antenna fixed at (20, 0, 2) (the link runs along y = 0); an 8 m long, 4 m
    tall truck (id 7) drives north at 2 m per frame along x = 10, its centre at y = -11.5 + 2 t, so it covers the
    link (|y_centre| <= 4) at frames 4..7."""
    frames = 8
    ego = [20.0, 0.0, 0.75, 4.0, 1.8, 1.5, 0.0]
    boxes = [np.array([ego, [10.0, -11.5 + 2.0 * t, 2.0, 8.0, 2.5, 4.0, np.pi / 2]]) for t in range(frames)]
    return EpisodeGeometry(
        label_los=np.ones(frames, dtype=np.int64),
        vehicle_boxes=boxes,
        vehicle_ids=[np.array([0, 7])] * frames,
        rsu=np.tile([0.0, 0.0, 5.0], (frames, 1)),
        ego_antenna=np.tile([20.0, 0.0, 2.0], (frames, 1)),
        static_boxes=np.zeros((0, 7)),
        static_ids=np.zeros(0, dtype=np.int64),
        ego_vehicle_id=0,
        ego_hits=[{} for _ in range(frames)],
    )


def test_oracle_extrapolates_at_constant_velocity_and_the_visible_oracle_knows_only_what_the_ego_hit():
    scene = _crossing_scene()
    # the truck's front (y_centre + 4) reaches the link at frame 3.75: cut from frame 4 on, not before
    assert [oracle_cut(scene, t, 0) for t in range(8)] == [False] * 4 + [True] * 4
    # at t = 2 (velocity 2 m per frame, from frames 1 -> 2) the forecast reaches the link at t+2 = 4
    assert [oracle_cut(scene, 2, k) for k in (1, 2, 3)] == [False, True, True]
    # a truck the ego's LiDAR never hit is unknown to the ego-visible oracle; one it hit is known
    assert not oracle_cut(scene, 2, 2, known=set())
    assert oracle_cut(scene, 2, 2, known={7})


def test_an_oracle_on_cells_knows_positions_and_velocities_only_to_the_cell():
    scene = _crossing_scene()
    # exact: at t = 2 the truck (y = -7.5, 2 m per frame) first cuts the link at t+2
    assert [oracle_cut(scene, 2, k) for k in (1, 2)] == [False, True]
    # on 4 m cells it sits at y = -6 (t = 2) after y = -10 (t = 1): 4 m per frame, so it cuts at t+1 already
    assert [oracle_cut(scene, 2, k, cell_m=4.0) for k in (1, 2)] == [True, True]
    snapped = references.snap_to_cells(scene.vehicle_boxes[2], 4.0)
    np.testing.assert_allclose(snapped[1, :3], [10.0, -6.0, 2.0])  # x = 10 already a cell centre; z kept
    np.testing.assert_array_equal(snapped[:, 3:], scene.vehicle_boxes[2][:, 3:])  # sizes and headings kept
    assert references.snap_to_cells(scene.vehicle_boxes[2], None) is scene.vehicle_boxes[2]


def test_the_shared_visible_oracle_knows_what_a_helper_saw_and_the_ego_did_not():
    scene = dataclasses.replace(_crossing_scene(), shared_hits=[{} for _ in range(8)])
    scene.shared_hits[1] = {7: 12}  # a shared helper's sweep hit the truck at frame 1; the ego's never did
    assert references._visible(scene, 2, 3, 10, "ego") == set()
    assert references._visible(scene, 2, 3, 10, "shared") == {7}
    assert references._visible(scene, 2, 3, 13, "shared") == set()  # 12 points are below a threshold of 13
    assert references._visible(scene, 4, 3, 10, "shared") == set()  # frame 1 has left the window t-2..t
    assert oracle_cut(scene, 2, 2, known=references._visible(scene, 2, 3, 10, "shared"))
    with pytest.raises(ValueError, match="visible_to"):
        references.oracle_records("unused", "test", visible_only=True, visible_to="rsu")


def test_shared_hits_hold_the_egos_and_each_shared_helpers_points(dataset):
    from bev_connector.encoder.inputs import load_split_table

    (geometry,) = load_geometry(dataset, [0], with_lidar=True).values()
    columns = ("episode_id", "frame_index", "agent_index", "shared", "lidar_object_ids")
    rows = load_split_table(dataset, "agent_frames").select_columns(list(columns))[:]
    expected = [dict() for _ in range(len(geometry.label_los))]
    for e, t, a, shared, ids in zip(*(rows[name] for name in columns), strict=True):
        if e != 0 or not (a == 0 or shared):
            continue
        for object_id in ids:
            if object_id >= 0:
                expected[t][object_id] = expected[t].get(object_id, 0) + 1
    assert geometry.shared_hits == expected
    assert any(len(s) > len(e) for s, e in zip(geometry.shared_hits, geometry.ego_hits, strict=True))
    for shared_frame, ego_frame in zip(geometry.shared_hits, geometry.ego_hits, strict=True):
        assert all(shared_frame[i] >= c for i, c in ego_frame.items())


def test_segment_box_test_on_hand_cases():
    box = np.array([[0.0, 0.0, 1.0, 2.0, 2.0, 2.0, 0.0]])
    assert segment_hits_boxes(np.array([-5.0, 0, 1]), np.array([5.0, 0, 1]), box).tolist() == [True]
    assert segment_hits_boxes(np.array([-5.0, 0, 3]), np.array([5.0, 0, 3]), box).tolist() == [False]
    assert segment_hits_boxes(np.array([-5.0, 0, 1]), np.array([-2.0, 0, 1]), box).tolist() == [False]
    # rotated by 45 degrees the box's corner reaches |y| = sqrt(2) > 1.2
    rotated = box.copy()
    rotated[0, 6] = np.pi / 4
    assert segment_hits_boxes(np.array([-5.0, 1.2, 1]), np.array([5.0, 1.2, 1]), rotated).tolist() == [True]
    assert segment_hits_boxes(np.array([-5.0, 1.2, 1]), np.array([5.0, 1.2, 1]), box).tolist() == [False]
    assert segment_hits_boxes(np.zeros(3), np.ones(3), np.zeros((0, 7))).shape == (0,)


def test_references_feed_the_metrics(dataset):
    figures = metrics_by_task(references.oracle_records(dataset, "train"))
    assert set(figures) - {"overall"} <= set(TASKS)
    assert figures["los"]["accuracy"] == 1.0  # matches the ray tracer, as above


def test_the_runner_gets_every_reference_or_a_note(dataset, tmp_path):
    from bev_connector.experiments.steps import REFERENCE_SYSTEMS, reference_systems

    systems, notes = reference_systems(dataset, "train")
    assert set(systems) == set(REFERENCE_SYSTEMS) and notes == []
    assert all(system["purpose"] and system["records"] for system in systems.values())
    systems, notes = reference_systems(tmp_path, "test")  # not a dataset: notes, no crash
    assert systems == {} and len(notes) == len(REFERENCE_SYSTEMS)


def test_the_oracle_calls_a_link_available_only_within_the_free_space_range_of_the_stored_budget(dataset, tmp_path):
    # 28 GHz, 15 dBm EIRP into a 0 dBi car antenna, -80 dBm threshold: Friis gives 95 dB of path loss, at 47.9 m
    radio = {"tx_power_dbm": 5.0, "tx_gain_dbi": 10.0, "rx_gain_dbi": 0.0, "frequency_hz": 28e9,
             "availability_threshold_dbm": -80.0}  # fmt: skip
    (tmp_path / "simulation.json").write_text(json.dumps({"config": {"radio": radio}}))
    assert references.free_space_range_m(tmp_path) == pytest.approx(47.9, abs=0.05)
    (tmp_path / "simulation.json").write_text(json.dumps({"config": {}}))
    assert references.free_space_range_m(tmp_path) == float("inf")

    # on the real data: "available" only where the oracle also says LoS, never beyond the dataset's own range
    reach = references.free_space_range_m(dataset)
    assert 10 < reach < 1e4
    records = references.oracle_records(dataset, "train")
    frame_of = {r.sample_id: int(r.sample_id.split("/")[1]) for r in records}  # "{episode}/{frame}/{task}/..."
    los = {(r.episode_id, frame_of[r.sample_id]): r.prediction for r in records if r.task == "los"}
    geometry = load_geometry(dataset, sorted({r.episode_id for r in records}))
    checked = 0
    for record in records:
        t = frame_of[record.sample_id]
        key = (record.episode_id, t)
        if record.task == "availability" and key in los:
            episode = geometry[record.episode_id]
            distance = np.linalg.norm(episode.ego_antenna[t] - episode.rsu[t])
            assert record.prediction <= los[key] and (distance <= reach or record.prediction == 0)
            checked += 1
    assert checked > 0


def test_the_command_prints_a_table_per_stratum_and_writes_every_report(dataset, tmp_path, capsys):
    out = tmp_path / "references.json"
    assert references.main([str(dataset), "--split", "train", "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    saved = json.loads(out.read_text())
    assert set(saved["references"]) == set(REFERENCES)
    strata = set(saved["references"]["oracle"]["by_stratum"])
    assert strata and strata <= set(STRATA)
    for stratum in strata:
        assert f"train questions of evidence stratum `{stratum}`" in printed
    assert saved["references"]["shortcuts"]["num_samples"] == len(references.sample_rows(dataset, "train")["label"])


def test_the_command_adds_the_oracles_on_cells_when_asked(dataset, tmp_path, capsys):
    out = tmp_path / "cells.json"
    assert references.main([str(dataset), "--split", "train", "--json", str(out), "--cell-m", "4"]) == 0
    added = {f"{name}_cells_4m" for name in ("oracle", "oracle_ego_visible", "oracle_shared_visible")}
    printed = capsys.readouterr().out
    saved = json.loads(out.read_text())["references"]
    assert set(saved) == set(REFERENCES) | added
    assert saved["oracle_cells_4m"]["description"] == REFERENCES["oracle"][0]
    assert all(f"| {name} |" in printed for name in added)
    with pytest.raises(SystemExit):
        references.main([str(dataset), "--cell-m", "0"])


def test_the_blocker_travel_example_measures_each_positives_blocker(dataset):
    import importlib.util

    from bev_connector.encoder.inputs import load_split_table

    path = references.Path(__file__).resolve().parents[1] / "examples" / "analysis" / "blocker_travel.py"
    spec = importlib.util.spec_from_file_location("blocker_travel", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    speed, travel = module.blocker_motion(str(dataset), "train")
    frames = load_split_table(dataset, "frames").select_columns(["label_blockage", "steps_to_blockage"])[:]
    positives = [s for label, s in zip(frames["label_blockage"], frames["steps_to_blockage"], strict=True) if label]
    assert 0 < len(speed) <= len(positives)
    assert np.all(speed > 0) and np.all(speed < 3.0)  # m per frame at 10 Hz: below 30 m/s
    np.testing.assert_allclose(travel / speed, np.round(travel / speed))  # whole frames to the cut
    assert set(np.round(travel / speed).astype(int)) <= set(positives)
