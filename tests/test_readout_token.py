"""The readout token `F_read` (`use_readout_token`): the connector's own logit per task, embedded as the last
injected token; the label probe of the training recipe trains those logits and has no read-out of its own."""

from __future__ import annotations

import json

import pytest
import torch
from huggingface_hub import ModelCard
from safetensors.torch import load_file
from smoke_dataset import CACHE_NAME
from test_connector import B, build, make_inputs, relative_change, run, tiny_config
from test_link_geometry import _rsu
from test_probe_training import TINY, _args, _load_example, _Relabelled, smoke  # noqa: F401  (smoke: a fixture)
from torch import nn

from bev_connector import BevConnectorConfig
from bev_connector.data.collator import METADATA_KEYS, BevDataCollator
from bev_connector.data.dataset import open_feature_cache
from bev_connector.modeling_bev_connector import component_parameter_counts
from bev_connector.tasks import TASKS
from bev_connector.training.probe_training import LabelProbe, align_connector
from bev_connector.training.recipe import build_datasets, build_model, prepare_run, run_training


def test_the_readout_token_embeds_the_connectors_own_logits_after_the_other_tokens():
    plain = build(tiny_config(use_link_geometry=True))
    config = tiny_config(use_link_geometry=True, use_readout_token=True)
    model = build(config)
    assert config.num_injected_tokens == plain.config.num_injected_tokens + 1
    # Every other weight is the plain connector's, so the tokens before F_read are its tokens.
    missing, unexpected = model.load_state_dict(plain.state_dict(), strict=False)
    assert not unexpected and missing and all(name.startswith("readout_token.") for name in missing)
    inputs = {**make_inputs(), "rsu_position": _rsu()}
    out, reference = run(model, inputs), run(plain, inputs)
    assert out.inputs_embeds.shape == (B, config.num_injected_tokens, config.llm_hidden_size)
    torch.testing.assert_close(out.inputs_embeds[:, :-1], reference.inputs_embeds)
    torch.testing.assert_close(out.link_tokens, reference.link_tokens)
    assert out.readout_logits.shape == (B, config.num_readout_tasks)
    assert torch.equal(out.readout_tokens, out.inputs_embeds[:, -1:])
    readout = model.readout_token
    pooled = torch.cat([out.ego_tokens.mean(1), out.bev_tokens.mean(1), out.link_tokens[:, 0]], dim=-1)
    torch.testing.assert_close(out.readout_logits, readout.logits(readout.norm(pooled)))
    torch.testing.assert_close(out.readout_tokens[:, 0], readout.embedding(torch.tanh(out.readout_logits)))
    # it starts at the element scale of the LLM's embeddings, like the other tokens
    rms = out.readout_tokens.pow(2).mean().sqrt().item()
    assert 0.5 * config.target_embedding_std < rms < 2 * config.target_embedding_std
    # another read-out changes F_read and nothing else
    torch.nn.init.normal_(readout.logits.weight, std=1.0)
    changed = run(model, inputs)
    torch.testing.assert_close(changed.inputs_embeds[:, :-1], out.inputs_embeds[:, :-1])
    assert relative_change(changed.readout_tokens, out.readout_tokens) > 1e-2
    counts = component_parameter_counts(config)
    assert counts["readout_token"] == sum(p.numel() for p in readout.parameters()) > 0
    assert component_parameter_counts(plain.config)["readout_token"] == 0


def test_an_asked_task_readout_embeds_the_verdict_its_task_classifier_picks_along_one_direction():
    config = tiny_config(use_link_geometry=True, use_readout_token=True, readout_asked_task=True)
    model = build(config)
    readout = model.readout_token
    assert readout.embedding.weight.shape == (config.llm_hidden_size, 1)
    inputs = {**make_inputs(), "rsu_position": _rsu()}
    out = run(model, inputs)
    assert out.readout_task_logits.shape == out.readout_logits.shape == (B, config.num_readout_tasks)
    # a classifier sure of task k hands the LLM that task's verdict, whatever the other logits say
    torch.nn.init.zeros_(readout.task_classifier.weight)
    for task in range(config.num_readout_tasks):
        with torch.no_grad():
            readout.task_classifier.bias.copy_(torch.full((config.num_readout_tasks,), -30.0))
            readout.task_classifier.bias[task] = 30.0
        picked = run(model, inputs)
        verdict = torch.tanh(picked.readout_logits[:, task : task + 1])
        torch.testing.assert_close(picked.readout_tokens[:, 0], readout.embedding(verdict))
        torch.testing.assert_close(picked.inputs_embeds[:, :-1], out.inputs_embeds[:, :-1])
    # padding of the instruction does not change the pick
    padded = {**inputs, "instruction_embeds": torch.cat([inputs["instruction_embeds"],
              torch.randn(B, 3, config.llm_hidden_size)], 1)}  # fmt: skip
    padded["instruction_mask"] = torch.cat([torch.ones(B, 5), torch.zeros(B, 3)], 1).long()
    torch.testing.assert_close(run(model, padded).readout_task_logits, picked.readout_task_logits)
    padded["instruction_mask"][0] = 0  # a row without instruction tokens gets the classifier's bias, not NaN
    torch.testing.assert_close(run(model, padded).readout_task_logits[0], readout.task_classifier.bias)
    with pytest.raises(ValueError, match="readout_asked_task=True picks the verdict from the instruction"):
        run(model, {**inputs, "instruction_embeds": None})


def test_the_readout_settings_are_checked():
    with pytest.raises(ValueError, match="use_readout_token must be True or False"):
        BevConnectorConfig(use_readout_token="yes")
    with pytest.raises(ValueError, match="num_readout_tasks must be a positive integer"):
        BevConnectorConfig(use_readout_token=True, num_readout_tasks=0)
    with pytest.raises(ValueError, match="readout_asked_task=True needs use_readout_token=True"):
        BevConnectorConfig(readout_asked_task=True)
    config = BevConnectorConfig(llm_hidden_size=8, use_readout_token=True)
    assert list(LabelProbe(config, len(TASKS)).parameters()) == []
    with pytest.raises(ValueError, match="probed per task over its 3 readout logits"):
        LabelProbe(config, len(TASKS), head="shared")
    with pytest.raises(ValueError, match="probed per task over its 3 readout logits"):
        LabelProbe(config, 2)


def test_a_readout_from_answers_injects_the_llms_own_yes_and_no_embeddings():
    from bev_connector import attach
    from bev_connector.backbones.tiny_models import build_tiny_backbone

    llm, tokenizer = build_tiny_backbone("llama")
    fields = dict(bev_channels=8, bev_height=16, bev_width=16, num_frames=2, max_agents=3, num_query_tokens=4,
                  ego_token_grid=2, qformer_hidden_size=32, qformer_intermediate_size=64, use_readout_token=True,
                  readout_asked_task=True)  # fmt: skip
    model = attach(llm, tokenizer=tokenizer, readout_from_answers=True, **fields)
    table = llm.get_input_embeddings().weight
    first = {word: tokenizer(word, add_special_tokens=False)["input_ids"][0] for word in ("Yes", "No")}
    embedding = model.connector.readout_token.embedding
    torch.testing.assert_close(embedding(torch.tensor([[1.0]]))[0], table[first["Yes"]].detach())
    torch.testing.assert_close(embedding(torch.tensor([[-1.0]]))[0], table[first["No"]].detach())
    # a verdict in between lies on the segment from "No" to "Yes"; the weights stay trainable
    middle = embedding(torch.tensor([[0.5]]))[0]
    torch.testing.assert_close(middle, (0.75 * table[first["Yes"]] + 0.25 * table[first["No"]]).detach())
    assert embedding.weight.requires_grad and embedding.bias.requires_grad
    # the default keeps a random start, far from both words
    random_start = attach(build_tiny_backbone("llama")[0], tokenizer=tokenizer, **fields).connector.readout_token
    assert not torch.allclose(random_start.embedding(torch.tensor([[1.0]]))[0], table[first["Yes"]].detach())
    with pytest.raises(ValueError, match="pass tokenizer="):
        attach(build_tiny_backbone("llama")[0], readout_from_answers=True, **fields)
    with pytest.raises(ValueError, match="readout_from_answers=True needs readout_asked_task=True"):
        BevConnectorConfig(use_readout_token=True, readout_from_answers=True)


def test_alignment_trains_the_readout_logits_the_token_embeds(smoke, tmp_path):  # noqa: F811
    model_args, data_args, connector_args, _ = _args(smoke, tmp_path, "--use_readout_token", "true")
    cache = open_feature_cache(data_args.dataset_dir, data_args.cache_name)
    torch.manual_seed(0)
    model, tokenizer = build_model(model_args, connector_args.overrides(), cache)
    assert model.connector.readout_token is not None
    datasets = build_datasets(data_args, tokenizer, model.connector.config, cache, seed=0)
    collator = BevDataCollator(pad_token_id=int(tokenizer.pad_token_id), keep_metadata=True)
    train = _Relabelled(datasets["train"])
    probe = LabelProbe(model.connector.config, len(TASKS))
    result = align_connector(model, train, collator, steps=150, tasks=TASKS, batch_size=8, seed=0,
                             eval_dataset=train, log_every=50, probe=probe)  # fmt: skip
    assert result.loss_history[-1][1] < 0.1 < 0.5 < result.loss_history[0][1]
    assert all(result.validation_accuracy[task] == 1.0 for task in TASKS)
    # the probe's logits are the connector's own: their signs are the labels, and F_read carries them
    batch = collator([train[i] for i in range(12)])
    with torch.no_grad():
        _, output = model.build_inputs(**{k: v for k, v in batch.items() if k not in METADATA_KEYS})
    asked = output.readout_logits.gather(1, batch["task_index"].view(-1, 1)).squeeze(1)
    assert torch.equal((asked > 0).long(), batch["class_label"])
    expected = model.connector.readout_token.embedding(torch.tanh(output.readout_logits))
    torch.testing.assert_close(output.readout_tokens[:, 0], expected)


def test_alignment_trains_the_task_classifier_of_an_asked_task_readout(smoke, tmp_path):  # noqa: F811
    flags = ("--use_readout_token", "true", "--readout_asked_task", "true")
    model_args, data_args, connector_args, _ = _args(smoke, tmp_path, *flags)
    cache = open_feature_cache(data_args.dataset_dir, data_args.cache_name)
    torch.manual_seed(0)
    model, tokenizer = build_model(model_args, connector_args.overrides(), cache)
    datasets = build_datasets(data_args, tokenizer, model.connector.config, cache, seed=0)
    collator = BevDataCollator(pad_token_id=int(tokenizer.pad_token_id), keep_metadata=True)
    train = _Relabelled(datasets["train"])
    batch = collator([train[i] for i in range(len(train))])
    inputs = {k: v for k, v in batch.items() if k not in METADATA_KEYS}
    with torch.no_grad():
        before = model.build_inputs(**inputs)[1].readout_task_logits
    start_loss = nn.functional.cross_entropy(before, batch["task_index"]).item()
    probe = LabelProbe(model.connector.config, len(TASKS))
    # 3e-3: the tiny LLM's random 32-wide embeddings of the long prompt that every task shares differ little
    result = align_connector(model, train, collator, steps=300, tasks=TASKS, batch_size=8, seed=0,
                             eval_dataset=train, log_every=50, probe=probe, learning_rate=3e-3)  # fmt: skip
    assert all(result.validation_accuracy[task] == 1.0 for task in TASKS)
    with torch.no_grad():
        output = model.build_inputs(**inputs)[1]
    # the classifier learns the task from the instruction alone (slowly here: a uniform guess is ln 3 = 1.10)
    end_loss = nn.functional.cross_entropy(output.readout_task_logits, batch["task_index"]).item()
    assert end_loss < 0.6 * start_loss
    asked = output.readout_logits.gather(1, batch["task_index"].view(-1, 1))
    verdict = (output.readout_task_logits.softmax(-1) * torch.tanh(output.readout_logits)).sum(-1, keepdim=True)
    torch.testing.assert_close(output.readout_tokens[:, 0], model.connector.readout_token.embedding(verdict))
    assert torch.equal((asked[:, 0] > 0).long(), batch["class_label"])


def test_the_recipe_trains_and_saves_a_connector_with_a_readout_token(smoke, tmp_path):  # noqa: F811
    out = tmp_path / "readout"
    flags = ("--use_readout_token", "true", "--alignment_steps", "4", "--max_steps", "3",
             "--probe_loss_weight", "1.0")  # fmt: skip
    result = run_training(*_args(smoke, out, *flags))
    assert result.alignment is not None and result.alignment.steps == 4
    saved = json.loads((out / "config.json").read_text())
    assert saved["use_readout_token"] is True and saved["num_readout_tasks"] == len(TASKS)
    weights = load_file(out / "model.safetensors")
    assert set(weights) == set(result.model.connector.state_dict())
    assert any(name.startswith("readout_token.") for name in weights)
    assert not any("probe" in name for name in weights)
    metrics = json.loads((out / "all_results.json").read_text())["metrics"]
    assert {f"probe_accuracy_{task}" for task in TASKS} <= {k.removeprefix("eval_") for k in metrics["train"]}


def test_the_lm_stage_can_train_the_readout_token_only(smoke, tmp_path):  # noqa: F811
    out = tmp_path / "readout_only"
    flags = ("--use_readout_token", "true", "--readout_asked_task", "true", "--max_steps", "2",
             "--lm_stage_trainable", "readout", "--probe_loss_weight", "1.0")  # fmt: skip
    args = _args(smoke, out, *flags)
    initial, _, _ = prepare_run(*args[:3], args[3].seed)  # the connector run_training starts from
    result = run_training(*args)
    before, after = initial.connector.state_dict(), result.model.connector.state_dict()
    changed = {name for name in after if not torch.equal(after[name], before[name])}
    # the logits, the task classifier (LM and probe loss) and their embedding (LM loss) move, nothing else does
    moved = {"readout_token.logits.weight", "readout_token.task_classifier.weight", "readout_token.embedding.weight"}
    assert moved <= changed, sorted(changed)
    assert all(name.startswith("readout_token.") for name in changed), sorted(changed)[:5]
    assert "trained the readout token only" in ModelCard.load(out / "README.md").text
    with pytest.raises(ValueError, match="this connector has none: set use_readout_token: true"):
        run_training(*_args(smoke, tmp_path / "bad", "--max_steps", "2", "--lm_stage_trainable", "readout"))


def test_verdict_readout_reports_the_readout_logits_as_the_trainer_scores_them(smoke, tmp_path, capsys):  # noqa: F811
    example = _load_example("verdict_readout")
    out = tmp_path / "trained"
    flags = ("--use_readout_token", "true", "--probe_loss_weight", "1.0", "--max_steps", "2")
    result = run_training(*_args(smoke, out, *flags))
    capsys.readouterr()
    example.main(["--connector", str(out), "--splits", "train", "--train-stride", "1", "--", "--config", TINY,
                  "--dataset_dir", str(smoke), "--cache_name", CACHE_NAME, "--output_dir", str(tmp_path / "unused"),
                  "--use_readout_token", "true"])  # fmt: skip
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines() if line.startswith("{")]
    trainer_metrics = result.metrics["train"]  # the smoke recipe evaluates on the training split
    assert rows and {row["task"] for row in rows} <= set(TASKS)
    for row in rows:
        task = row["task"]
        assert row["accuracy"] == pytest.approx(trainer_metrics[f"accuracy_{task}"], abs=1e-4)
        assert row["readout_logit_accuracy"] == pytest.approx(
            trainer_metrics[f"probe_accuracy_{task}"], abs=1e-4
        )
