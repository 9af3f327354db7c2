"""Fixtures shared by the tests."""

from __future__ import annotations

import numpy as np
import pytest

from voxformer_edu import kitti


@pytest.fixture(scope="session")
def calib() -> dict[str, np.ndarray]:
    """KITTI odometry sequence 00's calibration, as `kitti.read_calib` returns it (one dict
    for the whole session: a test that changes a matrix copies it first)."""
    return kitti.sequence_00_calibration()
