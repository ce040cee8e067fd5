"""TUM RGB-D, ScanNet and Open3D-layout readers on small synthetic fixtures written in each
format's own conventions, plus the real ICL-NUIM folder in ../shared/data when present.

The scene is analytic: the camera moves inside a convex box-shaped room (five planes), so the
exact depth of every pixel is the nearest positive ray-plane intersection, and a depth map
warped into another frame with the correct poses must agree with that frame's depth up to
depth quantisation and pixel rounding.
"""
from __future__ import annotations

import json
import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from edge_app.datasets import DatasetError, detect_format, open_sequence
from edge_app.datasets.open3d_layout import Open3DLayoutSequence
from edge_app.datasets.scannet import ScanNetSequence, png_size_wh
from edge_app.datasets.sevenscenes import SevenScenesSequence
from edge_app.datasets.tum import TUM_INTRINSICS, TumSequence, tum_camera_for_name
from edge_app.depth_io import FrameReadError
from edge_app.frame import scale_K
from edge_app.geometry import R_to_quat_xyzw, invert_T, rotation_about, warp_depth

# ../shared/data beside the checkout; EDGE_APP_SHARED_DATA overrides it (as in conftest.py).
DATA = Path(os.environ.get("EDGE_APP_SHARED_DATA",
                          Path(__file__).resolve().parents[1].parent / "shared" / "data"))

# ---------------------------------------------------------------------------------------------
# Synthetic scene

# Base frame: cameras near the origin looking along +z (OpenCV axes, y down). The room's planes
# n . X = d with normals pointing into the room; the base frame is moved by G into the "world"
# so that the poses have non-trivial rotations and offsets.
_PLANES_BASE = [
    (np.array([0.25, 0.1, -1.0]), -3.0),   # back wall, tilted
    (np.array([0.0, -1.0, 0.0]), -1.0),    # floor at y = 1
    (np.array([0.0, 1.0, 0.0]), -1.3),     # ceiling at y = -1.3
    (np.array([1.0, 0.0, 0.1]), -1.6),     # left wall
    (np.array([-1.0, 0.0, 0.0]), -1.9),    # right wall
]
G = np.eye(4)
G[:3, :3] = rotation_about([0.3, 1.0, -0.2], 0.9)
G[:3, 3] = [1.5, -0.4, 2.0]


def _world_planes():
    out = []
    for n, d in _PLANES_BASE:
        s = np.linalg.norm(n)
        n_w = G[:3, :3] @ (n / s)
        out.append((n_w, d / s + n_w @ G[:3, 3]))
    return out


PLANES = _world_planes()


def pose_at(t: float) -> np.ndarray:
    """world_T_cam at time t (s): constant velocity, constant-axis rotation, so slerp and
    linear interpolation between any two samples reproduce it exactly."""
    T = np.eye(4)
    T[:3, :3] = rotation_about([0.2, 1.0, 0.1], 0.35 * t) @ rotation_about([1, 0, 0], -0.05)
    T[:3, 3] = np.array([-0.2, 0.1, 0.0]) + np.array([0.35, -0.06, 0.2]) * t
    return G @ T


def render(K: np.ndarray, world_T_cam: np.ndarray, size_wh: tuple[int, int]):
    """Exact depth (float64 metres, z along the optical axis) and a textured RGB uint8 image."""
    w, h = size_wh
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    rays_c = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    rays_w = rays_c @ world_T_cam[:3, :3].T
    C = world_T_cam[:3, 3]
    depth = np.full((h, w), np.inf)
    label = np.zeros((h, w), dtype=np.int64)
    for k, (n, d) in enumerate(PLANES):
        denom = rays_w @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (d - n @ C) / denom
        better = (t > 1e-6) & (t < depth)
        depth[better] = t[better]
        label[better] = k
    assert np.all(np.isfinite(depth)), "camera must be inside the room"
    X = C + depth[..., None] * rays_w
    rgb = np.stack([128 + 90 * np.sin(7 * X[..., 0] + label),
                    128 + 90 * np.sin(5 * X[..., 1] + 2 * label),
                    128 + 90 * np.cos(6 * X[..., 2] - label)], -1)
    return depth, np.clip(rgb, 0, 255).astype(np.uint8)


def write_rgb(path: Path, rgb: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))


def write_depth(path: Path, depth_m: np.ndarray, scale: float) -> np.ndarray:
    """Write uint16 depth * scale; returns the quantised metres as stored."""
    path.parent.mkdir(parents=True, exist_ok=True)
    raw = np.rint(depth_m * scale)
    assert raw.max() < 65535
    assert cv2.imwrite(str(path), raw.astype(np.uint16))
    return raw / scale


def K_of(fx, fy, cx, cy) -> np.ndarray:
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])


def warp_residual(src, dst, invert_poses: bool = False) -> tuple[float, float]:
    """Median |warped src depth - dst depth| (m) over pixels both have, and that overlap."""
    Ts, Td = src.world_T_cam, dst.world_T_cam
    if invert_poses:
        Ts, Td = invert_T(Ts), invert_T(Td)
    h, w = dst.depth_hw.shape
    warped = warp_depth(src.depth_hw, src.depth_K_33(), Ts, dst.depth_K_33(), Td, (w, h))
    m = (warped > 0) & (dst.depth_hw > 0)
    if m.sum() == 0:
        return np.inf, 0.0
    return float(np.median(np.abs(warped[m] - dst.depth_hw[m]))), float(m.mean())


def assert_warp_consistent(src, dst) -> None:
    res, overlap = warp_residual(src, dst)
    assert overlap > 0.3, f"frames {src.frame_id}->{dst.frame_id} overlap only {overlap:.0%}"
    assert res < 0.005, f"frames {src.frame_id}->{dst.frame_id}: median warp residual {res * 1000:.2f} mm"
    # The test can tell conventions apart: the inverse (world-to-camera) reading fails.
    bad, _ = warp_residual(src, dst, invert_poses=True)
    assert bad > 0.02, f"inverse pose convention also fits ({bad * 1000:.1f} mm): test not sensitive"


def corrupt(path: Path) -> None:
    path.write_bytes(b"this is not an image")


# ---------------------------------------------------------------------------------------------
# TUM RGB-D

TUM_T0 = 1305031102.1753
TUM_SIZE = (160, 120)
TUM_N = 9
_TUM_JITTER = [0.0, 0.004, -0.003, 0.002, -0.004, 0.003, 0.001, -0.002, 0.003]
_TUM_DEPTH_DT = [0.011, -0.009, -0.004, 0.002, 0.014, None, -0.004, 0.006, 0.005]  # None: no depth
TUM_GAP_FRAMES = (4, 5, 6)  # ground truth has a 0.12 s hole (0.11 s .. 0.23 s) over these
TUM_NO_DEPTH_FRAME = 5
TUM_DECOY_FRAME = 2     # a second, farther depth image (constant 7 m) near this frame


def tum_times() -> list[float]:
    # As the reader will see them: printed with 6 decimals in rgb.txt.
    return [float(f"{TUM_T0 + i / 30 + _TUM_JITTER[i]:.6f}") for i in range(TUM_N)]


def make_tum(root: Path, name: str = "rgbd_dataset_freiburg1_synth") -> dict:
    seq = root / name
    seq.mkdir(parents=True)
    K = scale_K(TUM_INTRINSICS_K("freiburg1"), (640, 480), TUM_SIZE)
    ts = tum_times()
    rgb_lines = ["# color images", f"# file: '{name}.bag'", "# timestamp filename"]
    depth_lines = ["# depth maps", f"# file: '{name}.bag'", "# timestamp filename"]
    stored = {}
    for i, t in enumerate(ts):
        depth, rgb = render(K, pose_at(t - TUM_T0), TUM_SIZE)
        write_rgb(seq / "rgb" / f"{t:.6f}.png", rgb)
        rgb_lines.append(f"{t:.6f} rgb/{t:.6f}.png")
        if _TUM_DEPTH_DT[i] is not None:
            td = t + _TUM_DEPTH_DT[i]
            stored[i] = write_depth(seq / "depth" / f"{td:.6f}.png", depth, 5000.0)
            depth_lines.append(f"{td:.6f} depth/{td:.6f}.png")
    # Decoy next to frame 2 (farther than its real depth) and an unmatched extra depth image.
    for td in (ts[TUM_DECOY_FRAME] + 0.016, ts[-1] + 5.0):
        write_depth(seq / "depth" / f"{td:.6f}.png", np.full(TUM_SIZE[::-1], 7.0), 5000.0)
        depth_lines.append(f"{td:.6f} depth/{td:.6f}.png")
    (seq / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    (seq / "depth.txt").write_text("\n".join(depth_lines[:3] + sorted(depth_lines[3:])) + "\n")

    # Ground truth at 100 Hz from 0.03 s (after frame 0) to 0.25 s (before frame 8), with a
    # hole from 0.11 s to 0.23 s.
    gt = ["# ground truth trajectory", "# timestamp tx ty tz qx qy qz qw"]
    for k in range(3, 26):
        if 11 < k < 23:
            continue
        tg = float(f"{TUM_T0 + k * 0.01:.4f}")
        T = pose_at(tg - TUM_T0)
        q = R_to_quat_xyzw(T[:3, :3]) * (-1 if k % 3 == 0 else 1)  # q and -q: same rotation
        gt.append(f"{tg:.4f} " + " ".join(f"{x:.9f}" for x in (*T[:3, 3], *q)))
    (seq / "groundtruth.txt").write_text("\n".join(gt) + "\n")
    (seq / "accelerometer.txt").write_text(
        "# accelerometer data\n# timestamp ax ay az\n"
        + "".join(f"{TUM_T0 + k * 0.01:.4f} 0.05 -9.79 0.{k}\n" for k in range(5)))
    return {"path": seq, "K": K, "times": ts, "depth": stored}


def TUM_INTRINSICS_K(cam: str) -> np.ndarray:
    return K_of(*TUM_INTRINSICS[cam])


def test_tum_detect_and_basics(tmp_path):
    fx = make_tum(tmp_path)
    assert detect_format(fx["path"]) is TumSequence
    seq = open_sequence(fx["path"])
    assert seq.format_name == "tum"
    assert len(seq) == TUM_N
    assert seq.frame_ids() == list(range(TUM_N))
    assert [seq.timestamp_s(i) for i in range(TUM_N)] == fx["times"]
    f = seq.read(1)
    assert f.size_wh == TUM_SIZE
    assert np.allclose(f.K_33, fx["K"])  # freiburg1 by folder name, rescaled to 160x120
    imu = seq.imu_samples()
    assert imu.shape == (5, 7) and np.allclose(imu[:, 2], -9.79) and np.all(np.isnan(imu[:, 4:]))
    info = seq.info()
    assert info["frames"] == TUM_N and info["format"] == "tum"


def test_tum_poses_association_and_depth(tmp_path):
    fx = make_tum(tmp_path)
    seq = TumSequence(fx["path"])
    expect_none = {0, *TUM_GAP_FRAMES, TUM_N - 1}  # before GT start, in the hole, after GT end
    frames = [seq.read(i) for i in range(TUM_N)]
    for i, f in enumerate(frames):
        if i in expect_none:
            assert f.world_T_cam is None, f"frame {i} should have no pose"
        else:
            assert f.world_T_cam is not None, f"frame {i} should have a pose"
            np.testing.assert_allclose(f.world_T_cam, pose_at(fx["times"][i] - TUM_T0), atol=1e-6)
            assert f.has_valid_pose
        if i == TUM_NO_DEPTH_FRAME:
            assert f.depth_hw is None
        else:
            assert f.depth_hw is not None and f.depth_hw.dtype == np.float32
            # The nearest depth (not the 7 m decoy), at 5000 units per metre.
            np.testing.assert_allclose(f.depth_hw, fx["depth"][i], atol=1e-6)
            exact, _ = render(fx["K"], pose_at(fx["times"][i] - TUM_T0), TUM_SIZE)
            assert np.abs(f.depth_hw - exact).max() < 1.1e-4
    assert_warp_consistent(frames[1], frames[3])
    assert_warp_consistent(frames[7], frames[2])


def test_tum_intrinsics_override_and_names(tmp_path):
    fx = make_tum(tmp_path, name="plain_sequence")
    seq = TumSequence(fx["path"])
    assert np.allclose(seq.read(1).K_33, scale_K(TUM_INTRINSICS_K("default"), (640, 480), TUM_SIZE))
    (fx["path"] / "camera.txt").write_text("# fx fy cx cy\n130.1 129.2 80.5 60.25\n")
    assert np.allclose(TumSequence(fx["path"]).read(1).K_33, K_of(130.1, 129.2, 80.5, 60.25))
    (fx["path"] / "camera.txt").unlink()
    np.savetxt(fx["path"] / "intrinsics.txt", K_of(131, 132, 79, 61))
    assert np.allclose(TumSequence(fx["path"]).read(1).K_33, K_of(131, 132, 79, 61))
    assert tum_camera_for_name("rgbd_dataset_freiburg2_desk") == "freiburg2"
    assert tum_camera_for_name("fr3_long_office") == "freiburg3"
    assert tum_camera_for_name("my_office_fr12") == "default"
    (fx["path"] / "intrinsics.txt").write_text("1 2\n3\n")
    with pytest.raises(DatasetError, match="intrinsics.txt"):
        TumSequence(fx["path"])


def test_tum_errors(tmp_path):
    fx = make_tum(tmp_path)
    seq = TumSequence(fx["path"])
    bad = fx["path"] / "rgb" / f"{fx['times'][3]:.6f}.png"
    corrupt(bad)
    with pytest.raises(FrameReadError, match=bad.name):
        seq.read(3)
    gt = fx["path"] / "groundtruth.txt"
    gt.write_text(gt.read_text() + "1305031102.5 1 2 3 oops 0 0 1\n")
    with pytest.raises(DatasetError, match="groundtruth.txt"):
        TumSequence(fx["path"])
    gt.unlink()
    assert all(TumSequence(fx["path"]).read(i).world_T_cam is None for i in (1, 2))  # no GT: no poses
    (fx["path"] / "rgb.txt").write_text("# header\nnot-a-time rgb/x.png\n")
    with pytest.raises(DatasetError, match="rgb.txt:2"):
        TumSequence(fx["path"])
    (fx["path"] / "rgb.txt").unlink()
    with pytest.raises(DatasetError, match="rgb.txt"):
        TumSequence(fx["path"])


# ---------------------------------------------------------------------------------------------
# ScanNet

SN_IDS = [0, 2, 4, 6, 8, 10, 12, 14]
SN_LOST = 6                      # pose file of -inf (tracking lost)
SN_COLOR_WH = (320, 240)
SN_DEPTH_WH = (160, 120)
SN_K_COLOR = K_of(262.0, 261.0, 158.7, 121.4)
SN_K_DEPTH = scale_K(SN_K_COLOR, SN_COLOR_WH, SN_DEPTH_WH)


def _K44(K):
    M = np.eye(4)
    M[:3, :3] = K
    return M


def make_scannet(root: Path, layout: str, with_depth: bool = True) -> dict:
    seq = root / f"scene0000_00_{layout}"
    (seq / "intrinsic").mkdir(parents=True)
    np.savetxt(seq / "intrinsic" / "intrinsic_color.txt", _K44(SN_K_COLOR), fmt="%f")
    np.savetxt(seq / "intrinsic" / "intrinsic_depth.txt", _K44(SN_K_DEPTH), fmt="%f")
    np.savetxt(seq / "intrinsic" / "extrinsic_color.txt", np.eye(4), fmt="%f")
    np.savetxt(seq / "intrinsic" / "extrinsic_depth.txt", np.eye(4), fmt="%f")
    paths, stored = {}, {}
    for fid in SN_IDS:
        T = pose_at(fid / 30)
        _, rgb = render(SN_K_COLOR, T, SN_COLOR_WH)
        depth, _ = render(SN_K_DEPTH, T, SN_DEPTH_WH)
        if layout == "flat":
            c, d, p = (seq / f"frame-{fid:06d}.color.jpg", seq / f"frame-{fid:06d}.depth.png",
                       seq / f"frame-{fid:06d}.pose.txt")
        else:
            c, d, p = seq / "color" / f"{fid}.jpg", seq / "depth" / f"{fid}.png", seq / "pose" / f"{fid}.txt"
        write_rgb(c, rgb)
        if with_depth:
            stored[fid] = write_depth(d, depth, 1000.0)
        p.parent.mkdir(parents=True, exist_ok=True)
        if fid == SN_LOST:
            p.write_text("\n".join(["-inf -inf -inf -inf"] * 4) + "\n")
        else:
            np.savetxt(p, T, fmt="%.9f")
        paths[fid] = {"color": c, "depth": d, "pose": p}
    return {"path": seq, "paths": paths, "depth": stored}


@pytest.mark.parametrize("layout", ["flat", "folders"])
def test_scannet_detect_and_frames(tmp_path, layout):
    fx = make_scannet(tmp_path, layout)
    assert detect_format(fx["path"]) is ScanNetSequence
    assert not SevenScenesSequence.detect(fx["path"])
    assert not Open3DLayoutSequence.detect(fx["path"])
    assert not TumSequence.detect(fx["path"])
    seq = open_sequence(fx["path"])
    assert seq.format_name == "scannet" and seq.layout == layout
    assert seq.frame_ids() == SN_IDS  # numeric order (10 after 8 in the unpadded layout)
    assert seq.timestamp_s(3) == pytest.approx(SN_IDS[3] / 30)
    frames = {f.frame_id: f for f in seq}
    for fid, f in frames.items():
        # RGB brought to the depth size and K = intrinsic_depth: one K for both.
        assert f.size_wh == SN_DEPTH_WH and f.depth_hw.shape == SN_DEPTH_WH[::-1]
        np.testing.assert_allclose(f.K_33, SN_K_DEPTH, atol=1e-6)
        np.testing.assert_allclose(f.depth_hw, fx["depth"][fid], atol=1e-6)  # millimetres
        if fid == SN_LOST:
            assert f.world_T_cam is None
        else:
            np.testing.assert_allclose(f.world_T_cam, pose_at(fid / 30), atol=1e-6)
    # The resized colour matches a rendering at the depth resolution (same field of view).
    _, rgb_small = render(SN_K_DEPTH, pose_at(0.0), SN_DEPTH_WH)
    assert np.median(np.abs(frames[0].rgb_hw3.astype(int) - rgb_small)) < 12
    assert_warp_consistent(frames[0], frames[4])
    assert_warp_consistent(frames[14], frames[8])
    assert png_size_wh(fx["paths"][0]["depth"]) == SN_DEPTH_WH


def test_scannet_without_depth_keeps_full_colour(tmp_path):
    fx = make_scannet(tmp_path, "folders", with_depth=False)
    f = ScanNetSequence(fx["path"]).read(0)
    assert f.size_wh == SN_COLOR_WH and f.depth_hw is None
    np.testing.assert_allclose(f.K_33, SN_K_COLOR, atol=1e-6)


def test_scannet_info_txt_instead_of_intrinsic_folder(tmp_path):
    # The C++ SensReader export: frame-*.color.jpg with _info.txt, no intrinsic/ folder.
    fx = make_scannet(tmp_path, "flat")
    for f in (fx["path"] / "intrinsic").iterdir():
        f.unlink()
    (fx["path"] / "intrinsic").rmdir()
    (fx["path"] / "_info.txt").write_text(
        "m_versionNumber = 4\nm_sensorName = StructureSensor\n"
        f"m_colorWidth = {SN_COLOR_WH[0]}\nm_colorHeight = {SN_COLOR_WH[1]}\n"
        f"m_depthWidth = {SN_DEPTH_WH[0]}\nm_depthHeight = {SN_DEPTH_WH[1]}\nm_depthShift = 1000\n"
        "m_calibrationColorIntrinsic = " + " ".join(map(str, _K44(SN_K_COLOR).ravel())) + "\n"
        "m_calibrationDepthIntrinsic = " + " ".join(map(str, _K44(SN_K_DEPTH).ravel())) + "\n"
        "m_frames.size = 8\n")
    assert detect_format(fx["path"]) is ScanNetSequence  # ahead of 7-Scenes, same file names
    f = open_sequence(fx["path"]).read(1)
    np.testing.assert_allclose(f.K_33, SN_K_DEPTH, atol=1e-6)
    np.testing.assert_allclose(f.depth_hw, fx["depth"][2], atol=1e-6)


def test_scannet_errors(tmp_path):
    fx = make_scannet(tmp_path, "flat")
    seq = ScanNetSequence(fx["path"])
    bad = fx["paths"][4]["color"]
    corrupt(bad)
    with pytest.raises(FrameReadError, match=bad.name):
        seq.read(SN_IDS.index(4))
    badp = fx["paths"][8]["pose"]
    badp.write_text("1 2 3\nfoo\n")
    with pytest.raises(FrameReadError, match=badp.name):
        seq.read(SN_IDS.index(8))
    (fx["path"] / "intrinsic" / "intrinsic_depth.txt").write_text("garbled\nmatrix\n")
    with pytest.raises(DatasetError, match="intrinsic_depth.txt"):
        ScanNetSequence(fx["path"])


# ---------------------------------------------------------------------------------------------
# Open3D reconstruction-system layout

O3D_N = 8
O3D_LOGGED = 6                  # trajectory.log covers frames 0..5 only
O3D_WH = (160, 120)
O3D_K = K_of(131.0, 127.5, 80.3, 58.9)


def make_open3d(root: Path, image_dir: str = "image", intrinsics: str = "json", ext: str = "png") -> dict:
    seq = root / f"o3d_{image_dir}_{intrinsics}"
    seq.mkdir(parents=True)
    log, stored = [], {}
    for fid in range(O3D_N):
        T = pose_at(fid / 30 * 2)
        depth, rgb = render(O3D_K, T, O3D_WH)
        write_rgb(seq / image_dir / f"{fid:05d}.{ext}", rgb)
        stored[fid] = write_depth(seq / "depth" / f"{fid:05d}.png", depth, 1000.0)
        if fid < O3D_LOGGED:
            log.append(f"{fid} {fid} {fid + 1}")
            log += [" ".join(f"{x:.10f}" for x in row) for row in T]
    (seq / "trajectory.log").write_text("\n".join(log) + "\n")
    if intrinsics == "json":
        (seq / "camera_intrinsic.json").write_text(json.dumps({
            "width": O3D_WH[0], "height": O3D_WH[1],
            "intrinsic_matrix": O3D_K.T.reshape(-1).tolist()}))  # column-major
    elif intrinsics == "txt":
        np.savetxt(seq / "camera-intrinsics.txt", O3D_K)
    return {"path": seq, "depth": stored}


@pytest.mark.parametrize("image_dir,intrinsics,ext", [("image", "json", "png"), ("color", "txt", "jpg")])
def test_open3d_layout(tmp_path, image_dir, intrinsics, ext):
    fx = make_open3d(tmp_path, image_dir, intrinsics, ext)
    assert detect_format(fx["path"]) is Open3DLayoutSequence
    seq = open_sequence(fx["path"])
    assert seq.format_name == "open3d"
    assert len(seq) == O3D_N and seq.frame_ids() == list(range(O3D_N))
    assert seq.timestamp_s(3) == pytest.approx(0.1)
    frames = list(seq)
    for f in frames:
        np.testing.assert_allclose(f.K_33, O3D_K, atol=1e-9)
        np.testing.assert_allclose(f.depth_hw, fx["depth"][f.frame_id], atol=1e-6)
        if f.frame_id < O3D_LOGGED:
            np.testing.assert_allclose(f.world_T_cam, pose_at(f.frame_id / 30 * 2), atol=1e-6)
        else:
            assert f.world_T_cam is None
    assert_warp_consistent(frames[0], frames[2])
    assert_warp_consistent(frames[5], frames[3])


def test_open3d_default_intrinsics_and_log_by_position(tmp_path):
    fx = make_open3d(tmp_path, intrinsics="none")
    # Renumber the images 100.. while the log stays 0..5: the log is read by sorted position.
    for sub in ("image", "depth"):
        for p in sorted((fx["path"] / sub).iterdir(), reverse=True):
            p.rename(p.with_name(f"{int(p.stem) + 100:05d}{p.suffix}"))
    seq = Open3DLayoutSequence(fx["path"])
    assert seq.frame_ids() == list(range(100, 100 + O3D_N)) and seq.pose_mapping == "sorted position"
    f = seq.read(1)
    assert f.frame_id == 101 and f.depth_hw is not None
    np.testing.assert_allclose(f.world_T_cam, pose_at(1 / 30 * 2), atol=1e-6)
    np.testing.assert_allclose(f.K_33, scale_K(K_of(525, 525, 319.5, 239.5), (640, 480), O3D_WH))


def test_open3d_errors(tmp_path):
    fx = make_open3d(tmp_path)
    seq = Open3DLayoutSequence(fx["path"])
    bad = fx["path"] / "image" / "00002.png"
    corrupt(bad)
    with pytest.raises(FrameReadError, match=bad.name):
        seq.read(2)
    baddepth = fx["path"] / "depth" / "00003.png"
    corrupt(baddepth)
    with pytest.raises(FrameReadError, match=baddepth.name):
        seq.read(3)
    log = fx["path"] / "trajectory.log"
    text = log.read_text().splitlines()
    log.write_text("\n".join(text[:7] + ["0.1 0.2 zz 0.4"] + text[8:]) + "\n")
    with pytest.raises(DatasetError, match=r"trajectory\.log:8"):
        Open3DLayoutSequence(fx["path"])
    log.write_text("\n".join(text[:8]) + "\n")  # truncated mid-entry
    with pytest.raises(DatasetError, match="trajectory.log"):
        Open3DLayoutSequence(fx["path"])
    log.write_text("\n".join(text) + "\n")
    (fx["path"] / "camera_intrinsic.json").write_text('{"width": 160, "height": ')
    with pytest.raises(DatasetError, match="camera_intrinsic.json"):
        Open3DLayoutSequence(fx["path"])


def test_formats_do_not_claim_each_other(tmp_path):
    paths = {"tum": make_tum(tmp_path)["path"], "scannet": make_scannet(tmp_path, "folders")["path"],
             "scannet-flat": make_scannet(tmp_path, "flat")["path"], "open3d": make_open3d(tmp_path)["path"]}
    claims = {name: [r.format_name for r in (TumSequence, ScanNetSequence, Open3DLayoutSequence,
                                              SevenScenesSequence) if r.detect(p)]
              for name, p in paths.items()}
    assert claims == {"tum": ["tum"], "scannet": ["scannet"], "scannet-flat": ["scannet"],
                      "open3d": ["open3d"]}


# ---------------------------------------------------------------------------------------------
# Real data

ICL = DATA / "icl-nuim-livingroom1"


@pytest.mark.skipif(not ICL.is_dir(), reason=f"real data folder {ICL} not present "
                    "(shared/data beside the checkout)")
def test_icl_nuim_livingroom_real():
    assert detect_format(ICL) is Open3DLayoutSequence
    seq = open_sequence(ICL)
    assert seq.format_name == "open3d" and len(seq) == 211
    f0, f10 = seq.read(0), seq.read(10)
    np.testing.assert_allclose(f0.K_33, K_of(525, 525, 319.5, 239.5))
    assert f0.size_wh == (640, 480) and f0.depth_hw.shape == (480, 640)
    assert f0.has_valid_pose and f10.has_valid_pose
    res, overlap = warp_residual(f0, f10)
    assert overlap > 0.5 and res < 0.01, f"median residual {res * 1000:.2f} mm, overlap {overlap:.0%}"
