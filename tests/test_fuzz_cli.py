"""Bad and borderline command lines, tried as a new user would: each gets one clear line and exit status 2, and
no finished artefact is replaced unasked.

Runs the real commands (in-process `bev_connector.cli.main`, and a subprocess where the exit status of the real
entry point matters) on the real smoke dataset, with a tiny random backbone and connector.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from smoke_dataset import CACHE_NAME, SMOKE_FRAMES, smoke_dataset

from bev_connector.cli import main as cli_main
from bev_connector.cli import run_reporting_errors
from bev_connector.encoder.cache import read_cache_info
from bev_connector.sim.config import preset_config
from bev_connector.sim.runner import check_no_other_dataset
from bev_connector.training.recipe import main as train_main

ROOT = Path(__file__).resolve().parents[1]
TINY = str(ROOT / "recipes" / "configs" / "tiny.yaml")
ENCODER_SMOKE = str(ROOT / "recipes" / "configs" / "encoder_smoke.yaml")
SAMPLE = "0/0/los/2"


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    return smoke_dataset(str(tmp_path_factory.getbasetemp()))


def _train_argv(smoke: Path, out: Path, *flags: str) -> list[str]:
    return ["--config", TINY, "--dataset_dir", str(smoke), "--cache_name", CACHE_NAME, "--eval_split", "train",
            "--output_dir", str(out), "--max_steps", "2", "--save_strategy", "no", "--eval_strategy", "no",
            "--load_best_model_at_end", "false", *flags]  # fmt: skip


@pytest.fixture(scope="module")
def connector(smoke, tmp_path_factory) -> Path:
    """A tiny connector trained for 2 steps by the real recipe (a finished output folder)."""
    out = tmp_path_factory.mktemp("fuzz") / "connector"
    assert train_main(_train_argv(smoke, out)) == 0
    return out


@pytest.fixture
def dataset_copy(smoke, tmp_path) -> Path:
    """A copy of the smoke dataset (with its cache), free to be damaged."""
    return Path(shutil.copytree(smoke, tmp_path / "data"))


def _one_error(capsys, prefix: str = "bev-connector") -> str:
    """The error line of the last command; it must be the only line of stderr that says error."""
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if ": error:" in line]
    assert len(lines) == 1 and "Traceback" not in err, err
    assert lines[0].startswith(f"{prefix}: error: "), lines[0]
    return lines[0]


# ------------------------------------------------------------------------------------------------ simulate
def _simulate(out: Path, *flags: str) -> int:
    return cli_main(["simulate", "--preset", "smoke", "--out", str(out), "--no-progress", *flags])


def test_simulate_refuses_a_finished_dataset_of_another_config(dataset_copy, capsys):
    record = (dataset_copy / "simulation.json").read_bytes()
    assert _simulate(dataset_copy, "--frames", "6") == 2
    line = _one_error(capsys)
    existing = json.loads(record)["fingerprint"]
    other = preset_config("smoke", num_frames=6).fingerprint()
    assert f"{dataset_copy} holds a finished dataset of another configuration" in line
    assert existing in line and other in line and "--overwrite" in line
    assert (dataset_copy / "simulation.json").read_bytes() == record  # untouched
    assert not (dataset_copy / "episodes_parts").exists()
    # --overwrite is what lets it through
    check_no_other_dataset(dataset_copy, preset_config("smoke", num_frames=6), overwrite=True)


def test_simulate_with_the_same_config_is_a_no_op(dataset_copy, capsys):
    before = (dataset_copy / "simulation.json").stat().st_mtime_ns
    assert _simulate(dataset_copy, "--frames", str(SMOKE_FRAMES)) == 0
    assert capsys.readouterr().out.startswith(f"already complete: {dataset_copy}")
    assert (dataset_copy / "simulation.json").stat().st_mtime_ns == before


def test_a_truncated_simulation_json_is_named(dataset_copy, capsys):
    path = dataset_copy / "simulation.json"
    path.write_bytes(path.read_bytes()[:287])
    assert _simulate(dataset_copy, "--frames", str(SMOKE_FRAMES)) == 2
    line = _one_error(capsys)
    assert f"{path} (the dataset's simulation record) is not valid JSON" in line and "truncated" in line


@pytest.mark.parametrize(
    "flags, expected",
    [
        (["--preset", "nope"], "nope"),
        (["--shard", "3/2"], "shard"),
        (["--workers", "0"], "workers"),
    ],
)
def test_simulate_bad_values(tmp_path, capsys, flags, expected):
    assert cli_main(["simulate", "--out", str(tmp_path / "d"), "--no-progress", *flags]) == 2
    assert expected in _one_error(capsys)


# -------------------------------------------------------------------------------------------------- encode
def _encode(dataset: Path, encoder: Path, *flags: str) -> int:
    return cli_main(["encode", str(dataset), "--encoder", str(encoder), "--name", CACHE_NAME, *flags])


def test_encode_keeps_the_same_cache_and_refuses_another_unless_overwrite(smoke, dataset_copy, capsys):
    encoder = smoke.parent / "smoke_encoder"
    cache = dataset_copy / "bev_cache" / CACHE_NAME
    assert _encode(dataset_copy, encoder) == 0  # the smoke fixture's cache: the same fingerprint
    assert capsys.readouterr().out.startswith("already complete: ")
    old = read_cache_info(cache)["fingerprint"]
    features = (cache / "features.npy").read_bytes()
    assert _encode(dataset_copy, encoder, "--modality", "lidar") == 2
    line = _one_error(capsys)
    assert f"{cache} holds a feature cache of fingerprint {old}" in line and "--overwrite" in line
    assert (cache / "features.npy").read_bytes() == features
    assert _encode(dataset_copy, encoder, "--modality", "lidar", "--overwrite") == 0
    assert capsys.readouterr().out.startswith("wrote ")
    new = read_cache_info(cache)
    assert new["modality"] == "lidar" and new["fingerprint"] != old and new["fingerprint"] in line


def test_a_truncated_cache_json_is_named_by_encode_and_ask(smoke, dataset_copy, connector, capsys):
    path = dataset_copy / "bev_cache" / CACHE_NAME / "cache.json"
    path.write_text(path.read_text()[:40])
    assert _encode(dataset_copy, smoke.parent / "smoke_encoder") == 2
    assert f"{path} (the feature cache's record) is not valid JSON" in _one_error(capsys)
    assert _ask(connector, dataset_copy) == 2
    assert f"{path} (the feature cache's record) is not valid JSON" in _one_error(capsys)


@pytest.mark.parametrize(
    "flags, expected",
    [
        (["--batch-size", "0"], "--batch-size must be >= 1"),
        (["--encoder", "/nonexistent/encoder"], "--encoder /nonexistent/encoder: no such folder"),
        (["--name", "a/b"], "cache name must be a plain folder name"),
    ],
)
def test_encode_bad_values(smoke, capsys, flags, expected):
    argv = ["encode", str(smoke), "--encoder", str(smoke.parent / "smoke_encoder"), *flags]
    assert cli_main(argv) == 2
    assert expected in _one_error(capsys)


def test_encode_a_missing_dataset(smoke, tmp_path, capsys):
    assert cli_main(["encode", str(tmp_path / "none"), "--encoder", str(smoke.parent / "smoke_encoder")]) == 2
    assert "does not exist" in _one_error(capsys)


# ----------------------------------------------------------------------------------------------------- ask
def _ask(connector: Path, dataset: Path, *flags: str, debug: tuple[str, ...] = ()) -> int:
    argv = [*debug, "ask", "--connector", str(connector), "--dataset", str(dataset), "--sample-id", SAMPLE, *flags]
    return cli_main(argv)


@pytest.mark.parametrize(
    "flags, expected",
    [
        (["--num-helpers", "-1"], "--num-helpers must be from 0 (the ego alone) to the connector's max_agents - 1"),
        (["--num-helpers", "99"], "--num-helpers must be an integer from 0 (the ego alone) to 5"),
        (["--max-new-tokens", "0"], "--max-new-tokens must be >= 1"),
        (["--repeat", "0"], "--repeat must be >= 1"),
        (["--task", "nope"], "--task must be one of los, availability, blockage"),
        (["--sample-id", "0/0"], "--sample-id must look like episode/frame/task/template"),
        (["--sample-id", "9/9/los/1"], "sample_id '9/9/los/1' is in no split"),
        (["--cache", "nope"], "bev_cache/nope is not a complete BEV feature cache"),
        (["--dtype", "nope"], "backbone dtype must be one of"),
    ],
)
def test_ask_bad_values(smoke, connector, capsys, flags, expected):
    assert _ask(connector, smoke, *flags) == 2
    assert expected in _one_error(capsys)


def test_ask_a_missing_dataset(connector, tmp_path, capsys):
    assert _ask(connector, tmp_path / "none") == 2
    assert "--dataset" in _one_error(capsys)


def test_ask_with_no_helper_is_answered(smoke, connector, capsys):
    assert _ask(connector, smoke, "--num-helpers", "0", "--json", "--max-new-tokens", "2") == 0
    assert json.loads(capsys.readouterr().out)["helpers_shared"] == 0


def test_debug_shows_the_traceback(smoke, connector, monkeypatch):
    with pytest.raises(ValueError, match="--num-helpers"):
        _ask(connector, smoke, "--num-helpers", "-1", debug=("--debug",))
    with pytest.raises(ValueError, match="--num-helpers"):
        _ask(connector, smoke, "--num-helpers", "-1", "--debug")
    monkeypatch.setenv("BEV_CONNECTOR_DEBUG", "1")
    with pytest.raises(ValueError, match="--num-helpers"):
        _ask(connector, smoke, "--num-helpers", "-1")


def test_bugs_keep_their_traceback_and_user_errors_do_not(capsys):
    def raising(error: BaseException):
        def function() -> int:
            raise error

        return function

    for bug in (TypeError("bug"), IndexError("bug"), KeyError("x"), RuntimeError("bug")):
        with pytest.raises(type(bug)):
            run_reporting_errors(raising(bug), "bev-connector")
    assert run_reporting_errors(raising(KeyError("agent frame '0/1/2' is not in the cache")), "p") == 2
    assert _one_error(capsys, "p") == "p: error: agent frame '0/1/2' is not in the cache"
    assert run_reporting_errors(raising(FileNotFoundError(2, "No such file or directory", "/x/y")), "p") == 2
    assert _one_error(capsys, "p") == "p: error: No such file or directory: /x/y"
    assert run_reporting_errors(raising(ValueError("two\nlines")), "p") == 2
    assert _one_error(capsys, "p") == "p: error: two lines"


# --------------------------------------------------------------------------------------------------- train
def test_train_again_with_the_same_config_is_a_no_op(smoke, connector, capsys):
    weights = connector / "model.safetensors"
    before = weights.stat().st_mtime_ns
    assert train_main(_train_argv(smoke, connector)) == 0
    captured = capsys.readouterr()
    assert f"already complete: {connector}" in captured.err
    assert json.loads(captured.out)["metrics"] == json.loads((connector / "all_results.json").read_text())["metrics"]
    assert weights.stat().st_mtime_ns == before


def test_train_refuses_a_finished_connector_of_another_config_unless_overwrite(smoke, connector, tmp_path, capsys):
    out = Path(shutil.copytree(connector, tmp_path / "connector"))
    recorded = json.loads((out / "all_results.json").read_text())["fingerprint"]
    weights = (out / "model.safetensors").read_bytes()
    assert train_main(_train_argv(smoke, out, "--learning_rate", "0.01")) == 2
    line = _one_error(capsys, "train.py")
    assert f"{out} holds a finished connector of another configuration (fingerprint {recorded}, this one " in line
    assert (out / "model.safetensors").read_bytes() == weights
    assert train_main(_train_argv(smoke, out, "--learning_rate", "0.01", "--overwrite")) == 0
    assert json.loads((out / "all_results.json").read_text())["fingerprint"] != recorded
    assert (out / "model.safetensors").read_bytes() != weights


@pytest.mark.parametrize(
    "flags, expected",
    [
        (["--config", "nope.yaml"], "nope.yaml"),
        (["--resume_from_checkpoint", "last"], "resume_from_checkpoint='last': no checkpoint-* folder"),
        (["--cache_name", "nope"], "nope"),
    ],
)
def test_train_user_errors_are_one_line(smoke, tmp_path, capsys, flags, expected):
    argv = _train_argv(smoke, tmp_path / "out")
    if flags[0] == "--config":
        argv[1] = flags[1]
        flags = []
    assert train_main([*argv, *flags]) == 2
    assert expected in _one_error(capsys, "train.py")


def test_the_train_subcommand_reports_as_bev_connector(smoke, tmp_path, capsys):
    argv = _train_argv(smoke, tmp_path / "out", "--cache_name", "nope")
    assert cli_main(["train", *argv]) == 2
    _one_error(capsys, "bev-connector")
    with pytest.raises(ValueError):
        cli_main(["--debug", "train", *argv])


# ---------------------------------------------------------------------------------------- pretrain encoder
def test_pretrain_refuses_a_finished_encoder_of_another_config(smoke, tmp_path, capsys):
    from bev_connector.encoder.pretrain_recipe import main as pretrain_main
    from bev_connector.encoder.pretrain_recipe import parse_pretraining_args
    from bev_connector.output_guard import run_fingerprint

    out = tmp_path / "encoder"
    out.mkdir()
    argv = ["--config", ENCODER_SMOKE, "--dataset_dir", str(smoke), "--output_dir", str(out)]
    (out / "bev_iou.json").write_text(json.dumps({"fingerprint": "0123456789abcdef"}))
    assert pretrain_main(list(argv)) == 2
    line = _one_error(capsys, "pretrain_encoder.py")
    fingerprint = run_fingerprint(parse_pretraining_args(list(argv)))
    assert "fingerprint 0123456789abcdef" in line and f"this one {fingerprint}" in line
    (out / "bev_iou.json").write_text(json.dumps({"fingerprint": fingerprint, "train_loss": 1.0}))
    assert pretrain_main(list(argv)) == 0  # the same config: nothing trained
    assert f"already complete: {out}" in capsys.readouterr().err
    assert pretrain_main(["--config", ENCODER_SMOKE, "--output_dir", str(out)]) == 2
    assert "--dataset_dir is required" in _one_error(capsys, "pretrain_encoder.py")


# ----------------------------------------------------------------------------------- the real entry points
def _run(*argv: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    env.pop("BEV_CONNECTOR_DEBUG", None)
    return subprocess.run([sys.executable, *argv], env=env, capture_output=True, text=True, cwd=ROOT)


def test_entry_points_exit_2_with_one_line(smoke, connector):
    done = _run("-m", "bev_connector.cli", "ask", "--connector", str(connector), "--dataset", str(smoke),
                "--sample-id", SAMPLE, "--num-helpers", "-1")  # fmt: skip
    assert done.returncode == 2 and "Traceback" not in done.stderr, done.stderr
    assert done.stderr.strip().splitlines()[-1].startswith("bev-connector: error: --num-helpers must be from 0")
    done = _run("recipes/train.py", "--config", "missing.yaml", "--dataset_dir", str(smoke))
    assert done.returncode == 2 and "Traceback" not in done.stderr, done.stderr
    assert done.stderr.strip().splitlines()[-1].startswith("train.py: error: ")
