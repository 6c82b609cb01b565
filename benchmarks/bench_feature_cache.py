"""Epoch time of the connector's input stream: cached BEV features against encoding on the fly.

Both paths produce the same batches (`bev [B, A, T, C, H, W]`, `poses`, `agent_mask`) for the same samples:

- cached: `gather_windows` on the float16 memmap (what the training dataset does);
- on the fly: decode the images and LiDAR of every agent frame the batch needs (each unique frame once per
  batch) and run the frozen encoder on them, then assemble the same tensors.

    OMP_NUM_THREADS=1 python benchmarks/bench_feature_cache.py DATASET_DIR --encoder ENCODER_DIR \\
        [--cache NAME] [--batch-size 16] [--fly-batches 3] [--cache-batches 50]

The cache is written first if it does not exist (its one-off cost is reported). Prints a JSON report.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse
import json
import platform
import time
from pathlib import Path

import datasets
import numpy as np
import torch

from bev_connector.encoder import BevFeatureCache, cache_dir, encode_dataset, load_frozen_encoder
from bev_connector.encoder.inputs import columns_for, encoder_inputs_from_rows, load_split_table
from bev_connector.encoder.window import BevWindow, gather_windows, window_rows


def sample_stream(dataset_dir: Path, split: str, meta) -> tuple[np.ndarray, np.ndarray]:
    """`(episode_id, frame_index)` of every sample of a split, in order (every frame once without samples/)."""
    if not (dataset_dir / "samples").exists():
        pairs = np.unique(np.stack([meta.episode_id, meta.frame_index], axis=1), axis=0)
        return pairs[:, 0], pairs[:, 1]
    # one split's folder: a DatasetDict with an empty split (no arrow file) does not load as a whole
    samples = datasets.load_from_disk(str(dataset_dir / "samples" / split))
    columns = samples.select_columns(["episode_id", "frame_index"]).with_format("numpy")[:]
    return columns["episode_id"].astype(np.int64), columns["frame_index"].astype(np.int64)


@torch.no_grad()
def batch_on_the_fly(
    table, encoder, meta, episode_ids, frame_indices, num_frames, window, num_agents, encoder_batch
) -> BevWindow:
    """The batch `gather_windows` returns, but encoded now from the dataset's sensors."""
    rows = np.stack(
        [
            window_rows(meta, e, t, num_frames, window, num_agents)
            for e, t in zip(episode_ids, frame_indices, strict=True)
        ]
    )  # [B, A, T]
    unique = np.unique(rows[rows >= 0])
    features = []
    for begin in range(0, len(unique), encoder_batch):
        decoded = table[unique[begin : begin + encoder_batch].tolist()]
        inputs = encoder_inputs_from_rows(decoded, encoder.config.modality)
        features.append(encoder(**inputs).bev_features.to(torch.float16).numpy())
    features = np.concatenate(features)
    position = np.searchsorted(unique, np.maximum(rows, 0))
    bev = np.where((rows >= 0)[..., None, None, None], features[position], np.float16(0))
    poses = np.where((rows >= 0)[..., None], meta.pose[np.maximum(rows, 0)], np.float32(0))
    current = rows[:, :, num_frames - 1 if window == "causal" else num_frames // 2]
    agent_mask = (current >= 0) & meta.shared[np.maximum(current, 0)]
    agent_mask[:, 0] = current[:, 0] >= 0
    return BevWindow(bev, poses, agent_mask)


def to_torch(window: BevWindow) -> dict[str, torch.Tensor]:
    """What the collator hands the connector (float32 BEV)."""
    return {
        "bev": torch.from_numpy(window.bev).float(),
        "poses": torch.from_numpy(window.poses),
        "agent_mask": torch.from_numpy(window.agent_mask),
    }


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("dataset_dir", type=Path)
    parser.add_argument("--encoder", required=True, help="saved BevEncoder folder")
    parser.add_argument("--cache", default=None, help="cache name (default: the encoder's modality)")
    parser.add_argument("--split", default="train")
    parser.add_argument("--batch-size", type=int, default=16, help="samples per connector batch")
    parser.add_argument("--num-frames", type=int, default=3)
    parser.add_argument("--temporal-window", default="causal")
    parser.add_argument("--num-agents", type=int, default=6)
    parser.add_argument(
        "--encoder-batch", type=int, default=16, help="agent frames per encoder call (on the fly)"
    )
    parser.add_argument("--fly-batches", type=int, default=3, help="connector batches timed on the fly")
    parser.add_argument(
        "--cache-batches", type=int, default=50, help="connector batches timed from the cache"
    )
    parser.add_argument(
        "--in-order",
        action="store_true",
        help="samples in dataset order (default: shuffled, as the Trainer does)",
    )
    parser.add_argument("--out", type=Path, default=None, help="also write the JSON report here")
    args = parser.parse_args()

    encoder = load_frozen_encoder(args.encoder)
    name = args.cache or encoder.config.modality
    report: dict = {"threads": torch.get_num_threads(), "cpu": platform.processor() or platform.machine()}
    if not cache_dir(args.dataset_dir, name).exists():
        start = time.perf_counter()
        encode_dataset(args.dataset_dir, args.encoder, name, batch_size=args.encoder_batch)
        report["cache_write_s"] = round(time.perf_counter() - start, 2)
    cache = BevFeatureCache.open(args.dataset_dir, name)
    meta = cache.frames_meta
    episode_ids, frame_indices = sample_stream(args.dataset_dir, args.split, meta)
    if not args.in_order:  # the Trainer's random sampler: neighbours in a batch rarely share frames
        order = np.random.default_rng(0).permutation(len(episode_ids))
        episode_ids, frame_indices = episode_ids[order], frame_indices[order]
    n_batches = int(np.ceil(len(episode_ids) / args.batch_size))
    batches = [slice(b * args.batch_size, (b + 1) * args.batch_size) for b in range(n_batches)]
    common = (args.num_frames, args.temporal_window, args.num_agents)
    report.update(samples=len(episode_ids), shuffled=not args.in_order, batches_per_epoch=n_batches, batch_size=args.batch_size,
                  window=dict(zip(("num_frames", "temporal_window", "num_agents"), common, strict=True)),
                  agent_frames=len(cache), feature_shape=list(cache.feature_shape))  # fmt: skip

    # cached stream (cycling over the epoch's batches when it has fewer than --cache-batches)
    timed = [batches[k % n_batches] for k in range(args.cache_batches)]
    gather_s = convert_s = 0.0
    for part in timed:
        start = time.perf_counter()
        window = gather_windows(cache, meta, episode_ids[part], frame_indices[part], *common)
        middle = time.perf_counter()
        to_torch(window)
        gather_s += middle - start
        convert_s += time.perf_counter() - middle
    cached_per_batch = (gather_s + convert_s) / len(timed)
    report.update(cached_gather_s_per_batch=round(gather_s / len(timed), 4),
                  cached_float32_s_per_batch=round(convert_s / len(timed), 4))  # fmt: skip

    # the same batches, encoded on the fly
    table = load_split_table(args.dataset_dir, "agent_frames").select_columns(
        columns_for(encoder.config.modality)
    )
    table = table.with_format("numpy")
    timed = batches[: args.fly_batches]
    frames_encoded, max_error = 0, 0.0
    start = time.perf_counter()
    for part in timed:
        fly = batch_on_the_fly(
            table, encoder, meta, episode_ids[part], frame_indices[part], *common, args.encoder_batch
        )
        frames_encoded += int(
            np.unique(window_rows_of(meta, episode_ids[part], frame_indices[part], common)).size
        )
        to_torch(fly)
    fly_per_batch = (time.perf_counter() - start) / len(timed)
    # the two streams carry the same numbers (the check is outside the timing)
    for part in timed:
        cached = gather_windows(cache, meta, episode_ids[part], frame_indices[part], *common)
        fly = batch_on_the_fly(
            table, encoder, meta, episode_ids[part], frame_indices[part], *common, args.encoder_batch
        )
        max_error = max(
            max_error, float(np.abs(cached.bev.astype(np.float32) - fly.bev.astype(np.float32)).max())
        )
        assert np.array_equal(cached.agent_mask, fly.agent_mask) and np.array_equal(cached.poses, fly.poses)
        break
    report.update(
        cached_s_per_batch=round(cached_per_batch, 5),
        on_the_fly_s_per_batch=round(fly_per_batch, 3),
        on_the_fly_agent_frames_per_batch=round(frames_encoded / len(timed), 1),
        cached_epoch_s=round(cached_per_batch * n_batches, 2),
        on_the_fly_epoch_s=round(fly_per_batch * n_batches, 1),
        speedup=round(fly_per_batch / cached_per_batch, 1),
        max_abs_difference_first_batch=max_error,
    )
    print(json.dumps(report, indent=2))
    if args.out:
        args.out.write_text(json.dumps(report, indent=2))
    return 0


def window_rows_of(meta, episode_ids, frame_indices, common) -> np.ndarray:
    """Valid rows of the windows of a batch (for counting the frames encoded on the fly)."""
    rows = np.stack(
        [window_rows(meta, e, t, *common) for e, t in zip(episode_ids, frame_indices, strict=True)]
    )
    return rows[rows >= 0]


if __name__ == "__main__":
    raise SystemExit(main())
