"""Stage-1 alignment (`bev_connector.training.probe_training`) on a real smoke dataset with a tiny backbone: the connector and
a label probe fit the training labels without the LLM, only the connector changes, and the recipe runs it
before the LM loss, records it and skips it on resume. Joint training keeps the probe's loss beside the LM loss,
reports the probe's accuracy, checkpoints the probe and never saves it with the connector."""

from __future__ import annotations

import importlib.util
import json
import shutil
from pathlib import Path

import pytest
import torch
from huggingface_hub import ModelCard
from safetensors.torch import load_file
from smoke_dataset import CACHE_NAME, smoke_dataset
from torch.utils.data import Dataset

from bev_connector import BevConnectorConfig
from bev_connector.data.collator import METADATA_KEYS, BevDataCollator
from bev_connector.data.dataset import open_feature_cache
from bev_connector.tasks import TASKS
from bev_connector.training.arguments import ConnectorTrainingArguments, parse_recipe_args
from bev_connector.training.probe_training import LabelProbe, align_connector, probe_scores
from bev_connector.training.recipe import build_datasets, build_model, prepare_run, run_training
from bev_connector.training.trainer import PROBE_STATE_FILE, ConnectorTrainer

ROOT = Path(__file__).resolve().parents[1]
TINY = str(ROOT / "recipes" / "configs" / "tiny.yaml")


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    return smoke_dataset(str(tmp_path_factory.getbasetemp()))


def _args(smoke: Path, output_dir: Path, *flags: str):
    argv = ["--config", TINY, "--dataset_dir", str(smoke), "--cache_name", CACHE_NAME, "--eval_split", "train",
            "--output_dir", str(output_dir), *flags]  # fmt: skip
    return parse_recipe_args(argv)


class _Relabelled(Dataset):
    """The dataset's items with labels alternating along the item order, so each task has both classes (the
    smoke episode alone has one class per task)."""

    def __init__(self, base: Dataset) -> None:
        self.base = base

    def __len__(self) -> int:
        return len(self.base)

    def __getitem__(self, index: int) -> dict:
        return {**self.base[index], "class_label": (index // len(TASKS)) % 2}


def test_alignment_fits_the_training_labels_and_moves_only_the_connector(smoke, tmp_path):
    model_args, data_args, connector_args, training_args = _args(smoke, tmp_path)
    cache = open_feature_cache(data_args.dataset_dir, data_args.cache_name)
    torch.manual_seed(0)
    model, tokenizer = build_model(model_args, connector_args.overrides(), cache)
    datasets = build_datasets(data_args, tokenizer, model.connector.config, cache, seed=0)
    collator = BevDataCollator(pad_token_id=int(tokenizer.pad_token_id), keep_metadata=True)
    backbone_before = {k: v.clone() for k, v in model.backbone.state_dict().items()}
    connector_before = {k: v.clone() for k, v in model.connector.state_dict().items()}
    train = _Relabelled(datasets["train"])
    tasks_and_labels = {
        (item["task_index"], item["class_label"]) for item in (train[i] for i in range(len(train)))
    }
    assert len(tasks_and_labels) == 2 * len(TASKS)  # both classes of every task
    result = align_connector(
        model, train, collator, steps=150, tasks=TASKS, batch_size=8, seed=0, eval_dataset=train, log_every=50
    )
    assert result.steps == 150 and [step for step, _ in result.loss_history] == [50, 100, 150]
    assert result.loss_history[-1][1] < 0.1 < 0.5 < result.loss_history[0][1]  # measured: 0.70 -> 0.02
    assert all(result.validation_accuracy[task] == 1.0 for task in TASKS)  # half of each task is each class
    for name, value in model.backbone.state_dict().items():
        assert torch.equal(value, backbone_before[name]), name
    assert any(not torch.equal(v, connector_before[k]) for k, v in model.connector.state_dict().items())
    assert not any("probe" in name for name in model.state_dict())  # the probe is not kept


class _Flipped(Dataset):
    """A dataset's items with every label flipped: the better the probe fits the base, the worse it scores here."""

    def __init__(self, base: Dataset) -> None:
        self.base = base

    def __len__(self) -> int:
        return len(self.base)

    def __getitem__(self, index: int) -> dict:
        item = self.base[index]
        return {**item, "class_label": 1 - item["class_label"]}


def _relabelled_setup(smoke: Path, output_dir: Path):
    """A seeded tiny model on the smoke cache, its `_Relabelled` training split and the collator."""
    model_args, data_args, connector_args, _ = _args(smoke, output_dir)
    cache = open_feature_cache(data_args.dataset_dir, data_args.cache_name)
    torch.manual_seed(0)
    model, tokenizer = build_model(model_args, connector_args.overrides(), cache)
    datasets = build_datasets(data_args, tokenizer, model.connector.config, cache, seed=0)
    collator = BevDataCollator(pad_token_id=int(tokenizer.pad_token_id), keep_metadata=True)
    return model, _Relabelled(datasets["train"]), collator


def test_alignment_scored_on_validation_keeps_the_best_connector_not_the_last(smoke, tmp_path):
    model, train, collator = _relabelled_setup(smoke, tmp_path)
    probe = LabelProbe(model.connector.config, len(TASKS))
    # scored on the flipped labels, the connector gets worse as it learns the training labels: the first
    # scoring is the best one, and the connector that comes back must be that one
    result = align_connector(model, train, collator, steps=120, tasks=TASKS, batch_size=8, seed=0,
                             eval_dataset=_Flipped(train), eval_every=40, probe=probe)  # fmt: skip
    steps = [step for step, _ in result.validation_history]
    means = [sum(scores.values()) / len(scores) for _, scores in result.validation_history]
    assert steps == [40, 80, 120] and means[-1] < means[0]
    assert result.best_step == steps[means.index(max(means))] == 40
    restored = probe_scores(model, probe, _Flipped(train), collator, 16, TASKS)
    assert {task: f["balanced_accuracy"] for task, f in restored.items()} == result.validation_history[0][1]
    assert {task: f["accuracy"] for task, f in restored.items()} == result.validation_accuracy
    assert result.summary()["best_step"] == 40
    with pytest.raises(ValueError, match="eval_every"):
        align_connector(model, train, collator, steps=2, tasks=TASKS, eval_every=1)


def test_probe_scores_give_accuracy_and_the_mean_recall_of_the_classes(smoke, tmp_path):
    model, train, collator = _relabelled_setup(smoke, tmp_path)
    probe = LabelProbe(model.connector.config, len(TASKS))
    scores = probe_scores(model, probe, train, collator, 8, TASKS)
    # recomputed here from the probe's verdicts, one item at a time
    verdicts: dict[str, list[tuple[int, int]]] = {task: [] for task in TASKS}
    with torch.no_grad():
        for i in range(len(train)):
            batch = collator([train[i]])
            logit = probe(model.build_inputs(**{k: v for k, v in batch.items() if k not in METADATA_KEYS})[1],
                          batch["task_index"])  # fmt: skip
            verdicts[TASKS[int(batch["task_index"])]].append((int(logit.item() > 0), int(batch["class_label"])))
    for task, pairs in verdicts.items():
        accuracy = sum(p == y for p, y in pairs) / len(pairs)
        recalls = [sum(p == y for p, y in pairs if y == c) / sum(y == c for _, y in pairs) for c in (0, 1)]
        assert scores[task]["accuracy"] == pytest.approx(accuracy, abs=1e-4)
        assert scores[task]["balanced_accuracy"] == pytest.approx(sum(recalls) / 2, abs=1e-4)


class _LosOnly(Dataset):
    """The dataset's items labelled 1 for LoS questions and 0 for the others: for one frame the answer then
    depends on the question alone."""

    def __init__(self, base: Dataset) -> None:
        self.base = base

    def __len__(self) -> int:
        return len(self.base)

    def __getitem__(self, index: int) -> dict:
        item = self.base[index]
        return {**item, "class_label": int(item["task_index"] == TASKS.index("los"))}


@pytest.mark.parametrize(
    "flags, reads_the_instruction",
    [
        ((), True),  # the instruction-aware Q-Former
        (("--use_qformer", "false"), False),
        (("--use_qformer", "false", "--instruction_aware_link_token", "true"), True),  # the link token alone
    ],
)
def test_a_shared_probe_tells_the_tasks_apart_only_through_the_instruction(
    smoke, tmp_path, flags, reads_the_instruction
):
    model_args, data_args, connector_args, training_args = _args(smoke, tmp_path, *flags)
    cache = open_feature_cache(data_args.dataset_dir, data_args.cache_name)
    torch.manual_seed(0)
    model, tokenizer = build_model(model_args, connector_args.overrides(), cache)
    assert model.connector.config.use_qformer is not ("--use_qformer" in flags)
    datasets = build_datasets(data_args, tokenizer, model.connector.config, cache, seed=0)
    collator = BevDataCollator(pad_token_id=int(tokenizer.pad_token_id), keep_metadata=True)
    train = _LosOnly(datasets["train"])
    result = align_connector(model, train, collator, steps=100, tasks=TASKS, batch_size=8, seed=0,
                             eval_dataset=train, probe_head="shared")  # fmt: skip
    accuracy = result.validation_accuracy
    if reads_the_instruction:
        # The instruction-aware Q-Former, or the instruction-aware link token, routes: the one read-out answers
        # each task.
        assert all(accuracy[task] == 1.0 for task in TASKS), accuracy
    else:
        # Without either the tokens of a frame are the same for every question, so one read-out cannot tell a
        # LoS question (label 1) from an availability question (label 0) on the same frame.
        assert accuracy["los"] + accuracy["availability"] < 2.0, accuracy


def test_the_probe_head_is_checked():
    config = BevConnectorConfig(llm_hidden_size=8)
    shared = LabelProbe(config, len(TASKS), head="shared")
    assert shared.classifier.out_features == 1
    assert LabelProbe(config, len(TASKS)).classifier.out_features == len(TASKS)
    with pytest.raises(ValueError, match="probe head must be one of"):
        LabelProbe(config, len(TASKS), head="both")


def test_the_recipe_aligns_first_records_it_and_skips_it_on_resume(smoke, tmp_path, capsys):
    out = tmp_path / "aligned"
    result = run_training(
        *_args(smoke, out, "--alignment_steps", "4", "--max_steps", "3", "--alignment_eval_steps", "2")
    )
    assert result.alignment is not None and result.alignment.steps == 4
    summary = json.loads((out / "all_results.json").read_text())["alignment"]
    assert summary["steps"] == 4 and set(summary["validation_probe_accuracy"]) <= set(TASKS)
    assert summary["best_step"] in (2, 4) and list(summary["validation_balanced_accuracy"]) == ["2", "4"]
    # printed when the stage ends, before the LM stage's logs
    printed = [json.loads(line) for line in capsys.readouterr().out.splitlines() if line.startswith('{"alignment"')]
    assert printed == [{"alignment": summary}]
    assert "First 4 steps of label-probe alignment without the LLM" in ModelCard.load(out / "README.md").text
    assert f"the connector of step {summary['best_step']} kept" in ModelCard.load(out / "README.md").text
    assert "per-task probe head" in ModelCard.load(out / "README.md").text
    assert set(load_file(out / "model.safetensors")) == set(result.model.connector.state_dict())

    resumed_dir = tmp_path / "resumed"
    resumed_dir.mkdir()
    shutil.copytree(out / "checkpoint-3", resumed_dir / "checkpoint-3")
    resumed = run_training(
        *_args(
            smoke,
            resumed_dir,
            "--alignment_steps",
            "4",
            "--max_steps",
            "3",
            "--resume_from_checkpoint",
            "last",
        )
    )
    assert resumed.alignment is None  # the checkpoint already holds the aligned connector
    assert json.loads((resumed_dir / "all_results.json").read_text())["alignment"] is None

    with pytest.raises(ValueError, match="alignment_steps must be >= 0, got -1"):
        run_training(*_args(smoke, tmp_path / "bad", "--alignment_steps", "-1"))
    with pytest.raises(ValueError, match="alignment_eval_steps must be >= 0, got -2"):
        run_training(*_args(smoke, tmp_path / "bad", "--alignment_eval_steps", "-2"))


def test_joint_loss_is_the_lm_loss_plus_the_weighted_probe_loss(smoke, tmp_path):
    model_args, data_args, connector_args, training_args = _args(smoke, tmp_path, "--probe_loss_weight", "0.5")
    cache = open_feature_cache(data_args.dataset_dir, data_args.cache_name)
    torch.manual_seed(0)
    model, tokenizer = build_model(model_args, connector_args.overrides(), cache)
    datasets = build_datasets(data_args, tokenizer, model.connector.config, cache, seed=0)
    collator = BevDataCollator(pad_token_id=int(tokenizer.pad_token_id), keep_metadata=True)
    probe = LabelProbe(model.connector.config, len(TASKS))
    with pytest.raises(ValueError, match="probe_loss_weight > 0 needs a label_probe"):
        ConnectorTrainer(model=model, args=training_args, train_dataset=datasets["train"], eval_dataset=datasets["eval"],
                         data_collator=collator)  # fmt: skip
    trainer = ConnectorTrainer(
        model=model, args=training_args, train_dataset=datasets["train"], eval_dataset=datasets["eval"],
        data_collator=collator, label_probe=probe,
    )
    assert any(p is probe.classifier.weight for group in trainer.create_optimizer().param_groups
               for p in group["params"])  # fmt: skip
    batch = collator([datasets["train"][i] for i in range(4)])
    torch.manual_seed(1)
    joint = trainer.compute_loss(model, batch)
    outputs = model(**{k: v for k, v in batch.items() if k not in METADATA_KEYS})
    logits = probe(outputs.connector_output, batch["task_index"])
    expected = outputs.loss + 0.5 * torch.nn.functional.binary_cross_entropy_with_logits(
        logits, batch["class_label"].float()
    )
    torch.testing.assert_close(joint, expected)
    assert joint > outputs.loss  # the probe's BCE is positive


def test_the_recipe_trains_jointly_checkpoints_the_probe_and_saves_the_connector_only(smoke, tmp_path):
    out = tmp_path / "joint"
    flags = ("--probe_loss_weight", "1.0", "--alignment_steps", "2", "--max_steps", "3")
    result = run_training(*_args(smoke, out, *flags))
    validation = result.metrics["train"]  # the smoke recipe evaluates on the training split
    assert {f"probe_accuracy_{task}" for task in TASKS} & set(validation)
    for task in TASKS:
        if f"probe_accuracy_{task}" in validation:
            assert 0.0 <= validation[f"probe_accuracy_{task}"] <= 1.0
    assert not hasattr(result.model, "label_probe")
    assert set(load_file(out / "model.safetensors")) == set(result.model.connector.state_dict())
    assert not (out / PROBE_STATE_FILE).exists()
    saved_probe = torch.load(out / "checkpoint-3" / PROBE_STATE_FILE, weights_only=True)
    assert set(saved_probe) == {"classifier.weight", "classifier.bias"}
    assert "The label probe's loss (weight 1) was added" in ModelCard.load(out / "README.md").text

    # Resuming restores the probe with the connector: training one more step starts from the saved probe.
    resumed_dir = tmp_path / "resumed"
    resumed_dir.mkdir()
    shutil.copytree(out / "checkpoint-3", resumed_dir / "checkpoint-3")
    model_args, data_args, connector_args, training_args = _args(smoke, resumed_dir, *flags)
    cache = open_feature_cache(data_args.dataset_dir, data_args.cache_name)
    model, tokenizer = build_model(model_args, connector_args.overrides(), cache)
    datasets = build_datasets(data_args, tokenizer, model.connector.config, cache, seed=0)
    collator = BevDataCollator(pad_token_id=int(tokenizer.pad_token_id), keep_metadata=True)
    trainer = ConnectorTrainer(model=model, args=training_args, train_dataset=datasets["train"], eval_dataset=datasets["eval"],
                               data_collator=collator, label_probe=LabelProbe(model.connector.config, len(TASKS)))  # fmt: skip
    trainer._load_from_checkpoint(str(resumed_dir / "checkpoint-3"))
    for name, value in saved_probe.items():
        assert torch.equal(model.label_probe.state_dict()[name], value), name

    with pytest.raises(ValueError, match="probe_loss_weight must be >= 0, got -1"):
        run_training(*_args(smoke, tmp_path / "bad", "--probe_loss_weight", "-1"))


def test_the_lm_stage_can_train_the_token_projection_only(smoke, tmp_path):
    out = tmp_path / "projection"
    args = _args(smoke, out, "--max_steps", "2", "--lm_stage_trainable", "projection")
    initial, _, _ = prepare_run(*args[:3], args[3].seed)  # the connector run_training starts from
    result = run_training(*args)
    before, after = initial.connector.state_dict(), result.model.connector.state_dict()
    changed = {name for name in after if not torch.equal(after[name], before[name])}
    assert changed and all(name.startswith("projection.") for name in changed), sorted(changed)[:5]
    assert all(p.requires_grad for p in result.model.connector.parameters())  # left as attach() makes it
    assert "trained the final token projection only" in ModelCard.load(out / "README.md").text
    with pytest.raises(ValueError, match="lm_stage_trainable must be one of"):
        ConnectorTrainingArguments(output_dir=str(tmp_path / "bad"), lm_stage_trainable="all")


def test_alignment_rejects_an_unknown_schedule(smoke, tmp_path):
    model_args, data_args, connector_args, training_args = _args(smoke, tmp_path)
    cache = open_feature_cache(data_args.dataset_dir, data_args.cache_name)
    model, tokenizer = build_model(model_args, connector_args.overrides(), cache)
    datasets = build_datasets(data_args, tokenizer, model.connector.config, cache, seed=0)
    collator = BevDataCollator(pad_token_id=int(tokenizer.pad_token_id), keep_metadata=True)
    with pytest.raises(ValueError, match="alignment schedule must be one of"):
        align_connector(model, datasets["train"], collator, steps=2, tasks=TASKS, schedule="linear")


def test_alignment_probe_example_reports_each_chunk(smoke, tmp_path, capsys):
    spec = importlib.util.spec_from_file_location("alignment_probe", ROOT / "examples" / "analysis" / "alignment_probe.py")
    example = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(example)
    example.main(["--steps", "2,3", "--schedule", "constant", "--", "--config", TINY, "--dataset_dir", str(smoke),
                  "--cache_name", CACHE_NAME, "--eval_split", "train", "--output_dir", str(tmp_path / "unused"),
                  "--helper_fusion", "max"])  # fmt: skip
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines() if line.startswith("{")]
    assert [row["steps"] for row in rows] == [2, 5]
    for row in rows:
        assert set(row["validation"]) == set(row["train_subset"]) and set(row["validation"]) <= set(TASKS)
        assert all(0.0 <= value <= 1.0 for value in (*row["validation"].values(), *row["train_subset"].values()))
    assert not (tmp_path / "unused").exists()  # no checkpoint is written


def test_verdict_readout_example_matches_the_trainers_evaluation(smoke, tmp_path, capsys):
    spec = importlib.util.spec_from_file_location("verdict_readout", ROOT / "examples" / "analysis" / "verdict_readout.py")
    example = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(example)
    out = tmp_path / "trained"
    result = run_training(*_args(smoke, out, "--max_steps", "2"))
    capsys.readouterr()
    example.main(["--connector", str(out), "--splits", "train", "--train-stride", "1", "--", "--config", TINY,
                  "--dataset_dir", str(smoke), "--cache_name", CACHE_NAME, "--output_dir", str(tmp_path / "unused")])  # fmt: skip
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines() if line.startswith("{")]
    assert rows and {row["task"] for row in rows} <= set(TASKS)
    trainer_metrics = result.metrics["train"]  # the smoke recipe evaluates on the training split
    for row in rows:
        assert row["split"] == "train"
        assert row["accuracy"] == pytest.approx(trainer_metrics[f"accuracy_{row['task']}"], abs=1e-4)
        assert row["n"] == trainer_metrics[f"n_{row['task']}"]
        assert row["majority"] == pytest.approx(trainer_metrics[f"majority_{row['task']}"], abs=1e-4)


def _load_example(name: str):
    spec = importlib.util.spec_from_file_location(name, ROOT / "examples" / "analysis" / f"{name}.py")
    example = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(example)
    return example


def test_token_probe_fits_a_held_out_label_that_one_feature_carries():
    example = _load_example("token_probe")
    generator = torch.Generator().manual_seed(0)
    features = torch.randn(200, 6, generator=generator) * torch.tensor([1.0, 5.0, 1.0, 1.0, 1.0, 1.0])
    labels = (features[:, 2] > 0.3).long()  # one feature decides, on a scale unlike the others'
    probe = example.fit_logistic_probe(features[:150], labels[:150], l2=0.01)
    held_out = probe(features[150:])
    assert held_out.shape == (50,)
    assert ((held_out > 0).long() == labels[150:]).float().mean() >= 0.9
    noise = example.fit_logistic_probe(features[:150], torch.randint(0, 2, (150,), generator=generator), 0.01)
    assert abs(float(noise(features[150:]).mean())) < 1.0  # random labels: logits stay near the prior


def test_token_probe_example_reads_every_token_group_of_a_trained_connector(smoke, tmp_path, capsys):
    example = _load_example("token_probe")
    out = tmp_path / "trained"
    model_args, data_args, connector_args, training_args = _args(smoke, out, "--max_steps", "1")
    run_training(model_args, data_args, connector_args, training_args)
    model, tokenizer, datasets = prepare_run(
        *parse_recipe_args(["--config", TINY, "--dataset_dir", str(smoke), "--cache_name", CACHE_NAME,
                            "--eval_split", "train", "--output_dir", str(tmp_path / "unused"),
                            "--connector_path", str(out)])[:3], seed=0
    )  # fmt: skip
    collator = BevDataCollator(pad_token_id=int(tokenizer.pad_token_id), keep_metadata=True)
    groups, meta = example.token_groups(model.eval(), datasets["train"], collator, batch_size=4)
    hidden = model.connector.config.llm_hidden_size
    assert set(groups) == {"ego", "bev", "link"}  # the tiny recipe draws the link
    assert all(tuple(g.shape) == (len(datasets["train"]), hidden) for g in groups.values())
    assert meta.shape == (len(datasets["train"]), 2)
    capsys.readouterr()
    example.main(["--connector", str(out), "--eval-split", "train", "--", "--config", TINY, "--dataset_dir",
                  str(smoke), "--cache_name", CACHE_NAME, "--output_dir", str(tmp_path / "unused")])  # fmt: skip
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines() if line.startswith("{")]
    # one row per token group (and all three) for each task whose training samples hold both classes
    both = [t for i, t in enumerate(TASKS) if len(set(meta[meta[:, 0] == i, 1].tolist())) == 2]
    assert both and [(row["task"], row["tokens"]) for row in rows] == [
        (task, name) for task in both for name in ("ego", "bev", "link", "all")
    ]
    for row in rows:
        count = int((meta[:, 0] == TASKS.index(row["task"])).sum())
        assert row["split"] == "train" and row["n"] == row["n_fit"] == count
        assert row["auc"] == row["fit_auc"]  # scored on the samples it was fitted on
        assert 0.0 <= row["accuracy"] <= 1.0 and 0.5 <= row["majority"] <= 1.0
