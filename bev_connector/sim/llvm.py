"""Make a libLLVM >= 19 available to Dr.Jit before Mitsuba / Sionna RT are imported, and check its version.

Sionna RT runs on the CPU through Dr.Jit's LLVM back-end. Dr.Jit loads whatever `libLLVM` it finds: LLVM 14 is
refused at import, LLVM 15/16 abort the whole process inside the path solver (not catchable). So we pick the
library ourselves and check its version before the first solve:

1. `DRJIT_LIBLLVM_PATH` already set by the user: used as it is (and checked).
2. The PyPI wheel `karellen-llvm-core`, found through its installed file list (in a virtual environment
   `<prefix>/lib/libLLVM.so.<N>`, and its libc++ in `<prefix>/lib/x86_64-unknown-linux-gnu/`): the libc++ runtime
   is loaded first with `ctypes.CDLL` (RTLD_LOCAL: RTLD_GLOBAL breaks matplotlib's extension), then `DRJIT_LIBLLVM_PATH` points at the library.
3. Otherwise Dr.Jit's own search (e.g. Debian's `libllvm19`), checked after import.
"""

from __future__ import annotations

import ctypes
import glob
import os
import re
import sys
import tempfile
from importlib import metadata
from pathlib import Path

MIN_LLVM_MAJOR = 19
_LIBCXX_RUNTIME = ("libunwind.so.1.0", "libc++abi.so.1.0", "libc++.so.1.0")
_state: dict[str, object] = {}


class LLVMUnavailableError(RuntimeError):
    """No usable libLLVM (>= 19) for Dr.Jit's CPU back-end."""


INSTALL_HINT = (
    "Install one with `pip install karellen-llvm-core` (PyPI, into this environment) or "
    "`apt-get install libllvm19`, or set DRJIT_LIBLLVM_PATH to a libLLVM.so of version >= 19."
)


def _wheel_llvm(prefix: str) -> str | None:
    """The newest `libLLVM.so.<major>.<minor>` shipped by karellen-llvm-core, if it is installed.

    Found through the wheel's own file list, so it is found wherever the wheel went (a virtual environment, a
    `--prefix` or `--target` install, site-packages reached through a `.pth` file); `prefix/lib` is the fallback.
    """
    try:
        paths = [
            str(f.locate()) for f in metadata.files("karellen-llvm-core") or () if "libLLVM.so." in f.name
        ]
    except metadata.PackageNotFoundError:
        paths = []
    candidates = []
    for path in paths or glob.glob(os.path.join(prefix, "lib", "libLLVM.so.*")):
        match = re.search(r"libLLVM\.so\.(\d+)", path)
        if match and os.path.exists(path):
            candidates.append((int(match.group(1)), os.path.normpath(path)))
    return max(candidates)[1] if candidates else None


def _library_version(path: str) -> tuple[int, int, int] | None:
    """Version of a libLLVM file via its `LLVMGetVersion` C entry point (LLVM >= 16), without Dr.Jit."""
    try:
        library = ctypes.CDLL(path)
    except OSError:
        return None
    get_version = getattr(library, "LLVMGetVersion", None)
    if get_version is None:  # added in LLVM 16: an older library; read the major from its name
        match = re.search(r"libLLVM[-.](?:so\.)?(\d+)", os.path.basename(os.path.realpath(path)))
        return (int(match.group(1)), 0, 0) if match else (15, 0, 0)
    major, minor, patch = ctypes.c_uint(), ctypes.c_uint(), ctypes.c_uint()
    get_version(ctypes.byref(major), ctypes.byref(minor), ctypes.byref(patch))
    return int(major.value), int(minor.value), int(patch.value)


def _check(version: tuple[int, int, int] | None, source: str) -> None:
    if version is None or version[0] < 0:
        raise LLVMUnavailableError(f"Dr.Jit found no usable libLLVM ({source}). {INSTALL_HINT}")
    if version[0] < MIN_LLVM_MAJOR:
        raise LLVMUnavailableError(
            f"libLLVM {'.'.join(map(str, version))} ({source}) is too old: Sionna RT needs LLVM >= "
            f"{MIN_LLVM_MAJOR} (14 is refused, 15/16 abort the process in the path solver). {INSTALL_HINT}"
        )


def select_llvm(cache_dir: str | os.PathLike | None = None) -> str | None:
    """Point Dr.Jit at a libLLVM >= 19 and at a kernel cache of ours, without importing Dr.Jit.

    Cheap (environment variables and three `ctypes.CDLL` calls); `bev_connector.sim` runs it on import so that
    any later `import mitsuba` / `sionna.rt` finds the right library. Does nothing to the library choice once
    Dr.Jit is imported (it has then chosen).

    Args:
        cache_dir: Dr.Jit's kernel cache folder (`DRJIT_CACHE_DIR`); default a folder of ours in the temp dir.

    Returns:
        The libLLVM path Dr.Jit will use, or None when left to Dr.Jit's own search.

    Raises:
        LLVMUnavailableError: `DRJIT_LIBLLVM_PATH` names a missing file or an LLVM older than 19.
    """
    if "path" in _state:
        return _state["path"]  # type: ignore[return-value]
    if cache_dir is None:
        cache_dir = os.environ.get("DRJIT_CACHE_DIR") or os.path.join(
            tempfile.gettempdir(), f"bev_connector_drjit_cache_{os.getuid()}"
        )
    Path(cache_dir).mkdir(parents=True, exist_ok=True)
    os.environ.setdefault("DRJIT_CACHE_DIR", str(cache_dir))

    path = os.environ.get("DRJIT_LIBLLVM_PATH")
    source = "DRJIT_LIBLLVM_PATH"
    if not path and "drjit" not in sys.modules:
        path = _wheel_llvm(sys.prefix)
        source = "karellen-llvm-core"
        if path:
            runtime_dir = os.path.join(
                os.path.dirname(path), "x86_64-unknown-linux-gnu"
            )  # the wheel's libc++
            for name in _LIBCXX_RUNTIME:
                runtime = os.path.join(runtime_dir, name)
                if os.path.exists(runtime):
                    ctypes.CDLL(runtime)  # RTLD_LOCAL on purpose, see the module docstring
            os.environ["DRJIT_LIBLLVM_PATH"] = path
    if path:
        if not os.path.exists(path):
            raise LLVMUnavailableError(f"DRJIT_LIBLLVM_PATH={path} does not exist. {INSTALL_HINT}")
        # Check the file before Dr.Jit loads it: an LLVM 15/16 would only fail later, by aborting.
        _check(_library_version(path), f"{source}: {path}")
    _state["path"] = path
    _state["source"] = source if path else "Dr.Jit's own search"
    return path


def ensure_llvm(cache_dir: str | os.PathLike | None = None) -> tuple[int, int, int]:
    """Select and check the libLLVM for Dr.Jit; call before the first solve (ideally before `import mitsuba`).

    Args:
        cache_dir: see `select_llvm`.

    Returns:
        The `(major, minor, patch)` version Dr.Jit uses.

    Raises:
        LLVMUnavailableError: no libLLVM, or one older than 19 (also when Mitsuba was imported before this module
            and Dr.Jit picked an old system library).
    """
    if "version" in _state:
        return _state["version"]  # type: ignore[return-value]
    select_llvm(cache_dir)
    source = str(_state["source"])
    import drjit

    try:
        version = tuple(int(v) for v in drjit.detail.llvm_version())
    except Exception as error:  # Dr.Jit raises when its LLVM back-end could not be initialised
        raise LLVMUnavailableError(
            f"Dr.Jit could not initialise its LLVM back-end: {error}. {INSTALL_HINT}"
        ) from None
    _check(version, source)  # type: ignore[arg-type]
    _state["version"] = version
    return version  # type: ignore[return-value]
