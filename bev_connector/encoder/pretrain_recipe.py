"""`recipes/pretrain_encoder.py`: pre-train the BEV encoder with the `Trainer`, report BEV IoU, freeze, save.

    python recipes/pretrain_encoder.py --config recipes/configs/encoder_small.yaml --dataset_dir data/small

Every field of the YAML file can be overridden by a flag of the same name. The output folder is a
`save_pretrained` folder of the frozen [`BevEncoder`] (load it with `AutoModel` or `bev-connector encode
--encoder`), with `bev_iou.json` (IoU per class, per split and weather, and the run's fingerprint) beside it.

`bev_iou.json` marks the folder finished: run again with the same arguments, the recipe does nothing; with
others it refuses, naming both fingerprints, unless `--overwrite` (see `bev_connector.output_guard`). A user
error prints `pretrain_encoder.py: error: MESSAGE` and exits 2; `--debug` (or `BEV_CONNECTOR_DEBUG=1`) shows
its traceback.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml
from transformers import HfArgumentParser, Trainer, TrainingArguments, set_seed

from ..atomic_write import atomic_write_json
from ..malloc_tuning import keep_freed_memory
from ..output_guard import check_output_dir, pop_flag, run_fingerprint
from ..recipe_configs import resolve_recipe_config
from .configuration_bev_encoder import BevEncoderConfig
from .modeling_bev_encoder import BevEncoderForSemanticMap
from .pretraining import (
    SemanticMapCollator,
    SemanticMapDataset,
    class_frequencies,
    evaluate_bev_iou,
    save_frozen_encoder,
)

ENCODER_FIELDS = (
    "modality", "bev_channels", "camera_backbone_channels", "camera_channels", "num_depth_bins", "depth_min_m",
    "depth_max_m", "lidar_point_channels", "lidar_reduce", "lidar_channels", "lidar_num_convs",
    "bev_backbone_layers", "head_channels", "bev_range_m", "bev_height", "bev_width", "class_weights",
)  # fmt: skip

# the recipe's own training defaults (any YAML field or flag overrides them)
RECIPE_DEFAULTS: dict[str, Any] = {
    "learning_rate": 2e-3, "weight_decay": 1e-4, "lr_scheduler_type": "cosine", "warmup_steps": 0.05,
    "per_device_train_batch_size": 16, "num_train_epochs": 3, "logging_steps": 10, "save_strategy": "no",
    "eval_strategy": "no", "report_to": "none", "remove_unused_columns": False, "dataloader_num_workers": 0,
    "use_cpu": True, "seed": 0,
}  # fmt: skip


@dataclass
class EncoderPretrainingArguments:
    """What to pre-train on and the encoder's architecture (unset fields keep `BevEncoderConfig`'s defaults)."""

    dataset_dir: str = field(
        default=None, metadata={"help": "dataset folder written by `bev-connector simulate`"}
    )
    train_splits: list[str] = field(
        default_factory=lambda: ["train"], metadata={"help": "episode splits to train on"}
    )
    eval_splits: list[str] = field(
        default_factory=lambda: ["validation", "test"], metadata={"help": "splits whose BEV IoU is reported"}
    )
    frame_stride: int = field(
        default=1, metadata={"help": "train on every k-th frame (10 Hz frames are redundant)"}
    )
    eval_frame_stride: int = field(default=1, metadata={"help": "evaluate on every k-th frame"})
    eval_batch_size: int = field(default=16, metadata={"help": "agent frames per call during IoU evaluation"})
    modality: str = field(default="camera+lidar", metadata={"help": "camera+lidar, camera or lidar"})
    bev_channels: int | None = field(
        default=None, metadata={"help": "output channels C (connector's bev_channels)"}
    )
    camera_backbone_channels: list[int] | None = field(
        default=None, metadata={"help": "image CNN stage widths"}
    )
    camera_channels: int | None = field(default=None, metadata={"help": "camera BEV channels"})
    num_depth_bins: int | None = field(default=None, metadata={"help": "depth bins D"})
    depth_min_m: float | None = field(default=None, metadata={"help": "nearest depth bin (m)"})
    depth_max_m: float | None = field(default=None, metadata={"help": "farthest depth bin (m)"})
    lidar_point_channels: int | None = field(default=None, metadata={"help": "per-point MLP width"})
    lidar_reduce: str | None = field(default=None, metadata={"help": "pillar pooling: max or mean"})
    lidar_channels: int | None = field(default=None, metadata={"help": "LiDAR BEV channels"})
    lidar_num_convs: int | None = field(
        default=None, metadata={"help": "convolutions after the pillar scatter"}
    )
    bev_backbone_layers: int | None = field(
        default=None, metadata={"help": "residual blocks after the fuser"}
    )
    head_channels: int | None = field(
        default=None, metadata={"help": "hidden channels of the pre-training head"}
    )
    bev_range_m: float | None = field(default=None, metadata={"help": "half extent of the grid (m)"})
    bev_height: int | None = field(default=None, metadata={"help": "grid rows H"})
    bev_width: int | None = field(default=None, metadata={"help": "grid columns W"})
    class_weights: list[float] | None = field(
        default=None, metadata={"help": "cross-entropy weight per class"}
    )

    def encoder_config(self) -> BevEncoderConfig:
        """The `BevEncoderConfig` these arguments describe."""
        return BevEncoderConfig(
            **{k: getattr(self, k) for k in ENCODER_FIELDS if getattr(self, k) is not None}
        )


def parse_pretraining_args(
    argv: Sequence[str] | None = None,
) -> tuple[EncoderPretrainingArguments, TrainingArguments]:
    """`--config FILE` (flat YAML of field: value) plus flags overriding any field."""
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--config", default=None)
    known, remaining = pre.parse_known_args(argv)
    values = dict(RECIPE_DEFAULTS)
    if known.config is not None:
        path = resolve_recipe_config(known.config)  # a file, or the name of a packaged config
        content = yaml.safe_load(path.read_text()) or {}
        if not isinstance(content, dict):
            raise ValueError(f"--config {known.config!r} must hold a mapping of field: value")
        names = {
            f.name
            for cls in (EncoderPretrainingArguments, TrainingArguments)
            for f in dataclasses.fields(cls)
        }
        unknown = sorted(set(content) - names)
        if unknown:
            raise ValueError(f"unknown field(s) in --config {known.config}: {unknown}")
        values.update(content)
    parser = HfArgumentParser((EncoderPretrainingArguments, TrainingArguments))
    parser.add_argument("--config", default=None, help="YAML file of field: value (flags override it)")
    defaults = {}
    for action in parser._actions:
        if action.dest in values:
            value = values[action.dest]
            if isinstance(value, str) and callable(action.type):  # YAML reads 1e-4 as a string
                value = action.type(value)
            defaults[action.dest] = value
            action.required = False
    parser.set_defaults(**defaults)
    args, training_args = parser.parse_args_into_dataclasses(args=list(remaining), look_for_args_file=False)[
        :2
    ]
    if args.dataset_dir is None:
        raise ValueError("--dataset_dir is required (a `bev-connector simulate` output folder)")
    return args, training_args


RESULTS_FILE = "bev_iou.json"  # written last, after the encoder: marks the output folder finished


def run_pretraining(args: EncoderPretrainingArguments, training_args: TrainingArguments) -> dict[str, Any]:
    """Train the encoder + head, evaluate BEV IoU per class and weather, save the frozen encoder.

    Returns:
        `{"output_dir", "train_loss", "train_seconds", "train_items", "class_frequencies", "bev_iou":
        {split: {group: {class: IoU}}}, "fingerprint"}`; the same goes to `output_dir/bev_iou.json`.
    """
    if training_args.output_dir is None:
        raise ValueError("--output_dir is required (the folder the frozen encoder is saved to)")
    set_seed(training_args.seed)
    config = args.encoder_config()
    train_set = SemanticMapDataset(args.dataset_dir, config, args.train_splits, args.frame_stride)
    model = BevEncoderForSemanticMap(config)
    trainer = Trainer(
        model=model,
        args=training_args,
        train_dataset=train_set,
        data_collator=SemanticMapCollator(config.modality),
    )
    start = time.perf_counter()
    result = trainer.train()
    train_seconds = time.perf_counter() - start
    loss = float(result.training_loss)
    if not math.isfinite(loss):
        raise ValueError(f"encoder pre-training diverged: train loss {loss}")
    report: dict[str, Any] = {
        "train_loss": loss,
        "train_seconds": round(train_seconds, 1),
        "train_items": len(train_set),
        "train_steps": int(result.global_step),
        "class_frequencies": dict(
            zip(
                config.semantic_classes,
                class_frequencies(train_set, config.num_semantic_classes).round(4).tolist(),
                strict=True,
            )
        ),
        "bev_iou": {},
        "fingerprint": run_fingerprint((args, training_args)),
    }
    model = trainer.model.to("cpu") if training_args.use_cpu else trainer.model
    for split in args.eval_splits:
        try:
            dataset = SemanticMapDataset(args.dataset_dir, config, [split], args.eval_frame_stride)
        except ValueError:  # a preset without this split (e.g. no validation episode)
            continue
        report["bev_iou"][split] = evaluate_bev_iou(
            model, dataset, batch_size=args.eval_batch_size, progress=not training_args.disable_tqdm
        )
    save_frozen_encoder(model, training_args.output_dir)
    # written last and atomically: its presence marks the folder finished (bev_connector.output_guard)
    atomic_write_json(Path(training_args.output_dir) / RESULTS_FILE, report, indent=2)
    report["output_dir"] = str(training_args.output_dir)
    return report


def _pretrain(argv: list[str], overwrite: bool) -> int:
    args, training_args = parse_pretraining_args(argv)
    fingerprint = run_fingerprint((args, training_args))
    if training_args.output_dir is not None:
        done = check_output_dir(training_args.output_dir, RESULTS_FILE, fingerprint, overwrite, "encoder")
        if done is not None:
            print(f"already complete: {training_args.output_dir} (fingerprint {fingerprint})", file=sys.stderr)
            print(json.dumps({**done, "output_dir": str(training_args.output_dir)}, indent=2))
            return 0
        if overwrite:  # the old run's record goes first: a kill during the new run leaves no finished folder
            (Path(training_args.output_dir) / RESULTS_FILE).unlink(missing_ok=True)
    report = run_pretraining(args, training_args)
    print(json.dumps(report, indent=2))
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of `recipes/pretrain_encoder.py`: prints the report as JSON.

    Besides the recipe's fields it takes `--overwrite` (replace a finished encoder of another configuration) and
    `--debug` (the traceback of a user error).
    """
    from ..cli import debug_requested, run_reporting_errors

    keep_freed_memory()
    argv = list(sys.argv[1:] if argv is None else argv)
    overwrite = pop_flag(argv, "--overwrite")
    debug = pop_flag(argv, "--debug", keep_if_valued=True) or debug_requested()
    return run_reporting_errors(lambda: _pretrain(argv, overwrite), "pretrain_encoder.py", debug)
