"""Encoder pre-training: the recipe learns the BEV class map, saves a frozen encoder; IoU arithmetic."""

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from encoder_synthetic_data import build_dataset

from bev_connector.encoder import BevEncoder, load_frozen_encoder
from bev_connector.encoder.bev_metrics import BevIoU
from bev_connector.encoder.modeling_bev_encoder import BevEncoderForSemanticMap
from bev_connector.encoder.pretrain_recipe import parse_pretraining_args, run_pretraining
from bev_connector.encoder.pretraining import SemanticMapDataset, evaluate_bev_iou

SMOKE_YAML = str(Path(__file__).resolve().parents[1] / "recipes" / "configs" / "encoder_smoke.yaml")
SMALL_FLAGS = ["--lidar_point_channels", "16", "--lidar_channels", "16", "--bev_channels", "16",
               "--bev_backbone_layers", "1", "--head_channels", "16"]  # fmt: skip


def test_iou_of_a_hand_made_example():
    metric = BevIoU(["background", "car"])
    target = np.zeros((1, 4, 4), int)
    target[0, :2, :2] = 1  # 4 car cells
    prediction = np.zeros((1, 4, 4), int)
    prediction[0, :2, :3] = 1  # 6 predicted, 4 right
    metric.update(prediction, target, ["rain"])
    scores = metric.compute()
    assert scores["all"]["car"] == pytest.approx(4 / 6)
    assert scores["rain"]["background"] == pytest.approx(10 / 12)
    assert scores["all"]["mean_foreground"] == pytest.approx(4 / 6)


def test_recipe_learns_the_class_map_and_saves_a_frozen_encoder(tmp_path):
    data = build_dataset(tmp_path / "data", num_episodes=2, num_frames=4, num_agents=3)
    out = tmp_path / "encoder"
    args, training_args = parse_pretraining_args(
        ["--config", SMOKE_YAML, "--dataset_dir", str(data), "--output_dir", str(out),
         "--modality", "lidar", "--eval_splits", "train", "test", "--max_steps", "40", "--frame_stride", "1",
         "--eval_frame_stride", "1", "--per_device_train_batch_size", "4", "--learning_rate", "1e-2",
         *SMALL_FLAGS]
    )  # fmt: skip
    assert training_args.max_steps == 40 and args.modality == "lidar" and args.lidar_channels == 16
    config = args.encoder_config()
    torch.manual_seed(0)
    untrained = evaluate_bev_iou(
        BevEncoderForSemanticMap(config), SemanticMapDataset(data, config, ["train"]), progress=False
    )
    report = run_pretraining(args, training_args)
    trained = report["bev_iou"]["train"]["all"]
    assert trained["mean_foreground"] > 0.3
    assert trained["mean_foreground"] > untrained["all"]["mean_foreground"] + 0.2
    assert set(report["bev_iou"]["test"]) == {"all", "night"}  # the synthetic test episode is at night
    assert json.loads((out / "bev_iou.json").read_text())["bev_iou"]["train"]["all"] == trained
    encoder = load_frozen_encoder(str(out))
    assert isinstance(encoder, BevEncoder) and not encoder.training
    assert not any(p.requires_grad for p in encoder.parameters())
    assert not (out / "head").exists() and encoder.config.modality == "lidar"


def test_unknown_yaml_field_and_missing_dataset_are_errors(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("modality: lidar\nnum_train_epoch: 3\n")
    with pytest.raises(ValueError, match="num_train_epoch"):
        parse_pretraining_args(["--config", str(bad), "--dataset_dir", str(tmp_path)])
    with pytest.raises(ValueError, match="dataset_dir"):
        parse_pretraining_args(["--config", SMOKE_YAML])
    with pytest.raises(ValueError, match="agent_frames"):
        args, training_args = parse_pretraining_args(
            ["--config", SMOKE_YAML, "--dataset_dir", str(tmp_path),
             "--output_dir", str(tmp_path / "o")]
        )  # fmt: skip
        run_pretraining(args, training_args)
