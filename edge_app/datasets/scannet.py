"""ScanNet scenes exported from their .sens files.

Two export layouts are read:

    C++ SensReader:     DIR/frame-000000.color.jpg, frame-000000.depth.png, frame-000000.pose.txt
    Python SensReader:  DIR/color/0.jpg, DIR/depth/0.png, DIR/pose/0.txt

plus the intrinsics, `DIR/intrinsic/intrinsic_color.txt` and `intrinsic_depth.txt` (4x4, the
3x3 K in the top left; `extrinsic_color.txt` / `extrinsic_depth.txt` are read if present). A
C++ export's `_info.txt` (m_calibrationColorIntrinsic = 16 values, m_depthShift, ...) is used
when there is no intrinsic/ folder. The intrinsic/ folder (or _info.txt) is what tells a
ScanNet export from a 7-Scenes folder, which has the same frame-*.color.* names.

Conventions used here:

* Depth is uint16 millimetres (m_depthShift = 1000), 0 = invalid, registered to the colour
  camera (ScanNet's extrinsics are identity; they are exposed but not applied).
* Colour is usually 1296x968 and depth 640x480 with the same field of view. When the scene has
  depth files, every frame's RGB is resized (cv2.INTER_AREA) to the depth resolution and K is
  intrinsic_depth, so RGB and depth share one size and one K. Without depth files the RGB stays
  at full size with K = intrinsic_color.
* Poses are 4x4 camera-to-world (metres, OpenCV axes) used unchanged. ScanNet marks frames with
  lost tracking by -inf entries: a non-finite pose gives world_T_cam = None (the frame is kept).
  A missing pose file also gives None.
* Frame ids are the numbers in the file names; timestamps are id / 30 (ScanNet records at 30 Hz
  and the export keeps no timestamps).
"""
from __future__ import annotations

import re
from pathlib import Path
from typing import Optional

import cv2
import numpy as np

from ..depth_io import FrameReadError, read_depth_png, read_rgb
from ..frame import Frame, scale_K
from .base import DatasetError, FixedRateSequence

FPS = 30.0  # no timestamps in the format: frames are stamped at the capture rate
DEPTH_SCALE = 1000.0
_FLAT = re.compile(r"frame-(\d+)\.color\.(jpg|jpeg|png)$", re.IGNORECASE)
_IMAGE_EXT = (".jpg", ".jpeg", ".png")


def _read_matrix(path: Path, what: str, err=DatasetError) -> np.ndarray:
    try:
        M = np.loadtxt(path, ndmin=2)
    except (ValueError, UnicodeDecodeError) as e:
        raise err(f"{path}: unreadable {what} ({e})") from None
    if M.shape != (4, 4) and M.shape != (3, 3):
        raise err(f"{path}: expected a 4x4 (or 3x3) matrix, got shape {M.shape}")
    return M


def _K_of(M: np.ndarray, path: Path) -> np.ndarray:
    K = np.array(M[:3, :3], dtype=np.float64)
    if not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise DatasetError(f"{path}: invalid intrinsics {K.tolist()}")
    return K


def _read_info(path: Path) -> dict:
    """`key = values` lines of a ScanNet _info.txt."""
    out = {}
    for n, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
        if "=" in line:
            k, v = line.split("=", 1)
            out[k.strip()] = v.strip()
    return out


def png_size_wh(path: Path) -> Optional[tuple[int, int]]:
    """Width and height from a PNG's IHDR chunk, without decoding (None if not a PNG)."""
    try:
        with open(path, "rb") as f:
            head = f.read(24)
    except OSError:
        return None
    if len(head) < 24 or head[:8] != b"\x89PNG\r\n\x1a\n" or head[12:16] != b"IHDR":
        return None
    return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")


class ScanNetSequence(FixedRateSequence):
    format_name = "scannet"
    fps = FPS

    def __init__(self, path, depth_scale: Optional[float] = None):
        super().__init__(path)
        self.layout = "flat" if any(_FLAT.match(p.name) for p in self.path.glob("frame-*.color.*")) \
            else "folders"
        rgb, depth, pose = {}, {}, {}
        if self.layout == "flat":
            for p in self.path.iterdir():
                m = _FLAT.match(p.name)
                if m:
                    fid = int(m.group(1))
                    if fid in rgb:
                        raise DatasetError(f"{self.path}: two colour files for frame {fid}")
                    rgb[fid] = p
                    stem = f"frame-{m.group(1)}"
                    depth[fid] = self.path / f"{stem}.depth.png"
                    pose[fid] = self.path / f"{stem}.pose.txt"
        else:
            cdir = self.path / "color"
            if not cdir.is_dir():
                raise DatasetError(f"{self.path}: no frame-XXXXXX.color.jpg files and no color/ folder")
            for p in cdir.iterdir():
                if p.suffix.lower() in _IMAGE_EXT and p.stem.isdigit():
                    fid = int(p.stem)
                    if fid in rgb:
                        raise DatasetError(f"{cdir}: two colour files for frame {fid}")
                    rgb[fid] = p
                    depth[fid] = self.path / "depth" / f"{p.stem}.png"
                    pose[fid] = self.path / "pose" / f"{p.stem}.txt"
        if not rgb:
            raise DatasetError(f"{self.path}: no colour frames found ({self.layout} layout)")
        self._ids = sorted(rgb)
        self._rgb = [rgb[i] for i in self._ids]
        self._pose = [pose[i] for i in self._ids]
        self._depth: list[Optional[Path]] = [depth[i] if depth[i].is_file() else None for i in self._ids]
        self.has_depth = any(d is not None for d in self._depth)

        # Intrinsics: intrinsic/ folder, else _info.txt.
        self.depth_scale = DEPTH_SCALE
        self.K_color_33: Optional[np.ndarray] = None
        self.K_depth_33: Optional[np.ndarray] = None
        self.extrinsic_color: Optional[np.ndarray] = None
        self.extrinsic_depth: Optional[np.ndarray] = None
        idir = self.path / "intrinsic"
        info = self.path / "_info.txt"
        if idir.is_dir():
            for name, attr in (("intrinsic_color.txt", "K_color_33"), ("intrinsic_depth.txt", "K_depth_33")):
                f = idir / name
                if f.is_file():
                    setattr(self, attr, _K_of(_read_matrix(f, "intrinsics"), f))
            for name, attr in (("extrinsic_color.txt", "extrinsic_color"),
                               ("extrinsic_depth.txt", "extrinsic_depth")):
                f = idir / name
                if f.is_file():
                    setattr(self, attr, _read_matrix(f, "extrinsics"))
            where = idir
        elif info.is_file():
            kv = _read_info(info)
            for key, attr in (("m_calibrationColorIntrinsic", "K_color_33"),
                              ("m_calibrationDepthIntrinsic", "K_depth_33")):
                if key in kv:
                    try:
                        M = np.array([float(x) for x in kv[key].split()]).reshape(4, 4)
                    except ValueError as e:
                        raise DatasetError(f"{info}: bad {key} ({e})") from None
                    setattr(self, attr, _K_of(M, info))
            if "m_depthShift" in kv:
                try:
                    self.depth_scale = float(kv["m_depthShift"])
                except ValueError:
                    raise DatasetError(f"{info}: bad m_depthShift {kv['m_depthShift']!r}") from None
            where = info
        else:
            raise DatasetError(f"{self.path}: no intrinsic/ folder and no _info.txt")
        if depth_scale is not None:
            self.depth_scale = float(depth_scale)
        if self.has_depth and self.K_depth_33 is None and self.K_color_33 is None:
            raise DatasetError(f"{where}: no depth or colour intrinsics (intrinsic_depth.txt / intrinsic_color.txt)")
        if not self.has_depth and self.K_color_33 is None:
            raise DatasetError(f"{where}: no colour intrinsics (intrinsic_color.txt) and no depth frames")
        self._depth_size_wh: Optional[tuple[int, int]] = None

    @classmethod
    def detect(cls, path: Path) -> bool:
        calib = (path / "intrinsic").is_dir() or (path / "_info.txt").is_file()
        if not calib:
            return False
        if any(_FLAT.match(p.name) for p in path.glob("frame-*.color.*")):
            return True
        return (path / "color").is_dir()

    def depth_size_wh(self) -> Optional[tuple[int, int]]:
        """The depth resolution (from the first depth PNG's header), None without depth."""
        if self._depth_size_wh is None and self.has_depth:
            first = next(d for d in self._depth if d is not None)
            size = png_size_wh(first)
            if size is None:
                d = read_depth_png(first, self.depth_scale)
                size = (d.shape[1], d.shape[0])
            self._depth_size_wh = size
        return self._depth_size_wh

    def _read_pose(self, path: Path) -> Optional[np.ndarray]:
        if not path.is_file():
            return None
        T = _read_matrix(path, "pose", FrameReadError)
        if T.shape != (4, 4):
            raise FrameReadError(f"{path}: expected a 4x4 matrix, got shape {T.shape}")
        return T if np.all(np.isfinite(T)) else None

    def read(self, index: int) -> Frame:
        fid = self._ids[index]
        rgb = read_rgb(self._rgb[index])
        meta = {"rgb_path": str(self._rgb[index])}
        depth = None
        if self.has_depth:
            dpath = self._depth[index]
            if dpath is not None:
                depth = read_depth_png(dpath, self.depth_scale)
                meta["depth_path"] = str(dpath)
                size = (depth.shape[1], depth.shape[0])
            else:
                size = self.depth_size_wh()
            h, w = rgb.shape[:2]
            if (w, h) != size:
                rgb = cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)
            K = self.K_depth_33 if self.K_depth_33 is not None else scale_K(self.K_color_33, (w, h), size)
        else:
            K = self.K_color_33
        return Frame(rgb_hw3=rgb, K_33=K.copy(), world_T_cam=self._read_pose(self._pose[index]),
                     timestamp_s=fid / self.fps, frame_id=fid, depth_hw=depth, meta=meta)

    def info(self) -> dict:
        out = super().info()
        out["layout"] = self.layout
        if self.K_color_33 is not None:
            out["K_color"] = np.round(self.K_color_33, 4).tolist()
        return out
