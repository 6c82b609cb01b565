"""`bev_connector.malloc_tuning`: freed memory is kept for reuse, the user's own allocator choice is respected.

The page-fault checks run in fresh interpreters, so that the test process keeps glibc's default behaviour.
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys

import pytest
import torch

from bev_connector.malloc_tuning import ENVIRONMENT, OPT_OUT_VARIABLE, allocator_chosen_by_user

glibc_only = pytest.mark.skipif(
    platform.system() != "Linux" or platform.libc_ver()[0] != "glibc" or torch.cuda.is_available(),
    reason="the setting applies to glibc's malloc, on machines without a CUDA device",
)

# A loop that allocates three tensors of 64, 60, 56, 52 MiB (above glibc's largest mmap threshold, 32 MiB) and
# frees them, as a training step does; the minor page faults of its last round are counted. (The sizes shrink
# because glibc 2.36's aligned allocation asks for a little more than the size: a block freed by a request of
# the same size is reused once its neighbours are free too, which a real step's mix of sizes provides.)
FAULTS_OF_A_REPEATED_ALLOCATION = """
import json, os, resource
from bev_connector.malloc_tuning import keep_freed_memory
applied = keep_freed_memory()
import torch
for mebibytes in (64, 60, 56, 52):
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    tensors = [torch.ones(mebibytes * 2**18) for _ in range(3)]
    faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before
    del tensors
print(json.dumps({"applied": applied, "faults": faults, "mmap_max": os.environ.get("MALLOC_MMAP_MAX_")}))
"""


def environment_without_the_setting(**extra: str) -> dict[str, str]:
    """This process's environment without the setting's variables (which an earlier in-process call set)."""
    env = {k: v for k, v in os.environ.items() if k not in ENVIRONMENT and k != OPT_OUT_VARIABLE}
    return {**env, **extra}


def run_probe(extra_env: dict[str, str]) -> dict:
    env = environment_without_the_setting(**extra_env)
    done = subprocess.run(
        [sys.executable, "-c", FAULTS_OF_A_REPEATED_ALLOCATION],
        env=env,
        capture_output=True,
        text=True,
        check=True,
    )
    return json.loads(done.stdout)


@glibc_only
def test_a_freed_large_tensor_is_reused_without_page_faults():
    kept = run_probe({})
    system = run_probe({OPT_OUT_VARIABLE: "system"})
    assert kept["applied"] and not system["applied"]
    # With the default malloc each tensor is a fresh mapping: 3 x 13312 faults of 4 KiB pages (3 x 26 with
    # transparent huge pages everywhere); kept in the heap, the pages of the rounds before are reused.
    assert system["faults"] > 10 * (kept["faults"] + 1)
    # spawned workers start with the same setting
    assert kept["mmap_max"] == ENVIRONMENT["MALLOC_MMAP_MAX_"] and system["mmap_max"] is None


@glibc_only
def test_a_malloc_setting_of_the_user_is_left_alone():
    probe = run_probe({"MALLOC_MMAP_MAX_": "65536"})
    assert not probe["applied"] and probe["mmap_max"] == "65536"


def test_the_user_chooses_the_allocator_by_any_of_its_variables():
    assert allocator_chosen_by_user({}) is None
    assert allocator_chosen_by_user({"GLIBC_TUNABLES": "glibc.rtld.optional_static_tls=1"}) is None
    assert allocator_chosen_by_user({OPT_OUT_VARIABLE: "System"}) == OPT_OUT_VARIABLE
    assert allocator_chosen_by_user({OPT_OUT_VARIABLE: "keep"}) is None
    assert allocator_chosen_by_user({"MALLOC_TRIM_THRESHOLD_": "0"}) == "MALLOC_TRIM_THRESHOLD_"
    assert allocator_chosen_by_user({"GLIBC_TUNABLES": "glibc.malloc.mmap_max=0"}) == "GLIBC_TUNABLES"
    assert allocator_chosen_by_user({"LD_PRELOAD": "/usr/lib/libjemalloc.so.2"}) == "LD_PRELOAD"


@glibc_only
def test_the_command_line_applies_it_before_any_command():
    code = (
        "import os; from bev_connector.cli import main; main([]); print(os.environ.get('MALLOC_MMAP_MAX_'))"
    )
    env = environment_without_the_setting()
    done = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert done.stdout.strip().splitlines()[-1] == ENVIRONMENT["MALLOC_MMAP_MAX_"]
