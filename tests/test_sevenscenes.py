import numpy as np
import pytest

from edge_app.datasets import SevenScenesSequence, detect_format, open_sequence
from edge_app.datasets.sevenscenes import K_COLOR_33, RGB_T_DEPTH, register_depth_to_color
from edge_app.geometry import invert_T, warp_depth


def test_registration_moves_a_plane_correctly():
    # a fronto-parallel plane at 2 m seen by the depth camera lands in the colour camera at the
    # depth given by the transform: z_rgb = R[2] . p + t_z
    K_d = np.array([[585.0, 0, 320], [0, 585.0, 240], [0, 0, 1]])
    d = np.full((480, 640), 2.0, np.float32)
    reg = register_depth_to_color(d, K_d)
    p = np.array([0.0, 0.0, 2.0])
    z_expected = RGB_T_DEPTH[2, :3] @ p + RGB_T_DEPTH[2, 3]
    u = K_COLOR_33[0, 0] * (RGB_T_DEPTH[0, :3] @ p + RGB_T_DEPTH[0, 3]) / z_expected + K_COLOR_33[0, 2]
    v = K_COLOR_33[1, 1] * (RGB_T_DEPTH[1, :3] @ p + RGB_T_DEPTH[1, 3]) / z_expected + K_COLOR_33[1, 2]
    assert reg[int(round(v)), int(round(u))] == pytest.approx(z_expected, abs=2e-3)
    # the 585 px depth camera sees a narrower field than the 525 px colour camera: the colour
    # image's left and right borders stay empty
    assert (reg[:, :15] == 0).all() and (reg[:, -40:] == 0).all()
    assert (reg[100:380, 100:540] > 0).all()


def test_reads_real_frames(seven_scenes_path):
    seq = open_sequence(seven_scenes_path)
    assert isinstance(seq, SevenScenesSequence) and len(seq) == 200
    assert seq.frame_ids()[:3] == [0, 1, 2] and seq.index_of(38) == 38
    f = seq.read(38)
    assert f.frame_id == 38 and f.size_wh == (640, 480)
    np.testing.assert_allclose(f.K_33, K_COLOR_33)
    assert f.has_valid_pose and f.timestamp_s == pytest.approx(38 / 30)
    valid = f.depth_hw[f.depth_hw > 0]
    assert 0.6 < (f.depth_hw > 0).mean() < 0.95
    assert 0.5 < valid.min() and valid.max() < 4.5
    assert detect_format(seven_scenes_path) is SevenScenesSequence


@pytest.mark.parametrize("i,j", [(0, 10), (38, 52), (99, 109), (183, 193)])
def test_registered_depth_warps_onto_neighbour(seven_scenes_path, i, j):
    """Pose convention and registration: depth of frame i rendered into frame j agrees with j's
    own registered depth (median residual under 2 cm; occlusions excluded by a 10 cm gate)."""
    seq = open_sequence(seven_scenes_path)
    a, b = seq.read(i), seq.read(j)
    w = warp_depth(a.depth_hw, a.K_33, a.world_T_cam, b.K_33, b.world_T_cam, b.size_wh)
    both = (w > 0) & (b.depth_hw > 0)
    assert both.mean() > 0.3
    res = np.abs(w[both] - b.depth_hw[both])
    assert np.median(res) < 0.02
    assert (res < 0.10).mean() > 0.85
    # the inverted convention is far off: the check can fail
    wrong = warp_depth(a.depth_hw, a.K_33, invert_T(a.world_T_cam), b.K_33, invert_T(b.world_T_cam), b.size_wh)
    both = (wrong > 0) & (b.depth_hw > 0)
    assert both.sum() < 1000 or np.median(np.abs(wrong[both] - b.depth_hw[both])) > np.median(res) * 2


def test_unregistered_depth_is_worse(seven_scenes_path):
    """Registration matters: raw depth-camera maps used as if they were colour-camera maps
    disagree more with the neighbour's registered depth than the registered ones."""
    reg = open_sequence(seven_scenes_path)
    raw = SevenScenesSequence(seven_scenes_path, register_depth=False)
    a_raw = raw.read(38)
    a, b = reg.read(38), reg.read(52)
    def med(depth):
        w = warp_depth(depth, a.K_33, a.world_T_cam, b.K_33, b.world_T_cam, b.size_wh)
        both = (w > 0) & (b.depth_hw > 0)
        return np.median(np.abs(w[both] - b.depth_hw[both]))
    assert med(a.depth_hw) < med(a_raw.depth_hw)
