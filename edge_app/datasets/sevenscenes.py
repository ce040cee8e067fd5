"""Raw Microsoft 7-Scenes sequence folders (frame-XXXXXX.color.png|jpg/.depth.png/.pose.txt).

The raw depth is in the Kinect depth camera (fx = fy = 585); it is registered here to the colour
camera (fx = fy = 525, cx = 320, cy = 240) with the LIRIS calibration `rgb_T_depth`, as the
published 7-Scenes depth benchmarks do (see ../shared/data/7scenes-*/README.md). Pose files are
used unchanged as the colour camera's world_T_cam. 7-Scenes has no timestamps: frames are
stamped at the capture rate of 30 Hz.
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ..depth_io import FrameReadError, read_depth_png, read_rgb
from ..frame import Frame
from ..geometry import backproject_depth, project_to_depth, transform_points
from .base import DatasetError, FixedRateSequence

K_COLOR_33 = np.array([[525.0, 0, 320.0], [0, 525.0, 240.0], [0, 0, 1]])
K_DEPTH_DEFAULT_33 = np.array([[585.0, 0, 320.0], [0, 585.0, 240.0], [0, 0, 1]])
RGB_T_DEPTH = np.array([
    [0.99996518012567637, 0.0026765126468950343, -0.0079041012313000904, -0.025558943178152542],
    [-0.0027409311281316700, 0.99996302803027592, -0.0081504520778013286, 0.00010109636268061706],
    [0.0078819942130445332, 0.0081718328771890631, 0.99993554558014031, 0.0020318321729487039],
    [0, 0, 0, 1]])
FPS = 30.0  # no timestamps in the format: frames are stamped at the capture rate
_NAME = re.compile(r"frame-(\d+)\.color\.(png|jpg)$")


def register_depth_to_color(depth_hw: np.ndarray, K_depth_33: np.ndarray = K_DEPTH_DEFAULT_33,
                            K_color_33: np.ndarray = K_COLOR_33, rgb_T_depth: np.ndarray = RGB_T_DEPTH,
                            size_wh: tuple[int, int] = (640, 480)) -> np.ndarray:
    """Depth (metres) from the depth camera re-projected into the colour camera: back-project
    with the depth K, move by rgb_T_depth, project with the colour K, nearest depth per pixel."""
    pts_depth, _ = backproject_depth(depth_hw, K_depth_33)
    return project_to_depth(transform_points(rgb_T_depth, pts_depth), K_color_33, size_wh)


class SevenScenesSequence(FixedRateSequence):
    format_name = "7scenes"
    fps = FPS

    def __init__(self, path, register_depth: bool = True):
        super().__init__(path)
        self.register = register_depth
        entries = []
        for p in self.path.iterdir():
            m = _NAME.match(p.name)
            if m:
                entries.append((int(m.group(1)), p))
        if not entries:
            raise DatasetError(f"{self.path}: no frame-XXXXXX.color.png/jpg files")
        entries.sort()
        self._ids = [e[0] for e in entries]
        self._color = [e[1] for e in entries]
        kfile = self.path / "camera-intrinsics.txt"
        self.K_depth_33 = K_DEPTH_DEFAULT_33
        if kfile.is_file():
            try:
                K = np.loadtxt(kfile)
            except ValueError as e:
                raise DatasetError(f"{kfile}: unreadable ({e})") from None
            if K.shape != (3, 3):
                raise DatasetError(f"{kfile}: expected a 3x3 matrix, got shape {K.shape}")
            self.K_depth_33 = K

    @classmethod
    def detect(cls, path: Path) -> bool:
        return any(_NAME.match(p.name) for p in path.glob("frame-*.color.*")) and \
            not (path / "intrinsic").is_dir()

    def _stem(self, index: int) -> Path:
        return self.path / f"frame-{self._color[index].name.split('-')[1].split('.')[0]}"

    def read(self, index: int) -> Frame:
        stem = self._stem(index)
        rgb = read_rgb(self._color[index])
        h, w = rgb.shape[:2]
        K = K_COLOR_33 if (w, h) == (640, 480) else \
            np.array([[525.0 * w / 640, 0, 320.0 * w / 640], [0, 525.0 * h / 480, 240.0 * h / 480], [0, 0, 1]])
        depth = None
        dpath = Path(f"{stem}.depth.png")
        if dpath.is_file():
            raw = read_depth_png(dpath)
            raw[raw >= 65.535] = 0  # 65535 marks invalid in some 7-Scenes releases
            depth = register_depth_to_color(raw, self.K_depth_33, K, RGB_T_DEPTH, (w, h)) \
                if self.register else raw
        pose = None
        ppath = Path(f"{stem}.pose.txt")
        if ppath.is_file():
            try:
                pose = np.loadtxt(ppath)
            except ValueError as e:
                raise FrameReadError(f"{ppath}: unreadable pose ({e})") from None
            if pose.shape != (4, 4):
                raise FrameReadError(f"{ppath}: expected a 4x4 matrix, got shape {pose.shape}")
            if not np.all(np.isfinite(pose)) or np.abs(pose).max() > 1e6:
                pose = np.full((4, 4), np.nan)  # 7-Scenes marks lost tracking with -inf/huge values
        return Frame(rgb_hw3=rgb, K_33=K, world_T_cam=pose, timestamp_s=self.timestamp_s(index),
                     frame_id=self._ids[index], depth_hw=depth)
