import numpy as np
import pytest

from edge_app.frame import Frame, FrameError, is_valid_pose, scale_K
from edge_app.geometry import (R_to_quat_xyzw, invert_T, quat_xyzw_to_R, rotation_about, slerp_T,
                               warp_depth)
from tests.conftest import plane_frames

K = np.array([[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]])


def rgb(w=64, h=48):
    return np.zeros((h, w, 3), np.uint8)


def test_frame_accepts_valid_and_rejects_bad_shapes():
    f = Frame(rgb(), K, np.eye(4), 0.5, 3, np.ones((48, 64), np.float32))
    assert f.size_wh == (64, 48) and f.has_valid_pose and f.frame_id == 3
    with pytest.raises(FrameError, match="HxWx3"):
        Frame(np.zeros((48, 64), np.uint8), K, None, 0, 0)
    with pytest.raises(FrameError, match="uint8"):
        Frame(rgb().astype(np.float32), K, None, 0, 0)
    with pytest.raises(FrameError, match="3x3"):
        Frame(rgb(), np.eye(4), None, 0, 0)
    with pytest.raises(FrameError, match="4x4"):
        Frame(rgb(), K, np.eye(3), 0, 0)
    with pytest.raises(FrameError, match="float32"):
        Frame(rgb(), K, None, 0, 0, np.ones((48, 64)))
    with pytest.raises(FrameError, match="aspect"):
        Frame(rgb(), K, None, 0, 0, np.ones((48, 48), np.float32))


def test_depth_at_other_resolution_gets_rescaled_K():
    f = Frame(rgb(), K, None, 0, 0, np.ones((24, 32), np.float32))
    Kd = f.depth_K_33()
    assert Kd[0, 0] == pytest.approx(25.0) and Kd[0, 2] == pytest.approx(15.5)
    assert not f.has_valid_pose


def test_pose_validity():
    assert not is_valid_pose(None)
    assert not is_valid_pose(np.full((4, 4), np.nan))
    bad = np.eye(4)
    bad[0, 0] = 2.0
    assert not is_valid_pose(bad)
    mirror = np.diag([1.0, 1.0, -1.0, 1.0])
    assert not is_valid_pose(mirror)
    T = np.eye(4)
    T[:3, :3] = rotation_about([1, 2, 3], 0.7)
    T[:3, 3] = [1, -2, 3]
    assert is_valid_pose(T)


def test_scale_K_pixel_centres():
    K2 = scale_K(K, (64, 48), (128, 96))
    # pixel centre convention: the image centre stays the image centre
    assert K2[0, 2] == pytest.approx(63.5) and K2[1, 2] == pytest.approx(47.5)
    assert K2[0, 0] == pytest.approx(100.0)
    np.testing.assert_allclose(scale_K(K2, (128, 96), (64, 48)), K)


def test_quaternion_roundtrip_and_slerp():
    rng = np.random.default_rng(0)
    for _ in range(50):
        R = rotation_about(rng.normal(size=3), rng.uniform(-np.pi, np.pi))
        np.testing.assert_allclose(quat_xyzw_to_R(R_to_quat_xyzw(R)), R, atol=1e-9)
    A = np.eye(4)
    B = np.eye(4)
    B[:3, :3] = rotation_about([0, 0, 1], np.radians(90))
    B[:3, 3] = [2, 0, 0]
    M = slerp_T(A, B, 0.5)
    np.testing.assert_allclose(M[:3, :3], rotation_about([0, 0, 1], np.radians(45)), atol=1e-9)
    np.testing.assert_allclose(M[:3, 3], [1, 0, 0])
    np.testing.assert_allclose(invert_T(B) @ B, np.eye(4), atol=1e-12)


def test_warp_depth_agrees_with_neighbour_on_analytic_plane():
    frames = plane_frames(n=4)
    a, b = frames[0], frames[3]
    warped = warp_depth(a.depth_hw, a.K_33, a.world_T_cam, b.K_33, b.world_T_cam, b.size_wh)
    both = (warped > 0) & (b.depth_hw > 0)
    assert both.mean() > 0.6
    assert np.median(np.abs(warped[both] - b.depth_hw[both])) < 0.01
    # the inverse convention (cam_T_world used as world_T_cam) must not agree
    wrong = warp_depth(a.depth_hw, a.K_33, invert_T(a.world_T_cam), b.K_33, invert_T(b.world_T_cam), b.size_wh)
    both = (wrong > 0) & (b.depth_hw > 0)
    assert both.sum() == 0 or np.median(np.abs(wrong[both] - b.depth_hw[both])) > 0.01
