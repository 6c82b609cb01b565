"""Which of a trained connector's injected tokens carry each task's label.

    python examples/analysis/token_probe.py --connector DIR [--eval-split validation] [--l2 0.01] -- RECIPE FLAGS

The recipe flags are those of `recipes/train.py` that pick the backbone and data (`--config`, `--backbone`,
`--dataset_dir`, `--cache_name`, ...). The connector is run (not the LLM) on the training split and on
`--eval-split`; each token group - the mean ego token `F'_ego`, the mean BEV token `F_bev`, the link token
`F_link` (with `use_link_geometry`) and all three side by side - gets one logistic-regression probe per task,
fitted on the training samples of that task and scored on the evaluation samples. One JSON line per task and
group gives the ROC AUC on the training samples it was fitted on (`fit_auc`) and on the evaluation split
(`auc`), the evaluation accuracy at logit 0 and the evaluation split's majority rate.

A label that a group's probe reads on held-out episodes is in those tokens; if the LLM's verdict
(`examples/analysis/verdict_readout.py`) still misses it, the gap lies in how the LLM reads the tokens, not in the tokens.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable

import numpy as np
import torch
from torch.utils.data import DataLoader

from bev_connector.data.collator import METADATA_KEYS
from bev_connector.eval.metrics import roc_auc
from bev_connector.tasks import TASKS
from bev_connector.training.recipe import prepare_readout


def token_groups(model, dataset, collator, batch_size: int) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
    """`({group: [N, D]}, meta [N, 2])`: the mean ego token, mean BEV token and link token of every sample
    (float32), and `(task index, class label)`."""
    groups: dict[str, list[torch.Tensor]] = {"ego": [], "bev": [], "link": []}
    meta = []
    with torch.no_grad():
        for batch in DataLoader(dataset, batch_size=batch_size, collate_fn=collator):
            info = {key: batch.pop(key) for key in METADATA_KEYS if key in batch}
            _, output = model.build_inputs(**batch)
            groups["ego"].append(output.ego_tokens.mean(1).float())
            groups["bev"].append(output.bev_tokens.mean(1).float())
            if output.link_tokens is not None:
                groups["link"].append(output.link_tokens[:, 0].float())
            meta.append(torch.stack([info["task_index"], info["class_label"]], dim=-1))
    return {name: torch.cat(rows) for name, rows in groups.items() if rows}, torch.cat(meta)


def fit_logistic_probe(
    features: torch.Tensor, labels: torch.Tensor, l2: float
) -> Callable[[torch.Tensor], torch.Tensor]:
    """An L2-regularised logistic regression on standardised `features [N, D]` and 0/1 `labels [N]` (L-BFGS);
    returns the function that maps features `[M, D]` to logits `[M]`."""
    mean, scale = features.mean(0), features.std(0) + 1e-6
    x = (features - mean) / scale
    weight = torch.zeros(x.shape[1], requires_grad=True)
    bias = torch.zeros(1, requires_grad=True)
    optimizer = torch.optim.LBFGS([weight, bias], max_iter=500, line_search_fn="strong_wolfe")

    def closure() -> torch.Tensor:
        optimizer.zero_grad()
        loss = torch.nn.functional.binary_cross_entropy_with_logits(x @ weight + bias, labels.float())
        loss = loss + l2 * weight.pow(2).sum()
        loss.backward()
        return loss

    optimizer.step(closure)
    return lambda other: (((other - mean) / scale) @ weight + bias).detach()


def _rounded(value: float) -> float | None:
    """`value` to 4 places; `None` (JSON null) for an undefined AUC."""
    return None if np.isnan(value) else round(float(value), 4)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--connector", required=True, help="trained connector folder (or checkpoint)")
    parser.add_argument("--eval-split", default="validation", help="split the probes are scored on (default: %(default)s)")
    parser.add_argument("--l2", type=float, default=0.01, help="L2 weight of the probes (default: %(default)s)")
    parser.add_argument("--batch-size", type=int, default=16, help="(default: %(default)s)")
    args, recipe_argv = parser.parse_known_args(argv)
    if not args.l2 >= 0:
        parser.error(f"--l2 must be >= 0, got {args.l2}")
    model, _, datasets, collator, _ = prepare_readout(recipe_argv, args.connector, args.eval_split)
    train, train_meta = token_groups(model, datasets["train"], collator, args.batch_size)
    held_out, held_out_meta = token_groups(model, datasets["eval"], collator, args.batch_size)
    combinations = {name: [name] for name in train} | {"all": list(train)}
    for index, task in enumerate(TASKS):
        fit_rows, score_rows = train_meta[:, 0] == index, held_out_meta[:, 0] == index
        fit_labels, score_labels = train_meta[fit_rows, 1], held_out_meta[score_rows, 1]
        if not fit_rows.any() or not score_rows.any() or fit_labels.unique().numel() < 2:
            continue  # nothing to fit or to score
        for name, parts in combinations.items():
            fit_x = torch.cat([train[part][fit_rows] for part in parts], dim=1)
            score_x = torch.cat([held_out[part][score_rows] for part in parts], dim=1)
            probe = fit_logistic_probe(fit_x, fit_labels, args.l2)
            held_out_logits = probe(score_x).numpy()
            labels = score_labels.numpy()
            row = {
                "split": args.eval_split,
                "task": task,
                "tokens": name,
                "n_fit": int(fit_rows.sum()),
                "n": int(score_rows.sum()),
                "fit_auc": _rounded(roc_auc(fit_labels.numpy(), probe(fit_x).numpy())),
                "auc": _rounded(roc_auc(labels, held_out_logits)),
                "accuracy": round(float(((held_out_logits > 0) == (labels == 1)).mean()), 4),
                "majority": round(float(max(labels.mean(), 1 - labels.mean())), 4),
            }
            print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
