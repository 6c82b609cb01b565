"""Presets, bad input, determinism of seeds, labels and task texts (no ray tracing except the LLVM checks)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from bev_connector.sim.cli import configure, run
from bev_connector.sim.config import PRESETS, preset_config
from bev_connector.sim.labels import compute_labels
from bev_connector.sim.llvm import LLVMUnavailableError, _check
from bev_connector.sim.radio import RadioConfig
from bev_connector.sim.runner import check_output_folder, generate, parse_shard, shard_episodes
from bev_connector.sim.town import TownConfig, build_town
from bev_connector.sim.traffic import TrafficConfig, simulate_traffic
from bev_connector.sim.writer import assign_splits
from bev_connector.tasks import (
    CANDIDATE_ANSWERS,
    TASKS,
    answer_for,
    instruction_for,
    num_templates,
    parse_answer,
)


def _cli(*argv: str) -> int:
    import argparse

    parser = argparse.ArgumentParser()
    configure(parser)
    return run(parser.parse_args(list(argv)))


def test_presets_match_the_paper_protocol():
    paper = preset_config("paper")
    assert (paper.num_episodes, paper.num_frames, paper.traffic.num_helpers) == (50, 200, 5)
    assert paper.weather_counts == {"noon": 30, "night": 10, "rain": 10}
    assert sorted(paper.episode_weathers()) == sorted(["noon"] * 30 + ["night"] * 10 + ["rain"] * 10)
    assert preset_config("smoke").num_episodes == 1 and set(PRESETS) == {"smoke", "small", "paper", "benchmark"}
    assert preset_config("small", num_episodes=5).weather_counts == {"noon": 3, "night": 1, "rain": 1}
    # the benchmark keeps the paper's weather mix (60 / 20 / 20 %) and holds out at least 30 test episodes
    benchmark = preset_config("benchmark")
    assert benchmark.weather_counts == {"noon": 144, "night": 48, "rain": 48}
    splits = assign_splits(
        benchmark.num_episodes, benchmark.seed, benchmark.episode_weathers(), benchmark.validation_fraction,
        benchmark.test_fraction,
    )  # fmt: skip
    assert splits.count("test") >= 30


def test_bad_input_gives_clear_errors(tmp_path, capsys):
    with pytest.raises(ValueError, match="unknown preset 'huge'"):
        preset_config("huge")
    assert _cli("--preset", "huge", "--out", str(tmp_path / "x")) == 2
    assert "unknown preset" in capsys.readouterr().err
    with pytest.raises(ValueError, match="num_frames"):
        preset_config("smoke", num_frames=0)
    with pytest.raises(ValueError, match="weather_counts must sum"):
        preset_config("smoke", weather_counts={"noon": 2})
    with pytest.raises(ValueError, match="frequency_hz"):
        RadioConfig(frequency_hz=0)
    with pytest.raises(ValueError, match="num_roads"):
        TownConfig(num_roads=1)
    with pytest.raises(ValueError, match="num_helpers"):
        TrafficConfig(num_helpers=-1)
    with pytest.raises(ValueError, match="shard"):
        parse_shard("3/2")
    with pytest.raises(ValueError, match="workers"):
        generate(preset_config("smoke"), tmp_path / "w", workers=0)
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    with pytest.raises(ValueError, match="not writable"):
        check_output_folder(blocker / "out")
    assert _cli("--preset", "smoke", "--out", str(blocker / "out")) == 2
    assert "not writable" in capsys.readouterr().err


def test_parts_of_another_config_are_refused(tmp_path):
    from bev_connector.sim.runner import _check_manifest

    _check_manifest(tmp_path, preset_config("smoke"), overwrite=False)
    with pytest.raises(ValueError, match="another configuration"):
        _check_manifest(tmp_path, preset_config("smoke", seed=3), overwrite=False)


def test_llvm_version_check():
    with pytest.raises(LLVMUnavailableError, match="too old"):
        _check((15, 0, 6), "test")
    with pytest.raises(LLVMUnavailableError, match="no usable libLLVM"):
        _check(None, "test")
    _check((19, 1, 0), "test")
    code = "from bev_connector.sim.llvm import ensure_llvm; ensure_llvm()"
    missing = subprocess.run(
        [sys.executable, "-c", code],
        env={**os.environ, "DRJIT_LIBLLVM_PATH": "/nonexistent/libLLVM.so.19"},
        capture_output=True,
        text=True,
    )
    assert (
        missing.returncode != 0
        and "does not exist" in missing.stderr
        and "karellen-llvm-core" in missing.stderr
    )
    old = sorted(Path("/usr/lib/x86_64-linux-gnu").glob("libLLVM-1[4-6].so.1"))
    if old:  # a system LLVM that would abort the path solver: refused before Dr.Jit loads it
        refused = subprocess.run(
            [sys.executable, "-c", code], env={**os.environ, "DRJIT_LIBLLVM_PATH": str(old[0])}, capture_output=True,
            text=True,
        )  # fmt: skip
        assert refused.returncode != 0 and "too old" in refused.stderr


def test_seeds_do_not_depend_on_the_process():
    config = preset_config("paper")
    here = f"{config.fingerprint()} {''.join(w[0] for w in config.episode_weathers())} {config.rng(3, 'traffic').integers(10**9)}"
    code = (
        "from bev_connector.sim.config import preset_config; c = preset_config('paper');"
        "print(c.fingerprint(), ''.join(w[0] for w in c.episode_weathers()), c.rng(3, 'traffic').integers(10**9))"
    )
    child = subprocess.run(
        [sys.executable, "-c", code],
        env={**os.environ, "PYTHONHASHSEED": "12345"},
        capture_output=True,
        text=True,
    )
    assert child.stdout.strip() == here


def test_town_and_traffic_are_seeded_and_sane():
    config = preset_config("small")
    runs = []
    for _ in range(2):
        town = build_town(config.town, config.rng(0, "town"))
        traffic = simulate_traffic(town, config.traffic, 50, config.rng(0, "traffic"))
        runs.append((town, traffic))
    (town, traffic), (_, again) = runs
    np.testing.assert_array_equal(traffic.boxes, again.boxes)
    assert np.all(town.static_ids >= 10000) and np.all(traffic.vehicle_ids < 10000)
    assert len(traffic.agent_vehicle_index) == 1 + config.traffic.num_helpers
    assert {"van", "truck", "bus"} & set(traffic.vehicle_classes)
    # vehicles keep their sizes and move at plausible speeds (10 Hz)
    step = np.linalg.norm(np.diff(traffic.boxes[:, :, :2], axis=0), axis=-1)
    assert step.max() < 1.5 and traffic.speeds.max() <= 12.0 + 1e-6
    assert np.all(traffic.boxes[:, :, 3:6] == traffic.boxes[:1, :, 3:6])
    other = simulate_traffic(town, config.traffic, 50, config.rng(1, "traffic"))
    assert not np.array_equal(other.boxes, traffic.boxes)


def test_labels_from_a_known_sequence():
    los = np.array([1, 1, 1, 0, 0, 1, 1, 1, 1, 1], dtype=bool)
    power = np.array([-50, -60, -70, -85, -90, -79, -80, -81, -60, -60.0])
    obstruction = np.array([-1, -1, -1, 7, 7, -1, -1, -1, -1, -1])
    classes = ["", "", "", "bus", "bus", "", "", "", "", ""]
    labels = compute_labels(los, power, obstruction, classes, threshold_dbm=-80.0, horizon=3)
    assert labels.blockage.tolist() == [1, 1, 1, -1, -1, 0, 0, -1, -1, -1]
    assert labels.steps_to_blockage.tolist()[:3] == [3, 2, 1]
    assert labels.blocker_class[:3] == ["bus"] * 3 and labels.blocker_id.tolist()[:3] == [7, 7, 7]
    assert labels.available.tolist() == [1, 1, 1, 0, 0, 1, 1, 0, 1, 1]


def test_splits_are_by_episode():
    for count in (1, 2, 3, 10, 50):
        splits = assign_splits(count, seed=0)
        assert len(splits) == count
        if count >= 3:
            assert {"train", "validation", "test"} <= set(splits)
    assert assign_splits(50, 0).count("train") == 40
    assert shard_episodes(10, (0, 3)) + shard_episodes(10, (1, 3)) + shard_episodes(10, (2, 3)) == list(
        range(10)
    )


def test_held_out_splits_cover_every_weather():
    weathers = ["noon"] * 30 + ["night"] * 10 + ["rain"] * 10  # the paper preset's counts

    def held_out_weathers(splits: list[str], split: str) -> set[str]:
        return {w for w, s in zip(weathers, splits, strict=True) if s == split}

    # seeds whose plain draw leaves a weather out of the test split (about half of them)
    short = [seed for seed in range(20) if len(held_out_weathers(assign_splits(50, seed), "test")) < 3]
    assert short
    for seed in short:
        splits = assign_splits(50, seed, weathers)
        assert splits == assign_splits(50, seed, weathers)  # still seeded
        assert [splits.count(s) for s in ("train", "validation", "test")] == [40, 5, 5]
        assert held_out_weathers(splits, "test") == held_out_weathers(splits, "validation") == set(weathers)
        assert held_out_weathers(splits, "train") == set(weathers)
        # only the swapped-in episodes and the ones they replaced moved
        plain = assign_splits(50, seed)
        moved = [k for k in range(50) if splits[k] != plain[k]]
        assert moved and all("train" in (splits[k], plain[k]) for k in moved)
    # a draw that already holds as many weathers as it can is kept (the small preset: 2 test episodes)
    small = ["noon"] * 10 + ["night"] * 5 + ["rain"] * 5
    for seed in range(20):
        plain = assign_splits(20, seed)
        if all(len({small[k] for k in range(20) if plain[k] == s}) == 2 for s in ("validation", "test")):
            assert assign_splits(20, seed, small) == plain
    # a weather with a single episode stays in training
    lone = ["noon"] * 9 + ["rain"]
    for seed in range(10):
        splits = assign_splits(10, seed, lone)
        if assign_splits(10, seed)[9] == "train":
            assert splits[9] == "train"
    with pytest.raises(ValueError, match="weathers must name one weather per episode"):
        assign_splits(10, 0, ["noon"] * 9)


def test_answers_parse_back_and_start_with_the_verdict():
    for task in TASKS:
        assert num_templates(task) >= 3
        assert len({instruction_for(task, k) for k in range(num_templates(task))}) == num_templates(task)
        for label, verdict in CANDIDATE_ANSWERS[task].items():
            answer = answer_for(
                task, label, "a bus is expected to block the line of sight in about 2 time steps"
            )
            assert answer.startswith(verdict) and parse_answer(task, answer) == label
    assert answer_for(
        "blockage", 1, "a bus is expected to block the line of sight in about 2 time steps"
    ) == ("Yes - a bus is expected to block the line of sight in about 2 time steps.")
    assert parse_answer("los", "I am not sure") is None and parse_answer("los", " no, it is blocked") == 0
    assert "-80" in instruction_for("availability", 0)
    with pytest.raises(ValueError, match="task must be one of"):
        instruction_for("weather", 0)
