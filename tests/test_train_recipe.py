"""The tiny training recipe end to end on a real smoke dataset: connector-only checkpoints, frozen backbone,
best-checkpoint selection, resuming, two CPU processes and clear errors."""

from __future__ import annotations

import json
import math
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from huggingface_hub import ModelCard
from safetensors.torch import load_file
from smoke_dataset import CACHE_NAME, smoke_dataset

from bev_connector import attach
from bev_connector.backbones.loading import load_backbone
from bev_connector.data.dataset import load_samples
from bev_connector.training.arguments import parse_recipe_args
from bev_connector.training.recipe import run_training
from bev_connector.training.trainer import PROBE_STATE_FILE, load_connector_weights

ROOT = Path(__file__).resolve().parents[1]
TINY = str(ROOT / "recipes" / "configs" / "tiny.yaml")
CHECKPOINT_FILES = {"config.json", "model.safetensors", "optimizer.pt", "rng_state.pth", "scheduler.pt", "trainer_state.json"}  # fmt: skip


def _train(smoke: Path, output_dir: Path, *flags: str):
    # The smoke preset has one episode, so its only non-empty split (train) also serves for evaluation.
    argv = ["--config", TINY, "--dataset_dir", str(smoke), "--cache_name", CACHE_NAME, "--eval_split", "train",
            "--output_dir", str(output_dir), *flags]  # fmt: skip
    return run_training(*parse_recipe_args(argv))


def _checkpoints(result) -> list[Path]:
    """The run's checkpoint folders, by step."""
    return sorted(Path(result.output_dir).glob("checkpoint-*"), key=lambda p: int(p.name.split("-")[1]))


def _losses(log_history: list[dict]) -> dict[int, float]:
    return {entry["step"]: entry["loss"] for entry in log_history if "loss" in entry}


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    return smoke_dataset(str(tmp_path_factory.getbasetemp()))


@pytest.fixture(scope="module")
def trained(smoke, tmp_path_factory):
    """9 steps, evaluated and saved every 3 (tiny.yaml), best checkpoint by evaluation loss."""
    return _train(smoke, tmp_path_factory.mktemp("tiny_run"), "--max_steps", "9")


def test_checkpoints_hold_the_connector_only(trained):
    out = Path(trained.output_dir)
    checkpoints = sorted(p.name for p in out.glob("checkpoint-*"))
    assert {p.name for p in out.iterdir()} - set(checkpoints) == {"README.md", "all_results.json", "config.json",
                                                                  "model.safetensors"}  # fmt: skip
    assert len(checkpoints) == 2 and "checkpoint-9" in checkpoints  # save_total_limit: 2 (the best is kept)
    connector_keys = set(trained.model.connector.state_dict())
    assert set(load_file(out / "model.safetensors")) == connector_keys
    for checkpoint in checkpoints:
        folder = out / checkpoint
        assert {p.name for p in folder.iterdir()} == CHECKPOINT_FILES
        assert set(load_file(folder / "model.safetensors")) == connector_keys
        # The optimizer holds state for the connector's trainable tensors only.
        state = torch.load(folder / "optimizer.pt", weights_only=True)["state"]
        trainable = [p for p in trained.model.parameters() if p.requires_grad]
        assert len(state) == len(trainable)
        assert sum(s["exp_avg"].numel() for s in state.values()) == sum(p.numel() for p in trainable)
    assert trained.num_trainable_parameters == sum(p.numel() for p in trained.model.connector.parameters())


def test_backbone_is_unchanged_and_the_connector_moved(trained):
    fresh, _ = load_backbone("tiny:llama", seed=0)  # the same seeded random weights the recipe started from
    trained_state = trained.model.backbone.state_dict()
    assert set(trained_state) == set(fresh.state_dict())
    for name, value in fresh.state_dict().items():
        assert torch.equal(trained_state[name], value), name
    assert not trained.model.backbone.training  # the frozen backbone stayed in eval mode
    early, late = (load_file(folder / "model.safetensors") for folder in _checkpoints(trained))
    assert any(not torch.equal(early[k], late[k]) for k in early)


def test_best_checkpoint_is_saved_with_its_card(trained):
    out = Path(trained.output_dir)
    evaluations = {e["step"]: e["eval_loss"] for e in trained.log_history if "eval_loss" in e and "step" in e}
    best_step = min(evaluations, key=lambda step: (evaluations[step], step))
    assert trained.best_checkpoint == str(out / f"checkpoint-{best_step}")
    final, best = (
        load_file(out / "model.safetensors"),
        load_file(Path(trained.best_checkpoint) / "model.safetensors"),
    )
    assert all(torch.equal(final[k], best[k]) for k in final)
    card = ModelCard.load(out / "README.md")
    assert card.data.library_name == "bev-connector"
    assert f"| train | loss | {trained.metrics['train']['loss']:.4f} |" in card.text
    assert json.loads((out / "all_results.json").read_text())["metrics"] == trained.metrics


def test_resume_from_a_checkpoint_reproduces_the_uninterrupted_run(trained, smoke, tmp_path):
    out = tmp_path / "resumed"
    out.mkdir()
    # Keep only the earlier checkpoint of the 9-step run (step 3 or 6) and continue from it.
    start = _checkpoints(trained)[0]
    shutil.copytree(start, out / start.name)
    resumed = _train(smoke, out, "--max_steps", "9", "--resume_from_checkpoint", "last")
    reference, continued = _losses(trained.log_history), _losses(resumed.log_history)
    assert sorted(continued) == list(
        range(1, 10)
    )  # the steps before come from the checkpoint's trainer state
    for step in range(int(start.name.split("-")[1]) + 1, 10):
        assert continued[step] == pytest.approx(reference[step], rel=1e-5, abs=1e-6), step


def _free_port() -> int:
    """A port nobody listens on: the launcher's default (29500) collides with any other run on the machine."""
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def _train_in_two_processes(smoke: Path, out: Path, *flags: str) -> subprocess.CompletedProcess:
    """The tiny recipe, 3 steps, under `accelerate launch` with the 2-process CPU DDP config."""
    command = [
        sys.executable, "-m", "accelerate.commands.launch", "--config_file",
        str(ROOT / "recipes" / "accelerate" / "cpu_ddp.yaml"), "--main_process_port", str(_free_port()),
        str(ROOT / "recipes" / "train.py"),
        "--config", TINY, "--dataset_dir", str(smoke), "--cache_name", CACHE_NAME, "--eval_split", "train",
        "--output_dir", str(out), "--max_steps", "3", *flags,
    ]  # fmt: skip
    done = subprocess.run(command, env={**os.environ, "OMP_NUM_THREADS": "1"}, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-4000:]
    return done


def test_two_cpu_processes(smoke, tmp_path):
    out = tmp_path / "ddp"
    done = _train_in_two_processes(smoke, out)
    assert done.stdout.count('"output_dir"') == 1  # one summary, from the main process
    state = json.loads((out / "checkpoint-3" / "trainer_state.json").read_text())
    first = next(e for e in state["log_history"] if e.get("step") == 1)
    # Each optimizer step consumed 2 processes x 4 samples: an epoch of N samples takes ceil(N / 8) steps
    # (one process would take ceil(N / 4)).
    num_samples = len(load_samples(smoke, "train"))
    assert first["epoch"] == pytest.approx(1 / math.ceil(num_samples / 8))
    assert math.ceil(num_samples / 8) != math.ceil(num_samples / 4)
    assert set(load_file(out / "model.safetensors")) and (out / "README.md").is_file()


def test_joint_training_in_two_cpu_processes(smoke, tmp_path):
    """The joint probe is a submodule of the DDP-wrapped model: it trains, is checkpointed once and is evaluated."""
    out = tmp_path / "ddp_joint"
    _train_in_two_processes(smoke, out, "--probe_loss_weight", "1")
    probe = torch.load(out / "checkpoint-3" / PROBE_STATE_FILE)
    assert probe and all(torch.isfinite(value).all() for value in probe.values())
    state = json.loads((out / "checkpoint-3" / "trainer_state.json").read_text())
    evaluation = next(e for e in state["log_history"] if "eval_loss" in e)
    assert any(key.startswith("eval_probe_accuracy_") for key in evaluation)
    assert PROBE_STATE_FILE not in {
        p.name for p in out.iterdir()
    }  # the connector folder holds the connector only


def test_bad_inputs_get_clear_errors(trained, smoke, tmp_path):
    with pytest.raises(ValueError, match=r"split 'valid' is not in .*available splits"):
        _train(smoke, tmp_path / "a", "--train_split", "valid")
    with pytest.raises(ValueError, match="hidden size mismatch"):
        _train(smoke, tmp_path / "b", "--backbone", "tiny:llama:64", "--connector_path", trained.output_dir)
    backbone, tokenizer = load_backbone("tiny:llama:64")
    wider = attach(
        backbone, tokenizer=tokenizer, bev_channels=8, bev_height=32, bev_width=32, temporal_num_heads=1
    )
    with pytest.raises(ValueError, match="llm_hidden_size=32, but the backbone's hidden size is 64"):
        load_connector_weights(wider, Path(trained.output_dir) / "checkpoint-9")
    with pytest.raises(ValueError, match="resume_from_checkpoint='last': no checkpoint"):
        _train(smoke, tmp_path / "c", "--resume_from_checkpoint", "last")


def test_activation_checkpointing_is_forwarded_to_the_backbone(smoke, tmp_path):
    plain = _train(smoke, tmp_path / "plain", "--max_steps", "2", "--eval_strategy", "no", "--save_strategy", "no",
                   "--load_best_model_at_end", "false")  # fmt: skip
    checkpointed = _train(smoke, tmp_path / "checkpointed", "--max_steps", "2", "--eval_strategy", "no",
                          "--save_strategy", "no", "--load_best_model_at_end", "false",
                          "--activation_checkpointing", "true")  # fmt: skip
    assert checkpointed.model.is_gradient_checkpointing and not plain.model.is_gradient_checkpointing
    # Recomputing activations changes memory, not the numbers.
    for step, loss in _losses(plain.log_history).items():
        assert _losses(checkpointed.log_history)[step] == pytest.approx(loss, rel=1e-5), step
    # And it really recomputes: a checkpointed decoder layer runs again during the backward pass.
    assert _layer_calls_per_step(checkpointed.model, smoke) == 2
    assert _layer_calls_per_step(plain.model, smoke) == 1


def _layer_calls_per_step(model, smoke: Path) -> int:
    from bev_connector.data.collator import METADATA_KEYS, BevDataCollator
    from bev_connector.data.dataset import BevInstructionDataset

    tokenizer = load_backbone("tiny:llama")[1]
    dataset = BevInstructionDataset(smoke, "train", tokenizer, model.config, cache=CACHE_NAME, max_samples=2)
    batch = BevDataCollator(pad_token_id=tokenizer.pad_token_id, keep_metadata=False)(
        [dataset[0], dataset[1]]
    )
    calls = []
    # transformers checkpoints the layer's forward (its own hooks fire once); its sub-modules run again.
    hook = model.backbone.model.layers[0].mlp.register_forward_pre_hook(lambda *_: calls.append(1))
    try:
        model.train()
        model(**{k: v for k, v in batch.items() if k not in METADATA_KEYS}).loss.backward()
    finally:
        hook.remove()
    return len(calls)


def test_the_training_prompt_is_saved_and_evaluation_uses_it(smoke, tmp_path):
    from bev_connector import BevConnectorConfig
    from bev_connector.data.dataset import BevInstructionDataset

    prompt = "You predict the RSU link."
    result = _train(smoke, tmp_path / "run", "--max_steps", "1", "--eval_strategy", "no", "--save_strategy", "no",
                    "--load_best_model_at_end", "False", "--system_prompt", prompt)  # fmt: skip
    config = BevConnectorConfig.from_pretrained(result.output_dir)
    assert config.system_prompt == prompt
    _, tokenizer = load_backbone("tiny:llama", seed=0)
    # Without a prompt of its own, a dataset built for the saved connector is tokenised under the training one.
    trained_on = BevInstructionDataset(
        smoke, "train", tokenizer, config, cache=CACHE_NAME, system_prompt=prompt
    )
    default = BevInstructionDataset(smoke, "train", tokenizer, config, cache=CACHE_NAME)
    other = BevInstructionDataset(smoke, "train", tokenizer, config, cache=CACHE_NAME, system_prompt="Hi.")
    assert default.input_ids == trained_on.input_ids != other.input_ids


def test_the_train_subcommand_runs_the_same_recipe(trained, smoke, tmp_path, capsys):
    """`bev-connector train` takes the recipe's flags (here a packaged config by name) and trains the same model."""
    from bev_connector.cli import main

    out = tmp_path / "cli_run"
    argv = ["train", "--config", "tiny", "--dataset_dir", str(smoke), "--cache_name", CACHE_NAME, "--eval_split",
            "train", "--output_dir", str(out), "--max_steps", "9"]  # fmt: skip
    assert main(argv) == 0
    assert f'"output_dir": {json.dumps(str(out))}' in capsys.readouterr().out  # the recipe's closing summary
    ours = load_file(out / "model.safetensors")
    reference = load_file(Path(trained.output_dir) / "model.safetensors")
    assert set(ours) == set(reference)
    assert all(torch.equal(ours[k], reference[k]) for k in ours)
    assert "bev-connector train --config tiny" in (out / "README.md").read_text()  # the card's reproduce line
    with pytest.raises(SystemExit) as stop:
        main(["train", "--help"])
    assert stop.value.code == 0 and "--alignment_steps" in capsys.readouterr().out  # the recipe's own help
