"""Keep freed memory in the process's heap, so that large tensors are not page-faulted in again on every step.

glibc's `malloc` serves every request above its mmap threshold (32 MiB at most) with a fresh `mmap` and unmaps
it on `free`. A connector step allocates and frees tensors of 10-100 MB dozens of times (one batch of BEV
windows is 75 MB in float32), so without this every step touched about 1 GB of new pages, and the kernel's page
faults took a third of the step or more (`benchmarks/bench_malloc_tuning.py`). With `mmap` switched off and the trim
threshold raised, freed blocks stay in the heap and the next step reuses them. The cost: the process keeps the
memory it has freed until it exits (alignment steps: peak resident memory 1.70 GB instead of 1.25 GB).

The command-line entry points (`bev-connector ...`, `recipes/*.py`) call `keep_freed_memory()` first. It does
nothing on other C libraries; on a machine with a CUDA device, where the large host allocations are mostly
weights on their way to the GPU and should go back to the system; or where the user chose an allocator:
`BEV_CONNECTOR_MALLOC=system`, glibc's own `MALLOC_*_` variables or `GLIBC_TUNABLES`, or a `malloc` library in
`LD_PRELOAD` (jemalloc, tcmalloc).
"""

from __future__ import annotations

import ctypes
import os
import platform

# mallopt(3) parameters
M_TRIM_THRESHOLD = -1
M_MMAP_MAX = -4
# the largest value mallopt's `int` takes: the heap is trimmed only above 2 GiB of free memory at its top
NEVER_TRIM_BYTES = 2**31 - 1
# the settings as glibc's environment variables, so that spawned worker processes start with them
ENVIRONMENT = {"MALLOC_MMAP_MAX_": "0", "MALLOC_TRIM_THRESHOLD_": str(NEVER_TRIM_BYTES)}
OPT_OUT_VARIABLE = "BEV_CONNECTOR_MALLOC"


def allocator_chosen_by_user(environ: dict[str, str] | os._Environ[str] = os.environ) -> str | None:
    """The variable by which the user chose an allocator or its settings, or None."""
    if environ.get(OPT_OUT_VARIABLE, "").strip().lower() == "system":
        return OPT_OUT_VARIABLE
    for name in ("MALLOC_MMAP_MAX_", "MALLOC_TRIM_THRESHOLD_", "MALLOC_MMAP_THRESHOLD_", "MALLOC_TOP_PAD_"):
        if name in environ:
            return name
    if "glibc.malloc" in environ.get("GLIBC_TUNABLES", ""):
        return "GLIBC_TUNABLES"
    if "malloc" in environ.get("LD_PRELOAD", ""):
        return "LD_PRELOAD"
    return None


def keep_freed_memory() -> bool:
    """Make glibc's `malloc` keep freed blocks for reuse in this process and in processes it spawns.

    Returns:
        True where the setting was applied; False on a C library other than glibc, on a machine with a CUDA
        device, or where the user chose an allocator (see the module docstring), which is then left as it is.
    """
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return False
    if all(os.environ.get(name) == value for name, value in ENVIRONMENT.items()):
        return True  # applied by an earlier call, or inherited: glibc read the variables at start-up
    if allocator_chosen_by_user() is not None:
        return False
    import torch  # the entry points have imported it already

    if torch.cuda.is_available():
        return False
    libc = ctypes.CDLL(None)
    applied = libc.mallopt(M_MMAP_MAX, 0) == 1 and libc.mallopt(M_TRIM_THRESHOLD, NEVER_TRIM_BYTES) == 1
    if applied:
        os.environ.update(ENVIRONMENT)
    return applied
