"""Feature cache: round trip against direct encoding, interrupted runs, gather_window clamping and masking."""

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import json

import numpy as np
import pytest
import torch
from encoder_synthetic_data import build_dataset

from bev_connector.cli import main as cli_main
from bev_connector.encoder import BevEncoder, BevEncoderConfig
from bev_connector.encoder.cache import BevFeatureCache, cache_dir, encode_agent_frames
from bev_connector.encoder.inputs import encoder_inputs_from_rows, load_split_table
from bev_connector.encoder.window import FramesMeta, gather_window, gather_windows

SMALL = dict(camera_backbone_channels=[8, 8, 8], camera_channels=8, num_depth_bins=8, lidar_point_channels=8,
             lidar_channels=8, bev_channels=8, bev_backbone_layers=1, head_channels=8)  # fmt: skip


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return build_dataset(tmp_path_factory.mktemp("data"), num_episodes=2, num_frames=4, num_agents=3)


@pytest.fixture(scope="module")
def encoder_dir(tmp_path_factory):
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("encoder") / "enc"
    BevEncoder(BevEncoderConfig(**SMALL)).save_pretrained(path)
    return path


@pytest.fixture(scope="module")
def cache(dataset, encoder_dir):
    assert (
        cli_main(
            ["encode", str(dataset), "--encoder", str(encoder_dir), "--name", "test", "--batch-size", "5"]
        )
        == 0
    )
    return BevFeatureCache.open(dataset, "test")


def test_cache_round_trip_equals_direct_encoding(dataset, encoder_dir, cache):
    agent_frames = load_split_table(dataset, "agent_frames")
    assert len(cache) == len(agent_frames) == 24 and cache.feature_shape == (8, 64, 64)
    assert cache.features.dtype == np.float16
    encoder = BevEncoder.from_pretrained(encoder_dir).eval()
    rows = agent_frames[3:9]  # a batch that straddles the cache's batches of 5
    with torch.no_grad():
        direct = encoder(**encoder_inputs_from_rows(rows, "camera+lidar")).bev_features.numpy()
    cached = cache.get(rows["key"]).astype(np.float32)
    np.testing.assert_allclose(cached, direct, rtol=2e-3, atol=2e-3)
    assert np.abs(direct).max() > 0.1  # the comparison is not between two zero maps
    assert json.loads((cache.path / "index.json").read_text())["1/2/0"] == agent_frames["key"].index("1/2/0")
    assert cache.config.bev_channels == 8


def test_interrupted_run_is_never_complete_and_resumes(dataset, encoder_dir, cache):
    agent_frames = load_split_table(dataset, "agent_frames")
    encoder = BevEncoder.from_pretrained(encoder_dir).eval()
    calls = {"n": 0}
    forward = encoder.forward

    def failing_forward(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 4:
            raise KeyboardInterrupt  # the user stops the run in its fourth batch
        return forward(*args, **kwargs)

    encoder.forward = failing_forward
    out = cache_dir(dataset, "resumed")
    with pytest.raises(KeyboardInterrupt):
        encode_agent_frames(agent_frames, encoder, out, batch_size=4, flush_every=1, progress=False)
    assert not out.exists()
    with pytest.raises(ValueError, match="unfinished"):
        BevFeatureCache(out)
    progress = json.loads((out.with_name("resumed.partial") / "progress.json").read_text())
    assert progress["rows_done"] == 12
    encoded = []

    def counting_forward(*args, **kwargs):
        encoded.append(kwargs["lidar_points"].shape[0])
        return forward(*args, **kwargs)

    encoder.forward = counting_forward
    encode_agent_frames(agent_frames, encoder, out, batch_size=4, flush_every=1, progress=False)
    assert encoded == [4, 4, 4]  # resumed at row 12 of 24
    resumed = BevFeatureCache(out)
    # Bit-exact against an uninterrupted run in the same batches: CPU kernels may round differently for another
    # batch size (the fixture's batches of 5 match to float16 rounding only on some CPUs).
    encoder.forward = forward
    uninterrupted = cache_dir(dataset, "uninterrupted")
    encode_agent_frames(agent_frames, encoder, uninterrupted, batch_size=4, flush_every=1, progress=False)
    np.testing.assert_array_equal(resumed.features, BevFeatureCache(uninterrupted).features)
    np.testing.assert_allclose(resumed.features, cache.features, rtol=1e-2, atol=1e-3)
    assert encode_agent_frames(agent_frames, encoder, out, progress=False) == out  # same fingerprint: kept
    with pytest.raises(FileExistsError, match="fingerprint"):  # another one is refused
        encode_agent_frames(agent_frames, encoder, out, modality="lidar", progress=False)


def test_gather_window_clamps_to_the_episode_and_masks(dataset, cache):
    meta = FramesMeta.from_agent_frames(load_split_table(dataset, "agent_frames"))
    np.testing.assert_array_equal(meta.pose, cache.frames_meta.pose)
    index = cache.index
    # frame 1, causal window of 3 -> frames 0, 0, 1 (the first frame repeats)
    window = gather_window(cache, meta, 1, 1, num_frames=3, temporal_window="causal", num_agents=5)
    assert window.bev.shape == (5, 3, 8, 64, 64) and window.bev.dtype == np.float16
    for agent in range(3):
        for slot, frame in enumerate((0, 0, 1)):
            np.testing.assert_array_equal(
                window.bev[agent, slot], cache.features[index[f"1/{frame}/{agent}"]]
            )
            np.testing.assert_array_equal(window.poses[agent, slot], meta.pose[index[f"1/{frame}/{agent}"]])
    # agents 3, 4 do not exist: zero and masked; shared flags at t: agent 2 at frame 1 is not shared
    assert not window.bev[3:].any() and not window.poses[3:].any()
    assert window.agent_mask.tolist() == [True, True, False, False, False]
    # symmetric window at the episode's last frame -> frames 2, 3, 3
    sym = gather_window(cache, meta, 0, 3, num_frames=3, temporal_window="symmetric", num_agents=2)
    for slot, frame in enumerate((2, 3, 3)):
        np.testing.assert_array_equal(sym.bev[1, slot], cache.features[index[f"0/{frame}/1"]])
    # the builder shares helper a at frame t unless (t + a) % 3 == 0: at t = 3, agent 1 is shared, at t = 2 not
    assert sym.agent_mask.tolist() == [True, True]
    assert gather_window(cache, meta, 0, 2, 1, "causal", 2).agent_mask.tolist() == [True, False]
    batch = gather_windows(cache, meta, [1, 0], [1, 3], 3, "causal", 5)
    assert batch.bev.shape == (2, 5, 3, 8, 64, 64) and batch.agent_mask.shape == (2, 5)
    with pytest.raises(ValueError, match="frame_index"):
        gather_window(cache, meta, 0, 4, 3, "causal", 3)
    with pytest.raises(ValueError, match="episode_id"):
        gather_window(cache, meta, 7, 0, 3, "causal", 3)
    with pytest.raises(ValueError, match="odd"):
        gather_window(cache, meta, 0, 0, 2, "symmetric", 3)


def test_encode_with_a_sensor_switched_off(dataset, encoder_dir, cache):
    argv = [
        "encode",
        str(dataset),
        "--encoder",
        str(encoder_dir),
        "--name",
        "lidar-only",
        "--modality",
        "lidar",
    ]
    assert cli_main(argv) == 0
    lidar_only = BevFeatureCache.open(dataset, "lidar-only")
    assert lidar_only.info["modality"] == "lidar" and lidar_only.config.modality == "camera+lidar"
    assert not np.allclose(lidar_only.features, cache.features, atol=1e-2)
    with pytest.raises(ValueError, match="unfinished"):
        BevFeatureCache(cache_dir(dataset, "lidar-only").with_name("lidar-only.partial"))
