"""Shared helpers: import path, free-space verification scenes."""

import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from tsm_sim.scene import Scene


def still_machine(initial, **changes):
    """A scene with a motionless, untilted vessel (K_l = K_g), no feed, the given particles.

    Args:
        initial: list of (x, y, z, vx, vy, vz, r) tuples.
        changes: dotted keys with '.' written as '__' (e.g. solver__gravity=0.0).
    """
    flat = {
        "feed.mode": "none",
        "machine.speed_rpm": 0.0,
        "machine.alpha_deg": 0.0,
        "machine.beta_deg": 0.0,
        "machine.eccentricity_m": 0.0,
        "particles.initial": [float(v) for p in initial for v in p],
    }
    flat.update({k.replace("__", "."): v for k, v in changes.items()})
    return Scene.from_dict(flat)


@pytest.fixture
def rng():
    return np.random.default_rng(12345)
