"""Trained connectors on one split's questions of one task, by evidence stratum: their LLM's and readout's figures.

    python examples/analysis/validation_strata.py DATASET CONNECTOR [CONNECTOR ...] [--split validation]
        [--task blockage] [--cache camera+lidar] [--preset benchmark]

Each CONNECTOR is a folder written by `bev-connector train` (an experiment's `runs/<system>/connector`). The frozen
backbone is loaded once, as the experiment runner loads it for `--preset`. For every connector it prints one JSON
line per decoding (`likelihood`: the LLM's answer; `readout`: the connector's own verdict, where it has a readout
token) and stratum (`ego_visible`, `helper_only`, `nobody`): balanced accuracy, ROC AUC, the question count and
the positives. Run on the validation split, it asks whether a connector that misses the helper-only questions on
test could have been told apart before the test split was read.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

from bev_connector.data.dataset import load_samples
from bev_connector.eval.evaluate import evaluate_connector
from bev_connector.eval.metrics import breakdown, with_sample_fields
from bev_connector.eval.references import sample_fields
from bev_connector.experiments.runner import ExperimentRunner
from bev_connector.tasks import TASKS


def stratum_figures(records, fields: dict[str, dict[str, str | None]], task: str) -> dict[str, dict[str, float]]:
    """`{stratum: {"balanced_accuracy", "auc", "n", "positives"}}` of a connector's records of `task`, the strata
    from `fields` (`sample_fields`), the figures those of every report (`metrics.breakdown`)."""
    by_stratum = breakdown(with_sample_fields(records, fields), key=lambda record: record.stratum)
    return {
        stratum: {
            "balanced_accuracy": figures[task]["balanced_accuracy"],
            "auc": figures[task]["auc"],
            "n": figures[task]["support"],
            "positives": figures[task]["positives"],
        }
        for stratum, figures in by_stratum.items()
        if task in figures
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("dataset", help="the simulated dataset folder the connectors were trained on")
    parser.add_argument("connectors", nargs="+", help="connector folders (runs/<system>/connector)")
    parser.add_argument("--split", default="validation", help="split to score (default: %(default)s)")
    parser.add_argument("--task", default="blockage", choices=TASKS, help="task to score (default: %(default)s)")
    parser.add_argument("--cache", default="camera+lidar", help="feature cache name (default: %(default)s)")
    parser.add_argument("--preset", default="benchmark", help="experiment preset whose backbone the connectors "
                        "were trained on (default: %(default)s)")  # fmt: skip
    args = parser.parse_args(argv)

    samples = load_samples(args.dataset, args.split)
    if "stratum" not in samples.column_names:
        parser.error(f"{args.dataset}: the {args.split} samples have no `stratum` column (simulate it again)")
    ids = [sample_id for sample_id, task in zip(samples["sample_id"], samples["task"], strict=True) if task == args.task]
    fields = sample_fields(args.dataset, args.split)
    with tempfile.TemporaryDirectory() as scratch:  # the runner only lends its backbone loading here
        backbone, tokenizer = ExperimentRunner(args.preset, scratch, args.dataset, progress=False).backbone()
    for connector in args.connectors:
        config = json.loads((Path(connector) / "config.json").read_text())
        decodings = ["likelihood"] + (["readout"] if config.get("use_readout_token") else [])
        result = evaluate_connector(
            connector, args.dataset, backbone, tokenizer, split=args.split, cache_name=args.cache,
            decodings=decodings, sample_ids=ids, progress=False,
        )  # fmt: skip
        for decoding in decodings:
            for stratum, figures in stratum_figures(result[decoding]["records"], fields, args.task).items():
                line = {"connector": connector, "split": args.split, "task": args.task, "decoding": decoding,
                        "stratum": stratum, **figures}  # fmt: skip
                print(json.dumps(line), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
