"""Build (if needed) the host shared library of the firmware C core for the ctypes tests.

The normal path is firmware/build_and_test.sh (run by `make test` before pytest). When the .so is
missing or older than a core source, this runs the same CMake configure + build of just the
`up2s_core` target, bounded by a timeout, so `pytest tests/test_firmware*.py` works on its own.
"""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

from services.actuator_ble.core_ffi import DEFAULT_LIBRARY_PATH, LIBRARY_ENV_VAR, REPO_ROOT

FIRMWARE_DIR = REPO_ROOT / "firmware"
BUILD_DIR = DEFAULT_LIBRARY_PATH.parent


def _newest_source_mtime() -> float:
    files = [*FIRMWARE_DIR.glob("core/*.[ch]"), FIRMWARE_DIR / "CMakeLists.txt"]
    return max(f.stat().st_mtime for f in files)


def ensure_core_library(timeout_s: float = 120.0) -> Path:
    """Path of an up-to-date libup2s_core.so; raises RuntimeError with the build log on failure."""
    override = os.environ.get(LIBRARY_ENV_VAR)
    if override:
        return Path(override)  # caller-provided build: load_core reports if it is missing
    lib = DEFAULT_LIBRARY_PATH
    if lib.is_file() and lib.stat().st_mtime >= _newest_source_mtime():
        return lib
    if shutil.which("cmake") is None:
        raise RuntimeError(f"{lib} is missing or stale and cmake is not installed to build it")
    configure = ["cmake", "-S", str(FIRMWARE_DIR), "-B", str(BUILD_DIR), "-DUP2S_HOST_TESTS=ON"]
    if not (BUILD_DIR / "CMakeCache.txt").is_file() and shutil.which("ninja"):
        configure.append("-GNinja")  # same choice as firmware/build_and_test.sh
    for cmd in (configure, ["cmake", "--build", str(BUILD_DIR), "--target", "up2s_core"]):
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s, check=False)
        except subprocess.TimeoutExpired as e:
            raise RuntimeError(
                f"building the firmware core timed out after {timeout_s} s: {' '.join(cmd)}"
            ) from e
        if proc.returncode != 0:
            raise RuntimeError(
                f"{' '.join(cmd)} failed ({proc.returncode}):\n{proc.stdout[-3000:]}{proc.stderr[-3000:]}"
            )
    if not lib.is_file():
        raise RuntimeError(f"build finished but {lib} does not exist")
    return lib
