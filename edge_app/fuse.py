"""Fuse a dataset's depth (ground truth or a folder of predictions) into a location's map.

Depth is fused at `size_wh` (default 256x192, the model's output size) so that maps built from
ground truth and from predictions are alike; K follows the image through `scale_K`.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import cv2
import numpy as np

from .datasets.base import SequenceReader
from .frame import scale_K
from .tsdf_map import TsdfMap

FUSE_SIZE_WH = (256, 192)


def _prediction_K(pred_dir: Path) -> Optional[dict]:
    """`intrinsics.json` of a prediction folder: {"width", "height", "K"} or per-frame
    {"frames": {"<id>": K}}; None when absent (K then follows the frame's K)."""
    p = pred_dir / "intrinsics.json"
    if not p.is_file():
        return None
    try:
        return json.loads(p.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{p}: not valid JSON ({e})") from None


def depth_for_fusion(frame, pred: Optional[np.ndarray], pred_K: Optional[dict],
                     size_wh: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """(depth_hw at size_wh in metres, K_33 for it) from a prediction or the frame's ground truth."""
    if pred is None:
        if frame.depth_hw is None:
            raise ValueError(f"frame {frame.frame_id} has no ground-truth depth")
        src, K_src = frame.depth_hw, frame.depth_K_33()
    else:
        src = pred
        h, w = pred.shape
        if pred_K and "frames" in pred_K and str(frame.frame_id) in pred_K["frames"]:
            K_src = np.array(pred_K["frames"][str(frame.frame_id)], dtype=np.float64)
        elif pred_K and "K" in pred_K:
            K_src = scale_K(np.array(pred_K["K"], dtype=np.float64),
                            (int(pred_K["width"]), int(pred_K["height"])), (w, h))
        else:
            K_src = scale_K(frame.K_33, frame.size_wh, (w, h))
    h, w = src.shape
    if (w, h) != tuple(size_wh):
        src = cv2.resize(src, size_wh, interpolation=cv2.INTER_NEAREST)
        K_src = scale_K(K_src, (w, h), size_wh)
    return np.ascontiguousarray(src, dtype=np.float32), K_src


def fuse_sequence(seq: SequenceReader, tsdf_map: TsdfMap, pred_dir: Optional[Path] = None,
                  size_wh: tuple[int, int] = FUSE_SIZE_WH, progress: bool = True) -> dict:
    """Integrate every frame with a valid pose (and depth) into `tsdf_map`. Returns counts."""
    from tqdm import tqdm
    from .evaluate import find_predictions, load_prediction
    preds = find_predictions(pred_dir) if pred_dir is not None else None
    pred_K = _prediction_K(Path(pred_dir)) if pred_dir is not None else None
    if preds is not None:
        unknown = sorted(set(preds) - set(seq.frame_ids()))
        if unknown:
            raise ValueError(f"{pred_dir}: predictions for frame ids not in {seq.path}: {unknown[:8]}")
        indices = [seq.index_of(i) for i in sorted(preds)]
    else:
        indices = list(range(len(seq)))
    counts = {"fused": 0, "no_pose": 0, "no_depth": 0}
    for i in tqdm(indices, desc="fuse", unit="frame", disable=not progress, dynamic_ncols=True):
        frame = seq.read(i)
        if not frame.has_valid_pose:
            counts["no_pose"] += 1
            continue
        pred = load_prediction(preds[frame.frame_id]) if preds is not None else None
        if pred is None and frame.depth_hw is None:
            counts["no_depth"] += 1
            continue
        depth, K = depth_for_fusion(frame, pred, pred_K, size_wh)
        tsdf_map.integrate(depth, K, frame.world_T_cam)
        counts["fused"] += 1
    return counts
