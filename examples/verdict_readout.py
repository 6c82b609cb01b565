"""How a trained connector's LLM reads each task, on validation and on training data.

    python examples/verdict_readout.py --connector DIR [--splits validation,train] [--train-stride 5] \
        -- RECIPE FLAGS

The recipe flags are those of `recipes/train.py` that pick the backbone and data (`--config`, `--backbone`,
`--dataset_dir`, `--cache_name`, ...); `--connector DIR` is the trained connector (a `save_pretrained` folder
or a checkpoint). For each split and task one JSON line gives the LLM's verdict accuracy (the first answer token,
"Yes" against "No", as `ConnectorTrainer` scores it), the ROC AUC of its margin `log p(Yes) - log p(No)`, the
share of "Yes" verdicts and the majority rate. On the training split every `--train-stride`-th sample is read.

An AUC well above 0.5 on training data and near 0.5 on validation says the LLM's reading of that task fitted the
training episodes and does not carry over, even where a label probe on the same tokens does.
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch
from torch.utils.data import DataLoader, Subset

from bev_connector.data.collator import METADATA_KEYS, BevDataCollator
from bev_connector.eval.metrics import TASKS, roc_auc
from bev_connector.recipe_args import parse_recipe_args
from bev_connector.training import first_token_class_scores
from bev_connector.training_recipe import prepare_run


def verdict_margins(model, dataset, collator, batch_size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`(task index [N], label [N], margin log p(class 1) - log p(class 0) [N])` over `dataset`."""
    candidates = (
        dataset.dataset.class_first_tokens() if isinstance(dataset, Subset) else dataset.class_first_tokens()
    )
    tasks, labels, margins = [], [], []
    with torch.no_grad():
        for batch in DataLoader(dataset, batch_size=batch_size, collate_fn=collator):
            meta = {key: batch.pop(key) for key in METADATA_KEYS if key in batch}
            outputs = model(**batch)
            scores = first_token_class_scores(outputs.logits, outputs.labels, candidates[meta["task_index"]])
            tasks.append(meta["task_index"].numpy())
            labels.append(meta["class_label"].numpy())
            margins.append((scores[:, 1] - scores[:, 0]).numpy())
    return np.concatenate(tasks), np.concatenate(labels), np.concatenate(margins)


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
    recipe_argv = [a for a in recipe_argv if a != "--"]
    for split in args.splits.split(","):
        model_args, data_args, connector_args, training_args = parse_recipe_args(
            [
                *recipe_argv,
                "--connector_path",
                args.connector,
                "--eval_split",
                split,
                "--max_eval_samples",
                "1000000",
            ]
        )
        model, tokenizer, datasets = prepare_run(model_args, data_args, connector_args, training_args.seed)
        model.eval()
        dataset = datasets["eval"]
        if split == data_args.train_split:
            dataset = Subset(dataset, list(range(0, len(dataset), args.train_stride)))
        collator = BevDataCollator(pad_token_id=int(tokenizer.pad_token_id), keep_metadata=True)
        task_index, label, margin = verdict_margins(model, dataset, collator, args.batch_size)
        for index, task in enumerate(TASKS):
            rows = (task_index == index) & np.isfinite(margin)
            if not rows.any():
                continue
            truth, said_yes = label[rows], margin[rows] > 0
            row = {
                "split": split,
                "task": task,
                "n": int(rows.sum()),
                "accuracy": round(float((said_yes == truth).mean()), 4),
                "auc": round(roc_auc(truth, margin[rows]), 4),
                "yes_rate": round(float(said_yes.mean()), 4),
                "majority": round(float(max(truth.mean(), 1.0 - truth.mean())), 4),
            }
            print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
