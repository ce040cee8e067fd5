"""Keyframe selection and source-frame choice (DESIGN.md §3, the DeepVideoMVS rule).

Poses are `world_T_cam` 4x4 (metres, OpenCV axes). Used by the runtime keyframe buffer and by
the training-set builder, so both choose keyframes and sources the same way.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Optional

import numpy as np

KEYFRAME_DISTANCE = 0.1
BUFFER_SIZE = 30
OPTIMAL_T_M = 0.15
LOSS_CLEAR_FRAMES = 30


def pose_distance(a_T: np.ndarray, b_T: np.ndarray) -> tuple[float, float, float]:
    """(combined, rotation, translation) distance between two poses: rel = a⁻¹b,
    R = sqrt(2(1 - min(3, tr(rel_R))/3)), t = |rel_t|, combined = sqrt(t² + R²)."""
    # the matrix inverse, not the transpose: recorded rotations are not exactly orthonormal
    # (7-Scenes), and with the transpose frame 192 instead of 193 of the dev folder became a
    # keyframe (distance 0.10007 against 0.0987 with the inverse, the published split's)
    rel = np.linalg.inv(np.asarray(a_T, np.float64)) @ np.asarray(b_T, np.float64)
    rel_R, rel_t = rel[:3, :3], rel[:3, 3]
    r = float(np.sqrt(max(0.0, 2.0 * (1.0 - min(3.0, float(np.trace(rel_R))) / 3.0))))
    t = float(np.linalg.norm(rel_t))
    return float(np.hypot(t, r)), r, t


def source_penalty(cur_T: np.ndarray, src_T: np.ndarray) -> float:
    """R² + w (t - 0.15)², w = 5 below the optimal baseline, else 1 (lower is better)."""
    _, r, t = pose_distance(cur_T, src_T)
    w = 5.0 if t < OPTIMAL_T_M else 1.0
    return r * r + w * (t - OPTIMAL_T_M) ** 2


def choose_sources(cur_T: np.ndarray, keyframe_poses: list, n: int, padding_poses: list = ()) -> list[int]:
    """Indices of the `n` best sources for a frame at `cur_T`: the keyframes with the lowest
    `source_penalty`; when there are fewer than `n`, padded with `padding_poses` (e.g. recent
    non-keyframes, indices continue after the keyframes) in the order given, then with repeats
    of those already chosen. Empty when there is nothing to choose from."""
    order = sorted(range(len(keyframe_poses)), key=lambda i: source_penalty(cur_T, keyframe_poses[i]))
    chosen = order[:n]
    chosen += [len(keyframe_poses) + j for j in range(len(padding_poses))][:n - len(chosen)]
    if not chosen:
        return []
    base = list(chosen)
    while len(chosen) < n:
        chosen.append(base[len(chosen) % len(base)])
    return chosen


@dataclass
class KeyframeBuffer:
    """The last `size` keyframes (with whatever the caller caches per keyframe, e.g. encoder
    features). `offer` decides whether a posed frame becomes a keyframe; `lost` counts frames
    without a valid pose and clears the buffer after `clear_after` of them in a row.

    While there are fewer keyframes than a frame needs sources, the frames between them are kept
    (`pad`, newest first) and `take` fills the sources up with them: the runtime's rule, shared
    by the pipeline and the hint probe so both predict the same keyframes from the same frames."""
    size: int = BUFFER_SIZE
    threshold: float = KEYFRAME_DISTANCE
    clear_after: int = LOSS_CLEAR_FRAMES
    poses: list = field(default_factory=list)
    items: list = field(default_factory=list)
    ids: list = field(default_factory=list)
    lost_run: int = 0
    cleared: int = 0
    padding: list = field(default_factory=list)     # (pose, item) of recent non-keyframes, newest first

    def is_keyframe(self, world_T_cam: np.ndarray) -> bool:
        return not self.poses or pose_distance(self.poses[-1], world_T_cam)[0] >= self.threshold

    def tracking(self) -> None:
        """A frame with a valid pose arrived: the run of lost frames is over."""
        self.lost_run = 0

    def offer(self, frame_id: Any, world_T_cam: np.ndarray, item: Any = None) -> bool:
        """Add the frame if it is a keyframe; returns whether it was added."""
        self.tracking()
        if not self.is_keyframe(world_T_cam):
            return False
        self.add(frame_id, world_T_cam, item)
        return True

    def add(self, frame_id: Any, world_T_cam: np.ndarray, item: Any = None) -> None:
        self.poses.append(np.asarray(world_T_cam, np.float64))
        self.items.append(item)
        self.ids.append(frame_id)
        if len(self.poses) > self.size:
            del self.poses[0], self.items[0], self.ids[0]

    def needs_padding(self, n: int) -> bool:
        """Fewer than `n` keyframes so far: a non-keyframe is worth keeping (`pad`) as a source."""
        return len(self.poses) < n

    def pad(self, world_T_cam: np.ndarray, item: Any, n: int) -> None:
        """Keep a non-keyframe (the `n` latest) to pad the sources of the first keyframes."""
        self.padding = ([(np.asarray(world_T_cam, np.float64), item)] + self.padding)[:n]

    def take(self, frame_id: Any, world_T_cam: np.ndarray, item: Any, n: int) -> list[tuple[np.ndarray, Any]]:
        """A keyframe arrives: the (pose, item) of its `n` sources (`choose_sources` over the
        buffer, padded with the kept non-keyframes; [] when there is nothing before it), then it
        joins the buffer."""
        src = choose_sources(world_T_cam, self.poses, n, [p for p, _ in self.padding])
        pool = list(zip(self.poses, self.items)) + self.padding
        self.offer(frame_id, world_T_cam, item)
        return [pool[i] for i in src]

    def lost(self) -> None:
        self.lost_run += 1
        if self.lost_run == self.clear_after and self.poses:
            self.poses.clear(), self.items.clear(), self.ids.clear()
            self.padding.clear()
            self.cleared += 1

    def sources(self, world_T_cam: np.ndarray, n: int, exclude_last: bool = False) -> list[int]:
        """Buffer indices of the `n` sources for a frame at `world_T_cam` (see `choose_sources`);
        `exclude_last` leaves out the newest entry (when the current frame was just added)."""
        poses = self.poses[:-1] if exclude_last else self.poses
        return choose_sources(world_T_cam, poses, n)

    def __len__(self) -> int:
        return len(self.poses)


def posed_frames(seq, buf: KeyframeBuffer, frames: Optional[int] = None, progress: Optional[Callable] = None,
                 desc: str = "frames"):
    """Yield (frame, world_T_cam as float64) for the frames of `seq` (the first `frames`) with a
    valid pose, telling `buf` about each as the pipeline does (`tracking`, or `lost` for a frame
    without a pose), for the offline tools that replay the pipeline's keyframe rule."""
    n = len(seq) if frames is None else min(frames, len(seq))
    for i in (progress(range(n), total=n, desc=desc) if progress else range(n)):
        f = seq.read(i)
        if not f.has_valid_pose:
            buf.lost()
            continue
        buf.tracking()
        yield f, np.asarray(f.world_T_cam, np.float64)
