"""Report tables and plots from a results dict; the experiment plan's runs are valid connector configs."""

from __future__ import annotations

import pytest

from bev_connector.configuration_bev_connector import BevConnectorConfig
from bev_connector.eval.metrics import EvalRecord, evaluate_records
from bev_connector.experiments.plan import PRESETS, get_preset, plan_runs
from bev_connector.experiments.report import (
    cell,
    format_auc_table,
    format_report,
    format_table1,
    format_table2,
    write_report,
)


def _records(correct_every: int) -> list[EvalRecord]:
    """Every task in 4 episodes of two weathers; one answer in `correct_every` is wrong."""
    records = []
    for index in range(48):
        task = ("los", "availability", "blockage")[index % 3]
        label = (index // 3) % 2
        wrong = index % correct_every == 0
        records.append(
            EvalRecord(f"{index % 4}/{index}/{task}/0", index % 4, task, ("noon", "rain")[index % 2], label,
                       1 - label if wrong else label)
        )  # fmt: skip
    return records


def _results():
    systems = {}
    for name, every in (("bev_injection", 6), ("ego_llm_img_lidar", 3), ("no_qformer", 4)):
        systems[name] = {
            "kind": "llm",
            "evaluations": {"likelihood": evaluate_records(_records(every), num_resamples=30)},
        }
    systems["gru"] = {
        "kind": "head",
        "evaluations": {"head": evaluate_records(_records(2), num_resamples=30)},
    }
    point = {"macro_accuracy": 0.7, "interval": [0.6, 0.8], "accuracy": {"los": 0.7, "availability": 0.6}}
    return {
        "preset": "unit",
        "decodings": ["likelihood"],
        "systems": systems,
        "fig3": {"mode": "helpers masked at evaluation", "decoding": "likelihood",
                 "points": [{**point, "num_helpers": k} for k in range(3)]},
        "fig4": {"decoding": "likelihood", "systems": {
            "bev_injection": {"noon": {"macro_accuracy": 0.8, "interval": [0.7, 0.9]},
                              "rain": {"macro_accuracy": 0.6, "interval": [0.5, 0.7]}}}},
    }  # fmt: skip


def test_cell_shows_ours_interval_and_paper():
    evaluation = evaluate_records(_records(4), num_resamples=30)
    accuracy = evaluation["metrics"]["los"]["accuracy"]
    low, high = evaluation["intervals"]["los"]["accuracy"]
    assert cell(evaluation, "los", "accuracy", 83.1) == (
        f"{100 * accuracy:.1f} [{100 * low:.1f}, {100 * high:.1f}] / 83.1"
    )
    assert cell(None, "los", "accuracy", 83.1) == "- / 83.1"
    assert cell(evaluation, "los", "accuracy", None).startswith(f"{100 * accuracy:.1f} [")


def test_tables_hold_every_system_and_the_papers_numbers():
    results = _results()
    table1 = format_table1(results)
    lines = table1.splitlines()
    # header + separator + LoS (2) + availability (2) + blockage (3) + macro-avg (1)
    assert len(lines) == 10
    assert "BEV injection" in lines[0] and "GRU" in lines[0] and "ego LLM Image" in lines[0]
    assert "83.1" in table1 and "87.2" in table1 and "71.8" in table1  # paper's BEV, macro, GRU LoS
    bev_macro = results["systems"]["bev_injection"]["evaluations"]["likelihood"]["metrics"]["overall"]
    assert f"{100 * bev_macro['macro_accuracy']:.1f} [" in lines[-1]
    table2 = format_table2(results)
    assert table2.splitlines()[2].startswith("| ego-only")
    assert "w/o Q-Former" in table2 and "84.0" in table2
    # an ablation that was not run shows only the paper's figure
    assert "| w/o temporal fusion | - / 78.0 |" in table2


def test_write_report_writes_markdown_and_plots(tmp_path):
    paths = write_report(_results(), tmp_path)
    assert set(paths) == {"report", "fig3", "fig4"}
    text = paths["report"].read_text()
    assert "## Table I" in text and "## Fig. 4" in text and "fig3_helpers.png" in text
    for name in ("fig3", "fig4"):
        assert paths[name].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_report_of_a_run_without_noon_trained_systems_links_no_missing_plot(tmp_path):
    results = _results()
    results["fig4"]["systems"] = {}  # e.g. the demo, which trains no Fig. 4 system
    paths = write_report(results, tmp_path)
    assert "fig4" not in paths and not (tmp_path / "fig4_weather.png").exists()
    text = paths["report"].read_text()
    assert "(not run: no noon-trained system in this run)" in text and "fig4_weather.png" not in text
    assert "fig3_helpers.png" in text


def test_every_planned_run_is_a_valid_connector_config():
    for name in PRESETS:
        preset = get_preset(name)
        runs = plan_runs(preset)
        names = [run.name for run in runs]
        assert len(names) == len(set(names))
        for run in runs:
            BevConnectorConfig(**{**preset.connector, **run.connector})
    names = {run.name for run in plan_runs(get_preset("small"))}
    assert {"bev_injection", "ego_llm_img_lidar", "ego_llm_lidar", "ego_llm_image", "no_temporal_fusion",
            "no_qformer", "no_warp", "fig4_bev_injection", "fig4_ego_llm_img_lidar", "lm_loss_only"} == names  # fmt: skip
    per_count = plan_runs(get_preset("small").replace(fig3_mode="train_per_count"))
    assert {run.data.get("num_helpers") for run in per_count if run.name.startswith("helpers_")} == set(
        range(6)
    )
    with pytest.raises(ValueError, match="preset"):
        get_preset("huge")
    with pytest.raises(ValueError, match="fig3_mode"):
        get_preset("small").replace(fig3_mode="both")


def test_the_demo_preset_is_a_slice_of_the_benchmarks_scene_mix():
    from bev_connector.experiments.steps import simulation_overrides
    from bev_connector.sim.config import preset_config

    demo, benchmark = get_preset("demo"), get_preset("benchmark")
    config = preset_config(demo.simulate_preset, **simulation_overrides(demo.simulate_preset, demo.simulate_overrides))
    full = preset_config(benchmark.simulate_preset)
    assert (config.families, config.town, config.radio, config.traffic, config.bev_range_m) == (
        full.families, full.town, full.radio, full.traffic, full.bev_range_m)  # fmt: skip
    assert config.num_episodes == 30 and sum(config.weather_counts.values()) == 30
    assert config.weather_counts["noon"] == 3 * config.weather_counts["rain"]  # the paper's 60 / 20 / 20 %
    assert (config.cameras.width, config.cameras.height) == (64, 64) and config.cameras.spp == full.cameras.spp
    assert sorted(set(config.episode_families())) == sorted(full.families)  # every family has episodes
    # the ego-only LLM is one `--systems` away; Fig. 3 is the no-helper point, the "helpers dropped" system
    assert {"bev_injection", "ego_llm_img_lidar"} <= {run.name for run in plan_runs(demo)}
    assert demo.helper_counts == (0,) and demo.encoder_config == benchmark.encoder_config


def test_runner_restricted_to_some_systems_builds_only_their_encoders(tmp_path):
    from bev_connector.experiments.runner import ExperimentRunner

    runner = ExperimentRunner(
        "small", tmp_path, systems=["bev_injection", "ego_llm_lidar", "gru"], progress=False
    )
    assert [run.name for run in runner.runs] == ["bev_injection", "ego_llm_lidar"]
    assert runner.head_kinds == ["gru"]
    assert runner.modalities == ["camera+lidar", "lidar"]
    with pytest.raises(ValueError, match="unknown systems"):
        ExperimentRunner("small", tmp_path, systems=["bev_injection", "resnet"], progress=False)


def test_auc_table_lists_the_scored_systems_only():
    results = _results()
    assert format_auc_table(results) is None  # no record carries a score
    scored = [
        EvalRecord(r.sample_id, r.episode_id, r.task, r.weather, r.label, r.prediction, 1.0 - 2.0 * r.label)
        for r in _records(3)
    ]  # every score ranks the classes backwards
    results["systems"]["gru"]["evaluations"]["head"] = evaluate_records(scored, num_resamples=30)
    table = format_auc_table(results).splitlines()
    assert table[0] == "| system | LoS/NLoS AUC | availability AUC | blockage AUC |"
    assert len(table) == 3 and table[2].startswith("| GRU")
    assert table[2].count("0.0 [0.0, 0.0]") == 3
    assert format_report(results).count("### Ranking: ROC AUC") == 1
    results["decodings"] = ["likelihood", "generation"]  # generation has no scores: the table is not repeated
    assert format_report(results).count("### Ranking: ROC AUC") == 1
    assert "### Ranking" not in format_report(_results())
    # with strata, each task's AUC again within each stratum: here right in one and backwards in the other
    import dataclasses

    def stratified_record(record: EvalRecord) -> EvalRecord:
        helper_only = int(record.sample_id.split("/")[1]) // 6 % 2  # both labels of every task in each stratum
        sign = 1.0 if helper_only else -1.0
        return dataclasses.replace(record, stratum=("ego_visible", "helper_only")[helper_only],
                                   score=sign * (2.0 * record.label - 1.0))  # fmt: skip

    stratified = [stratified_record(r) for r in scored]
    results["systems"]["gru"]["evaluations"]["head"] = evaluate_records(stratified, num_resamples=30)
    table = format_auc_table(results).splitlines()
    header = [cell.strip() for cell in table[0].strip("|").split("|")]
    row = [cell.strip() for cell in table[2].strip("|").split("|")]
    for task in ("LoS/NLoS", "availability", "blockage"):
        assert row[header.index(f"{task} AUC, ego_visible")].startswith("0.0"), (task, row)
        assert row[header.index(f"{task} AUC, helper_only")].startswith("100.0"), (task, row)


def _with_references(results):
    """`_results()` plus a majority and an oracle reference, strata on two systems and a paired entry."""
    import dataclasses

    from bev_connector.eval.metrics import paired_bootstrap

    def stratified(records):
        strata = ("ego-visible", "helper-only")
        return [dataclasses.replace(r, stratum=strata[r.episode_id % 2]) for r in records]

    bev, ego = stratified(_records(6)), stratified(_records(3))
    for name, records in (("bev_injection", bev), ("ego_llm_img_lidar", ego)):
        results["systems"][name]["evaluations"]["likelihood"] = evaluate_records(records, num_resamples=30)
    results["systems"]["bev_injection"]["probe"] = {
        "validation": {"llm": {"los": 0.5, "availability": 0.6, "blockage": 0.7},
                       "probe": {"los": 0.8, "availability": 0.9, "blockage": 0.95}}
    }  # fmt: skip
    for name, every in (("majority", 2), ("oracle", 1000)):
        results["systems"][name] = {
            "kind": "reference",
            "evaluations": {"reference": evaluate_records(_records(every), num_resamples=30)},
        }
    results["paired"] = {
        "bev_injection - ego_llm_img_lidar": {
            "a": "bev_injection", "b": "ego_llm_img_lidar", **paired_bootstrap(bev, ego, num_resamples=30),
        }
    }  # fmt: skip
    return results


def test_every_table_carries_the_references_and_the_strata():
    from bev_connector.experiments.report import format_accuracy_table, format_breakdown_table

    results = _with_references(_results())
    assert "train majority" in format_table1(results).splitlines()[0]
    assert "| oracle (true boxes, const. velocity) |" in format_table2(results)
    accuracy = format_accuracy_table(results).splitlines()
    assert "bal-acc" in accuracy[0]
    # learned systems first, references last; the majority's balanced accuracy is 50 whatever its accuracy
    assert accuracy[2].startswith("| BEV injection") and accuracy[-1].startswith("| oracle")
    strata = format_breakdown_table(results, "by_stratum", order=("ego-visible", "helper-only", "nobody"))
    header = strata.splitlines()[0]
    assert header.index("ego-visible") < header.index("helper-only") and "nobody" not in header
    # only the two systems whose records carry strata have a row
    assert len(strata.splitlines()) == 4
    assert format_breakdown_table(_results(), "by_stratum") is None
    weather = format_breakdown_table(results, "by_weather", order=("noon", "night", "rain")).splitlines()
    assert "noon" in weather[0] and "rain" in weather[0] and len(weather) == 2 + 6


def test_report_shows_the_paired_difference_and_the_probe():
    results = _with_references(_results())
    report = format_report(results)
    assert "## Paired differences" in report and "| BEV injection - ego LLM Img+LiDAR | LoS/NLoS |" in report
    paired = results["paired"]["bev_injection - ego_llm_img_lidar"]
    difference = paired["los"]["accuracy"]["difference"]
    assert f"{100 * difference:+.1f} [" in report
    assert "Distinct bootstrap draws of the test episodes: 35." in report  # 4 episodes
    assert "| BEV injection | validation | 50.0 / 80.0 | 60.0 / 90.0 | 70.0 / 95.0 |" in report
    assert "### By evidence stratum" in report
    plain = format_report(_results())
    assert "## Paired differences" not in plain and "### By evidence stratum" not in plain


def test_runner_pairs_bev_injection_with_the_ego_only_systems_on_the_same_questions(tmp_path):
    import dataclasses

    from bev_connector.experiments.runner import ExperimentRunner

    runner = ExperimentRunner("smoke", tmp_path, progress=False)
    evaluations = {
        "bev_injection": {"likelihood": _records(6)},
        "ego_llm_img_lidar": {"likelihood": _records(3)},
    }
    heads = {"lstm": {"records": _records(2)}}
    fields = {r.sample_id: {"stratum": "helper-only" if r.episode_id else "ego-visible"} for r in _records(2)}
    paired = runner._paired(evaluations, heads, fields)
    assert set(paired) == {"bev_injection - ego_llm_img_lidar", "bev_injection - lstm"}
    entry = paired["bev_injection - ego_llm_img_lidar"]
    assert set(entry["by_stratum"]) == {"ego-visible", "helper-only"}
    wrong_a = {r.sample_id for r in _records(6) if r.prediction != r.label}
    wrong_b = {r.sample_id for r in _records(3) if r.prediction != r.label}
    assert entry["overall"]["disagreements"] == len(wrong_a ^ wrong_b)
    # a head that answered other questions gets a note, not a crash
    heads = {"lstm": {"records": [dataclasses.replace(r, sample_id=r.sample_id + "x") for r in _records(2)]}}
    assert set(runner._paired(evaluations, heads, {})) == {"bev_injection - ego_llm_img_lidar"}
    assert any("no paired difference bev_injection - lstm" in note for note in runner.notes)


def test_runner_pairs_the_full_connector_with_each_ablation(tmp_path):
    from bev_connector.experiments.runner import ExperimentRunner

    runner = ExperimentRunner("smoke", tmp_path, progress=False)
    evaluations = {name: {"likelihood": _records(k)} for k, name in
                   enumerate(("bev_injection", "no_temporal_fusion", "no_qformer", "no_warp"), start=3)}  # fmt: skip
    paired = runner._paired(evaluations, {}, {})
    assert set(paired) == {f"bev_injection - {name}" for name in ("no_temporal_fusion", "no_qformer", "no_warp")}
    wrong_full = {r.sample_id for r in _records(3) if r.prediction != r.label}
    wrong_no_warp = {r.sample_id for r in _records(6) if r.prediction != r.label}
    assert paired["bev_injection - no_warp"]["overall"]["disagreements"] == len(wrong_full ^ wrong_no_warp) > 0


def test_probe_accuracies_read_the_training_metrics(tmp_path):
    import json

    from bev_connector.experiments.steps import probe_accuracies

    path = tmp_path / "all_results.json"
    assert probe_accuracies(path) is None
    path.write_text(json.dumps({"metrics": {"validation": {"accuracy_los": 0.5, "accuracy_blockage": 0.75}}}))
    assert probe_accuracies(path) is None  # no probe in this run
    path.write_text(json.dumps({"metrics": {"validation": {
        "accuracy_los": 0.5, "probe_accuracy_los": 0.9, "eval_probe_accuracy_blockage": 0.7,
        "eval_accuracy_blockage": 0.6}}}))  # fmt: skip
    assert probe_accuracies(path) == {
        "validation": {"llm": {"los": 0.5, "blockage": 0.6}, "probe": {"los": 0.9, "blockage": 0.7}}
    }


def test_the_headline_table_shows_each_tasks_balanced_accuracy_where_only_a_helper_saw_the_deciding_object():
    import dataclasses

    from bev_connector.eval.metrics import metrics_by_task
    from bev_connector.experiments.report import format_headline_table

    results = _results()
    assert format_headline_table(results) is None  # no strata, no headline
    strata = ("ego_visible", "helper_only")
    records = [dataclasses.replace(r, stratum=strata[r.episode_id % 2]) for r in _records(6)]
    results["systems"]["bev_injection"]["evaluations"]["likelihood"] = evaluate_records(records, num_resamples=30)
    table = format_headline_table(results).splitlines()
    helper_only = [r for r in records if r.stratum == "helper_only"]
    expected = metrics_by_task(helper_only)["blockage"]["balanced_accuracy"]
    header = [c.strip() for c in table[0].strip("|").split("|")]
    row = [c.strip() for c in table[2].strip("|").split("|")]
    column = header.index(f"blockage bal-acc, helper_only (n={sum(r.task == 'blockage' for r in helper_only)})")
    assert row[0] == "BEV injection" and row[column].startswith(f"{100 * expected:.1f} [")
    assert len(table) == 3  # only the system whose records carry strata
    assert "## What the helpers add" in format_report(results)


def test_the_paired_table_can_show_the_helper_only_questions_alone():
    """The demo prints the paired differences on the helper-only questions only."""
    import dataclasses

    from bev_connector.eval.metrics import paired_bootstrap
    from bev_connector.experiments.report import format_paired

    strata = ("ego_visible", "helper_only")
    full, dropped = ([dataclasses.replace(r, stratum=strata[r.episode_id % 2]) for r in _records(every)]
                     for every in (6, 3))  # fmt: skip
    helper_only = [[r for r in records if r.stratum == "helper_only"] for records in (full, dropped)]
    by_stratum = paired_bootstrap(*helper_only, num_resamples=30)
    results = {"paired": {"bev_injection - bev_injection_helpers_dropped": {
        "a": "bev_injection", "b": "bev_injection_helpers_dropped", **paired_bootstrap(full, dropped, num_resamples=30),
        "by_stratum": {"helper_only": by_stratum}}}}  # fmt: skip
    rows = [line for line in format_paired(results, strata=("helper_only",)).splitlines()[2:] if line.startswith("|")]
    assert len(rows) == 4 and all("(helper_only) |" in row for row in rows)  # three tasks and the macro average
    blockage = next(row for row in rows if "| blockage (helper_only) |" in row)
    assert f"| {100 * by_stratum['blockage']['accuracy']['difference']:+.1f} [" in blockage
    assert "helpers dropped" in blockage
    assert len(format_paired(results).splitlines()) == 2 * len(rows) + 4  # all questions, then helper-only


def test_a_huge_count_of_bootstrap_draws_is_printed_as_its_order_of_magnitude():
    import math

    from bev_connector.eval.metrics import distinct_draws
    from bev_connector.experiments.report import format_paired

    results = _with_references(_results())
    results["paired"]["bev_injection - ego_llm_img_lidar"]["bootstrap"]["distinct_draws"] = distinct_draws(84)
    assert distinct_draws(84) == math.comb(167, 84)
    assert format_paired(results).endswith("Distinct bootstrap draws of the test episodes: 1.1e+49.")


def test_the_roc_figure_is_drawn_from_the_results_curves_only(tmp_path):
    from bev_connector.experiments.report import ROC_FIGURE, plot_roc

    results = _results()
    assert plot_roc(results, tmp_path / "none.png") is None and not (tmp_path / "none.png").exists()
    results["roc"] = {"task": "blockage", "stratum": "helper_only", "curves": {
        "bev_injection": {"fpr": [0.0, 0.1, 1.0], "tpr": [0.0, 0.8, 1.0], "auc": 0.85, "point": [0.0, 0.02],
                          "prior_adjusted_point": [0.1, 0.8]},
        "lstm": {"fpr": [0.0, 1.0], "tpr": [0.0, 1.0], "auc": 0.5, "point": [0.0, 0.0]},
    }}  # fmt: skip
    paths = write_report(results, tmp_path)
    assert paths["roc"] == tmp_path / ROC_FIGURE and paths["roc"].stat().st_size > 10_000
    assert paths["report"].read_text().count(f"]({ROC_FIGURE})") == 1


def test_every_readout_verdict_is_named_after_its_system():
    from bev_connector.experiments.report import system_title

    assert system_title("no_warp_readout") == "w/o multi-agent warp's readout verdict (no LLM)"
    assert system_title("bev_injection_readout") == "BEV injection's readout verdict (no LLM)"
    assert system_title("no_qformer") == "w/o Q-Former" and system_title("unknown_readout") == "unknown_readout"


def test_every_planned_system_has_a_printed_name():
    from bev_connector.experiments.report import system_title

    for name in PRESETS:
        preset = get_preset(name)
        for runs in (plan_runs(preset), plan_runs(preset.replace(fig3_mode="train_per_count"))):
            for run in runs:
                assert system_title(run.name) != run.name, run.name
    assert system_title("helpers_3") == "BEV injection trained with 3 helpers (Fig. 3)"
    assert system_title("fig4_bev_injection") == "BEV injection, noon-trained (Fig. 4)"


def test_the_roc_figure_gives_the_ablations_and_the_noon_trained_systems_panels_of_their_own():
    from bev_connector.experiments.report import roc_panels

    headline = ["bev_injection", "ego_llm_img_lidar", "lstm"]
    assert roc_panels(headline) == [("", headline)]
    panels = roc_panels([*headline, "no_warp", "fig4_bev_injection", "fig4_ego_llm_img_lidar"])
    assert panels == [
        ("headline systems", headline),
        ("Table II: ablations", ["bev_injection", "no_warp"]),
        ("Fig. 4: trained on noon", ["fig4_bev_injection", "fig4_ego_llm_img_lidar"]),
    ]


def test_the_runner_draws_roc_curves_of_the_helper_only_blockages_with_each_systems_operating_point(tmp_path):
    import dataclasses

    from bev_connector.eval.metrics import roc_auc
    from bev_connector.experiments.runner import ExperimentRunner

    records = []
    for index in range(40):
        task = ("blockage", "los")[index % 2]
        label = int(index % 8 < 3)
        score = (1.0 if label else -1.0) * (index % 5) / 4 - 0.3  # ranks the classes partly, verdicts at > 0
        records.append(EvalRecord(f"{index % 4}/{index}/{task}/0", index % 4, task, "noon", label,
                                  int(score > 0), score))  # fmt: skip
    fields = {r.sample_id: {"stratum": ("helper_only", "ego_visible")[int(r.sample_id.split("/")[1]) // 20],
                            "scene_family": None} for r in records}  # fmt: skip
    adjusted = [dataclasses.replace(r, prediction=int(r.score > -0.5)) for r in records]
    unscored = [dataclasses.replace(r, score=None) for r in records]
    runner = ExperimentRunner("small", tmp_path, progress=False)
    evaluations = {"bev_injection": {"likelihood": records, "prior_adjusted": adjusted, "readout": records,
                                     "helpers": {}},
                   "ego_llm_img_lidar": {"likelihood": unscored, "helpers": {}}}  # fmt: skip
    roc = runner._roc(evaluations, {"lstm": {"records": records}}, fields)
    assert set(roc["curves"]) == {"bev_injection", "bev_injection_readout", "lstm"}  # the unscored one is left out
    chosen = [r for r in records if r.task == "blockage" and r.sample_id.split("/")[1] in
              {str(i) for i in range(20)}]  # fmt: skip
    curve = roc["curves"]["bev_injection"]
    assert curve["auc"] == pytest.approx(roc_auc([r.label for r in chosen], [r.score for r in chosen]))
    positives = [r for r in chosen if r.label == 1]
    negatives = [r for r in chosen if r.label == 0]
    assert curve["point"] == [sum(r.score > 0 for r in negatives) / len(negatives),
                              sum(r.score > 0 for r in positives) / len(positives)]  # fmt: skip
    assert curve["prior_adjusted_point"] == [sum(r.score > -0.5 for r in negatives) / len(negatives),
                                             sum(r.score > -0.5 for r in positives) / len(positives)]  # fmt: skip
    assert "prior_adjusted_point" not in roc["curves"]["lstm"]
