"""Never replace a finished artefact unasked: the recipes' fingerprints and their output-folder guard.

A recipe's *fingerprint* is a digest of every parsed argument that can change what it produces. Left out are the
arguments that only say where things go or how progress is shown (`output_dir`, logging, progress bars,
dataloader workers, Hub upload settings, `resume_from_checkpoint`, checkpoint rotation). A recipe records its
fingerprint in its results file when it finishes; that file is what marks an output folder *finished*:

- `recipes/train.py`: `OUTPUT_DIR/all_results.json` (the trained connector beside it);
- `recipes/pretrain_encoder.py`: `OUTPUT_DIR/bev_iou.json` (the frozen encoder beside it).

Run again into a finished folder, a recipe does nothing when the fingerprints match, and refuses (naming the folder
and both fingerprints) when they differ; `--overwrite` runs it again in either case. A finished folder written before
fingerprints were recorded counts as another config.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from .atomic_write import read_json

# TrainingArguments fields that do not change the trained weights (prefixes end with "_")
_NOT_FINGERPRINTED = (
    "output_dir", "logging_dir", "resume_from_checkpoint", "overwrite_output_dir", "push_to_hub", "hub_",
    "logging_", "log_", "disable_tqdm", "report_to", "run_name", "project", "trackio_", "dataloader_",
    "save_total_limit", "save_safetensors", "save_on_each_node", "local_rank", "print_", "debug",
)  # fmt: skip


def _fingerprinted(name: str) -> bool:
    return not name.startswith("_") and not any(
        name.startswith(entry) if entry.endswith("_") else name == entry for entry in _NOT_FINGERPRINTED
    )


def _fields(arguments: Any) -> dict[str, Any]:
    if hasattr(arguments, "to_dict"):  # TrainingArguments: its own JSON-ready view (tokens already masked)
        values = arguments.to_dict()
    elif dataclasses.is_dataclass(arguments):
        values = {f.name: getattr(arguments, f.name) for f in dataclasses.fields(arguments)}
    else:
        values = dict(vars(arguments))
    return {k: v for k, v in values.items() if _fingerprinted(k)}


def run_fingerprint(arguments: Sequence[Any]) -> str:
    """16 hex digits of a digest of the parsed argument objects (dataclasses or `TrainingArguments`)."""
    content = [_fields(a) for a in arguments]
    text = json.dumps(content, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def finished_record(output_dir: str | Path, results_file: str) -> dict[str, Any] | None:
    """The results file of a finished run in `output_dir` (None when the folder holds none)."""
    path = Path(output_dir) / results_file
    if not path.is_file():
        return None
    record = read_json(path, "the recipe's results")
    return record if isinstance(record, dict) else {}


def check_output_dir(
    output_dir: str | Path, results_file: str, fingerprint: str, overwrite: bool, what: str
) -> dict[str, Any] | None:
    """Refuse a folder that holds a finished `what` of another fingerprint, unless `overwrite`.

    Returns:
        The recorded results when the folder holds a finished run of this very fingerprint and not `overwrite`
        (nothing to do), else None (go ahead).

    Raises:
        FileExistsError: a finished run of another (or an unrecorded) fingerprint, and not `overwrite`.
    """
    record = finished_record(output_dir, results_file)
    if record is None:
        return None
    if overwrite:
        return None
    recorded = record.get("fingerprint")
    if recorded == fingerprint:
        return record
    found = f"fingerprint {recorded}" if recorded else "no recorded fingerprint"
    raise FileExistsError(
        f"{output_dir} holds a finished {what} of another configuration ({found}, this one {fingerprint}; "
        f"see its {results_file}); use another --output_dir, or --overwrite to replace it"
    )


def pop_flag(argv: list[str], flag: str, keep_if_valued: bool = False) -> bool:
    """Remove every `flag` from `argv` (in place); True if there was one.

    With `keep_if_valued`, a `flag` followed by a value (a token not starting with `-`) is left alone: it belongs
    to a recipe field of the same name (e.g. `TrainingArguments.debug`).
    """
    found = False
    index = 0
    while index < len(argv):
        is_flag = argv[index] == flag
        followed_by_value = index + 1 < len(argv) and not argv[index + 1].startswith("-")
        if is_flag and not (keep_if_valued and followed_by_value):
            del argv[index]
            found = True
        else:
            index += 1
    return found
