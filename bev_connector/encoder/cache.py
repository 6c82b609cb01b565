"""BEV feature cache: run the frozen encoder once over `agent_frames`, read features by key afterwards.

Layout (docs/data_format.md), for a dataset folder `DIR` and a cache name `NAME`:

```
DIR/bev_cache/NAME/
  features.npy   float16 [N_agent_frames, C, H, W], rows in agent_frames order (np.lib.format, memory-mapped)
  index.json     {"<episode>/<frame>/<agent>": row}
  meta.npz       episode_id, frame_index, agent_index, pose (measured), shared of every row
  config.json    the encoder's BevEncoderConfig
  cache.json     what was encoded with what: rows, modality, encoder folder, dataset fingerprint, shape,
                 the encoder weights' digest and the cache's `fingerprint` (a digest of all of these)
```

The cache is written into `NAME.partial/` and renamed to `NAME/` only when complete, so a folder named `NAME`
is always whole. An interrupted run resumes from `NAME.partial/progress.json` when called again with the same
encoder and dataset. Encoding again into a complete cache of the same fingerprint does nothing; one of another
fingerprint is refused; `overwrite` encodes again in either case.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import zipfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from ..atomic_write import atomic_write_json, atomic_write_text, read_json
from .configuration_bev_encoder import BevEncoderConfig
from .inputs import columns_for, encoder_inputs_from_rows, load_split_table
from .modeling_bev_encoder import BevEncoder, load_frozen_encoder
from .window import FramesMeta

CACHE_FORMAT_VERSION = 1


# cache.json fields that say what was encoded; the cache's fingerprint is a digest of these
IDENTITY_FIELDS = (
    "format_version", "rows", "dataset_fingerprint", "encoder_config", "encoder_weights_sha256", "modality", "shape",
)  # fmt: skip


def cache_fingerprint(info: dict) -> str:
    """16 hex digits identifying what a cache holds: a digest of its `IDENTITY_FIELDS` (absent ones count as None)."""
    identity = {key: info.get(key) for key in IDENTITY_FIELDS}
    text = json.dumps(identity, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def weights_digest(module: torch.nn.Module) -> str:
    """SHA-256 of a module's tensors (names, dtypes, shapes, bytes): two encoders of one config differ here."""
    digest = hashlib.sha256()
    for name, tensor in sorted(module.state_dict().items()):
        data = tensor.detach().cpu().contiguous().reshape(-1)  # 1-D: 0-d tensors cannot be viewed as bytes
        digest.update(f"{name}:{data.dtype}:{tuple(data.shape)}".encode())
        digest.update(data.view(torch.uint8).numpy().tobytes() if data.numel() else b"")
    return digest.hexdigest()


def read_cache_info(path: str | Path) -> dict:
    """A cache folder's `cache.json`; a damaged one raises a `ValueError` naming it."""
    info = read_json(Path(path) / "cache.json", "the feature cache's record")
    if not isinstance(info, dict):
        raise ValueError(f"{Path(path) / 'cache.json'} must hold a JSON object, got {type(info).__name__}")
    return info


def cache_dir(dataset_dir: str | Path, name: str) -> Path:
    """`DIR/bev_cache/NAME`."""
    if not name or "/" in name or name.startswith(".") or name.endswith(".partial"):
        raise ValueError(
            f"cache name must be a plain folder name (no '/', not ending in .partial), got {name!r}"
        )
    return Path(dataset_dir) / "bev_cache" / name


@torch.no_grad()
def encode_agent_frames(
    agent_frames, encoder: BevEncoder, out_dir: str | Path, *, modality: str | None = None, batch_size: int = 16,
    encoder_source: str = "", overwrite: bool = False, progress: bool = True, flush_every: int = 8,
) -> Path:  # fmt: skip
    """Encode every row of `agent_frames` and write a complete cache folder at `out_dir`.

    Args:
        agent_frames: the `agent_frames` table (`datasets.Dataset`).
        encoder: a frozen `BevEncoder` (put in eval mode here).
        out_dir: the final cache folder (`DIR/bev_cache/NAME`).
        modality: sensors fed to the encoder; defaults to the encoder's. A subset of the encoder's modality
            (e.g. `"lidar"` for a camera+lidar encoder) runs it with the other branch switched off.
        batch_size: agent frames per encoder call.
        encoder_source: where the encoder came from, recorded in `cache.json`.
        overwrite: encode again over an existing complete cache (without it, a cache of the same fingerprint is
            kept as it is, and one of another fingerprint is refused).
        flush_every: batches between flushes of the memmap and of the resume point.

    Returns:
        `out_dir`.

    Raises:
        FileExistsError: `out_dir` holds a complete cache of another fingerprint (another encoder, modality or
            dataset) and `overwrite` is False; the message names the folder and both fingerprints.
    """
    out_dir = Path(out_dir)
    modality = modality or encoder.config.modality
    encoder.eval()
    partial = out_dir.with_name(out_dir.name + ".partial")
    config = encoder.config
    shape = (len(agent_frames), config.bev_channels, config.bev_height, config.bev_width)
    identity = {
        "format_version": CACHE_FORMAT_VERSION,
        "rows": len(agent_frames),
        "dataset_fingerprint": getattr(agent_frames, "_fingerprint", None),
        "encoder_config": config.to_diff_dict(),
        "encoder_weights_sha256": weights_digest(encoder),
        "modality": modality,
        "shape": list(shape),
    }
    fingerprint = cache_fingerprint(json.loads(json.dumps(identity)))
    if out_dir.exists():
        existing = None
        if (out_dir / "cache.json").is_file():
            try:
                existing = cache_fingerprint(read_cache_info(out_dir))
            except ValueError:
                if not overwrite:  # a damaged record: say so, unless it is to be replaced anyway
                    raise
        if existing == fingerprint and (out_dir / "features.npy").is_file() and not overwrite:
            return out_dir  # the same features are there already
        if not overwrite:
            found = f"a feature cache of fingerprint {existing}" if existing else "a folder that is no complete cache"
            raise FileExistsError(
                f"{out_dir} holds {found}, and this encoding has fingerprint {fingerprint} (another encoder, "
                "modality or dataset); use another --name, or --overwrite (overwrite=True) to replace it"
            )
    features, start = _open_partial(partial, identity, shape)
    columns = columns_for(modality)
    table = agent_frames.select_columns(columns).with_format("numpy")  # ~10x faster than Python lists
    device = next(encoder.parameters()).device
    bar = tqdm(
        total=len(agent_frames),
        initial=start,
        desc=f"encode {out_dir.name}",
        disable=not progress,
        unit="frame",
    )
    for batch_number, begin in enumerate(range(start, len(agent_frames), batch_size)):
        end = min(begin + batch_size, len(agent_frames))
        inputs = {k: v.to(device) for k, v in encoder_inputs_from_rows(table[begin:end], modality).items()}
        out = encoder(**inputs, modality=modality).bev_features
        features[begin:end] = out.to(torch.float16).cpu().numpy()
        bar.update(end - begin)
        if (batch_number + 1) % flush_every == 0:
            _save_progress(partial, features, end)
    bar.close()
    features.flush()
    del features
    keys = agent_frames.select_columns(["key"])["key"]
    atomic_write_text(partial / "index.json", json.dumps({str(k): i for i, k in enumerate(keys)}))
    np.savez(partial / "meta.npz", **FramesMeta.from_agent_frames(agent_frames).as_columns())
    config.to_json_file(str(partial / "config.json"))
    record = {**identity, "fingerprint": fingerprint, "encoder": encoder_source, "dtype": "float16"}
    atomic_write_json(partial / "cache.json", record, indent=2)
    (partial / "progress.json").unlink(missing_ok=True)
    if out_dir.exists():  # overwrite: swap in the new cache, then drop the old one
        old = out_dir.with_name(out_dir.name + ".old")
        shutil.rmtree(old, ignore_errors=True)
        os.replace(out_dir, old)
        os.replace(partial, out_dir)
        shutil.rmtree(old)
    else:
        os.replace(partial, out_dir)
    return out_dir


def _open_partial(partial: Path, identity: dict, shape: tuple[int, ...]) -> tuple[np.memmap, int]:
    """The partial features memmap and the first row still to encode (0 unless a matching run was interrupted)."""
    progress_file = partial / "progress.json"
    if progress_file.exists():
        try:
            progress = read_json(progress_file, "the unfinished cache's resume point")
        except ValueError:
            progress = {}  # a damaged resume point: start the partial cache again
        if (
            isinstance(progress, dict)
            and progress.get("identity") == json.loads(json.dumps(identity))
            and (partial / "features.npy").exists()
        ):
            return np.lib.format.open_memmap(partial / "features.npy", mode="r+"), int(progress["rows_done"])
    shutil.rmtree(partial, ignore_errors=True)
    partial.mkdir(parents=True)
    features = np.lib.format.open_memmap(partial / "features.npy", mode="w+", dtype=np.float16, shape=shape)
    atomic_write_json(progress_file, {"identity": identity, "rows_done": 0})
    return features, 0


def _save_progress(partial: Path, features: np.memmap, rows_done: int) -> None:
    features.flush()
    progress_file = partial / "progress.json"
    progress = read_json(progress_file, "the unfinished cache's resume point")
    progress["rows_done"] = rows_done
    atomic_write_json(progress_file, progress)


def encode_dataset(
    dataset_dir: str | Path, encoder_dir: str | Path, name: str | None = None, *, modality: str | None = None,
    batch_size: int = 16, device: str = "cpu", overwrite: bool = False, progress: bool = True,
) -> Path:  # fmt: skip
    """Load a frozen encoder and cache its features for a simulated dataset folder.

    The cache name defaults to the modality (`"camera+lidar"`, `"camera"`, `"lidar"`). Returns the cache folder.
    """
    encoder = load_frozen_encoder(str(encoder_dir), device)
    modality = modality or encoder.config.modality
    out_dir = cache_dir(dataset_dir, name or modality)
    return encode_agent_frames(
        load_split_table(dataset_dir, "agent_frames"), encoder, out_dir, modality=modality, batch_size=batch_size,
        encoder_source=str(encoder_dir), overwrite=overwrite, progress=progress,
    )  # fmt: skip


class BevFeatureCache:
    """Read-only access to a complete cache folder.

    Args:
        path: `DIR/bev_cache/NAME`.

    Attributes:
        features: `[N, C, H, W]` float16 memmap, rows in agent_frames order.
        index: key `"<episode>/<frame>/<agent>"` -> row.
        config: the encoder's `BevEncoderConfig`.
        frames_meta: `FramesMeta` (poses, shared flags, row tables) of the cached rows.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        if self.path.name.endswith(".partial"):
            raise ValueError(
                f"{self.path} is an unfinished cache: run the encode command again to complete it"
            )
        if not (self.path / "cache.json").is_file() or not (self.path / "features.npy").is_file():
            partial = self.path.with_name(self.path.name + ".partial")
            hint = (
                f" ({partial} is an unfinished one: run the encode command again)" if partial.exists() else ""
            )
            raise ValueError(f"{self.path} is not a complete BEV feature cache{hint}")
        self.info = read_cache_info(self.path)
        self.index: dict[str, int] = read_json(self.path / "index.json", "the feature cache's row index")
        self.config = BevEncoderConfig.from_json_file(str(self.path / "config.json"))
        try:
            self.features = np.load(self.path / "features.npy", mmap_mode="r")
            with np.load(self.path / "meta.npz") as meta:
                self.frames_meta = FramesMeta.from_columns({k: meta[k] for k in meta.files})
        except (ValueError, OSError, zipfile.BadZipFile, EOFError) as error:
            raise ValueError(
                f"the feature cache {self.path} is damaged ({type(error).__name__}: {error}): encode it again "
                "with --overwrite"
            ) from None

    @classmethod
    def open(cls, dataset_dir: str | Path, name: str) -> BevFeatureCache:
        """The cache `NAME` of a dataset folder."""
        return cls(cache_dir(dataset_dir, name))

    def __len__(self) -> int:
        return self.features.shape[0]

    @property
    def feature_shape(self) -> tuple[int, int, int]:
        """`(C, H, W)`."""
        return tuple(self.features.shape[1:])

    def rows(self, keys: Sequence[str]) -> np.ndarray:
        """Row of each key `"<episode>/<frame>/<agent>"`: `[K]` int64."""
        try:
            return np.fromiter((self.index[k] for k in keys), dtype=np.int64, count=len(keys))
        except KeyError as error:
            raise KeyError(f"agent frame {error.args[0]!r} is not in the cache {self.path}") from None

    def get(self, keys: Sequence[str]) -> np.ndarray:
        """Features of agent frames by key: `[K, C, H, W]` float16."""
        return np.asarray(self.features[self.rows(keys)])
