"""Unit quaternions (x, y, z, w), as geometry_msgs/Quaternion and rerun order them; numpy only, no ROS.

The vessel pose of the contract (``/tsm/machine_pose``, paper Eq. 6-7) is a position and such a quaternion;
the message converters and the rerun logger both place the machine with these two functions.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike

Quaternion = Sequence[float] | np.ndarray  # (x, y, z, w)


def quat_multiply(a: Quaternion, b: Quaternion) -> tuple[float, float, float, float]:
    """Hamilton product a * b of quaternions (x, y, z, w): the rotation b, then a."""
    ax, ay, az, aw = (float(c) for c in a)
    bx, by, bz, bw = (float(c) for c in b)
    return (
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    )


def quat_rotate(q: Quaternion, v: ArrayLike) -> np.ndarray:
    """Rotate v, one vector (3,) or rows (N, 3), by the unit quaternion q (x, y, z, w)."""
    x, y, z, w = (float(c) for c in q)
    u = np.array([x, y, z])
    v = np.asarray(v, dtype=np.float64)
    return v + 2.0 * np.cross(u, np.cross(u, v) + w * v)
