"""Embedded V2I co-simulator: procedural town, traffic, Sionna RT radio, Mitsuba LiDAR and cameras.

Importing this package points Dr.Jit at a libLLVM >= 19 (`llvm.select_llvm`) before anything imports Mitsuba or
Sionna RT; a missing or too old library is reported by `llvm.ensure_llvm` before the first solve.
"""

from .llvm import LLVMUnavailableError, select_llvm

try:
    select_llvm()
except LLVMUnavailableError:
    pass  # raised again, with its message, by ensure_llvm() before the first solve
