"""The DeepVideoMVS keyframe rule and source choice (DESIGN.md §3)."""
import numpy as np

from edge_app.geometry import rotation_about
from edge_app.keyframes import KeyframeBuffer, choose_sources, pose_distance, source_penalty


def _T(t=(0, 0, 0), axis=(0, 1, 0), deg=0.0):
    T = np.eye(4)
    T[:3, :3] = rotation_about(np.asarray(axis, float), np.radians(deg))
    T[:3, 3] = t
    return T


def test_pose_distance_formula():
    d, r, t = pose_distance(_T(), _T((0.3, 0.4, 0)))
    assert (r, t, d) == (0.0, 0.5, 0.5)
    # rotation only: trace = 1 + 2 cos θ, R = sqrt(2 (1 - trace / 3))
    th = np.radians(20)
    d, r, t = pose_distance(_T(), _T(deg=20))
    assert abs(r - np.sqrt(2 * (1 - (1 + 2 * np.cos(th)) / 3))) < 1e-12 and t < 1e-12 and d == r
    # the translation is measured in A's frame: symmetric in size
    a, b = _T((1, 2, 3), deg=40), _T((1.1, 2, 3.2), (1, 0, 0), 10)
    assert abs(pose_distance(a, b)[0] - pose_distance(b, a)[0]) < 1e-12


def test_keyframe_threshold_buffer_size_and_clearing():
    buf = KeyframeBuffer(size=3)
    assert buf.offer(0, _T())                       # the first frame is always a keyframe
    assert not buf.offer(1, _T((0.05, 0, 0)))       # 5 cm: below 0.1
    assert buf.offer(2, _T((0.1, 0, 0)))            # exactly 0.1 from the last keyframe
    assert not buf.offer(3, _T((0.19, 0, 0)))
    for i, x in enumerate((0.25, 0.4, 0.55), start=4):
        assert buf.offer(i, _T((x, 0, 0)))
    assert buf.ids == [4, 5, 6]                     # keeps the last 3
    for _ in range(29):
        buf.lost()
    assert len(buf) == 3
    assert buf.offer(7, _T((0.7, 0, 0)))             # a valid pose resets the loss count
    for _ in range(29):
        buf.lost()
    assert buf.ids == [5, 6, 7] and buf.cleared == 0
    buf.lost()
    assert len(buf) == 0 and buf.cleared == 1


def test_sources_prefer_15cm_baseline_and_pad():
    cur = _T()
    kf = [_T((0.02, 0, 0)), _T((0.15, 0, 0)), _T((0.4, 0, 0)), _T((0.1, 0, 0)), _T((0.15, 0, 0), deg=30)]
    pen = [source_penalty(cur, T) for T in kf]
    assert pen[1] == 0.0 and np.isclose(pen[3], 5 * 0.05 ** 2) and np.isclose(pen[2], 0.25 ** 2)
    assert np.isclose(pen[0], 5 * 0.13 ** 2) and pen[4] > pen[0]   # 30° of rotation costs more
    assert choose_sources(cur, kf, 3) == [1, 3, 2]
    assert choose_sources(cur, kf[:1], 3, [_T((0.01, 0, 0))]) == [0, 1, 0]
    assert choose_sources(cur, [], 2, [_T((0.01, 0, 0))]) == [0, 0]
    assert choose_sources(cur, [], 2) == []


def test_take_pads_the_first_keyframes_with_recent_frames():
    """What the pipeline and the hint probe share: the first keyframe has no sources; the next
    ones get the buffer's keyframes padded with the kept non-keyframes (newest first, at most n);
    once there are n keyframes, none are needed; a cleared buffer forgets them too."""
    buf, n = KeyframeBuffer(), 2
    assert buf.take(0, _T(), "kf0", n) == []
    assert buf.needs_padding(n)
    for i, x in enumerate((0.02, 0.04, 0.06), start=1):
        buf.pad(_T((x, 0, 0)), f"pad{i}", n)
    assert [it for _, it in buf.padding] == ["pad3", "pad2"]
    got = buf.take(4, _T((0.1, 0, 0)), "kf1", n)
    assert [it for _, it in got] == ["kf0", "pad3"] and np.allclose(got[1][0], _T((0.06, 0, 0)))
    assert not buf.needs_padding(n)
    got = buf.take(5, _T((0.25, 0, 0)), "kf2", n)
    assert sorted(it for _, it in got) == ["kf0", "kf1"]
    for _ in range(buf.clear_after):
        buf.lost()
    assert len(buf) == 0 and buf.padding == [] and buf.needs_padding(n)


def test_dev_keyframes_match_the_published_split(seven_scenes_path):
    """The DVMVS rule on the 7-Scenes dev poses picks the keyframes listed in the data README
    (the published DoubleTake test split for this sequence)."""
    poses = [np.loadtxt(seven_scenes_path / f"frame-{i:06d}.pose.txt") for i in range(200)]
    buf = KeyframeBuffer(size=1000)
    ids = [i for i, T in enumerate(poses) if buf.offer(i, T)]
    assert ids == [0, 38, 52, 60, 69, 86, 99, 109, 120, 131, 142, 152, 163, 174, 183, 193]
