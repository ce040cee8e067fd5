"""Where a depth prediction's error lies (`edge-app eval depth --parts / --picture`).

Abs Rel alone does not say what to mend. Per frame this splits it by what the ground truth and
the image show there: near depth edges or away from them, per depth band, in flat or textured
image regions; it also gives the error left after the frame's median scale is taken out (what a
perfect per-frame scale would leave) and how much of |log(pred / gt)| is low-frequency, i.e.
whole regions off together rather than pixel noise. Pixels pooled over frames, so a part's Abs
Rel is that of all its pixels. `error_picture` draws image | ground truth | prediction |
log ratio for a few frames. numpy and OpenCV only: the runtime's own dependencies.
"""
from __future__ import annotations

from typing import Optional

import cv2
import numpy as np

from .metrics import resize_nearest, scored_pixels

EDGE_JUMP_LOG = 0.05      # a log-depth step above this to a 4-neighbour marks a depth edge
EDGE_BAND_FRAC = 1 / 80   # half-width of the band around edges, as a share of the image width (8 px at 640)
LOW_FREQ_FRAC = 0.095     # box size of the "low-frequency" log ratio, share of the width (61 px at 640)
FLAT_GRAD = 20.0          # mean Sobel magnitude of grey levels (0-255) in a 15x15 window below this: flat
DEPTH_BANDS_M = ((0.5, 1.0), (1.0, 2.0), (2.0, 3.0), (3.0, 5.0), (5.0, 10.0))
PART_ORDER = ("near depth edges", "away from edges", "flat image", "textured image") + tuple(
    f"depth {lo:g}-{hi:g} m" for lo, hi in DEPTH_BANDS_M)


def _box(x: np.ndarray, k: int) -> np.ndarray:
    return cv2.blur(x, (k, k), borderType=cv2.BORDER_REFLECT)


def frame_error_parts(gt_hw: np.ndarray, pred_hw: np.ndarray, rgb_hw3: Optional[np.ndarray] = None,
                      min_depth: float = 0.5, max_depth: float = 10.0) -> Optional[dict]:
    """Sums of one frame (metres; its pixels scored as `depth_metrics` scores them,
    `metrics.scored_pixels`): {"pixels", "abs_rel_sum", "scaled_abs_rel_sum", "scale",
    "log_abs_sum", "log_low_sum", "parts": {name: [pixels, abs_rel_sum]}}; None without a valid
    ground-truth pixel. Image parts need `rgb_hw3` (the frame's image, any size)."""
    gt, p, valid, _ = scored_pixels(gt_hw, pred_hw, min_depth, max_depth)
    n = int(valid.sum())
    if n == 0:
        return None
    g = np.where(valid, gt, 1.0)
    q = np.where(valid, p, 1.0)
    rel = np.abs(q - g) / g
    scale = float(np.median(q[valid] / g[valid]))
    scaled = np.abs(q / scale - g) / g
    h, w = gt.shape
    lg = np.log(g)
    jump = np.zeros((h, w), bool)
    step_x = (np.abs(np.diff(lg, axis=1)) > EDGE_JUMP_LOG) & valid[:, 1:] & valid[:, :-1]
    step_y = (np.abs(np.diff(lg, axis=0)) > EDGE_JUMP_LOG) & valid[1:] & valid[:-1]
    jump[:, 1:] |= step_x
    jump[:, :-1] |= step_x
    jump[1:] |= step_y
    jump[:-1] |= step_y
    band = 2 * max(1, round(EDGE_BAND_FRAC * w)) + 1
    near = cv2.dilate(jump.astype(np.uint8), np.ones((band, band), np.uint8)).astype(bool) & valid
    lr = np.where(valid, np.log(q / g), 0.0)
    k = 2 * max(1, round(LOW_FREQ_FRAC * w / 2)) + 1
    low = _box(lr, k) / np.maximum(_box(valid.astype(np.float64), k), 1e-9)
    masks = {"near depth edges": near, "away from edges": valid & ~near}
    if rgb_hw3 is not None:
        grey = cv2.resize(np.asarray(rgb_hw3, np.float64).mean(2), (w, h), interpolation=cv2.INTER_AREA)
        grad = np.hypot(cv2.Sobel(grey, cv2.CV_64F, 1, 0), cv2.Sobel(grey, cv2.CV_64F, 0, 1))
        flat = _box(grad, 15) < FLAT_GRAD
        masks.update({"flat image": valid & flat, "textured image": valid & ~flat})
    for lo, hi in DEPTH_BANDS_M:
        masks[f"depth {lo:g}-{hi:g} m"] = valid & (gt >= lo) & (gt < hi)
    return {"pixels": n, "abs_rel_sum": float(rel[valid].sum()), "scaled_abs_rel_sum": float(scaled[valid].sum()),
            "scale": scale, "log_abs_sum": float(np.abs(lr[valid]).sum()),
            "log_low_sum": float(np.abs(low[valid]).sum()),
            "parts": {name: [int(m.sum()), float(rel[m].sum())] for name, m in masks.items()}}


def pool_parts(frames: list[dict]) -> dict:
    """Frames' sums pooled: {"frames", "abs_rel", "scaled_abs_rel", "mean_scale",
    "low_frequency_share" (of mean |log ratio|), "parts": [{"part", "pixel_share",
    "abs_rel", "error_share"}]} (parts in `PART_ORDER`, empty ones left out)."""
    frames = [f for f in frames if f is not None]
    if not frames:
        raise ValueError("no frame with valid ground truth to split the error of")
    n = sum(f["pixels"] for f in frames)
    err = sum(f["abs_rel_sum"] for f in frames)
    log_abs = sum(f["log_abs_sum"] for f in frames)
    parts = []
    for name in PART_ORDER:
        cnt = sum(f["parts"].get(name, [0, 0.0])[0] for f in frames)
        if cnt:
            s = sum(f["parts"][name][1] for f in frames if name in f["parts"])
            parts.append({"part": name, "pixel_share": cnt / n, "abs_rel": s / cnt, "error_share": s / err if err else 0.0})
    return {"frames": len(frames), "abs_rel": err / n, "scaled_abs_rel": sum(f["scaled_abs_rel_sum"] for f in frames) / n,
            "mean_scale": float(np.mean([f["scale"] for f in frames])),
            "low_frequency_share": sum(f["log_low_sum"] for f in frames) / log_abs if log_abs else 0.0,
            "parts": parts}


def format_parts(pooled: dict, title: str | None = None) -> str:
    lines = [title] if title else []
    lines += [f"{pooled['frames']} frames, pixels pooled: Abs Rel {pooled['abs_rel']:.4f}; with each frame's median "
              f"scale taken out {pooled['scaled_abs_rel']:.4f} (mean scale {pooled['mean_scale']:.3f}); "
              f"low-frequency share of |log(pred/gt)| {100 * pooled['low_frequency_share']:.0f} %",
              f"{'part':20s} {'pixels':>7s} {'Abs Rel':>8s} {'of error':>9s}", "-" * 47]
    for p in pooled["parts"]:
        lines.append(f"{p['part']:20s} {100 * p['pixel_share']:6.1f}% {p['abs_rel']:8.4f} {100 * p['error_share']:8.1f}%")
    return "\n".join(lines)


def _colour_depth(d: np.ndarray, lo: float, hi: float) -> np.ndarray:
    x = np.clip((np.nan_to_num(d) - lo) / max(hi - lo, 1e-6), 0, 1)
    img = cv2.applyColorMap((255 * x).astype(np.uint8), cv2.COLORMAP_VIRIDIS)
    img[~(d > 0)] = 0
    return img


def error_picture(frames: list[tuple[int, np.ndarray, np.ndarray, np.ndarray]], width_px: int = 1280,
                  ratio_limit: float = 0.3) -> np.ndarray:
    """BGR picture, one row per (frame_id, rgb_hw3, gt_hw, pred_hw): image | ground truth |
    prediction (one colour scale per row, the ground truth's 2nd-98th percentile) |
    log(pred / gt), red too far, blue too near, full colour at ±`ratio_limit`, black without
    ground truth."""
    rows = []
    for fid, rgb, gt, pred in frames:
        gt = np.asarray(gt, np.float64)
        h, w = gt.shape
        p = resize_nearest(pred, gt.shape)
        valid = np.isfinite(gt) & (gt > 0) & np.isfinite(p) & (p > 0)
        lo, hi = np.percentile(gt[valid], [2, 98]) if valid.any() else (0.0, 1.0)
        t = np.clip(np.log(np.where(valid, p, 1) / np.where(valid, gt, 1)) / ratio_limit, -1, 1)
        err = np.zeros((h, w, 3), np.uint8)
        err[..., 2] = 255 * np.clip(t, 0, 1)
        err[..., 0] = 255 * np.clip(-t, 0, 1)
        err[..., 1] = 85 * (1 - np.abs(t))
        err[~valid] = 0
        img = cv2.cvtColor(cv2.resize(np.asarray(rgb, np.uint8), (w, h), interpolation=cv2.INTER_AREA), cv2.COLOR_RGB2BGR)
        row = np.concatenate([img, _colour_depth(gt, lo, hi), _colour_depth(p, lo, hi), err], 1)
        s = width_px / row.shape[1]
        row = cv2.resize(row, (width_px, max(1, round(row.shape[0] * s))), interpolation=cv2.INTER_AREA)
        ar = float((np.abs(p - gt)[valid] / gt[valid]).mean()) if valid.any() else float("nan")
        label = f"frame {fid}: Abs Rel {ar:.3f}, depth {lo:.2f}-{hi:.2f} m, ratio +-{ratio_limit:g} log"
        (tw, th), _ = cv2.getTextSize(label, cv2.FONT_HERSHEY_SIMPLEX, 0.5, 1)
        row[:th + 12, :tw + 12] //= 3                   # a dark band under the label
        cv2.putText(row, label, (6, th + 5), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
        rows.append(row)
    if not rows:
        raise ValueError("no frames to draw")
    return np.concatenate(rows, 0)
