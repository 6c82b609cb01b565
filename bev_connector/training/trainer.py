"""Train only the connector of a BEV-injected model with the Hugging Face `Trainer`.

`ConnectorTrainer` is a `Trainer` whose checkpoints hold the connector only (config + safetensors): the default
saving either fails on tied embeddings or silently writes the whole frozen LLM into every checkpoint. Resuming and
best-checkpoint selection read those connector-only folders back. The optimizer is built by the stock Trainer
from the parameters that require grad, which are the connector's only, so no optimizer state is allocated for the
frozen backbone (checked on one process and under 2-process CPU DDP; FSDP and DeepSpeed build the optimizer the
same way but need GPUs and are not exercised here, and an FSDP launch on the CPU is refused rather than silently
run as DDP).

During evaluation it also scores the first answer token of each sample between the two classes' first tokens
(e.g. "Yes" against "No"): that is the log-likelihood decision between the two answers at the token where they
differ, cheap enough to run at every evaluation. It reports accuracy per task and the majority-class rate of the
evaluated labels as the reference a model must beat.

With a `LabelProbe` (`label_probe=`, weight `probe_loss_weight > 0`), training is joint: the probe's binary
cross-entropy on the connector's tokens is added to the language-model loss, so the tokens keep carrying the labels
while the LM loss teaches the LLM to read them. Evaluation then also reports the probe's own accuracy per task,
which tells a connector whose tokens hold the label apart from an LLM that reads it.

Checkpoints are complete before they are visible: each one is written into `OUTPUT_DIR/.checkpoint-staging/
checkpoint-N` and renamed to `OUTPUT_DIR/checkpoint-N` only once every file is there, so a kill during the write
leaves the previous checkpoints as they were. `last_complete_checkpoint` is the matching reader for `last`: it
skips any `checkpoint-N` that is not complete (e.g. one written in place by another trainer and cut short).
"""

from __future__ import annotations

import inspect
import json
import os
import re
import shutil
import zipfile
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from accelerate.utils import DistributedType
from torch import nn
from torch.distributed.checkpoint.state_dict import StateDictOptions, set_model_state_dict
from transformers import EvalPrediction, Trainer
from transformers.trainer import SCHEDULER_NAME, TRAINER_STATE_NAME
from transformers.trainer_utils import PREFIX_CHECKPOINT_DIR, rotate_checkpoints

from ..backbones.introspection import vocabulary_projection_in_float32
from ..data.collator import METADATA_KEYS
from ..eval.metrics import roc_auc
from ..modeling_bev_connector import BevInjectionConnector
from ..tasks import IGNORE_INDEX
from .probe_training import LabelProbe, task_classifier_loss

PROBE_STATE_FILE = "label_probe.pt"  # the joint probe's weights, in training checkpoints only
STAGING_DIR = ".checkpoint-staging"  # under output_dir: checkpoints are written here, then renamed into place
_CHECKPOINT_NAME = re.compile(rf"^{PREFIX_CHECKPOINT_DIR}-(\d+)$")


def checkpoint_problem(folder: str | os.PathLike[str]) -> str | None:
    """Why `folder` is not a complete connector checkpoint, or None when it is.

    Complete: `config.json` and `trainer_state.json` parse, `model.safetensors` has a whole header, and every
    `.pt` / `.pth` file (optimizer, scheduler, RNG states, probe) is a whole torch archive. The Trainer writes
    `trainer_state.json` last, so a checkpoint cut short while written in place lacks it.
    """
    folder = Path(folder)
    if not folder.is_dir():
        return "no such folder"
    for name in ("config.json", TRAINER_STATE_NAME):
        try:
            json.loads((folder / name).read_text(encoding="utf-8"))
        except FileNotFoundError:
            return f"{name} is missing"
        except (OSError, ValueError):
            return f"{name} is truncated or damaged"
    weights = folder / "model.safetensors"
    if not weights.is_file():
        return "model.safetensors is missing"
    try:
        from safetensors import safe_open

        with safe_open(str(weights), framework="pt") as handle:
            handle.keys()
    except Exception as error:  # safetensors raises its own error type for a truncated header
        return f"model.safetensors is damaged ({type(error).__name__})"
    for path in sorted([*folder.glob("*.pt"), *folder.glob("*.pth")]):
        if not zipfile.is_zipfile(path):  # a torch.save archive cut short has no central directory
            return f"{path.name} is truncated or damaged"
    return None


def checkpoint_step(folder: str | os.PathLike[str]) -> int | None:
    """N of a `checkpoint-N` folder name (None for other names)."""
    match = _CHECKPOINT_NAME.match(Path(folder).name)
    return int(match.group(1)) if match else None


def last_complete_checkpoint(output_dir: str | os.PathLike[str]) -> tuple[str | None, list[str]]:
    """The newest complete `checkpoint-N` of `output_dir`, and a note for each newer one that was skipped.

    Returns:
        `(path or None, ["checkpoint-12: trainer_state.json is missing", ...])`.
    """
    root = Path(output_dir)
    if not root.is_dir():
        return None, []
    folders = sorted(
        (p for p in root.iterdir() if checkpoint_step(p) is not None and p.is_dir()),
        key=lambda p: checkpoint_step(p),
        reverse=True,
    )
    skipped = []
    for folder in folders:
        problem = checkpoint_problem(folder)
        if problem is None:
            return str(folder), skipped
        skipped.append(f"{folder.name}: {problem}")
    return None, skipped
PROBE_TASK_KWARG = "probe_task_index"  # forward argument that makes an attached probe run (joint training)


def _attach_label_probe(model: nn.Module, probe: LabelProbe) -> list[Any]:
    """Make `probe` a submodule of `model` that runs inside `model.forward`.

    Called with `probe_task_index=[B]`, the model's output gains `probe_logits [B]` =
    `probe(outputs.connector_output, probe_task_index)`. Inside the forward, DDP sees the probe's parameters used;
    called after it, their gradients would reach parameters DDP had already marked unused ("marked ready twice").

    Returns:
        The hook handles (`detach_label_probe` removes them).
    """
    model.label_probe = probe
    pending: list[torch.Tensor | None] = [None]

    def take_task_index(module: nn.Module, args: tuple, kwargs: dict) -> tuple[tuple, dict]:
        pending[0] = kwargs.pop(PROBE_TASK_KWARG, None)
        return args, kwargs

    def add_probe_logits(module: nn.Module, args: tuple, kwargs: dict, output: Any) -> Any:
        task_index, pending[0] = pending[0], None
        if task_index is not None:
            output["probe_logits"] = module.label_probe(output.connector_output, task_index)
        return output

    return [
        model.register_forward_pre_hook(take_task_index, with_kwargs=True),
        model.register_forward_hook(add_probe_logits, with_kwargs=True),
    ]


def _move_into_place(staged: str, final: str) -> None:
    """Rename the complete `staged` folder to `final`; an older `final` (the same step, saved again after a
    resume from an earlier checkpoint) is moved aside first and deleted after."""
    from ..atomic_write import fsync_dir

    old = None
    if os.path.exists(final):
        old = staged + ".old"
        shutil.rmtree(old, ignore_errors=True)
        os.replace(final, old)
    os.replace(staged, final)
    fsync_dir(os.path.dirname(final))
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def find_connector(model: nn.Module) -> tuple[BevInjectionConnector, str]:
    """The connector inside a (possibly DDP/FSDP-wrapped) BEV-injected model and its parameter-name prefix."""
    for name, module in model.named_modules():
        if isinstance(module, BevInjectionConnector):
            return module, f"{name}." if name else ""
    raise ValueError(f"{type(model).__name__} holds no BevInjectionConnector: was it built with attach()?")


def load_connector_weights(model: nn.Module, folder: str | os.PathLike[str]) -> None:
    """Load the connector weights saved in `folder` (a connector-only checkpoint) into `model`'s connector.

    Goes through `torch.distributed.checkpoint.set_model_state_dict` with a full state dict, which fills plain,
    DDP- and FSDP-wrapped modules alike. Raises a `ValueError` naming both sizes when the checkpoint was trained
    for another LLM hidden size, and when it lacks some of the connector's weights.
    """
    connector, prefix = find_connector(model)
    saved = BevInjectionConnector.from_pretrained(str(folder))
    if saved.config.llm_hidden_size != connector.config.llm_hidden_size:
        raise ValueError(
            f"checkpoint {str(folder)!r} has llm_hidden_size={saved.config.llm_hidden_size}, but the backbone's "
            f"hidden size is {connector.config.llm_hidden_size}"
        )
    state = {prefix + k: v for k, v in saved.state_dict().items()}
    expected = {prefix + k for k in connector.state_dict()}
    if set(state) != expected:
        raise ValueError(
            f"checkpoint {str(folder)!r} does not match the connector: missing {sorted(expected - set(state))[:5]}, "
            f"unexpected {sorted(set(state) - expected)[:5]} (was it saved with other component switches?)"
        )
    set_model_state_dict(model, state, options=StateDictOptions(full_state_dict=True, strict=False))


def trainable_parameter_names(model: nn.Module) -> list[str]:
    """Names of the parameters that require grad (the connector's only, after `attach()`)."""
    return [name for name, p in model.named_parameters() if p.requires_grad]


def first_token_class_scores(
    logits: torch.Tensor, labels: torch.Tensor, candidates: torch.Tensor
) -> torch.Tensor:
    """Log-probabilities of the two classes' first answer tokens at the first answer position.

    Args:
        logits: `[B, L_out, V]` from the model; `L_out >= L` (injected tokens come before the answer, so text
            position `i` after the injection point is output position `i + L_out - L`).
        labels: `[B, L]` text labels, `-100` on prompt and padding.
        candidates: `[B, 2]` token ids of the first answer token of class 0 and of class 1 (`-1`: unknown).

    Returns:
        `[B, 2]` float32 log-probabilities (NaN where the candidates are unknown).
    """
    offset = logits.shape[1] - labels.shape[1]
    if offset < 0:
        raise ValueError(f"logits cover {logits.shape[1]} positions, fewer than the {labels.shape[1]} labels")
    is_answer = labels != IGNORE_INDEX
    first = is_answer.float().argmax(dim=1)  # first answer position per row
    # The token at text position p is predicted by the output at position p - 1.
    position = (first + offset - 1).clamp(min=0)
    rows = torch.arange(labels.shape[0], device=labels.device)
    log_probs = torch.log_softmax(logits[rows, position].float(), dim=-1)  # [B, V]
    scores = log_probs.gather(1, candidates.clamp(min=0))
    return scores.masked_fill(candidates < 0, float("nan"))


def verdict_weighted_loss(logits: torch.Tensor, labels: torch.Tensor, verdict_weight: float) -> torch.Tensor:
    """Next-token cross-entropy over the answer with the first answer token (the verdict) weighted up.

    Every answer starts with its verdict word ("Yes" / "No"), followed by a reason sentence whose tokens are
    mostly template text. With equal weights the verdict is one token in about fifteen, so a short training
    budget is spent on the reason's wording before the decision; `verdict_weight` gives the verdict token that
    many times the weight of each other answer token.

    Args:
        logits: `[B, L, V]` over the assembled sequence (the model output's `logits`).
        labels: `[B, L]` aligned with `logits` (the model output's `labels`), `-100` where no loss is taken.
        verdict_weight: weight of each row's first answer token; 1.0 is the plain mean token loss.

    Returns:
        The scalar weighted mean over the answer tokens of the batch.
    """
    targets = labels[:, 1:]
    is_answer = targets != IGNORE_INDEX
    first = is_answer & ~torch.nn.functional.pad(is_answer, (1, 0))[:, :-1]  # the first answer token per row
    weights = is_answer.float() + (verdict_weight - 1.0) * first.float()
    token_loss = torch.nn.functional.cross_entropy(
        logits[:, :-1].float().transpose(1, 2), targets, ignore_index=IGNORE_INDEX, reduction="none"
    )  # [B, L - 1]
    return (token_loss * weights).sum() / weights.sum().clamp(min=1.0)


def build_compute_metrics(task_names: Sequence[str]) -> Callable[[EvalPrediction], dict[str, float]]:
    """`compute_metrics` for `ConnectorTrainer`: accuracy per task from the first-token scores.

    Reports `accuracy_<task>`, `majority_<task>` (share of the most frequent class among that task's evaluated
    labels), `n_<task>`, `auc_<task>` (ROC AUC of the verdict margin `log p(class 1) - log p(class 0)`; left
    out when the task's labels hold one class only), and `macro_accuracy` (mean over the tasks that were scored). When the predictions carry
    a third column (a joint `LabelProbe`'s logit), also `probe_accuracy_<task>` and `probe_auc_<task>`. An AUC
    near 0.5 says the LLM does not tell the classes apart; a high AUC with an accuracy at the majority says it
    does but its verdict sits on one side of the threshold.
    """

    def compute_metrics(prediction: EvalPrediction) -> dict[str, float]:
        scores = np.asarray(prediction.predictions, dtype=np.float64)  # [N, 2] or [N, 3] with a probe logit
        meta = np.asarray(prediction.label_ids)  # [N, 2]: task index, class label
        metrics: dict[str, float] = {}
        accuracies = []
        for index, task in enumerate(task_names):
            rows = (meta[:, 0] == index) & ~np.isnan(scores[:, :2]).any(axis=1)
            if not rows.any():
                continue
            truth = meta[rows, 1]
            predicted = scores[rows, :2].argmax(axis=1)
            accuracy = float((predicted == truth).mean())
            metrics[f"accuracy_{task}"] = accuracy
            metrics[f"majority_{task}"] = float(max(truth.mean(), 1.0 - truth.mean()))
            metrics[f"n_{task}"] = float(rows.sum())
            both_classes = 0 < truth.sum() < truth.size  # else the AUC is undefined and left out
            if both_classes:
                metrics[f"auc_{task}"] = roc_auc(truth, scores[rows, 1] - scores[rows, 0])
            if scores.shape[1] > 2:
                metrics[f"probe_accuracy_{task}"] = float(((scores[rows, 2] > 0) == truth).mean())
                if both_classes:
                    metrics[f"probe_auc_{task}"] = roc_auc(truth, scores[rows, 2])
            accuracies.append(accuracy)
        if accuracies:
            metrics["macro_accuracy"] = float(np.mean(accuracies))
        return metrics

    return compute_metrics


def _refuse_silent_fsdp_fallback(distributed_type: DistributedType, fsdp_in_training_args: bool) -> None:
    """Raise when FSDP was asked for (an FSDP accelerate config, or `--fsdp`) but accelerate did not set it up.

    accelerate (checked with 1.16) turns on FSDP only for accelerator devices (GPU, NPU, XPU, ...): on the CPU
    its processes become MULTI_CPU and the FSDP settings are dropped without a word, so the run would train as
    DDP while the user believes the backbone is sharded.
    """
    from_launcher = os.environ.get("ACCELERATE_USE_FSDP", "false").lower() in ("1", "true")
    if (from_launcher or fsdp_in_training_args) and distributed_type != DistributedType.FSDP:
        raise ValueError(
            f"FSDP was requested (ACCELERATE_USE_FSDP={os.environ.get('ACCELERATE_USE_FSDP')!r}, "
            f"fsdp={fsdp_in_training_args}) but accelerate set up {distributed_type.value}: accelerate enables "
            "FSDP on GPUs (and other accelerators) only, never on the CPU. On the CPU launch with "
            "recipes/accelerate/cpu_ddp.yaml instead"
        )


class ConnectorTrainer(Trainer):
    """A `Trainer` for a `BevInjectedModel` that trains, saves and reloads the connector only.

    Args:
        candidate_token_ids: `[num_tasks, 2]` first answer token of class 0 / class 1 per task (`-1` where unknown),
            from `BevInstructionDataset.class_first_tokens()`; enables the per-task accuracy at evaluation.
        label_probe: a `LabelProbe` for joint training (`args.probe_loss_weight > 0` requires one). It is trained
            with the connector, saved in training checkpoints (`label_probe.pt`) and never in the connector
            folder.
        *args, **kwargs: as for `transformers.Trainer`. Pass `processing_class=None` (the default here) so that no
            tokenizer is copied into every connector checkpoint.
    """

    def __init__(
        self,
        *args: Any,
        candidate_token_ids: torch.Tensor | None = None,
        label_probe: LabelProbe | None = None,
        **kwargs: Any,
    ) -> None:
        training_args = kwargs.get("args", args[1] if len(args) > 1 else None)
        self.probe_loss_weight = float(
            getattr(training_args, "probe_loss_weight", 0.0)
        )  # >= 0: checked there
        if self.probe_loss_weight > 0 and label_probe is None:
            raise ValueError("probe_loss_weight > 0 needs a label_probe (bev_connector.training.probe_training.LabelProbe)")
        model = kwargs.get("model", args[0] if args else None)
        self._probe_hooks: list[Any] = []
        if self.probe_loss_weight > 0 and model is not None:
            # A submodule of the model, so the Trainer's optimizer, device placement and DDP cover it.
            self._probe_hooks = _attach_label_probe(model, label_probe)
        super().__init__(*args, **kwargs)
        self.candidate_token_ids = candidate_token_ids
        self.verdict_loss_weight = float(getattr(self.args, "verdict_loss_weight", 1.0))
        if self.verdict_loss_weight <= 0:
            raise ValueError(f"verdict_loss_weight must be > 0, got {self.verdict_loss_weight}")
        if self.verdict_loss_weight != 1.0 or self.probe_loss_weight > 0:
            # the weighted loss is a per-batch mean, so the Trainer must divide it by the accumulation steps
            self.loss_is_scaled_for_ga = False
        _refuse_silent_fsdp_fallback(self.accelerator.distributed_type, bool(self.args.fsdp))
        _, prefix = find_connector(self.model)  # fail early on a model that is not BEV-injected
        others = [
            n
            for n, p in self.model.named_parameters()
            if p.requires_grad and not n.startswith((prefix, "label_probe."))
        ]
        if others:
            # Checkpoints and resuming cover the connector; a trainable backbone part would be lost on resume.
            raise ValueError(
                f"ConnectorTrainer trains the connector only, but {len(others)} backbone parameters require grad "
                f"(e.g. {others[0]!r}, a LoRA adapter?): freeze them or train them with another loop"
            )

    def compute_loss(
        self,
        model: nn.Module,
        inputs: dict[str, Any],
        return_outputs: bool = False,
        num_items_in_batch: torch.Tensor | int | None = None,
    ) -> Any:
        # BevInjectedModel.train() keeps the frozen backbone in eval mode whenever the Trainer calls it.
        meta = {k: v for k, v in inputs.items() if k in METADATA_KEYS}
        inputs = {k: v for k, v in inputs.items() if k not in METADATA_KEYS}
        if self.verdict_loss_weight == 1.0 and self.probe_loss_weight == 0:
            return super().compute_loss(
                model, inputs, return_outputs=return_outputs, num_items_in_batch=num_items_in_batch
            )
        if self.probe_loss_weight > 0:
            inputs[PROBE_TASK_KWARG] = meta["task_index"]
        outputs = model(**inputs)
        if self.verdict_loss_weight != 1.0:
            loss = verdict_weighted_loss(outputs.logits, outputs.labels, self.verdict_loss_weight)
        else:
            loss = outputs.loss
        if self.probe_loss_weight > 0:
            logits = outputs["probe_logits"]
            probe_loss = nn.functional.binary_cross_entropy_with_logits(
                logits, meta["class_label"].to(logits).float()
            )
            task_loss = task_classifier_loss(outputs.connector_output, meta["task_index"])
            if task_loss is not None:
                probe_loss = probe_loss + task_loss
            loss = loss + self.probe_loss_weight * probe_loss
        return (loss, outputs) if return_outputs else loss

    def detach_label_probe(self) -> None:
        """Remove the joint probe from the model (the model is then the backbone + connector again)."""
        for handle in self._probe_hooks:
            handle.remove()
        self._probe_hooks = []
        if hasattr(self.model, "label_probe"):
            del self.model.label_probe

    def floating_point_ops(self, inputs: dict[str, Any]) -> int:
        """Rough training FLOPs of a batch, `6 * tokens * parameters` (the Trainer's estimate, all parameters)."""
        tokens = inputs["input_ids"].numel() if "input_ids" in inputs else 0
        return 6 * tokens * sum(p.numel() for p in self.model.parameters())

    def prediction_step(
        self,
        model: nn.Module,
        inputs: dict[str, Any],
        prediction_loss_only: bool,
        ignore_keys: list[str] | None = None,
    ) -> tuple[torch.Tensor | None, torch.Tensor | None, torch.Tensor | None]:
        inputs = self._prepare_inputs(inputs)
        meta = {k: inputs.pop(k) for k in METADATA_KEYS if k in inputs}
        if self.probe_loss_weight > 0 and "task_index" in meta:
            inputs[PROBE_TASK_KWARG] = meta["task_index"]
        # float32 logits, as the test evaluation scores them: bfloat16 ones tie the verdict margins
        with (
            torch.no_grad(),
            self.compute_loss_context_manager(),
            vocabulary_projection_in_float32(self.model),
        ):
            outputs = model(**inputs)
        loss = outputs.loss.detach().mean()
        if prediction_loss_only or self.candidate_token_ids is None or "task_index" not in meta:
            return loss, None, None
        candidates = self.candidate_token_ids.to(meta["task_index"].device)[meta["task_index"]]
        scores = first_token_class_scores(outputs.logits, outputs.labels, candidates)
        if self.probe_loss_weight > 0:
            probe_logit = outputs["probe_logits"]
            scores = torch.cat([scores, probe_logit.to(scores).unsqueeze(1)], dim=1)  # [B, 3]
        return loss, scores, torch.stack([meta["task_index"], meta["class_label"]], dim=-1)

    # ---- complete-before-visible checkpoints ------------------------------------------------------------
    def _get_output_dir(self, trial: Any) -> str:
        run_dir = super()._get_output_dir(trial)
        # while a checkpoint is written, the Trainer's `run_dir/checkpoint-N` lands in the staging folder
        return os.path.join(run_dir, STAGING_DIR) if getattr(self, "_staging_checkpoint", False) else run_dir

    def _save_checkpoint(self, model: nn.Module, trial: Any) -> None:
        """The Trainer's checkpoint, written into `STAGING_DIR/checkpoint-N`, then renamed into `output_dir`.

        A kill at any point leaves every visible `checkpoint-*` complete (`checkpoint_problem`). With
        `push_to_hub` the stock in-place save runs (the Hub upload reads the folder it was written to); `last`
        still resolves to the newest complete checkpoint then.
        """
        if self.args.push_to_hub:
            super()._save_checkpoint(model, trial)
            return
        run_dir = super()._get_output_dir(trial)
        staging_root = os.path.join(run_dir, STAGING_DIR)
        name = f"{PREFIX_CHECKPOINT_DIR}-{self.state.global_step}"
        staged, final = os.path.join(staging_root, name), os.path.join(run_dir, name)
        if self.args.should_save:
            shutil.rmtree(staging_root, ignore_errors=True)  # what a killed run left half-written
        self.accelerator.wait_for_everyone()  # every process writes its RNG state into the fresh folder
        self._staging_checkpoint = True
        try:
            super()._save_checkpoint(model, trial)  # its rotation sees only the staged folder: a no-op
        finally:
            self._staging_checkpoint = False
        self.accelerator.wait_for_everyone()
        best = self.state.best_model_checkpoint
        best_was_staged = best is not None and os.path.abspath(os.path.dirname(best)) == os.path.abspath(
            staging_root
        )
        if best_was_staged:
            # the Trainer recorded the staged path (on every process); record where the checkpoint will be
            self.state.best_model_checkpoint = os.path.join(run_dir, os.path.basename(best))
        if self.args.should_save:
            if best_was_staged:
                self.state.save_to_json(os.path.join(staged, TRAINER_STATE_NAME))
            _move_into_place(staged, final)
            # by step, not by modification time as the Trainer does: a folder a kill left half-deleted by an
            # earlier rotation has a new mtime, and would be kept as "most recent" in place of a complete one
            limit = self.args.save_total_limit
            rotate_checkpoints(run_dir, limit, self.state.best_model_checkpoint, use_mtime=False)
            try:
                os.rmdir(staging_root)
            except OSError:
                pass
        self.accelerator.wait_for_everyone()  # no process reads checkpoint-N before it is in place

    # ---- connector-only checkpoints ---------------------------------------------------------------------
    def _save(
        self, output_dir: str | None = None, state_dict: Mapping[str, torch.Tensor] | None = None
    ) -> None:
        output_dir = output_dir if output_dir is not None else self.args.output_dir
        if not self.args.should_save:
            return
        os.makedirs(output_dir, exist_ok=True)
        unwrapped = self.accelerator.unwrap_model(self.model)
        connector, prefix = find_connector(unwrapped)
        connector_state = None
        if state_dict is not None:
            # FSDP / DeepSpeed hand over a gathered full state dict: keep the connector's entries only.
            connector_state = {k[len(prefix) :]: v for k, v in state_dict.items() if k.startswith(prefix)}
            if not connector_state:
                connector_state = None
        # The wrapper's save_pretrained writes the connector only and records the backbone's name.
        extra = {"state_dict": connector_state} if connector_state is not None else {}
        unwrapped.save_pretrained(output_dir, **extra)

    def _save_optimizer_and_scheduler(self, output_dir: str) -> None:
        """As the Trainer's, except that DeepSpeed's checkpoint leaves the frozen backbone's weights out.

        (Without this, `deepspeed.save_checkpoint` writes the whole frozen LLM into every checkpoint.) With joint
        training it also writes the probe: this runs for training checkpoints only, never for the connector folder.
        """
        if self.probe_loss_weight > 0 and self.args.should_save:
            probe = self.accelerator.unwrap_model(self.model).label_probe
            torch.save(probe.state_dict(), os.path.join(output_dir, PROBE_STATE_FILE))
        save_checkpoint = getattr(self.model_wrapped, "save_checkpoint", None)
        if self.is_deepspeed_enabled and save_checkpoint is not None:
            if "exclude_frozen_parameters" in inspect.signature(save_checkpoint).parameters:
                from accelerate.utils import DeepSpeedSchedulerWrapper  # exists only with deepspeed installed

                save_checkpoint(output_dir, exclude_frozen_parameters=True)
                if self.args.should_save and not isinstance(self.lr_scheduler, DeepSpeedSchedulerWrapper):
                    torch.save(self.lr_scheduler.state_dict(), os.path.join(output_dir, SCHEDULER_NAME))
                return
        super()._save_optimizer_and_scheduler(output_dir)

    def _load_from_checkpoint(self, resume_from_checkpoint: str, model: nn.Module | None = None) -> None:
        unwrapped = self.accelerator.unwrap_model(model if model is not None else self.model)
        load_connector_weights(unwrapped, resume_from_checkpoint)
        self._load_probe(unwrapped, resume_from_checkpoint)

    def _load_best_model(self) -> None:
        unwrapped = self.accelerator.unwrap_model(self.model)
        load_connector_weights(unwrapped, self.state.best_model_checkpoint)
        self._load_probe(unwrapped, self.state.best_model_checkpoint)

    def _load_probe(self, unwrapped: nn.Module, folder: str) -> None:
        """Restore the joint probe of a checkpoint, so it matches the connector loaded with it."""
        probe_file = os.path.join(folder, PROBE_STATE_FILE)
        if self.probe_loss_weight > 0 and os.path.isfile(probe_file):
            state = torch.load(probe_file, map_location="cpu", weights_only=True)
            unwrapped.label_probe.load_state_dict(state)
