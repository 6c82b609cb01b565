"""The connector-training recipe behind `recipes/train.py`, callable from Python as `run_training(...)`.

Steps: load the frozen backbone by name, attach a new connector sized for the feature cache (or load a trained
one), build the train / evaluation datasets, optionally align the connector to the labels without the LLM
(`alignment_steps`, `bev_connector.training.probe_training`), train it with `ConnectorTrainer` (with the probe's loss kept
beside the LM loss when `probe_loss_weight > 0`; evaluating on the
validation split during training, keeping the best checkpoint), evaluate at the end (validation, and test when
asked), save the connector and write its model card; optionally push it to the Hub.
"""

from __future__ import annotations

import json
import math
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from transformers import TrainingArguments, set_seed

from ..atomic_write import atomic_write_json
from ..backbones.loading import load_backbone
from ..data.collator import BevDataCollator
from ..data.dataset import BevInstructionDataset, connector_fields_from_cache, open_feature_cache
from ..hub import push_connector_to_hub, write_model_card
from ..malloc_tuning import keep_freed_memory
from ..output_guard import check_output_dir, finished_record, pop_flag, run_fingerprint
from ..redaction import command_line
from ..tasks import TASKS
from .arguments import DataArguments, ModelArguments, parse_recipe_args
from .probe_training import AlignmentResult, LabelProbe, align_connector
from .trainer import (
    STAGING_DIR,
    ConnectorTrainer,
    build_compute_metrics,
    checkpoint_problem,
    checkpoint_step,
    find_connector,
    last_complete_checkpoint,
)

RESULTS_FILE = "all_results.json"


@dataclass
class TrainingResult:
    """What `run_training` produced.

    Attributes:
        output_dir: the connector folder (weights, config, README.md card).
        metrics: final evaluation, `{split: {metric: value}}`.
        train_metrics: the Trainer's training summary (loss, runtime, steps).
        num_trainable_parameters: parameters that were trained (the connector's).
        best_checkpoint: the checkpoint kept by best-model selection, if any.
        log_history: the Trainer's log (losses, evaluations) step by step.
        model: the trained `BevInjectedModel` (the best connector when `load_best_model_at_end`).
        alignment: stage 1's result when `alignment_steps` ran, else None.
    """

    output_dir: str
    metrics: dict[str, dict[str, float]]
    train_metrics: dict[str, float]
    num_trainable_parameters: int
    best_checkpoint: str | None = None
    log_history: list[dict[str, Any]] = field(default_factory=list)
    model: Any = field(default=None, repr=False)
    alignment: AlignmentResult | None = None


def build_model(
    model_args: ModelArguments, connector_overrides: dict[str, Any], cache: Any
) -> tuple[Any, Any]:
    """Load the backbone and attach a new connector (sized for `cache`) or the trained one at `connector_path`."""
    from ..injection import BevInjectedModel, attach

    backbone, tokenizer = load_backbone(
        model_args.backbone,
        dtype=model_args.backbone_dtype,
        seed=model_args.backbone_seed,
        attn_implementation=model_args.attn_implementation,
        trust_remote_code=model_args.trust_remote_code,
    )
    if model_args.connector_path is not None:
        model = BevInjectedModel.from_pretrained(model_args.connector_path, backbone)
        model.tokenizer = getattr(model, "tokenizer", None) or tokenizer
    else:
        fields = {**connector_fields_from_cache(cache), **connector_overrides}
        model = attach(backbone, tokenizer=tokenizer, **fields)
        # attach() records the backbone's config path; keep the name that reloads it (e.g. "smollm2").
        find_connector(model)[0].config.backbone_name_or_path = model_args.backbone
    return model, tokenizer


def build_datasets(
    data_args: DataArguments, tokenizer: Any, config: Any, cache: Any, seed: int
) -> dict[str, BevInstructionDataset]:
    """`{"train", "eval"[, "test"]}` datasets for the recipe."""
    common = {"cache": cache, "tasks": data_args.tasks, "num_helpers": data_args.num_helpers,
              "system_prompt": data_args.system_prompt, "seed": seed}  # fmt: skip
    if data_args.dataset_dir is None:
        raise ValueError("dataset_dir is required: a folder written by `bev-connector simulate` (+ `encode`)")
    datasets = {
        "train": BevInstructionDataset(
            data_args.dataset_dir, data_args.train_split, tokenizer, config, weathers=data_args.train_weathers,
            max_samples=data_args.max_train_samples, balance_tasks=data_args.balance_tasks, **common,
        ),
        "eval": BevInstructionDataset(
            data_args.dataset_dir, data_args.eval_split, tokenizer, config, weathers=data_args.eval_weathers,
            max_samples=data_args.max_eval_samples, **common,
        ),
    }  # fmt: skip
    if data_args.test_split is not None:
        datasets["test"] = BevInstructionDataset(
            data_args.dataset_dir, data_args.test_split, tokenizer, config, weathers=data_args.eval_weathers,
            **common,
        )  # fmt: skip
    return datasets


def _resume_checkpoint(training_args: TrainingArguments) -> str | None:
    """`resume_from_checkpoint`: a folder, or `last` / `true` for the newest *complete* checkpoint of output_dir.

    A checkpoint is complete when every file the Trainer writes is there and whole (`checkpoint_problem`);
    `ConnectorTrainer` renames a checkpoint into place only then, so an incomplete one comes from elsewhere (a
    stock Trainer killed mid-write); `last` skips it, with a note on stderr.
    """
    value = training_args.resume_from_checkpoint
    if value is None or str(value).lower() in ("", "false", "none"):
        return None
    if str(value).lower() in ("last", "true"):
        last, skipped = last_complete_checkpoint(training_args.output_dir)
        for note in skipped:
            print(f"resume_from_checkpoint={value!r}: skipping the incomplete {note}", file=sys.stderr)
        if last is None:
            what = f"complete checkpoint-* folder ({'; '.join(skipped)})" if skipped else "checkpoint-* folder"
            raise ValueError(f"resume_from_checkpoint={value!r}: no {what} in {training_args.output_dir}")
        return last
    if not Path(value).is_dir():
        raise ValueError(f"resume_from_checkpoint={value!r} is not a checkpoint folder")
    problem = checkpoint_problem(value)
    if problem is not None:
        raise ValueError(f"resume_from_checkpoint={value!r} is not a complete checkpoint: {problem}")
    return str(value)


def _split_metrics(metrics: dict[str, float], prefix: str) -> dict[str, float]:
    """`{"eval_loss": .., "eval_runtime": ..}` -> `{"loss": ..}` (timings dropped)."""
    drop = ("runtime", "samples_per_second", "steps_per_second", "epoch")
    return {
        key[len(prefix) + 1 :]: float(value)
        for key, value in metrics.items()
        if key.startswith(prefix + "_") and not key.endswith(drop) and isinstance(value, int | float)
    }


def _dataset_name(dataset_dir: str) -> str:
    """`bev-connector simulated V2I dataset (<preset> preset, <N> episodes)` from `DIR/simulation.json`."""
    try:
        info = json.loads((Path(dataset_dir) / "simulation.json").read_text())
        episodes = info.get("config", {}).get("num_episodes")
        return f"bev-connector simulated V2I dataset ({info['preset']} preset, {episodes} episodes)"
    except (OSError, ValueError, KeyError, AttributeError):
        return f"bev-connector simulated V2I dataset ({Path(dataset_dir).name})"


# lm_stage_trainable -> (parameter-name prefix of what the LM stage trains, its name in the model card)
_LM_STAGE_PARTS = {
    "projection": ("projection.", "the final token projection"),
    "readout": ("readout_token.", "the readout token"),
}


def _training_summary(
    training_args: TrainingArguments, datasets: dict[str, Any], steps: int, alignment: AlignmentResult | None
) -> str:
    probe_head = getattr(training_args, "probe_head", "per_task").replace("_", "-")
    stage_one = (
        ""
        if alignment is None
        else f"First {alignment.steps} steps of label-probe alignment without the LLM (peak learning rate "
        f"{training_args.alignment_learning_rate:g}, {probe_head} probe head"
        + (
            f"; the connector of step {alignment.best_step} kept, the best of every "
            f"{training_args.alignment_eval_steps} on the evaluation split's mean balanced accuracy"
            if alignment.best_step is not None
            else ""
        )
        + "), then the language-model loss. "
    )
    lm_stage_trainable = getattr(training_args, "lm_stage_trainable", "connector")
    if lm_stage_trainable != "connector":
        stage_one += f"The language-model stage trained {_LM_STAGE_PARTS[lm_stage_trainable][1]} only. "
    probe_weight = float(getattr(training_args, "probe_loss_weight", 0.0))
    if probe_weight > 0:
        stage_one += f"The label probe's loss (weight {probe_weight:g}) was added to the LM loss. "
    return (
        f"Only the connector was trained; the backbone stayed frozen in eval mode. {stage_one}Optimizer "
        f"{training_args.optim}, learning rate {training_args.learning_rate:g}, weight decay "
        f"{training_args.weight_decay:g}, {training_args.lr_scheduler_type} schedule with warm-up "
        f"{training_args.warmup_steps:g}, batch {training_args.per_device_train_batch_size} per device x "
        f"{training_args.gradient_accumulation_steps} accumulation x {training_args.world_size} processes, "
        f"{steps} optimizer steps on {len(datasets['train'])} training samples; evaluation on "
        f"{len(datasets['eval'])} samples of the `{datasets['eval'].split}` split."
    )


def prepare_run(
    model_args: ModelArguments, data_args: DataArguments, connector_args: Any, seed: int
) -> tuple[Any, Any, dict[str, Any]]:
    """Seed, load the frozen backbone with its connector and build the run's datasets, as `run_training` does.

    Returns:
        `(model, tokenizer, datasets)` with `datasets` as `build_datasets` returns them.
    """
    set_seed(seed)
    if data_args.dataset_dir is None:
        raise ValueError("dataset_dir is required: a folder written by `bev-connector simulate` (+ `encode`)")
    cache = open_feature_cache(data_args.dataset_dir, data_args.cache_name)
    model, tokenizer = build_model(model_args, connector_args.overrides(), cache)
    config = find_connector(model)[0].config
    if data_args.system_prompt is not None:
        # saved with the connector; without one, the datasets use the config's (a loaded connector's own)
        config.system_prompt = data_args.system_prompt
    return model, tokenizer, build_datasets(data_args, tokenizer, config, cache, seed)


def prepare_readout(
    recipe_argv: list[str], connector_path: str, eval_split: str
) -> tuple[Any, Any, dict[str, Any], BevDataCollator, tuple[Any, ...]]:
    """A trained connector on its backbone, in eval mode, for reading it out over whole splits.

    `recipe_argv` are `recipes/train.py` flags (a `--` among them is dropped); the connector is loaded from
    `connector_path` and `eval_split` is read in full.

    Returns:
        `(model, tokenizer, datasets, collator, parsed)`: `prepare_run`'s three, a collator that keeps each
        sample's metadata, and the four parsed argument objects.
    """
    argv = [arg for arg in recipe_argv if arg != "--"]
    parsed = parse_recipe_args(
        [*argv, "--connector_path", connector_path, "--eval_split", eval_split, "--max_eval_samples", "1000000"]
    )
    model, tokenizer, datasets = prepare_run(*parsed[:3], parsed[3].seed)
    collator = BevDataCollator(pad_token_id=int(tokenizer.pad_token_id), keep_metadata=True)
    return model.eval(), tokenizer, datasets, collator, parsed


def run_training(
    model_args: ModelArguments,
    data_args: DataArguments,
    connector_args: Any,
    training_args: TrainingArguments,
    command: str | None = None,
    fingerprint: str | None = None,
) -> TrainingResult:
    """Train a connector as configured (see the module docstring) and return what it produced.

    Args:
        model_args, data_args, connector_args, training_args: as parsed by `parse_recipe_args`.
        command: the command line that reproduces this run, quoted in the model card.
        fingerprint: the run's `bev_connector.output_guard.run_fingerprint` (computed here when None), recorded
            in `all_results.json`, which marks the output folder finished.
    """
    if fingerprint is None:
        fingerprint = run_fingerprint((model_args, data_args, connector_args, training_args))
    if training_args.output_dir is None:
        raise ValueError("output_dir is required (the connector folder to write)")
    push_to_hub, training_args.push_to_hub = (
        training_args.push_to_hub,
        False,
    )  # we push the connector ourselves
    model, tokenizer, datasets = prepare_run(model_args, data_args, connector_args, training_args.seed)
    config = find_connector(model)[0].config
    lm_stage_trainable = getattr(training_args, "lm_stage_trainable", "connector")
    if lm_stage_trainable == "readout" and not config.use_readout_token:
        raise ValueError(
            "lm_stage_trainable='readout' trains only the readout token, and this connector has none: "
            "set use_readout_token: true"
        )
    candidates = datasets["train"].class_first_tokens()
    collator = BevDataCollator(pad_token_id=int(tokenizer.pad_token_id), keep_metadata=True)
    resume = _resume_checkpoint(training_args)
    probe = None
    probe_head = getattr(training_args, "probe_head", "per_task")  # ConnectorTrainingArguments checks it
    if float(getattr(training_args, "probe_loss_weight", 0.0)) > 0:
        torch.manual_seed(training_args.seed)
        # trained by stage 1 (if any), then jointly with the LM loss
        probe = LabelProbe(config, len(TASKS), head=probe_head)
    alignment = None
    alignment_steps = int(
        getattr(training_args, "alignment_steps", 0)
    )  # ConnectorTrainingArguments checks it
    if alignment_steps and resume is None:
        # Every process aligns with the same seed and data order; DDP then starts from rank 0's weights.
        alignment = align_connector(
            model, datasets["train"], collator, steps=alignment_steps, tasks=TASKS,
            learning_rate=training_args.alignment_learning_rate, weight_decay=training_args.weight_decay,
            batch_size=training_args.per_device_train_batch_size, seed=training_args.seed,
            eval_dataset=datasets["eval"], probe=probe, probe_head=probe_head,
            progress=not training_args.disable_tqdm,
            eval_every=int(getattr(training_args, "alignment_eval_steps", 0)),
        )  # fmt: skip
        if int(os.environ.get("RANK", "0")) == 0:
            # the stage's probe accuracy now, not only in all_results.json when the LM stage ends
            print(json.dumps({"alignment": alignment.summary()}), flush=True)
    connector = find_connector(model)[0]
    if lm_stage_trainable != "connector":
        # Applied on resume too, so a resumed run keeps training the same parameters.
        prefix = _LM_STAGE_PARTS[lm_stage_trainable][0]
        for name, parameter in connector.named_parameters():
            parameter.requires_grad_(name.startswith(prefix))
    trainer = ConnectorTrainer(
        model=model,
        args=training_args,
        train_dataset=datasets["train"],
        eval_dataset=datasets["eval"],
        data_collator=collator,
        compute_metrics=build_compute_metrics(TASKS) if bool((candidates >= 0).any()) else None,
        candidate_token_ids=candidates,
        label_probe=probe,
    )
    train_output = trainer.train(resume_from_checkpoint=resume)
    trainer.save_model()  # the best connector (load_best_model_at_end) into output_dir

    metrics = {"validation" if data_args.eval_split == "validation" else data_args.eval_split: _split_metrics(
        trainer.evaluate(datasets["eval"], metric_key_prefix="eval"), "eval"
    )}  # fmt: skip
    if "test" in datasets:
        metrics[data_args.test_split] = _split_metrics(
            trainer.evaluate(datasets["test"], metric_key_prefix="test"), "test"
        )
    trainer.detach_label_probe()  # the returned model is the backbone + connector, as without joint training
    connector.requires_grad_(True)  # as attach() leaves it, whatever the LM stage trained
    num_trainable = sum(p.numel() for p in model.parameters() if p.requires_grad)
    result = TrainingResult(
        output_dir=str(training_args.output_dir),
        metrics=metrics,
        train_metrics={k: float(v) for k, v in train_output.metrics.items() if isinstance(v, int | float)},
        num_trainable_parameters=num_trainable,
        best_checkpoint=trainer.state.best_model_checkpoint,
        log_history=list(trainer.state.log_history),
        model=model,
        alignment=alignment,
    )
    if trainer.is_world_process_zero():
        out = Path(training_args.output_dir)
        write_model_card(
            out,
            config,
            repo_id_or_path=training_args.hub_model_id or str(out),
            metrics=metrics,
            dataset_name=_dataset_name(data_args.dataset_dir),
            tasks=data_args.tasks or TASKS,
            num_parameters=num_trainable,
            training_summary=_training_summary(training_args, datasets, trainer.state.global_step, alignment),
            train_command=command or "python recipes/train.py --config <config.yaml>",
        )
        # written last and atomically: its presence marks the folder finished (bev_connector.output_guard)
        atomic_write_json(
            out / RESULTS_FILE,
            {
                "metrics": metrics,
                "train": result.train_metrics,
                "best_checkpoint": result.best_checkpoint,
                "num_trainable_parameters": num_trainable,
                "alignment": None if alignment is None else alignment.summary(),
                "fingerprint": fingerprint,
                "command": command,
            },
            indent=2,
        )
        if push_to_hub:
            push_connector_to_hub(out, training_args.hub_model_id, private=training_args.hub_private_repo,
                                  token=training_args.hub_token)  # fmt: skip
    if not math.isfinite(result.train_metrics.get("train_loss", 0.0)):
        raise ValueError(f"training diverged: train_loss={result.train_metrics.get('train_loss')}")
    return result


def _clear_finished_run(output_dir: Path) -> None:
    """What `--overwrite` removes before training again: the old run's results and checkpoints (so that
    neither `last` nor checkpoint rotation mixes them with the new run's). The connector files are rewritten."""
    import shutil

    (output_dir / RESULTS_FILE).unlink(missing_ok=True)
    shutil.rmtree(output_dir / STAGING_DIR, ignore_errors=True)
    for folder in output_dir.iterdir():
        if checkpoint_step(folder) is not None and folder.is_dir():
            shutil.rmtree(folder)


def _train(argv: list[str], prog: str, overwrite: bool) -> int:
    command = command_line(prog, argv)  # secrets redacted: it is quoted in the card
    parsed = parse_recipe_args(argv, prog=prog)
    training_args = parsed[3]
    fingerprint = run_fingerprint(parsed)
    is_main = int(os.environ.get("RANK", "0")) == 0
    resume = training_args.resume_from_checkpoint not in (None, "", False) and str(
        training_args.resume_from_checkpoint
    ).lower() not in ("false", "none")
    if training_args.output_dir is not None and not resume:
        # (a resume continues this folder's run, whatever its finished connector was)
        done = check_output_dir(training_args.output_dir, RESULTS_FILE, fingerprint, overwrite, "connector")
        if done is not None:
            if is_main:
                print(f"already complete: {training_args.output_dir} (fingerprint {fingerprint})", file=sys.stderr)
                print(json.dumps({"output_dir": training_args.output_dir, "metrics": done.get("metrics")}, indent=2))
            return 0
        if overwrite and is_main and finished_record(training_args.output_dir, RESULTS_FILE) is not None:
            _clear_finished_run(Path(training_args.output_dir))
    result = run_training(*parsed, command=command, fingerprint=fingerprint)
    if is_main:  # one summary, not one per process
        print(json.dumps({"output_dir": result.output_dir, "metrics": result.metrics}, indent=2))
    return 0


def error_prog(prog: str) -> str:
    """The name an error line starts with: `train.py` for `python recipes/train.py`, `bev-connector` for
    `bev-connector train`."""
    return "bev-connector" if prog.startswith("bev-connector") else Path(prog.split()[-1]).name


def main(argv: list[str] | None = None, prog: str = "python recipes/train.py", debug: bool = False) -> int:
    """Entry point of `recipes/train.py` and `bev-connector train` (`prog`): parse `--config` + flags, train,
    print the final metrics as JSON.

    Besides the recipe's fields it takes `--overwrite` (replace a finished connector of another configuration in
    `output_dir`; see `bev_connector.output_guard`) and `--debug` (the traceback of a user error; also
    `BEV_CONNECTOR_DEBUG=1`). A user error prints `train.py: error: MESSAGE` and returns 2.
    """
    from ..cli import debug_requested, run_reporting_errors

    keep_freed_memory()
    argv = list(sys.argv[1:] if argv is None else argv)
    overwrite = pop_flag(argv, "--overwrite")
    # a bare --debug; `--debug underflow_overflow` is TrainingArguments.debug and stays
    debug = pop_flag(argv, "--debug", keep_if_valued=True) or debug or debug_requested()
    try:
        return run_reporting_errors(lambda: _train(argv, prog, overwrite), error_prog(prog), debug)
    finally:
        close_process_group()


def close_process_group() -> None:
    """Destroy the DDP process group before the interpreter exits (what `Accelerator.end_training` does, which the
    Trainer never calls): left to the static destructors, Gloo's threads at times aborted a finished 2-process CPU
    run with "terminate called without an active exception"."""
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()
