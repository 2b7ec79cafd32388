"""Frame conversions against hand-computed rotations."""

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from loadshare.bridge import frames as fr


def test_quat_multiply_matches_rotation_composition():
    a = fr.quat_from_euler_zyx(0.3, -0.2, 1.0)
    b = fr.quat_from_euler_zyx(-0.5, 0.1, 0.4)
    np.testing.assert_allclose(fr.quat_rotmat(fr.quat_multiply(a, b)), fr.quat_rotmat(a) @ fr.quat_rotmat(b), atol=1e-12)


def test_rotation_about_z_by_hand():
    # 90° about z (FLU/NWU): body x (forward) points to world y (west).
    q = np.array([math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)])
    np.testing.assert_allclose(fr.rotate(q, [1.0, 0.0, 0.0]), [0.0, 1.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(fr.rotate_inverse(q, [0.0, 1.0, 0.0]), [1.0, 0.0, 0.0], atol=1e-12)


def test_paper_roll_is_mavlink_roll():
    # Paper: +30° about body x (FLU, right-hand): the left side (+y) goes up (+z).
    th = math.radians(30)
    q_ib = np.array([math.cos(th / 2), math.sin(th / 2), 0.0, 0.0])
    np.testing.assert_allclose(fr.rotate(q_ib, [0, 1, 0]), [0, math.cos(th), math.sin(th)], atol=1e-12)
    # In FRD/NED the same physical motion is the right side (+y FRD) going down: roll +30°.
    q_ned = fr.paper_quat_to_mavlink(q_ib)
    np.testing.assert_allclose(q_ned, [math.cos(th / 2), math.sin(th / 2), 0, 0], atol=1e-12)
    roll, pitch, yaw = fr.euler_zyx_from_quat(q_ned)
    assert roll == pytest.approx(th) and pitch == pytest.approx(0) and yaw == pytest.approx(0)


def test_paper_pitch_and_yaw_flip_sign():
    # Paper +0.2 rad about body y (FLU, y left): nose goes *down* (x tips to −z).
    # In FRD (y right) that is a pitch of −0.2 rad (nose down). Yaw +0.3 about FLU z (up,
    # counter-clockwise from above) is yaw −0.3 in NED (clockwise positive).
    q_pitch = np.array([math.cos(0.1), 0.0, math.sin(0.1), 0.0])
    np.testing.assert_allclose(fr.rotate(q_pitch, [1, 0, 0]), [math.cos(0.2), 0, -math.sin(0.2)], atol=1e-12)
    assert fr.euler_zyx_from_quat(fr.paper_quat_to_mavlink(q_pitch))[1] == pytest.approx(-0.2)
    q_yaw = np.array([math.cos(0.15), 0.0, 0.0, math.sin(0.15)])
    assert fr.yaw_from_quat(fr.paper_quat_to_mavlink(q_yaw)) == pytest.approx(-0.3)


def test_mavlink_and_paper_rotations_agree_on_physical_vectors():
    rng = np.random.default_rng(3)
    for _ in range(20):
        q_ib = fr.quat_normalize(rng.normal(size=4))
        v_b = rng.normal(size=3)
        # rotating in the paper frames, then flipping to NED, equals flipping first and rotating with q_NED_FRD
        lhs = fr.paper_world_to_ned(fr.rotate(q_ib, v_b))
        rhs = fr.rotate(fr.paper_quat_to_mavlink(q_ib), fr.paper_body_to_frd(v_b))
        np.testing.assert_allclose(lhs, rhs, atol=1e-12)
        np.testing.assert_allclose(fr.mavlink_quat_to_paper(fr.paper_quat_to_mavlink(q_ib)), q_ib)
        np.testing.assert_allclose(fr.ned_to_paper_world(fr.paper_world_to_ned(v_b)), v_b)
        np.testing.assert_allclose(fr.frd_to_paper_body(fr.paper_body_to_frd(v_b)), v_b)


def test_attitude_error_angle_and_double_cover():
    q = fr.quat_from_euler_zyx(0.1, 0.0, 0.0)
    assert fr.attitude_error_angle(q, np.array([1.0, 0, 0, 0])) == pytest.approx(0.1)
    assert fr.attitude_error_angle(-q, np.array([1.0, 0, 0, 0])) == pytest.approx(0.1)


def test_normalize_rejects_zero_and_nan():
    with pytest.raises(ValueError):
        fr.quat_normalize([0, 0, 0, 0])
    with pytest.raises(ValueError):
        fr.quat_normalize([float("nan"), 0, 0, 1])


def test_rotation_helpers_equal_scipys_scalar_first_form_bit_for_bit():
    """quat_rotmat / euler_zyx_from_quat reorder to [x, y, z, w] themselves: the same numbers as scipy's scalar_first."""
    rng = np.random.default_rng(7)
    for _ in range(2000):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        fr._ROTMAT_LAST.clear()
        assert (fr.quat_rotmat(q) == Rotation.from_quat(q, scalar_first=True).as_matrix()).all()
        yaw, pitch, roll = Rotation.from_quat(q, scalar_first=True).as_euler("ZYX")
        assert fr.euler_zyx_from_quat(q) == (roll, pitch, yaw)
