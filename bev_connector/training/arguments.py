"""Arguments of the connector-training recipe: dataclasses for `HfArgumentParser`, YAML configs, CLI overrides.

Precedence, lowest first: the recipe's defaults (the paper's protocol, `RECIPE_DEFAULTS`), the YAML file given
with `--config`, then command-line flags. Every YAML key must be a field of one of the four dataclasses
(`ModelArguments`, `DataArguments`, `ConnectorArguments`, `ConnectorTrainingArguments`: the
`transformers.TrainingArguments` plus the loss option); an unknown key is a `ValueError` naming it.
"""

from __future__ import annotations

import argparse
import dataclasses
import difflib
import inspect
import typing
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml
from transformers import HfArgumentParser, TrainingArguments

from ..configuration_bev_connector import BevConnectorConfig
from ..recipe_configs import resolve_recipe_config
from .probe_training import PROBE_HEADS

# The paper's protocol (docs/design.md, "The paper's protocol"): AdamW, weight decay 0.05, cosine from 1e-4 with
# 5 % linear warm-up, batch 16, 15 epochs; evaluation on validation each epoch, best checkpoint by validation loss.
RECIPE_DEFAULTS: dict[str, Any] = {
    "optim": "adamw_torch",
    "learning_rate": 1e-4,
    "weight_decay": 0.05,
    "lr_scheduler_type": "cosine",
    "warmup_steps": 0.05,
    "per_device_train_batch_size": 16,
    "per_device_eval_batch_size": 16,
    "num_train_epochs": 15.0,
    "eval_strategy": "epoch",
    "save_strategy": "epoch",
    "load_best_model_at_end": True,
    "metric_for_best_model": "eval_loss",
    "greater_is_better": False,
    "save_total_limit": 2,
    "remove_unused_columns": False,
    "report_to": "none",
    "logging_steps": 10,
}
# Set by attach() from the backbone, never by a config.
CONNECTOR_FIELDS_FROM_BACKBONE = ("llm_hidden_size", "backbone_name_or_path")
# Set by the recipe from DataArguments (the prompt the data is built with), not a connector flag of its own.
CONNECTOR_FIELDS_FROM_DATA = ("system_prompt",)


@dataclass
class ModelArguments:
    """Which frozen backbone to load and which connector to start from."""

    backbone: str = field(
        default="smollm2",
        metadata={
            "help": "'smollm2' (embedded GGUF), 'tiny:<family>' (random tiny model), a Hub id or a folder."
        },
    )
    backbone_dtype: str = field(
        default="float32",
        metadata={
            "help": "float32, bfloat16, float16, bfloat16_if_native (bfloat16 where the CPU or GPU runs it in "
            "hardware, else float32) or auto."
        },
    )
    backbone_seed: int = field(default=0, metadata={"help": "Seed of a tiny backbone's random weights."})
    attn_implementation: str | None = field(default=None, metadata={"help": "e.g. sdpa or eager."})
    trust_remote_code: bool = field(default=False, metadata={"help": "Forwarded to from_pretrained."})
    connector_path: str | None = field(
        default=None,
        metadata={"help": "Start from a trained connector (folder or Hub id) instead of a new one."},
    )


@dataclass
class DataArguments:
    """Which simulated dataset, cached features and sample subset to train and evaluate on."""

    dataset_dir: str | None = field(
        default=None, metadata={"help": "Folder written by `bev-connector simulate`."}
    )
    cache_name: str | None = field(
        default=None,
        metadata={"help": "Name of the BEV feature cache under DIR/bev_cache/ (the only one if unset)."},
    )
    train_split: str = field(default="train", metadata={"help": "Split to train on."})
    eval_split: str = field(default="validation", metadata={"help": "Split evaluated during training."})
    test_split: str | None = field(
        default=None, metadata={"help": "Also evaluate this split at the end (e.g. test)."}
    )
    tasks: list[str] | None = field(default=None, metadata={"help": "Subset of los, availability, blockage."})
    train_weathers: list[str] | None = field(
        default=None,
        metadata={"help": "Train only on these weathers (e.g. noon for the weather-shift experiment)."},
    )
    eval_weathers: list[str] | None = field(
        default=None, metadata={"help": "Evaluate only on these weathers."}
    )
    num_helpers: int | None = field(
        default=None, metadata={"help": "Helpers kept (0..5); the others are masked."}
    )
    max_train_samples: int | None = field(
        default=None, metadata={"help": "Keep at most this many training samples."}
    )
    max_eval_samples: int | None = field(
        default=None, metadata={"help": "Keep at most this many evaluation samples."}
    )
    balance_tasks: bool = field(
        default=False,
        metadata={
            "help": "Repeat the training samples of the rarer tasks (blockage: asked on clear frames only) "
            "until every task has as many as the most frequent one; the evaluation splits are left as they are."
        },
    )
    system_prompt: str | None = field(
        default=None, metadata={"help": "System message for chat templates (None: the template's default)."}
    )


def _connector_arguments_class() -> type:
    """A dataclass with one optional field per `BevConnectorConfig` argument (None: keep the config default)."""
    hints = typing.get_type_hints(BevConnectorConfig.__init__)
    fields = []
    for name in inspect.signature(BevConnectorConfig.__init__).parameters:
        if name in ("self", "kwargs") or name in CONNECTOR_FIELDS_FROM_BACKBONE + CONNECTOR_FIELDS_FROM_DATA:
            continue
        hint = hints[name]
        optional = hint if type(None) in typing.get_args(hint) else hint | None
        help_text = f"BevConnectorConfig.{name} (see its docstring; unset: the config's default)."
        fields.append((name, optional, field(default=None, metadata={"help": help_text})))
    cls = dataclasses.make_dataclass("ConnectorArguments", fields)
    cls.__doc__ = (
        "Overrides of `BevConnectorConfig` fields for a new connector (ignored with connector_path)."
    )
    cls.__module__ = __name__

    def overrides(self: Any) -> dict[str, Any]:
        """The fields that were set, as keyword arguments for `attach()` / `BevConnectorConfig`."""
        return {
            f.name: getattr(self, f.name)
            for f in dataclasses.fields(self)
            if getattr(self, f.name) is not None
        }

    cls.overrides = overrides
    return cls


ConnectorArguments = _connector_arguments_class()


LM_STAGE_TRAINABLE = ("connector", "projection", "readout")  # what the LM stage of the recipe trains


@dataclass
class ConnectorTrainingArguments(TrainingArguments):
    """`transformers.TrainingArguments` plus the connector recipe's loss and stage-1 options."""

    verdict_loss_weight: float = field(
        default=1.0,
        metadata={
            "help": "Weight of each answer's first token (the Yes/No verdict) against 1 for every other answer "
            "token; 1 is the plain language-model loss. The evaluation loss stays unweighted."
        },
    )
    alignment_steps: int = field(
        default=0,
        metadata={
            "help": "Stage 1 (bev_connector.training.probe_training): steps of training the connector with a linear label "
            "probe on its tokens, without running the LLM, before the language-model loss; 0 skips it. "
            "Skipped when resuming from a checkpoint (the checkpoint already holds the aligned connector)."
        },
    )
    alignment_learning_rate: float = field(
        default=1e-3,
        metadata={"help": "Peak AdamW learning rate of stage 1 (alignment_steps; warm-up over its first twentieth, then cosine decay)."},
    )
    alignment_eval_steps: int = field(
        default=0,
        metadata={
            "help": "Every this many stage-1 steps (and at the last), score the label probe on the evaluation "
            "split (max_eval_samples questions) and keep the connector of the best mean balanced accuracy over "
            "the tasks; 0 keeps the last step's."
        },
    )
    probe_head: str = field(
        default="per_task",
        metadata={
            "help": "Read-out of the label probe (stage 1 and joint training): 'per_task', one linear read-out "
            "per task, or 'shared', one for every task, so the instruction-aware Q-Former must put the asked "
            "task's answer along one direction (bev_connector.training.probe_training.LabelProbe).",
            "choices": list(PROBE_HEADS),
        },
    )
    lm_stage_trainable: str = field(
        default="connector",
        metadata={
            "help": "What the language-model stage trains: 'connector' (all of it), 'projection' (only the "
            "final token projection into the LLM's embedding space, so the tokens' content, e.g. from stage 1, "
            "is kept and the LM loss only learns how to present it to the LLM) or 'readout' (only the readout "
            "token of use_readout_token: its per-task logits and their embedding, so the LLM can fit the "
            "training answers only through the three verdicts that the token carries).",
            "choices": list(LM_STAGE_TRAINABLE),
        },
    )
    probe_loss_weight: float = field(
        default=0.0,
        metadata={
            "help": "Joint training: weight of a linear label probe's binary cross-entropy on the connector's "
            "tokens, added to the language-model loss (the probe of stage 1 carries on when alignment_steps > "
            "0); 0 trains on the LM loss alone. Evaluation then also reports the probe's accuracy per task. "
            "The probe is never saved with the connector."
        },
    )

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.alignment_steps < 0:
            raise ValueError(f"alignment_steps must be >= 0, got {self.alignment_steps}")
        if self.alignment_eval_steps < 0:
            raise ValueError(f"alignment_eval_steps must be >= 0, got {self.alignment_eval_steps}")
        if self.probe_head not in PROBE_HEADS:
            raise ValueError(f"probe_head must be one of {PROBE_HEADS}, got {self.probe_head!r}")
        if self.lm_stage_trainable not in LM_STAGE_TRAINABLE:
            raise ValueError(
                f"lm_stage_trainable must be one of {LM_STAGE_TRAINABLE}, got {self.lm_stage_trainable!r}"
            )
        if self.probe_loss_weight < 0:
            raise ValueError(f"probe_loss_weight must be >= 0, got {self.probe_loss_weight}")


ARGUMENT_CLASSES = (ModelArguments, DataArguments, ConnectorArguments, ConnectorTrainingArguments)


def load_yaml_config(path: str | Path) -> dict[str, Any]:
    """Read a recipe YAML file: a flat mapping of field names to values."""
    path = resolve_recipe_config(path)  # a file, or the name of a packaged config
    content = yaml.safe_load(path.read_text()) or {}
    if not isinstance(content, dict):
        raise ValueError(
            f"--config {str(path)!r} must hold a mapping of field: value, got {type(content).__name__}"
        )
    return content


def check_known_fields(config: dict[str, Any], source: str) -> None:
    """Raise a `ValueError` naming every key of `config` that no argument dataclass defines."""
    known = {f.name for cls in ARGUMENT_CLASSES for f in dataclasses.fields(cls)}
    unknown = [key for key in config if key not in known]
    if unknown:
        hints = []
        for key in unknown:
            close = difflib.get_close_matches(key, known, n=1)
            hints.append(f"{key!r}" + (f" (did you mean {close[0]!r}?)" if close else ""))
        raise ValueError(f"unknown field(s) in {source}: {', '.join(hints)}")


def _coerce(value: Any, action: argparse.Action) -> Any:
    """YAML reads `1e-4` as a string: convert string values with the flag's own type.

    A value the type refuses (`num_query_tokens: four`) is a `ValueError` naming the field and the expected type,
    as is a YAML number of the wrong kind (`num_query_tokens: 4.5`, `bev_range_m: true`).
    """
    convert = action.type
    if convert is None or not callable(convert):
        return value

    def one(item: Any) -> Any:
        if item is None:
            return item
        if isinstance(item, str):
            try:
                return convert(item)
            except (TypeError, ValueError, argparse.ArgumentTypeError) as error:
                raise _field_type_error(action, item) from error
        if convert in (int, float) and (
            isinstance(item, bool)
            or not isinstance(item, (int, float))
            or convert is int
            and isinstance(item, float)
            and not item.is_integer()
        ):
            raise _field_type_error(action, item)
        return int(item) if convert is int else item

    if isinstance(value, list):
        return [one(v) for v in value]
    return one(value)


def _field_type_error(action: argparse.Action, value: Any) -> ValueError:
    """`ValueError` naming a `--config` field, the type it takes and the value it got."""
    expected = getattr(action.type, "__name__", str(action.type))
    if expected == "string_to_bool":
        expected = "bool (true/false)"
    return ValueError(
        f"--config field {action.dest!r} must be {expected}, got {value!r} ({type(value).__name__})"
    )


def parse_recipe_args(argv: Sequence[str] | None = None, prog: str | None = None) -> tuple[Any, ...]:
    """Parse `--config FILE` plus command-line overrides into the four argument dataclasses.

    `prog` names the command in `--help` and usage errors (default: the script's name).

    Returns:
        `(model_args, data_args, connector_args, training_args)`.
    """
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--config", default=None)
    known, remaining = pre.parse_known_args(argv)
    values = dict(RECIPE_DEFAULTS)
    if known.config is not None:
        config = load_yaml_config(known.config)
        check_known_fields(config, f"--config {known.config}")
        values.update(config)
    parser = HfArgumentParser(ARGUMENT_CLASSES, prog=prog)
    parser.add_argument(
        "--config", default=None, help="YAML file of field: value (command-line flags override it)."
    )
    defaults = {}
    for action in parser._actions:
        if action.dest in values:
            defaults[action.dest] = _coerce(values[action.dest], action)
            action.required = False
    parser.set_defaults(**defaults)
    namespace_outputs = parser.parse_args_into_dataclasses(args=list(remaining), look_for_args_file=False)
    return tuple(namespace_outputs[: len(ARGUMENT_CLASSES)])
