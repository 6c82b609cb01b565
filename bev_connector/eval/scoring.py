"""Decode a BEV-injected model's answers in two ways: candidate log-likelihood and parsed free generation.

- **Likelihood**: for every sample, each candidate verdict of its task (`CANDIDATE_ANSWERS[task]`, e.g.
  `{1: "Yes", 0: "No"}`) is appended to the prompt, and the sum of the log-probabilities of its tokens under the
  model (connector tokens injected) is its score; the best-scoring candidate is the prediction. When every
  candidate of a task is a single token, one forward pass of the prompt scores them all (the same numbers).
  It always yields a label, so it measures what the model knows even when its free text is malformed. The
  scored logits are projected in float32 even for a bfloat16 backbone
  (`backbones.vocabulary_projection_in_float32`): bfloat16 logits would put the Yes / No margins on a grid of
  eighths, with exact ties.
- **Generation**: greedy decoding from the prompt, parsed with `parse_answer(task, text)`; an answer the parser
  cannot read is `None` (counted wrong by the metrics). It measures what a user of `generate()` gets.

Both take *items* of `BevInstructionDataset` (the dicts `BevDataCollator` collates: `input_ids` = prompt + answer,
`prompt_length`, `instruction_input_ids`, `bev [A, T, C, H, W]`, `poses [A, T, 6]`, `agent_mask [A]`, `task`, ...).
Only the prompt part of `input_ids` is used; the stored answer is never shown to the model.

Batches are left-padded (what `generate()` needs); for the likelihood, the candidate tokens are the labels and the
wrapper's assembled labels say which output position predicts which of them, whatever the injection layout.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn
from tqdm.auto import tqdm

from ..backbones.introspection import takes_logits_to_keep, vocabulary_projection_in_float32
from ..data.collator import stack_rsu_positions
from ..tasks import IGNORE_INDEX


@dataclass
class DecodedAnswer:
    """One sample's answer under one decoding.

    Attributes:
        sample_id: the sample.
        prediction: decoded label (0 / 1), or `None` if generation could not be parsed.
        scores: likelihood decoding: `{label: summed log-probability}` of each candidate; empty for generation.
        text: generation: the generated text; likelihood: the winning candidate's text.
    """

    sample_id: str
    prediction: int | None
    scores: dict[int, float]
    text: str


def _left_pad(rows: Sequence[Sequence[int]], value: int) -> torch.Tensor:
    width = max(len(row) for row in rows)
    return torch.tensor([[value] * (width - len(row)) + list(row) for row in rows], dtype=torch.long)


def _right_pad(rows: Sequence[Sequence[int]], value: int) -> torch.Tensor:
    width = max(len(row) for row in rows)
    return torch.tensor([list(row) + [value] * (width - len(row)) for row in rows], dtype=torch.long)


def prompt_ids(item: Mapping[str, Any]) -> list[int]:
    """The prompt tokens of a dataset item (its `input_ids` without the stored answer)."""
    ids = torch.as_tensor(item["input_ids"]).tolist()
    length = int(item["prompt_length"])
    if not 0 < length <= len(ids):
        raise ValueError(
            f"item {item.get('sample_id', '?')}: prompt_length={length} outside input_ids of {len(ids)}"
        )
    return ids[:length]


def build_batch(
    items: Sequence[Mapping[str, Any]],
    continuations: Sequence[Sequence[int]],
    pad_token_id: int,
    device: torch.device | str = "cpu",
) -> dict[str, torch.Tensor]:
    """Model inputs for `prompt(item) + continuation` per row, left-padded.

    Returns `input_ids`, `attention_mask` `[B, S]`, `instruction_input_ids`, `instruction_attention_mask`
    `[B, L_i]` (right-padded, as the collator does), `bev [B, A, T, C, H, W]`, `poses [B, A, T, 6]`,
    `agent_mask [B, A]` and, when the items carry it, `rsu_position [B, 3]`.
    """
    if len(items) != len(continuations):
        raise ValueError(f"build_batch: {len(items)} items but {len(continuations)} continuations")
    rows = [prompt_ids(item) + list(extra) for item, extra in zip(items, continuations, strict=True)]
    instructions = [torch.as_tensor(item["instruction_input_ids"]).tolist() for item in items]
    batch = {
        "input_ids": _left_pad(rows, pad_token_id),
        "attention_mask": _left_pad([[1] * len(row) for row in rows], 0),
        "instruction_input_ids": _right_pad(instructions, pad_token_id),
        "instruction_attention_mask": _right_pad([[1] * len(row) for row in instructions], 0),
        "bev": torch.stack([torch.as_tensor(item["bev"]).float() for item in items]),
        "poses": torch.stack([torch.as_tensor(item["poses"]).float() for item in items]),
        "agent_mask": torch.stack([torch.as_tensor(item["agent_mask"]).bool() for item in items]),
        **stack_rsu_positions(items),
    }
    return {key: value.to(device) for key, value in batch.items()}


def _model_device(model: nn.Module) -> torch.device:
    return next(p.device for p in model.parameters())


@torch.no_grad()
def continuation_log_likelihoods(
    model: nn.Module,
    items: Sequence[Mapping[str, Any]],
    continuations: Sequence[Sequence[int]],
    pad_token_id: int,
) -> torch.Tensor:
    """Sum of the log-probabilities of each row's `continuation` tokens after its prompt (+ injected tokens).

    The continuation is passed as `labels` (`-100` on the prompt), and the model's assembled labels
    (`BevInjectedOutput.labels`, aligned with its logits) say which output predicts which token, whatever the
    injection layout. Returns `[B]` float32. Every continuation must hold at least one token.
    """
    if any(len(extra) == 0 for extra in continuations):
        raise ValueError("continuation_log_likelihoods: every continuation needs at least one token")
    batch = build_batch(items, continuations, pad_token_id, _model_device(model))
    labels = torch.full_like(batch["input_ids"], IGNORE_INDEX)
    for row, extra in enumerate(continuations):
        labels[row, labels.shape[1] - len(extra) :] = torch.as_tensor(list(extra))
    output = model(**batch, labels=labels)
    assembled = output.labels if getattr(output, "labels", None) is not None else labels
    if assembled.shape[1] != output.logits.shape[1]:
        raise ValueError(
            f"the model's labels ({assembled.shape[1]} positions) do not align with its logits "
            f"({output.logits.shape[1]}): it must return the assembled labels of BevInjectedOutput"
        )
    targets = assembled[:, 1:]  # the token at position p is predicted by the output at p - 1
    rows, positions = torch.nonzero(targets != IGNORE_INDEX, as_tuple=True)
    step_logits = output.logits[:, :-1][rows, positions].float()  # [K, V], only where a target is scored
    token_scores = torch.log_softmax(step_logits, dim=-1).gather(1, targets[rows, positions][:, None])[:, 0]
    scores = torch.zeros(labels.shape[0], dtype=torch.float32, device=token_scores.device)
    scores.index_add_(0, rows, token_scores)
    counted = torch.bincount(rows, minlength=labels.shape[0]).cpu()
    expected = torch.as_tensor([len(extra) for extra in continuations])
    if not torch.equal(counted, expected):
        raise ValueError(
            f"scored {counted.tolist()} continuation tokens per row, expected {expected.tolist()}"
        )
    return scores.cpu()


@torch.no_grad()
def next_token_log_probs(
    model: nn.Module, items: Sequence[Mapping[str, Any]], pad_token_id: int
) -> torch.Tensor:
    """Log-probabilities `[B, V]` of the token following each item's prompt (+ injected tokens).

    The assembled sequence is left-packed, so its last position is every row's last prompt token.
    """
    batch = build_batch(items, [[] for _ in items], pad_token_id, _model_device(model))
    backbone = getattr(model, "backbone", None)
    # the vocabulary projection on the last position only (a fifth of a small LLM's FLOPs on every position)
    keep = {"logits_to_keep": 1} if backbone is not None and takes_logits_to_keep(backbone) else {}
    output = model(**batch, **keep)
    mask = getattr(output, "attention_mask", None)
    if mask is not None and not bool(mask[:, -1].all()):
        raise ValueError("the model's assembled sequence is not left-packed: its last position is padding")
    return torch.log_softmax(output.logits[:, -1].float(), dim=-1).cpu()


def candidate_token_ids(tokenizer: Any, candidates: Mapping[int, str]) -> dict[int, list[int]]:
    """Token ids of each candidate verdict, encoded like an answer (no special tokens, no EOS).

    No EOS is appended: the trained answers continue after the verdict with a reason, so an EOS right after it
    would penalise every candidate alike and only add noise.
    """
    encoded = {
        label: tokenizer(text, add_special_tokens=False)["input_ids"] for label, text in candidates.items()
    }
    for label, ids in encoded.items():
        if not ids:
            raise ValueError(
                f"candidate answer for label {label} encodes to no tokens: {candidates[label]!r}"
            )
    return encoded


class DatasetItems(Sequence):
    """A `BevInstructionDataset` as a sequence of items read on access, so a large test split never sits in
    memory at once; its `task` and `sample_id` columns are read without loading any BEV window."""

    def __init__(self, dataset: Any) -> None:
        self.dataset = dataset
        self.task = list(dataset.task)
        self.sample_id = list(dataset.sample_id)

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, index: int | slice) -> Any:
        if isinstance(index, slice):
            return [self.dataset[i] for i in range(*index.indices(len(self)))]
        return self.dataset[index]


def _tasks_of(items: Sequence[Mapping[str, Any]]) -> list[str]:
    return list(items.task) if isinstance(items, DatasetItems) else [item["task"] for item in items]


def _sample_id_of(items: Sequence[Mapping[str, Any]], index: int) -> str:
    return items.sample_id[index] if isinstance(items, DatasetItems) else items[index].get("sample_id", "?")


def _default_candidates() -> Mapping[str, Mapping[int, str]]:
    from ..tasks import CANDIDATE_ANSWERS

    return CANDIDATE_ANSWERS


def decode_by_likelihood(
    model: nn.Module,
    tokenizer: Any,
    items: Sequence[Mapping[str, Any]],
    candidates: Mapping[str, Mapping[int, str]] | None = None,
    batch_size: int = 8,
    progress: bool = True,
) -> list[DecodedAnswer]:
    """Pick, per item, the candidate verdict of its task with the highest summed log-likelihood.

    Args:
        model: a BEV-injected model (`attach(...)`), called as `model(**inputs).logits`.
        tokenizer: the backbone's tokenizer (its `pad_token_id` pads the batch).
        items: dataset items (see the module docstring); each needs `task` and `sample_id`.
        candidates: `{task: {label: verdict text}}`; defaults to `bev_connector.tasks.CANDIDATE_ANSWERS`.
        batch_size: sequences per forward pass (each item contributes one sequence per candidate).
        progress: show a tqdm bar.
    """
    candidates = candidates if candidates is not None else _default_candidates()
    encoded: dict[str, dict[int, list[int]]] = {}
    single: list[int] = []  # items whose candidates are one token each: one forward scores them all
    flat: list[tuple[int, int, list[int]]] = []  # (item index, label, continuation ids) for the others
    tasks = _tasks_of(items)
    for index, task in enumerate(tasks):
        if task not in candidates:
            raise ValueError(f"item {_sample_id_of(items, index)}: no candidate answers for task {task!r}")
        if task not in encoded:
            encoded[task] = candidate_token_ids(tokenizer, candidates[task])
        if all(len(ids) == 1 for ids in encoded[task].values()):
            single.append(index)
        else:
            flat.extend((index, label, ids) for label, ids in encoded[task].items())
    was_training = model.training
    model.eval()
    scores: list[dict[int, float]] = [{} for _ in items]
    steps = list(range(0, len(single), batch_size))
    chunks = list(range(0, len(flat), batch_size))
    bar = tqdm(total=len(steps) + len(chunks), desc="score candidates", disable=not progress)
    try:
        with vocabulary_projection_in_float32(model):
            for start in steps:
                chunk = single[start : start + batch_size]
                log_probs = next_token_log_probs(
                    model, [items[index] for index in chunk], tokenizer.pad_token_id
                )
                for row, index in enumerate(chunk):
                    for label, ids in encoded[tasks[index]].items():
                        scores[index][label] = float(log_probs[row, ids[0]])
                bar.update()
            for start in chunks:
                chunk = flat[start : start + batch_size]
                values = continuation_log_likelihoods(
                    model,
                    [items[index] for index, _, _ in chunk],
                    [ids for _, _, ids in chunk],
                    tokenizer.pad_token_id,
                )
                for (index, label, _), value in zip(chunk, values.tolist(), strict=True):
                    scores[index][label] = value
                bar.update()
    finally:
        bar.close()
        model.train(was_training)
    answers = []
    for index, item_scores in enumerate(scores):
        best = max(item_scores, key=lambda label: (item_scores[label], -label))
        answers.append(
            DecodedAnswer(
                str(_sample_id_of(items, index)), int(best), item_scores, candidates[tasks[index]][best]
            )
        )
    return answers


@torch.no_grad()
def decode_by_readout(
    model: nn.Module, items: Sequence[Mapping[str, Any]], batch_size: int = 16, progress: bool = True
) -> list[DecodedAnswer]:
    """The connector's own verdict, without the LLM: the readout token's logit of each item's task, > 0 = label 1.

    For a connector with `use_readout_token`, this is the label probe the LLM is handed as one token, so its
    accuracy beside the LLM's says how much of the LLM's answer is the probe's. Runs the connector only (and the
    instruction's embedding, which `readout_asked_task` reads). `scores` is `{0: 0.0, 1: logit}`.
    """
    if not getattr(model.config, "use_readout_token", False):
        raise ValueError("decode_by_readout needs a connector with use_readout_token=True")
    from ..tasks import TASKS

    tasks = _tasks_of(items)
    was_training = model.training
    model.eval()
    answers: list[DecodedAnswer] = []
    starts = range(0, len(items), batch_size)
    try:
        for start in tqdm(starts, desc="readout verdicts", disable=not progress):
            chunk = [items[i] for i in range(start, min(start + batch_size, len(items)))]
            batch = build_batch(chunk, [[] for _ in chunk], 0, _model_device(model))
            for key in ("input_ids", "attention_mask"):
                batch.pop(key)
            connector_output = model.connector_outputs(**batch)
            task_index = torch.as_tensor([TASKS.index(tasks[start + row]) for row in range(len(chunk))])
            logits = connector_output.readout_logits.float().cpu()
            picked = logits.gather(1, task_index.view(-1, 1)).squeeze(1).tolist()
            answers += [
                DecodedAnswer(str(_sample_id_of(items, start + row)), int(logit > 0), {0: 0.0, 1: logit}, "readout")
                for row, logit in enumerate(picked)
            ]
    finally:
        model.train(was_training)
    return answers


def _default_parser() -> Callable[[str, str], int | None]:
    from ..tasks import parse_answer

    return parse_answer


@torch.no_grad()
def decode_by_generation(
    model: nn.Module,
    tokenizer: Any,
    items: Sequence[Mapping[str, Any]],
    parse: Callable[[str, str], int | None] | None = None,
    max_new_tokens: int = 24,
    batch_size: int = 8,
    progress: bool = True,
) -> list[DecodedAnswer]:
    """Greedy generation from each item's prompt, parsed with `parse(task, text)` (default: `parse_answer`)."""
    parse = parse or _default_parser()
    was_training = model.training
    model.eval()
    answers: list[DecodedAnswer] = []
    try:
        for start in tqdm(range(0, len(items), batch_size), desc="generate answers", disable=not progress):
            chunk = items[start : start + batch_size]
            texts = generate_texts(model, tokenizer, chunk, max_new_tokens=max_new_tokens)
            for item, text in zip(chunk, texts, strict=True):
                answers.append(DecodedAnswer(str(item["sample_id"]), parse(item["task"], text), {}, text))
    finally:
        model.train(was_training)
    return answers


@torch.no_grad()
def generate_texts(
    model: nn.Module, tokenizer: Any, items: Sequence[Mapping[str, Any]], max_new_tokens: int = 24
) -> list[str]:
    """Greedy continuations (decoded text, special tokens dropped) of a batch of items' prompts."""
    batch = build_batch(items, [[] for _ in items], tokenizer.pad_token_id, _model_device(model))
    output = model.generate(
        **batch,
        max_new_tokens=max_new_tokens,
        do_sample=False,
        pad_token_id=tokenizer.pad_token_id,
        eos_token_id=tokenizer.eos_token_id,
    )
    prompt_width = batch["input_ids"].shape[1]
    # generate() returns prompt + new tokens when it was given input_ids, only the new ones from inputs_embeds.
    if output.shape[1] > prompt_width and torch.equal(
        output[:, :prompt_width].cpu(), batch["input_ids"].cpu()
    ):
        output = output[:, prompt_width:]
    return [text.strip() for text in tokenizer.batch_decode(output, skip_special_tokens=True)]
