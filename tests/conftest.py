"""Fixtures shared by the tests."""

from __future__ import annotations

import numpy as np
import pytest

from voxformer_edu import kitti


@pytest.fixture
def calib() -> dict[str, np.ndarray]:
    """KITTI odometry sequence 00's calibration, as `kitti.read_calib` returns it (a fresh
    copy per test; tests/test_kitti.py checks every number)."""
    return kitti.sequence_00_calibration()
