"""Stage-1 alignment alone: how well a connector's tokens hold each label, on training and validation data.

    python examples/analysis/alignment_probe.py --steps 100,100,200 [--schedule cosine] -- RECIPE FLAGS

The recipe flags are those of `recipes/train.py` (`--config`, `--alignment_learning_rate`, `--dataset_dir`,
`--cache_name`, `--probe_head shared`, any `BevConnectorConfig` field such as `--helper_fusion max` or
`--use_helpers False`, `--max_eval_samples`, ...).
The connector and one `LabelProbe` are aligned without the LLM (`bev_connector.training.probe_training.align_connector`) for
each chunk of `--steps` in turn; after each chunk one JSON line gives the probe's accuracy per task on the
validation split and on every fifth training sample. A gap between the two says the connector fits the training
episodes rather than the labels. No checkpoint is written.
"""

from __future__ import annotations

import argparse
import json
import time

import torch

from bev_connector.data.collator import BevDataCollator
from bev_connector.tasks import TASKS
from bev_connector.training.arguments import parse_recipe_args
from bev_connector.training.probe_training import (
    ALIGNMENT_SCHEDULES,
    LabelProbe,
    align_connector,
    probe_accuracy,
)
from bev_connector.training.recipe import prepare_run
from bev_connector.training.trainer import find_connector


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--steps", default="100,100,200", help="alignment steps per chunk (default: %(default)s)"
    )
    parser.add_argument("--schedule", default="cosine", choices=ALIGNMENT_SCHEDULES,
                        help="learning-rate schedule within each chunk (default: %(default)s)")  # fmt: skip
    args, recipe_argv = parser.parse_known_args(argv)
    try:
        chunks = [int(s) for s in args.steps.split(",")]
    except ValueError:
        chunks = []
    if not chunks or min(chunks) <= 0:
        parser.error(f"--steps must be positive integers separated by commas, got {args.steps!r}")
    model_args, data_args, connector_args, training_args = parse_recipe_args(
        [a for a in recipe_argv if a != "--"]
    )
    model, tokenizer, datasets = prepare_run(model_args, data_args, connector_args, training_args.seed)
    config = find_connector(model)[0].config
    collator = BevDataCollator(pad_token_id=int(tokenizer.pad_token_id), keep_metadata=True)
    torch.manual_seed(training_args.seed)
    probe = LabelProbe(config, len(TASKS), head=training_args.probe_head)
    train_subset = torch.utils.data.Subset(datasets["train"], list(range(0, len(datasets["train"]), 5)))
    done = 0
    for chunk in chunks:
        start = time.perf_counter()
        align_connector(
            model, datasets["train"], collator, steps=chunk, tasks=TASKS, learning_rate=training_args.alignment_learning_rate,
            batch_size=training_args.per_device_train_batch_size, seed=done, probe=probe, schedule=args.schedule,
        )  # fmt: skip
        done += chunk
        row = {
            "steps": done,
            "validation": probe_accuracy(model, probe, datasets["eval"], collator, 16, TASKS),
            "train_subset": probe_accuracy(model, probe, train_subset, collator, 16, TASKS),
            "seconds": round(time.perf_counter() - start),
        }
        print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
