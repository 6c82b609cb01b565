"""FSDP on the CPU: accelerate (1.16) never sets FSDP up for CPU processes, so the recipe refuses to start.

Launched with an FSDP config on the CPU, accelerate makes the processes MULTI_CPU and drops the FSDP settings
without a word; the Trainer would then train with DDP while the user believes the backbone is sharded.
`ConnectorTrainer` turns that into a clear error. FSDP itself is for GPUs (recipes/accelerate/fsdp.yaml).
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from accelerate.utils import DistributedType
from smoke_dataset import CACHE_NAME, smoke_dataset

from bev_connector.training.trainer import _refuse_silent_fsdp_fallback

ROOT = Path(__file__).resolve().parents[1]
TINY = str(ROOT / "recipes" / "configs" / "tiny.yaml")


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    return smoke_dataset(str(tmp_path_factory.getbasetemp()))


def test_fsdp_config_on_two_cpu_processes_is_refused(smoke, tmp_path):
    out = tmp_path / "fsdp"
    command = [
        sys.executable, "-m", "accelerate.commands.launch", "--config_file",
        str(ROOT / "recipes" / "accelerate" / "fsdp.yaml"), "--num_processes", "2", str(ROOT / "recipes" / "train.py"),
        "--config", TINY, "--dataset_dir", str(smoke), "--cache_name", CACHE_NAME, "--eval_split", "train",
        "--output_dir", str(out), "--max_steps", "2",
    ]  # fmt: skip
    done = subprocess.run(
        command, env={**os.environ, "OMP_NUM_THREADS": "1"}, capture_output=True, text=True, timeout=300
    )
    assert done.returncode != 0, "an FSDP launch on the CPU must not train (it would silently be DDP)"
    assert "FSDP was requested (ACCELERATE_USE_FSDP='true'" in done.stderr, done.stderr[-4000:]
    assert "but accelerate set up MULTI_CPU" in done.stderr
    assert not list(out.glob("checkpoint-*")) and not (out / "model.safetensors").exists()


def test_the_check_lets_real_fsdp_and_plain_runs_through(monkeypatch):
    monkeypatch.setenv("ACCELERATE_USE_FSDP", "true")
    _refuse_silent_fsdp_fallback(DistributedType.FSDP, fsdp_in_training_args=False)  # GPUs under fsdp.yaml
    with pytest.raises(ValueError, match="accelerate set up NO"):
        _refuse_silent_fsdp_fallback(DistributedType.NO, fsdp_in_training_args=False)
    monkeypatch.delenv("ACCELERATE_USE_FSDP")
    _refuse_silent_fsdp_fallback(DistributedType.MULTI_CPU, fsdp_in_training_args=False)  # cpu_ddp.yaml
    with pytest.raises(ValueError, match="fsdp=True"):
        _refuse_silent_fsdp_fallback(DistributedType.MULTI_CPU, fsdp_in_training_args=True)  # --fsdp on a CPU
