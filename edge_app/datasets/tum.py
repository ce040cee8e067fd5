"""TUM RGB-D benchmark sequences (also ETH3D SLAM, which uses the same layout).

Layout (https://cvg.cit.tum.de/data/datasets/rgbd-dataset/file_formats):

    DIR/rgb.txt          "timestamp filename" per colour image ('#' lines are comments)
    DIR/depth.txt        "timestamp filename" per depth image
    DIR/groundtruth.txt  "timestamp tx ty tz qx qy qz qw" (optional)
    DIR/accelerometer.txt "timestamp ax ay az" in m/s² (optional)
    DIR/rgb/, DIR/depth/ the images; depth is a 16-bit PNG with 5000 units per metre
    DIR/camera.txt | intrinsics.txt | calibration.txt  optional intrinsics override

Conventions used here:

* Frame ids are the 0-based position of the image in rgb.txt (TUM files are named by
  timestamp, not by number); timestamps are the rgb.txt timestamps (seconds, Unix epoch).
* Depth: each colour image gets the depth image with the nearest timestamp if it is within
  `max_depth_dt_s` (0.02 s, as TUM's associate.py); otherwise the frame has no depth. The
  matching is "nearest", not one-to-one, so one depth image may serve two colour images. The
  fr1/2/3 depth is already registered to the colour camera (same size and K).
* Pose: groundtruth.txt gives the colour camera's optical centre and orientation in the world,
  with OpenCV camera axes, so world_T_cam = [R(q) | t] unchanged. The pose at a colour
  timestamp is interpolated (slerp on rotation, linear on translation) between the two
  bracketing ground-truth samples when they are at most `max_pose_gap_s` (0.1 s) apart; before
  the first / after the last sample or across a longer gap the frame gets world_T_cam = None.
* Intrinsics: a `camera.txt`, `intrinsics.txt` or `calibration.txt` ("fx fy cx cy [dist...]" on
  one line, or a 3x3 matrix) is taken as-is for the colour images. Otherwise the TUM calibration
  is picked by the folder name (freiburg1/2/3 or fr1/2/3, else the 525/525/319.5/239.5 default);
  those are for 640x480 and are rescaled if the images have another size. Lens distortion is
  not applied (the TUM ROS-default images are used as delivered, as the benchmark does).
"""
from __future__ import annotations

import re
from pathlib import Path
from typing import Optional

import numpy as np

from ..depth_io import read_depth_png, read_rgb
from ..frame import Frame, scale_K
from ..geometry import quat_xyzw_to_R, slerp_T
from .base import DatasetError, SequenceReader, float_row, numeric_lines

DEPTH_SCALE = 5000.0
TUM_SIZE_WH = (640, 480)
# fx, fy, cx, cy for 640x480 from the TUM documentation.
TUM_INTRINSICS = {
    "freiburg1": (517.3, 516.5, 318.6, 255.3),
    "freiburg2": (520.9, 521.0, 325.1, 249.7),
    "freiburg3": (535.4, 539.2, 320.1, 247.6),
    "default": (525.0, 525.0, 319.5, 239.5),
}
INTRINSICS_FILES = ("camera.txt", "intrinsics.txt", "calibration.txt")
_FR = re.compile(r"(?:freiburg|(?:^|[^a-z0-9])fr)([123])(?![0-9])")


def K_from_fxfycxcy(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def tum_camera_for_name(name: str) -> str:
    """'freiburg1' / 'freiburg2' / 'freiburg3' / 'default' from a sequence folder name."""
    m = _FR.search(name.lower())
    return f"freiburg{m.group(1)}" if m else "default"


def read_intrinsics_file(path: Path) -> np.ndarray:
    """3x3 K from "fx fy cx cy [distortion...]" on one line or a 3x3 matrix (3 lines)."""
    rows = numeric_lines(path)
    try:
        vals = [[float(x) for x in fields] for _, fields in rows]
    except ValueError as e:
        raise DatasetError(f"{path}: unreadable intrinsics ({e})") from None
    if len(vals) == 3 and all(len(r) == 3 for r in vals):
        K = np.array(vals, dtype=np.float64)
    elif len(vals) == 1 and len(vals[0]) >= 4:
        K = K_from_fxfycxcy(*vals[0][:4])
    else:
        raise DatasetError(f"{path}: expected 'fx fy cx cy' on one line or a 3x3 matrix")
    if not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise DatasetError(f"{path}: invalid intrinsics {K.tolist()}")
    return K


def read_timestamp_list(path: Path) -> tuple[np.ndarray, list[str]]:
    """Timestamps and file names of a TUM rgb.txt / depth.txt."""
    if not path.is_file():
        raise DatasetError(f"{path}: missing")
    ts, names = [], []
    for n, fields in numeric_lines(path):
        try:
            if len(fields) < 2:
                raise ValueError("expected 'timestamp filename'")
            t = float(fields[0])
            if not np.isfinite(t):
                raise ValueError(f"non-finite timestamp {fields[0]!r}")
        except ValueError as e:
            raise DatasetError(f"{path}:{n}: bad line ({e})") from None
        ts.append(t)
        names.append(fields[1])
    return np.array(ts, dtype=np.float64), names


def read_groundtruth(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Sorted timestamps (N,) and rows (N, 7: tx ty tz qx qy qz qw) of a TUM trajectory file.
    Rows with non-finite values or a zero quaternion are dropped (they leave a gap)."""
    ts, rows = [], []
    for n, fields in numeric_lines(path):
        try:
            if len(fields) != 8:
                raise ValueError(f"expected 8 values 'timestamp tx ty tz qx qy qz qw', got {len(fields)}")
            v = [float(x) for x in fields]
        except ValueError as e:
            raise DatasetError(f"{path}:{n}: bad pose line ({e})") from None
        if not all(np.isfinite(v)) or np.linalg.norm(v[4:8]) < 1e-9:
            continue
        ts.append(v[0])
        rows.append(v[1:])
    if not ts:
        return np.zeros(0), np.zeros((0, 7))
    t = np.array(ts)
    order = np.argsort(t, kind="stable")
    return t[order], np.array(rows)[order]


def pose_from_row(row_7: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = quat_xyzw_to_R(row_7[3:7])
    T[:3, 3] = row_7[:3]
    return T


class TumSequence(SequenceReader):
    format_name = "tum"

    def __init__(self, path, max_depth_dt_s: float = 0.02, max_pose_gap_s: float = 0.1,
                 depth_scale: float = DEPTH_SCALE):
        super().__init__(path)
        self.max_depth_dt_s = float(max_depth_dt_s)
        self.max_pose_gap_s = float(max_pose_gap_s)
        self.depth_scale = float(depth_scale)
        self._t, self._rgb = read_timestamp_list(self.path / "rgb.txt")
        if len(self._t) == 0:
            raise DatasetError(f"{self.path / 'rgb.txt'}: lists no images")

        # Depth association: nearest depth timestamp within max_depth_dt_s.
        self._depth: list[Optional[str]] = [None] * len(self._t)
        dfile = self.path / "depth.txt"
        if dfile.is_file():
            dt, dnames = read_timestamp_list(dfile)
            if len(dt):
                order = np.argsort(dt, kind="stable")
                dt = dt[order]
                dnames = [dnames[k] for k in order]
                j = np.clip(np.searchsorted(dt, self._t), 1, len(dt) - 1) if len(dt) > 1 else \
                    np.zeros(len(self._t), dtype=np.int64)
                for i, t in enumerate(self._t):
                    cands = [j[i]] if len(dt) == 1 else [j[i] - 1, j[i]]
                    best = min(cands, key=lambda k: abs(dt[k] - t))
                    if abs(dt[best] - t) <= self.max_depth_dt_s + 1e-9:
                        self._depth[i] = dnames[best]

        # Ground truth: bracketing samples per colour timestamp, decided now, slerped on read.
        self._gt_t, self._gt = np.zeros(0), np.zeros((0, 7))
        gfile = self.path / "groundtruth.txt"
        if gfile.is_file():
            self._gt_t, self._gt = read_groundtruth(gfile)

        # Intrinsics override (used as-is for the rgb size), else TUM's by folder name.
        self.K_override_33: Optional[np.ndarray] = None
        self.intrinsics_source = ""
        for name in INTRINSICS_FILES:
            if (self.path / name).is_file():
                self.K_override_33 = read_intrinsics_file(self.path / name)
                self.intrinsics_source = name
                break
        if self.K_override_33 is None:
            self.camera = tum_camera_for_name(self.path.resolve().name)
            self.intrinsics_source = f"TUM {self.camera} (by folder name)"
        self._imu: Optional[np.ndarray] = None

    @classmethod
    def detect(cls, path: Path) -> bool:
        return (path / "rgb.txt").is_file() and (
            (path / "depth.txt").is_file() or (path / "groundtruth.txt").is_file()
            or (path / "rgb").is_dir())

    def __len__(self) -> int:
        return len(self._t)

    def frame_id(self, index: int) -> int:
        if not -len(self) <= index < len(self):
            raise IndexError(f"{self.path}: frame index {index} out of range (0..{len(self) - 1})")
        return index % len(self)

    def timestamp_s(self, index: int) -> float:
        return float(self._t[index])

    def K_for_size(self, size_wh: tuple[int, int]) -> np.ndarray:
        if self.K_override_33 is not None:
            return self.K_override_33.copy()
        K = K_from_fxfycxcy(*TUM_INTRINSICS[self.camera])
        return K if tuple(size_wh) == TUM_SIZE_WH else scale_K(K, TUM_SIZE_WH, size_wh)

    def pose_at(self, t: float) -> Optional[np.ndarray]:
        """world_T_cam interpolated at time t, or None (outside the trajectory / over a gap)."""
        gt_t = self._gt_t
        n = len(gt_t)
        if n == 0:
            return None
        k = int(np.searchsorted(gt_t, t))
        eps = 1e-6
        if k < n and abs(gt_t[k] - t) <= eps:
            return pose_from_row(self._gt[k])
        if k > 0 and abs(gt_t[k - 1] - t) <= eps:
            return pose_from_row(self._gt[k - 1])
        if k == 0 or k == n:
            return None
        t0, t1 = gt_t[k - 1], gt_t[k]
        if t1 - t0 > self.max_pose_gap_s:
            return None
        return slerp_T(pose_from_row(self._gt[k - 1]), pose_from_row(self._gt[k]),
                       float((t - t0) / (t1 - t0)))

    def read(self, index: int) -> Frame:
        i = self.frame_id(index)
        rgb_path = self.path / self._rgb[i]
        rgb = read_rgb(rgb_path)
        h, w = rgb.shape[:2]
        depth = None
        meta = {"rgb_path": str(rgb_path)}
        if self._depth[i] is not None:
            dpath = self.path / self._depth[i]
            depth = read_depth_png(dpath, self.depth_scale)
            meta["depth_path"] = str(dpath)
        return Frame(rgb_hw3=rgb, K_33=self.K_for_size((w, h)), world_T_cam=self.pose_at(self._t[i]),
                     timestamp_s=float(self._t[i]), frame_id=i, depth_hw=depth, meta=meta)

    def imu_samples(self) -> Optional[np.ndarray]:
        """accelerometer.txt as N x 7 (t, ax, ay, az, NaN, NaN, NaN): TUM has no gyro."""
        p = self.path / "accelerometer.txt"
        if self._imu is None and p.is_file():
            rows = [float_row(p, n, fields, 4, "accelerometer line ('timestamp ax ay az')")
                    for n, fields in numeric_lines(p)]
            imu = np.full((len(rows), 7), np.nan)
            if rows:
                imu[:, :4] = np.array(rows)
            self._imu = imu
        return self._imu

    def info(self) -> dict:
        out = super().info()
        out["intrinsics_source"] = self.intrinsics_source
        out["frames_with_depth"] = sum(d is not None for d in self._depth)
        out["groundtruth_samples"] = int(len(self._gt_t))
        return out
