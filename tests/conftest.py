"""Fixtures shared by test modules."""

from __future__ import annotations

import pytest
from _firmware_build import ensure_core_library

from services.actuator_ble.core_ffi import CoreLibrary, load_core


@pytest.fixture(scope="session")
def core() -> CoreLibrary:
    """The firmware's C core, built on the host if needed (bounded), loaded through ctypes."""
    try:
        return load_core(ensure_core_library(timeout_s=120.0))
    except RuntimeError as e:
        pytest.fail(f"cannot build the firmware core: {e}")
