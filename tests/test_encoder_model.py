"""BevEncoder: modality switches, save/load through the Auto classes, errors on bad input."""

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import pytest
import torch
from transformers import AutoConfig, AutoModel

from bev_connector.encoder import BevEncoder, BevEncoderConfig, BevEncoderForSemanticMap

SMALL = dict(camera_backbone_channels=[8, 8, 8], camera_channels=8, num_depth_bins=8, lidar_point_channels=8,
             lidar_channels=8, bev_channels=8, bev_backbone_layers=1, head_channels=8)  # fmt: skip


def inputs(batch=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    K = torch.tensor([[20.0, 0.0, 16.0], [0.0, 20.0, 16.0], [0.0, 0.0, 1.0]]).expand(batch, 3, 3, 3)
    T = torch.eye(4).repeat(batch, 3, 1, 1)
    T[..., :3, :3] = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    T[..., :3, 3] = torch.tensor([1.0, 0.0, 1.8])
    return {
        "images": torch.rand(batch, 3, 3, 32, 32, generator=g),
        "intrinsics": K.clone(),
        "extrinsics": T,
        "lidar_points": torch.randn(batch, 200, 4, generator=g) * 15,
    }


def make(modality, seed=0):
    torch.manual_seed(seed)
    return BevEncoder(BevEncoderConfig(modality=modality, **SMALL)).eval()


def test_modality_switches_change_parameters_and_outputs():
    encoders = {m: make(m) for m in ("camera+lidar", "camera", "lidar")}
    names = {m: {n.split(".")[0] for n, _ in e.named_parameters()} for m, e in encoders.items()}
    assert names["camera+lidar"] == {"camera", "lidar", "fuser", "backbone"}
    assert names["camera"] == {"camera", "fuser", "backbone"} and names["lidar"] == {
        "lidar",
        "fuser",
        "backbone",
    }
    x, moved = inputs(), inputs()
    moved["lidar_points"] = moved["lidar_points"] + torch.tensor([5.0, 0.0, 0.0, 0.0])
    brighter = {**x, "images": (x["images"] * 0.3)}
    with torch.no_grad():
        out = {m: e(**x).bev_features for m, e in encoders.items()}
        assert all(o.shape == (2, 8, 64, 64) for o in out.values())
        # each branch sees only its own sensor
        assert torch.equal(encoders["camera"](**moved).bev_features, out["camera"])
        assert not torch.allclose(encoders["lidar"](**moved).bev_features, out["lidar"])
        assert torch.equal(encoders["lidar"](**brighter).bev_features, out["lidar"])
        assert not torch.allclose(encoders["camera"](**brighter).bev_features, out["camera"])
        # switching a sensor off at call time (sensor failure) changes the fused map and needs no images
        full = encoders["camera+lidar"]
        lidar_only = full(lidar_points=x["lidar_points"], modality="lidar").bev_features
        assert not torch.allclose(lidar_only, out["camera+lidar"])


def test_save_and_load_through_auto_classes(tmp_path):
    encoder = make("camera+lidar", seed=3)
    with torch.no_grad():  # move BN statistics away from their defaults so loading them is checked
        for module in encoder.modules():
            if isinstance(module, torch.nn.BatchNorm2d):
                module.running_mean.uniform_(-0.5, 0.5)
    encoder.save_pretrained(tmp_path / "enc")
    assert AutoConfig.from_pretrained(tmp_path / "enc").model_type == "bev_encoder"
    loaded = AutoModel.from_pretrained(tmp_path / "enc").eval()
    assert isinstance(loaded, BevEncoder)
    x = inputs()
    with torch.no_grad():
        assert torch.equal(loaded(**x).bev_features, encoder(**x).bev_features)


def test_head_exports_its_encoder(tmp_path):
    torch.manual_seed(0)
    model = BevEncoderForSemanticMap(BevEncoderConfig(**SMALL))
    labels = torch.randint(0, 4, (2, 64, 64))
    out = model(**inputs(), labels=labels)
    assert out.logits.shape == (2, 4, 64, 64) and out.loss.ndim == 0
    out.loss.backward()
    assert model.encoder.fuser[0].weight.grad is not None
    model.encoder.save_pretrained(tmp_path / "enc")
    loaded = BevEncoder.from_pretrained(tmp_path / "enc").eval()
    model.eval()
    with torch.no_grad():
        assert torch.equal(loaded(**inputs()).bev_features, model.encoder(**inputs()).bev_features)


@pytest.mark.parametrize(
    "change, message",
    [
        ({"images": torch.rand(2, 3, 32, 32)}, "images must have shape"),
        ({"images": torch.rand(2, 3, 3, 30, 32)}, "divisible by 8"),
        ({"intrinsics": torch.rand(2, 3, 4, 4)}, "intrinsics must have shape"),
        ({"lidar_points": torch.rand(2, 10, 3)}, "lidar_points must have shape"),
        ({"lidar_points": None}, "needs lidar_points"),
        ({"lidar_points": torch.rand(3, 10, 4)}, "batch"),
        ({"lidar_mask": torch.ones(2, 7, dtype=torch.bool)}, "lidar_mask"),
    ],
)
def test_bad_inputs_raise_clear_errors(change, message):
    with pytest.raises(ValueError, match=message):
        make("camera+lidar")(**{**inputs(), **change})


def test_bad_config_and_unavailable_modality_raise():
    with pytest.raises(ValueError, match="modality"):
        BevEncoderConfig(modality="radar")
    with pytest.raises(ValueError, match="lidar_reduce"):
        BevEncoderConfig(lidar_reduce="median")
    with pytest.raises(ValueError, match="class_mapping"):
        BevEncoderConfig(class_mapping={"car": "tank"})
    with pytest.raises(ValueError, match="not available"):
        make("lidar")(**inputs(), modality="camera")
