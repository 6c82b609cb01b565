"""Markdown tables and PNG plots of an experiment's results, with the paper's figures beside ours.

Everything here reads the results dict the experiment runner writes to `results.json`:

```
{"systems": {name: {"kind": "llm" | "head" | "reference", "evaluations": {decoding: evaluate_records(...)}}},
 "fig3": {"mode": str, "points": [{"num_helpers": k, "decoding": str, "macro_accuracy": v, "interval": [lo,
 hi],
                                   "accuracy": {task: v}}]},
 "fig4": {"decoding": str, "systems": {name: {weather: {"macro_accuracy": v, "interval": [lo, hi],
                                                        "num_samples": n}}}},
 "paired": {"A - B": paired_bootstrap(A, B) + {"a", "b", "decoding", "by_stratum"?}},
 ...}
```

Every table carries the references (`kind: "reference"`: majorities, shortcut rules, the geometric oracle; see
`bev_connector.eval.references`) beside the systems, so a figure can be read against what a constant, a rule
on the ego's own link history and perfect perception score on the same questions. Per-weather and, when the
questions carry evidence strata, per-stratum tables follow Table I, then the paired differences of BEV
injection against the ego-only systems and the connector probes' accuracy beside their LLM's.

Figures are fractions in the results and percent in the tables. A cell reads `ours [low, high] / paper`, where
`[low, high]` is the 95 % bootstrap interval over test episodes; `-` marks a figure we did not measure.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from ..eval.metrics import PAPER_TASK_METRICS
from ..eval.prior_adjustment import PRIOR_ADJUSTED
from ..tasks import STRATA, TASKS
from .paper_numbers import FIG4, TABLE1, TABLE1_SYSTEMS, TABLE2, TABLE2_COLUMNS, TABLE2_SYSTEMS
from .paper_numbers import SYSTEM_TITLES as PAPER_SYSTEM_TITLES
from .plan import TRAINED_HELPERS_PREFIX

# the references' rows, in the order tables print them (see bev_connector.eval.references)
REFERENCE_TITLES = {
    "majority": "train majority",
    "test_majority": "test majority",
    "shortcuts": "shortcut rules",
    "oracle": "oracle (true boxes, const. velocity)",
    "oracle_ego_visible": "oracle, ego-visible objects",
    "oracle_shared_visible": "oracle, objects seen by ego or helpers",
}
# systems the paper has no column for, printed after its columns in Table I
EXTRA_SYSTEM_TITLES = {
    "collaborative_lstm": "collaborative LSTM (fused helpers)",
    "lm_loss_only": "BEV injection, LM loss only (paper recipe)",
    "bev_injection_helpers_dropped": "BEV injection, helpers dropped",
    "bev_injection_prior_adjusted": "BEV injection, prior-adjusted verdict",
    "ego_llm_img_lidar_prior_adjusted": "ego LLM Img+LiDAR, prior-adjusted verdict",
    "bev_injection_helpers_dropped_prior_adjusted": "BEV injection, helpers dropped, prior-adjusted verdict",
}
# Fig. 4's noon-trained twins: named in every table, but not Table I's columns (they answer another question)
FIG4_SYSTEM_TITLES = {
    "fig4_bev_injection": "BEV injection, noon-trained (Fig. 4)",
    "fig4_ego_llm_img_lidar": "ego LLM Img+LiDAR, noon-trained (Fig. 4)",
}
SYSTEM_TITLES = {**PAPER_SYSTEM_TITLES, **EXTRA_SYSTEM_TITLES, **FIG4_SYSTEM_TITLES, **REFERENCE_TITLES}
# `<system>_readout`: that connector's readout verdict, scored without its LLM
READOUT_SUFFIX = "_readout"
STRATUM_ORDER = STRATA


def system_title(name: str) -> str:
    """A system's printed name; `<system>_readout` (its connector's readout verdict) named after its system."""
    if name in SYSTEM_TITLES:
        return SYSTEM_TITLES[name]
    count = name.removeprefix(TRAINED_HELPERS_PREFIX)
    if count != name and count.isdigit():
        return f"BEV injection trained with {count} helpers (Fig. 3)"
    base = name.removesuffix(READOUT_SUFFIX)
    if base != name and base in SYSTEM_TITLES:
        return f"{SYSTEM_TITLES[base]}'s readout verdict (no LLM)"
    return name


TASK_TITLES = {
    "los": "LoS/NLoS",
    "availability": "availability",
    "blockage": "blockage",
    "overall": "macro-avg",
}
METRIC_TITLES = {
    "accuracy": "acc",
    "macro_f1": "macro-F1",
    "f1": "F1",
    "precision": "precision",
    "recall": "recall",
    "macro_accuracy": "acc",
    "auc": "AUC",
    "balanced_accuracy": "bal-acc",
}


def _percent(value: float | None) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    return f"{100.0 * value:.1f}"


def cell(evaluation: Mapping[str, Any] | None, task: str, metric: str, paper: float | None) -> str:
    """`ours [low, high] / paper` for one figure of one system's evaluation (`evaluate_records` output)."""
    ours = "-"
    if evaluation is not None:
        value = evaluation["metrics"].get(task, {}).get(metric)
        ours = _percent(value)
        bounds = evaluation.get("intervals", {}).get(task, {}).get(metric)
        if ours != "-" and bounds is not None and not any(math.isnan(b) for b in bounds):
            ours += f" [{_percent(bounds[0])}, {_percent(bounds[1])}]"
    return f"{ours} / {paper:.1f}" if paper is not None else ours


def system_evaluation(results: Mapping[str, Any], system: str, decoding: str) -> Mapping[str, Any] | None:
    """The evaluation of `system` under `decoding`; heads and references have one decoding, used for all."""
    entry = results.get("systems", {}).get(system)
    if entry is None:
        return None
    evaluations = entry["evaluations"]
    if entry.get("kind") == "llm":
        return evaluations.get(decoding)
    return next(iter(evaluations.values()), None)


def _row(values: Sequence[str]) -> str:
    return "| " + " | ".join(values) + " |"


def format_table1(results: Mapping[str, Any], decoding: str = "likelihood") -> str:
    """Table I: every baseline and BEV injection, the paper's metric per task, macro-average accuracy."""
    # every column of the paper's table, measured or not (`- / paper`), and the references that were run
    measured = [name for name in EXTRA_SYSTEM_TITLES if name in results.get("systems", {})]
    columns = list(TABLE1_SYSTEMS) + measured + reference_names(results)
    lines = [
        _row(["task", "metric", *(system_title(name) for name in columns)]),
        _row(["---"] * (2 + len(columns))),
    ]
    for task in (*TASKS, "overall"):
        metrics = PAPER_TASK_METRICS.get(task, ("macro_accuracy",))
        for metric in metrics:
            cells = []
            for name in columns:
                paper = TABLE1.get(name, {}).get(task, {}).get(metric)
                cells.append(cell(system_evaluation(results, name, decoding), task, metric, paper))
            lines.append(_row([TASK_TITLES[task], METRIC_TITLES[metric], *cells]))
    return "\n".join(lines)


def reference_names(results: Mapping[str, Any]) -> list[str]:
    """The references in `results`, known ones first in `REFERENCE_TITLES` order."""
    systems = results.get("systems", {})
    known = [name for name in REFERENCE_TITLES if name in systems]
    others = [n for n, e in systems.items() if e.get("kind") == "reference" and n not in REFERENCE_TITLES]
    return known + others


def _ordered_systems(results: Mapping[str, Any]) -> list[str]:
    """Learned systems in the results' order, then the references."""
    references = reference_names(results)
    return [name for name in results.get("systems", {}) if name not in references] + references


def _accuracies(metrics: Mapping[str, Any]) -> str:
    """`los / availability / blockage` accuracies in percent (`-` for a task without questions)."""
    return " / ".join(_percent(metrics.get(task, {}).get("accuracy")) for task in TASKS)


def format_accuracy_table(results: Mapping[str, Any], decoding: str = "likelihood") -> str:
    """Accuracy (with its interval) and balanced accuracy per task, every system and reference as a row.

    Balanced accuracy is the mean recall of the two classes: 50 for any constant answer, so a system that stays at
    an unbalanced task's prior (blockage) shows it here, whatever its accuracy.
    """
    header = ["system"]
    for task in TASKS:
        header += [f"{TASK_TITLES[task]} acc", f"{TASK_TITLES[task]} bal-acc"]
    header.append("macro-avg acc")
    lines = [_row(header), _row(["---"] * len(header))]
    for name in _ordered_systems(results):
        evaluation = system_evaluation(results, name, decoding)
        if evaluation is None:
            continue
        cells = [system_title(name)]
        for task in TASKS:
            cells += [cell(evaluation, task, metric, None) for metric in ("accuracy", "balanced_accuracy")]
        cells.append(cell(evaluation, "overall", "macro_accuracy", None))
        lines.append(_row(cells))
    return "\n".join(lines)


def format_breakdown_table(
    results: Mapping[str, Any], key: str, decoding: str = "likelihood", order: Sequence[str] = ()
) -> str | None:
    """One column per group of `evaluation[key]` (`by_weather`, `by_stratum`, `by_scene_family`), each cell the
    `LoS / availability / blockage` accuracies of that group; `None` when no system has the breakdown."""
    groups: dict[str, int] = {}
    for name in _ordered_systems(results):
        evaluation = system_evaluation(results, name, decoding)
        for group, metrics in ((evaluation or {}).get(key) or {}).items():
            groups[group] = max(groups.get(group, 0), int(metrics.get("overall", {}).get("support", 0)))
    if not groups:
        return None
    columns = [g for g in order if g in groups] + sorted(g for g in groups if g not in order)
    header = ["system", *(f"{group} (n={groups[group]})" for group in columns)]
    lines = [_row(header), _row(["---"] * len(header))]
    for name in _ordered_systems(results):
        evaluation = system_evaluation(results, name, decoding)
        if evaluation is None or not evaluation.get(key):
            continue
        by_group = evaluation[key]
        cells = [_accuracies(by_group[group]) if group in by_group else "-" for group in columns]
        lines.append(_row([system_title(name), *cells]))
    return "\n".join(lines)


def _signed(value: float | None) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    return f"{100.0 * value:+.1f}"


HEADLINE_STRATA = ("ego_visible", "helper_only")


def format_headline_table(results: Mapping[str, Any], decoding: str = "likelihood") -> str | None:
    """What the helpers add: per system (references included), the macro-average accuracy over all test questions
    and each task's balanced accuracy among the questions whose deciding object the ego saw (`ego_visible`) and
    those only a helper saw (`helper_only`), with episode-bootstrap intervals; `None` without strata."""
    columns = [(task, stratum) for task in TASKS for stratum in HEADLINE_STRATA]
    supports: dict[tuple[str, str], int] = {}
    rows = []
    for name in _ordered_systems(results):
        evaluation = system_evaluation(results, name, decoding)
        if evaluation is None or not evaluation.get("by_stratum"):
            continue
        cells = [system_title(name), cell(evaluation, "overall", "macro_accuracy", None)]
        for task, stratum in columns:
            figures = evaluation["by_stratum"].get(stratum, {}).get(task)
            bounds = evaluation.get("by_stratum_intervals", {}).get(stratum, {}).get(task, {})
            cells.append(cell({"metrics": {task: figures or {}}, "intervals": {task: bounds}}, task,
                              "balanced_accuracy", None))  # fmt: skip
            if figures:
                supports[task, stratum] = max(supports.get((task, stratum), 0), int(figures.get("support", 0)))
        rows.append(_row(cells))
    if not rows:
        return None
    header = ["system", "macro-avg acc, all"] + [
        f"{TASK_TITLES[task]} bal-acc, {stratum} (n={supports.get((task, stratum), 0)})" for task, stratum in columns
    ]
    return "\n".join([_row(header), _row(["---"] * len(header)), *rows])


def format_paired(results: Mapping[str, Any], strata: Sequence[str] | None = None) -> str | None:
    """The paired episode-bootstrap differences `A - B` (accuracy points), one line per task and comparison,
    with the questions on which the two answer differently; `None` when no pair was computed.

    `strata`: only these evidence strata's lines (e.g. `("helper_only",)`); `None`: all questions, then each
    stratum."""
    paired = results.get("paired") or {}
    if not paired:
        return None
    header = ["A - B", "task", "acc diff [95% CI]", "bal-acc diff [95% CI]", "answers differ", "only A right",
              "only B right", "questions"]  # fmt: skip
    lines = [_row(header), _row(["---"] * len(header))]

    def diff(entry: Mapping[str, Any], metric: str) -> str:
        figure = entry.get(metric)
        if figure is None:
            return "-"
        low, high = figure["interval"]
        return f"{_signed(figure['difference'])} [{_signed(low)}, {_signed(high)}]"

    draws = set()
    for comparison in paired.values():
        a, b = (system_title(comparison[key]) for key in ("a", "b"))
        title = f"{a} - {b}"
        draws.add(comparison.get("bootstrap", {}).get("distinct_draws"))
        sections = [("all", comparison)] + sorted((comparison.get("by_stratum") or {}).items())
        if strata is not None:
            sections = [(section, entry) for section, entry in sections if section in strata]
        for section, entry in sections:
            for task in (*TASKS, "overall"):
                if task not in entry:
                    continue
                figures = entry[task]
                label = TASK_TITLES[task] if section == "all" else f"{TASK_TITLES[task]} ({section})"
                lines.append(
                    _row([title, label, diff(figures, "macro_accuracy" if task == "overall" else "accuracy"),
                          diff(figures, "balanced_accuracy"), str(figures["disagreements"]),
                          *(str(figures[key]) for key in ("only_a_right", "only_b_right", "questions"))])
                )  # fmt: skip
    draws.discard(None)
    if draws:
        # C(2E - 1, E) passes 10^49 at E = 84: past a million, the order of magnitude is what a reader needs
        counts = ", ".join(str(count) if count < 10**6 else f"{float(count):.1e}" for count in sorted(draws))
        lines += ["", f"Distinct bootstrap draws of the test episodes: {counts}."]
    return "\n".join(lines)


def format_probe_table(results: Mapping[str, Any]) -> str | None:
    """Each connector's probe accuracy beside its LLM's, per split the training evaluated (`None` without
    probes)."""
    rows = []
    for name, entry in results.get("systems", {}).items():
        for split, figures in (entry.get("probe") or {}).items():
            cells = [system_title(name), split]
            for task in TASKS:
                cells.append(f"{_percent(figures['llm'].get(task))} / {_percent(figures['probe'].get(task))}")
            rows.append(_row(cells))
        # on the test questions: the LLM's likelihood verdict against the connector's readout logit
        evaluations = entry.get("evaluations", {})
        if "readout" in evaluations and "likelihood" in evaluations:
            llm, probe = evaluations["likelihood"], evaluations["readout"]
            groups = [("test", llm["metrics"], probe["metrics"])] + [
                (f"test, {stratum}", llm["by_stratum"][stratum], metrics)
                for stratum, metrics in (probe.get("by_stratum") or {}).items()
                if stratum in (llm.get("by_stratum") or {})
            ]
            for label, llm_metrics, probe_metrics in groups:
                cells = [system_title(name), label]
                for task in TASKS:
                    pair = (m.get(task, {}).get("accuracy") for m in (llm_metrics, probe_metrics))
                    cells.append(" / ".join(_percent(value) for value in pair))
                rows.append(_row(cells))
    if not rows:
        return None
    header = ["system", "split", *(f"{TASK_TITLES[task]} LLM / probe" for task in TASKS)]
    return "\n".join([_row(header), _row(["---"] * len(header)), *rows])


def format_auc_table(results: Mapping[str, Any], decoding: str = "likelihood") -> str | None:
    """ROC AUC per task of every system whose records carry scores (`EvalRecord.score`), or `None` if none do.

    Not in the paper: accuracy on an unbalanced task (blockage) rewards staying at the prior, and the AUC of the
    score shows whether a system ranks the cases at all, whatever its threshold.
    """
    rows = []
    strata = [stratum for stratum in HEADLINE_STRATA if _has_stratum(results, stratum)]
    for name in results.get("systems", {}):
        evaluation = system_evaluation(results, name, decoding)
        if evaluation is None:
            continue
        values = [evaluation["metrics"].get(task, {}).get("auc") for task in TASKS]
        if all(value is None or math.isnan(value) for value in values):
            continue
        cells = [cell(evaluation, task, "auc", None) for task in TASKS]
        for task in TASKS:
            for stratum in strata:  # the same ranking among the questions of one evidence stratum
                figures = evaluation.get("by_stratum", {}).get(stratum, {}).get(task) or {}
                bounds = evaluation.get("by_stratum_intervals", {}).get(stratum, {}).get(task, {})
                cells.append(cell({"metrics": {task: figures}, "intervals": {task: bounds}}, task, "auc", None))
        rows.append(_row([system_title(name), *cells]))
    if not rows:
        return None
    titles = [f"{TASK_TITLES[task]} AUC" for task in TASKS]
    titles += [f"{TASK_TITLES[task]} AUC, {stratum}" for task in TASKS for stratum in strata]
    return "\n".join([_row(["system", *titles]), _row(["---"] * (1 + len(titles))), *rows])


def _has_stratum(results: Mapping[str, Any], stratum: str) -> bool:
    """Whether any system's evaluation has questions of `stratum` (datasets without strata have none)."""
    return any(
        stratum in (evaluation.get("by_stratum") or {})
        for entry in results.get("systems", {}).values()
        for evaluation in entry.get("evaluations", {}).values()
    )


def format_table2(results: Mapping[str, Any], decoding: str = "likelihood") -> str:
    """Table II: the ablations (LoS acc, availability F1, blockage acc, macro-average accuracy)."""
    header = [f"{TASK_TITLES[task]} {METRIC_TITLES[metric]}" for task, metric in TABLE2_COLUMNS]
    lines = [_row(["variant", *header]), _row(["---"] * (1 + len(header)))]
    for name in TABLE2_SYSTEMS:
        evaluation = system_evaluation(results, name, decoding)
        title = "ego-only" if name == "ego_llm_img_lidar" else ("full" if name == "bev_injection" else None)
        cells = [
            cell(evaluation, task, metric, TABLE2[name][column])
            for column, (task, metric) in enumerate(TABLE2_COLUMNS)
        ]
        lines.append(_row([title or SYSTEM_TITLES[name], *cells]))
    for name in reference_names(results):
        evaluation = system_evaluation(results, name, decoding)
        cells = [cell(evaluation, task, metric, None) for task, metric in TABLE2_COLUMNS]
        lines.append(_row([system_title(name), *cells]))
    return "\n".join(lines)


def format_fig3(results: Mapping[str, Any]) -> str:
    """Fig. 3 as a table: macro-average accuracy (and per task) against the number of helpers."""
    fig3 = results.get("fig3")
    if not fig3:
        return "(not run)"
    lines = [
        _row(["helpers", "macro-avg acc", *(f"{TASK_TITLES[task]} acc" for task in TASKS)]),
        _row(["---"] * (2 + len(TASKS))),
    ]
    for point in fig3["points"]:
        low, high = point["interval"]
        macro = f"{_percent(point['macro_accuracy'])} [{_percent(low)}, {_percent(high)}]"
        lines.append(
            _row(
                [str(point["num_helpers"]), macro, *(_percent(point["accuracy"].get(task)) for task in TASKS)]
            )
        )
    return "\n".join(lines)


def format_fig4(results: Mapping[str, Any]) -> str:
    """Fig. 4 as a table: macro-average accuracy per test weather of the noon-trained systems."""
    fig4 = results.get("fig4")
    if not fig4 or not fig4.get("systems"):
        return "(not run: no noon-trained system in this run)"
    weathers = sorted({weather for by_weather in fig4["systems"].values() for weather in by_weather})
    lines = [_row(["system (trained on noon)", *weathers]), _row(["---"] * (1 + len(weathers)))]
    for name, by_weather in fig4["systems"].items():
        cells = []
        for weather in weathers:
            entry = by_weather.get(weather)
            paper = FIG4.get(name, {}).get(weather)
            if entry is None:
                cells.append("-" if paper is None else f"- / {paper:.1f}")
                continue
            low, high = entry["interval"]
            text = f"{_percent(entry['macro_accuracy'])} [{_percent(low)}, {_percent(high)}]"
            cells.append(f"{text} / {paper:.1f}" if paper is not None else text)
        lines.append(_row([system_title(name), *cells]))
    return "\n".join(lines)


def _pyplot() -> Any:
    """`matplotlib.pyplot` on the non-interactive backend (reports are written on machines without a display)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(figure: Any, path: str | Path) -> Path:
    import matplotlib.pyplot as plt

    figure.tight_layout()
    path = Path(path)
    figure.savefig(path, bbox_inches="tight")  # legends placed outside their axes stay in the file
    plt.close(figure)
    return path


def plot_fig3(results: Mapping[str, Any], path: str | Path) -> Path | None:
    """Line plot of macro-average accuracy (with its interval) and per-task accuracy against helpers."""
    fig3 = results.get("fig3")
    if not fig3 or not fig3.get("points"):
        return None
    plt = _pyplot()
    points = fig3["points"]
    counts = [point["num_helpers"] for point in points]
    macro = [100 * point["macro_accuracy"] for point in points]
    low = [100 * point["interval"][0] for point in points]
    high = [100 * point["interval"][1] for point in points]
    figure, axis = plt.subplots(figsize=(6.6, 3.4), dpi=120)
    axis.fill_between(counts, low, high, alpha=0.2, color="C0", label="95% CI (episodes)")
    axis.plot(counts, macro, "o-", color="C0", label="macro-avg acc")
    for index, task in enumerate(TASKS):
        values = [100 * point["accuracy"].get(task, math.nan) for point in points]
        axis.plot(counts, values, ".--", color=f"C{index + 1}", alpha=0.8, label=f"{TASK_TITLES[task]} acc")
    # the floor every system must beat: the training split's most frequent label per task
    majority = system_evaluation(results, "majority", fig3.get("decoding", "likelihood"))
    floor = majority["metrics"]["overall"].get("macro_accuracy") if majority else None
    if floor is not None:
        axis.axhline(100 * floor, color="0.4", linestyle=":", label="majority class, macro-avg")
    axis.set_xlabel("helpers sharing their BEV")
    axis.set_ylabel("accuracy (%)")
    axis.set_xticks(counts)
    axis.set_title(f"Accuracy vs helpers ({fig3['mode']})", fontsize=9)
    axis.grid(alpha=0.3)
    # beside the axes: inside, the legend would cover whichever curve sits in its corner
    axis.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.02, 0.5))
    return _save(figure, path)


ROC_FIGURE = "roc_helper_only_blockage.png"


# the ROC figure's panels: one per question, so that no panel holds more curves than a reader can tell apart
ROC_PANELS = (
    ("Table II: ablations", ("bev_injection", "no_temporal_fusion", "no_qformer", "no_warp")),
    ("Fig. 4: trained on noon", tuple(FIG4_SYSTEM_TITLES)),
)


def roc_panels(systems: Sequence[str]) -> list[tuple[str, list[str]]]:
    """`[(title, systems)]`: a panel for each of `ROC_PANELS` that holds a system besides BEV injection, then
    every other system in the first one; one untitled panel when no group was run."""
    rest = list(systems)
    panels = []
    for title, members in ROC_PANELS:
        chosen = [name for name in systems if name in members]
        extra = [name for name in chosen if name != "bev_injection"]
        if extra and len(chosen) > 1:
            panels.append((title, chosen))
            rest = [name for name in rest if name not in extra]
    return [("headline systems", rest), *panels] if panels else [("", rest)]


def plot_roc(results: Mapping[str, Any], path: str | Path) -> Path | None:
    """ROC curves of the scored systems on one task within one stratum (`results["roc"]`), each with the
    operating point of its own verdicts (a dot) and, for the LLMs, of the prior-adjusted ones (a cross): a curve
    far above the diagonal with its dot in the lower-left corner ranks the cases and still answers "No".
    Table II's ablations and Fig. 4's noon-trained systems, where run, get panels of their own."""
    roc = results.get("roc") or {}
    curves = roc.get("curves") or {}
    if not curves:
        return None
    plt = _pyplot()
    systems = list(dict.fromkeys(name.removesuffix(READOUT_SUFFIX) for name in curves))
    panels = roc_panels(systems)
    figure, axes = plt.subplots(1, len(panels), figsize=(4.3 * len(panels), 5.6), dpi=120, squeeze=False)
    # a readout verdict takes its system's colour, dashed, so that each connector's two curves read as a pair;
    # a system keeps its colour in every panel
    colors = plt.get_cmap("tab20" if len(systems) > 10 else "tab10")
    for axis, (title, members) in zip(axes[0], panels, strict=True):
        axis.plot([0, 1], [0, 1], color="0.6", linestyle=":", linewidth=1)
        for name, curve in curves.items():
            base = name.removesuffix(READOUT_SUFFIX)
            if base not in members:
                continue
            color = colors(systems.index(base) % colors.N)
            style = "--" if base != name else "-"
            axis.plot(curve["fpr"], curve["tpr"], color=color, linewidth=1.4, linestyle=style,
                      label=f"{system_title(name)} (AUC {100 * curve['auc']:.1f})")  # fmt: skip
            axis.plot(*curve["point"], "o", color=color, markersize=6)
            if "prior_adjusted_point" in curve:
                axis.plot(*curve["prior_adjusted_point"], "x", color=color, markersize=7, markeredgewidth=2)
        axis.set_xlabel("false-positive rate")
        axis.set_ylabel("true-positive rate")
        axis.set_xlim(0, 1)
        axis.set_ylim(0, 1.01)
        axis.set_aspect("equal")
        axis.grid(alpha=0.3)
        if title:
            axis.set_title(title, fontsize=9)
        axis.legend(fontsize=6, loc="upper center", bbox_to_anchor=(0.5, -0.14), frameon=False)
    task = TASK_TITLES.get(roc.get("task", ""), roc.get("task", ""))
    stratum = str(roc.get("stratum", "")).replace("_", "-")
    figure.suptitle(f"{task}, {stratum} questions; o: its verdicts, x: prior-adjusted verdicts", fontsize=9)
    return _save(figure, path)


def plot_fig4(results: Mapping[str, Any], path: str | Path) -> Path | None:
    """Grouped bars: macro-average accuracy per test weather, noon-trained systems, paper values as markers."""
    fig4 = results.get("fig4")
    if not fig4 or not fig4.get("systems"):
        return None
    plt = _pyplot()
    systems = list(fig4["systems"])
    weathers = sorted({weather for by_weather in fig4["systems"].values() for weather in by_weather})
    width = 0.8 / len(systems)
    figure, axis = plt.subplots(figsize=(5.0, 3.4), dpi=120)
    for index, name in enumerate(systems):
        positions = [w + (index - (len(systems) - 1) / 2) * width for w in range(len(weathers))]
        entries = [fig4["systems"][name].get(weather) for weather in weathers]
        values = [100 * e["macro_accuracy"] if e else math.nan for e in entries]
        errors = [
            [100 * (e["macro_accuracy"] - e["interval"][0]) if e else 0 for e in entries],
            [100 * (e["interval"][1] - e["macro_accuracy"]) if e else 0 for e in entries],
        ]
        axis.bar(
            positions,
            values,
            width,
            yerr=errors,
            capsize=3,
            color=f"C{index}",
            label=system_title(name),
        )
        paper = [FIG4.get(name, {}).get(weather, math.nan) for weather in weathers]
        axis.plot(positions, paper, "k_", markersize=14, markeredgewidth=2)
    axis.plot([], [], "k_", markersize=10, markeredgewidth=2, label="paper")
    axis.set_xticks(range(len(weathers)), weathers)
    axis.set_ylabel("macro-avg accuracy (%)")
    axis.set_ylim(0, 100)
    axis.set_title("Trained on noon, tested zero-shot per weather", fontsize=9)
    axis.legend(fontsize=7)
    axis.grid(axis="y", alpha=0.3)
    return _save(figure, path)


def format_report(results: Mapping[str, Any]) -> str:
    """The whole markdown report: set-up, Table I and II under each decoding, Fig. 3 and Fig. 4."""
    setup = results.get("setup", {})
    lines = [
        f"# Experiments: preset `{results.get('preset', '?')}`",
        "",
        "Cells read `ours [95% CI] / paper` in percent. Ours are measured on the held-out test episodes of our "
        "own simulated dataset; the intervals come from a bootstrap over test episodes "
        f"({setup.get('bootstrap_resamples', '?')} resamples); the paper's numbers (Llama-3.2-11B-Vision, CARLA "
        "Town10) are printed for the comparison's shape, not as targets.",
        "",
    ]
    for key, value in setup.items():
        lines.append(f"- {key}: {value}")
    lines.append("")
    headline = format_headline_table(results)
    if headline is not None:
        lines += [
            "## What the helpers add (likelihood decoding)",
            "",
            "Balanced accuracy (the mean recall of the two classes: 50 for any constant answer) per evidence "
            "stratum: `ego_visible` questions are decided by an object the ego's own LiDAR hit in its window, "
            "`helper_only` ones by an object only a shared helper's LiDAR hit (docs/simulator.md). A system that "
            "uses the helpers should gain in the helper-only columns; the ego-visible oracle bounds what perfect "
            "ego-only perception can do there, the oracle of objects seen by the ego or a helper what perfect "
            "collaborative perception can.",
            "",
            headline,
            "",
        ]
    adjusted = format_headline_table(results, PRIOR_ADJUSTED)
    if adjusted is not None:
        lines += [
            "## What the helpers add (prior-adjusted likelihood decoding)",
            "",
            "The same table with each LLM's verdict taken at its task's training prior, not at even odds: Yes "
            "when `log p(Yes) - log p(No)` exceeds `log(pi / (1 - pi))`, `pi` being the share of Yes among the "
            "training questions of that task (logit adjustment; the threshold is fixed by the training data, "
            "not chosen on any evaluated split). It asks whether the LLM's margin carries the evidence that its "
            "even-odds verdict loses to the prior. The heads and references are as above.",
            "",
            adjusted,
            "",
        ]
    decodings = results.get("decodings", ["likelihood"])
    for decoding in decodings:
        lines += [
            f"## Table I ({decoding} decoding for the LLM systems)",
            "",
            format_table1(results, decoding),
            "",
        ]
        lines += [
            f"### Accuracy and balanced accuracy, references as rows ({decoding} decoding)",
            "",
            "Balanced accuracy is the mean recall of the two classes: 50 for any constant answer. The "
            "references: train / test majority; shortcut rules (LoS = LoS at t-1, available = LoS at t, "
            "blockage = NLoS at t-1 or t-2); an oracle that moves every true box on at constant velocity and "
            "calls the link cut when the RSU-ego segment crosses a box (available: not cut and within the link "
            "budget's free-space range), and the same "
            "oracle knowing only the objects the ego's LiDAR hit in its window, or the ego's or a shared "
            "helper's.",
            "",
            format_accuracy_table(results, decoding),
            "",
        ]
        for key, title, order in (
            ("by_stratum", "By evidence stratum", STRATUM_ORDER),
            ("by_weather", "By weather", ("noon", "night", "rain")),
            ("by_scene_family", "By scene family", ()),
        ):
            table = format_breakdown_table(results, key, decoding, order)
            if table is not None:
                lines += [
                    f"### {title}: LoS / availability / blockage accuracy ({decoding} decoding)",
                    "",
                    table,
                    "",
                ]
        # only likelihood decoding scores the LLMs' verdicts; the heads' one evaluation would repeat under the others
        auc_table = format_auc_table(results, decoding) if decoding == "likelihood" else None
        if auc_table is not None:
            lines += [
                "### Ranking: ROC AUC of each system's score",
                "",
                "The score is the verdict margin `log p(Yes) - log p(No)` for the LLMs and the logit margin for "
                "the heads; 50 is chance, whatever the threshold. Overall, then among the questions of each "
                "evidence stratum: a system can rank the hidden cases well and still answer them at its prior "
                "(compare the prior-adjusted verdicts above).",
                "",
                auc_table,
                "",
            ]
        if decoding == "likelihood" and (results.get("roc") or {}).get("curves"):
            lines += [
                f"![ROC on the {results['roc']['stratum']} {results['roc']['task']} questions]({ROC_FIGURE})",
                "",
            ]
        lines += [
            f"## Table II: ablations ({decoding} decoding)",
            "",
            format_table2(results, decoding),
            "",
        ]
    paired = format_paired(results)
    if paired is not None:
        lines += [
            "## Paired differences (likelihood decoding unless a system names another)",
            "",
            "Accuracy points of A minus B on the same test questions, with a 95 % interval from a paired "
            "bootstrap over test episodes (one episode draw per replicate, both systems scored on it). "
            "`answers differ` counts the questions on which the two give different verdicts: a gap rests on "
            "those alone.",
            "",
            paired,
            "",
        ]
    probe = format_probe_table(results)
    if probe is not None:
        lines += [
            "## Connector probe beside its LLM",
            "",
            "Accuracy of the LLM's verdict and of the linear probe on the connector's tokens (`LLM / probe`): "
            "the training run's evaluations (the validation split), and on the test questions the LLM's "
            "likelihood verdict against the connector's readout logit (> 0 = yes), where the connector has a "
            "readout token, overall and per evidence stratum.",
            "",
            probe,
            "",
        ]
    fig3 = results.get("fig3") or {}
    lines += [
        f"## Fig. 3: accuracy against helpers ({fig3.get('mode', 'not run')}, "
        f"{fig3.get('decoding', '-')} decoding)",
        "",
        format_fig3(results),
        "",
    ]
    if fig3.get("points"):
        lines += ["![Fig. 3](fig3_helpers.png)", ""]
    fig4 = results.get("fig4") or {}
    lines += [
        f"## Fig. 4: zero-shot weather shift ({fig4.get('decoding', '-')} decoding)",
        "",
        format_fig4(results),
        "",
    ]
    if fig4.get("systems"):
        lines += ["![Fig. 4](fig4_weather.png)", ""]
    if results.get("notes"):
        lines += ["## Notes", ""] + [f"- {note}" for note in results["notes"]] + [""]
    return "\n".join(lines)


def write_report(results: Mapping[str, Any], out_dir: str | Path) -> dict[str, Path]:
    """Write `report.md`, `fig3_helpers.png`, `fig4_weather.png` and the ROC figure into `out_dir`; return their
    paths."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = {"report": out_dir / "report.md"}
    paths["report"].write_text(format_report(results))
    figures = (("fig3", plot_fig3, "fig3_helpers.png"), ("fig4", plot_fig4, "fig4_weather.png"),
               ("roc", plot_roc, ROC_FIGURE))  # fmt: skip
    for name, plot, file_name in figures:
        written = plot(results, out_dir / file_name)
        if written is not None:
            paths[name] = written
    return paths
