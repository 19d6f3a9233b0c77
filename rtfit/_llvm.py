"""Find a libLLVM >= 17 for Dr.Jit's CPU backend before drjit is imported."""

from __future__ import annotations

import glob
import os
import re

from rtfit.errors import LLVMNotFoundError

MIN_VERSION = 17
_SEARCH_DIRS = (
    "/usr/lib/x86_64-linux-gnu",
    "/usr/lib/aarch64-linux-gnu",
    "/usr/lib64",
    "/usr/lib",
    "/usr/local/lib",
    "/opt/homebrew/opt/llvm/lib",
    "/usr/local/opt/llvm/lib",
)
_VERSION = re.compile(r"libLLVM(?:-|\.so\.|\.)(\d+)")


def _candidates() -> list[tuple[int, str]]:
    found = []
    for d in _SEARCH_DIRS:
        found += glob.glob(os.path.join(d, "libLLVM*.so*"))
        found += glob.glob(os.path.join(d, "llvm-*", "lib", "libLLVM*.so*"))
        found += glob.glob(os.path.join(d, "libLLVM*.dylib"))
    out = []
    for path in found:
        m = _VERSION.search(os.path.basename(path))
        if m and int(m.group(1)) >= MIN_VERSION:
            out.append((int(m.group(1)), path))
    return sorted(set(out), reverse=True)


def find_libllvm() -> str:
    """Return the path of the newest libLLVM >= 17 on this machine.

    Raises:
        LLVMNotFoundError: when none is installed.
    """
    candidates = _candidates()
    if not candidates:
        raise LLVMNotFoundError(
            "no libLLVM >= 17 found for Dr.Jit's CPU backend; install it: "
            "apt-get install libllvm19"
        )
    return candidates[0][1]


def ensure_libllvm() -> None:
    """Set DRJIT_LIBLLVM_PATH unless the user already did."""
    if os.environ.get("DRJIT_LIBLLVM_PATH"):
        return
    os.environ["DRJIT_LIBLLVM_PATH"] = find_libllvm()
