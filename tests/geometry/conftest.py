"""Shared fixtures for the geometry tests."""

from pathlib import Path

import numpy as np
import pytest
import torch

REPO = Path(__file__).resolve().parents[2]
MIDDLEBURY_GT = REPO / "../shared/data/middlebury_temple_ring/gt_cameras_colmap.txt"

#: every supported model with plausible COLMAP parameters for a 640 x 480 image
MODEL_PARAMS = {
    "SIMPLE_PINHOLE": [500.0, 320.0, 240.0],
    "PINHOLE": [500.0, 510.0, 318.0, 243.0],
    "SIMPLE_RADIAL": [500.0, 320.0, 240.0, 0.05],
    "RADIAL": [500.0, 320.0, 240.0, 0.05, -0.02],
    "OPENCV": [500.0, 510.0, 318.0, 243.0, 0.05, -0.02, 0.001, -0.002],
}


@pytest.fixture(scope="session")
def middlebury_cameras():
    """Rows ``(name, width, height, fx, fy, cx, cy, qw, qx, qy, qz, tx, ty, tz)`` of real GT."""
    if not MIDDLEBURY_GT.exists():
        pytest.skip(f"real data not found: {MIDDLEBURY_GT}")
    rows = [line.split() for line in MIDDLEBURY_GT.read_text().splitlines()]
    rows = [r for r in rows if r and not r[0].startswith("#")]
    return [(r[0], *np.asarray(r[1:], dtype=np.float64)) for r in rows[:8]]


@pytest.fixture(autouse=True)
def _seed():
    """Deterministic random inputs in every geometry test."""
    torch.manual_seed(0)
