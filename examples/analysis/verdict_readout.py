"""How a trained connector's LLM reads each task, on validation and on training data.

    python examples/analysis/verdict_readout.py --connector DIR [--splits validation,train] [--train-stride 5] \
        -- RECIPE FLAGS

The recipe flags are those of `recipes/train.py` that pick the backbone and data (`--config`, `--backbone`,
`--dataset_dir`, `--cache_name`, ...); `--connector DIR` is the trained connector (a `save_pretrained` folder
or a checkpoint). For each split and task one JSON line gives the LLM's verdict accuracy (the first answer token,
"Yes" against "No", as `ConnectorTrainer` scores it), the ROC AUC of its margin `log p(Yes) - log p(No)`, the
share of "Yes" verdicts and the majority rate; for a connector with a readout token (`use_readout_token`) also
the accuracy and AUC of its own logit for the task, the one that token embeds. On the training split every
`--train-stride`-th sample is read.

An AUC well above 0.5 on training data and near 0.5 on validation says the LLM's reading of that task fitted the
training episodes and does not carry over, even where a label probe on the same tokens does.
"""

from __future__ import annotations

import argparse
import dataclasses
import json

import numpy as np
import torch
from torch.utils.data import DataLoader, Subset
from transformers import EvalPrediction

from bev_connector.data.collator import METADATA_KEYS
from bev_connector.eval.metrics import roc_auc
from bev_connector.tasks import TASKS
from bev_connector.training.recipe import build_datasets, prepare_readout
from bev_connector.training.trainer import build_compute_metrics, first_token_class_scores


def verdict_scores(
    model, dataset, collator, candidates, batch_size: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """`(scores [N, 2], meta [N, 2], readout [N] or None)` over `dataset`: the log-probabilities of each task's two
    first answer tokens (`candidates [num_tasks, 2]`) and `(task index, class label)`, as
    `ConnectorTrainer.prediction_step` gives them to `build_compute_metrics`, and for a connector with a readout
    token its own logit at each sample's task (what that token embeds)."""
    scores, meta, readout = [], [], []
    with torch.no_grad():
        for batch in DataLoader(dataset, batch_size=batch_size, collate_fn=collator):
            info = {key: batch.pop(key) for key in METADATA_KEYS if key in batch}
            outputs = model(**batch)
            scores.append(
                first_token_class_scores(outputs.logits, outputs.labels, candidates[info["task_index"]])
            )
            meta.append(torch.stack([info["task_index"], info["class_label"]], dim=-1))
            own = outputs.connector_output.readout_logits
            if own is not None:
                readout.append(
                    own.float().gather(1, info["task_index"].view(-1, 1).to(own.device)).squeeze(1)
                )
    own_logits = torch.cat(readout).numpy() if readout else None
    return torch.cat(scores).numpy(), torch.cat(meta).numpy(), own_logits


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--connector", required=True, help="trained connector folder (or checkpoint)")
    parser.add_argument("--splits", default="validation,train", help="splits to read (default: %(default)s)")
    parser.add_argument("--train-stride", type=int, default=5,
                        help="read every n-th training sample (default: %(default)s)")  # fmt: skip
    parser.add_argument("--batch-size", type=int, default=16, help="(default: %(default)s)")
    args, recipe_argv = parser.parse_known_args(argv)
    if args.train_stride < 1:
        parser.error(f"--train-stride must be >= 1, got {args.train_stride}")
    splits = args.splits.split(",")
    # One load of the backbone and connector; the first split is the run's evaluation split.
    model, tokenizer, datasets, collator, parsed = prepare_readout(recipe_argv, args.connector, splits[0])
    data_args, training_args = parsed[1], parsed[3]
    candidates = datasets["eval"].class_first_tokens()
    compute_metrics = build_compute_metrics(TASKS)
    for split in splits:
        if split == data_args.eval_split:
            dataset = datasets["eval"]
        elif split == data_args.train_split:
            dataset = datasets["train"]
        else:
            other = dataclasses.replace(data_args, eval_split=split)
            dataset = build_datasets(other, tokenizer, datasets["eval"].config, datasets["eval"].cache,
                                     training_args.seed)["eval"]  # fmt: skip
        if split == data_args.train_split:
            dataset = Subset(dataset, list(range(0, len(dataset), args.train_stride)))
        scores, meta, own_logits = verdict_scores(model, dataset, collator, candidates, args.batch_size)
        metrics = compute_metrics(EvalPrediction(scores, meta))
        for index, task in enumerate(TASKS):
            if f"accuracy_{task}" not in metrics:
                continue
            rows = (meta[:, 0] == index) & ~np.isnan(scores).any(axis=1)
            row = {"split": split, "task": task, "n": int(metrics[f"n_{task}"])}
            for name in ("accuracy", "auc"):
                row[name] = round(metrics.get(f"{name}_{task}", float("nan")), 4)
            row["yes_rate"] = round(float((scores[rows, 1] > scores[rows, 0]).mean()), 4)
            row["majority"] = round(metrics[f"majority_{task}"], 4)
            if own_logits is not None:
                truth = meta[meta[:, 0] == index, 1]
                own = own_logits[meta[:, 0] == index]
                row["readout_logit_accuracy"] = round(float(((own > 0) == truth).mean()), 4)
                row["readout_logit_auc"] = round(roc_auc(truth, own), 4)
            print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
