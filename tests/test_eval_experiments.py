"""The experiment runner end to end on the `smoke` preset: real simulator, encoders, recipe, tiny LLM.

The numbers of a tiny random LLM trained for a few steps mean nothing; these tests check that every table and
figure is produced from the held-out test episodes only, that the recorded commands reproduce the runs, and
that a rerun resumes instead of recomputing.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import shlex
import shutil

import pytest

from bev_connector import BevConnectorConfig
from bev_connector.data.dataset import BevInstructionDataset, load_samples
from bev_connector.experiments.paper_numbers import TABLE1_SYSTEMS, TABLE2_SYSTEMS
from bev_connector.experiments.plan import get_preset, plan_runs
from bev_connector.experiments.runner import RESULTS_FILE, ExperimentRunner, run_experiments
from bev_connector.training.arguments import parse_recipe_args


@pytest.fixture(scope="module")
def experiment(tmp_path_factory):
    out = tmp_path_factory.mktemp("experiments") / "smoke"
    stderr = io.StringIO()
    with contextlib.redirect_stderr(stderr):
        results = run_experiments("smoke", out, progress=False)
    (out / "stderr.txt").write_text(stderr.getvalue())
    return out, results


def test_without_progress_no_stage_draws_a_progress_bar(experiment):
    """progress=False (`--no-progress`) reaches every stage: the alignment, the Trainer, the heads, scoring."""
    out, _ = experiment
    stderr = (out / "stderr.txt").read_text()
    for bar in ("align connector", "train lstm", "score candidates", "it/s]", "s/it]"):
        assert bar not in stderr, (bar, stderr[-2000:])


def test_every_table_and_figure_is_produced(experiment):
    out, results = experiment
    systems = results["systems"]
    for name in (*TABLE1_SYSTEMS, *TABLE2_SYSTEMS, "majority"):
        assert name in systems, name
        evaluation = next(iter(systems[name]["evaluations"].values()))
        assert set(evaluation["metrics"]) >= {"los", "availability", "overall"}
    # the LLM systems are decoded both ways in the smoke preset, their readout token's verdict is scored too, and
    # the likelihood verdict is re-decided at the training prior
    assert set(systems["bev_injection"]["evaluations"]) == {"likelihood", "generation", "readout", "prior_adjusted"}
    assert [p["num_helpers"] for p in results["fig3"]["points"]] == list(get_preset("smoke").helper_counts)
    assert set(results["fig4"]["systems"]) == {"bev_injection", "ego_llm_img_lidar"}
    assert "rain" in results["fig4"]["systems"]["bev_injection"]  # the zero-shot weather of the smoke split
    for name in ("report.md", "fig3_helpers.png", "fig4_weather.png", RESULTS_FILE):
        assert (out / name).is_file(), name
    assert json.loads((out / RESULTS_FILE).read_text())["preset"] == "smoke"
    report = (out / "report.md").read_text()
    assert "## Table I" in report and "83.1" in report  # ours beside the paper's


def test_evaluation_uses_exactly_the_held_out_test_samples(experiment):
    out, _ = experiment
    dataset = out / "dataset"
    test_ids = set(load_samples(dataset, "test")["sample_id"])
    train_episodes = set(load_samples(dataset, "train")["episode_id"])
    validation_episodes = set(load_samples(dataset, "validation")["episode_id"])
    for run in plan_runs(get_preset("smoke")):
        content = json.loads((out / "runs" / run.name / "evaluation.json").read_text())
        for decoding in ("likelihood", "generation"):
            records = content[decoding]["records"]
            assert {r["sample_id"] for r in records} == test_ids, (run.name, decoding)
            assert not {r["episode_id"] for r in records} & (train_episodes | validation_episodes)
    heads = json.loads((out / "heads" / "gru.json").read_text())
    assert {r["sample_id"] for r in heads["records"]} <= test_ids


def test_the_collaborative_head_reads_the_helpers_and_is_compared_with_the_ego_only_one(experiment):
    out, results = experiment
    ego, collaborative = (json.loads((out / "heads" / f"{kind}.json").read_text()) for kind in ("lstm", "collaborative_lstm"))
    assert [r["sample_id"] for r in collaborative["records"]] == [r["sample_id"] for r in ego["records"]]
    entry = results["systems"]["collaborative_lstm"]
    assert entry["kind"] == "head" and entry["helpers"] is True and results["systems"]["lstm"]["helpers"] is False
    assert "collaborative_lstm - lstm" in results["paired"]
    assert "collaborative LSTM (fused helpers)" in (out / "report.md").read_text()


def test_the_test_split_predicted_a_frame_at_a_time_gives_the_heads_records(experiment):
    """The heads gather the test windows in blocks of frames after training (all at once is more than 24 GB on
    the benchmark with the fused helpers): one frame per block gives the same records in the same order."""
    from bev_connector.experiments.steps import run_sequence_heads

    out, results = experiment
    stored = json.loads((out / "heads" / "collaborative_lstm.json").read_text())
    cache = get_preset("smoke").cache_name("camera+lidar")
    again = run_sequence_heads(
        "collaborative_lstm", out / "dataset", cache, get_preset("smoke"), progress=False, test_block_frames=1
    )
    assert len({(r["episode_id"], r["sample_id"].split("/")[1]) for r in stored["records"]}) > 1  # several blocks
    assert [r["sample_id"] for r in again["records"]] == [r["sample_id"] for r in stored["records"]]
    assert [r["prediction"] for r in again["records"]] == [r["prediction"] for r in stored["records"]]
    assert again["records"][0]["score"] == pytest.approx(stored["records"][0]["score"], abs=1e-4)
    assert [r["score"] for r in again["records"]] == pytest.approx([r["score"] for r in stored["records"]], abs=1e-4)


def test_likelihood_and_head_records_carry_the_score_behind_their_verdict(experiment):
    """The margin log p(Yes) - log p(No) (a head's logit margin) decides each verdict and gives the task's AUC."""
    out, results = experiment
    content = json.loads((out / "runs" / "bev_injection" / "evaluation.json").read_text())
    for record in content["likelihood"]["records"]:
        assert record["prediction"] == int(record["score"] > 0), record
    assert all(record["score"] is None for record in content["generation"]["records"])
    heads = json.loads((out / "heads" / "gru.json").read_text())
    assert all(record["prediction"] == int(record["score"] > 0) for record in heads["records"])
    likelihood = results["systems"]["bev_injection"]["evaluations"]["likelihood"]["metrics"]
    checked = 0
    for task in ("los", "availability", "blockage"):
        rows = [r for r in content["likelihood"]["records"] if r["task"] == task]
        if len({r["label"] for r in rows}) < 2:
            assert math.isnan(likelihood[task]["auc"]), task  # one class only in the smoke test split
            continue
        # the Mann-Whitney statistic, pair by pair
        positives = [r["score"] for r in rows if r["label"] == 1]
        negatives = [r["score"] for r in rows if r["label"] == 0]
        pairs = [(p > n) + 0.5 * (p == n) for p in positives for n in negatives]
        assert likelihood[task]["auc"] == pytest.approx(sum(pairs) / len(pairs)), task
        checked += 1
    assert checked >= 1


def test_recorded_commands_reproduce_the_runs(experiment):
    out, results = experiment
    commands = results["commands"]["train"]
    assert set(commands) == {run.name for run in plan_runs(get_preset("smoke"))}
    for name, command in commands.items():
        argv = shlex.split(command)
        assert argv[:2] == ["python", "recipes/train.py"]
        assert "--test_split" not in argv  # the recipe never sees the test split
        model_args, data_args, connector_args, training_args = parse_recipe_args(argv[2:])
        # trained under the numerics the evaluation loads the backbone with
        assert model_args.attn_implementation == get_preset("smoke").attn_implementation == "eager"
        assert training_args.output_dir == str(out / "runs" / name / "connector")
        saved = json.loads((out / "runs" / name / "connector" / "config.json").read_text())
        for field, value in connector_args.overrides().items():
            assert saved[field] == value, (name, field)
    assert (
        json.loads((out / "runs" / "ego_llm_lidar" / "connector" / "config.json").read_text())["modality"]
        == "lidar"
    )
    # the smoke runs take the small preset's connector path: max-pooled helpers, the asked task's readout token
    small = get_preset("small")
    saved = json.loads((out / "runs" / "bev_injection" / "connector" / "config.json").read_text())
    for field in ("helper_fusion", "use_readout_token", "readout_asked_task"):
        assert saved[field] == small.connector[field], field
    assert small.training["probe_loss_weight"] == get_preset("smoke").training["probe_loss_weight"]
    assert results["seeds"]["training"] == get_preset("smoke").seed
    assert results["seeds"]["encoder"] == get_preset("smoke").encoder_seed == 0
    assert "simulate" in results["commands"] and "encode" in results["commands"]
    # the paper's recipe: the LM loss alone, twice the LM steps, no readout token, no alignment, no probe
    _, _, lm_connector, lm_training = parse_recipe_args(shlex.split(commands["lm_loss_only"])[2:])
    assert lm_training.max_steps == 2 * get_preset("smoke").training["max_steps"]
    assert (lm_training.alignment_steps, lm_training.probe_loss_weight, lm_training.verdict_loss_weight) == (0, 0, 1)
    saved = json.loads((out / "runs" / "lm_loss_only" / "connector" / "config.json").read_text())
    assert saved.get("use_readout_token", False) is False


def test_the_connector_with_its_helpers_dropped_is_a_system_paired_with_itself(experiment):
    out, results = experiment
    dropped = results["systems"]["bev_injection_helpers_dropped"]["evaluations"]["likelihood"]
    fig3_zero = next(p for p in results["fig3"]["points"] if p["num_helpers"] == 0)
    assert dropped["metrics"]["overall"]["macro_accuracy"] == pytest.approx(fig3_zero["macro_accuracy"])
    pair = results["paired"]["bev_injection - bev_injection_helpers_dropped"]
    assert pair["overall"]["questions"] == dropped["metrics"]["overall"]["support"]
    assert "BEV injection, helpers dropped" in (out / "report.md").read_text()


def test_the_two_connectors_readout_verdicts_are_paired_without_their_llms(experiment):
    out, results = experiment
    pair = results["paired"]["bev_injection_readout - ego_llm_img_lidar_readout"]
    assert pair["decoding"] == "readout"
    evaluations = [json.loads((out / "runs" / name / "evaluation.json").read_text())
                   for name in ("bev_injection", "ego_llm_img_lidar")]  # fmt: skip
    verdicts = [{r["sample_id"]: r["prediction"] for r in e["readout"]["records"]} for e in evaluations]
    assert set(verdicts[0]) == set(verdicts[1])
    assert pair["overall"]["questions"] == len(verdicts[0])
    assert pair["overall"]["disagreements"] == sum(verdicts[0][k] != verdicts[1][k] for k in verdicts[0])
    assert "BEV injection's readout verdict (no LLM) - ego LLM Img+LiDAR's readout verdict" in (out / "report.md").read_text()


def test_prior_adjusted_verdicts_are_the_stored_margins_at_the_training_priors_log_odds(experiment):
    out, results = experiment
    train = load_samples(out / "dataset", "train")
    likelihood = json.loads((out / "runs" / "bev_injection" / "evaluation.json").read_text())["likelihood"]
    assert likelihood["records"] and all(r["score"] is not None for r in likelihood["records"])
    adjusted = results["systems"]["bev_injection"]["evaluations"]["prior_adjusted"]
    for task in ("los", "availability", "blockage"):
        labels = [label for t, label in zip(train["task"], train["label"], strict=True) if t == task]
        if not labels:
            continue
        prior = (sum(labels) + 1) / (len(labels) + 2)
        threshold = math.log(prior / (1 - prior))
        task_records = [r for r in likelihood["records"] if r["task"] == task]
        figures = adjusted["metrics"][task]
        # recall and the support pin the adjusted verdicts down: the positives answered Yes at that threshold
        positives = [r for r in task_records if r["label"] == 1]
        if positives:
            expected = sum(r["score"] > threshold for r in positives) / len(positives)
            assert figures["recall"] == pytest.approx(expected), task
        negatives = [r for r in task_records if r["label"] == 0]
        no_right = sum(r["score"] <= threshold for r in negatives)
        right = no_right + (len(positives) * figures["recall"] if positives else 0)
        assert figures["accuracy"] == pytest.approx(right / len(task_records)), task
    pair = results["paired"]["bev_injection_prior_adjusted - ego_llm_img_lidar_prior_adjusted"]
    assert pair["decoding"] == "prior_adjusted"
    assert "bev_injection_prior_adjusted - bev_injection_helpers_dropped_prior_adjusted" in results["paired"]
    assert "prior_adjusted" in results["systems"]["bev_injection_helpers_dropped"]["evaluations"]
    report = (out / "report.md").read_text()
    assert "BEV injection, prior-adjusted verdict - ego LLM Img+LiDAR, prior-adjusted verdict" in report


def test_the_roc_curves_are_those_of_the_helper_only_blockages_each_systems_auc_there(experiment):
    out, results = experiment
    roc = results["roc"]
    assert (roc["task"], roc["stratum"]) == ("blockage", "helper_only")
    for name, curve in roc["curves"].items():
        system = name.removesuffix("_readout")
        decoding = "readout" if name.endswith("_readout") else None
        evaluations = results["systems"][system]["evaluations"]
        evaluation = evaluations[decoding] if decoding else next(iter(evaluations.values()))
        figures = evaluation["by_stratum"]["helper_only"]["blockage"]
        assert curve["auc"] == pytest.approx(figures["auc"]), name
        assert curve["point"][1] == pytest.approx(figures["recall"]), name  # its verdicts' true-positive rate
    bev = results["systems"]["bev_injection"]["evaluations"]["likelihood"]["by_stratum"].get("helper_only", {})
    has_both = 0 < bev.get("blockage", {}).get("positives", 0) < bev.get("blockage", {}).get("support", 0)
    assert ("bev_injection" in roc["curves"]) == has_both
    assert (out / "roc_helper_only_blockage.png").is_file() == bool(roc["curves"])


def test_a_rerun_resumes_without_recomputing(experiment):
    out, results = experiment
    weights = out / "runs" / "bev_injection" / "connector" / "model.safetensors"
    before = weights.stat().st_mtime_ns
    again = run_experiments("smoke", out, progress=False)
    assert weights.stat().st_mtime_ns == before
    assert not [
        key for key in again["timings_s"] if key.startswith(("train/", "evaluate/", "simulate", "heads/"))
    ]
    assert (
        again["systems"]["bev_injection"]["evaluations"] == results["systems"]["bev_injection"]["evaluations"]
    )
    # the stage times measured by the first invocation survive the rerun that recomputed nothing
    assert "train/bev_injection" in results["stage_timings_s"] and "simulate" in results["stage_timings_s"]
    assert again["stage_timings_s"] == results["stage_timings_s"]
    # its caches were made by this folder's own encoders, so the commands that made them stay recorded
    assert again["commands"]["pretrain_encoder"] == results["commands"]["pretrain_encoder"]


def test_a_cache_made_by_another_runs_encoder_is_recorded_as_reused(experiment, tmp_path):
    """Given a dataset that holds a cache, a run reads it back and records whose encoder made it, not a command
    it never ran."""
    out, results = experiment
    own = results["commands"]
    assert own["pretrain_encoder"]["camera+lidar"].startswith("python recipes/pretrain_encoder.py ")
    other = run_experiments("smoke", tmp_path / "other", dataset_dir=out / "dataset", progress=False,
                            systems=["lstm"])  # fmt: skip
    commands = other["commands"]
    assert commands["caches"]["camera+lidar"]["encoder"] == str(out / "encoders" / "camera+lidar")
    for stage in ("pretrain_encoder", "encode"):
        assert commands[stage]["camera+lidar"].startswith("(not run: the cache "), stage
        assert "was reused" in commands[stage]["camera+lidar"], stage
    assert not (tmp_path / "other" / "encoders").exists()


def test_a_cache_deleted_after_its_runs_finished_is_not_rebuilt(experiment, tmp_path):
    """A feature cache is about as large as its dataset: once every run on it is trained and evaluated it may be
    deleted to make room, and a rerun assembles the report without pre-training its encoder again."""
    out, results = experiment
    copy = tmp_path / "smoke"
    shutil.copytree(out, copy)
    cache = copy / "dataset" / "bev_cache" / "camera+lidar"
    shutil.rmtree(cache)
    again = run_experiments("smoke", copy, progress=False)
    assert not cache.exists()
    assert not [key for key in again["timings_s"] if key.startswith(("pretrain_encoder/", "encode/", "train/"))]
    # its commands are those that made it (the copy's other caches count as another folder's, reused)
    for stage in ("pretrain_encoder", "encode", "caches"):
        assert again["commands"][stage]["camera+lidar"] == results["commands"][stage]["camera+lidar"], stage
    assert again["systems"]["bev_injection"]["evaluations"] == results["systems"]["bev_injection"]["evaluations"]
    # an invocation on other systems left the cache's commands out of results.json: they are this folder's own
    recorded = json.loads((copy / RESULTS_FILE).read_text())
    for stage in ("pretrain_encoder", "encode", "caches"):
        del recorded["commands"][stage]["camera+lidar"]
    (copy / RESULTS_FILE).write_text(json.dumps(recorded))
    commands = run_experiments("smoke", copy, progress=False)["commands"]
    for stage in ("pretrain_encoder", "encode"):
        assert commands[stage]["camera+lidar"] == results["commands"][stage]["camera+lidar"].replace(str(out), str(copy))
    assert commands["caches"]["camera+lidar"]["encoder"] == str(copy / "encoders" / "camera+lidar")
    # nor recorded, nor made by this folder's encoder: said to be unknown, not invented
    (copy / RESULTS_FILE).write_text(json.dumps(recorded))
    shutil.rmtree(copy / "encoders" / "camera+lidar")
    commands = run_experiments("smoke", copy, progress=False)["commands"]
    assert commands["pretrain_encoder"]["camera+lidar"].startswith("(unknown: the cache ")
    # a run on that modality left to evaluate needs the cache again
    runner = ExperimentRunner(get_preset("smoke"), copy, progress=False)
    modality = "camera+lidar"
    assert runner._finished_without(modality)
    run = next(run for run in runner.runs if run.cache == modality)
    (runner.run_dir(run) / "evaluation.json").unlink()
    assert not runner._finished_without(modality)


def test_the_recorded_command_is_the_one_given_to_the_cli(experiment, capsys):
    """`examples/demo.py` calls `main(argv)` from a script with arguments of its own: the record names `argv`."""
    from bev_connector.cli import main

    out, _ = experiment
    argv = ["experiments", "--preset", "smoke", "--out", str(out), "--no-progress"]
    assert main(argv) == 0  # everything is done: it only assembles the report again
    capsys.readouterr()
    recorded = json.loads((out / RESULTS_FILE).read_text())["commands"]["experiments"]
    assert shlex.split(recorded) == ["bev-connector", *argv]


def test_the_demo_prints_the_helper_only_story(experiment, tmp_path, capsys):
    """`examples/demo.py` on a copy of the smoke experiment: it resumes (nothing is trained again) and prints the
    headline table and the paired differences on the helper-only questions, the connector against itself with its
    helpers dropped."""
    import importlib.util
    from pathlib import Path

    out, _ = experiment
    copy = tmp_path / "demo"
    shutil.copytree(out, copy)
    path = Path(__file__).resolve().parents[1] / "examples" / "demo.py"
    spec = importlib.util.spec_from_file_location("demo", path)
    demo = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(demo)
    with contextlib.redirect_stderr(io.StringIO()):
        assert demo.main(["--preset", "smoke", "--out", str(copy)]) == 0
    printed = capsys.readouterr().out
    assert "## What the helpers add" in printed and "| BEV injection, helpers dropped |" in printed
    assert "| collaborative LSTM (fused helpers) |" in printed
    paired = printed.split("## Paired differences on the helper-only questions")[1]
    rows = [line for line in paired.splitlines() if line.startswith("| BEV injection - ")]
    assert rows and all("(helper_only) |" in row for row in rows)
    assert "demo finished in" in printed
    results = json.loads((copy / RESULTS_FILE).read_text())
    assert set(results["systems"]) >= {"bev_injection", "bev_injection_helpers_dropped", "lstm", "collaborative_lstm"}
    assert "ego_llm_img_lidar" not in results["systems"]  # the demo's systems only


def test_the_validation_strata_analysis_scores_each_connector_per_stratum(experiment, capsys):
    """`examples/analysis/validation_strata.py`: one line per decoding and stratum, covering every validation
    question of the task, with the stratum's positives as the dataset labels them."""
    import collections
    import importlib.util
    from pathlib import Path

    out, _ = experiment
    path = Path(__file__).resolve().parents[1] / "examples" / "analysis" / "validation_strata.py"
    spec = importlib.util.spec_from_file_location("validation_strata", path)
    analysis = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(analysis)
    connector = out / "runs" / "bev_injection" / "connector"
    cache = get_preset("smoke").cache_name("camera+lidar")
    with contextlib.redirect_stderr(io.StringIO()):
        assert analysis.main([str(out / "dataset"), str(connector), "--preset", "smoke", "--cache", cache,
                              "--task", "los"]) == 0  # fmt: skip
    lines = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    samples = load_samples(out / "dataset", "validation").filter(lambda task: task == "los", input_columns="task")
    expected = collections.Counter(zip(samples["stratum"], samples["label"], strict=True))
    assert {line["decoding"] for line in lines} == {"likelihood", "readout"}  # the smoke connector has a readout
    for decoding in ("likelihood", "readout"):
        rows = {line["stratum"]: line for line in lines if line["decoding"] == decoding}
        assert {s: (r["n"], r["positives"]) for s, r in rows.items()} == {
            s: (expected[(s, 0)] + expected[(s, 1)], expected[(s, 1)]) for s, _ in expected
        }
        assert all(0.0 <= r["balanced_accuracy"] <= 1.0 for r in rows.values())


def test_ask_answers_one_test_sample_like_the_evaluation(experiment, capsys):
    from bev_connector.cli import main

    out, _ = experiment
    evaluation = json.loads((out / "runs" / "bev_injection" / "evaluation.json").read_text())
    sample_id = evaluation["generation"]["records"][0]["sample_id"]
    argv = ["ask", "--connector", str(out / "runs" / "bev_injection" / "connector"), "--dataset",
            str(out / "dataset"), "--sample-id", sample_id, "--cache", "camera+lidar", "--json",
            "--max-new-tokens", str(get_preset("smoke").max_new_tokens), "--repeat", "2"]  # fmt: skip
    assert main(argv) == 0
    answer = json.loads(capsys.readouterr().out)
    assert answer["split"] == "test" and answer["num_queries"] == 2
    assert answer["latency_s"] > 0 and answer["latency_median_s"] > 0
    # one query through `ask` gives the text the batched evaluation generated for the same sample
    assert answer["answer"] == evaluation["generation"]["texts"][sample_id]
    assert answer["backbone_dtype"] == "float32"
    assert main([*argv, "--dtype", "bfloat16"]) == 0
    assert json.loads(capsys.readouterr().out)["backbone_dtype"] == "bfloat16"
    assert main([*argv[:5], "--sample-id", "999/0/los/0"]) == 2  # a user error: one line, exit status 2
    assert "bev-connector: error: sample_id '999/0/los/0' is in no split" in capsys.readouterr().err


def test_training_fields_from_the_command_line_reach_every_run(tmp_path):
    import argparse

    from bev_connector.experiments.cli import configure, preset_from_args
    from bev_connector.experiments.runner import ExperimentRunner

    parser = argparse.ArgumentParser()
    configure(parser)
    args = parser.parse_args(["--preset", "smoke", "--out", "x", "--training", "alignment_steps=3",
                              "--training", "learning_rate=2e-3"])  # fmt: skip
    preset = preset_from_args(args)
    assert preset.training["alignment_steps"] == 3  # YAML keeps "2e-3" a string; the recipe's flag type reads it
    assert preset.training["max_steps"] == get_preset("smoke").training["max_steps"]
    runner = ExperimentRunner(preset, tmp_path / "x")
    for run in plan_runs(preset):
        argv = runner.recipe_argv(run, "camera+lidar")
        training_args = parse_recipe_args(argv)[3]
        # a run's own training fields define it (the paper's recipe has no alignment) and stay
        expected = run.training.get("alignment_steps", 3)
        assert (training_args.alignment_steps, training_args.learning_rate) == (expected, 2e-3), run.name
    assert any(run.training for run in plan_runs(preset))
    for bad, message in (("alignment_step=3", "unknown field.*did you mean 'alignment_steps'"),
                         ("output_dir=y", "the experiment runner sets output_dir itself"),
                         ("alignment_steps", "expects FIELD=VALUE")):  # fmt: skip
        with pytest.raises(ValueError, match=message):
            preset_from_args(parser.parse_args(["--out", "x", "--training", bad]))


def test_a_drawn_set_of_test_questions_is_what_every_system_is_scored_on(experiment, tmp_path):
    out, _ = experiment
    test = load_samples(out / "dataset", "test")
    counts = {task: test["task"].count(task) for task in ("los", "availability", "blockage")}
    preset = get_preset("smoke").replace(test_questions={"los": 3})
    runner = ExperimentRunner(preset, tmp_path / "drawn", out / "dataset", progress=False,
                              systems=["bev_injection", "lstm"])  # fmt: skip
    results = runner.run()
    drawn = json.loads((tmp_path / "drawn" / "test_questions.json").read_text())
    assert drawn["counts"] == {**counts, "los": 3} and len(drawn["sample_ids"]) == sum(counts.values()) - counts["los"] + 3
    for name, decoding in (("bev_injection", "likelihood"), ("bev_injection", "readout"), ("lstm", "head"),
                           ("majority", "reference")):  # fmt: skip
        metrics = results["systems"][name]["evaluations"][decoding]["metrics"]
        assert metrics["los"]["support"] == 3, name
        assert metrics["availability"]["support"] == counts["availability"], name
    with pytest.raises(ValueError, match="not in split"):
        config = BevConnectorConfig.from_pretrained(tmp_path / "drawn" / "runs" / "bev_injection" / "connector")
        BevInstructionDataset(out / "dataset", "test", None, config, sample_ids=["0/0/nowhere/0"])


def test_the_perception_oracle_replaces_the_encoder_for_every_system(experiment, tmp_path):
    import shutil

    from bev_connector.experiments.cli import configure, preset_from_args

    out, _ = experiment
    dataset = tmp_path / "dataset"
    shutil.copytree(out / "dataset", dataset, ignore=shutil.ignore_patterns("bev_cache"))
    parser = __import__("argparse").ArgumentParser()
    configure(parser)
    preset = preset_from_args(parser.parse_args(["--preset", "smoke", "--out", "x", "--features", "visible_ground_truth"]))
    assert preset.modalities == ("camera+lidar",)
    runner = ExperimentRunner(preset, tmp_path / "oracle", dataset, progress=False,
                              systems=["bev_injection", "collaborative_lstm"])  # fmt: skip
    results = runner.run()
    assert results["setup"]["features"].startswith("perception oracle")
    assert not (tmp_path / "oracle" / "encoders").exists()  # no encoder was trained
    assert sorted(p.name for p in (dataset / "bev_cache").iterdir()) == ["visible-ground-truth"]
    config = BevConnectorConfig.from_pretrained(tmp_path / "oracle" / "runs" / "bev_injection" / "connector")
    assert (config.bev_channels, config.modality) == (4, "lidar")  # one-hot classes, seen by LiDAR
    for name in ("bev_injection", "collaborative_lstm", "oracle_shared_visible"):
        assert results["systems"][name]["evaluations"], name
    with pytest.raises(ValueError, match="modalities"):
        get_preset("smoke").replace(features="visible_ground_truth")


def test_a_rerun_with_other_training_flags_refuses_to_reuse_the_trained_connectors(experiment, tmp_path):
    """A finished connector is reused only when this invocation would train it the same way."""
    out, results = experiment
    record = json.loads((out / "runs" / "bev_injection" / "connector" / "all_results.json").read_text())
    planned = results["commands"]["train"]["bev_injection"]
    assert record["fingerprint"] and record["command"] == planned
    changed = get_preset("smoke").replace(training={**get_preset("smoke").training, "learning_rate": 3e-3})
    with pytest.raises(ValueError, match="runs: bev_injection: .* trained with other flags .*--learning_rate 0.003"):
        run_experiments(changed, out, progress=False)
    from bev_connector.experiments.runner import check_trained_as_planned

    dataset = out / "dataset"
    assert f"--dataset_dir {dataset}" in planned
    # a flag spelled out at its default value, the progress bars off, another dataset folder: the same training
    for same in (planned + " --alignment_eval_steps 0", planned + " --disable_tqdm True",
                 planned.replace(str(dataset), str(tmp_path / "moved"))):  # fmt: skip
        check_trained_as_planned("bev_injection", tmp_path, same, planned, dataset)
    check_trained_as_planned("bev_injection", tmp_path, None, planned, dataset)  # nothing to check against
    for other in (planned + " --learning_rate 0.003", planned + " --no_such_flag 1"):
        with pytest.raises(ValueError, match="trained by: .*(--learning_rate 0.003|--no_such_flag)"):
            check_trained_as_planned("bev_injection", tmp_path, other, planned, dataset)


def test_every_benchmark_run_builds_a_valid_connector_config(tmp_path):
    """The benchmark preset's readout start holds for every run with a readout token; the paper's recipe has none."""
    preset = get_preset("benchmark")
    runner = ExperimentRunner(preset, tmp_path / "x", dataset_dir=tmp_path / "data")
    for run in plan_runs(preset):
        _, _, connector_args, training_args = parse_recipe_args(runner.recipe_argv(run, "camera+lidar"))
        config = BevConnectorConfig(**connector_args.overrides())
        assert config.readout_from_answers == (run.name != "lm_loss_only"), run.name
        assert training_args.alignment_steps == (0 if run.name == "lm_loss_only" else 1600), run.name


def test_a_connector_field_of_the_preset_is_replaced_from_the_command_line(tmp_path):
    """`--training readout_from_answers=false` turns off the preset's readout start (merged after the training
    fields, the preset's own value would otherwise win)."""
    import argparse

    from bev_connector.experiments.cli import configure, preset_from_args

    parser = argparse.ArgumentParser()
    configure(parser)
    for value, expected in (("false", False), ("true", True)):
        args = parser.parse_args(["--preset", "benchmark", "--out", "x", "--training", f"readout_from_answers={value}"])
        preset = preset_from_args(args)
        runner = ExperimentRunner(preset, tmp_path / "x", dataset_dir=tmp_path / "data")
        for run in plan_runs(preset):
            connector_args = parse_recipe_args(runner.recipe_argv(run, "camera+lidar"))[2]
            config = BevConnectorConfig(**connector_args.overrides())
            # the paper's recipe has no readout token, so its own field still wins
            assert config.readout_from_answers == (expected and run.name != "lm_loss_only"), (run.name, value)
