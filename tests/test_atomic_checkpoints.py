"""Checkpoints are complete before they are visible, and JSON records are written atomically.

The kill test runs the real training recipe in a subprocess that SIGKILLs itself inside a checkpoint write (at a
different point of the write each time), then resumes with `--resume_from_checkpoint last` until the run finishes.
"""

from __future__ import annotations

import json
import os
import stat
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from smoke_dataset import CACHE_NAME, smoke_dataset

from bev_connector.atomic_write import atomic_write_json, atomic_write_text, read_json
from bev_connector.training.trainer import (
    STAGING_DIR,
    checkpoint_problem,
    checkpoint_step,
    last_complete_checkpoint,
)

ROOT = Path(__file__).resolve().parents[1]
TINY = str(ROOT / "recipes" / "configs" / "tiny.yaml")

# Runs the recipe; at checkpoint KILL_STEP it SIGKILLs itself at KILL_POINT:
#   after_weights: config + model.safetensors written, optimizer not yet;
#   half_optimizer: optimizer.pt half written;
#   before_rename: every file written (trainer_state.json last), the folder not yet renamed into place.
DRIVER = textwrap.dedent(
    """
    import os, signal, sys
    import torch
    from transformers.trainer_callback import TrainerState
    from bev_connector.training import trainer as connector_trainer
    from bev_connector.training.recipe import main

    step, point = int(os.environ["KILL_STEP"]), os.environ["KILL_POINT"]

    def die():
        os.kill(os.getpid(), signal.SIGKILL)

    if point == "after_weights":
        original = connector_trainer.ConnectorTrainer._save_optimizer_and_scheduler
        def patched(self, output_dir):
            if self.state.global_step == step:
                die()
            return original(self, output_dir)
        connector_trainer.ConnectorTrainer._save_optimizer_and_scheduler = patched
    elif point == "half_optimizer":
        original_save = torch.save
        def patched_save(obj, f, *args, **kwargs):
            original_save(obj, f, *args, **kwargs)
            if str(f).endswith("optimizer.pt") and f"checkpoint-{step}" in str(f):
                with open(f, "r+b") as handle:
                    handle.truncate(os.path.getsize(f) // 2)
                die()
        torch.save = patched_save
    elif point == "before_rename":
        original_json = TrainerState.save_to_json
        def patched_json(self, path):
            original_json(self, path)
            if self.global_step == step:
                die()
        TrainerState.save_to_json = patched_json
    sys.exit(main(sys.argv[1:]))
    """
)


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    return smoke_dataset(str(tmp_path_factory.getbasetemp()))


def _run(smoke: Path, out: Path, driver: Path, *flags: str, kill: tuple[int, str] | None = None):
    env = {**os.environ, "OMP_NUM_THREADS": "1", "KILL_STEP": "-1", "KILL_POINT": "none"}
    if kill is not None:
        env.update(KILL_STEP=str(kill[0]), KILL_POINT=kill[1])
    command = [
        sys.executable, str(driver), "--config", TINY, "--dataset_dir", str(smoke), "--cache_name", CACHE_NAME,
        "--eval_split", "train", "--output_dir", str(out), "--max_steps", "8", "--save_steps", "2",
        "--eval_strategy", "no", "--load_best_model_at_end", "false", "--save_total_limit", "2", *flags,
    ]  # fmt: skip
    return subprocess.run(command, env=env, capture_output=True, text=True, cwd=ROOT)


def _visible(out: Path) -> list[int]:
    return sorted(checkpoint_step(p) for p in out.iterdir() if checkpoint_step(p) is not None)


def test_a_kill_inside_a_checkpoint_write_resumes_from_the_newest_complete_one(smoke, tmp_path):
    driver = tmp_path / "driver.py"
    driver.write_text(DRIVER)
    out = tmp_path / "run"
    resumed_from = []
    # checkpoints every 2 steps; each run is killed inside the write of the checkpoint after the one it resumes at
    for kill in ((4, "after_weights"), (6, "half_optimizer"), (8, "before_rename")):
        flags = ("--resume_from_checkpoint", "last") if out.exists() else ()
        if flags:
            resumed_from.append(Path(last_complete_checkpoint(out)[0]).name)
        done = _run(smoke, out, driver, *flags, kill=kill)
        assert done.returncode == -9, done.stderr[-3000:]  # SIGKILLed where asked
        steps = _visible(out)
        assert kill[0] not in steps and steps, (kill, steps)  # the cut checkpoint never became visible
        assert (out / STAGING_DIR / f"checkpoint-{kill[0]}").is_dir()  # it was being written there
        assert all(checkpoint_problem(out / f"checkpoint-{s}") is None for s in steps)
        assert not (out / "all_results.json").exists()
    resumed_from.append(Path(last_complete_checkpoint(out)[0]).name)
    done = _run(smoke, out, driver, "--resume_from_checkpoint", "last")
    assert done.returncode == 0, done.stderr[-3000:]
    assert resumed_from == ["checkpoint-2", "checkpoint-4", "checkpoint-6"]
    assert _visible(out) == [6, 8] and not (out / STAGING_DIR).exists()  # rotation kept 2; staging cleared
    state = json.loads((out / "checkpoint-8" / "trainer_state.json").read_text())
    assert state["global_step"] == 8
    assert sorted(e["step"] for e in state["log_history"] if "loss" in e) == list(range(1, 9))
    results = json.loads((out / "all_results.json").read_text())
    assert results["fingerprint"] and results["train"]["train_loss"] > 0


def _fake_checkpoint(folder: Path, step: int, *, state: bool = True, optimizer: bytes | None = None) -> Path:
    import torch
    from safetensors.torch import save_file

    path = folder / f"checkpoint-{step}"
    path.mkdir(parents=True)
    (path / "config.json").write_text("{}")
    save_file({"w": torch.zeros(2)}, str(path / "model.safetensors"))
    if optimizer is None:
        torch.save({"a": torch.ones(3)}, path / "optimizer.pt")
    else:
        (path / "optimizer.pt").write_bytes(optimizer)
    if state:
        (path / "trainer_state.json").write_text(json.dumps({"global_step": step}))
    return path


def test_last_skips_incomplete_checkpoints_and_says_why(tmp_path):
    _fake_checkpoint(tmp_path, 2)
    _fake_checkpoint(tmp_path, 4, state=False)  # cut before trainer_state.json
    _fake_checkpoint(tmp_path, 6, optimizer=b"PK\x03\x04 half")  # a truncated torch archive
    weights_cut = _fake_checkpoint(tmp_path, 8)
    data = (weights_cut / "model.safetensors").read_bytes()
    (weights_cut / "model.safetensors").write_bytes(data[:10])
    (tmp_path / "checkpoint-x").mkdir()  # not a checkpoint name: ignored
    last, skipped = last_complete_checkpoint(tmp_path)
    assert Path(last).name == "checkpoint-2"
    assert [note.split(":")[0] for note in skipped] == ["checkpoint-8", "checkpoint-6", "checkpoint-4"]
    assert "model.safetensors" in skipped[0] and "optimizer.pt" in skipped[1]
    assert "trainer_state.json is missing" in skipped[2]


def test_resume_from_an_incomplete_folder_names_the_missing_file(tmp_path):
    from types import SimpleNamespace

    from bev_connector.training.recipe import _resume_checkpoint

    _fake_checkpoint(tmp_path, 4, state=False)
    args = SimpleNamespace(resume_from_checkpoint=str(tmp_path / "checkpoint-4"), output_dir=str(tmp_path))
    with pytest.raises(ValueError, match="not a complete checkpoint: trainer_state.json is missing"):
        _resume_checkpoint(args)
    args.resume_from_checkpoint = "last"
    with pytest.raises(ValueError, match=r"no complete checkpoint-\* folder \(checkpoint-4: trainer_state"):
        _resume_checkpoint(args)


def test_atomic_json_leaves_no_temporary_and_keeps_the_umask_mode(tmp_path):
    target = tmp_path / "record.json"
    atomic_write_json(target, {"a": 1}, indent=2)
    atomic_write_text(target, json.dumps({"a": 2}))
    assert read_json(target) == {"a": 2}
    assert [p.name for p in tmp_path.iterdir()] == ["record.json"]
    umask = os.umask(0)
    os.umask(umask)
    assert stat.S_IMODE(target.stat().st_mode) == 0o666 & ~umask

    class Boom(Exception):
        pass

    from bev_connector.atomic_write import atomic_open

    with pytest.raises(Boom), atomic_open(target) as handle:
        handle.write('{"a": 3, "trunc')
        raise Boom  # a write that fails half-way leaves the old file whole
    assert read_json(target) == {"a": 2} and [p.name for p in tmp_path.iterdir()] == ["record.json"]


def test_a_truncated_record_names_its_file(tmp_path):
    target = tmp_path / "simulation.json"
    target.write_text('{"fingerprint": "abc", "summ')
    with pytest.raises(ValueError, match=r"simulation.json \(the record\) is not valid JSON.*truncated"):
        read_json(target, "the record")
