import numpy as np
import pytest

from partpose.errors import InputError
from partpose.geometry.pose import Pose
from partpose.geometry.rotations import (
    axis_angle_to_rotmat,
    euler_to_rotmat,
    look_at_rotmat,
    quat_to_rotmat,
    r6d_to_rotmat,
    rotation_angle_deg,
    rotmat_to_6d,
    rotmat_to_axis_angle,
    rotmat_to_quat,
)


def random_pose(rng) -> Pose:
    return Pose(axis_angle_to_rotmat(rng.normal(size=3)), rng.normal(size=3) * 100)


def test_compose_inverse_roundtrip():
    rng = np.random.default_rng(0)
    a, b = random_pose(rng), random_pose(rng)
    assert (a @ a.inverse()).allclose(Pose.identity(), 1e-12, 1e-9)
    p = rng.normal(size=(10, 3))
    np.testing.assert_allclose((a @ b).apply(p), a.apply(b.apply(p)), atol=1e-9)
    np.testing.assert_allclose(Pose.from_matrix(a.to_list16()).matrix, a.matrix)


def test_known_answer_rotation_about_z():
    p = Pose(axis_angle_to_rotmat([0, 0, np.pi / 2]), [10, 0, 0])
    np.testing.assert_allclose(p.apply([1.0, 0, 0]), [10, 1, 0], atol=1e-12)


def test_bad_inputs():
    with pytest.raises(InputError, match="NaN"):
        Pose(np.eye(3), [0, np.nan, 0])
    with pytest.raises(InputError, match="3x3"):
        Pose(np.eye(4), [0, 0, 0])
    with pytest.raises(InputError, match="last row"):
        Pose.from_matrix(np.ones((4, 4)))


def test_rotation_conversions_roundtrip():
    rng = np.random.default_rng(1)
    R = axis_angle_to_rotmat(rng.normal(size=(20, 3)))
    np.testing.assert_allclose(quat_to_rotmat(rotmat_to_quat(R)), R, atol=1e-10)
    np.testing.assert_allclose(axis_angle_to_rotmat(rotmat_to_axis_angle(R)), R, atol=1e-10)
    np.testing.assert_allclose(r6d_to_rotmat(rotmat_to_6d(R)), R, atol=1e-10)
    assert rotmat_to_quat(np.eye(3)).tolist() == [1, 0, 0, 0]
    np.testing.assert_allclose(euler_to_rotmat([0, 0, np.pi / 2]), axis_angle_to_rotmat([0, 0, np.pi / 2]), atol=1e-12)


def test_rotation_angle_closed_form():
    R = axis_angle_to_rotmat([0, 0.3, 0])
    assert rotation_angle_deg(R, np.eye(3)) == pytest.approx(np.degrees(0.3))


def test_look_at():
    R = look_at_rotmat([0, 0, 1000], [0, 0, 0], up=[0, 1, 0])
    np.testing.assert_allclose(R[:, 2], [0, 0, -1], atol=1e-12)  # optical axis points at the target
    assert np.linalg.det(R) == pytest.approx(1.0)
