"""Folders in the layout of Open3D's reconstruction system (e.g. ../shared/data/icl-nuim-livingroom1).

    DIR/image/NNNNN.jpg|png   colour (a `color/` folder is accepted instead of `image/`)
    DIR/depth/NNNNN.png       16-bit depth, millimetres (depth_scale 1000), 0 = invalid,
                              registered to the colour image
    DIR/trajectory.log        optional Open3D .log: per frame a header line "i j k" and the 4x4
                              camera-to-world matrix (metres, OpenCV axes) on the next 4 lines
    DIR/camera-intrinsics.txt 3x3 K, or DIR/camera_intrinsic.json (Open3D PinholeCameraIntrinsic:
                              {"width", "height", "intrinsic_matrix": 9 values, COLUMN-major})

Conventions used here:

* Frame ids are the numbers in the colour file names (the last run of digits); if some name
  has no number, ids are the positions in sorted name order and depth is paired by sorted order,
  as Open3D itself does. Timestamps are id / 30.
* Depth is paired with colour by id (depth/00012.png for image/00012.jpg).
* The .log header's first integer is the frame index. It is matched to the frame ids when every
  logged index is a frame id (the usual 0-based numbering, where both readings agree), otherwise
  to the position in sorted order (Open3D's own reading). Frames without a log entry (a log
  shorter than the image list) or without a log file get world_T_cam = None.
* Intrinsics: camera-intrinsics.txt is used as-is; camera_intrinsic.json is rescaled if its
  width/height differ from the images'; without either the PrimeSense default
  525/525/319.5/239.5 for 640x480 (rescaled to the image size).
"""
from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Optional

import numpy as np

from ..depth_io import read_depth_png, read_rgb
from ..frame import Frame, scale_K
from .base import DatasetError, FixedRateSequence, float_row, numeric_lines

FPS = 30.0  # no timestamps in the format: frames are stamped at the capture rate
DEPTH_SCALE = 1000.0
DEFAULT_K_33 = np.array([[525.0, 0.0, 319.5], [0.0, 525.0, 239.5], [0.0, 0.0, 1.0]])
DEFAULT_SIZE_WH = (640, 480)
_IMAGE_EXT = (".jpg", ".jpeg", ".png")
_DIGITS = re.compile(r"\d+")
JSON_INTRINSICS = ("camera_intrinsic.json", "intrinsic.json")


def _image_dir(path: Path) -> Optional[Path]:
    for name in ("image", "color"):
        if (path / name).is_dir():
            return path / name
    return None


def read_log(path: Path) -> dict[int, Optional[np.ndarray]]:
    """Open3D .log trajectory: {first header integer: 4x4 matrix, or None if non-finite}."""
    lines = numeric_lines(path)
    out: dict[int, Optional[np.ndarray]] = {}
    k = 0
    while k < len(lines):
        n, head = lines[k]
        try:
            if len(head) != 3:
                raise ValueError(f"expected a header 'i j k', got {' '.join(head)!r}")
            idx = int(head[0])
            int(head[1]), int(head[2])
        except ValueError as e:
            raise DatasetError(f"{path}:{n}: bad .log header ({e})") from None
        if k + 4 >= len(lines):
            raise DatasetError(f"{path}:{n}: truncated entry (header without 4 matrix rows)")
        rows = [float_row(path, n2, fields, 4, "matrix row") for n2, fields in lines[k + 1:k + 5]]
        if idx in out:
            raise DatasetError(f"{path}:{n}: frame index {idx} appears twice")
        T = np.array(rows)
        out[idx] = T if np.all(np.isfinite(T)) else None
        k += 5
    return out


def read_intrinsic_json(path: Path) -> tuple[np.ndarray, Optional[tuple[int, int]]]:
    """K (3x3) and (width, height) of an Open3D PinholeCameraIntrinsic JSON (column-major)."""
    try:
        d = json.loads(path.read_text())
        m = np.array(d["intrinsic_matrix"], dtype=np.float64)
        if m.size != 9:
            raise ValueError(f"intrinsic_matrix has {m.size} values, expected 9")
        K = m.reshape(3, 3).T  # stored column-major
        size = (int(d["width"]), int(d["height"])) if "width" in d and "height" in d else None
    except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError, ValueError) as e:
        raise DatasetError(f"{path}: bad intrinsics JSON ({type(e).__name__}: {e})") from None
    return K, size


def _check_K(K: np.ndarray, path: Path) -> np.ndarray:
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise DatasetError(f"{path}: invalid intrinsics {np.asarray(K).tolist()}")
    return K


class Open3DLayoutSequence(FixedRateSequence):
    format_name = "open3d"
    fps = FPS

    def __init__(self, path, depth_scale: float = DEPTH_SCALE):
        super().__init__(path)
        self.depth_scale = float(depth_scale)
        idir = _image_dir(self.path)
        if idir is None:
            raise DatasetError(f"{self.path}: no image/ (or color/) folder")
        names = sorted(p for p in idir.iterdir() if p.suffix.lower() in _IMAGE_EXT)
        if not names:
            raise DatasetError(f"{idir}: no .jpg/.png images")
        ddir = self.path / "depth"
        dnames = sorted(p for p in ddir.iterdir() if p.suffix.lower() == ".png") if ddir.is_dir() else []

        nums = [_DIGITS.findall(p.stem) for p in names]
        ids = [int(d[-1]) for d in nums if d]
        if len(ids) == len(names) and len(set(ids)) == len(ids):
            self.id_source = "file name"
            order = np.argsort(ids, kind="stable")
            self._ids = [ids[k] for k in order]
            self._rgb = [names[k] for k in order]
            dmap = {}
            for p in dnames:
                dn = _DIGITS.findall(p.stem)
                if dn:
                    dmap.setdefault(int(dn[-1]), p)
            self._depth = [dmap.get(i) for i in self._ids]
        else:
            self.id_source = "sorted position"
            self._ids = list(range(len(names)))
            self._rgb = names
            if dnames and len(dnames) != len(names):
                raise DatasetError(f"{self.path}: colour names are not numbered and depth/ has "
                                   f"{len(dnames)} files for {len(names)} images (cannot pair)")
            self._depth = list(dnames) if dnames else [None] * len(names)

        # Poses.
        self._pose: list[Optional[np.ndarray]] = [None] * len(self._ids)
        self.pose_mapping = "none"
        log = self.path / "trajectory.log"
        if log.is_file():
            entries = read_log(log)
            pos_of = {fid: k for k, fid in enumerate(self._ids)}
            if all(i in pos_of for i in entries):
                self.pose_mapping = "frame id"
                for i, T in entries.items():
                    self._pose[pos_of[i]] = T
            elif all(0 <= i < len(self._ids) for i in entries):
                self.pose_mapping = "sorted position"
                for i, T in entries.items():
                    self._pose[i] = T
            else:
                raise DatasetError(f"{log}: frame indices {min(entries)}..{max(entries)} match neither "
                                   f"the frame ids {self._ids[0]}..{self._ids[-1]} nor the "
                                   f"{len(self._ids)} positions")

        # Intrinsics.
        self._K_size_wh: Optional[tuple[int, int]] = None  # None: K is for whatever size the images have
        txt = self.path / "camera-intrinsics.txt"
        jsons = [self.path / n for n in JSON_INTRINSICS if (self.path / n).is_file()]
        if txt.is_file():
            try:
                K = np.loadtxt(txt, ndmin=2)
            except (ValueError, UnicodeDecodeError) as e:
                raise DatasetError(f"{txt}: unreadable ({e})") from None
            if K.shape != (3, 3):
                raise DatasetError(f"{txt}: expected a 3x3 matrix, got shape {K.shape}")
            self.K_33 = _check_K(K, txt)
            self.intrinsics_source = txt.name
        elif jsons:
            K, self._K_size_wh = read_intrinsic_json(jsons[0])
            self.K_33 = _check_K(K, jsons[0])
            self.intrinsics_source = jsons[0].name
        else:
            self.K_33 = DEFAULT_K_33.copy()
            self._K_size_wh = DEFAULT_SIZE_WH
            self.intrinsics_source = "PrimeSense default"

    @classmethod
    def detect(cls, path: Path) -> bool:
        # ScanNet's Python export also has color/ + depth/, but with intrinsic/ and pose/ folders.
        if (path / "intrinsic").is_dir() or (path / "pose").is_dir():
            return False
        return _image_dir(path) is not None and \
            ((path / "depth").is_dir() or (path / "trajectory.log").is_file())

    def K_for_size(self, size_wh: tuple[int, int]) -> np.ndarray:
        if self._K_size_wh is None or tuple(size_wh) == self._K_size_wh:
            return self.K_33.copy()
        return scale_K(self.K_33, self._K_size_wh, size_wh)

    def read(self, index: int) -> Frame:
        fid = self._ids[index]
        rgb = read_rgb(self._rgb[index])
        meta = {"rgb_path": str(self._rgb[index])}
        depth = None
        if self._depth[index] is not None:
            depth = read_depth_png(self._depth[index], self.depth_scale)
            meta["depth_path"] = str(self._depth[index])
        pose = self._pose[index]
        return Frame(rgb_hw3=rgb, K_33=self.K_for_size((rgb.shape[1], rgb.shape[0])),
                     world_T_cam=None if pose is None else pose.copy(), timestamp_s=fid / self.fps,
                     frame_id=fid, depth_hw=depth, meta=meta)

    def info(self) -> dict:
        out = super().info()
        out["intrinsics_source"] = self.intrinsics_source
        out["pose_mapping"] = self.pose_mapping
        out["frames_with_pose"] = sum(p is not None for p in self._pose)
        return out
