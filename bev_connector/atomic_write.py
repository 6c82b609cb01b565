"""Write files so that a reader, or a run resumed after a kill, never sees half of one.

Every writer here writes a temporary file in the target's own folder (a rename is atomic only within one file
system), flushes it to disk, then `os.replace`s it over the target and syncs the folder. A kill at any point leaves
either the old file or the new one, and at worst a stray `.<name>.tmp-*` file that the next write ignores.
`read_json` is the matching reader: a damaged file raises a `ValueError` that names it.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

# mkstemp creates files readable by their owner only; a written file gets the usual umask-based mode instead
_UMASK = os.umask(0)
os.umask(_UMASK)


def fsync_dir(path: str | os.PathLike[str]) -> None:
    """Make a rename inside `path` durable (a no-op where folders cannot be opened, e.g. on Windows)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike[str], mode: str = "w", encoding: str | None = "utf-8") -> Iterator[IO]:
    """`open(path, mode)` whose content appears at `path` only when the block ends without an exception."""
    if mode not in ("w", "wb"):
        raise ValueError(f"atomic_open writes whole files: mode must be 'w' or 'wb', got {mode!r}")
    target = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.tmp-", dir=target.parent)
    try:
        os.chmod(tmp, 0o666 & ~_UMASK)
        text_options = {} if "b" in mode else {"encoding": encoding, "newline": ""}  # newlines as given
        with os.fdopen(fd, mode, **text_options) as handle:
            yield handle
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    fsync_dir(target.parent)


def atomic_write_text(path: str | os.PathLike[str], text: str, encoding: str = "utf-8") -> Path:
    """Write `text` to `path` atomically; returns the path."""
    with atomic_open(path, "w", encoding=encoding) as handle:
        handle.write(text)
    return Path(path)


def atomic_write_json(path: str | os.PathLike[str], content: Any, **dump_kwargs: Any) -> Path:
    """`json.dump(content)` to `path` atomically (`dump_kwargs` go to `json.dumps`, e.g. `indent=2`)."""
    return atomic_write_text(path, json.dumps(content, **dump_kwargs))


def read_json(path: str | os.PathLike[str], what: str = "file") -> Any:
    """`json.load` of `path`; a truncated or damaged file raises a `ValueError` naming it.

    Args:
        path: the JSON file.
        what: what the file is, for the message (e.g. "the dataset's simulation record").
    """
    try:
        text = Path(path).read_text(encoding="utf-8")
    except UnicodeDecodeError as error:
        raise ValueError(f"{path} ({what}) is not UTF-8 text: {error}") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as error:
        raise ValueError(
            f"{path} ({what}) is not valid JSON ({error.msg} at line {error.lineno}, column {error.colno}): "
            "it is truncated or damaged; restore it or regenerate the folder"
        ) from None
