"""Runs of one preset at several seeds, side by side: one row per `results.json`, then the mean and the spread.

    python -m bev_connector.experiments.seeds results/benchmark/seed*/results.json
    python -m bev_connector.experiments.seeds OUT/seed*/results.json --task los --stratum ego_visible

Each row shows the training and encoder seeds, each system's balanced accuracy on one task within one evidence
stratum (default: blockage where only a helper saw the blocker), the same for the two connectors' own readout
verdicts (no LLM) and the two LLMs' ROC AUC there (their margins' ranking, whatever the threshold), the paired
differences of BEV injection against
the ego-only LLM and against itself with its helpers dropped on the same questions, and each system's macro-average
accuracy over every test question. The spread between seeds is what a single run's interval does not show.

Runs of different recipes (the training flags of BEV injection's recorded command, the seeds, folders and cache's
encoder seed aside) are never averaged together: each recipe gets its own rows and `mean ± SD` row, headed by the
flags it does not share with every other run given.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import statistics
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from ..tasks import STRATA, TASKS
from .report import SYSTEM_TITLES

SYSTEMS = ("bev_injection", "ego_llm_img_lidar", "bev_injection_helpers_dropped")
PAIRS = ("bev_injection - ego_llm_img_lidar", "bev_injection - bev_injection_helpers_dropped")
# the connectors' own verdicts (the readout logit, no LLM): a seed whose LLM ignored its verdict token shows here
READOUTS = ("bev_injection", "ego_llm_img_lidar")
# flags of the recorded training command that name a run, not its recipe
_RUN_FLAGS = frozenset({"seed", "output_dir", "dataset_dir", "disable_tqdm", "resume_from_checkpoint"})


def _evaluation(results: Mapping[str, Any], system: str, decoding: str = "likelihood") -> Mapping[str, Any] | None:
    evaluations = results.get("systems", {}).get(system, {}).get("evaluations", {})
    if decoding != "likelihood":
        return evaluations.get(decoding)
    return evaluations.get("likelihood") or next(iter(evaluations.values()), None)


def _stratum_figure(
    evaluation: Mapping[str, Any] | None, stratum: str, task: str, metric: str = "balanced_accuracy"
) -> float | None:
    return (evaluation or {}).get("by_stratum", {}).get(stratum, {}).get(task, {}).get(metric)


def seed_row(results: Mapping[str, Any], task: str = "blockage", stratum: str = "helper_only") -> dict[str, Any]:
    """The figures of one run (fractions; `None` where a system or pair is missing)."""
    seeds = results.get("seeds", {})
    row: dict[str, Any] = {"seed": seeds.get("training"), "encoder_seed": seeds.get("encoder")}
    for system in SYSTEMS:
        evaluation = _evaluation(results, system)
        row[system] = _stratum_figure(evaluation, stratum, task)
        overall = (evaluation or {}).get("metrics", {}).get("overall", {})
        row[f"{system}/macro"] = overall.get("macro_accuracy")
    for system in READOUTS:
        row[f"{system}/readout"] = _stratum_figure(_evaluation(results, system, "readout"), stratum, task)
        row[f"{system}/auc"] = _stratum_figure(_evaluation(results, system), stratum, task, "auc")
    for pair in PAIRS:
        entry = results.get("paired", {}).get(pair, {})
        row[pair] = entry.get("by_stratum", {}).get(stratum, {}).get(task, {}).get("balanced_accuracy")
    return row


def recipe_flags(results: Mapping[str, Any]) -> dict[str, str]:
    """BEV injection's training flags as recorded in `results["commands"]`, without those that name the run
    (seed, folders) and without the encoder seed in the cache's name (varied within a recipe, as the seed is)."""
    command = results.get("commands", {}).get("train", {}).get("bev_injection", "")
    flags = {}
    for part in command.split(" --")[1:]:
        key, _, value = part.partition(" ")
        if key not in _RUN_FLAGS:
            flags[key] = re.sub(r"-encoder-seed\d+$", "", value.strip())
    return flags


def _recipe_groups(runs: Sequence[Mapping[str, Any]]) -> list[tuple[str, list[Mapping[str, Any]]]]:
    """The runs grouped by recipe, each group named by the flags that set it apart ("" when all runs share one)."""
    flags = [recipe_flags(run) for run in runs]
    shared = set.intersection(*(set(f.items()) for f in flags)) if flags else set()
    groups: dict[str, list[Mapping[str, Any]]] = {}
    for run, own in zip(runs, flags, strict=True):
        name = ", ".join(f"{k}={v}" for k, v in sorted(set(own.items()) - shared))
        groups.setdefault(name, []).append(run)
    return sorted(groups.items())


def _defined(value: float | None) -> bool:
    return value is not None and not math.isnan(float(value))


def _percent(value: float | None) -> str:
    return f"{100 * value:.1f}" if _defined(value) else "-"


def _difference(figure: Mapping[str, Any] | None) -> str:
    if not figure:
        return "-"
    low, high = figure["interval"]
    return f"{100 * figure['difference']:+.1f} [{100 * low:+.1f}, {100 * high:+.1f}]"


def _mean_sd(values: Sequence[float | None], signed: bool = False) -> str:
    present = [float(v) for v in values if _defined(v)]
    if not present:
        return "-"
    mean = f"{100 * statistics.mean(present):{'+' if signed else ''}.1f}"
    return mean if len(present) == 1 else f"{mean} ± {100 * statistics.stdev(present):.1f}"


def format_seed_table(
    runs: Sequence[Mapping[str, Any]], task: str = "blockage", stratum: str = "helper_only"
) -> str:
    """Markdown: one row per run, sorted by (encoder seed, seed), then `mean ± SD` over the runs (sample SD); one
    such block per recipe, headed by a row naming the recipe's own flags where the runs differ in recipe."""
    titles = [SYSTEM_TITLES.get(system, system) for system in SYSTEMS]
    readouts = [f"{SYSTEM_TITLES.get(system, system)} readout" for system in READOUTS]
    header = ["seed", "encoder seed", *(f"{t}, {task} bal-acc ({stratum})" for t in titles + readouts),
              *(f"{SYSTEM_TITLES.get(s, s)}, {task} AUC ({stratum})" for s in READOUTS),
              *(f"{' - '.join(SYSTEM_TITLES.get(s, s) for s in pair.split(' - '))} [95% CI]" for pair in PAIRS),
              *(f"{t}, macro acc" for t in titles)]  # fmt: skip
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    groups = _recipe_groups(runs)
    for recipe, members in groups:
        if len(groups) > 1:
            lines.append("| " + " | ".join([f"**{recipe or '(no flags of its own)'}**"] + [""] * (len(header) - 1)) + " |")
        lines += _group_lines(members, task, stratum)
    return "\n".join(lines)


def _group_lines(runs: Sequence[Mapping[str, Any]], task: str, stratum: str) -> list[str]:
    rows = sorted((seed_row(r, task, stratum) for r in runs), key=lambda r: (r["encoder_seed"] or 0, r["seed"] or 0))
    lines = []
    for row in rows:
        cells = [str(row["seed"]), str(row["encoder_seed"]), *(_percent(row[s]) for s in SYSTEMS),
                 *(_percent(row[f"{s}/readout"]) for s in READOUTS), *(_percent(row[f"{s}/auc"]) for s in READOUTS),
                 *(_difference(row[p]) for p in PAIRS), *(_percent(row[f"{s}/macro"]) for s in SYSTEMS)]  # fmt: skip
        lines.append("| " + " | ".join(cells) + " |")
    differences = {p: [row[p]["difference"] if row[p] else None for row in rows] for p in PAIRS}
    summary = [f"mean ± SD ({len(rows)} runs)", "", *(_mean_sd([row[s] for row in rows]) for s in SYSTEMS),
               *(_mean_sd([row[f"{s}/readout"] for row in rows]) for s in READOUTS),
               *(_mean_sd([row[f"{s}/auc"] for row in rows]) for s in READOUTS),
               *(_mean_sd(differences[p], signed=True) for p in PAIRS), *(_mean_sd([row[f"{s}/macro"] for row in rows]) for s in SYSTEMS)]  # fmt: skip
    lines.append("| " + " | ".join(summary) + " |")
    return lines


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("results", nargs="+", help="results.json files of `bev-connector experiments` runs")
    parser.add_argument("--task", choices=TASKS, default="blockage", help="task of the stratum columns")
    parser.add_argument("--stratum", choices=STRATA, default="helper_only", help="evidence stratum of those columns")
    args = parser.parse_args(argv)
    runs = []
    for name in args.results:
        path = Path(name)
        if not path.is_file():
            parser.error(f"results: {path} is not a file (expected the results.json of an experiments run)")
        runs.append(json.loads(path.read_text()))
    print(format_seed_table(runs, args.task, args.stratum))
    return 0


if __name__ == "__main__":
    sys.exit(main())
