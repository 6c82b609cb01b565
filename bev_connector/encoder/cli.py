"""`bev-connector encode DATASET_DIR --encoder ENCODER_DIR`: cache the frozen encoder's BEV features."""

from __future__ import annotations

import argparse
from pathlib import Path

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
    parser.add_argument(
        "--overwrite",
        action="store_true",
        help="encode again over a complete cache (without it, one of the same encoder, modality and dataset is "
        "kept as it is, and any other is refused)",
    )


def run(args: argparse.Namespace) -> int:
    """Encode the dataset's agent frames; prints the cache folder."""
    from .cache import BevFeatureCache, encode_dataset

    if args.batch_size < 1:
        raise ValueError(f"--batch-size must be >= 1, got {args.batch_size}")
    if not Path(args.dataset_dir).is_dir():
        raise FileNotFoundError(f"dataset folder {args.dataset_dir} does not exist")
    if not Path(args.encoder).is_dir():
        raise FileNotFoundError(f"--encoder {args.encoder}: no such folder (a saved BevEncoder)")
    from .configuration_bev_encoder import BevEncoderConfig

    # encode_dataset's default name, to tell a cache that was already complete from a new one
    name = args.name or args.modality or BevEncoderConfig.from_pretrained(args.encoder).modality
    before = _record_identity(Path(args.dataset_dir), name)
    path = encode_dataset(
        args.dataset_dir, args.encoder, args.name, modality=args.modality, batch_size=args.batch_size,
        device=args.device, overwrite=args.overwrite,
    )  # fmt: skip
    cache = BevFeatureCache(path)
    unchanged = before is not None and before == _record_identity(Path(args.dataset_dir), path.name)
    verb = "already complete:" if unchanged else "wrote"
    print(f"{verb} {len(cache)} agent frames of {cache.feature_shape} float16 features in {path}")
    return 0


def _record_identity(dataset_dir: Path, name: str) -> tuple[int, int] | None:
    """(inode, mtime) of a cache's cache.json: unchanged after encoding when the cache was already complete."""
    try:
        stat = (dataset_dir / "bev_cache" / name / "cache.json").stat()
    except OSError:
        return None
    return stat.st_ino, stat.st_mtime_ns
