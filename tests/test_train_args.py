"""Recipe arguments: paper defaults, YAML configs, command-line overrides and clear errors."""

from __future__ import annotations

from pathlib import Path

import pytest

from bev_connector.training.arguments import parse_recipe_args

CONFIGS = Path(__file__).resolve().parents[1] / "recipes" / "configs"


def _write(tmp_path: Path, text: str) -> str:
    path = tmp_path / "config.yaml"
    path.write_text(text)
    return str(path)


def test_paper_protocol_is_the_default(tmp_path):
    _, _, connector, training = parse_recipe_args(["--output_dir", str(tmp_path)])
    assert training.optim == "adamw_torch"
    assert training.weight_decay == 0.05
    assert training.learning_rate == 1e-4
    assert training.lr_scheduler_type == "cosine"
    assert training.warmup_steps == 0.05  # a float < 1 is a share of the steps
    assert training.per_device_train_batch_size == 16
    assert training.num_train_epochs == 15
    assert training.eval_strategy == "epoch" and training.load_best_model_at_end
    assert training.metric_for_best_model == "eval_loss" and training.greater_is_better is False
    assert training.remove_unused_columns is False
    assert connector.overrides() == {}


def test_yaml_then_command_line_overrides(tmp_path):
    config = _write(
        tmp_path,
        "backbone: tiny:gpt2\nlearning_rate: 3e-4\nnum_query_tokens: 4\ntasks: [los, blockage]\n"
        f"output_dir: {tmp_path / 'from_yaml'}\nmax_steps: 10\n",
    )
    model, data, connector, training = parse_recipe_args(
        [
            "--config",
            config,
            "--max_steps",
            "3",
            "--output_dir",
            str(tmp_path / "cli"),
            "--use_qformer",
            "false",
        ]
    )
    assert model.backbone == "tiny:gpt2"
    assert training.learning_rate == 3e-4  # YAML's "3e-4" string converted with the flag's type
    assert training.max_steps == 3 and training.output_dir == str(tmp_path / "cli")
    assert data.tasks == ["los", "blockage"]
    assert connector.overrides() == {"num_query_tokens": 4, "use_qformer": False}
    assert training.weight_decay == 0.05  # untouched recipe default


def test_unknown_yaml_field_is_named(tmp_path):
    config = _write(tmp_path, "backbone: tiny:llama\nlearnig_rate: 1.0e-3\n")
    with pytest.raises(
        ValueError, match=r"unknown field\(s\).*'learnig_rate' \(did you mean 'learning_rate'\?\)"
    ):
        parse_recipe_args(["--config", config])


def test_missing_or_malformed_config_file(tmp_path):
    with pytest.raises(ValueError, match="no such file"):
        parse_recipe_args(["--config", str(tmp_path / "absent.yaml")])
    with pytest.raises(ValueError, match="must hold a mapping"):
        parse_recipe_args(["--config", _write(tmp_path, "- a\n- b\n")])


@pytest.mark.parametrize("name", ["tiny", "smollm2", "llama32-11b-vision"])
def test_shipped_configs_parse(name, tmp_path):
    # bf16 needs a GPU: the paper's config is parsed here with it switched off.
    extra = ["--bf16", "false"] if name == "llama32-11b-vision" else []
    model, _, connector, training = parse_recipe_args(
        ["--config", str(CONFIGS / f"{name}.yaml"), "--output_dir", str(tmp_path), *extra]
    )
    expected_backbone = {"tiny": "tiny:llama", "smollm2": "smollm2"}.get(
        name, "meta-llama/Llama-3.2-11B-Vision-Instruct"
    )
    assert model.backbone == expected_backbone
    assert training.weight_decay == 0.05 and training.lr_scheduler_type == "cosine"
    if name == "llama32-11b-vision":
        assert training.activation_checkpointing and model.backbone_dtype == "bfloat16"
        assert training.num_train_epochs == 15 and training.per_device_train_batch_size == 16
        assert training.learning_rate == 1e-4 and training.warmup_steps == 0.05


def test_verdict_loss_weight_is_a_training_flag(tmp_path):
    *_, training = parse_recipe_args(["--output_dir", str(tmp_path)])
    assert training.verdict_loss_weight == 1.0  # the plain language-model loss unless asked
    config = _write(tmp_path, "verdict_loss_weight: 4\n")
    *_, training = parse_recipe_args(["--config", config, "--output_dir", str(tmp_path)])
    assert training.verdict_loss_weight == 4.0
    *_, training = parse_recipe_args(["--config", config, "--verdict_loss_weight", "8"])
    assert training.verdict_loss_weight == 8.0
