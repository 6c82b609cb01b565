"""Model cards and Hub upload for trained connectors.

A connector checkpoint is a `save_pretrained` folder (connector weights + config naming the backbone) plus a
`README.md` model card rendered with `huggingface_hub.ModelCard` from the template shipped in the package,
`hub_cards/model_card.md`. The backbone's weights never go into it. Loading goes through
`BevInjectedModel.from_pretrained(path_or_hub_id, backbone)`, which treats a Hub id and a local folder alike.
"""

from __future__ import annotations

import fnmatch
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from huggingface_hub import EvalResult, HfApi, ModelCard, ModelCardData

from .atomic_write import atomic_write_text
from .backbones.loading import EMBEDDED_SMOLLM2, SMOLLM2_HUB_ID, TINY_PREFIX
from .configuration_bev_connector import BevConnectorConfig
from .hub_cards import MODEL_CARD_TEMPLATE, read_card_template
from .redaction import redact_text
from .tasks import TASK_NAMES

LIBRARY_NAME = "bev-connector"
DEFAULT_TAGS = ("bev-connector", "v2i", "v2x", "bird's-eye-view", "mmwave", "link-prediction", "multimodal")
# What a connector repository holds: weights, config(s), card. Nothing of the backbone, no trainer state.
CONNECTOR_FILE_PATTERNS = ("README.md", "config.json", "*.safetensors", "*.safetensors.index.json")
TRAINER_FILES = ("trainer_state.json", "training_args.bin", "optimizer.pt", "scheduler.pt", "rng_state.pth")


def base_model_hub_id(backbone_name_or_path: str | None) -> str | None:
    """The Hub id a backbone name stands for, or `None` for tiny random and purely local backbones."""
    if not backbone_name_or_path or backbone_name_or_path.startswith(TINY_PREFIX):
        return None
    if backbone_name_or_path == EMBEDDED_SMOLLM2:
        return SMOLLM2_HUB_ID
    if os.path.exists(backbone_name_or_path) or backbone_name_or_path.count("/") != 1:
        return None
    return backbone_name_or_path


def _metrics_table(metrics: Mapping[str, Mapping[str, float]]) -> str:
    """`{split: {metric: value}}` -> a markdown table (one row per split and metric)."""
    rows = [
        f"| {split} | {name} | {value:.4f} |"
        for split, values in metrics.items()
        for name, value in values.items()
        if isinstance(value, int | float)
    ]
    if not rows:
        return "No evaluation was run for this checkpoint."
    return "\n".join(["| split | metric | value |", "|---|---|---|", *rows])


def _eval_results(
    metrics: Mapping[str, Mapping[str, float]], dataset_name: str, dataset_id: str | None
) -> list[EvalResult]:
    """Accuracy-like metrics as `EvalResult`s for the card's model-index."""
    results = []
    for split, values in metrics.items():
        for name, value in values.items():
            if not isinstance(value, int | float) or name.endswith(
                ("loss", "runtime", "per_second", "epoch")
            ):
                continue
            if (
                "accuracy" not in name
                and "f1" not in name
                and "precision" not in name
                and "recall" not in name
            ):
                continue
            metric_type = next(t for t in ("accuracy", "f1", "precision", "recall") if t in name)
            results.append(
                EvalResult(
                    task_type="text-generation",
                    dataset_type=dataset_id or "bev-connector-simulated",
                    dataset_name=dataset_name,
                    dataset_split=split,
                    metric_type=metric_type,
                    metric_name=name,
                    metric_value=float(value),
                )
            )
    return results


def render_model_card(
    config: BevConnectorConfig,
    *,
    model_name: str = "BEV-injection connector",
    repo_id_or_path: str = "path/to/connector",
    metrics: Mapping[str, Mapping[str, float]] | None = None,
    dataset_name: str = "bev-connector simulated V2I dataset",
    dataset_id: str | None = None,
    tasks: Sequence[str] = ("los", "availability", "blockage"),
    num_parameters: int | None = None,
    training_summary: str = "",
    train_command: str = "python recipes/train.py --config recipes/configs/smollm2.yaml",
    tags: Sequence[str] = (),
    license: str = "apache-2.0",
) -> ModelCard:
    """Render the connector's model card from the packaged template `hub_cards/model_card.md`.

    Args:
        config: the trained connector's config; `config.backbone_name_or_path` names the base model.
        model_name: title of the card and `model_name` of its model-index.
        repo_id_or_path: where the connector will live, shown in the loading example.
        metrics: final evaluation, `{split: {metric_name: value}}` (e.g. `{"validation": {"loss": 0.41}}`).
        dataset_name: human-readable name of the training data.
        dataset_id: the dataset's Hub id if it was pushed (goes into the card's `datasets` metadata).
        tasks: task names trained on (`los`, `availability`, `blockage`).
        num_parameters: trainable parameters of the connector.
        training_summary: a paragraph on how it was trained (optimizer, schedule, steps).
        train_command: the command that reproduces the training.
        tags: extra Hub tags.
        license: the card's license identifier.
    """
    metrics = dict(metrics or {})
    backbone = config.backbone_name_or_path
    base_model = base_model_hub_id(backbone)
    card_data = ModelCardData(
        base_model=base_model,
        library_name=LIBRARY_NAME,
        license=license,
        tags=list(dict.fromkeys([*DEFAULT_TAGS, *tags])),
        datasets=[dataset_id] if dataset_id else None,
        model_name=model_name,
        eval_results=_eval_results(metrics, dataset_name, dataset_id) or None,
        pipeline_tag="text-generation",
    )
    unknown_tasks = [task for task in tasks if task not in TASK_NAMES]
    if unknown_tasks:
        raise ValueError(f"render_model_card: tasks must be among {sorted(TASK_NAMES)}, got {unknown_tasks}")
    template_kwargs: dict[str, Any] = {
        "model_name": model_name,
        "base_model": base_model or backbone or "unknown backbone",
        "base_model_url": f"https://huggingface.co/{base_model}" if base_model else "#",
        "backbone_load_name": backbone or "<backbone>",
        "repo_id_or_path": repo_id_or_path,
        "num_helpers": config.max_agents - 1,
        "bev_resolution_m": f"{config.bev_resolution_m:g}",
        "num_injected_tokens": config.num_injected_tokens,
        "tasks": ", ".join(TASK_NAMES[task] for task in tasks),
        "dataset_description": dataset_name
        if not dataset_id
        else f"[{dataset_name}](https://huggingface.co/datasets/{dataset_id})",
        "num_parameters": f"{num_parameters:,}" if num_parameters is not None else "see config",
        "metrics_table": _metrics_table(metrics),
        "training_summary": training_summary or "See the training command below.",
        "train_command": train_command,
        "system_prompt_note": f"trained under the system message `{config.system_prompt}`."
        if getattr(config, "system_prompt", None)
        else "trained under the chat template's default system message (none was set).",
    }
    for field in (
        "bev_channels", "bev_height", "bev_width", "bev_range_m", "modality", "temporal_window", "num_frames",
        "llm_hidden_size", "use_temporal_fusion", "use_multi_agent_warp", "use_helpers", "use_qformer",
        "use_ego_cross_attention",
    ):  # fmt: skip
        template_kwargs[field] = getattr(config, field)
    return ModelCard.from_template(
        card_data, template_str=read_card_template(MODEL_CARD_TEMPLATE), **template_kwargs
    )


def write_model_card(folder: str | os.PathLike[str], config: BevConnectorConfig, **card_kwargs: Any) -> Path:
    """Render the card (see `render_model_card`) and write it to `folder/README.md`; returns its path."""
    card_kwargs.setdefault("repo_id_or_path", str(folder))
    card = render_model_card(config, **card_kwargs)
    path = Path(folder) / "README.md"
    # the card is pushed to the Hub: no token may reach it, whichever argument carried one; atomic, so a kill
    # never leaves a half card to be pushed
    atomic_write_text(path, redact_text(str(card)))
    return path


def connector_upload_files(folder: str | os.PathLike[str]) -> list[str]:
    """The files of `folder` (relative paths, sorted) that `push_connector_to_hub` uploads.

    Only the top level is uploaded (Trainer checkpoints live in `checkpoint-*/` sub-folders). Raises a
    `ValueError` when the folder lacks the connector's config, weights or card.
    """
    root = Path(folder)
    if not root.is_dir():
        raise ValueError(f"connector folder {str(root)!r} does not exist")
    names = sorted(p.name for p in root.iterdir() if p.is_file())
    selected = [n for n in names if any(fnmatch.fnmatch(n, pattern) for pattern in CONNECTOR_FILE_PATTERNS)]
    for required, pattern in (
        ("config.json", "config.json"),
        ("weights", "*.safetensors"),
        ("card", "README.md"),
    ):
        if not any(fnmatch.fnmatch(n, pattern) for n in selected):
            raise ValueError(
                f"connector folder {str(root)!r} has no {required} ({pattern}): is it a save_pretrained folder?"
            )
    return selected


def push_connector_to_hub(
    folder: str | os.PathLike[str],
    repo_id: str,
    *,
    private: bool | None = None,
    token: str | None = None,
    revision: str | None = None,
    commit_message: str = "Upload BEV-injection connector",
) -> Any:
    """Create `repo_id` (if needed) and upload the connector files of `folder` (see `connector_upload_files`).

    Returns the `huggingface_hub.CommitInfo` of the upload.
    """
    files = connector_upload_files(folder)
    api = HfApi(token=token)
    api.create_repo(repo_id, private=private, exist_ok=True, repo_type="model")
    return api.upload_folder(
        repo_id=repo_id,
        folder_path=str(folder),
        allow_patterns=files,
        commit_message=commit_message,
        revision=revision,
        repo_type="model",
    )
