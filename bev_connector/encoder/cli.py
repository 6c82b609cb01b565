"""`bev-connector encode DATASET_DIR --encoder ENCODER_DIR`: cache the frozen encoder's BEV features."""

from __future__ import annotations

import argparse

from .configuration_bev_encoder import ENCODER_MODALITIES


def configure(parser: argparse.ArgumentParser) -> None:
    """Arguments of the `encode` sub-command."""
    parser.add_argument(
        "dataset_dir", help="dataset folder written by `bev-connector simulate` (has agent_frames/)"
    )
    parser.add_argument("--encoder", required=True, help="folder of a saved BevEncoder (save_pretrained)")
    parser.add_argument(
        "--name", default=None, help="cache name under DATASET_DIR/bev_cache/ (default: the modality)"
    )
    parser.add_argument(
        "--modality",
        choices=ENCODER_MODALITIES,
        default=None,
        help="sensors fed to the encoder (default: the encoder's own); a subset switches the other branch off",
    )
    parser.add_argument(
        "--batch-size", type=int, default=16, help="agent frames per encoder call (default 16)"
    )
    parser.add_argument("--device", default="cpu", help="torch device (default cpu)")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing complete cache")


def run(args: argparse.Namespace) -> int:
    """Encode the dataset's agent frames; prints the cache folder."""
    from .cache import BevFeatureCache, encode_dataset

    if args.batch_size < 1:
        raise ValueError(f"--batch-size must be >= 1, got {args.batch_size}")
    path = encode_dataset(
        args.dataset_dir, args.encoder, args.name, modality=args.modality, batch_size=args.batch_size,
        device=args.device, overwrite=args.overwrite,
    )  # fmt: skip
    cache = BevFeatureCache(path)
    print(f"wrote {len(cache)} agent frames of {cache.feature_shape} float16 features to {path}")
    return 0
