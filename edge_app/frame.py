"""The one frame type every source yields and everything downstream reads.

Units and frames: RGB uint8 HxWx3, `K_33` pinhole intrinsics in pixels for the RGB's size,
`world_T_cam` a 4x4 float64 camera-to-world rigid transform in metres with OpenCV camera axes
(x right, y down, z forward), timestamps in seconds, depth float32 metres with 0 = invalid.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import numpy as np


class FrameError(ValueError):
    """A frame that violates the interface (wrong shapes, dtypes, non-finite values)."""


@dataclass
class Frame:
    """One colour image with its intrinsics, optional pose and optional ground-truth depth.

    `world_T_cam` is None for "no pose" (tracking lost, not yet initialised). A pose that is
    present but non-finite or not rigid is kept as delivered so faults stay visible; use
    `has_valid_pose` before trusting it.

    `depth_hw` (float32 metres, 0 = invalid) is registered to the colour camera. It may have a
    different size than the RGB (e.g. ScanNet); it then shares the RGB's field of view and its
    intrinsics are `K_33` rescaled with `scale_K`.
    """

    rgb_hw3: np.ndarray
    K_33: np.ndarray
    world_T_cam: Optional[np.ndarray]
    timestamp_s: float
    frame_id: int
    depth_hw: Optional[np.ndarray] = None
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        rgb = self.rgb_hw3
        if not isinstance(rgb, np.ndarray) or rgb.ndim != 3 or rgb.shape[2] != 3:
            raise FrameError(f"frame {self.frame_id}: rgb must be HxWx3, got "
                             f"{getattr(rgb, 'shape', type(rgb).__name__)}")
        if rgb.dtype != np.uint8:
            raise FrameError(f"frame {self.frame_id}: rgb must be uint8, got {rgb.dtype}")
        K = np.asarray(self.K_33, dtype=np.float64)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise FrameError(f"frame {self.frame_id}: K must be a finite 3x3 with positive focal "
                             f"lengths, got {K.tolist()}")
        self.K_33 = K
        if self.world_T_cam is not None:
            pose = np.asarray(self.world_T_cam, dtype=np.float64)
            if pose.shape != (4, 4):
                raise FrameError(f"frame {self.frame_id}: world_T_cam must be 4x4, got {pose.shape}")
            self.world_T_cam = pose
        if self.depth_hw is not None:
            d = self.depth_hw
            if not isinstance(d, np.ndarray) or d.ndim != 2:
                raise FrameError(f"frame {self.frame_id}: depth must be HxW, got "
                                 f"{getattr(d, 'shape', type(d).__name__)}")
            if d.dtype != np.float32:
                raise FrameError(f"frame {self.frame_id}: depth must be float32 metres, got {d.dtype}")
            ha, wa = rgb.shape[:2]
            hb, wb = d.shape
            if abs(wa / ha - wb / hb) > 0.02:
                raise FrameError(f"frame {self.frame_id}: depth {wb}x{hb} does not share the "
                                 f"aspect of rgb {wa}x{ha}")
        self.timestamp_s = float(self.timestamp_s)
        self.frame_id = int(self.frame_id)

    @property
    def size_wh(self) -> tuple[int, int]:
        return int(self.rgb_hw3.shape[1]), int(self.rgb_hw3.shape[0])

    @property
    def has_valid_pose(self) -> bool:
        """True when the pose exists, is finite and is a rigid transform (det R = 1)."""
        return is_valid_pose(self.world_T_cam)

    def depth_K_33(self) -> np.ndarray:
        """Intrinsics of `depth_hw` (K rescaled to the depth's size)."""
        if self.depth_hw is None:
            raise FrameError(f"frame {self.frame_id} has no depth")
        h, w = self.depth_hw.shape
        return scale_K(self.K_33, self.size_wh, (w, h))


def is_valid_pose(world_T_cam: Optional[np.ndarray], tol: float = 1e-3) -> bool:
    """A usable pose: 4x4, finite, orthonormal rotation with det +1, last row 0 0 0 1."""
    if world_T_cam is None:
        return False
    T = np.asarray(world_T_cam, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        return False
    R = T[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=tol) or abs(np.linalg.det(R) - 1.0) > tol:
        return False
    return bool(np.allclose(T[3], [0, 0, 0, 1], atol=1e-9))


def scale_K(K_33: np.ndarray, from_wh: tuple[int, int], to_wh: tuple[int, int]) -> np.ndarray:
    """Intrinsics for an image resized from `from_wh` to `to_wh` (pixel-centre convention:
    a pixel's centre is at integer coordinates, so cx' = (cx + 0.5) * s - 0.5)."""
    sx = to_wh[0] / from_wh[0]
    sy = to_wh[1] / from_wh[1]
    K = np.array(K_33, dtype=np.float64, copy=True)
    K[0, 0] *= sx
    K[0, 1] *= sx
    K[1, 1] *= sy
    K[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
    K[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
    return K
