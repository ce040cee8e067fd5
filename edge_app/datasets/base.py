"""What every dataset reader provides: an indexed, lazily decoded sequence of `Frame`s."""
from __future__ import annotations

from abc import ABC, abstractmethod
from pathlib import Path
from typing import Iterator, Optional

import numpy as np

from ..frame import Frame


class DatasetError(ValueError):
    """A dataset folder that cannot be read as the format it claims (names the path)."""


def numeric_lines(path: Path) -> list[tuple[int, list[str]]]:
    """(line number, whitespace/comma separated fields) of the non-comment, non-blank lines of
    a text index file (TUM lists, Open3D .log)."""
    try:
        text = path.read_text()
    except UnicodeDecodeError as e:
        raise DatasetError(f"{path}: not a text file ({e})") from None
    out = []
    for n, line in enumerate(text.splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if line:
            out.append((n, line.replace(",", " ").split()))
    return out


def float_row(path: Path, n: int, fields: list[str], count: int, what: str) -> list[float]:
    """`count` floats from one index-file line, or a DatasetError naming file, line and `what`."""
    try:
        if len(fields) != count:
            raise ValueError(f"expected {count} numbers, got {len(fields)}")
        return [float(x) for x in fields]
    except ValueError as e:
        raise DatasetError(f"{path}:{n}: bad {what} ({e})") from None


class SequenceReader(ABC):
    """A recorded sequence on disk. Frames are decoded on `read(i)`, so large sequences cost
    no memory up front. Subclasses set `format_name` and implement `detect`, `__len__`,
    `frame_id` and `read`.
    """

    format_name: str = "?"

    def __init__(self, path: str | Path):
        self.path = Path(path)
        if not self.path.is_dir():
            raise DatasetError(f"{self.path}: not a folder")

    @classmethod
    @abstractmethod
    def detect(cls, path: Path) -> bool:
        """True when `path` looks like this format (cheap: file names only)."""

    @abstractmethod
    def __len__(self) -> int: ...

    @abstractmethod
    def frame_id(self, index: int) -> int:
        """Integer frame id of the index-th frame (the number in the dataset's file names)."""

    @abstractmethod
    def read(self, index: int) -> Frame:
        """Decode frame `index` (0-based); raises FrameReadError naming the bad file."""

    def timestamp_s(self, index: int) -> float:
        """Timestamp in seconds without decoding images (default: the decoded frame's)."""
        return self.read(index).timestamp_s

    def imu_samples(self) -> Optional[np.ndarray]:
        """IMU samples N x 7 (t_s, ax, ay, az m/s², gx, gy, gz rad/s) or None."""
        return None

    def index_of(self, frame_id: int) -> int:
        ids = self.frame_ids()
        try:
            return ids.index(int(frame_id))
        except ValueError:
            raise KeyError(f"{self.path}: no frame with id {frame_id}") from None

    def frame_ids(self) -> list[int]:
        return [self.frame_id(i) for i in range(len(self))]

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self.read(i)

    def info(self) -> dict:
        """Summary for `edge-app data info`: format, frame count, size, K, ranges."""
        n = len(self)
        out = {"path": str(self.path), "format": self.format_name, "frames": n}
        if n == 0:
            return out
        first = self.read(0)
        out["first_frame_id"] = self.frame_id(0)
        out["last_frame_id"] = self.frame_id(n - 1)
        out["size_wh"] = list(first.size_wh)
        out["K"] = np.round(first.K_33, 4).tolist()
        out["has_depth"] = first.depth_hw is not None
        if first.depth_hw is not None:
            out["depth_size_wh"] = [int(first.depth_hw.shape[1]), int(first.depth_hw.shape[0])]
        out["has_pose"] = first.world_T_cam is not None
        if n > 1:
            t0, t1 = self.timestamp_s(0), self.timestamp_s(n - 1)
            out["duration_s"] = round(t1 - t0, 3)
            if t1 > t0:
                out["fps"] = round((n - 1) / (t1 - t0), 2)
        imu = self.imu_samples()
        out["imu_samples"] = 0 if imu is None else int(len(imu))
        return out


class FixedRateSequence(SequenceReader):
    """A reader whose frames are identified by the integers in their file names (`self._ids`,
    in order) and stamped at a fixed capture rate (`fps`): formats without timestamps."""

    fps: float = 30.0
    _ids: list[int]

    def __len__(self) -> int:
        return len(self._ids)

    def frame_id(self, index: int) -> int:
        return self._ids[index]

    def timestamp_s(self, index: int) -> float:
        return self._ids[index] / self.fps
