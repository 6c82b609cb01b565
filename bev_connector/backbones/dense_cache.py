"""A dense safetensors copy of a GGUF backbone, written on the first load and read on every later one.

transformers reads a GGUF file three times per load (config, tokenizer, weights) and parses its vocabulary in
Python each time: about 28 s for the embedded SmolLM2-135M on 2 cores, against 0.5-1 s for the same model from a
safetensors folder (`benchmarks/bench_backbone_load.py`). The copy holds the de-quantised float32 weights, the
config and the tokenizer, so a load from it in any dtype gives the weights, buffers and logits of a load from the
GGUF file in that dtype (`tests/test_train_backbone_loading.py`).

Copies live under `$BEV_CONNECTOR_CACHE` (default `$XDG_CACHE_HOME/bev_connector`, else
`~/.cache/bev_connector`), one folder per GGUF file's SHA-256 and the transformers and gguf versions that
converted it, so a new wheel or a new converter writes a new copy. `BEV_CONNECTOR_CACHE=off` loads the GGUF file
every time. A copy is written to a temporary folder and renamed into place, so an interrupted write leaves no
folder that looks complete; a copy that no longer loads (a disk error, a hand edit) is removed with a warning and
written again on the next load.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.metadata
import os
import shutil
import tempfile
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

from safetensors import SafetensorError
from transformers import PreTrainedModel

CACHE_VARIABLE = "BEV_CONNECTOR_CACHE"
DISABLED = {"off", "0", "false", "no", "none"}
Loaded = TypeVar("Loaded")


def dense_copy_root() -> Path | None:
    """The folder that holds the dense copies, or `None` where `BEV_CONNECTOR_CACHE` turns them off."""
    chosen = os.environ.get(CACHE_VARIABLE)
    if chosen is not None:
        return None if chosen.strip().lower() in DISABLED or not chosen.strip() else Path(chosen).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "bev_connector"


def _version(package: str) -> str:
    try:
        return importlib.metadata.version(package)
    except importlib.metadata.PackageNotFoundError:
        return "none"


def copy_key(source: Path) -> str:
    """Hex key of a copy of `source`: its bytes and the versions of the code that converts it."""
    stat = source.stat()
    return _hashed_key(str(source.resolve()), stat.st_size, stat.st_mtime_ns)


@functools.lru_cache(maxsize=8)
def _hashed_key(path: str, size: int, mtime_ns: int) -> str:
    # Hashing the ~100 MB file costs about 0.1 s, a fifth of a load from the copy: once per process and file
    # version (size and modification time are part of the cache key, so a replaced file is hashed again).
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 22), b""):
            digest.update(block)
    digest.update(f"transformers={_version('transformers')};gguf={_version('gguf')}".encode())
    return digest.hexdigest()[:24]


def dense_copy(
    source: Path, name: str, convert: Callable[[], tuple[PreTrainedModel, Any]], root: Path | None = None
) -> Path | None:
    """The folder of `source`'s dense copy, written with `convert()` (the float32 model and its tokenizer) if absent.

    Args:
        source: the GGUF file the copy stands for (hashed into the folder's name).
        name: a folder name for the model (e.g. `"smollm2"`).
        convert: loads `source` into a dense float32 model and its tokenizer; called only when no copy exists.
        root: the copies' folder (default: `dense_copy_root()`).

    Returns:
        The copy's folder (`save_pretrained` of the model and the tokenizer), or `None` where copies are off or
        the folder cannot be written (with a warning): then load `source` itself.
    """
    root = dense_copy_root() if root is None else root
    if root is None:
        return None
    target = root / name / copy_key(source)
    if target.is_dir():
        return target
    partial = None
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        partial = Path(tempfile.mkdtemp(prefix=f"{target.name}.partial-", dir=target.parent))
        model, tokenizer = convert()
        model.save_pretrained(partial)
        tokenizer.save_pretrained(partial)
        try:
            partial.rename(target)
        except OSError:
            if not target.is_dir():  # not another process finishing the same copy first
                raise
    except OSError as error:
        warnings.warn(
            f"could not write the dense copy of backbone {name!r} under {root} ({error}); loading {source.name} "
            f"itself (set {CACHE_VARIABLE} to a writable folder, or to 'off')",
            stacklevel=2,
        )
        return None
    finally:
        if partial is not None and partial.exists():
            shutil.rmtree(partial, ignore_errors=True)
    return target


def load_dense_copy(copy: Path, name: str, load: Callable[[Path], Loaded]) -> Loaded | None:
    """`load(copy)`, or `None` with a warning where the copy does not load; that copy is then removed, so the next
    `dense_copy` call writes it again."""
    try:
        return load(copy)
    except (OSError, ValueError, SafetensorError) as error:
        warnings.warn(
            f"the dense copy of backbone {name!r} at {copy} does not load ({error}); removing it and loading the "
            "GGUF file instead (the next load writes a new copy)",
            stacklevel=2,
        )
        shutil.rmtree(copy, ignore_errors=True)
        return None
