"""No secret is ever written: a Hub token given to the real recipe, as a flag or in the environment, reaches no
file it writes (card, results, checkpoints) and nothing it prints."""

from __future__ import annotations

from pathlib import Path

import pytest
from smoke_dataset import CACHE_NAME, smoke_dataset

from bev_connector.redaction import (
    REDACTED,
    command_line,
    is_secret_name,
    redact_argv,
    redact_mapping,
    redact_text,
)
from bev_connector.training.recipe import main

ROOT = Path(__file__).resolve().parents[1]
TINY = str(ROOT / "recipes" / "configs" / "tiny.yaml")
FLAG_TOKEN = "hf_" + "FlagTokenThatMustNeverBeWritten0123456789"
ENV_TOKEN = "hf_" + "EnvironmentTokenThatMustNeverBeWritten9876"


@pytest.mark.parametrize(
    "name", ["--hub_token", "--hub-token=x", "HF_TOKEN", "HUGGING_FACE_HUB_TOKEN", "token", "--openai_api_key",
             "--db_password", "AWS_SECRET_ACCESS_KEY", "--client-secret", "WANDB_API_KEY"],
)  # fmt: skip
def test_secret_names(name):
    assert is_secret_name(name)


@pytest.mark.parametrize(
    "name", ["--placeholder_token", "--use_readout_token", "--num_query_tokens", "--max_new_tokens",
             "--ignore_keys", "--pad_token_id", "--output_dir", "--tokenizer", "PATH", "--instruction_aware_link_token"],
)  # fmt: skip
def test_names_that_only_mention_tokens_are_kept(name):
    assert not is_secret_name(name)


def test_argv_and_mappings_are_redacted_and_the_rest_is_kept():
    argv = ["--config", "a.yaml", "--hub_token", "abc123secret", "--api_key=xyz-987654", "--placeholder_token",
            "<bev>", "--note", FLAG_TOKEN]  # fmt: skip
    assert redact_argv(argv) == ["--config", "a.yaml", "--hub_token", REDACTED, f"--api_key={REDACTED}",
                                 "--placeholder_token", "<bev>", "--note", REDACTED]  # fmt: skip
    assert command_line("python recipes/train.py", ["--placeholder_token", "<bev>"]).endswith("'<bev>'")
    nested = {"hub_token": "abc123secret", "args": {"password": "p4ssw0rd!", "lr": 1e-4}, "log": [FLAG_TOKEN]}
    assert redact_mapping(nested) == {"hub_token": REDACTED, "args": {"password": REDACTED, "lr": 1e-4},
                                      "log": [REDACTED]}  # fmt: skip
    assert redact_mapping({"hub_token": None}) == {"hub_token": None}  # an unset secret stays visibly unset
    text = f"push with {ENV_TOKEN} now"
    assert redact_text(text, {"HF_TOKEN": ENV_TOKEN}) == f"push with {REDACTED} now"
    assert (
        redact_text("OMP_NUM_THREADS=1", {"HF_TOKEN": "1"}) == "OMP_NUM_THREADS=1"
    )  # too short to be a secret


def test_a_token_given_to_the_recipe_reaches_no_written_file(tmp_path, monkeypatch, capfd):
    smoke = smoke_dataset(str(tmp_path / "data"))
    monkeypatch.setenv("HF_TOKEN", ENV_TOKEN)
    out = tmp_path / "run"
    argv = ["--config", TINY, "--dataset_dir", str(smoke), "--cache_name", CACHE_NAME, "--eval_split", "train",
            "--output_dir", str(out), "--max_steps", "3", "--hub_token", FLAG_TOKEN,
            "--hub_model_id", "someone/connector"]  # fmt: skip
    assert main(argv) == 0
    printed = capfd.readouterr()
    written = [p for p in out.rglob("*") if p.is_file()]
    assert {"README.md", "all_results.json", "model.safetensors"} <= {p.name for p in written}
    assert any(p.parent.name.startswith("checkpoint-") for p in written)
    for secret in (FLAG_TOKEN, ENV_TOKEN, FLAG_TOKEN[3:20], ENV_TOKEN[3:20]):
        for path in written:
            assert secret.encode() not in path.read_bytes(), (secret, path)
        assert secret not in printed.out and secret not in printed.err
    card = (out / "README.md").read_text()
    assert (
        f"--hub_token '{REDACTED}'" in card or f"--hub_token {REDACTED}" in card
    )  # the reproduce line names it
    assert "--max_steps 3" in card


def test_a_one_line_error_that_quotes_a_token_prints_it_redacted(monkeypatch):
    from bev_connector.cli import error_message

    monkeypatch.setenv("HF_TOKEN", ENV_TOKEN)
    message = error_message(ValueError(f"--hub_model_id {FLAG_TOKEN!r} is not a repo id (token {ENV_TOKEN})"))
    assert FLAG_TOKEN not in message and ENV_TOKEN not in message and message.count(REDACTED) == 2
