"""Reading and writing images and depth maps with errors that name the file.

On disk depth is uint16 millimetres PNG (0 = invalid); in memory float32 metres.
"""
from __future__ import annotations

import errno
import os
from pathlib import Path

import cv2
import numpy as np


class FrameReadError(IOError):
    """A frame file that is missing, unreadable or undecodable."""


def read_rgb(path: str | os.PathLike) -> np.ndarray:
    """RGB uint8 HxWx3 from an image file (JPEG, PNG, ...)."""
    p = Path(path)
    if not p.is_file():
        raise FrameReadError(f"{p}: image file missing")
    buf = np.fromfile(str(p), dtype=np.uint8)
    img = cv2.imdecode(buf, cv2.IMREAD_COLOR) if buf.size else None
    if img is None:
        raise FrameReadError(f"{p}: cannot decode image (corrupt or not an image)")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def read_depth_png(path: str | os.PathLike, scale: float = 1000.0) -> np.ndarray:
    """float32 metres from a 16-bit PNG holding depth * `scale` (1000 = millimetres)."""
    p = Path(path)
    if not p.is_file():
        raise FrameReadError(f"{p}: depth file missing")
    buf = np.fromfile(str(p), dtype=np.uint8)
    raw = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED) if buf.size else None
    if raw is None:
        raise FrameReadError(f"{p}: cannot decode depth PNG (corrupt or not an image)")
    if raw.ndim != 2 or raw.dtype != np.uint16:
        raise FrameReadError(f"{p}: depth must be a single-channel 16-bit PNG, got "
                             f"{raw.dtype} with shape {raw.shape}")
    return (raw.astype(np.float32) / np.float32(scale)).astype(np.float32)


def depth_to_mm_u16(depth_hw: np.ndarray) -> np.ndarray:
    """uint16 millimetres of a float metres depth map; invalid (<=0, non-finite) -> 0,
    beyond 65.535 m -> 0."""
    d = np.nan_to_num(np.asarray(depth_hw, dtype=np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    mm = np.rint(d * 1000.0)
    mm[(mm < 0) | (mm > 65535)] = 0
    return mm.astype(np.uint16)


def _write_atomic(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except OSError as e:
        try:
            tmp.unlink()
        except OSError:
            pass
        if e.errno == errno.ENOSPC:
            raise OSError(e.errno, f"disk full while writing {path}") from e
        raise


def write_depth_png(path: str | os.PathLike, depth_hw: np.ndarray) -> None:
    """Write float32 metres as uint16 millimetres PNG (atomically)."""
    ok, enc = cv2.imencode(".png", depth_to_mm_u16(depth_hw))
    if not ok:
        raise OSError(f"{path}: PNG encoding failed")
    _write_atomic(Path(path), enc.tobytes())


def write_rgb(path: str | os.PathLike, rgb_hw3: np.ndarray, jpeg_quality: int = 95) -> None:
    """Write an RGB uint8 image; format from the suffix (.jpg/.png), atomically."""
    p = Path(path)
    params = [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)] if p.suffix.lower() in (".jpg", ".jpeg") else []
    ok, enc = cv2.imencode(p.suffix, cv2.cvtColor(rgb_hw3, cv2.COLOR_RGB2BGR), params)
    if not ok:
        raise OSError(f"{p}: image encoding failed")
    _write_atomic(p, enc.tobytes())
