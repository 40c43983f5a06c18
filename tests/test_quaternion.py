"""tsm_msgs_py.quaternion against rotations known by hand (x, y, z, w order)."""

import math

import numpy as np
import pytest

from tsm_msgs_py.quaternion import quat_multiply, quat_rotate

Z90 = (0.0, 0.0, math.sin(math.pi / 4), math.cos(math.pi / 4))  # 90 deg about z
X90 = (math.sin(math.pi / 4), 0.0, 0.0, math.cos(math.pi / 4))  # 90 deg about x


def test_rotation_of_the_axes():
    np.testing.assert_allclose(quat_rotate(Z90, (1.0, 0.0, 0.0)), [0.0, 1.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(quat_rotate(X90, (0.0, 1.0, 0.0)), [0.0, 0.0, 1.0], atol=1e-15)
    # rows at once give the rows one by one
    rows = np.array([[1.0, 2.0, 3.0], [-0.5, 0.25, 4.0]])
    np.testing.assert_array_equal(quat_rotate(X90, rows), [quat_rotate(X90, r) for r in rows])
    assert np.linalg.norm(
        quat_rotate((0.1, -0.7, 0.1, 0.7) / np.linalg.norm([0.1, -0.7, 0.1, 0.7]), rows[0])
    ) == pytest.approx(np.linalg.norm(rows[0]), rel=1e-14)


def test_product_is_rotation_composition():
    zz = quat_multiply(Z90, Z90)  # 180 deg about z
    np.testing.assert_allclose(zz, [0.0, 0.0, 1.0, 0.0], atol=1e-15)
    # (a * b) rotates as b first, then a
    v = np.array([0.3, -1.2, 0.7])
    np.testing.assert_allclose(
        quat_rotate(quat_multiply(Z90, X90), v), quat_rotate(Z90, quat_rotate(X90, v)), atol=1e-15
    )
    assert quat_multiply((0.0, 0.0, 0.0, 1.0), X90) == pytest.approx(X90)
